"""SO3/SE3/Sim3 and projective ops against scipy, kornia and finite differences."""

import math

import kornia
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from wildpose.geometry import (
    backproject,
    matrix_to_quat,
    project,
    projective_transform,
    quat_to_matrix,
    se3_act,
    se3_adjoint,
    se3_exp,
    se3_from_matrix,
    se3_inv,
    se3_log,
    se3_mul,
    se3_to_matrix,
    sim3_act,
    sim3_adjoint,
    sim3_exp,
    sim3_from_matrix,
    sim3_inv,
    sim3_log,
    sim3_mul,
    sim3_to_matrix,
    so3_exp,
    so3_log,
)

D = torch.float64


def rotvecs(n, seed=0):
    """Random rotation vectors covering all magnitudes, plus tiny and near-pi ones."""
    g = torch.Generator().manual_seed(seed)
    axes = torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=D), dim=-1)
    angles = torch.cat([torch.rand(n - 6, generator=g, dtype=D) * math.pi,
                        torch.tensor([0.0, 1e-9, 1e-5, 1e-3, math.pi - 1e-7, math.pi - 1e-4], dtype=D)])
    return axes * angles[:, None]


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-12), (torch.float32, 2e-6)])
def test_so3_against_scipy(dtype, tol):
    phi = rotvecs(64).to(dtype)
    q = so3_exp(phi)
    ref = Rotation.from_rotvec(phi.double().numpy())
    # same rotation (quaternions up to sign)
    assert np.abs(quat_to_matrix(q).double().numpy() - ref.as_matrix()).max() < 10 * tol
    back = so3_log(q)
    # near pi the axis sign is ambiguous: compare rotations, and vectors away from pi
    far = phi.norm(dim=-1) < math.pi - 1e-3
    assert (back[far] - phi[far]).abs().max() < 50 * tol
    assert np.abs(Rotation.from_rotvec(back.double().numpy()).as_matrix() - ref.as_matrix()).max() < 50 * tol
    # matrix -> quaternion agrees with scipy (TUM order xyzw, sign fixed to qw >= 0)
    qs = ref.as_quat()
    qs = qs * np.sign(qs[:, 3:] + 1e-300)
    qm = matrix_to_quat(torch.tensor(ref.as_matrix(), dtype=dtype)).double().numpy()
    qm = qm * np.sign(qm[:, 3:] + 1e-300)
    assert np.abs(qm - qs).max() < 50 * tol


def test_se3_exp_log_against_kornia_and_round_trip():
    phi = rotvecs(40)
    rho = torch.randn(40, 3, generator=torch.Generator().manual_seed(3), dtype=D)
    xi = torch.cat([rho, phi], -1)
    T = se3_exp(xi)
    M = se3_to_matrix(T)
    # kornia's Se3 twist is (v, omega) too
    Mk = kornia.geometry.liegroup.Se3.exp(xi).matrix()
    assert (M - Mk).abs().max() < 1e-10
    far = phi.norm(dim=-1) < math.pi - 1e-3
    assert (se3_log(T)[far] - xi[far]).abs().max() < 1e-9
    # near pi: log is a valid preimage
    assert (se3_to_matrix(se3_exp(se3_log(T))) - M).abs().max() < 1e-9
    assert (se3_to_matrix(se3_from_matrix(M)) - M).abs().max() < 1e-12


def test_se3_compose_inverse_act_adjoint():
    g = torch.Generator().manual_seed(5)
    a = se3_exp(torch.randn(10, 6, generator=g, dtype=D))
    b = se3_exp(torch.randn(10, 6, generator=g, dtype=D))
    x = torch.randn(10, 3, generator=g, dtype=D)
    Ma, Mb = se3_to_matrix(a), se3_to_matrix(b)
    assert (se3_to_matrix(se3_mul(a, b)) - Ma @ Mb).abs().max() < 1e-12
    assert (se3_to_matrix(se3_inv(a)) - torch.linalg.inv(Ma)).abs().max() < 1e-12
    assert (se3_act(a, x) - (Ma[:, :3, :3] @ x[..., None])[..., 0] - Ma[:, :3, 3]).abs().max() < 1e-12
    e = torch.randn(10, 6, generator=g, dtype=D) * 0.3
    lhs = se3_to_matrix(se3_exp((se3_adjoint(a) @ e[..., None])[..., 0]))
    assert (lhs - Ma @ se3_to_matrix(se3_exp(e)) @ torch.linalg.inv(Ma)).abs().max() < 1e-11
    # against scipy for the rotation part of the composition
    ra = Rotation.from_quat(a[:, 3:7].numpy())
    rb = Rotation.from_quat(b[:, 3:7].numpy())
    assert np.abs((ra * rb).as_matrix() - quat_to_matrix(se3_mul(a, b)[:, 3:7]).numpy()).max() < 1e-12


