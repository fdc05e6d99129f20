"""Reading, checking and writing checkpoints of the WildPose networks.

Two published files are supported:

- ``MASt3R_ViTLarge_BaseDecoder_512_catmlpdpt_metric.pth`` (``{'model': state_dict,
  'args': Namespace}``): its encoder / decoder keys load strictly into
  :class:`~wildpose.nets.mast3r.MASt3RBackbone`; MASt3R's prediction heads are dropped by
  :data:`MAST3R_KEY_MAP`. The expected names and shapes are kept as data in
  ``keys/mast3r_vitl_base_decoder.json`` (from the published layout).
- ``wildpose_v0.pth``: loads into :class:`~wildpose.nets.model.WildPoseNet`. **Its key
  names are our reconstruction** (paper + DROID-SLAM's naming; ``keys/wildpose_v0.json``),
  not read from the published file. If they differ, loading fails with the missing,
  unexpected and misshaped keys listed by name; the fix is one entry per renamed prefix
  in :data:`WILDPOSE_V0_KEY_MAP`.

A load that is not exact is refused unless ``allow_partial=True``, which loads the keys
that match and returns (and logs) the report. Files we write carry the configuration under
``'wildpose_config'`` so that non-default sizes (e.g. the tiny test configuration) load
without further arguments.

After a deliberate layout change, regenerate the kept list with
``write_key_list(WildPoseNet() built under torch.device("meta"), KEYS_DIR / "wildpose_v0.json",
note)``; the tests compare the modules with both lists.
"""

from __future__ import annotations

import argparse
import json
import logging
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
from torch import Tensor, nn

from ..errors import InputError, MissingInputError, OutputExistsError
from ..io.atomic import atomic_open, atomic_write_text
from .mast3r import MASt3RBackbone, MASt3RConfig
from .model import WildPoseConfig, WildPoseNet

__all__ = ["MAST3R_KEY_MAP", "WILDPOSE_V0_KEY_MAP", "CheckpointMismatchError", "LoadReport",
           "KeyMap", "expected_keys", "read_checkpoint", "remap_keys", "check_state_dict",
           "load_weights", "save_checkpoint", "load_mast3r_backbone", "load_wildpose_net",
           "write_key_list"]

log = logging.getLogger(__name__)

KEYS_DIR = Path(__file__).resolve().parent / "keys"

KeyMap = list[tuple[str, str | None]]
"""Ordered (source prefix, target prefix or None) rules; the first rule whose prefix starts
a key rewrites it (None drops the key). Keys no rule matches are kept as they are."""

MAST3R_KEY_MAP: KeyMap = [
    ("module.", ""),
    ("downstream_head1.", None),
    ("downstream_head2.", None),
]

WILDPOSE_V0_KEY_MAP: KeyMap = [
    # Our reconstruction of wildpose_v0's layout is the identity. Should the published file
    # name things differently, add (their prefix, our prefix) rules here, e.g.
    # ("fnet_adapter.", "flow_adapter."), or (prefix, None) to drop keys we do not use.
    ("module.", ""),
]


class CheckpointMismatchError(InputError):
    """A checkpoint's keys or shapes do not match the module (message lists them by name)."""


@dataclass
class LoadReport:
    """Outcome of comparing a state dict with a module.

    missing: keys the module has and the checkpoint lacks.
    unexpected: keys the checkpoint has and the module lacks.
    mismatched: (key, module shape, checkpoint shape) for keys in both with other shapes.
    dropped: keys removed by the key map (e.g. MASt3R's prediction heads).
    """

    missing: list[str] = field(default_factory=list)
    unexpected: list[str] = field(default_factory=list)
    mismatched: list[tuple[str, tuple[int, ...], tuple[int, ...]]] = field(default_factory=list)
    dropped: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not (self.missing or self.unexpected or self.mismatched)

    def __str__(self) -> str:
        lines = []
        if self.missing:
            lines.append(f"{len(self.missing)} missing: " + ", ".join(self.missing))
        if self.unexpected:
            lines.append(f"{len(self.unexpected)} unexpected: " + ", ".join(self.unexpected))
        if self.mismatched:
            lines.append(f"{len(self.mismatched)} with other shapes: " + ", ".join(
                f"{k} (module {list(a)}, checkpoint {list(b)})" for k, a, b in self.mismatched))
        if self.dropped:
            lines.append(f"{len(self.dropped)} dropped by the key map")
        return "; ".join(lines) if lines else "all keys match"


