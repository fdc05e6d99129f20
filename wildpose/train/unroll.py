"""The training forward pass: the operator (and in the last stage the motion-mask detector)
unrolled with the differentiable BA on one clip's frame graph, as DROID-SLAM trains.

Each of the ``iters`` iterations starts from the previous poses and disparities with their
gradient cut (only the operator's recurrent state carries gradient across iterations),
asks the operator for targets and confidence at the current induced coordinates, weights
the confidence by the motion masks, and takes ``ba.iterations`` Gauss-Newton steps with
the first ``fixed`` poses held at the ground truth (gauge and scale).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor

from ..ba import BAConfig, bundle_adjust
from ..contracts import MotionMasker, UpdateOperator
from ..geometry.projective import projective_transform
from ..tracker.edges import frame_distance
from .clips import Clip
from .config import GraphConfig

__all__ = ["clip_graph", "Unrolled", "unroll", "MASK_MODES"]

MASK_MODES = ("none", "annotated", "predicted")
"""What multiplies the BA confidence: nothing (static pre-training), the annotated masks
(stage 2), or the detector's masks (stage 3)."""


def clip_graph(clip: Clip, config: GraphConfig | None = None) -> tuple[Tensor, Tensor]:
    """Directed edges (ii, jj) [E] of the clip, both directions of every pair, on the
    clip's device."""
    cfg = config or GraphConfig()
    t = clip.poses.shape[0]
    pairs = [(i, j) for i in range(t) for j in range(i + 1, t)]
    near = [p for p in pairs if p[1] - p[0] <= cfg.radius]
    far = [p for p in pairs if p[1] - p[0] > cfg.radius]
    if far:
        ii = torch.tensor([p[0] for p in far], device=clip.poses.device)
        jj = torch.tensor([p[1] for p in far], device=clip.poses.device)
        dist = frame_distance(clip.poses, clip.disps, clip.intrinsics, ii, jj)
        for k in torch.argsort(dist).tolist():
            if 2 * len(near) >= cfg.max_edges or float(dist[k]) > cfg.thresh:
                break
            near.append(far[k])
    near = near[:max(1, cfg.max_edges // 2)]
    dev = clip.poses.device
    ii = torch.tensor([a for i, j in near for a in (i, j)], device=dev)
    jj = torch.tensor([b for i, j in near for b in (j, i)], device=dev)
    return ii, jj


@dataclass
class Unrolled:
    """Per-iteration outputs of :func:`unroll` (lists of length ``iters``).

    poses [T, 7], disps [T, h, w]; targets, coords [E, h, w, 2] (coords induced after the
    iteration's BA) with valid [E, h, w]; masks [E, h, w] (predicted mode only, else empty).
    """

    poses: list[Tensor] = field(default_factory=list)
    disps: list[Tensor] = field(default_factory=list)
    targets: list[Tensor] = field(default_factory=list)
    coords: list[Tensor] = field(default_factory=list)
    valid: list[Tensor] = field(default_factory=list)
    masks: list[Tensor] = field(default_factory=list)


def _gather(per_frame: list[dict], idx: Tensor) -> dict:
    return {k: torch.stack([per_frame[i][k] for i in idx.tolist()]) for k in per_frame[0]}


def unroll(operator: UpdateOperator, masker: MotionMasker, clip: Clip, ii: Tensor, jj: Tensor,
           iters: int, mask_mode: str = "none", fixed: int = 2,
           ba: BAConfig | None = None) -> Unrolled:
    """Run ``iters`` operator + BA iterations on ``clip`` over edges (ii, jj).

    The poses start as DROID-SLAM's training does: frame 0 at the ground truth, every other
    frame at frame 1's ground-truth pose; disparities start at 1. ``fixed`` (>= 1) poses
    are held (two fix the scale, as the metric ground truth needs).
    """
    if mask_mode not in MASK_MODES:
        raise ValueError(f"mask_mode must be one of {MASK_MODES}, got {mask_mode!r}")
    ba = ba or BAConfig(iterations=2)
    t, h, w = clip.disps.shape
    dev = clip.images.device
    ii, jj = ii.to(dev), jj.to(dev)
    per_frame = []
    for k, im in enumerate(clip.images):
        f = dict(operator.encode(im), **masker.encode(im))
        f["frame_index"] = torch.tensor(k, device=dev)
        per_frame.append(f)
    fi, fj = _gather(per_frame, ii), _gather(per_frame, jj)
    fi["index"] = ii
    state, mstate = operator.init_edges(fi, fj), masker.init_edges(fi, fj)
    poses = clip.poses[1:2].expand(t, 7).clone()
    poses[0] = clip.poses[0]
    disps = clip.disps.new_ones(t, h, w)
    gt_static = clip.static[ii, jj]
    counts = torch.bincount(ii, minlength=t).clamp(min=1).to(disps.dtype)
    out = Unrolled()
    for _ in range(iters):
        poses, disps = poses.detach(), disps.detach()
        proj = projective_transform(poses, disps, clip.intrinsics, ii, jj)
        upd, state = operator.update(fi, fj, state, proj.coords, proj.valid)
        weight = upd.weight
        if mask_mode == "annotated":
            weight = weight * gt_static[..., None]
        elif mask_mode == "predicted":
            m = masker.mask(fi, fj, mstate, upd, proj.coords, proj.valid)
            out.masks.append(m)
            weight = weight * masker.ba_weight(m)[..., None]
        # The operator's damping is per source frame (equal on its edges): one map per frame.
        eta = disps.new_zeros(t, h, w).index_add(0, ii, upd.damping) / counts[:, None, None]
        poses, disps = bundle_adjust(poses, disps, clip.intrinsics, upd.target, weight, eta,
                                     ii, jj, t0=fixed, config=ba)
        after = projective_transform(poses, disps, clip.intrinsics, ii, jj)
        out.poses.append(poses)
        out.disps.append(disps)
        out.targets.append(upd.target)
        out.coords.append(after.coords)
        out.valid.append(after.valid)
    return out
