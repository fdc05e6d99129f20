"""Pinhole projection with inverse depth, and the flow that camera motion induces.

Conventions: OpenCV camera axes, pixel centres at integer coordinates, intrinsics
``[4] = (fx, fy, cx, cy)`` (or one row per frame, ``[N, 4]``), keyframe poses
``[N, 7]`` world-to-camera SE3 (see :mod:`wildpose.geometry.lie`), disparity = inverse depth.

A pixel p = (u, v) with disparity d is the homogeneous point
``X = ((u - cx) / fx, (v - cy) / fy, 1, d)``, i.e. the 3-D point ``X[:3] / d``. Transforming
it by ``G = (R, t)`` gives ``(R X[:3] + t d, d)``; the projection only needs the ratio of the
first three coordinates, so points at infinity (d = 0) are handled without division by d.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from .lie import quat_to_matrix, se3_adjoint, se3_inv, se3_mul

__all__ = ["pixel_grid", "pixel_rays", "backproject", "project", "Projection",
           "projective_transform", "induced_flow", "INTRINSICS_VARIABLES", "perturb_intrinsics"]

INTRINSICS_VARIABLES = ("log_focal", "cx", "cy")
"""The intrinsics variables of :func:`projective_transform`'s ``Jk``, in order: the log of a
common scale of fx and fy (their ratio kept: square pixels stay square), then the principal
point in pixels. A Jacobian over the first k of them has k rows."""


def perturb_intrinsics(intrinsics: Tensor, dk: Tensor) -> Tensor:
    """Intrinsics [4] moved by the first ``len(dk)`` :data:`INTRINSICS_VARIABLES`."""
    scale = torch.exp(dk[0])
    out = torch.stack([intrinsics[0] * scale, intrinsics[1] * scale, intrinsics[2], intrinsics[3]])
    if dk.numel() > 1:
        out = out + torch.cat([dk.new_zeros(2), dk[1:3]])
    return out


def pixel_grid(h: int, w: int, dtype=torch.float32, device=None) -> Tensor:
    """Pixel coordinates [h, w, 2] = (u, v), u along columns."""
    v, u = torch.meshgrid(torch.arange(h, dtype=dtype, device=device),
                          torch.arange(w, dtype=dtype, device=device), indexing="ij")
    return torch.stack([u, v], dim=-1)


def _split_intrinsics(intrinsics: Tensor):
    # [..., 4] -> four tensors shaped [..., 1, 1] to broadcast over an image.
    return [c[..., None, None] for c in intrinsics.unbind(-1)]


def backproject(disps: Tensor, intrinsics: Tensor) -> Tensor:
    """Homogeneous points [..., h, w, 4] = (x, y, 1, d) from disparity maps [..., h, w]."""
    h, w = disps.shape[-2:]
    fx, fy, cx, cy = _split_intrinsics(intrinsics)
    grid = pixel_grid(h, w, disps.dtype, disps.device)
    x = (grid[..., 0] - cx) / fx
    y = (grid[..., 1] - cy) / fy
    x, y, _ = torch.broadcast_tensors(x, y, disps)
    return torch.stack([x, y, torch.ones_like(disps), disps], dim=-1)


def project(points: Tensor, intrinsics: Tensor, eps: float = 1e-6) -> Tensor:
    """Pixel coordinates [..., h, w, 2] of points [..., h, w, 3 or 4] (only X, Y, Z are used)."""
    fx, fy, cx, cy = _split_intrinsics(intrinsics)
    z = points[..., 2]
    z = torch.where(z.abs() < eps, torch.full_like(z, eps), z)
    return torch.stack([fx * points[..., 0] / z + cx, fy * points[..., 1] / z + cy], dim=-1)


def pixel_rays(h: int, w: int, intrinsics: Tensor) -> Tensor:
    """Normalised rays (x, y, 1) channel-first [B, 3, h*w] for intrinsics [4] (B = 1) or
    [B, 4]: rotating them is one batched matmul, and every later per-pixel quantity is a
    contiguous row."""
    grid = pixel_grid(h, w, intrinsics.dtype, intrinsics.device).reshape(1, h * w, 2)
    k = intrinsics.reshape(-1, 4, 1)
    x = (grid[..., 0] - k[:, 2]) / k[:, 0]
    y = (grid[..., 1] - k[:, 3]) / k[:, 1]
    return torch.stack([x, y, torch.ones_like(x)], dim=1)


class Projection(NamedTuple):
    """Result of :func:`projective_transform` for E edges on h x w maps.

    coords: [E, h, w, 2] pixel coordinates in frame j of the pixels of frame i.
    valid:  [E, h, w] bool, the point lies in front of camera j (see ``min_depth``).
    Jj:     [E, 6, 2, h, w] d coords / d xi_j for the left perturbation of pose j: entry
            [e, k, c] is the derivative of coordinate c (u, v) by component k of xi_j.
            Channel-first, so BA reduces over pixels with contiguous batched products.
    Jd:     [E, 2, h, w] d coords / d disparity of the pixel in frame i.
    adj:    [E, 6, 6] adjoint of G_ij = G_j G_i^-1. The Jacobian for pose i is
            ``Ji = -Jj adj`` (property :attr:`Ji`); BA uses the identity blockwise instead
            of forming Ji per pixel.
    Jk:     [E, k, 2, h, w] d coords / d intrinsics variables shared by both frames (see
            :data:`INTRINSICS_VARIABLES`), when asked for; else None.
    """

    coords: Tensor
    valid: Tensor
    Jj: Tensor | None = None
    Jd: Tensor | None = None
    adj: Tensor | None = None
    Jk: Tensor | None = None

    @property
    def Ji(self) -> Tensor:
        """[E, 6, 2, h, w] d coords / d xi_i for the left perturbation of pose i."""
        return -torch.einsum("emchw,emk->ekchw", self.Jj, self.adj)


def projective_transform(poses: Tensor, disps: Tensor, intrinsics: Tensor, ii: Tensor,
                         jj: Tensor, jacobians: bool = False,
                         min_depth: float = 0.2, intrinsics_vars: int = 0) -> Projection:
    """Map every pixel of keyframe ii[e] into keyframe jj[e].

    Args:
        poses: [N, 7] world-to-camera SE3.
        disps: [N, h, w] disparity maps.
        intrinsics: [4] or [N, 4] at the resolution of ``disps``.
        ii, jj: [E] long, source and target keyframe of each edge.
        jacobians: also return the analytic Jacobians.
        min_depth: a point is valid when its depth in j, relative to its depth in i (the
            third homogeneous coordinate, scale free), exceeds this; DROID-SLAM's test.
        intrinsics_vars: with ``jacobians``, also the Jacobian ``Jk`` by the first this many
            :data:`INTRINSICS_VARIABLES` (0, 1 or 3) of ``intrinsics`` [4], which both
            frames share.

    Returns:
        :class:`Projection`.
    """
    e = ii.shape[0]
    h, w = disps.shape[-2:]
    Gij = se3_mul(poses[jj], se3_inv(poses[ii]))  # [E, 7]
    Ki = intrinsics if intrinsics.dim() == 1 else intrinsics[ii]
    Kj = intrinsics if intrinsics.dim() == 1 else intrinsics[jj]
    d = disps[ii].reshape(e, 1, h * w)
    R = quat_to_matrix(Gij[:, 3:7])
    t = Gij[:, :3, None]  # [E, 3, 1]
    rays = pixel_rays(h, w, Ki)
    Xj = R @ rays + t * d  # [E, 3, hw]
    fx, fy, cx, cy = [c.reshape(-1, 1) for c in Kj.unbind(-1)]
    X, Y, Z = Xj.unbind(1)
    valid = (Z > min_depth).reshape(e, h, w)
    z = torch.where(Z.abs() < 1e-6, torch.full_like(Z, 1e-6), Z)
    iz = 1.0 / z
    x, y = X * iz, Y * iz
    coords = torch.stack([fx * x + cx, fy * y + cy], dim=-1).reshape(e, h, w, 2)
    if not jacobians:
        return Projection(coords, valid)

    dz = d[:, 0] * iz
    o = torch.zeros_like(x)
    fxx, fyy = fx * x, fy * y
    # d coords / d xi_j for X_j <- exp(xi_j) X_j, xi = (rho, phi); per xi component (u, v).
    Jj = torch.stack([fx * dz, o, o, fy * dz, -fxx * dz, -fyy * dz, -fxx * y, -fy - fyy * y,
                      fx + fxx * x, fyy * x, -fx * y, fy * x], dim=1).reshape(e, 6, 2, h, w)
    tx, ty, tz = t[:, 0], t[:, 1], t[:, 2]
    Jd = torch.stack([(fx * tx - fxx * tz) * iz, (fy * ty - fyy * tz) * iz], dim=1)
    Jk = _intrinsics_jacobian(R, rays, x, y, iz, fx, fy, intrinsics_vars).reshape(
        e, intrinsics_vars, 2, h, w) if intrinsics_vars else None
    return Projection(coords, valid, Jj, Jd.reshape(e, 2, h, w), se3_adjoint(Gij), Jk)


def _intrinsics_jacobian(R, rays, x, y, iz, fx, fy, count: int) -> Tensor:
    """d coords / d intrinsics variables [E, count, 2, hw]. A variable moves the ray of the
    source pixel (by dr, so X_j by R dr) and, for the focal scale and the principal point,
    the projection in j directly: d coords = (direct) + f * (dX - x dZ, dY - y dZ) / Z."""
    def through_ray(dX):  # dX [E, 3, hw] (or broadcastable): the effect of moving X_j
        return torch.stack([fx * (dX[:, 0] - x * dX[:, 2]) * iz, fy * (dX[:, 1] - y * dX[:, 2]) * iz], 1)

    # log focal: the ray's (x, y) shrink as f grows, dr = -(rx, ry, 0); the projection scales.
    dr = torch.cat([-rays[:, :2], torch.zeros_like(rays[:, 2:])], 1)
    cols = [through_ray(R @ dr) + torch.stack([fx * x, fy * y], 1)]
    if count > 1:
        one = torch.ones_like(x)
        # cx: dr = (-1/fx, 0, 0), direct du = 1; cy: dr = (0, -1/fy, 0), direct dv = 1.
        cols.append(through_ray(-R[:, :, 0:1] / fx[:, :, None]) + torch.stack([one, 0 * one], 1))
        cols.append(through_ray(-R[:, :, 1:2] / fy[:, :, None]) + torch.stack([0 * one, one], 1))
    return torch.stack(cols, 1)


def induced_flow(poses: Tensor, disps: Tensor, intrinsics: Tensor, ii: Tensor,
                 jj: Tensor) -> tuple[Tensor, Tensor]:
    """Geometry-induced flow [E, h, w, 2] from ii to jj and its validity [E, h, w]."""
    proj = projective_transform(poses, disps, intrinsics, ii, jj)
    h, w = disps.shape[-2:]
    return proj.coords - pixel_grid(h, w, disps.dtype, disps.device), proj.valid
