"""Motion-mask metrics against ground-truth masks (True = moving)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from wildpose.errors import InputError

__all__ = ["MaskScores", "mask_scores"]


@dataclass
class MaskScores:
    """Scores pooled over all pixels of all frames (``iou``, ``precision``, ``recall``,
    ``f_score``) and ``mean_iou``, the mean of per-frame IoU (a frame where both masks are
    empty scores 1)."""

    iou: float
    precision: float
    recall: float
    f_score: float
    mean_iou: float
    n_frames: int


def mask_scores(pred: np.ndarray, gt: np.ndarray, beta: float = 1.0) -> MaskScores:
    """IoU and F-beta of predicted vs true moving pixels.

    Args:
        pred: ``[N, H, W]`` or ``[H, W]`` bool (or 0/1, 0/255) predicted "moving" masks.
        gt: same shape, true "moving" masks.
        beta: F-score weight of recall (1 = F1).
    """
    pred, gt = np.asarray(pred) > 0, np.asarray(gt) > 0
    if pred.shape != gt.shape:
        raise InputError(f"mask prediction {pred.shape} and ground truth {gt.shape} differ in shape")
    if pred.ndim == 2:
        pred, gt = pred[None], gt[None]
    axes = (1, 2)
    tp = (pred & gt).sum(axes).astype(np.float64)
    fp = (pred & ~gt).sum(axes).astype(np.float64)
    fn = (~pred & gt).sum(axes).astype(np.float64)
    union = tp + fp + fn
    per_frame = np.where(union > 0, tp / np.maximum(union, 1), 1.0)
    TP, FP, FN = tp.sum(), fp.sum(), fn.sum()
    precision = TP / (TP + FP) if TP + FP else 1.0 if FN == 0 else 0.0
    recall = TP / (TP + FN) if TP + FN else 1.0
    b2 = beta * beta
    f = (1 + b2) * precision * recall / (b2 * precision + recall) if precision + recall else 0.0
    iou = TP / (TP + FP + FN) if TP + FP + FN else 1.0
    return MaskScores(float(iou), float(precision), float(recall), float(f), float(per_frame.mean()), len(pred))
