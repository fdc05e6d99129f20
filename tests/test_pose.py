"""The pose stage end to end on generated scenes with exact ground truth, and wp-pose."""

import json
import logging
import os
import stat
from pathlib import Path

import numpy as np
import pytest

from eval.metrics.masks import mask_scores
from eval.metrics.trajectory import ate
from wildpose.cli.pose import main as wp_pose
from wildpose.io import Calibration, frames_from_arrays, read_tum
from wildpose.pipeline import PoseConfig, estimate_poses
from wildpose.synth import SceneConfig, generate, write_tum


def run(seq, masks=True):
    cfg = PoseConfig()
    cfg.tracker.use_masks = masks
    src = frames_from_arrays(seq.rgb, seq.timestamps)
    return estimate_poses(src, Calibration(np.asarray(seq.intrinsics, dtype=np.float64)), cfg,
                          progress=False)


def extent(c2w):
    return float(np.linalg.norm(np.ptp(c2w[:, :3, 3], axis=0)))


@pytest.fixture(scope="module")
def dynamic_scene():
    return generate(SceneConfig(height=240, width=320, frames=60, motion="handheld", dynamic=3,
                                coverage=0.3, seed=3))


def test_static_scene_is_tracked_accurately():
    seq = generate(SceneConfig(height=240, width=320, frames=48, motion="linear", dynamic=0, seed=1))
    res, _ = run(seq)
    assert res.c2w.shape == (48, 4, 4)
    assert len(res.keyframe_positions) >= 5
    assert res.blurred_runs == [] and res.counts["blurred_frames"] == 0
    err = ate(res.c2w, seq.c2w).rmse
    assert err < 0.01 * extent(seq.c2w), f"ATE {err} on a {extent(seq.c2w)} trajectory"


def test_motion_masks_remove_dynamic_outliers(dynamic_scene):
    seq = dynamic_scene
    with_masks, pre = run(seq, masks=True)
    without, _ = run(seq, masks=False)
    e_masks = ate(with_masks.c2w, seq.c2w).rmse
    e_plain = ate(without.c2w, seq.c2w).rmse
    assert e_masks < 0.33 * e_plain, f"ATE with masks {e_masks}, without {e_plain}"
    assert "global_ba_forward" not in with_masks.counts  # a handheld camera keeps the damping
    pred = np.stack([pre.to_input_resolution(p.astype(np.float32)) < 0.5 for p in with_masks.static_prob])
    iou = mask_scores(pred, seq.dynamic_mask).iou
    assert iou > 0.45, f"dynamic-mask IoU {iou}"


def test_a_slow_camera_warms_up_on_all_its_keyframes():
    # The built-in example's scene: keyframes 9 frames apart lose the first keyframe's
    # corners slowly. Ending the warm-up there (as a fast turn should) cost 1.4 -> 8.6 mm.
    seq = generate(SceneConfig(height=240, width=320, frames=40, motion="handheld", dynamic=3,
                               coverage=0.25, seed=7))
    res, _ = run(seq)
    assert "warmup_ended_by_corners" not in res.counts
    err = ate(res.c2w, seq.c2w).rmse
    assert err < 0.02 * extent(seq.c2w), f"ATE {err} on a {extent(seq.c2w)} trajectory"


def test_wp_pose_command_writes_the_output_folder(tmp_path):
    seq = generate(SceneConfig(height=192, width=256, frames=30, motion="lateral", dynamic=1, seed=2))
    scene = tmp_path / "scene"
    write_tum(seq, scene, video=True)
    out = tmp_path / "pose"
    args = [str(scene / "rgb.mp4"), "--intrinsics", *map(str, seq.intrinsics), "--out", str(out), "--quiet"]
    assert wp_pose(args) == 0
    t, c2w = read_tum(out / "trajectory.tum")
    assert len(t) == 30
    poses = np.load(out / "poses.npz")
    assert poses["c2w"].shape == (30, 4, 4) and len(poses["keyframe_indices"]) >= 2
    assert len(list((out / "masks").glob("dynamic_*.png"))) == 30
    for name in ("keyframes.npz", "static_prob.npz", "edges.npz", "trajectory.png", "run.json"):
        assert (out / name).is_file(), name
    assert ate(c2w, seq.c2w).rmse < 0.05 * extent(seq.c2w)
    # an existing output folder is refused, and left as it was
    before = (out / "trajectory.tum").read_bytes()
    assert wp_pose(args) == 2
    assert (out / "trajectory.tum").read_bytes() == before
    # one quoted, comma-separated intrinsics argument is the same as four
    quoted = [args[0], "--intrinsics", ",".join(map(str, seq.intrinsics)), *args[6:]]
    assert wp_pose(quoted + ["--overwrite"]) == 0
    info = json.loads((out / "run.json").read_text())
    assert info["depth_prior"] is None and "opencv" in info["versions"]
    assert info["blurred_frames"] == [] and info["counts"]["blurred_frames"] == 0
    assert Path(info["input"]["path"]).is_absolute() and "--overwrite" in info["command_line"]
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(out.stat().st_mode) == 0o777 & ~umask


