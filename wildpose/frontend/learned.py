"""The learned frontend of WildPose behind the contracts of :mod:`wildpose.contracts`.

- :class:`LearnedUpdateOperator`: MASt3R encoder tokens -> flow / context adapters ->
  correlation pyramid -> DROID-style ConvGRU update (target, confidence, damping, upmask);
- :class:`LearnedMotionMasker`: MASt3R decoder on each new edge (i, j), batched, -> DPT
  fusion + CNN head -> M_ij in [0, 1] at 1/8 resolution (1 = static), computed once per
  edge in ``init_edges``;
- :class:`MoGe2DepthPrior`: metric depth from MoGe-2 when its package and a local checkpoint
  are present.

Both networks share one frozen backbone through :class:`MASt3RFeatures`, which encodes each
keyframe image once per number format (the operator's and the masker's ``encode`` of the
same image tensor hit its cache when they share a format; with the release's precision on
CUDA they do not). Working images are [3, H, W] in [0, 1] with H, W multiples of 8; the backbone
needs multiples of 16, so images are padded (replicated border) on the bottom / right and
the 1/8-resolution outputs cropped back to (H / 8, W / 8). Number formats on CUDA follow
:attr:`LearnedFrontendConfig.precision` (by default the release's: the operator's encoder
pass, adapters and update step under float16 autocast, the mask pairs' encoder, decoder and
mask head in float32); the CPU runs float32. Every output is float32 (or the dtype of
``coords``).

Damping is aggregated over the edges of one ``update`` call that share a source frame, as
in DROID-SLAM; the source frame is identified by ``frames_i["index"]`` (keyframe index per
edge, [E] long) when the tracker provides it, otherwise each edge is its own group.
"""

from __future__ import annotations

import importlib.util
import math
import weakref
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
import torch.utils.checkpoint
from torch import Tensor

from ..contracts import DepthPrior, EdgeUpdate, Features, MotionMasker, RigidGeometry, UpdateOperator
from ..errors import InputError, MissingInputError, MissingPackageError
from ..nets.checkpoint import (
    CheckpointMismatchError,
    load_mast3r_backbone,
    load_wildpose_checkpoint,
    note_backbone_choice,
)
from ..nets.corr import build_corr_pyramid, lookup_corr_features, lookup_corr_pyramid, pool_features
from ..nets.mast3r import MASt3RBackbone
from ..nets.model import WildPoseNet
from ..nets.update import motion_features

__all__ = ["LearnedFrontendConfig", "MASt3RFeatures", "LearnedUpdateOperator",
           "LearnedMotionMasker", "MoGe2DepthPrior", "MissingPackageError", "moge_missing",
           "learned_frontend", "build_learned_frontend", "PRECISIONS", "autocast_dtype"]

PRECISIONS = ("release", "bfloat16", "float32")
"""Choices of :attr:`LearnedFrontendConfig.precision`."""


def autocast_dtype(precision: str, device_type: str, part: str) -> torch.dtype | None:
    """The autocast dtype of one part of the networks, None for plain float32.

    ``part`` is "operator" (the encoder pass whose tokens feed the adapters, the adapters,
    the update step) or "mask" (the encoder pass, pair decoder and mask head of the motion
    masks). Off CUDA everything is float32.
    """
    if precision not in PRECISIONS:
        raise InputError(f"precision must be one of {list(PRECISIONS)}, got {precision!r}")
    if part not in ("operator", "mask"):
        raise InputError(f"autocast part must be 'operator' or 'mask', got {part!r}")
    if device_type != "cuda" or precision == "float32":
        return None
    if precision == "bfloat16":
        return torch.bfloat16
    return torch.float16 if part == "operator" else None


