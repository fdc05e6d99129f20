"""Which way the camera travels: along its optical axis (a car's camera) or not.

Under forward motion the points near the direction of travel see little parallax, so their
disparities are weakly observed, and the global BAs' disparity damping holds them, and the
map's scale with them, near where they started. The tracker lowers that damping for such a
camera (``TrackerConfig.forward.damping_scale``).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ..geometry.lie import se3_inv, se3_to_matrix


def travel_angle(poses: Tensor, min_steps: int = 5) -> float | None:
    """Median angle (degrees) between each keyframe's optical axis and its direction of
    travel to the next keyframe; None when fewer than ``min_steps`` steps move.

    Args:
        poses: ``[n, 7]`` world-to-camera SE3 of the keyframes, in temporal order.
        min_steps: steps needed for an answer. A step moves when it is at least a tenth of
            the median step: the direction of a near-standstill (a camera turning in place)
            is noise.
    Returns:
        0 for a camera moving straight ahead, 90 sideways, 180 backwards.
    """
    if poses.ndim != 2 or poses.shape[-1] != 7:
        raise ValueError(f"poses must be [n, 7] SE3, got {tuple(poses.shape)}")
    if len(poses) < 2:
        return None
    c2w = se3_to_matrix(se3_inv(poses.detach().double()))
    steps = c2w[1:, :3, 3] - c2w[:-1, :3, 3]
    length = steps.norm(dim=-1)
    moving = length >= 0.1 * length.median()
    if int(moving.sum()) < min_steps or float(length.max()) == 0.0:
        return None
    cos = (steps[moving] * c2w[:-1, :3, 2][moving]).sum(-1) / length[moving]
    return math.degrees(float(torch.arccos(cos.clamp(-1.0, 1.0)).median()))
