"""Unknown intrinsics: the focal length's start from tracked corners on generated scenes of
known focal length, the degenerate motions, the pose stage with ``auto`` intrinsics, and
the command-line words."""

import json
import logging

import numpy as np
import pytest

from wildpose.errors import InputError
from wildpose.io.intrinsics import AutoIntrinsics, Calibration, auto_intrinsics, input_intrinsics
from wildpose.io.preprocess import Preprocessor
from wildpose.synth import SceneConfig, generate
from wildpose.tracker.calibration import CornerViews, estimate_start, focal_for_fov, fov_for_focal

H, W = 240, 320


def _scene(motion: str, fov: float, frames: int = 40, seed: int = 1):
    f = focal_for_fov(fov, W)
    return generate(SceneConfig(height=H, width=W, frames=frames, motion=motion, dynamic=1, seed=seed,
                                intrinsics=(f, f, (W - 1) / 2, (H - 1) / 2)))


def _start(seq, **kw):
    views = CornerViews()
    for image in seq.rgb:
        if not views.add(image):
            break
    return estimate_start(views, (H, W), **kw)


@pytest.mark.parametrize("motion, fov", [("handheld", 45.0), ("handheld", 90.0), ("rotation", 65.0),
                                         ("rotation_multi", 80.0)])
def test_start_finds_the_focal_length(motion, fov):
    """The start is within 6 % (the global BAs refine it); its standard deviation is finite
    and says the views constrain it (it misses errors all corners share: a lower bound)."""
    seq = _scene(motion, fov)
    start = _start(seq)
    assert start.constrained and start.method == "sweep"
    err = abs(start.intrinsics[0] / seq.intrinsics[0] - 1)
    assert err < 0.06 and 0 < start.focal_std < 0.1
    assert np.allclose(start.intrinsics[2:], seq.intrinsics[2:])


def test_start_ignores_a_moving_object():
    """A moving object holds a fifth of the corners (56 of 300) and drags the focal length
    of a fit to all of them 20 % off; the epipolar screen and the trimming drop them."""
    seq = _scene("handheld", 60.0, seed=2)
    start = _start(seq)
    assert start.constrained
    assert abs(start.intrinsics[0] / seq.intrinsics[0] - 1) < 0.03
    assert start.corners < 250


def test_start_from_a_hint_refines_it():
    seq = _scene("handheld", 60.0)
    start = _start(seq, fov_hint_deg=75.0)
    assert start.constrained and start.method == "hint"
    assert abs(start.intrinsics[0] / seq.intrinsics[0] - 1) < 0.06


def test_pure_translation_falls_back_with_a_warning(caplog):
    """Without rotation the tracks do not constrain the focal length: the start is the hint."""
    seq = _scene("linear", 50.0)
    with caplog.at_level(logging.WARNING):
        start = _start(seq, fov_hint_deg=70.0)
    assert not start.constrained and start.method == "hint"
    assert start.intrinsics[0] == pytest.approx(focal_for_fov(70.0, W))
    assert "does not constrain the focal length" in caplog.text


def test_static_camera_falls_back_to_the_default():
    seq = _scene("static", 50.0, frames=12)
    start = _start(seq)
    assert not start.constrained and start.method == "default"
    assert fov_for_focal(start.intrinsics[0], W) == pytest.approx(60.0)


def test_auto_words_and_hint():
    assert auto_intrinsics("auto") == AutoIntrinsics(False, None)
    assert auto_intrinsics(["AUTO-PP"], 55.0) == AutoIntrinsics(True, 55.0)
    assert auto_intrinsics(["500", "500", "320", "240"]) is None
    with pytest.raises(InputError, match="needs --intrinsics auto"):
        auto_intrinsics(["500", "500", "320", "240"], 55.0)
    with pytest.raises(InputError, match="between 1 and 170"):
        AutoIntrinsics(fov_hint_deg=200.0)


def test_input_intrinsics_inverts_the_preprocessing():
    K = np.array([400.0, 410.0, 330.0, 230.0])
    pre = Preprocessor(Calibration(K), (480, 650), target_area=384 * 512)
    assert np.allclose(input_intrinsics(pre.intrinsics, pre.scale, pre.crop), K)


def test_pose_stage_with_auto_intrinsics(tmp_path):
    """run_pose estimates the focal length within 3 %, writes it with its uncertainty to
    run.json and poses.npz."""
    from wildpose.pipeline import run_pose

    seq = _scene("handheld", 50.0, frames=48)
    out = run_pose(list(seq.rgb), "auto", tmp_path / "out", progress=False)
    info = json.loads((out / "run.json").read_text())["calibration"]
    npz = np.load(out / "poses.npz")
    f_true = seq.intrinsics[0]
    assert abs(info["intrinsics_input"][0] / f_true - 1) < 0.03
    assert np.isfinite(info["focal_std"]) and info["constrained"]
    assert np.allclose(npz["intrinsics_input"], info["intrinsics_input"])
    assert npz["intrinsics"][0] == pytest.approx(info["intrinsics"][0])


def test_two_frame_clip_with_auto_intrinsics(tmp_path, caplog):
    """Too short a clip to constrain anything: it still runs, warns and keeps the start."""
    from wildpose.pipeline import run_pose

    seq = _scene("handheld", 50.0, frames=2)
    with caplog.at_level(logging.WARNING):
        out = run_pose(list(seq.rgb), "auto", tmp_path / "out", progress=False, fov_hint=55.0)
    info = json.loads((out / "run.json").read_text())["calibration"]
    assert not info["constrained"]
    assert info["fov_deg"] == pytest.approx(55.0, abs=0.5)
    assert "focal length" in caplog.text
