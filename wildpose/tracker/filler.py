"""Trajectory filler: a pose and a static-probability map for every input frame.

Each non-keyframe starts from the SE3 interpolation of its neighbouring keyframes (by
timestamp; past the last keyframe, the last two keyframes' motion continued) and is
refined by motion-only BA on edges from those keyframes, whose disparities are known. The
refined pose is kept only where it agrees at least as well as the interpolation with each
of those keyframes' images (median grey difference of the keyframe's cells where they land
in the frame): flows from keyframes many frames away, or a keyframe with wrong geometry,
can pull a good interpolation off, and such a pose fits one keyframe at the other's
expense. The edges' motion masks at the kept poses, splatted to the frame where the
observed flow lands, give its static probability.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from ..ba import BAConfig, bundle_adjust
from ..contracts import MotionMasker, UpdateOperator
from ..frontend.features import encode_frame, image_tensor
from ..geometry.lie import se3_exp, se3_inv, se3_log, se3_mul, se3_to_matrix
from ..geometry.projective import pixel_grid, projective_transform
from ..io.diskmaps import DiskMaps
from .config import FillerConfig
from .factors import rigid_geometry
from .keyframes import KeyframeStore


def interpolate_pose(p0: Tensor, p1: Tensor, alpha: Tensor) -> Tensor:
    """SE3 [B, 7] on the geodesic from p0 to p1 (both [B, 7]) at fractions alpha [B]."""
    delta = se3_log(se3_mul(p1, se3_inv(p0)))
    return se3_mul(se3_exp(alpha[:, None] * delta), p0)


def splat_dynamic(masks: Tensor, targets: Tensor, h: int, w: int, frame: Tensor, n: int) -> Tensor:
    """Static probability [n, h, w] of target frames from edge masks [E, h, w] (1 = static)
    of the source pixels, moved to where their observed flow ``targets`` [E, h, w, 2] lands
    in target frame ``frame[e]``; a cell takes the most dynamic value landing on it."""
    u = targets[..., 0].round().long()
    v = targets[..., 1].round().long()
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    flat = (frame[:, None, None] * (h * w) + v.clamp(0, h - 1) * w + u.clamp(0, w - 1))[inside]
    dyn = torch.zeros(n * h * w).scatter_reduce(0, flat, (1 - masks)[inside], "amax")
    dyn = dyn.reshape(n, 1, h, w)
    # Forward splatting leaves holes inside moving regions: close them.
    dyn = -F.max_pool2d(-F.max_pool2d(dyn, 3, 1, 1), 3, 1, 1)
    return 1 - dyn[:, 0]


def photometric_error(thumb_i: Tensor, thumb_j: Tensor, coords: Tensor, valid: Tensor,
                      min_overlap: float = 0.1) -> Tensor:
    """Median absolute grey difference [E] between the 1/8-res cells of frame i and where
    they land in frame j (``coords`` [E, h, w, 2] in 1/8-res pixels, ``valid`` [E, h, w]),
    on quarter-resolution grey thumbnails [E, h4, w4] uint8; inf where under ``min_overlap``
    of the cells land inside frame j."""
    gi, gj = thumb_i.float()[:, None] / 255, thumb_j.float()[:, None] / 255
    h4, w4 = gi.shape[-2:]
    h, w = coords.shape[1:3]
    grid = pixel_grid(h, w).to(coords)[None].expand_as(coords)

    def at(img, xy8):  # bilinear samples at 1/8-res coordinates (pixel centres: x4 = 2 x8 + 0.5)
        x4 = 2 * xy8 + 0.5
        norm = torch.stack([(x4[..., 0] + 0.5) / w4, (x4[..., 1] + 0.5) / h4], -1) * 2 - 1
        return F.grid_sample(img, norm, mode="bilinear", padding_mode="zeros", align_corners=False)[:, 0]

    x4 = 2 * coords + 0.5
    inside = valid & (x4[..., 0] >= 0) & (x4[..., 0] <= w4 - 1) & (x4[..., 1] >= 0) & (x4[..., 1] <= h4 - 1)
    diff = (at(gi, grid) - at(gj, coords)).abs()
    diff = torch.where(inside, diff, torch.full_like(diff, float("nan"))).flatten(1)
    err = torch.nanmedian(diff, dim=1).values
    enough = inside.flatten(1).float().mean(1) >= min_overlap
    return torch.where(enough & torch.isfinite(err), err, torch.full_like(err, float("inf")))


def keeps_refinement(err_interpolated: Tensor, err_refined: Tensor, frame: Tensor, n: int) -> Tensor:
    """[n] bool: frame f keeps its refined pose when none of its edges (``frame`` [E] in
    0..n-1) has a larger photometric error [E] at the refined pose than at the
    interpolated one: a pose that fits one keyframe better at another's expense is not kept."""
    worse = (err_refined > err_interpolated).to(torch.float32)
    return torch.zeros(n).index_add_(0, frame, worse) == 0


