"""The sparse placement of a new keyframe, against exact synthetic geometry."""

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from scipy.spatial.transform import Rotation

from wildpose.synth import SceneConfig, generate
from wildpose.tracker.two_view import KeyframeLocator


def _gt_disparity(seq, k):
    return F.avg_pool2d(torch.from_numpy(1 / seq.depth[k])[None, None].float(), 8)[0, 0].numpy()


@pytest.mark.parametrize("motion", ["handheld", "rotation"])
def test_keyframe_locator_recovers_large_motions(motion):
    seq = generate(SceneConfig(height=240, width=320, frames=12, motion=motion, dynamic=0,
                               speed_px=12, seed=4))
    loc = KeyframeLocator(seq.intrinsics)
    first = loc.describe(seq.rgb[0])
    for k in (3, 11):
        R, t = loc.locate(first, _gt_disparity(seq, 0), loc.describe(seq.rgb[k]))
        G = np.linalg.inv(seq.c2w[k]) @ seq.c2w[0]
        angle = np.degrees(np.linalg.norm(Rotation.from_matrix(G[:3, :3]).as_rotvec()))
        err = np.degrees(np.linalg.norm(Rotation.from_matrix(R.T @ G[:3, :3]).as_rotvec()))
        assert angle > 2.5 and err < 0.05 * angle + 0.1, (k, angle, err)
        # Metric translation from the disparity (pure rotation: close to zero).
        assert np.linalg.norm(t - G[:3, 3]) < 0.05 * max(np.linalg.norm(G[:3, 3]), 0.2)


def test_keyframe_locator_refuses_unrelated_views():
    a = generate(SceneConfig(height=240, width=320, frames=2, motion="linear", dynamic=0, seed=1))
    b = generate(SceneConfig(height=240, width=320, frames=2, motion="linear", dynamic=0, seed=2))
    loc = KeyframeLocator(a.intrinsics)
    assert loc.locate(loc.describe(a.rgb[0]), _gt_disparity(a, 0), loc.describe(b.rgb[1])) is None
