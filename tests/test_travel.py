"""Forward motion: which way the keyframes travel, and the global BAs' damping it sets."""

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from wildpose.geometry import se3_from_matrix
from wildpose.tracker.travel import travel_angle


def w2c(centres, rotations):
    """[n, 7] world-to-camera SE3 of cameras at ``centres`` [n, 3] with camera-to-world
    ``rotations`` [n, 3, 3]."""
    c2w = np.tile(np.eye(4), (len(centres), 1, 1))
    c2w[:, :3, :3], c2w[:, :3, 3] = rotations, centres
    return se3_from_matrix(torch.from_numpy(np.linalg.inv(c2w)))


def path(direction, n=12, yaw_deg=0.0, seed=0):
    """A camera looking along +z (turned by ``yaw_deg`` about y) stepping along
    ``direction`` in its own frame, with 2 % jitter in its steps."""
    rng = np.random.default_rng(seed)
    R = Rotation.from_euler("y", yaw_deg, degrees=True).as_matrix()
    steps = np.asarray(direction, float) + 0.02 * rng.standard_normal((n, 3))
    return w2c(np.cumsum(steps @ R.T, axis=0), np.broadcast_to(R, (n, 3, 3)))


@pytest.mark.parametrize("direction,expected", [((0, 0, 1), 0), ((1, 0, 0), 90), ((0, 0, -1), 180),
                                                ((1, 0, 1), 45)])
def test_travel_angle_is_the_angle_between_the_axis_and_the_steps(direction, expected):
    for yaw in (0.0, 70.0):  # the same in any world frame
        assert travel_angle(path(direction, yaw_deg=yaw)) == pytest.approx(expected, abs=3)


def test_a_camera_turning_in_place_or_barely_moving_has_no_direction():
    turning = w2c(np.zeros((12, 3)), Rotation.from_euler("y", np.arange(12)[:, None] * 10.0, degrees=True).as_matrix())
    assert travel_angle(turning) is None
    assert travel_angle(path((0, 0, 1), n=4)) is None  # 3 steps, fewer than 5
    # Near-standstills among the steps do not count: 8 forward, 6 tiny sideways.
    mixed = np.concatenate([np.tile([0, 0, 1.0], (8, 1)), np.tile([1e-3, 0, 0], (6, 1))])
    assert travel_angle(w2c(np.cumsum(mixed, 0), np.broadcast_to(np.eye(3), (14, 3, 3)))) < 1
    with pytest.raises(ValueError, match=r"\[n, 7\]"):
        travel_angle(torch.zeros(5, 6))


def test_the_global_bas_of_a_forward_camera_use_less_damping():
    from wildpose.frontend.classical import DISFlowOperator, ResidualMotionMasker
    from wildpose.tracker.config import TrackerConfig
    from wildpose.tracker.tracker import Tracker

    K = (100.0, 100.0, 64.0, 48.0)
    for direction, scale, forward_bas in (((0, 0, 1), 0.1, 1), ((1, 0, 0.2), 1.0, 0)):
        tracker = Tracker(K, (96, 128), DISFlowOperator(), ResidualMotionMasker())
        tracker.store.poses = path(direction).float()
        assert tracker._backend_ba().damping_scale == pytest.approx(scale)
        assert tracker.counts.get("global_ba_forward", 0) == forward_bas
    off = Tracker(K, (96, 128), DISFlowOperator(), ResidualMotionMasker(),
                  config=TrackerConfig(forward_damping_scale=None))
    off.store.poses = path((0, 0, 1)).float()
    assert off._backend_ba().damping_scale == 1.0 and "global_ba_forward" not in off.counts


def test_kitti_is_tracked_as_forward_motion(shared_data):
    # KITTI 06's first 51 frames: every global BA runs at a tenth of the damping. Over nine
    # draws of the focal length that took the median ATE from 0.60 to 0.47 m (BENCHMARKS.md,
    # twentieth session); this draw gives 0.36 m (0.35 m before, a lucky draw).
    from eval.datasets import kitti
    from eval.metrics.trajectory import ate
    from wildpose.io import Calibration, open_source
    from wildpose.pipeline import PoseConfig, estimate_poses

    seq = kitti.load(shared_data, "kitti-06-first51")
    res, _ = estimate_poses(open_source(str(seq.frame_paths[0].parent)), Calibration(seq.intrinsics),
                            PoseConfig(), progress=False)
    assert res.counts["global_ba_forward"] == res.counts["global_ba"] >= 2
    assert ate(res.c2w, seq.gt_c2w).rmse < 0.5
