"""Reading, checking and writing checkpoints of the WildPose networks.

Two published files are supported:

- ``MASt3R_ViTLarge_BaseDecoder_512_catmlpdpt_metric.pth`` (``{'model': state_dict,
  'args': Namespace}``): its encoder / decoder keys load strictly into
  :class:`~wildpose.nets.mast3r.MASt3RBackbone`; MASt3R's prediction heads are dropped by
  :data:`MAST3R_KEY_MAP` (and counted in the report). The expected names and shapes are kept
  as data in ``keys/mast3r_vitl_base_decoder.json``.
- ``wildpose_v0.pth``, the public release's state dict: ``fnet.*``, ``cnet.*``, ``update.*``
  and ``motion_mask_detector.dpt.*`` (names and shapes kept in ``keys/wildpose_v0.json``)
  load strictly into :class:`~wildpose.nets.model.WildPoseNet`; ``feature_extractor.*``
  tensors, when present, are the whole MASt3R model and load as the backbone, so that one
  file serves.

A file may be a bare state dict or wrap it as ``model_state_dict``, ``model`` or
``state_dict``; ``module.`` (from DataParallel) is removed wherever it occurs in a key. Any
other unexpected, missing or misshaped key is reported by name, and a load that is not exact
is refused unless ``allow_partial=True``. Files we write use the release's layout
(``{'model_state_dict': ...}``, which the release's loader reads) and carry the
configuration under ``'wildpose_config'`` so that non-default sizes load without further
arguments. Files in this project's earlier key layout are converted on reading, with a
one-line notice (:data:`PRE_RELEASE_KEY_MAP`).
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

__all__ = ["MAST3R_KEY_MAP", "PRE_RELEASE_KEY_MAP", "BACKBONE_PREFIX", "STATE_DICT_WRAPPERS",
           "CheckpointMismatchError", "LoadReport", "KeyMap", "WildPoseCheckpoint",
           "expected_keys", "read_checkpoint", "remap_keys", "check_state_dict", "load_weights",
           "save_checkpoint", "load_mast3r_backbone", "load_wildpose_checkpoint",
           "load_wildpose_net", "convert_pre_release", "note_backbone_choice", "write_key_list"]

log = logging.getLogger(__name__)

KEYS_DIR = Path(__file__).resolve().parent / "keys"

KeyMap = list[tuple[str, str | None]]
"""Ordered (source prefix, target prefix or None) rules; the first rule whose prefix starts
a key rewrites it (None drops the key). Keys no rule matches are kept as they are."""

STATE_DICT_WRAPPERS = ("model_state_dict", "model", "state_dict")
"""Entries a checkpoint may hold its state dict under (the release writes the first,
MASt3R the second)."""

BACKBONE_PREFIX = "feature_extractor."
"""Prefix of the MASt3R tensors in the release's full state dict."""

MAST3R_KEY_MAP: KeyMap = [
    ("downstream_head1.", None),
    ("downstream_head2.", None),
]

PRE_RELEASE_KEY_MAP: KeyMap = [
    # This project's layout before the release's names were known -> the release's. Its mask
    # head had another structure (all levels fused to 1/4, stride-2 head): no counterpart.
    *[(f"{old}.{a}.", f"{new}.{b}.") for old, new in (("flow_adapter", "fnet"),
                                                      ("context_adapter", "cnet"))
      for a, b in (("proj", "conv1"), ("res1", "layer1.0"), ("res2", "layer1.1"),
                   ("up", "up"), ("out", "conv2"))],
    ("mask_head.", None),
]


class CheckpointMismatchError(InputError):
    """A checkpoint's keys or shapes do not match the module (message lists them by name)."""


