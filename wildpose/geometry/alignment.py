"""Trajectory alignment: timestamp association and the Umeyama similarity that puts a
predicted camera path onto a reference one.

Poses are camera-to-world ``[N, 4, 4]`` float64 (OpenCV camera axes); alignments use the
camera centres (the translation column of c2w). ``sim3`` corrects the scale (the monocular
SLAM standard), ``se3`` is rigid, ``none`` leaves the prediction as it is.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from wildpose.errors import InputError

__all__ = ["Alignment", "MIN_SPREAD", "associate", "umeyama", "check_pose_pair", "align_trajectory"]

Alignment = Literal["sim3", "se3", "none"]

# Below this spread (metres, RMS distance to the centroid) a trajectory is treated as static:
# the rotation and scale of an alignment are then undetermined.
MIN_SPREAD = 1e-9


def associate(t_query: np.ndarray, t_ref: np.ndarray, max_gap: float) -> tuple[np.ndarray, np.ndarray]:
    """Match each query timestamp to the nearest reference timestamp within ``max_gap``.

    Args:
        t_query: ``[N]`` seconds.
        t_ref: ``[M]`` seconds, any order.
        max_gap: largest accepted ``|t_query - t_ref|`` in seconds.
    Returns:
        ``(iq, ir)`` int arrays of equal length: ``t_query[iq]`` matches ``t_ref[ir]``.
        Query stamps with no reference within ``max_gap`` are dropped.
    """
    t_query = np.asarray(t_query, dtype=np.float64).reshape(-1)
    t_ref = np.asarray(t_ref, dtype=np.float64).reshape(-1)
    if len(t_ref) == 0 or len(t_query) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    order = np.argsort(t_ref, kind="stable")
    ts = t_ref[order]
    hi = np.searchsorted(ts, t_query).clip(0, len(ts) - 1)
    lo = (hi - 1).clip(0)
    pick = np.where(np.abs(ts[lo] - t_query) <= np.abs(ts[hi] - t_query), lo, hi)
    keep = np.abs(ts[pick] - t_query) <= max_gap
    return np.nonzero(keep)[0], order[pick[keep]]


def _spread(x: np.ndarray) -> float:
    return float(np.sqrt(((x - x.mean(0)) ** 2).sum(1).mean()))


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = True) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares similarity ``dst ~ s R src + t`` (Umeyama 1991).

    Args:
        src: ``[N, 3]`` points (prediction).
        dst: ``[N, 3]`` points (ground truth).
        with_scale: estimate ``s`` (else ``s = 1``).
    Returns:
        ``R [3, 3]``, ``t [3]``, ``s``.
    Raises:
        InputError: fewer than 2 points, NaNs, or either point set has no spread (a static
            trajectory), for which rotation and scale are undetermined.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise InputError(f"umeyama: point sets must both be [N, 3], got {src.shape} and {dst.shape}")
    if len(src) < 2:
        raise InputError(f"umeyama: need at least 2 matched poses to align, got {len(src)}")
    if not (np.isfinite(src).all() and np.isfinite(dst).all()):
        raise InputError("umeyama: positions contain NaN/inf")
    for name, x in (("ground-truth", dst), ("predicted", src)):
        if _spread(x) < MIN_SPREAD:
            raise InputError(f"the {name} trajectory is degenerate (static: all {len(x)} camera "
                             f"centres coincide), so a {'Sim(3)' if with_scale else 'SE(3)'} "
                             "alignment is undefined; evaluate it with alignment='none'")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    u, d, vt = np.linalg.svd(cov)
    sign = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[2, 2] = -1.0
    r = u @ sign @ vt
    s = float(np.trace(np.diag(d) @ sign) / (xs ** 2).sum(1).mean()) if with_scale else 1.0
    return r, mu_d - s * r @ mu_s, s


def check_pose_pair(pred_c2w: np.ndarray, gt_c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Both pose sets as float64 ``[N, 4, 4]`` of one length, or an InputError naming the shapes."""
    pred_c2w = np.asarray(pred_c2w, dtype=np.float64)
    gt_c2w = np.asarray(gt_c2w, dtype=np.float64)
    if pred_c2w.shape != gt_c2w.shape or pred_c2w.ndim != 3 or pred_c2w.shape[1:] != (4, 4):
        raise InputError(f"prediction and ground truth must both be [N, 4, 4] with the same N; got "
                         f"{pred_c2w.shape} and {gt_c2w.shape} (associate them by timestamp first)")
    return pred_c2w, gt_c2w


def align_trajectory(pred_c2w: np.ndarray, gt_c2w: np.ndarray, alignment: Alignment = "sim3"
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Align predicted poses onto the ground truth using camera centres.

    Returns:
        ``aligned [N, 4, 4]`` (rotation ``R R_i``, centre ``s R c_i + t``), ``R [3, 3]``,
        ``t [3]``, ``s``.
    """
    pred_c2w, gt_c2w = check_pose_pair(pred_c2w, gt_c2w)
    if alignment == "none":
        r, t, s = np.eye(3), np.zeros(3), 1.0
    elif alignment in ("sim3", "se3"):
        r, t, s = umeyama(pred_c2w[:, :3, 3], gt_c2w[:, :3, 3], with_scale=alignment == "sim3")
    else:
        raise InputError(f"unknown alignment {alignment!r}; use 'sim3', 'se3' or 'none'")
    out = pred_c2w.copy()
    out[:, :3, :3] = r @ pred_c2w[:, :3, :3]
    out[:, :3, 3] = s * pred_c2w[:, :3, 3] @ r.T + t
    return out, r, t, s