@dataclass
class LearnedFrontendConfig:
    """Run-time settings of the learned frontend."""

    precision: str = "release"
    """Number formats on CUDA (the CPU always runs float32). "release": as the public
    release runs, the operator (its encoder pass, adapters, update step) under float16
    autocast and the motion masks (encoder pass, decoder, mask head) in float32; "bfloat16":
    every network under bfloat16 autocast; "float32": no autocast."""
    corr: str = "volume"
    """"volume": DROID's precomputed correlation pyramid per edge (~50 MB per edge at
    384x512 in float32, half that (float16) when the operator runs under autocast);
    "features": evaluated from features at every lookup (no per-edge memory, several times
    slower lookups on a CPU; for many edges on a small machine). Both give the same values."""
    edge_chunk: int = 8
    """Edges per batch of the pair decoder + mask head (bounds peak memory)."""
    motion_clamp: float = 64.0
    """Clamp of the motion features in pixels (DROID)."""
    checkpoint: bool = False
    """Recompute the update network's activations in the backward pass instead of keeping
    them (training: the paper's 15 unrolled iterations over 24 edges at 384x512 kept
    ~1.1 GB per iteration in float32; only the inputs are kept then)."""


def _check_image(image: Tensor, who: str) -> None:
    if not isinstance(image, Tensor) or image.dim() != 3 or image.shape[0] != 3:
        raise InputError(f"{who}: `image` must be a [3, H, W] tensor, got "
                         f"{list(image.shape) if isinstance(image, Tensor) else type(image)}")
    if image.shape[1] % 8 or image.shape[2] % 8:
        raise InputError(f"{who}: image size {image.shape[1]}x{image.shape[2]} is not a "
                         f"multiple of 8")


class MASt3RFeatures:
    """A frozen backbone on a device, with a small cache of the latest encodings.

    Args:
        backbone: :class:`MASt3RBackbone` (moved to ``device``, frozen, eval mode).
        device: where the networks run.
        config: :class:`LearnedFrontendConfig` (for mixed precision).
    """

    def __init__(self, backbone: MASt3RBackbone, device: str | torch.device = "cpu",
                 config: LearnedFrontendConfig | None = None, cache_size: int = 4):
        self.config = config or LearnedFrontendConfig()
        self.device = torch.device(device)
        self.autocast_dtype("operator")  # an unknown precision is refused here, not mid-run
        self.backbone = backbone.to(self.device).eval().requires_grad_(False)
        self.cache_size = cache_size
        self._cache: list[tuple[weakref.ref, int, torch.dtype | None, Tensor]] = []

    def autocast_dtype(self, part: str) -> torch.dtype | None:
        """:func:`autocast_dtype` of ``part`` on this device."""
        return autocast_dtype(self.config.precision, self.device.type, part)

    def autocast(self, part: str):
        """Autocast context for ``part`` ("operator" or "mask"; a no-op for float32)."""
        dtype = self.autocast_dtype(part)
        return nullcontext() if dtype is None else torch.autocast(self.device.type, dtype=dtype)

    @property
    def patch(self) -> int:
        return self.backbone.config.patch_size

    def tokens(self, image: Tensor, part: str) -> Tensor:
        """Encoder tokens [enc_dim, gh, gw] (float32) of a working image [3, H, W] in [0, 1],
        padded to a multiple of the patch, encoded in ``part``'s precision; cached per image
        tensor and number format (one pass serves both parts when they share it)."""
        dtype = self.autocast_dtype(part)
        for ref, version, kind, out in self._cache:
            if ref() is image and image._version == version and kind == dtype:
                return out
        p = self.patch
        x = image.to(self.device, torch.float32)[None]
        pad_h, pad_w = -x.shape[-2] % p, -x.shape[-1] % p
        if pad_h or pad_w:
            x = F.pad(x, (0, pad_w, 0, pad_h), mode="replicate")
        gh, gw = x.shape[-2] // p, x.shape[-1] // p
        with torch.no_grad(), self.autocast(part):
            tok = self.backbone.encode(x)
        out = tok.float()[0].transpose(0, 1).reshape(-1, gh, gw)
        entry = (weakref.ref(image), image._version, dtype, out)
        self._cache = [entry] + self._cache[:self.cache_size - 1]
        return out

    def decode(self, tokens_i: Tensor, tokens_j: Tensor, levels: tuple[int, ...]) -> list[Tensor]:
        """View-1 decoder levels [E, N, C] of pairs from tokens [E, enc_dim, gh, gw]."""
        grid = tuple(tokens_i.shape[-2:])
        t1 = tokens_i.flatten(2).transpose(1, 2)
        t2 = tokens_j.flatten(2).transpose(1, 2)
        with torch.no_grad(), self.autocast("mask"):
            out1, _ = self.backbone.decode(t1, t2, grid, levels)
        return out1