@dataclass
class LoadReport:
    """Outcome of comparing a state dict with a module.

    missing: keys the module has and the checkpoint lacks.
    unexpected: keys the checkpoint has and the module lacks.
    mismatched: (key, module shape, checkpoint shape) for keys in both with other shapes.
    conflicting: groups of keys that name one shared parameter of the module (e.g. the mask
        head's ``scratch.layer1_rn`` and ``scratch.layer_rn.0``) but differ in the checkpoint.
    dropped: keys removed by the key map (e.g. MASt3R's prediction heads).
    """

    missing: list[str] = field(default_factory=list)
    unexpected: list[str] = field(default_factory=list)
    mismatched: list[tuple[str, tuple[int, ...], tuple[int, ...]]] = field(default_factory=list)
    conflicting: list[list[str]] = field(default_factory=list)
    dropped: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not (self.missing or self.unexpected or self.mismatched or self.conflicting)

    def __str__(self) -> str:
        lines = []
        if self.missing:
            lines.append(f"{len(self.missing)} missing: " + ", ".join(self.missing))
        if self.unexpected:
            lines.append(f"{len(self.unexpected)} unexpected: " + ", ".join(self.unexpected))
        if self.mismatched:
            lines.append(f"{len(self.mismatched)} with other shapes: " + ", ".join(
                f"{k} (module {list(a)}, checkpoint {list(b)})" for k, a, b in self.mismatched))
        if self.conflicting:
            lines.append("one parameter, different values: " + "; ".join(
                " / ".join(g) for g in self.conflicting))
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

    Accepts a bare state dict or a dict holding it under one of :data:`STATE_DICT_WRAPPERS`
    (the rest, e.g. MASt3R's ``'args'`` or our ``'wildpose_config'``, is returned as
    metadata); ``module.`` is removed wherever it occurs in a key. Files are read with
    ``weights_only=True`` (argparse.Namespace allowed); ``allow_pickle=True`` falls back to
    full unpickling, which runs code from the file: only for files you trust.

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
    for key in STATE_DICT_WRAPPERS:
        if isinstance(obj.get(key), dict):
            meta = {k: v for k, v in obj.items() if k != key}
            obj = obj[key]
            break
    bad = [k for k, v in obj.items() if not isinstance(v, Tensor)]
    if bad:
        raise InputError(f"checkpoint {path}: entries {bad[:5]} are not tensors (a state dict "
                         f"is expected, bare or under one of {list(STATE_DICT_WRAPPERS)})")
    out: dict[str, Tensor] = {}
    for key, value in obj.items():
        new = key.replace("module.", "")
        if new in out:
            raise InputError(f"checkpoint {path}: two entries are {new!r} without 'module.'")
        out[new] = value
    return out, meta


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


def _shared_names(module: nn.Module) -> list[list[str]]:
    """Groups of state-dict names that are one tensor of the module."""
    groups: dict[int, list[str]] = {}
    for name, t in module.state_dict(keep_vars=True).items():
        groups.setdefault(id(t), []).append(name)
    return [g for g in groups.values() if len(g) > 1]


def check_state_dict(expected: nn.Module | dict[str, tuple[int, ...]],
                     state_dict: dict[str, Tensor | tuple[int, ...]]) -> LoadReport:
    """Compare names and shapes of a state dict (tensors or shapes) with a module's (or a
    key list's); for a module, names of one shared parameter must also hold equal values."""
    conflicting = []
    if isinstance(expected, nn.Module):
        for group in _shared_names(expected):
            ts = [state_dict.get(k) for k in group]
            if all(isinstance(t, Tensor) and not t.is_meta and t.shape == ts[0].shape
                   for t in ts) and not all(torch.equal(t, ts[0]) for t in ts[1:]):
                conflicting.append(group)
        expected = {k: tuple(v.shape) for k, v in expected.state_dict().items()}
    got = {k: tuple(v.shape) if isinstance(v, Tensor) else tuple(v) for k, v in state_dict.items()}
    return LoadReport(
        missing=sorted(set(expected) - set(got)),
        unexpected=sorted(set(got) - set(expected)),
        mismatched=sorted((k, expected[k], got[k]) for k in set(expected) & set(got)
                          if expected[k] != got[k]),
        conflicting=conflicting)