@dataclass
class Filled:
    """The filler's output, in the order of the tracked frames."""

    c2w: np.ndarray  # [N, 4, 4]
    static_prob: DiskMaps  # [N, h, w], on disk so that memory does not grow with N
    refined: int | None = None  # frames that kept the refined pose (None: no refinement ran)
    interpolated: int | None = None  # frames that kept the interpolated one


def fill_trajectory(store: KeyframeStore, operator: UpdateOperator, masker: MotionMasker,
                    edges, frames: list[tuple[int, float]], frames_again, static: bool,
                    config: FillerConfig, ba: BAConfig, use_masks: bool) -> Filled:
    """Poses and static probabilities of every tracked frame (``frames``: (input index,
    timestamp) in tracking order). ``edges`` is the final graph (ii, jj, masks) or None;
    ``frames_again`` iterates over the same frames once more as (frame_index, timestamp,
    working image); ``static``: the camera never moved (every pose is the identity)."""
    h, w = store.h, store.w
    n_all = len(frames)
    order = {f: k for k, (f, _) in enumerate(frames)}
    c2w = np.tile(np.eye(4), (n_all, 1, 1))
    static_prob = DiskMaps(n_all, h, w, fill=1.0)
    out = Filled(c2w, static_prob)
    if static or len(store) == 0:
        return out

    kf_frames = np.array(store.frame_index)
    kf_ts = np.array(store.timestamp)
    kf_c2w = se3_to_matrix(se3_inv(store.poses)).double().numpy()
    kf_static = _keyframe_static(store, edges, masker)
    for k, f in enumerate(kf_frames):
        c2w[order[f]] = kf_c2w[k]
        static_prob[order[f]] = kf_static[k]

    def fill(batch):
        _fill_batch(store, operator, masker, batch, kf_frames, kf_ts, order, out, config, ba, use_masks)

    kf_set = set(kf_frames.tolist())
    batch = []
    for frame_index, timestamp, image in frames_again:
        if frame_index in kf_set or frame_index not in order:
            continue
        batch.append((frame_index, timestamp, image))
        if len(batch) == config.batch:
            fill(batch)
            batch = []
    if batch:
        fill(batch)
    return out


def _keyframe_static(store: KeyframeStore, edges, masker: MotionMasker) -> np.ndarray:
    """Per keyframe, the most static of its out-edges' final motion masks (as
    ``masker.moving`` states them; 1 where it has none)."""
    n = len(store)
    out = np.ones((n, store.h, store.w), dtype=np.float32)
    if edges is None or edges[2] is None:
        return out
    ii, _, masks = edges
    masks = masker.moving(store.edge_features(ii), masks)
    # A keyframe pixel is static if one of its edges explains it rigidly: the others may
    # see it occluded or leaving the view, where the flow has nothing to match.
    best = torch.full((n, store.h, store.w), -1.0).scatter_reduce(
        0, ii[:, None, None].expand_as(masks), masks.float(), "amax")
    has = torch.zeros(n, dtype=torch.bool).index_fill(0, ii, True)
    out[has.numpy()] = best[has].numpy()
    return out