def _need(frames: Features, key: str, who: str) -> Tensor:
    if key not in frames:
        raise InputError(f"{who}: the gathered frame features lack {key!r} (have "
                         f"{sorted(frames)}); were they produced by this frontend's encode?")
    return frames[key]


class LearnedUpdateOperator(UpdateOperator):
    """WildPose's update operator (see the module docstring).

    Per-frame features (``encode``): ``fmap`` [fmap_dim, h, w] correlation features,
    ``net`` [hidden, h, w] initial hidden state (tanh), ``inp`` [context, h, w] GRU input
    (ReLU). Per-edge state: ``net``, ``target`` [E, h, w, 2], ``has_target`` [E] bool and,
    with ``corr="volume"``, ``corr0..corr{L-1}`` [E, h * w, h_l, w_l]. ``update`` ignores
    ``valid`` (BA applies it), as DROID's operator does.
    """

    def __init__(self, features: MASt3RFeatures, net: WildPoseNet,
                 config: LearnedFrontendConfig | None = None):
        self.features = features
        self.net = net.to(features.device)
        self.config = config or features.config
        if self.config.corr not in ("volume", "features"):
            raise InputError(f"corr must be 'volume' or 'features', got {self.config.corr!r}")

    def encode(self, image: Tensor) -> Features:
        _check_image(image, "LearnedUpdateOperator.encode")
        h, w = image.shape[1] // 8, image.shape[2] // 8
        tok = self.features.tokens(image, "operator")[None]
        ucfg = self.net.config.update
        with self.features.autocast("operator"):
            fmap = self.net.fnet(tok)
            ctx = self.net.cnet(tok)
        fmap = fmap[0, :, :h, :w].float()
        hidden, inp = ctx[0, :, :h, :w].float().split([ucfg.hidden_dim, ucfg.context_dim])
        return {"fmap": fmap, "net": torch.tanh(hidden), "inp": torch.relu(inp)}

    def init_edges(self, frames_i: Features, frames_j: Features) -> Features:
        who = "LearnedUpdateOperator.init_edges"
        fi, fj = _need(frames_i, "fmap", who), _need(frames_j, "fmap", who)
        e, _, h, w = fi.shape
        state = {"net": _need(frames_i, "net", who),
                 "target": fi.new_zeros(e, h, w, 2),
                 "has_target": torch.zeros(e, dtype=torch.bool, device=fi.device)}
        if self.config.corr == "volume":
            pyramid = build_corr_pyramid(fi, fj, self.net.config.update.corr_levels)
            store = torch.float32
            if self.features.autocast_dtype("operator") is not None:
                store = torch.float16  # DROID and the release keep their volumes in half
            state.update({f"corr{k}": v.to(store) for k, v in enumerate(pyramid)})
        return state

    def update(self, frames_i: Features, frames_j: Features, state: Features, coords: Tensor,
               valid: Tensor) -> tuple[EdgeUpdate, Features]:
        who = "LearnedUpdateOperator.update"
        ucfg = self.net.config.update
        e, h, w = state["target"].shape[:3]
        if coords.shape != (e, h, w, 2):
            raise InputError(f"{who}: `coords` has shape {list(coords.shape)}, expected "
                             f"[{e}, {h}, {w}, 2]")
        c = coords.to(torch.float32)
        previous = torch.where(state["has_target"][:, None, None, None], state["target"], c)
        if self.config.corr == "volume":
            pyramid = [state[f"corr{k}"] for k in range(ucfg.corr_levels)]
            corr = lookup_corr_pyramid(pyramid, c, ucfg.corr_radius)
        else:
            pooled = pool_features(_need(frames_j, "fmap", who), ucfg.corr_levels)
            corr = lookup_corr_features(_need(frames_i, "fmap", who), pooled, c, ucfg.corr_radius)
        motion = motion_features(c, previous, self.config.motion_clamp)
        groups = frames_i.get("index")
        if groups is None:
            groups = torch.arange(e, device=c.device)
        args = (state["net"], _need(frames_i, "inp", who), corr, motion, groups.to(c.device))
        with self.features.autocast("operator"):
            if self.config.checkpoint and torch.is_grad_enabled():
                net, delta, weight, eta, upmask = torch.utils.checkpoint.checkpoint(
                    self.net.update, *args, use_reentrant=False)
            else:
                net, delta, weight, eta, upmask = self.net.update(*args)
        target = c + delta.float()
        new_state = dict(state, net=net.float(), target=target,
                         has_target=torch.ones_like(state["has_target"]))
        out = EdgeUpdate(target=target.to(coords.dtype), weight=weight.to(coords.dtype),
                         damping=eta.to(coords.dtype), upmask=upmask.float())
        return out, new_state