def load_weights(module: nn.Module, state_dict: dict[str, Tensor], key_map: KeyMap | None = None,
                 allow_partial: bool = False, what: str = "checkpoint") -> LoadReport:
    """Load a state dict into a module after remapping, strictly unless asked otherwise.

    Raises:
        CheckpointMismatchError: keys, shapes or shared values differ and ``allow_partial``
            is False; the message names every such key.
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
                    overwrite: bool = False, backbone: MASt3RBackbone | None = None) -> None:
    """Write a checkpoint atomically, with its configuration under ``'wildpose_config'``.

    A :class:`WildPoseNet` is written in the release's layout, ``{'model_state_dict':
    state_dict, ...}``, with the ``backbone``'s tensors (if given) as ``feature_extractor.*``
    so that one file serves; a backbone alone as ``{'model': state_dict, ...}`` (MASt3R's).
    """
    path = Path(path)
    if path.exists() and not overwrite:
        raise OutputExistsError(f"{path} exists; pass overwrite=True to replace it")
    if isinstance(module, WildPoseNet):
        sd = module.state_dict()
        if backbone is not None:
            if backbone.config != module.config.backbone:
                raise InputError(f"save_checkpoint: the networks were built for backbone "
                                 f"{module.config.backbone}, the backbone is {backbone.config}")
            sd.update({BACKBONE_PREFIX + k: v for k, v in backbone.state_dict().items()})
        obj = {"model_state_dict": sd, "wildpose_config": module.config.to_dict()}
    elif isinstance(module, MASt3RBackbone) and backbone is None:
        obj = {"model": module.state_dict(), "wildpose_config": {"backbone": asdict(module.config)}}
    else:
        raise InputError(f"save_checkpoint: cannot save a {type(module).__name__}"
                         + (" with a backbone" if backbone is not None else ""))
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


def convert_pre_release(state_dict: dict[str, Tensor], net: WildPoseNet
                        ) -> tuple[dict[str, Tensor], list[str]]:
    """A state dict in this project's earlier layout in the release's: adapters and update
    operator renamed by :data:`PRE_RELEASE_KEY_MAP`; the old mask head (another structure)
    is dropped and ``net``'s current mask-head tensors take its place.

    Returns:
        (converted state dict, dropped old mask-head keys).
    """
    sd, dropped = remap_keys(state_dict, PRE_RELEASE_KEY_MAP)
    for k, v in net.state_dict().items():
        if k.startswith("motion_mask_detector."):
            sd.setdefault(k, v)
    return sd, dropped


def _is_pre_release(state_dict: dict[str, Tensor]) -> bool:
    return any(k.startswith(("flow_adapter.", "context_adapter.", "mask_head."))
               for k in state_dict)


@dataclass
class WildPoseCheckpoint:
    """What :func:`load_wildpose_checkpoint` read."""

    net: WildPoseNet
    backbone: MASt3RBackbone | None
    """The file's ``feature_extractor.*`` MASt3R (None if it has none or it was not asked for)."""
    has_backbone: bool
    """Whether the file holds ``feature_extractor.*`` tensors."""
    report: LoadReport


def load_wildpose_checkpoint(path: str | Path, allow_partial: bool = False,
                             allow_pickle: bool = False, backbone: bool = True
                             ) -> WildPoseCheckpoint:
    """The networks of a WildPose checkpoint (release layout, or this project's earlier one,
    converted with a one-line notice), on the CPU, eval mode; with ``backbone``, also its
    ``feature_extractor.*`` MASt3R, frozen (MASt3R's prediction heads are dropped, counted
    in the report)."""
    sd, meta = read_checkpoint(path, allow_pickle)
    cfg = meta.get("wildpose_config")
    net = WildPoseNet(WildPoseConfig.from_dict(cfg) if cfg else WildPoseConfig())
    bb_sd = {k[len(BACKBONE_PREFIX):]: v for k, v in sd.items() if k.startswith(BACKBONE_PREFIX)}
    sd = {k: v for k, v in sd.items() if not k.startswith(BACKBONE_PREFIX)}
    old_mask: list[str] = []
    if _is_pre_release(sd):
        sd, old_mask = convert_pre_release(sd, net)
        log.warning("%s: this project's pre-release key layout, converted: its adapters and "
                    "update operator now compute as the release's (flow adapter output norm, "
                    "correlation / 16) and its mask head (%d tensors, another structure) is "
                    "not carried over but starts from initial weights; retrain before use",
                    path, len(old_mask))
    report = load_weights(net, sd, None, allow_partial, what=f"WildPose checkpoint {path}")
    report.dropped = old_mask
    bb = None
    if bb_sd and backbone:
        bb = MASt3RBackbone(net.config.backbone)
        load_weights(bb, bb_sd, MAST3R_KEY_MAP, allow_partial,
                     what=f"the MASt3R backbone ({BACKBONE_PREFIX}*) of {path}")
        bb = bb.eval().requires_grad_(False)
    return WildPoseCheckpoint(net.eval(), bb, bool(bb_sd), report)


def load_wildpose_net(path: str | Path, allow_partial: bool = False,
                      allow_pickle: bool = False) -> WildPoseNet:
    """The adapters, update operator and mask head of a checkpoint, on the CPU, eval mode
    (any backbone in the file is not loaded; see :func:`load_wildpose_checkpoint`)."""
    return load_wildpose_checkpoint(path, allow_partial, allow_pickle, backbone=False).net


def note_backbone_choice(backbone: str | Path, weights: str | Path) -> None:
    """Say that the separately given MASt3R checkpoint is used, not the one inside ``weights``."""
    log.warning("using the MASt3R backbone %s; the one inside %s (%s*) is not used",
                backbone, weights, BACKBONE_PREFIX)
