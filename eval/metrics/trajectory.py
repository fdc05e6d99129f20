"""Trajectory metrics: timestamp association, Umeyama alignment, ATE and RPE.

All poses are camera-to-world ``[N, 4, 4]`` float64 (OpenCV camera axes). ATE compares
camera centres (the translation column of c2w) after aligning the prediction onto the
ground truth with a similarity (``sim3``, scale corrected, the monocular SLAM standard), a
rigid transform (``se3``) or nothing (``none``). These definitions match evo's
``evo_ape tum --align [--correct_scale]`` and ``evo_rpe`` (translation / angle parts).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from wildpose.errors import InputError
from wildpose.geometry.alignment import MIN_SPREAD, Alignment, align_trajectory, associate, check_pose_pair, umeyama

__all__ = [
    "Alignment",
    "AteResult",
    "DriftWindow",
    "RpeResult",
    "associate",
    "align_trajectory",
    "ate",
    "ate_scale_normalised",
    "drift_profile",
    "rpe",
    "umeyama",
]



@dataclass
class AteResult:
    """Absolute trajectory error.

    Attributes:
        rmse, mean, median, max: statistics of ``errors`` (units of the ground truth).
        errors: ``[N]`` per-pose distance between aligned predicted and true camera centres.
        aligned_c2w: ``[N, 4, 4]`` the aligned prediction.
        scale: alignment scale (1 for se3 / none).
        gt_scale: factor the ground truth was divided by before alignment (Sintel), else 1.
    """

    rmse: float
    mean: float
    median: float
    max: float
    errors: np.ndarray
    aligned_c2w: np.ndarray
    scale: float
    gt_scale: float = 1.0


def ate(pred_c2w: np.ndarray, gt_c2w: np.ndarray, alignment: Alignment = "sim3") -> AteResult:
    """ATE of matched poses ``pred_c2w[i] <-> gt_c2w[i]`` (both ``[N, 4, 4]``)."""
    aligned, _, _, s = align_trajectory(pred_c2w, gt_c2w, alignment)
    err = np.linalg.norm(aligned[:, :3, 3] - np.asarray(gt_c2w)[:, :3, 3], axis=1)
    return AteResult(float(np.sqrt((err ** 2).mean())), float(err.mean()), float(np.median(err)),
                     float(err.max()), err, aligned, s)


def ate_scale_normalised(pred_c2w: np.ndarray, gt_c2w: np.ndarray) -> AteResult:
    """Scale-normalised ATE used for Sintel (MegaSaM / CasualSAM protocol).

    The ground truth is divided by the distance between its first and last camera centres,
    then the prediction is Sim(3)-aligned to it; errors are in those normalised units.
    """
    pred_c2w, gt_c2w = check_pose_pair(pred_c2w, gt_c2w)
    norm = float(np.linalg.norm(gt_c2w[-1, :3, 3] - gt_c2w[0, :3, 3]))
    if not norm > MIN_SPREAD:
        raise InputError("scale-normalised ATE: the ground-truth trajectory starts and ends at the "
                         "same camera centre, so its normalising length is zero")
    gt = gt_c2w.copy()
    gt[:, :3, 3] /= norm
    res = ate(pred_c2w, gt, "sim3")
    res.gt_scale = norm
    return res


@dataclass
class RpeResult:
    """Relative pose error over pose pairs ``(i, i + delta)``.

    Attributes:
        trans_rmse: RMSE of the translation part of ``(Q_i^-1 Q_j)^-1 (P_i^-1 P_j)``.
        rot_rmse_deg: RMSE of its rotation angle, degrees.
        trans_errors, rot_errors_deg: ``[N - delta]`` per-pair values.
    """

    trans_rmse: float
    rot_rmse_deg: float
    trans_errors: np.ndarray
    rot_errors_deg: np.ndarray


def rpe(pred_c2w: np.ndarray, gt_c2w: np.ndarray, delta: int = 1, alignment: Alignment = "sim3") -> RpeResult:
    """RPE between consecutive matched poses (``delta`` apart in the matched list).

    The alignment only matters through its scale (relative poses are invariant to a global
    rigid transform); with ``sim3`` the prediction's translations are rescaled first.
    """
    pred_c2w, gt_c2w = check_pose_pair(pred_c2w, gt_c2w)
    if delta < 1 or len(pred_c2w) <= delta:
        raise InputError(f"rpe: need more than delta={delta} matched poses, got {len(pred_c2w)}")
    pred = align_trajectory(pred_c2w, gt_c2w, alignment)[0]
    rel_p = np.linalg.inv(pred[:-delta]) @ pred[delta:]
    rel_q = np.linalg.inv(gt_c2w[:-delta]) @ gt_c2w[delta:]
    e = np.linalg.inv(rel_q) @ rel_p
    te = np.linalg.norm(e[:, :3, 3], axis=1)
    cos = np.clip((np.trace(e[:, :3, :3], axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    re = np.degrees(np.arccos(cos))
    return RpeResult(float(np.sqrt((te ** 2).mean())), float(np.sqrt((re ** 2).mean())), te, re)


@dataclass
class DriftWindow:
    """How a trajectory goes wrong over poses ``first..last`` (positions in the matched list).

    Attributes:
        length_ratio: predicted path length (after the whole trajectory's Sim(3) scale)
            over the true one: 1 where the local scale is right, its changes from window to
            window are the scale drift.
        rot_err_mean_deg, rot_err_max_deg: relative-rotation error of the steps (RPE over
            consecutive poses, rotation part).
        direction_err_median_deg: median angle between the predicted and the true step
            translation in the first camera's frame (steps shorter than ``min_step`` in the
            ground truth are left out; NaN when all are).
    """

    first: int
    last: int
    length_ratio: float
    rot_err_mean_deg: float
    rot_err_max_deg: float
    direction_err_median_deg: float


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angles [N] between the rows of a and b [N, 3]."""
    cos = (a * b).sum(1) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-300)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def drift_profile(pred_c2w: np.ndarray, gt_c2w: np.ndarray, window: int = 10,
                  min_step: float = 1e-3) -> list[DriftWindow]:
    """Local scale, rotation and direction errors of consecutive ``window``-step windows.

    ATE after one alignment mixes where a trajectory went wrong with how; this says which
    windows lose the scale (``length_ratio``), the rotation or the direction of travel, e.g.
    a warm-up in the wrong basin (direction 90 degrees off from its start) against scale
    drift at a blurred turn (ratio steps from one window to the next).
    """
    pred_c2w, gt_c2w = check_pose_pair(pred_c2w, gt_c2w)
    if window < 1 or len(pred_c2w) < 2:
        raise InputError(f"drift_profile: need window >= 1 and 2+ poses, got window={window} and "
                         f"{len(pred_c2w)} poses")
    pred = align_trajectory(pred_c2w, gt_c2w, "sim3")[0]
    rel_p = np.linalg.inv(pred[:-1]) @ pred[1:]
    rel_q = np.linalg.inv(gt_c2w[:-1]) @ gt_c2w[1:]
    e = np.linalg.inv(rel_q) @ rel_p
    rot = np.degrees(np.arccos(np.clip((np.trace(e[:, :3, :3], axis1=1, axis2=2) - 1) / 2, -1, 1)))
    len_p = np.linalg.norm(rel_p[:, :3, 3], axis=1)
    len_q = np.linalg.norm(rel_q[:, :3, 3], axis=1)
    direction = np.where(len_q >= min_step, _angle_deg(rel_p[:, :3, 3], rel_q[:, :3, 3]), np.nan)
    out = []
    for a in range(0, len(rel_p), window):
        b = min(a + window, len(rel_p))
        d = direction[a:b][np.isfinite(direction[a:b])]
        out.append(DriftWindow(a, b, float(len_p[a:b].sum() / max(len_q[a:b].sum(), 1e-300)),
                               float(rot[a:b].mean()), float(rot[a:b].max()),
                               float(np.median(d)) if len(d) else float("nan")))
    return out