def expected_keys(name: str) -> dict[str, tuple[int, ...]]:
    """The key list kept as data: ``name`` is "mast3r_vitl_base_decoder" or "wildpose_v0"."""
    path = KEYS_DIR / f"{name}.json"
    if not path.is_file():
        raise MissingInputError(f"no key list {path}")
    return {k: tuple(v) for k, v in json.loads(path.read_text())["keys"].items()}


def write_key_list(module: nn.Module, path: str | Path, note: str) -> None:
    """Write the names and shapes of a module's state dict as a key list (atomic)."""
    keys = {k: list(v.shape) for k, v in module.state_dict().items()}
    atomic_write_text(path, json.dumps({"note": note, "keys": keys}, indent=1))


def read_checkpoint(path: str | Path, allow_pickle: bool = False) -> tuple[dict[str, Tensor], dict]:
    """Load a checkpoint file on the CPU.

    Accepts a raw state dict or a dict holding it under ``'model'`` or ``'state_dict'``
    (the rest, e.g. MASt3R's ``'args'`` or our ``'wildpose_config'``, is returned as
    metadata). Files are read with ``weights_only=True`` (argparse.Namespace allowed);
    ``allow_pickle=True`` falls back to full unpickling, which runs code from the file:
    only for files you trust.

    Returns:
        (state dict, metadata dict).
    """
    path = Path(path)
    if not path.is_file():
        raise MissingInputError(f"checkpoint {path} does not exist")
    try:
        with torch.serialization.safe_globals([argparse.Namespace]):
            obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - torch raises several types for foreign pickles
        if not allow_pickle:
            raise InputError(f"checkpoint {path} cannot be read as plain weights ({err}); if "
                             f"you trust the file, pass allow_pickle=True") from err
        obj = torch.load(path, map_location="cpu", weights_only=False)
    if not isinstance(obj, dict):
        raise InputError(f"checkpoint {path} holds a {type(obj).__name__}, not a dict")
    meta: dict = {}
    for key in ("model", "state_dict"):
        if isinstance(obj.get(key), dict):
            meta = {k: v for k, v in obj.items() if k != key}
            obj = obj[key]
            break
    bad = [k for k, v in obj.items() if not isinstance(v, Tensor)]
    if bad:
        raise InputError(f"checkpoint {path}: entries {bad[:5]} are not tensors")
    return obj, meta


def remap_keys(state_dict: dict[str, Tensor], key_map: KeyMap
               ) -> tuple[dict[str, Tensor], list[str]]:
    """Apply a :data:`KeyMap`; returns (renamed state dict, dropped keys)."""
    out, dropped = {}, []
    for key, value in state_dict.items():
        new = key
        for src, dst in key_map:
            if key.startswith(src):
                new = None if dst is None else dst + key[len(src):]
                break
        if new is None:
            dropped.append(key)
        elif new in out:
            raise InputError(f"key map sends two checkpoint keys to {new!r}")
        else:
            out[new] = value
    return out, dropped


