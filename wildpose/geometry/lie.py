"""Batched SO3 / SE3 / Sim3 on plain tensors.

Storage (last dimension), float32 or float64, any leading batch shape ``[...]``:

- unit quaternion ``[..., 4]`` = (qx, qy, qz, qw)  (scalar last, TUM order)
- SE3  ``[..., 7]`` = (tx, ty, tz, qx, qy, qz, qw)
- Sim3 ``[..., 8]`` = (tx, ty, tz, qx, qy, qz, qw, s)

Tangent vectors: se3 ``[..., 6]`` = (rho, phi) (translation part first), sim3
``[..., 7]`` = (rho, phi, sigma) with sigma = log(scale). ``exp`` maps a tangent vector to
the group; perturbations are applied on the left: ``T <- exp(xi) * T``.

SO3/SE3 use closed forms with Taylor branches near zero angle; the logarithm goes through
``atan2`` on the quaternion, which is stable up to and including an angle of pi. Sim3 uses
the matrix exponential of a block generator for its translation coupling, which is stable
for every angle and scale without special cases.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = [
    "quat_to_matrix", "matrix_to_quat", "quat_mul", "quat_conj", "quat_rotate",
    "so3_hat", "so3_exp", "so3_log",
    "se3_identity", "se3_exp", "se3_log", "se3_mul", "se3_inv", "se3_act", "se3_adjoint",
    "se3_to_matrix", "se3_from_matrix",
    "sim3_identity", "sim3_exp", "sim3_log", "sim3_mul", "sim3_inv", "sim3_act",
    "sim3_adjoint", "sim3_to_matrix", "sim3_from_matrix",
]


def _small_angle_threshold(dtype: torch.dtype) -> float:
    # Squared angle below which the Taylor series (kept to theta^4) is exact to rounding.
    return 1e-6 if dtype == torch.float64 else 1e-4


# ----------------------------------------------------------------------------- quaternions
def quat_conj(q: Tensor) -> Tensor:
    """Conjugate (= inverse for unit quaternions). q: [..., 4] xyzw."""
    return torch.cat([-q[..., :3], q[..., 3:]], dim=-1)


def quat_mul(a: Tensor, b: Tensor) -> Tensor:
    """Hamilton product a * b of xyzw quaternions [..., 4] (broadcasting)."""
    a, b = torch.broadcast_tensors(a, b)
    av, aw = a[..., :3], a[..., 3:]
    bv, bw = b[..., :3], b[..., 3:]
    v = aw * bv + bw * av + torch.cross(av, bv, dim=-1)
    w = aw * bw - (av * bv).sum(-1, keepdim=True)
    return torch.cat([v, w], dim=-1)


def _unit(q: Tensor) -> Tensor:
    # Long chains of compositions (tracking thousands of frames in float32) would otherwise
    # let the norm drift away from one.
    return q / q.norm(dim=-1, keepdim=True)


def quat_rotate(q: Tensor, x: Tensor) -> Tensor:
    """Rotate points x [..., 3] by unit quaternions q [..., 4] (broadcasting)."""
    qv, qw = q[..., :3], q[..., 3:]
    qv, x = torch.broadcast_tensors(qv, x)
    t = 2.0 * torch.cross(qv, x, dim=-1)
    return x + qw * t + torch.cross(qv, t, dim=-1)


def quat_to_matrix(q: Tensor) -> Tensor:
    """Rotation matrices [..., 3, 3] from unit quaternions [..., 4] (xyzw)."""
    x, y, z, w = q.unbind(-1)
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz, wx, wy, wz = x * y, x * z, y * z, w * x, w * y, w * z
    rows = [
        1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy),
        2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx),
        2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy),
    ]
    return torch.stack(rows, dim=-1).reshape(q.shape[:-1] + (3, 3))


def matrix_to_quat(R: Tensor) -> Tensor:
    """Unit quaternions [..., 4] (xyzw, qw >= 0) from rotation matrices [..., 3, 3].

    Each of the four classic formulas is exact where its pivot is large; per matrix the one
    with the largest pivot is used, so the result is stable for every rotation.
    """
    m = R
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    pivots = torch.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22,
                          1 - m00 + m11 - m22, 1 - m00 - m11 + m22], dim=-1)
    s = 2.0 * torch.sqrt(pivots.clamp(min=1e-12))  # s = 4 * (component of the pivot)
    d21, d02, d10 = m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]
    s21, s02, s10 = m[..., 2, 1] + m[..., 1, 2], m[..., 0, 2] + m[..., 2, 0], m[..., 1, 0] + m[..., 0, 1]
    cands = torch.stack([
        torch.stack([d21 / s[..., 0], d02 / s[..., 0], d10 / s[..., 0], s[..., 0] / 4], -1),
        torch.stack([s[..., 1] / 4, s10 / s[..., 1], s02 / s[..., 1], d21 / s[..., 1]], -1),
        torch.stack([s10 / s[..., 2], s[..., 2] / 4, s21 / s[..., 2], d02 / s[..., 2]], -1),
        torch.stack([s02 / s[..., 3], s21 / s[..., 3], s[..., 3] / 4, d10 / s[..., 3]], -1),
    ], dim=-2)
    best = pivots.argmax(-1)
    q = torch.gather(cands, -2, best[..., None, None].expand(best.shape + (1, 4))).squeeze(-2)
    q = torch.where(q[..., 3:] < 0, -q, q)
    return q / q.norm(dim=-1, keepdim=True)


# ----------------------------------------------------------------------------- SO3
def so3_hat(phi: Tensor) -> Tensor:
    """Skew-symmetric matrices [..., 3, 3] with hat(a) @ b = a x b, from phi [..., 3]."""
    x, y, z = phi.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], dim=-1).reshape(phi.shape[:-1] + (3, 3))


def _angle_terms(phi: Tensor):
    """theta^2, a safe theta (1 where small) and the small-angle mask, for phi [..., 3]."""
    theta2 = (phi * phi).sum(-1, keepdim=True)
    small = theta2 < _small_angle_threshold(phi.dtype)
    theta = torch.sqrt(torch.where(small, torch.ones_like(theta2), theta2))
    return theta2, theta, small


def so3_exp(phi: Tensor) -> Tensor:
    """Unit quaternions [..., 4] from rotation vectors phi [..., 3] (axis * angle)."""
    theta2, theta, small = _angle_terms(phi)
    half = theta / 2
    k_big = torch.sin(half) / theta
    k_small = 0.5 - theta2 / 48 + theta2 * theta2 / 3840
    w_small = 1 - theta2 / 8 + theta2 * theta2 / 384
    k = torch.where(small, k_small, k_big)
    w = torch.where(small, w_small, torch.cos(half))
    return torch.cat([k * phi, w], dim=-1)


def so3_log(q: Tensor) -> Tensor:
    """Rotation vectors [..., 3] (angle in [0, pi]) from unit quaternions [..., 4]."""
    q = torch.where(q[..., 3:] < 0, -q, q)  # the shorter of the two equivalent rotations
    v, w = q[..., :3], q[..., 3:]
    n2 = (v * v).sum(-1, keepdim=True)
    small = n2 < _small_angle_threshold(q.dtype) / 4
    n = torch.sqrt(torch.where(small, torch.ones_like(n2), n2))
    k_big = 2 * torch.atan2(n, w) / n
    w_safe = torch.where(small, w, torch.ones_like(w))
    k_small = 2 / w_safe * (1 - n2 / (3 * w_safe * w_safe))
    return torch.where(small, k_small, k_big) * v


def _so3_left_jacobian_terms(phi: Tensor):
    """Coefficients A = (1-cos)/theta^2 and B = (theta-sin)/theta^3 of V = I + A Phi + B Phi^2."""
    theta2, theta, small = _angle_terms(phi)
    a = torch.where(small, 0.5 - theta2 / 24 + theta2 * theta2 / 720,
                    (1 - torch.cos(theta)) / (theta * theta))
    b = torch.where(small, 1.0 / 6 - theta2 / 120 + theta2 * theta2 / 5040,
                    (theta - torch.sin(theta)) / (theta * theta * theta))
    return a, b, theta2, theta, small


def _cross_twice(phi: Tensor, x: Tensor):
    px = torch.cross(phi, x, dim=-1)
    return px, torch.cross(phi, px, dim=-1)


# ----------------------------------------------------------------------------- SE3
def se3_identity(*shape: int, dtype=torch.float32, device=None) -> Tensor:
    """Identity SE3 elements [*shape, 7]."""
    out = torch.zeros(*shape, 7, dtype=dtype, device=device)
    out[..., 6] = 1
    return out


def se3_exp(xi: Tensor) -> Tensor:
    """SE3 [..., 7] from twists xi [..., 6] = (rho, phi)."""
    rho, phi = xi[..., :3], xi[..., 3:]
    a, b, *_ = _so3_left_jacobian_terms(phi)
    p1, p2 = _cross_twice(phi.expand_as(rho), rho)
    t = rho + a * p1 + b * p2
    return torch.cat([t, so3_exp(phi)], dim=-1)


def se3_log(T: Tensor) -> Tensor:
    """Twists [..., 6] = (rho, phi) from SE3 [..., 7]; valid for rotation angles up to pi."""
    t, q = T[..., :3], T[..., 3:7]
    phi = so3_log(q)
    theta2, theta, small = _angle_terms(phi)
    half = theta / 2
    c_big = (1 - half / torch.tan(half)) / (theta * theta)
    c_small = 1.0 / 12 + theta2 / 720 + theta2 * theta2 / 30240
    c = torch.where(small, c_small, c_big)
    p1, p2 = _cross_twice(phi, t)
    rho = t - 0.5 * p1 + c * p2
    return torch.cat([rho, phi], dim=-1)


def se3_mul(a: Tensor, b: Tensor) -> Tensor:
    """Composition a * b of SE3 elements [..., 7] (broadcasting)."""
    ta, qa = a[..., :3], a[..., 3:7]
    tb, qb = b[..., :3], b[..., 3:7]
    return torch.cat([quat_rotate(qa, tb) + ta, _unit(quat_mul(qa, qb))], dim=-1)


def se3_inv(T: Tensor) -> Tensor:
    """Inverse of SE3 elements [..., 7]."""
    qi = quat_conj(T[..., 3:7])
    return torch.cat([-quat_rotate(qi, T[..., :3]), qi], dim=-1)


def se3_act(T: Tensor, x: Tensor) -> Tensor:
    """Apply SE3 [..., 7] to points [..., 3] (broadcasting): R x + t."""
    return quat_rotate(T[..., 3:7], x) + T[..., :3]


def se3_adjoint(T: Tensor) -> Tensor:
    """Adjoint matrices [..., 6, 6] with T exp(xi) T^-1 = exp(Ad_T xi), xi = (rho, phi)."""
    R = quat_to_matrix(T[..., 3:7])
    tR = so3_hat(T[..., :3]) @ R
    z = torch.zeros_like(R)
    top = torch.cat([R, tR], dim=-1)
    bottom = torch.cat([z, R], dim=-1)
    return torch.cat([top, bottom], dim=-2)


def se3_to_matrix(T: Tensor) -> Tensor:
    """Homogeneous matrices [..., 4, 4] from SE3 [..., 7]."""
    R = quat_to_matrix(T[..., 3:7])
    top = torch.cat([R, T[..., :3, None]], dim=-1)
    bottom = torch.zeros_like(top[..., :1, :])
    bottom[..., 0, 3] = 1
    return torch.cat([top, bottom], dim=-2)


def se3_from_matrix(M: Tensor) -> Tensor:
    """SE3 [..., 7] from homogeneous matrices [..., 4, 4] (or [..., 3, 4])."""
    return torch.cat([M[..., :3, 3], matrix_to_quat(M[..., :3, :3])], dim=-1)


# ----------------------------------------------------------------------------- Sim3
def sim3_identity(*shape: int, dtype=torch.float32, device=None) -> Tensor:
    """Identity Sim3 elements [*shape, 8]."""
    out = torch.zeros(*shape, 8, dtype=dtype, device=device)
    out[..., 6] = 1
    out[..., 7] = 1
    return out


def _sim3_translation_coupling(phi: Tensor, sigma: Tensor) -> Tensor:
    """W(phi, sigma) = int_0^1 exp(u (sigma I + hat(phi))) du as [..., 3, 3].

    It is the upper-right block of expm([[sigma I + hat(phi), I], [0, 0]]), which is well
    conditioned for every angle and scale, so no branch is needed.
    """
    A = so3_hat(phi) + sigma[..., None] * torch.eye(3, dtype=phi.dtype, device=phi.device)
    gen = torch.zeros(phi.shape[:-1] + (6, 6), dtype=phi.dtype, device=phi.device)
    gen[..., :3, :3] = A
    gen[..., :3, 3:] = torch.eye(3, dtype=phi.dtype, device=phi.device)
    return torch.linalg.matrix_exp(gen)[..., :3, 3:]


def sim3_exp(xi: Tensor) -> Tensor:
    """Sim3 [..., 8] from tangent vectors [..., 7] = (rho, phi, sigma)."""
    rho, phi, sigma = xi[..., :3], xi[..., 3:6], xi[..., 6:7]
    W = _sim3_translation_coupling(phi, sigma)
    t = (W @ rho[..., None])[..., 0]
    return torch.cat([t, so3_exp(phi), torch.exp(sigma)], dim=-1)


def sim3_log(T: Tensor) -> Tensor:
    """Tangent vectors [..., 7] = (rho, phi, sigma) from Sim3 [..., 8]."""
    phi = so3_log(T[..., 3:7])
    sigma = torch.log(T[..., 7:8])
    W = _sim3_translation_coupling(phi, sigma)
    rho = torch.linalg.solve(W, T[..., :3, None])[..., 0]
    return torch.cat([rho, phi, sigma], dim=-1)


def sim3_mul(a: Tensor, b: Tensor) -> Tensor:
    """Composition a * b of Sim3 elements [..., 8] (broadcasting)."""
    t = a[..., 7:8] * quat_rotate(a[..., 3:7], b[..., :3]) + a[..., :3]
    return torch.cat([t, _unit(quat_mul(a[..., 3:7], b[..., 3:7])), a[..., 7:8] * b[..., 7:8]], dim=-1)


def sim3_inv(T: Tensor) -> Tensor:
    """Inverse of Sim3 elements [..., 8]."""
    qi = quat_conj(T[..., 3:7])
    s_inv = 1.0 / T[..., 7:8]
    return torch.cat([-s_inv * quat_rotate(qi, T[..., :3]), qi, s_inv], dim=-1)


def sim3_act(T: Tensor, x: Tensor) -> Tensor:
    """Apply Sim3 [..., 8] to points [..., 3]: s R x + t."""
    return T[..., 7:8] * quat_rotate(T[..., 3:7], x) + T[..., :3]


def sim3_adjoint(T: Tensor) -> Tensor:
    """Adjoint matrices [..., 7, 7] with T exp(xi) T^-1 = exp(Ad_T xi), xi = (rho, phi, sigma)."""
    R = quat_to_matrix(T[..., 3:7])
    s = T[..., 7:8, None]
    t = T[..., :3]
    out = torch.zeros(T.shape[:-1] + (7, 7), dtype=T.dtype, device=T.device)
    out[..., :3, :3] = s * R
    out[..., :3, 3:6] = so3_hat(t) @ R
    out[..., :3, 6] = -t
    out[..., 3:6, 3:6] = R
    out[..., 6, 6] = 1
    return out


def sim3_to_matrix(T: Tensor) -> Tensor:
    """Homogeneous matrices [..., 4, 4] (upper-left block s R) from Sim3 [..., 8]."""
    M = se3_to_matrix(T[..., :7])
    scale = torch.ones_like(M)
    scale[..., :3, :3] = T[..., 7:8, None]
    return M * scale


def sim3_from_matrix(M: Tensor) -> Tensor:
    """Sim3 [..., 8] from homogeneous matrices [..., 4, 4] whose upper-left block is s R."""
    sR = M[..., :3, :3]
    s = torch.linalg.det(sR).abs().pow(1.0 / 3)
    q = matrix_to_quat(sR / s[..., None, None])
    return torch.cat([M[..., :3, 3], q, s[..., None]], dim=-1)