class LearnedMotionMasker(MotionMasker):
    """WildPose's motion-mask detector (see the module docstring).

    Per-frame features: ``mast3r_tokens`` [enc_dim, gh, gw] (the cached encoder tokens) and
    ``image_hw`` [2] (the working image size).
    Per-edge state: ``mask`` [E, h, w], sigmoid of the head's logits (1 = static).
    """

    def __init__(self, features: MASt3RFeatures, net: WildPoseNet,
                 config: LearnedFrontendConfig | None = None):
        self.features = features
        self.net = net.to(features.device)
        self.config = config or features.config

    def encode(self, image: Tensor) -> Features:
        _check_image(image, "LearnedMotionMasker.encode")
        # The image size (not the image) is kept: the mask head's output is cropped to it.
        return {"mast3r_tokens": self.features.tokens(image, "mask"),
                "image_hw": torch.tensor(image.shape[-2:])}

    def init_edges(self, frames_i: Features, frames_j: Features) -> Features:
        who = "LearnedMotionMasker.init_edges"
        ti, tj = _need(frames_i, "mast3r_tokens", who), _need(frames_j, "mast3r_tokens", who)
        size = _need(frames_i, "image_hw", who)[0]
        h, w = int(size[0]) // 8, int(size[1]) // 8
        grid = tuple(ti.shape[-2:])
        levels = self.net.config.mask.levels
        masks = []
        for s in range(0, ti.shape[0], max(1, self.config.edge_chunk)):
            sl = slice(s, s + self.config.edge_chunk)
            tokens = self.features.decode(ti[sl], tj[sl], levels)
            with self.features.autocast("mask"):
                logits = self.net.motion_mask_detector(tokens, grid)
            masks.append(torch.sigmoid(logits[:, 0, :h, :w].float()))
        if not masks:
            return {"mask": ti.new_zeros(0, h, w)}
        return {"mask": torch.cat(masks)}

    def mask(self, frames_i: Features, frames_j: Features, state: Features, update: EdgeUpdate,
             coords: Tensor, valid: Tensor, geometry: RigidGeometry | None = None) -> Tensor:
        return _need(state, "mask", "LearnedMotionMasker.mask").to(coords.dtype)


def learned_frontend(backbone: MASt3RBackbone, net: WildPoseNet, device: str | torch.device = "cpu",
                     config: LearnedFrontendConfig | None = None
                     ) -> tuple[LearnedUpdateOperator, LearnedMotionMasker]:
    """Operator and masker sharing one backbone, from modules."""
    if net.config.backbone != backbone.config:
        raise CheckpointMismatchError(
            f"the WildPose networks were built for backbone {net.config.backbone}, the "
            f"backbone is {backbone.config}")
    cfg = config or LearnedFrontendConfig()
    features = MASt3RFeatures(backbone, device, cfg)
    return LearnedUpdateOperator(features, net, cfg), LearnedMotionMasker(features, net, cfg)


