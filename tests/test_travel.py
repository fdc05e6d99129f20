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
    from wildpose.tracker.config import ForwardConfig, TrackerConfig
    from wildpose.tracker.tracker import Tracker

    K = (100.0, 100.0, 64.0, 48.0)
    for direction, scale, forward_bas in (((0, 0, 1), 0.1, 1), ((1, 0, 0.2), 1.0, 0)):
        tracker = Tracker(K, (96, 128), DISFlowOperator(), ResidualMotionMasker())
        tracker.store.poses = path(direction).float()
        assert tracker.backend.ba_config().damping_scale == pytest.approx(scale)
        assert (tracker.stats.global_ba_forward or 0) == forward_bas
    off = Tracker(K, (96, 128), DISFlowOperator(), ResidualMotionMasker(),
                  config=TrackerConfig(forward=ForwardConfig(damping_scale=None)))
    off.store.poses = path((0, 0, 1)).float()
    assert off.backend.ba_config().damping_scale == 1.0 and off.stats.global_ba_forward is None


def test_kitti_is_tracked_as_forward_motion(shared_data):
    # KITTI 06's first 51 frames: every global BA runs at a tenth of the damping (over nine
    # draws of the focal length, median ATE 0.60 -> 0.47 m), and the flow is computed at full resolution
    # (docs/decisions.md).
    from eval.datasets import kitti
    from eval.metrics.trajectory import ate
    from wildpose.io import Calibration, open_source
    from wildpose.pipeline import PoseConfig, estimate_poses

    seq = kitti.load(shared_data, "kitti-06-first51")
    res, _ = estimate_poses(open_source(str(seq.frame_paths[0].parent)), Calibration(seq.intrinsics),
                            PoseConfig(), progress=False)
    assert res.counts["global_ba_forward"] == res.counts["global_ba"] >= 2
    assert res.counts["frontend_for_forward_motion"] == 1
    assert ate(res.c2w, seq.gt_c2w).rmse < 0.5


def test_kitti_switched_at_the_warmup_is_the_full_resolution_run(shared_data):
    # Switched before any flow is computed, the run is the one full resolution gives from
    # its first frame, exactly.
    import cv2

    from eval.datasets import kitti
    from wildpose.io import Calibration, frames_from_arrays
    from wildpose.pipeline import PoseConfig, estimate_poses

    seq = kitti.load(shared_data, "kitti-06-first51")
    rgb = np.stack([cv2.imread(str(p))[..., ::-1] for p in seq.frame_paths[:24]])
    full = PoseConfig()
    full.dis = full.dis.at_downsample(1)
    full.dis.forward_downsample = None
    runs = [estimate_poses(frames_from_arrays(rgb, np.arange(24) / 10.0), Calibration(seq.intrinsics),
                           cfg, progress=False)[0] for cfg in (PoseConfig(), full)]
    assert runs[0].counts.pop("frontend_for_forward_motion") == 1
    assert "frontend_for_forward_motion" not in runs[1].counts
    assert np.array_equal(runs[0].c2w, runs[1].c2w)
    assert np.array_equal(runs[0].keyframe_disps, runs[1].keyframe_disps)
    assert runs[0].counts == runs[1].counts


def test_warmup_keyframes_moving_forward_switch_the_flow_to_full_resolution():
    from wildpose.frontend.classical import DISConfig, DISFlowOperator, ResidualMotionMasker, _gray
    from wildpose.frontend.features import encode_frame, image_tensor
    from wildpose.tracker.config import ForwardConfig, TrackerConfig
    from wildpose.tracker.tracker import Tracker

    K = (100.0, 100.0, 64.0, 48.0)
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 256, (96, 128, 3), dtype=np.uint8) for _ in range(8)]

    def warmed_up(direction, placed_by_corners=True, config=None, dis=None):
        tracker = Tracker(K, (96, 128), DISFlowOperator(dis), ResidualMotionMasker(), config=config)
        for k, image in enumerate(images):
            feats = encode_frame(tracker.operator, tracker.masker, image_tensor(image), k)
            tracker.store.append(k, k / 30, feats)
        tracker.store.poses = path(direction, n=8).float()
        tracker.warmup.images = list(images)
        if placed_by_corners:
            tracker.stats.warmup_from_corners = 8
        tracker.warmup.choose_frontend_settings()
        assert tracker.warmup.images == []  # nothing kept past the warm-up
        return tracker

    car = warmed_up((0, 0, 1))
    assert car.stats.frontend_for_forward_motion == 1
    assert (car.operator.cfg.downsample, car.operator.cfg.fb_sigma, car.operator._pool) == (1, 2.0, 8)
    # Every warm-up keyframe is encoded again, as a full-resolution run would have encoded it.
    for k, image in enumerate(images):
        assert torch.equal(car.store.features["gray"][k], torch.from_numpy(_gray(image_tensor(image), 1)))
    assert car.store.features["frame_index"][3] == 3
    assert not car.operator.for_forward_motion()  # once only

    # 10 degrees off the axis is forward for the damping, not for the flow's resolution.
    ten_degrees = (np.sin(np.radians(10)), 0, np.cos(np.radians(10)))
    for tracker in (warmed_up((1, 0, 0.2)), warmed_up(ten_degrees),
                    warmed_up((0, 0, 1), placed_by_corners=False),  # poses from no geometry
                    warmed_up((0, 0, 1), config=TrackerConfig(forward=ForwardConfig(frontend_max_angle=None))),
                    warmed_up((0, 0, 1), dis=DISConfig(forward_downsample=None))):
        assert tracker.stats.frontend_for_forward_motion is None
        assert tracker.operator.cfg.downsample == 2
        assert tracker.store.features["gray"][0].shape == (48, 64)
    assert warmed_up(ten_degrees).backend.ba_config().damping_scale == pytest.approx(0.1)


def test_bad_flow_resolutions_are_refused():
    from wildpose.frontend.classical import DISConfig, DISFlowOperator

    with pytest.raises(ValueError, match="forward_downsample must be 1, 2 or 4"):
        DISFlowOperator(DISConfig(forward_downsample=3))
    with pytest.raises(ValueError, match="downsample must be 1, 2 or 4"):
        DISFlowOperator(DISConfig(downsample=8))
