"""Depth priors read from files: depth maps a user computed (any mono-depth model) or an
RGB-D sensor's depth, and the empty prior.

File formats (metres = stored value / scale; 0 = missing):

- ``.npy``: an [H, W] float array (default scale 1: metres);
- ``.npz``: the array named ``depth``, else the first array (default scale 1);
- ``.png``: 16-bit [H, W] (default scale 1000: millimetres, e.g. HoloLens / ScanNet /
  7-Scenes; TUM and Bonn store 5000 and are read with 5000 when associated through
  ``depth.txt``). Pass ``scale`` to override the default for every file.

Depth maps are at the input resolution (the size of the input frames) and are brought to
the working resolution by :meth:`wildpose.io.preprocess.Preprocessor.depth`, the same
undistortion, resize and crop as the frames, without blending missing values.
"""

from __future__ import annotations

import re
import zipfile
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import Tensor

from ..errors import InputError, MissingInputError
from ..frontend.base import DepthPrior
from .frames import FrameSource, read_tum_listing
from .preprocess import Preprocessor

__all__ = ["FileDepthPrior", "NoDepthPrior", "DEPTH_EXTENSIONS", "read_depth_file"]

DEPTH_EXTENSIONS = (".npy", ".npz", ".png")
_DEFAULT_SCALE = {".npy": 1.0, ".npz": 1.0, ".png": 1000.0}
_TUM_PNG_SCALE = 5000.0
# Largest rgb-depth time difference accepted by the association (as TUM's associate.py).
_TUM_MAX_DT = 0.02


class NoDepthPrior(DepthPrior):
    """No metric depth: every keyframe starts from the tracker's default disparity."""

    def depth(self, frame_index: int, image: Tensor) -> Tensor | None:
        return None


class FileDepthPrior(DepthPrior):
    """Per-frame depth maps from a folder, matched to the input frames.

    Args:
        folder: a folder of depth files (see the module docstring for formats), or a TUM
            RGB-D folder with ``depth.txt``.
        preprocessor: the frames' :class:`Preprocessor` (gives the input and working sizes).
        source: the frames' :class:`FrameSource`, used to match files to input frames:
            TUM ``depth.txt`` entries are associated with the source's rgb timestamps (the
            nearest within 0.02 s); otherwise files named like the input images' stems are
            used (``rgb/00003.jpg`` <-> ``depth/00003.png``) if any exists, else files whose
            stem is the input frame index as an integer (``12.npy``, ``000012.png``).
            Without a source only the frame-index naming is possible.
        scale: metres = stored value / scale for every file; None for the per-format
            defaults of the module docstring.

    Frames without a file get None (no prior). A file with NaN/inf or negative values, of
    another size than the input frames, or unreadable, raises InputError naming it.
    """

    def __init__(self, folder: str | Path, preprocessor: Preprocessor, *,
                 source: FrameSource | None = None, scale: float | None = None):
        folder = Path(folder)
        if not folder.is_dir():
            raise MissingInputError(f"depth folder not found: {folder}")
        if scale is not None and not scale > 0:
            raise InputError(f"depth scale must be positive, got {scale}")
        self.folder, self.preprocessor = folder, preprocessor
        if (folder / "depth.txt").is_file():
            self.files = _associate_tum(folder, source)
            self.scale = _TUM_PNG_SCALE if scale is None else scale
        else:
            self.files = _match_folder(folder, source)
            self.scale = scale

    def __len__(self) -> int:
        """Number of input frames that have a depth file."""
        return len(self.files)

    def depth(self, frame_index: int, image: Tensor) -> Tensor | None:
        """Depth [h, w] float32 metres at the working resolution on ``image``'s device, or
        None when frame ``frame_index`` has no file."""
        path = self.files.get(int(frame_index))
        if path is None:
            return None
        depth = read_depth_file(path, self.scale)
        if depth.shape != self.preprocessor.input_size:
            H, W = self.preprocessor.input_size
            raise InputError(f"depth file {path} is {depth.shape[0]}x{depth.shape[1]} (HxW) but "
                             f"the input frames are {H}x{W}")
        return torch.from_numpy(self.preprocessor.depth(depth)).to(image.device)


