"""Depth-quality measures that need poses, and a simulated initialisation for tests and
benchmarks.

- :func:`temporal_consistency`: mean relative disagreement between a frame's depth and its
  neighbour's depth, the neighbour's points being carried over by (ground-truth) poses.
- :func:`simulate_ba_init`: a stand-in for the pose stage's 1/8-resolution BA disparity
  made from ground-truth depth (area-downsampled, smooth multiplicative noise, a per-frame
  scale error), for benchmarks run before or without the real pose stage.
"""

from __future__ import annotations

import cv2
import numpy as np

from wildpose.errors import InputError

__all__ = ["temporal_consistency", "simulate_ba_init", "simulate_mono_depth", "local_trajectory_scale"]


def temporal_consistency(depth: np.ndarray, c2w: np.ndarray, intrinsics,
                         valid: np.ndarray | None = None, offset: int = 1) -> float:
    """Mean of ``|z_ij - d_j(p_ij)| / d_j(p_ij)`` over pixels of frames i and j = i + offset.

    Frame i's pixels are back-projected with ``depth[i]``, moved into camera j by the poses
    and compared with ``depth[j]`` at the (nearest) pixel they land on.

    Args:
        depth: ``[N, h, w]`` (0 = missing); c2w: ``[N, 4, 4]`` (use ground truth to measure
            the depth alone); intrinsics: ``[4]`` of the maps.
        valid: optional ``[N, h, w]`` bool of pixels to use (e.g. static pixels with ground truth).
    Returns:
        the mean relative disagreement (0 = perfectly consistent).
    """
    depth = np.asarray(depth, np.float64)
    n, h, w = depth.shape
    if n <= offset:
        raise InputError(f"temporal consistency needs more than {offset} frames, got {n}")
    fx, fy, cx, cy = np.asarray(intrinsics, np.float64)
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], -1)
    w2c = np.linalg.inv(c2w)
    total, count = 0.0, 0
    for i in range(n - offset):
        j = i + offset
        m = depth[i] > 0
        if valid is not None:
            m &= valid[i]
        T = w2c[j] @ c2w[i]
        q = (rays[m] * depth[i][m][:, None]) @ T[:3, :3].T + T[:3, 3]
        z = q[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            pu = np.rint(fx * q[:, 0] / z + cx)
            pv = np.rint(fy * q[:, 1] / z + cy)
        ok = (z > 0) & (pu >= 0) & (pu <= w - 1) & (pv >= 0) & (pv <= h - 1)
        pu, pv, z = pu[ok].astype(np.int64), pv[ok].astype(np.int64), z[ok]
        dj = depth[j][pv, pu]
        keep = dj > 0
        if valid is not None:
            keep &= valid[j][pv, pu]
        total += float((np.abs(z[keep] - dj[keep]) / dj[keep]).sum())
        count += int(keep.sum())
    if count == 0:
        raise InputError("temporal consistency: no pixel of any frame lands on a valid pixel of "
                         "its neighbour")
    return total / count


def simulate_ba_init(gt_depth: np.ndarray, factor: int = 8, noise: float = 0.15,
                     smooth: float = 2.0, scale_jitter: float = 0.1, seed: int = 0) -> np.ndarray:
    """Degraded low-resolution disparity from ground-truth depth.

    Args:
        gt_depth: ``[N, H, W]`` metres, 0 = missing.
        factor: downsampling factor (8 = the tracker's maps).
        noise: std of the log-depth noise before smoothing; smooth: its Gaussian sigma in
            low-res pixels (the smoothed noise is rescaled to std ``noise``).
        scale_jitter: std of a per-frame log-scale error.
    Returns:
        ``[N, H // factor, W // factor]`` float32 disparity (> 0; holes filled from the
        nearest valid value).
    """
    from scipy import ndimage

    rng = np.random.default_rng(seed)
    n, H, W = gt_depth.shape
    h, w = H // factor, W // factor
    out = np.empty((n, h, w), np.float32)
    for i, d in enumerate(np.asarray(gt_depth, np.float32)):
        m = (d > 0).astype(np.float32)
        tot = cv2.resize(d * m, (w, h), interpolation=cv2.INTER_AREA)
        cov = cv2.resize(m, (w, h), interpolation=cv2.INTER_AREA)
        low = np.where(cov > 0.2, tot / np.maximum(cov, 1e-6), 0.0)
        if not (low > 0).any():
            raise InputError(f"ground-truth depth of frame {i} has no valid pixel")
        _, (iv, iu) = ndimage.distance_transform_edt(low <= 0, return_indices=True)
        low = low[iv, iu]
        eps = ndimage.gaussian_filter(rng.normal(0.0, 1.0, (h, w)), smooth)
        eps *= noise / max(eps.std(), 1e-9)
        low = low * np.exp(eps + rng.normal(0.0, scale_jitter))
        out[i] = 1.0 / low
    return out


def simulate_mono_depth(gt_depth: np.ndarray, seed: int = 0) -> np.ndarray:
    """A mono-depth network's output, simulated from ground-truth depth, for benchmarks of
    the depth-prior path (``--depth-prior``) where no network's weights are available.

    The ground truth at 1/2 resolution with a smooth log-depth warp of std 15 % correlated
    over a tenth of the image width (networks err in the layout more than in the local
    relief), a per-frame scale error of std 10 %, holes filled from the nearest valid
    value, brought back to full resolution (bilinear, which also softens the edges).

    Args:
        gt_depth: ``[N, H, W]`` metres, 0 = missing.
    Returns:
        ``[N, H, W]`` float32 depth (> 0), metres up to the per-frame scale error.
    """
    n, H, W = gt_depth.shape
    disp = simulate_ba_init(gt_depth, factor=2, noise=0.15, smooth=W / 20, scale_jitter=0.1,
                            seed=seed)
    return np.stack([cv2.resize(1.0 / d, (W, H), interpolation=cv2.INTER_LINEAR) for d in disp])


def local_trajectory_scale(pred_c2w: np.ndarray, ref_c2w: np.ndarray, window: int = 15) -> np.ndarray:
    """``[N]`` ratio of the reference trajectory's local path length to the prediction's,
    per frame (camera-centre path over the ``window`` frames on each side): how much a
    drifting tracker's local scale differs from the reference's, e.g. to bring the BA
    disparity of a tracked reconstruction into the scale of exact poses aligned into it.

    Args:
        pred_c2w, ref_c2w: ``[N, 4, 4]`` matched poses (same frames, same global frame).
    """
    p = np.asarray(pred_c2w, np.float64)[:, :3, 3]
    r = np.asarray(ref_c2w, np.float64)[:, :3, 3]
    if p.shape != r.shape:
        raise InputError(f"trajectories differ in length: {p.shape} vs {r.shape}")
    dp = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))]
    dr = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(r, axis=0), axis=1))]
    n = len(p)
    out = np.ones(n)
    for k in range(n):
        lo, hi = max(0, k - window), min(n - 1, k + window)
        if dp[hi] - dp[lo] > 1e-12:
            out[k] = (dr[hi] - dr[lo]) / (dp[hi] - dp[lo])
    return out