def test_overwrite_never_replaces_the_input_or_an_unrelated_folder(tmp_path, capsys):
    seq = generate(SceneConfig(height=96, width=128, frames=3, motion="linear", dynamic=0, seed=0))
    scene = write_tum(seq, tmp_path / "scene", video=False)
    listing = sorted(p.name for p in scene.iterdir())
    intr = ["--intrinsics", *map(str, seq.intrinsics), "--overwrite", "--quiet"]
    for out in (scene, tmp_path):  # the input itself, and a folder that holds it
        assert wp_pose([str(scene), *intr, "--out", str(out)]) == 2
        assert "holds the input" in capsys.readouterr().err
    unrelated = tmp_path / "notes"
    unrelated.mkdir()
    (unrelated / "todo.txt").write_text("keep me")
    assert wp_pose([str(scene), *intr, "--out", str(unrelated)]) == 2
    assert "not an earlier output" in capsys.readouterr().err
    assert (unrelated / "todo.txt").read_text() == "keep me"
    assert sorted(p.name for p in scene.iterdir()) == listing


@pytest.mark.parametrize("intrinsics,message", [
    (["-100", "100", "96", "128"], "focal"),
    (["100", "100", "900", "128"], "principal"),
    (["100", "100", "96"], "4"),
])
def test_bad_intrinsics_are_refused(tmp_path, capsys, intrinsics, message):
    seq = generate(SceneConfig(height=96, width=128, frames=3, motion="linear", dynamic=0, seed=0))
    write_tum(seq, tmp_path / "scene", video=False)
    code = wp_pose([str(tmp_path / "scene"), "--intrinsics", *intrinsics, "--out", str(tmp_path / "o")])
    assert code == 2
    assert message in capsys.readouterr().err.lower()
    assert not (tmp_path / "o").exists()


def test_an_explicit_backend_damping_holds_whatever_the_motion():
    import argparse

    from wildpose.cli.pose import add_input_arguments, pose_config

    ap = argparse.ArgumentParser()
    add_input_arguments(ap)
    assert pose_config(ap.parse_args(["v.mp4"])).tracker.forward.damping_scale == 0.1
    cfg = pose_config(ap.parse_args(["v.mp4", "--backend-damping", "0.5"]))
    assert cfg.tracker.backend.ba.damping_scale == 0.5 and cfg.tracker.forward.damping_scale is None


def test_flow_resolutions_keep_the_forward_backward_scale_in_working_pixels():
    import argparse

    from wildpose.cli.pose import add_input_arguments, pose_config

    ap = argparse.ArgumentParser()
    add_input_arguments(ap)
    auto = pose_config(ap.parse_args(["v.mp4"])).dis
    half = pose_config(ap.parse_args(["v.mp4", "--flow-resolution", "half"])).dis
    full = pose_config(ap.parse_args(["v.mp4", "--flow-resolution", "full", "--match-exposure"])).dis
    # auto: half resolution, full once the warm-up sees a camera moving forward.
    assert (auto.downsample, auto.fb_sigma, auto.forward_downsample) == (2, 1.0, 1)
    assert (half.downsample, half.fb_sigma, half.forward_downsample) == (2, 1.0, None)
    # 1 px at half resolution is 2 px at full; the other settings carry over.
    assert (full.downsample, full.fb_sigma, full.match_exposure, full.forward_downsample) == (1, 2.0, True, None)
    assert full.at_downsample(2) == PoseConfig().dis.__class__(match_exposure=True, forward_downsample=None)
    assert auto.at_downsample(1) == PoseConfig().dis.__class__(downsample=1, fb_sigma=2.0)