def check_state_dict(expected: nn.Module | dict[str, tuple[int, ...]],
                     state_dict: dict[str, Tensor | tuple[int, ...]]) -> LoadReport:
    """Compare names and shapes of a state dict (tensors or shapes) with a module's (or a
    key list's)."""
    if isinstance(expected, nn.Module):
        expected = {k: tuple(v.shape) for k, v in expected.state_dict().items()}
    got = {k: tuple(v.shape) if isinstance(v, Tensor) else tuple(v) for k, v in state_dict.items()}
    return LoadReport(
        missing=sorted(set(expected) - set(got)),
        unexpected=sorted(set(got) - set(expected)),
        mismatched=sorted((k, expected[k], got[k]) for k in set(expected) & set(got)
                          if expected[k] != got[k]))


def load_weights(module: nn.Module, state_dict: dict[str, Tensor], key_map: KeyMap | None = None,
                 allow_partial: bool = False, what: str = "checkpoint") -> LoadReport:
    """Load a state dict into a module after remapping, strictly unless asked otherwise.

    Raises:
        CheckpointMismatchError: keys or shapes differ and ``allow_partial`` is False; the
            message names every missing, unexpected and misshaped key.
    """
    sd, dropped = remap_keys(state_dict, key_map or [])
    report = check_state_dict(module, sd)
    report.dropped = dropped
    if not report.ok and not allow_partial:
        raise CheckpointMismatchError(f"{what} does not match {type(module).__name__}: {report}")
    if report.ok:
        module.load_state_dict(sd, strict=True)
    else:
        bad = {k for k, _, _ in report.mismatched}
        module.load_state_dict({k: v for k, v in sd.items() if k not in bad and
                                k not in report.unexpected}, strict=False)
        log.warning("partial load of %s into %s: %s", what, type(module).__name__, report)
    return report


def save_checkpoint(module: MASt3RBackbone | WildPoseNet, path: str | Path,
                    overwrite: bool = False) -> None:
    """Write ``{'model': state_dict, 'wildpose_config': config}`` atomically.

    For a :class:`WildPoseNet` the full :class:`WildPoseConfig` is stored; for a backbone
    its :class:`MASt3RConfig`, under ``'backbone'``.
    """
    path = Path(path)
    if path.exists() and not overwrite:
        raise OutputExistsError(f"{path} exists; pass overwrite=True to replace it")
    if isinstance(module, WildPoseNet):
        config = module.config.to_dict()
    elif isinstance(module, MASt3RBackbone):
        config = {"backbone": asdict(module.config)}
    else:
        raise InputError(f"save_checkpoint: cannot save a {type(module).__name__}")
    obj = {"model": module.state_dict(), "wildpose_config": config}
    with atomic_open(path) as f:
        torch.save(obj, f)


def load_mast3r_backbone(path: str | Path, allow_partial: bool = False,
                         allow_pickle: bool = False) -> MASt3RBackbone:
    """The MASt3R encoder + decoder of a checkpoint (published file or one we wrote), on the
    CPU, frozen, in eval mode."""
    sd, meta = read_checkpoint(path, allow_pickle)
    cfg_dict = meta.get("wildpose_config", {}).get("backbone")
    backbone = MASt3RBackbone(MASt3RConfig(**cfg_dict) if cfg_dict else MASt3RConfig())
    load_weights(backbone, sd, MAST3R_KEY_MAP, allow_partial, what=f"MASt3R checkpoint {path}")
    return backbone.eval().requires_grad_(False)


def load_wildpose_net(path: str | Path, key_map: KeyMap | None = None,
                      allow_partial: bool = False, allow_pickle: bool = False) -> WildPoseNet:
    """The adapters, update operator and mask head of a checkpoint, on the CPU, eval mode.

    ``key_map`` defaults to :data:`WILDPOSE_V0_KEY_MAP`.
    """
    sd, meta = read_checkpoint(path, allow_pickle)
    cfg = meta.get("wildpose_config")
    net = WildPoseNet(WildPoseConfig.from_dict(cfg) if cfg else WildPoseConfig())
    load_weights(net, sd, WILDPOSE_V0_KEY_MAP if key_map is None else key_map, allow_partial,
                 what=f"WildPose checkpoint {path}")
    return net.eval()
