"""Process-wide settings that the command-line tools apply before any heavy work."""

from __future__ import annotations

import ctypes
import platform
import sys

from .errors import InputError

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3


def tune_allocator() -> bool:
    """Let glibc's malloc keep freed large blocks for reuse instead of unmapping them.

    Every BA step and flow update allocates and frees tensors of several MB. Above the
    default mmap threshold each of them is a fresh mapping whose pages fault in
    zero-filled on first touch, which can cost more than the arithmetic. The price is that the
    process's resident memory stays near its peak. Returns False, changing nothing, where
    the C library is not glibc.
    """
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return False
    # 1 GiB: no tensor of ours reaches it; the trim threshold keeps the freed top of the
    # heap mapped as well.
    return bool(mallopt(_M_MMAP_THRESHOLD, 1 << 30)) and bool(mallopt(_M_TRIM_THRESHOLD, 1 << 30))


def check_device(name: str) -> str:
    """``name`` if it is a torch device this machine has (``cpu``, ``cuda``, ``cuda:1``,
    ``mps``); an InputError naming the problem otherwise, before any work is done."""
    import torch

    try:
        device = torch.device(name)
    except (RuntimeError, TypeError) as e:
        raise InputError(f"unknown device {name!r} (use cpu, cuda, cuda:N): {e}") from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise InputError(f"device {name!r}: CUDA is not available on this machine (torch "
                             f"{torch.__version__}); use --device cpu")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise InputError(f"device {name!r}: this machine has {torch.cuda.device_count()} "
                             "CUDA device(s)")
    elif device.type == "mps" and not torch.backends.mps.is_available():
        raise InputError(f"device {name!r}: MPS is not available on this machine")
    elif device.type not in ("cpu", "cuda", "mps"):
        raise InputError(f"device {name!r}: only cpu, cuda and mps are supported")
    return name


def resolve_device(name: str):
    """The torch device for a ``--device`` value: ``auto`` is CUDA where this machine has
    it, else the CPU; any other name goes through :func:`check_device`."""
    import torch

    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(check_device(name))


def synchronize(device) -> None:
    """Wait for the device's queued work (a no-op off CUDA), so that a timer measures it."""
    import torch

    if torch.device(device).type == "cuda":
        torch.cuda.synchronize(device)


def logs_above_bars():
    """A context in which log records go to stderr above the progress bars instead of
    through them (the root logger's console handlers, which the command-line tools set)."""
    from tqdm.contrib.logging import logging_redirect_tqdm

    return logging_redirect_tqdm()


def progress_bar(enabled: bool, total: int, desc: str, unit: str = "it"):
    """The toolkit's progress bar: tqdm on stderr, off when ``enabled`` is False."""
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, disable=not enabled, file=sys.stderr,
                dynamic_ncols=True)