@pytest.mark.parametrize("flag,field", [
    ("--frontend-thresh", lambda cfg: cfg.tracker.window.edge_thresh),
    ("--backend-damping", lambda cfg: cfg.tracker.backend.ba.damping_scale),
])
def test_tracker_options_reach_the_tracker(tmp_path, capsys, flag, field):
    import argparse

    from wildpose.cli.pose import add_input_arguments, pose_config

    ap = argparse.ArgumentParser()
    add_input_arguments(ap)
    assert field(pose_config(ap.parse_args(["v.mp4", flag, "0.25"]))) == 0.25
    assert field(pose_config(ap.parse_args(["v.mp4"]))) == field(PoseConfig())
    seq = generate(SceneConfig(height=96, width=128, frames=3, motion="linear", dynamic=0, seed=0))
    write_tum(seq, tmp_path / "scene", video=False)
    with pytest.raises(SystemExit) as exit_:  # argparse refuses it before any work
        wp_pose([str(tmp_path / "scene"), "--intrinsics", *map(str, seq.intrinsics),
                 flag, "0", "--out", str(tmp_path / "o")])
    assert exit_.value.code == 2 and flag in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_missing_and_one_frame_inputs_are_refused(tmp_path, capsys):
    assert wp_pose([str(tmp_path / "nope.mp4"), "--intrinsics", "1", "1", "1", "1", "--out", str(tmp_path / "o")]) == 2
    assert "nope.mp4" in capsys.readouterr().err
    seq = generate(SceneConfig(height=96, width=128, frames=1, motion="linear", dynamic=0, seed=0))
    write_tum(seq, tmp_path / "one", video=False)
    args = [str(tmp_path / "one"), "--intrinsics", *map(str, seq.intrinsics), "--out", str(tmp_path / "o")]
    assert wp_pose(args) == 2
    assert "frame" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_static_camera_gives_identity_poses_with_a_warning(caplog):
    seq = generate(SceneConfig(height=96, width=128, frames=2, motion="linear", dynamic=0, seed=0))
    frames = np.repeat(seq.rgb[:1], 12, axis=0)
    with caplog.at_level(logging.WARNING):
        res, _ = estimate_poses(frames_from_arrays(frames), Calibration(np.asarray(seq.intrinsics)),
                                PoseConfig(), progress=False)
    assert "never moved" in caplog.text
    assert np.allclose(res.c2w, np.eye(4))


def test_learned_frontend_runs_through_wp_pose(tmp_path):
    """Random tiny networks in the published layouts, through the command-line path (the
    poses are meaningless; the plumbing is what is tested)."""
    import torch

    from wildpose.nets.checkpoint import save_checkpoint
    from wildpose.nets.mast3r import MASt3RBackbone, MASt3RConfig
    from wildpose.nets.model import WildPoseConfig, WildPoseNet

    torch.manual_seed(0)
    save_checkpoint(WildPoseNet(WildPoseConfig.tiny()), tmp_path / "wp.pth")
    save_checkpoint(MASt3RBackbone(MASt3RConfig.tiny()), tmp_path / "bb.pth")
    seq = generate(SceneConfig(height=120, width=160, frames=30, motion="lateral", dynamic=1, seed=2))
    write_tum(seq, tmp_path / "scene", video=False)
    out = tmp_path / "out"
    assert wp_pose([str(tmp_path / "scene"), "--intrinsics", *map(str, seq.intrinsics), "--out", str(out),
                    "--frontend", "learned", "--weights", str(tmp_path / "wp.pth"),
                    "--backbone", str(tmp_path / "bb.pth"), "--quiet"]) == 0
    poses = np.load(out / "poses.npz")
    assert poses["c2w"].shape == (30, 4, 4) and np.isfinite(poses["c2w"]).all()
    assert len(poses["keyframe_indices"]) >= 2
    assert np.load(out / "edges.npz")["masks"].shape[0] > 0


def test_keyframes_the_corners_cannot_place_raise_a_warning(caplog):
    # When the corners tracked from the previous keyframe never determine the new one's
    # pose (consecutive views barely overlap, e.g. a high --stride), the run says so.
    from wildpose.tracker.two_view import TwoViewConfig

    seq = generate(SceneConfig(height=120, width=160, frames=240, motion="handheld", dynamic=0,
                               seed=1))
    frames = frames_from_arrays(seq.rgb[::8])
    calib = Calibration(np.asarray(seq.intrinsics, dtype=np.float64))
    with caplog.at_level(logging.WARNING):
        res, _ = estimate_poses(frames, calib, progress=False)
    assert res.counts["placed_by_corners"] >= 10
    assert "barely overlap" not in caplog.text
    cfg = PoseConfig()
    cfg.tracker.two_view = TwoViewConfig(min_inliers=10 ** 6)  # no placement ever succeeds
    with caplog.at_level(logging.WARNING):
        res, _ = estimate_poses(frames, calib, cfg, progress=False)
    assert res.counts["placed_by_motion_model"] >= 10 and "placed_by_corners" not in res.counts
    assert "barely overlap" in caplog.text


def test_devices_this_machine_lacks_are_refused_up_front():
    import torch

    from wildpose.errors import InputError
    from wildpose.runtime import check_device

    assert check_device("cpu") == "cpu"
    with pytest.raises(InputError, match="only cpu, cuda and mps"):
        check_device("meta")
    with pytest.raises(InputError, match="unknown device 'gpu0'"):
        PoseConfig(device="gpu0")
    if not torch.cuda.is_available():
        with pytest.raises(InputError, match="CUDA is not available"):
            PoseConfig(device="cuda")
    else:
        with pytest.raises(InputError, match="CUDA device"):
            check_device(f"cuda:{torch.cuda.device_count()}")


def test_auto_device_is_cuda_only_where_the_machine_has_it():
    import torch

    from wildpose.errors import InputError
    from wildpose.runtime import resolve_device

    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    assert resolve_device("cpu") == torch.device("cpu")
    with pytest.raises(InputError, match="only cpu, cuda and mps"):
        resolve_device("meta")
