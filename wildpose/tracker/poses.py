"""Starting poses of new keyframes: constant velocity, or the motion that tracked corners found."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from ..geometry.lie import se3_exp, se3_from_matrix, se3_inv, se3_log, se3_mul


def constant_velocity(pose_a: Tensor, pose_b: Tensor, frame_a: int, frame_b: int,
                      frame_new: int) -> Tensor:
    """Pose [7] (w2c) of frame ``frame_new`` continuing the motion from ``pose_a`` (at
    ``frame_a``) to ``pose_b`` (at ``frame_b``) at constant velocity per frame."""
    ratio = (frame_new - frame_b) / max(frame_b - frame_a, 1)
    step = se3_log(se3_mul(pose_b, se3_inv(pose_a))) * ratio
    return se3_mul(se3_exp(step), pose_b)


def relative_pose(R: np.ndarray, t: np.ndarray) -> Tensor:
    """SE3 [7] (float64) of the motion ``x_b = R x_a + t`` that the corner placement returns."""
    M = torch.eye(4, dtype=torch.float64)
    M[:3, :3], M[:3, 3] = torch.from_numpy(R), torch.from_numpy(t)
    return se3_from_matrix(M)


def placed(rel: tuple[np.ndarray, np.ndarray], reference: Tensor) -> Tensor:
    """Pose [7] (w2c, ``reference``'s dtype) of a view that ``rel`` places against the view
    whose pose is ``reference``."""
    return se3_mul(relative_pose(*rel).to(reference.dtype), reference)
