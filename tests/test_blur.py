"""Motion-blur detection: the frames named blurred in the output are the blurred ones."""

import logging

import cv2
import numpy as np
import pytest

from wildpose.io import Calibration, frames_from_arrays
from wildpose.pipeline import PoseConfig, estimate_poses
from wildpose.synth import SceneConfig, generate
from wildpose.synth.config import PhotometricConfig
from wildpose.tracker.blur import blurred_frames, frame_runs, sharpness

BLURRED = range(12, 18)


@pytest.fixture(scope="module")
def scenes():
    """The same handheld scene rendered sharp and with the shutter open all frame long."""
    cfg = dict(height=240, width=320, frames=40, motion="handheld", dynamic=0, seed=1)
    sharp = generate(SceneConfig(**cfg))
    smeared = generate(SceneConfig(**cfg, photometric=PhotometricConfig(motion_blur=1.0)))
    return sharp, smeared


def spliced(scenes):
    sharp, smeared = scenes
    rgb = np.array(sharp.rgb)
    rgb[list(BLURRED)] = np.array(smeared.rgb)[list(BLURRED)]
    return rgb


def test_rendered_motion_blur_is_found_frame_by_frame(scenes):
    rgb = spliced(scenes)
    flags = blurred_frames(np.array([sharpness(im) for im in rgb]))
    assert np.flatnonzero(flags).tolist() == list(BLURRED)
    # Input indices of a strided selection, and short gaps merged into one stretch.
    assert frame_runs(flags, np.arange(40) * 3) == [[36, 51]]
    gappy = np.zeros(40, bool)
    gappy[[5, 6, 9, 20]] = True
    assert frame_runs(gappy, np.arange(40)) == [[5, 9], [20, 20]]


def test_a_video_soft_throughout_is_not_flagged(scenes):
    soft = [cv2.GaussianBlur(im, (0, 0), 2.0) for im in scenes[0].rgb]
    assert not blurred_frames(np.array([sharpness(im) for im in soft])).any()
    assert sharpness(soft[0]) < 0.5 * sharpness(scenes[0].rgb[0])


def test_the_tracker_reports_the_blurred_stretch(scenes, caplog):
    sharp = scenes[0]
    calib = Calibration(np.asarray(sharp.intrinsics, dtype=np.float64))
    with caplog.at_level(logging.WARNING):
        res, _ = estimate_poses(frames_from_arrays(spliced(scenes), sharp.timestamps), calib,
                                PoseConfig(), progress=False)
    assert res.blurred_runs == [[BLURRED[0], BLURRED[-1]]]
    assert res.counts["blurred_frames"] == len(BLURRED)
    assert res.sharpness.shape == (40,)
    assert "6 of 40 frames are motion-blurred" in caplog.text and "12-17" in caplog.text
