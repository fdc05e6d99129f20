"""Trajectory, depth and mask metrics: hand-computed cases and evo on real trajectories."""

import json

import numpy as np
import pytest
from eval_fixtures import smooth_trajectory
from scipy.spatial.transform import Rotation

from eval.io import nearest_rotation, read_matrix_rows, read_tum, write_tum
from eval.metrics import (
    DepthEvalConfig,
    associate,
    ate,
    ate_scale_normalised,
    depth_metrics,
    drift_profile,
    mask_scores,
    rpe,
    umeyama,
)
from wildpose.errors import InputError


def _sim3(rng, s):
    t = np.eye(4)
    t[:3, :3] = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
    t[:3, 3] = rng.normal(size=3) * 5
    return t, s


def _perturb(gt, rng, scale, noise):
    """GT mapped by a random Sim(3) (the prediction's frame), plus position noise."""
    t, s = _sim3(rng, scale)
    out = gt.copy()
    out[:, :3, :3] = t[:3, :3] @ gt[:, :3, :3]
    out[:, :3, 3] = s * gt[:, :3, 3] @ t[:3, :3].T + t[:3, 3] + noise * rng.standard_normal((len(gt), 3))
    return out


def test_umeyama_recovers_a_similarity_exactly():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(50, 3))
    r = Rotation.from_rotvec([0.3, -1.0, 2.0]).as_matrix()
    y = 0.37 * x @ r.T + [1, 2, 3]
    r_est, t_est, s_est = umeyama(x, y)
    np.testing.assert_allclose(r_est, r, atol=1e-12)
    np.testing.assert_allclose(t_est, [1, 2, 3], atol=1e-12)
    assert abs(s_est - 0.37) < 1e-12
    # A reflection in the data must not produce a reflection.
    assert np.linalg.det(umeyama(x, x * [1, 1, -1])[0]) > 0


def test_ate_hand_computed_without_alignment():
    gt = np.tile(np.eye(4), (4, 1, 1))
    gt[:, 0, 3] = [0, 1, 2, 3]
    pred = gt.copy()
    pred[:, 1, 3] = [0.0, 0.3, 0.0, 0.4]
    res = ate(pred, gt, "none")
    assert res.rmse == pytest.approx(np.sqrt((0.09 + 0.16) / 4))
    assert res.max == pytest.approx(0.4) and res.median == pytest.approx(0.15)
    # SE(3) removes a constant offset; Sim(3) also removes a scale.
    shifted = gt.copy()
    shifted[:, :3, 3] += [5, -1, 2]
    assert ate(shifted, gt, "se3").rmse < 1e-12
    scaled = gt.copy()
    scaled[:, :3, 3] *= 3
    assert ate(scaled, gt, "se3").rmse > 0.5 and ate(scaled, gt, "sim3").rmse < 1e-12


def test_scale_normalised_ate():
    rng = np.random.default_rng(1)
    gt = smooth_trajectory(30)
    gt[:, :3, 3] *= 7.0
    pred = _perturb(gt, rng, 0.2, 0.0)
    res = ate_scale_normalised(pred, gt)
    assert res.rmse < 1e-9
    assert res.gt_scale == pytest.approx(np.linalg.norm(gt[-1, :3, 3] - gt[0, :3, 3]))
    noisy = _perturb(gt, rng, 0.2, 0.05)
    # Normalising the GT divides the metric-scale ATE by the first-to-last distance.
    assert ate_scale_normalised(noisy, gt).rmse == pytest.approx(ate(noisy, gt).rmse / res.gt_scale, rel=1e-9)


def test_degenerate_and_mismatched_inputs_give_clear_errors():
    static = np.tile(np.eye(4), (10, 1, 1))
    moving = smooth_trajectory(10)
    with pytest.raises(InputError, match="ground-truth trajectory is degenerate"):
        ate(moving, static)
    with pytest.raises(InputError, match="predicted trajectory is degenerate"):
        ate(static, moving, "se3")
    assert ate(static, moving, "none").rmse > 0  # no alignment needs no spread
    with pytest.raises(InputError, match=r"same N.*\(10, 4, 4\) and \(9, 4, 4\)"):
        ate(moving, moving[:9])
    with pytest.raises(InputError, match="at least 2"):
        ate(moving[:1], moving[:1])
    with pytest.raises(InputError, match="starts and ends at the same camera centre"):
        loop = np.concatenate([moving, moving[:1]])
        ate_scale_normalised(loop, loop)


