"""The tracker given the ground truth's flow: what is left is the error of everything else."""

import numpy as np
import pytest
import torch

from eval.metrics.trajectory import ate
from wildpose.frontend.oracle import GroundTruthFlowOperator
from wildpose.geometry.lie import se3_from_matrix, se3_inv
from wildpose.geometry.projective import projective_transform
from wildpose.io import Calibration, frames_from_arrays
from wildpose.pipeline import PoseConfig, estimate_poses, working_preprocessor
from wildpose.synth import SceneConfig, generate


@pytest.fixture(scope="module")
def scene():
    seq = generate(SceneConfig(height=240, width=320, frames=60, motion="handheld", dynamic=0, seed=3))
    source = frames_from_arrays(seq.rgb, seq.timestamps)
    calib = Calibration(np.asarray(seq.intrinsics, dtype=np.float64))
    pre = working_preprocessor(PoseConfig(), calib, source)
    depth = {f: torch.from_numpy(pre.depth(seq.depth[f].astype(np.float32))) for f in range(len(seq))}
    return seq, source, calib, pre, depth


def oracle(scene, noise=0.0):
    seq, _, _, pre, depth = scene
    return GroundTruthFlowOperator.from_depth({f: seq.c2w[f] for f in range(len(seq))}, depth,
                                              pre.intrinsics, noise_px=noise)


def track(scene, noise):
    seq, source, calib, _, _ = scene
    res, _ = estimate_poses(source, calib, PoseConfig(), operator=oracle(scene, noise), progress=False)
    kf = res.keyframe_positions
    extent = float(np.linalg.norm(np.ptp(seq.c2w[:, :3, 3], axis=0)))
    return ate(res.c2w[kf], seq.c2w[kf]).rmse / extent, ate(res.c2w, seq.c2w).rmse / extent, len(kf)


def test_targets_are_the_ground_truth_geometry_and_their_noise_persists(scene):
    seq, _, _, pre, _ = scene
    op = oracle(scene)
    feats = lambda fs: {"frame_index": torch.tensor(fs)}  # noqa: E731
    fi, fj = feats([4, 10, 10]), feats([10, 4, 20])
    # The induced coordinates of the true poses and 1/8-res disparity are the targets.
    w2c = se3_inv(se3_from_matrix(torch.from_numpy(seq.c2w[[4, 10, 20]]))).float()
    rows = {4: 0, 10: 1, 20: 2}
    ii = torch.tensor([rows[f] for f in (4, 10, 10)])
    jj = torch.tensor([rows[f] for f in (10, 4, 20)])
    disps = op.disps[[4, 10, 20]]
    true = projective_transform(w2c, disps, op.intrinsics, ii, jj)
    upd, _ = op.update(fi, fj, op.init_edges(fi, fj), true.coords, true.valid)
    seen = upd.weight[..., 0] > 0
    assert seen.float().mean() > 0.5
    assert torch.allclose(upd.target[seen], true.coords[seen], atol=1e-4)
    # Noise: drawn once per pair, the same at every update, different between pairs.
    noisy = oracle(scene, noise=0.3)
    state = noisy.init_edges(fi, fj)
    a, _ = noisy.update(fi, fj, state, true.coords, true.valid)
    b, _ = noisy.update(fi, fj, noisy.init_edges(fi, fj), true.coords, true.valid)
    assert torch.equal(a.target, b.target)
    err = a.target - upd.target
    assert 0.25 < float(err.std()) < 0.35
    assert float((err[0] - err[1]).abs().mean()) > 0.1


def test_exact_flow_gives_the_keyframes_exactly(scene):
    kf_err, all_err, n_kf = track(scene, 0.0)
    assert n_kf >= 5
    assert kf_err < 1e-4, f"keyframe ATE {kf_err:.2e} of the trajectory's extent"
    # Frames between keyframes are placed by the filler's motion-only BA.
    assert all_err < 5e-3, f"all-frame ATE {all_err:.2e} of the trajectory's extent"


def test_noisy_flow_degrades_gracefully(scene):
    # Persistent noise of 0.3 cells, about DIS's median error on sharp real frames:
    # thousands of cells per edge average it out.
    kf_err, _, _ = track(scene, 0.3)
    assert kf_err < 5e-3, f"keyframe ATE {kf_err:.2e} of the trajectory's extent"
