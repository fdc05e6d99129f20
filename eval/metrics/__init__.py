"""Metrics: trajectories (ATE / RPE), video depth, motion masks."""

from eval.metrics.depth import (
                                DepthEvalConfig,
                                DepthMetrics,
                                align_depth,
                                depth_metrics,
                                keyframe_depth_scale,
                                valid_mask,
)
from eval.metrics.masks import MaskScores, mask_scores
from eval.metrics.trajectory import (
                                AteResult,
                                DriftWindow,
                                RpeResult,
                                align_trajectory,
                                associate,
                                ate,
                                ate_scale_normalised,
                                drift_profile,
                                rpe,
                                umeyama,
)

__all__ = [
    "AteResult", "DepthEvalConfig", "DepthMetrics", "DriftWindow", "MaskScores", "RpeResult",
    "align_depth", "align_trajectory", "associate", "ate", "ate_scale_normalised", "depth_metrics",
    "drift_profile", "keyframe_depth_scale", "mask_scores", "rpe", "umeyama", "valid_mask",
]