def test_associate_nearest_within_gap():
    iq, ir = associate([0.0, 0.1, 0.2, 0.5], [0.205, 0.09, -0.001, 0.33], 0.02)
    np.testing.assert_array_equal(iq, [0, 1, 2])
    np.testing.assert_array_equal(ir, [2, 1, 0])
    assert associate([1.0], [], 0.1)[0].size == 0
    np.testing.assert_array_equal(associate([3.0], [3.001], 0.01)[1], [0])


def test_tum_roundtrip(tmp_path):
    c2w = smooth_trajectory(7)
    t = 100 + np.arange(7) * 0.1
    write_tum(tmp_path / "t.tum", t, c2w)
    t2, c2 = read_tum(tmp_path / "t.tum")
    np.testing.assert_allclose(t2, t)
    np.testing.assert_allclose(c2, c2w, atol=1e-8)
    (tmp_path / "bad.tum").write_text("1 0 0 0 0 0 0 1\n0.5 0 0 0 0 0 0 1\n")
    with pytest.raises(InputError, match="bad.tum: timestamps must increase"):
        read_tum(tmp_path / "bad.tum")


@pytest.mark.parametrize("name,rows", [("hololens-000", 4), ("kitti-06-first51", 3)])
def test_ate_and_rpe_agree_with_evo_on_real_trajectories(shared_data, name, rows):
    evo_traj = pytest.importorskip("evo.core.trajectory")
    from evo.core import metrics as evo_metrics
    from evo.core.metrics import PoseRelation, Unit

    gt = read_matrix_rows(shared_data / name / "poses.txt", rows)
    # The files keep 6-7 digits, so their rotations are orthonormal only to ~1e-6; evo's RPE
    # insists on exact SO(3).
    gt[:, :3, :3] = nearest_rotation(gt[:, :3, :3])
    rng = np.random.default_rng(42)
    pred = _perturb(gt, rng, 0.31, 0.05 * np.ptp(gt[:, :3, 3], axis=0).max() / 30)
    stamps = np.arange(len(gt)) * 0.1
    for alignment in ("sim3", "se3", "none"):
        ref = evo_traj.PoseTrajectory3D(poses_se3=list(gt), timestamps=stamps)
        est = evo_traj.PoseTrajectory3D(poses_se3=list(pred), timestamps=stamps)
        if alignment != "none":
            est.align(ref, correct_scale=alignment == "sim3")
        ape = evo_metrics.APE(PoseRelation.translation_part)
        ape.process_data((ref, est))
        ours = ate(pred, gt, alignment)
        assert abs(ours.rmse - ape.get_statistic(evo_metrics.StatisticsType.rmse)) < 1e-6
        np.testing.assert_allclose(ours.errors, ape.error, atol=1e-6)
    # RPE over consecutive poses after Sim(3) alignment (translation and angle parts).
    ref = evo_traj.PoseTrajectory3D(poses_se3=list(gt), timestamps=stamps)
    est = evo_traj.PoseTrajectory3D(poses_se3=list(pred), timestamps=stamps)
    est.align(ref, correct_scale=True)
    ours = rpe(pred, gt, delta=1)
    for relation, value in ((PoseRelation.translation_part, ours.trans_rmse),
                            (PoseRelation.rotation_angle_deg, ours.rot_rmse_deg)):
        m = evo_metrics.RPE(relation, delta=1, delta_unit=Unit.frames, all_pairs=False)
        m.process_data((ref, est))
        assert abs(value - m.get_statistic(evo_metrics.StatisticsType.rmse)) < 1e-6