def read_depth_file(path: str | Path, scale: float | None = None) -> np.ndarray:
    """Depth [H, W] float32 metres (0 = missing) from a .npy, .npz or 16-bit .png file.

    scale: metres = stored value / scale; None for the format's default (module docstring).
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in DEPTH_EXTENSIONS:
        raise InputError(f"depth file {path}: unsupported extension (use "
                         f"{', '.join(DEPTH_EXTENSIONS)})")
    if suffix == ".png":
        raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise InputError(f"cannot read depth file {path}")
        if raw.dtype != np.uint16 or raw.ndim != 2:
            raise InputError(f"depth file {path}: expected a 16-bit single-channel PNG, got "
                             f"{raw.dtype} {list(raw.shape)}")
    else:
        try:
            if suffix == ".npy":
                raw = np.load(path, allow_pickle=False)
            else:
                with np.load(path, allow_pickle=False) as npz:
                    names = npz.files
                    raw = npz["depth" if "depth" in names else names[0]] if names else None
        except (OSError, ValueError, zipfile.BadZipFile) as exc:
            raise InputError(f"cannot read depth file {path} ({exc})") from None
        if raw is None:
            raise InputError(f"depth file {path} holds no array")
    raw = np.squeeze(raw)
    if raw.ndim != 2 or raw.dtype.kind not in "uif":
        raise InputError(f"depth file {path}: expected an [H, W] numeric array, got "
                         f"{raw.dtype} {list(np.shape(raw))}")
    depth = raw.astype(np.float32) / np.float32(_DEFAULT_SCALE[suffix] if scale is None else scale)
    if not np.isfinite(depth).all():
        raise InputError(f"depth file {path} holds {int((~np.isfinite(depth)).sum())} NaN/inf "
                         "value(s); store missing depth as 0")
    if (depth < 0).any():
        raise InputError(f"depth file {path} holds negative depth (min {depth.min():g})")
    return depth


def _match_folder(folder: Path, source: FrameSource | None) -> dict[int, Path]:
    files = sorted(f for f in folder.iterdir() if f.suffix.lower() in DEPTH_EXTENSIONS)
    if not files:
        raise InputError(f"no depth files ({', '.join(DEPTH_EXTENSIONS)}) in {folder}")
    by_stem: dict[str, Path] = {}
    for f in files:
        if f.stem in by_stem:
            raise InputError(f"depth folder {folder}: {by_stem[f.stem].name} and {f.name} are "
                             "for the same frame")
        by_stem[f.stem] = f
    names = source.input_names if source is not None else None
    if names is not None and any(n in by_stem for n in names):
        return {i: by_stem[n] for i, n in enumerate(names) if n in by_stem}
    by_index: dict[int, Path] = {}
    for stem, f in by_stem.items():
        if re.fullmatch(r"\d+", stem):
            if int(stem) in by_index:
                raise InputError(f"depth folder {folder}: {by_index[int(stem)].name} and "
                                 f"{f.name} are both for frame {int(stem)}")
            by_index[int(stem)] = f
    if not by_index:
        raise InputError(f"depth folder {folder}: no file is named by a frame index (e.g. "
                         "000012.npy)" + (" or by an input image's stem" if names else ""))
    return by_index


def _associate_tum(folder: Path, source: FrameSource | None) -> dict[int, Path]:
    listing = folder / "depth.txt"
    if source is None or source.input_timestamps is None:
        raise InputError(f"{listing}: associating TUM depth with the frames needs the frame "
                         "source's timestamps (pass source= an image-folder or TUM source)")
    times, files = read_tum_listing(listing)
    order = np.argsort(times)
    times = times[order]
    rgb_t = np.asarray(source.input_timestamps, dtype=np.float64)
    # Nearest depth timestamp for every rgb timestamp.
    after = np.searchsorted(times, rgb_t)
    right, left = np.minimum(after, len(times) - 1), np.maximum(after - 1, 0)
    nearest = np.where(np.abs(times[left] - rgb_t) <= np.abs(times[right] - rgb_t), left, right)
    ok = np.abs(times[nearest] - rgb_t) <= _TUM_MAX_DT
    return {int(i): files[order[nearest[i]]] for i in np.flatnonzero(ok)}