def test_sim3_group_operations():
    g = torch.Generator().manual_seed(7)
    xi = torch.cat([torch.randn(20, 3, generator=g, dtype=D), rotvecs(20, 1),
                    torch.randn(20, 1, generator=g, dtype=D)], -1)
    xi[0, 3:] = 0  # zero rotation and zero log-scale
    xi[1, 6] = 0
    T = sim3_exp(xi)
    far = xi[:, 3:6].norm(dim=-1) < math.pi - 1e-3
    assert (sim3_log(T)[far] - xi[far]).abs().max() < 1e-9
    M = sim3_to_matrix(T)
    # exp agrees with the matrix exponential of the 4x4 generator
    gen = torch.zeros(20, 4, 4, dtype=D)
    gen[:, :3, :3] = kornia.geometry.conversions.vector_to_skew_symmetric_matrix(xi[:, 3:6]) \
        + xi[:, 6, None, None] * torch.eye(3, dtype=D)
    gen[:, :3, 3] = xi[:, :3]
    assert (M - torch.linalg.matrix_exp(gen)).abs().max() < 1e-10
    S = sim3_exp(torch.randn(20, 7, generator=g, dtype=D) * 0.5)
    MS = sim3_to_matrix(S)
    assert (sim3_to_matrix(sim3_mul(T, S)) - M @ MS).abs().max() < 1e-10
    assert (sim3_to_matrix(sim3_inv(T)) - torch.linalg.inv(M)).abs().max() < 1e-10
    x = torch.randn(20, 3, generator=g, dtype=D)
    assert (sim3_act(T, x) - (M[:, :3, :3] @ x[..., None])[..., 0] - M[:, :3, 3]).abs().max() < 1e-10
    e = torch.randn(20, 7, generator=g, dtype=D) * 0.3
    lhs = sim3_to_matrix(sim3_exp((sim3_adjoint(T) @ e[..., None])[..., 0]))
    assert (lhs - M @ sim3_to_matrix(sim3_exp(e)) @ torch.linalg.inv(M)).abs().max() < 1e-10
    assert (sim3_to_matrix(sim3_from_matrix(M)) - M).abs().max() < 1e-10


def test_tum_order_matches_scipy():
    q = torch.tensor(Rotation.random(5, random_state=1).as_quat())  # scipy: xyzw, like TUM
    assert np.abs(quat_to_matrix(q).numpy() - Rotation.from_quat(q.numpy()).as_matrix()).max() < 1e-12


def test_projection_round_trip_and_kornia():
    h, w = 6, 8
    K = torch.tensor([7.0, 6.5, 3.4, 2.6], dtype=D)
    disp = 0.2 + torch.rand(2, h, w, generator=torch.Generator().manual_seed(0), dtype=D)
    X = backproject(disp, K)
    pts = X[..., :3] / X[..., 3:]
    uv = project(pts, K)
    v, u = torch.meshgrid(torch.arange(h, dtype=D), torch.arange(w, dtype=D), indexing="ij")
    assert (uv[..., 0] - u).abs().max() < 1e-12 and (uv[..., 1] - v).abs().max() < 1e-12
    Km = torch.tensor([[K[0], 0, K[2]], [0, K[1], K[3]], [0, 0, 1]], dtype=D)
    ref = kornia.geometry.depth.depth_to_3d_v2(1 / disp, Km.expand(2, 3, 3))
    assert (ref - pts).abs().max() < 1e-12


def _fd_problem(rot_angle):
    g = torch.Generator().manual_seed(11)
    n, h, w = 3, 4, 5
    axes = torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=D), dim=-1)
    poses = torch.cat([torch.randn(n, 3, generator=g, dtype=D) * 0.3,
                       so3_exp(axes * rot_angle)], -1)
    poses[0] = torch.tensor([0, 0, 0, 0, 0, 0, 1], dtype=D)
    disps = 0.3 + 0.2 * torch.rand(n, h, w, generator=g, dtype=D)
    K = torch.tensor([5.0, 5.5, 2.0, 1.5], dtype=D)
    ii, jj = torch.tensor([0, 1, 2, 0]), torch.tensor([1, 2, 0, 2])
    return poses, disps, K, ii, jj


@pytest.mark.parametrize("angle", [0.0, 1e-7, 0.7, math.pi - 1e-6])
def test_projection_jacobians_against_finite_differences(angle):
    poses, disps, K, ii, jj = _fd_problem(angle)
    proj = projective_transform(poses, disps, K, ii, jj, jacobians=True, min_depth=-1e9)
    eps = 1e-6
    worst = 0.0
    for k in range(6):
        d = torch.zeros(6, dtype=D)
        d[k] = eps
        for which, J in (("i", proj.Ji), ("j", proj.Jj)):
            idx = ii if which == "i" else jj
            num = 0
            for sgn in (1, -1):
                # each edge perturbs its own pose: evaluate edge by edge
                num = num + sgn * torch.stack([
                    projective_transform(_perturb(poses, int(idx[e]), sgn * d), disps, K,
                                         ii[e:e + 1], jj[e:e + 1]).coords[0]
                    for e in range(len(ii))])
            num = num / (2 * eps)
            worst = max(worst, _rel(J[:, k].permute(0, 2, 3, 1), num))
    num = torch.stack([
        (projective_transform(poses, _bump(disps, int(ii[e]), eps), K, ii[e:e + 1], jj[e:e + 1]).coords[0]
         - projective_transform(poses, _bump(disps, int(ii[e]), -eps), K, ii[e:e + 1], jj[e:e + 1]).coords[0])
        / (2 * eps) for e in range(len(ii))])
    worst = max(worst, _rel(proj.Jd.permute(0, 2, 3, 1), num))
    assert worst < 1e-6


def _perturb(poses, k, d):
    p = poses.clone()
    p[k] = se3_mul(se3_exp(d), poses[k])
    return p


def _bump(disps, k, eps):
    d = disps.clone()
    d[k] = d[k] + eps
    return d


def _rel(a, b):
    return float(((a - b).abs() / (b.abs() + 1e-3)).max())


def test_exp_log_gradients_are_finite_at_zero_and_pi():
    for angle in (0.0, math.pi - 1e-6):
        xi = torch.tensor([[0.1, 0.2, 0.3, angle, 0.0, 0.0]], dtype=D, requires_grad=True)
        se3_log(se3_exp(xi)).sum().backward()
        assert torch.isfinite(xi.grad).all()