def test_drift_profile_finds_each_kind_of_error_in_its_window():
    # The ground truth's steps, changed in three windows of 10 steps: translations twice as
    # long (20-29), 1 degree more rotation each (40-49), translations turned 30 degrees
    # (60-69); the whole then mapped by a similarity, which the profile must not see.
    gt = smooth_trajectory(81, seed=3)
    rel = np.linalg.inv(gt[:-1]) @ gt[1:]
    turn_1 = Rotation.from_rotvec(np.radians(1.0) * np.array([0.6, 0.8, 0.0])).as_matrix()
    for k in range(20, 30):
        rel[k, :3, 3] *= 2
    for k in range(40, 50):
        rel[k, :3, :3] = rel[k, :3, :3] @ turn_1
    for k in range(60, 70):
        t = rel[k, :3, 3]
        axis = np.cross(t, [0.0, 0.0, 1.0])
        rel[k, :3, 3] = Rotation.from_rotvec(np.radians(30) * axis / np.linalg.norm(axis)).apply(t)
    pred = [gt[0]]
    for r in rel:
        pred.append(pred[-1] @ r)
    pred = _perturb(np.array(pred), np.random.default_rng(1), 0.4, 0.0)
    w = drift_profile(pred, gt, window=10)
    assert [(x.first, x.last) for x in w] == [(a, a + 10) for a in range(0, 80, 10)]
    ratio = np.array([x.length_ratio for x in w]) / w[0].length_ratio
    np.testing.assert_allclose(ratio, [1, 1, 2, 1, 1, 1, 1, 1], rtol=1e-9)
    rot = np.array([x.rot_err_mean_deg for x in w])
    np.testing.assert_allclose(rot, [0, 0, 0, 0, 1, 0, 0, 0], atol=1e-5)
    assert w[4].rot_err_max_deg == pytest.approx(1.0, abs=1e-5)
    direction = np.array([x.direction_err_median_deg for x in w])
    np.testing.assert_allclose(direction, [0, 0, 0, 0, 0, 0, 30, 0], atol=1e-5)
    with pytest.raises(InputError, match="window"):
        drift_profile(pred, gt, window=0)


def test_pose_drift_script_reads_a_prediction_folder(tmp_path):
    from script_loader import load_script

    gt = smooth_trajectory(30, seed=2)
    out = tmp_path / "run"
    out.mkdir()
    np.savez(out / "poses.npz", c2w=gt[5:25], timestamps=np.arange(20) / 30.0,
             frame_indices=np.arange(5, 25))
    gt_file = tmp_path / "poses.txt"
    np.savetxt(gt_file, gt.reshape(-1, 16))
    drift = load_script("pose_drift")
    pred, matched, fi = drift.matched_poses(out, gt_file)
    np.testing.assert_array_equal(fi, np.arange(5, 25))
    np.testing.assert_allclose(matched, gt[5:25])
    assert drift.main([str(out), str(gt_file), "--window", "5"]) == 0
    np.savetxt(tmp_path / "bad.txt", np.ones((3, 5)))
    assert drift.main([str(out), str(tmp_path / "bad.txt")]) == 2


