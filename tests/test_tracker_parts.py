"""Tracker parts with exact answers: the disparity forward warp and the sparse placement of
a new keyframe."""

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from scipy.spatial.transform import Rotation

from wildpose.geometry.lie import se3_exp, se3_identity
from wildpose.geometry.projective import warp_disparity
from wildpose.synth import SceneConfig, generate
from wildpose.tracker.two_view import KeyframeLocator


def test_warp_disparity_of_a_plane_is_exact():
    K = torch.tensor([40.0, 40.0, 31.5, 23.5])
    disp = torch.full((48, 64), 0.5)  # a wall 2 m ahead
    for dz, expected in [(-0.5, 1 / 1.5), (0.5, 1 / 2.5)]:  # w2c z-shift -0.5: 0.5 m closer
        out = warp_disparity(se3_identity(), disp, se3_exp(torch.tensor([0, 0, dz, 0, 0, 0.0])), K)
        assert (out > 0).float().mean() > 0.5
        assert torch.allclose(out[out > 0], torch.tensor(expected), atol=1e-5)
    # A sideways turn: points leave on one side, and nothing lands on the other.
    out = warp_disparity(se3_identity(), disp, se3_exp(torch.tensor([0, 0, 0, 0, 0.3, 0.0])), K)
    covered = (out > 0).float().mean(0)
    assert covered[:5].max() == 0 or covered[-5:].max() == 0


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