def build_learned_frontend(weights: str | Path, backbone: str | Path | None = None,
                           device: str | torch.device = "cpu",
                           config: LearnedFrontendConfig | None = None,
                           allow_partial: bool = False, allow_pickle: bool = False
                           ) -> tuple[LearnedUpdateOperator, LearnedMotionMasker]:
    """Operator and masker from checkpoint files: ``weights`` (``wildpose_v0.pth`` or one
    written by :func:`wildpose.nets.save_checkpoint`) and the MASt3R backbone: ``backbone``
    (``MASt3R_ViTLarge_BaseDecoder_512_catmlpdpt_metric.pth``) when given, which then
    replaces any ``feature_extractor.*`` backbone in ``weights`` (a notice says so), else
    the one in ``weights``. Loads are strict unless ``allow_partial``; ``allow_pickle``
    permits full unpickling of files that are not plain weights (only for trusted files; see
    :mod:`wildpose.nets.checkpoint`).

    Raises:
        MissingInputError: no ``backbone`` and ``weights`` holds none.
    """
    ck = load_wildpose_checkpoint(weights, allow_partial=allow_partial, allow_pickle=allow_pickle,
                                  backbone=backbone is None)
    if backbone is not None:
        if ck.has_backbone:
            note_backbone_choice(backbone, weights)
        bb = load_mast3r_backbone(backbone, allow_partial=allow_partial, allow_pickle=allow_pickle)
    elif ck.backbone is None:
        raise MissingInputError(f"{weights} holds no MASt3R backbone (feature_extractor.*): "
                                f"give the MASt3R checkpoint as well (--backbone)")
    else:
        bb = ck.backbone
    return learned_frontend(bb, ck.net, device, config)


def moge_missing(checkpoint: str | Path | None) -> list[str]:
    """What the MoGe-2 depth prior lacks here (empty when it can run)."""
    missing = []
    if importlib.util.find_spec("moge") is None:
        missing.append("the `moge` Python package (MoGe-2, from Microsoft's MoGe repository; "
                       "install it with pip)")
    if checkpoint is None:
        missing.append("a local MoGe-2 checkpoint file (e.g. moge-2-vitl model.pt)")
    elif not Path(checkpoint).is_file():
        missing.append(f"the MoGe-2 checkpoint file {checkpoint}")
    return missing


class MoGe2DepthPrior(DepthPrior):
    """Metric depth of each keyframe from MoGe-2 (paper: initialises new keyframes'
    disparity and enters BA as the prior).

    Args:
        checkpoint: local MoGe-2 checkpoint (``model.pt``); nothing is downloaded.
        intrinsics: optional (fx, fy, cx, cy) of the working images; fx fixes MoGe's
            horizontal field of view (otherwise MoGe estimates it).
        device: where MoGe runs.
        resolution_level: MoGe's 0-9 token budget (9 = most tokens).
        use_fp16: MoGe's mixed precision (default: on CUDA only).

    Raises:
        MissingPackageError: the ``moge`` package is not installed (the message also names a
            missing checkpoint).
        MissingInputError: the checkpoint file does not exist.
    """

    def __init__(self, checkpoint: str | Path | None, intrinsics=None,
                 device: str | torch.device = "cpu", resolution_level: int = 9,
                 use_fp16: bool | None = None):
        missing = moge_missing(checkpoint)
        if missing:
            msg = "MoGe-2 depth prior unavailable: missing " + "; ".join(missing)
            if importlib.util.find_spec("moge") is None:
                raise MissingPackageError(msg)
            raise MissingInputError(msg)
        from moge.model.v2 import MoGeModel

        self.device = torch.device(device)
        self.model = MoGeModel.from_pretrained(str(checkpoint)).to(self.device).eval()
        self.fx = None if intrinsics is None else float(intrinsics[0])
        self.resolution_level = resolution_level
        self.use_fp16 = self.device.type == "cuda" if use_fp16 is None else use_fp16

    def depth(self, frame_index: int, image: Tensor) -> Tensor | None:
        _check_image(image, "MoGe2DepthPrior.depth")
        fov_x = None
        if self.fx is not None:
            fov_x = math.degrees(2.0 * math.atan(image.shape[-1] / (2.0 * self.fx)))
        out = self.model.infer(image.to(self.device, torch.float32), fov_x=fov_x,
                               resolution_level=self.resolution_level, use_fp16=self.use_fp16)
        d = out["depth"].float()
        d = torch.where(torch.isfinite(d) & (d > 0), d, torch.zeros_like(d))
        return d.to(image.device)