def test_pose_drift_script_reports_the_keyframes_depth_scale(tmp_path, capsys):
    from script_loader import load_script

    gt = smooth_trajectory(30, seed=2)
    out = tmp_path / "run"
    out.mkdir()
    # The prediction is the truth at twice its size, so its Sim(3) scale is 1/2; its
    # keyframes (input frames 5, 10, 15, 20) see the true depth at 2x, 2x, 3x and 3x: the map's
    # depth stepped up by half between the second and third.
    pred = gt[5:25].copy()
    pred[:, :3, 3] *= 2
    np.savez(out / "poses.npz", c2w=pred, timestamps=np.arange(20) / 30.0,
             frame_indices=np.arange(5, 25))
    depth_dir = tmp_path / "depth"
    depth_dir.mkdir()
    rng = np.random.default_rng(0)
    true = [1 + 2 * rng.random((12, 16)) for _ in range(30)]
    for f, d in enumerate(true):
        np.save(depth_dir / f"{f:04d}.npy", d.astype(np.float32))
    factor = [2.0, 2.0, 3.0, 3.0]
    disps = np.stack([1 / (c * true[f]) for c, f in zip(factor, (5, 10, 15, 20))])
    np.savez(out / "keyframes.npz", disps=disps.astype(np.float32),
             keyframe_indices=np.array([0, 5, 10, 15]))
    gt_file = tmp_path / "poses.txt"
    np.savetxt(gt_file, gt.reshape(-1, 16))
    drift = load_script("pose_drift")
    assert drift.main([str(out), str(gt_file), "--window", "5", "--depth", str(depth_dir), "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)["windows"]
    # Windows 5-10, 10-15, 15-20, 20-24: the second holds keyframes 10 and 15.
    scales = [r["depth_scale"] for r in rows]
    np.testing.assert_allclose(scales, [1.0, 1.25, 1.5, 1.5], rtol=1e-5)
    # Too few depth files for the keyframes: a clear error.
    for f in range(16, 30):
        (depth_dir / f"{f:04d}.npy").unlink()
    assert drift.main([str(out), str(gt_file), "--depth", str(depth_dir)]) == 2
    assert "reach input frame 20" in capsys.readouterr().err


def test_keyframe_depth_scale_is_the_ratio_of_median_depths():
    from eval.metrics import keyframe_depth_scale

    rng = np.random.default_rng(1)
    true = [1 + 4 * rng.random((40, 60)) for _ in range(3)]
    true[2][:] = 0  # no valid truth
    coarse = [t[::8, ::8] for t in true]  # a different grid: medians, not pixels, are compared
    disps = np.stack([1 / (0.5 * coarse[0]), 1 / (0.8 * coarse[1]), np.ones((5, 8))])
    got = keyframe_depth_scale(disps, true)
    want = [0.5 * np.median(coarse[0]) / np.median(true[0]), 0.8 * np.median(coarse[1]) / np.median(true[1])]
    np.testing.assert_allclose(got[:2], want, rtol=1e-12)
    assert np.isnan(got[2])
    with pytest.raises(InputError, match="2 true depth maps"):
        keyframe_depth_scale(disps, true[:2])


def test_depth_metrics_hand_computed():
    gt = np.array([[1.0, 2.0], [4.0, 0.0]])  # 0 = missing
    pred = np.array([[1.1, 2.0], [2.0, 7.0]])
    m = depth_metrics(pred, gt, DepthEvalConfig(alignment="none"))
    assert m.n_valid == 3
    assert m.abs_rel == pytest.approx((0.1 / 1 + 0 + 2 / 4) / 3)
    assert m.sq_rel == pytest.approx((0.01 / 1 + 0 + 4 / 4) / 3)
    assert m.rmse == pytest.approx(np.sqrt((0.01 + 0 + 4) / 3))
    assert m.log_rmse == pytest.approx(np.sqrt((np.log(1.1) ** 2 + np.log(2) ** 2) / 3))
    # ratios 1.1, 1, 2: the last fails even 1.25^3 = 1.953
    assert m.delta1 == pytest.approx(2 / 3) and m.delta2 == pytest.approx(2 / 3) and m.delta3 == pytest.approx(2 / 3)
    # Valid range excludes ground truth >= max_depth; cap clips predictions.
    m2 = depth_metrics(pred, gt, DepthEvalConfig(alignment="none", max_depth=3.0))
    assert m2.n_valid == 2 and m2.abs_rel == pytest.approx(0.05)
    m3 = depth_metrics(np.full((2, 2), 9.0), gt, DepthEvalConfig(alignment="none", cap=4.0))
    assert m3.abs_rel == pytest.approx((3 + 1 + 0) / 3)


def test_depth_alignment_modes_recover_their_model():
    rng = np.random.default_rng(3)
    gt = rng.uniform(0.5, 8.0, size=(3, 20, 30))
    gt[0, :2] = 0.0
    cases = {"median_scale_shift": 0.4 * gt - 0.1, "scale": 2.5 * gt, "none": gt,
             "lstsq_disparity": 1.0 / (0.7 / np.where(gt > 0, gt, 1.0) + 0.05)}
    for mode, pred in cases.items():
        m = depth_metrics(pred, gt, DepthEvalConfig(alignment=mode))
        assert m.abs_rel < 1e-9 and m.delta1 == 1.0, mode
    # An affine error in depth is not fixed by a scale alone.
    assert depth_metrics(0.4 * gt - 0.1, gt, DepthEvalConfig(alignment="scale")).abs_rel > 0.02
    m = depth_metrics(cases["lstsq_disparity"], gt, DepthEvalConfig(alignment="lstsq_disparity"))
    assert m.scale == pytest.approx(1 / 0.7) and m.shift == pytest.approx(-0.05 / 0.7)
    with pytest.raises(InputError, match="differ in shape"):
        depth_metrics(gt[:, :10], gt)
    with pytest.raises(InputError, match="no pixel"):
        depth_metrics(np.zeros_like(gt), gt)
    with pytest.raises(InputError, match="unknown depth alignment"):
        DepthEvalConfig(alignment="median")


def test_mask_scores_hand_computed():
    gt = np.zeros((2, 4, 4), bool)
    pred = np.zeros((2, 4, 4), bool)
    gt[0, :2, :2] = True   # 4 moving pixels
    pred[0, :2, :1] = True  # 2 correct
    pred[0, 3, 3] = True    # 1 false positive
    s = mask_scores(pred, gt)  # frame 1: both empty
    assert s.iou == pytest.approx(2 / 5)
    assert s.precision == pytest.approx(2 / 3) and s.recall == pytest.approx(0.5)
    assert s.f_score == pytest.approx(2 * (2 / 3) * 0.5 / (2 / 3 + 0.5))
    assert s.mean_iou == pytest.approx((0.4 + 1.0) / 2)
    with pytest.raises(InputError, match="differ in shape"):
        mask_scores(pred[:, :2], gt)
