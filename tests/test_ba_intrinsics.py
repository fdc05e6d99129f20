"""The intrinsics as BA variables: analytic Jacobian against finite differences, recovery
of a wrong focal length / principal point, and holding them under degenerate motion."""

import pytest
import torch

from wildpose.ba import BAConfig, IntrinsicsBAConfig, bundle_adjust_intrinsics
from wildpose.ba.problems import make_problem
from wildpose.geometry.projective import INTRINSICS_VARIABLES, perturb_intrinsics, projective_transform


def _weights(valid):
    return valid[..., None].double().expand(-1, -1, -1, 2)


@pytest.mark.parametrize("pure_rotation", [False, True])
def test_intrinsics_jacobian_matches_finite_differences(pure_rotation):
    pb = make_problem(dtype=torch.float64, pure_rotation=pure_rotation)
    K = pb.intrinsics + torch.tensor([0.0, 0.0, 0.7, -0.4], dtype=torch.float64)
    k = len(INTRINSICS_VARIABLES)
    proj = projective_transform(pb.poses, pb.disps, K, pb.ii, pb.jj, jacobians=True, intrinsics_vars=k)
    eps = 1e-6
    for v in range(k):
        dk = torch.zeros(k, dtype=torch.float64)
        dk[v] = eps
        plus = projective_transform(pb.poses, pb.disps, perturb_intrinsics(K, dk), pb.ii, pb.jj).coords
        minus = projective_transform(pb.poses, pb.disps, perturb_intrinsics(K, -dk), pb.ii, pb.jj).coords
        fd = ((plus - minus) / (2 * eps)).permute(0, 3, 1, 2)
        assert torch.allclose(proj.Jk[:, v], fd, atol=1e-6 * fd.abs().max())


@pytest.mark.parametrize("pure_rotation", [False, True])
@pytest.mark.parametrize("variables", [1, 3])
def test_ba_recovers_the_intrinsics(pure_rotation, variables):
    """A 5 % wrong focal length (and a principal point half a pixel off) is recovered,
    for a travelling and for a purely rotating camera."""
    pb = make_problem(num_frames=8, num_edges=30, dtype=torch.float64, pure_rotation=pure_rotation)
    poses, disps = pb.perturbed(trans=0.02, rot_deg=1.0, disp_frac=0.1)
    K0 = pb.intrinsics * torch.tensor([1.05, 1.05, 1.0, 1.0], dtype=torch.float64)
    if variables == 3:
        K0 = K0 + torch.tensor([0.0, 0.0, 0.5, -0.5], dtype=torch.float64)
    eta = torch.full(pb.disps.shape, 1e-3, dtype=torch.float64)
    out = bundle_adjust_intrinsics(poses, disps, K0, pb.targets, _weights(pb.valid), eta, pb.ii, pb.jj,
                                   config=BAConfig(iterations=20, lm=1e-4, ep=1e-4),
                                   calib=IntrinsicsBAConfig(variables=variables))
    assert not out.posterior.held.any()
    assert torch.allclose(out.intrinsics, pb.intrinsics, rtol=1e-6, atol=1e-5)


@pytest.mark.parametrize("axis", ["sideways", "forward"])
def test_focal_is_held_under_pure_translation(axis):
    """Without rotation the focal length trades exactly against the sideways translation:
    the step must hold it at the start value and say so."""
    pb = make_problem(num_frames=8, num_edges=30, dtype=torch.float64)
    poses = pb.poses.clone()
    poses[:, 3:] = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64)
    if axis == "forward":
        poses[:, :3] = poses[:, [1, 2, 0]]
    proj = projective_transform(poses, pb.disps, pb.intrinsics, pb.ii, pb.jj)
    K0 = pb.intrinsics * torch.tensor([1.05, 1.05, 1.0, 1.0], dtype=torch.float64)
    eta = torch.full(pb.disps.shape, 1e-3, dtype=torch.float64)
    out = bundle_adjust_intrinsics(poses, pb.disps, K0, proj.coords, _weights(proj.valid), eta, pb.ii, pb.jj,
                                   config=BAConfig(iterations=3))
    assert bool(out.posterior.held[0])
    assert torch.equal(out.intrinsics, K0)