def _fill_batch(store, operator, masker, batch, kf_frames, kf_ts, order, out: Filled,
                cfg: FillerConfig, ba: BAConfig, use_masks: bool):
    nk = len(store)
    h, w = store.h, store.w
    # Neighbouring keyframes of each frame (by input index).
    nb = []
    for f, t, _ in batch:
        k1 = int(np.searchsorted(kf_frames, f))
        nb.append([k for k in (k1 - 1, k1) if 0 <= k < nk])
    used = sorted({k for ks in nb for k in ks})
    loc = {k: a for a, k in enumerate(used)}
    nu, nbatch = len(used), len(batch)

    # Initial poses: interpolation between the neighbours by timestamp; past the last
    # keyframe, the last two keyframes' motion continued.
    ends = [ks if len(ks) == 2 or nk < 2 else [nk - 2, nk - 1] for ks in nb]
    p0 = torch.stack([store.poses[ks[0]] for ks in ends])
    p1 = torch.stack([store.poses[ks[-1]] for ks in ends])
    alpha = []
    for (f, t, _), ks in zip(batch, ends):
        t0, t1 = kf_ts[ks[0]], kf_ts[ks[-1]]
        alpha.append(0.0 if t1 == t0 else float(max((t - t0) / (t1 - t0), 0)))
    init = interpolate_pose(p0, p1, torch.tensor(alpha, dtype=p0.dtype))
    poses = torch.cat([store.poses[used], init])
    disps = torch.cat([store.disps[used], torch.ones(nbatch, h, w)])

    feats = [encode_frame(operator, masker, image_tensor(img), f) for f, _, img in batch]
    src = [k for ks in nb for k in ks]
    dst = [b for b, ks in enumerate(nb) for _ in ks]
    fi = {name: torch.stack([store.features[name][k] for k in src]) for name in store.features}
    fj = {name: torch.stack([feats[b][name] for b in dst]) for name in feats[0]}
    ii = torch.tensor([loc[k] for k in src])
    jj = torch.tensor(dst) + nu
    op = operator.init_edges(fi, fj)
    mk = masker.init_edges(fi, fj)

    def error():  # per edge, of the current poses
        proj = projective_transform(poses, disps, store.intrinsics, ii, jj)
        return photometric_error(fi["thumb"], fj["thumb"], proj.coords, proj.valid, cfg.min_overlap)

    def update():
        proj = projective_transform(poses, disps, store.intrinsics, ii, jj)
        upd, state = operator.update(fi, fj, op, proj.coords, proj.valid)
        geo = rigid_geometry(poses, disps, store.intrinsics, ii, jj) if masker.uses_geometry else None
        masks = (masker.mask(fi, fj, mk, upd, proj.coords, proj.valid, geo) if use_masks
                 else torch.ones_like(upd.weight[..., 0]))
        return upd, state, masks

    err_interpolated = error() if cfg.iters else None
    for _ in range(cfg.iters):
        upd, op, masks = update()
        poses, _ = bundle_adjust(poses, disps, store.intrinsics, upd.target,
                                 upd.weight * masker.ba_weight(masks)[..., None],
                                 torch.ones_like(disps), ii, jj, t0=nu, motion_only=True,
                                 config=ba)
    if cfg.iters:
        # The refinement stays only where it brought no keyframe's pixels further from
        # what the frame shows (see keeps_refinement).
        refined = keeps_refinement(err_interpolated, error(), jj - nu, nbatch)
        poses = torch.cat([poses[:nu], torch.where(refined[:, None], poses[nu:], init)])
        out.refined = (out.refined or 0) + int(refined.sum())
        out.interpolated = (out.interpolated or 0) + int((~refined).sum())
    # The masks of the poses kept.
    upd, op, masks = update()
    probs = splat_dynamic(masker.moving(fi, masks), upd.target, h, w, jj - nu, nbatch)
    mats = se3_to_matrix(se3_inv(poses[nu:])).double().numpy()
    for b, (f, _, _) in enumerate(batch):
        out.c2w[order[f]] = mats[b]
        out.static_prob[order[f]] = probs[b].numpy()
