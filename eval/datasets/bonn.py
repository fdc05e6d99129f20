"""Bonn RGB-D Dynamic (Palazzolo et al. 2019), as distributed: ``rgbd_bonn_<name>/`` in the
TUM layout (``rgb.txt``, ``depth.txt``, ``groundtruth.txt``; depth PNG 5000 / m).

The released ``groundtruth.txt`` gives the pose of the motion-capture marker body in the
mocap frame. The dataset's correction to camera poses (``T_ROS^T T T_ROS T_m``, with the
axis permutation ``T_ROS`` and the published marker-to-camera matrix ``T_m``) is applied
here. ``T_m`` as published is a rotation times a uniform scale of about 1.059, so the
rotation part of the corrected pose is projected back onto SO(3); camera centres (what ATE
uses) are exactly those of the published formula.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from eval.datasets import tum
from eval.datasets.base import Sequence, load_tum_layout
from eval.io import nearest_rotation

INTRINSICS = (542.822841, 542.576870, 315.593520, 237.756098)
DISTORTION = (0.039903, -0.099343, -0.00073, -0.000144, 0.0)
DEPTH_SCALE = 5000.0
MAX_GAP = 0.02

T_M = np.array([[1.0157, 0.1828, -0.2389, 0.0113],
                [0.0009, -0.8431, -0.6413, -0.0098],
                [-0.3009, 0.6147, -0.8085, 0.0111],
                [0.0, 0.0, 0.0, 1.0]])
T_ROS = np.array([[-1.0, 0.0, 0.0, 0.0],
                  [0.0, 0.0, 1.0, 0.0],
                  [0.0, 1.0, 0.0, 0.0],
                  [0.0, 0.0, 0.0, 1.0]])


def marker_to_camera(marker_c2w: np.ndarray) -> np.ndarray:
    """Bonn ground-truth correction: ``[N, 4, 4]`` marker poses -> camera c2w poses."""
    out = T_ROS.T @ marker_c2w @ T_ROS @ T_M
    out[:, :3, :3] = nearest_rotation(out[:, :3, :3])
    return out


def canonical_name(sequence: str) -> str:
    s = sequence.strip().strip("/")
    return s if s.startswith("rgbd_bonn_") else f"rgbd_bonn_{s}"


def load(root: Path, sequence: str, *, max_gap: float = MAX_GAP) -> Sequence:
    """Load one Bonn sequence (``balloon`` or ``rgbd_bonn_balloon``), GT corrected to the camera."""
    folder = tum.find_folder(root, canonical_name(sequence))
    return load_tum_layout(folder, dataset="bonn", intrinsics=np.array(INTRINSICS),
                           distortion=np.array(DISTORTION), depth_scale=DEPTH_SCALE,
                           max_gap=max_gap, gt_correction=marker_to_camera)


def list_sequences(root: Path) -> list[str]:
    return tum.list_sequences(root, prefix="rgbd_bonn_")
