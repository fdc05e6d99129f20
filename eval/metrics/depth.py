"""Video depth metrics with the alignment modes of the published protocols.

Depth maps are ``[N, H, W]`` float metres (one sequence), 0 / NaN = missing. A sequence gets
*one* alignment (scale / shift) fitted on all its valid pixels, then every metric is pooled
over all valid pixels of the sequence; benchmark tables average these over sequences.

Alignment modes:
- ``median_scale_shift`` (MegaSaM-style, depth space): robust affine fit from the median
  ``m`` and mean absolute deviation ``a`` of each side, ``s = a_gt / a_pred``,
  ``shift = m_gt - s * m_pred``.
- ``lstsq_disparity`` (DepthCrafter / Video Depth Anything): least-squares scale and shift
  of the predicted disparity ``1/d`` onto the true disparity; depth = 1 / aligned disparity.
- ``scale``: one scale, ``median(gt) / median(pred)``.
- ``none``: metric depth, compared as is.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Literal

import numpy as np

from wildpose.errors import InputError

__all__ = ["DepthAlignment", "DepthEvalConfig", "DepthMetrics", "align_depth", "apply_depth_alignment", "depth_metrics",
           "keyframe_depth_scale", "valid_mask"]

DepthAlignment = Literal["median_scale_shift", "lstsq_disparity", "scale", "none"]
_MODES = ("median_scale_shift", "lstsq_disparity", "scale", "none")
# Aligned depth is kept above this (metres) so that log and ratio metrics stay finite.
_MIN_ALIGNED_DEPTH = 1e-3


@dataclass
class DepthEvalConfig:
    """Protocol of a depth evaluation.

    Attributes:
        alignment: one of ``median_scale_shift`` (default, MegaSaM), ``lstsq_disparity``,
            ``scale``, ``none``.
        min_depth: ground truth must be ``> min_depth`` metres to count (default 0.1).
        max_depth: ground truth must be ``< max_depth`` metres to count (default 100, MegaSaM;
            some benchmarks cap Bonn at 10).
        cap: aligned predictions are clipped to ``<= cap`` metres; None = no clip.
        stride: evaluate every ``stride``-th frame (the paper's Bonn table uses 10).
    """

    alignment: DepthAlignment = "median_scale_shift"
    min_depth: float = 0.1
    max_depth: float = 100.0
    cap: float | None = None
    stride: int = 1

    def __post_init__(self) -> None:
        if self.alignment not in _MODES:
            raise InputError(f"unknown depth alignment {self.alignment!r}; use one of {_MODES}")
        if not 0 <= self.min_depth < self.max_depth:
            raise InputError(f"depth valid range must satisfy 0 <= min < max, got "
                             f"({self.min_depth}, {self.max_depth})")
        if self.cap is not None and self.cap <= self.min_depth:
            raise InputError(f"depth cap {self.cap} must exceed min_depth {self.min_depth}")
        if self.stride < 1:
            raise InputError(f"depth stride must be >= 1, got {self.stride}")


@dataclass
class DepthMetrics:
    """Metrics of one sequence (ratios as fractions, RMSE in metres).

    ``coverage`` is the fraction of valid ground-truth pixels where the prediction exists;
    ``scale`` and ``shift`` are the fitted alignment (in disparity space for
    ``lstsq_disparity``).
    """

    abs_rel: float
    sq_rel: float
    rmse: float
    log_rmse: float
    delta1: float
    delta2: float
    delta3: float
    n_valid: int
    coverage: float
    scale: float
    shift: float

    def as_dict(self) -> dict[str, float]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


def valid_mask(gt: np.ndarray, config: DepthEvalConfig) -> np.ndarray:
    """Pixels whose ground truth lies strictly inside ``(min_depth, max_depth)``."""
    with np.errstate(invalid="ignore"):
        return np.isfinite(gt) & (gt > config.min_depth) & (gt < config.max_depth)


def _robust_center_scale(x: np.ndarray) -> tuple[float, float]:
    m = float(np.median(x))
    return m, float(np.mean(np.abs(x - m)))


def align_depth(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray, alignment: DepthAlignment,
                cap: float | None = None) -> tuple[np.ndarray, float, float]:
    """Fit one alignment on ``valid`` pixels and apply it to the whole prediction.

    Args:
        pred, gt: same-shape depth arrays (metres); ``pred`` must be > 0 where ``valid``.
        valid: bool mask of pixels used for the fit.
        alignment: see module docstring.
        cap: clip aligned depth to ``<= cap``.
    Returns:
        ``aligned`` (float64, same shape, >= 1e-3 m), ``scale``, ``shift``.
    """
    p, g = pred[valid].astype(np.float64), gt[valid].astype(np.float64)
    if p.size < 2:
        raise InputError(f"depth alignment needs at least 2 valid pixels, got {p.size}")
    if alignment == "none":
        scale, shift = 1.0, 0.0
    elif alignment == "scale":
        scale, shift = float(np.median(g) / np.median(p)), 0.0
    elif alignment == "median_scale_shift":
        (mp, ap), (mg, ag) = _robust_center_scale(p), _robust_center_scale(g)
        if ap <= 0:
            raise InputError("median scale-shift alignment: the predicted depth is constant over "
                             "the valid pixels, so its scale is undefined")
        scale = ag / ap
        shift = mg - scale * mp
    else:
        a = np.stack([1.0 / p, np.ones_like(p)], axis=1)
        (scale, shift), *_ = np.linalg.lstsq(a, 1.0 / g, rcond=None)
        scale, shift = float(scale), float(shift)
    return apply_depth_alignment(pred, alignment, scale, shift, cap), scale, shift


def apply_depth_alignment(pred: np.ndarray, alignment: DepthAlignment, scale: float, shift: float,
                          cap: float | None = None) -> np.ndarray:
    """Apply a fitted alignment (see :func:`align_depth`) to depth ``pred`` (any shape).

    For ``lstsq_disparity`` the aligned disparity is floored at ``1 / cap`` (or 1e-6) before
    inversion; the result is clipped to ``[1e-3, cap]`` metres.
    """
    pred = np.asarray(pred, dtype=np.float64)
    if alignment == "lstsq_disparity":
        with np.errstate(divide="ignore"):
            disp = scale / pred + shift
        aligned = 1.0 / np.maximum(disp, 1.0 / cap if cap else 1e-6)
    else:
        aligned = scale * pred + shift
    return np.clip(aligned, _MIN_ALIGNED_DEPTH, cap if cap else np.inf)


def depth_metrics(pred: np.ndarray, gt: np.ndarray, config: DepthEvalConfig | None = None) -> DepthMetrics:
    """Abs.Rel, Sq.Rel, RMSE, log-RMSE and delta < 1.25^k of one sequence.

    Args:
        pred: ``[N, H, W]`` (or ``[H, W]``) predicted depth, metres or up to the alignment's
            ambiguity; 0 / NaN = no prediction.
        gt: same shape, true depth in metres, 0 = missing.
        config: protocol (valid range, alignment, cap); defaults to :class:`DepthEvalConfig`.
    Raises:
        InputError: shapes differ or no pixel is valid.
    """
    config = config or DepthEvalConfig()
    pred, gt = np.asarray(pred), np.asarray(gt)
    if pred.shape != gt.shape:
        raise InputError(f"depth prediction {pred.shape} and ground truth {gt.shape} differ in shape "
                         "(resize the prediction to the ground-truth resolution first)")
    gt_ok = valid_mask(gt, config)
    with np.errstate(invalid="ignore"):
        pred_ok = np.isfinite(pred) & (pred > 0)
    valid = gt_ok & pred_ok
    n_gt = int(gt_ok.sum())
    if not valid.any():
        raise InputError(f"no pixel has both a prediction and ground truth in "
                         f"({config.min_depth}, {config.max_depth}) m ({n_gt} valid ground-truth pixels)")
    aligned, scale, shift = align_depth(np.where(pred_ok, pred, 1.0), gt, valid, config.alignment, config.cap)
    p, g = aligned[valid], gt[valid].astype(np.float64)
    ratio = np.maximum(p / g, g / p)
    return DepthMetrics(
        abs_rel=float(np.mean(np.abs(p - g) / g)),
        sq_rel=float(np.mean((p - g) ** 2 / g)),
        rmse=float(np.sqrt(np.mean((p - g) ** 2))),
        log_rmse=float(np.sqrt(np.mean((np.log(p) - np.log(g)) ** 2))),
        delta1=float(np.mean(ratio < 1.25)),
        delta2=float(np.mean(ratio < 1.25 ** 2)),
        delta3=float(np.mean(ratio < 1.25 ** 3)),
        n_valid=int(valid.sum()),
        coverage=float(valid.sum() / max(n_gt, 1)),
        scale=scale,
        shift=shift,
    )


def keyframe_depth_scale(disps: np.ndarray, true_depths) -> np.ndarray:
    """Scale [K] of each keyframe's depth map against the truth: the median depth of its map
    (1 / disparity, ``disps`` [K, h, w]) over the median of its true depth map's valid (> 0)
    pixels (``true_depths``: K arrays [H, W], metres); NaN where either has none.

    Medians over each whole view, so the two maps need not share a grid (1/8-res cells of a
    working crop against input pixels). Constant over the keyframes is a map of one scale;
    a step is scale drift in the map's depth itself, which the trajectory then follows.
    """
    disps = np.asarray(disps, dtype=np.float64)
    if disps.ndim != 3 or len(disps) != len(true_depths):
        raise InputError(f"keyframe_depth_scale: {list(disps.shape)} disparity maps for "
                         f"{len(true_depths)} true depth maps")
    out = np.full(len(disps), np.nan)
    for k, (d, t) in enumerate(zip(disps, true_depths)):
        d, t = d[np.isfinite(d) & (d > 0)], np.asarray(t, dtype=np.float64)
        t = t[np.isfinite(t) & (t > 0)]
        if d.size and t.size:
            out[k] = np.median(1.0 / d) / np.median(t)
    return out
