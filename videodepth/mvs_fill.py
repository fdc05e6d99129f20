"""Edge-aware propagation of the stereo's confident disparity into the pixels it leaves open.

The stereo is confident on textured pixels only; walls, ceilings and floors between them get
no match. Their disparity is taken from the trusted pixels around them by a weighted
least-squares problem per frame, solved by preconditioned conjugate gradients, coarse to
fine (each level starts from the coarser level's solution):

    min_x  sum_i c_i (x_i - r_i)^2  +  mu * sum_i (x_i - b_i)^2
           + lam1 * sum_{i~j} w_ij (x_i - x_j)^2  +  lam2 * sum_{h~i~j} w_hij (x_h - 2 x_i + x_j)^2

with ``x`` the disparity divided by the frame's median of ``b``, ``r`` the stereo's
disparity, ``c`` its per-pixel trust, ``b`` the fallback (the scale-aligned BA disparity),
``i~j`` horizontal and vertical neighbours, ``h~i~j`` three pixels in a row or column, and
link weights ``w = exp(-(grey difference / sigma)^2)`` from the reference image, so that the
fill follows colour edges and stops at them. The second-difference term is a thin plate: the
disparity of a plane is affine in the pixel coordinates and costs nothing, so a wall's
disparity is extended from its textured parts as a plane (a membrane alone would pull it
towards the mean of its borders). ``mu`` pulls pixels far from any trusted one back to the
fallback. Disparity, not depth, is propagated for the same reason (planes are affine in it).

Shapes: all maps ``[M, h, w]`` float tensors (one problem per frame, solved together).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from wildpose.errors import InputError

__all__ = ["PropagationConfig", "propagate_disparity"]


@dataclass
class PropagationConfig:
    """Settings of :func:`propagate_disparity`.

    Attributes:
        smoothness: ``lam1``, weight of the edge-aware first differences, relative to a
            trusted pixel's data term (weight 1).
        curvature: ``lam2``, weight of the edge-aware second differences (planes are free).
        fallback: ``mu``, weight of the fallback disparity at every pixel.
        edge_sigma: grey-level difference (images in [0, 1]) at which a link has weight
            ``exp(-1)``.
        edge_floor: smallest link weight (a strong edge still passes a little, so that no
            region is cut off from every trusted pixel).
        iterations: conjugate-gradient iterations per pyramid level.
        levels: pyramid levels (each halves the resolution); the coarsest starts from the
            fallback.
        batch: frames solved together (bounds memory: about 30 maps of ``batch x h x w``).
    """

    smoothness: float = 0.1
    curvature: float = 1.0
    fallback: float = 1e-4
    edge_sigma: float = 0.03
    edge_floor: float = 1e-3
    iterations: int = 150
    levels: int = 3
    batch: int = 8

    def __post_init__(self) -> None:
        if min(self.smoothness, self.curvature) < 0 or self.fallback <= 0 or self.edge_sigma <= 0:
            raise InputError("propagation needs smoothness, curvature >= 0 and fallback, edge_sigma > 0")
        if not 0 <= self.edge_floor <= 1 or min(self.iterations, self.levels, self.batch) < 1:
            raise InputError("propagation needs 0 <= edge_floor <= 1 and iterations, levels, batch >= 1")


class _System:
    """The normal equations ``A x = rhs`` of one pyramid level (all frames at once)."""

    def __init__(self, guide: Tensor, c: Tensor, r: Tensor, b: Tensor, cfg: PropagationConfig):
        def link(d: Tensor) -> Tensor:
            return torch.exp(-(d / cfg.edge_sigma) ** 2).clamp_min(cfg.edge_floor)

        wx, wy = link(guide[..., 1:] - guide[..., :-1]), link(guide[..., 1:, :] - guide[..., :-1, :])
        self.wx, self.wy = cfg.smoothness * wx, cfg.smoothness * wy
        # A second difference is as strong as the weaker of its two links.
        self.vx = cfg.curvature * torch.minimum(wx[..., 1:], wx[..., :-1])
        self.vy = cfg.curvature * torch.minimum(wy[..., 1:, :], wy[..., :-1, :])
        self.data = c + cfg.fallback
        self.rhs = c * r + cfg.fallback * b
        diag = self.data.clone()
        diag[..., 1:] += self.wx
        diag[..., :-1] += self.wx
        diag[..., 1:, :] += self.wy
        diag[..., :-1, :] += self.wy
        for v, dim in ((self.vx, -1), (self.vy, -2)):
            n = v.shape[dim]
            for start, coef in ((0, 1.0), (1, 4.0), (2, 1.0)):
                diag.narrow(dim, start, n).add_(coef * v)
        self.diag = diag

    def apply(self, x: Tensor) -> Tensor:
        out = self.data * x
        for w, dim in ((self.wx, -1), (self.wy, -2)):
            n = x.shape[dim]
            d = w * (x.narrow(dim, 1, n - 1) - x.narrow(dim, 0, n - 1))
            out.narrow(dim, 1, n - 1).add_(d)
            out.narrow(dim, 0, n - 1).sub_(d)
        for v, dim in ((self.vx, -1), (self.vy, -2)):
            n = x.shape[dim]
            if n < 3:
                continue
            s = v * (x.narrow(dim, 0, n - 2) - 2 * x.narrow(dim, 1, n - 2) + x.narrow(dim, 2, n - 2))
            out.narrow(dim, 0, n - 2).add_(s)
            out.narrow(dim, 1, n - 2).sub_(2 * s)
            out.narrow(dim, 2, n - 2).add_(s)
        return out

    def solve(self, x: Tensor, iterations: int) -> Tensor:
        def dot(a: Tensor, z: Tensor) -> Tensor:
            return (a * z).sum((1, 2), keepdim=True)

        res = self.rhs - self.apply(x)
        z = res / self.diag
        p = z.clone()
        rz = dot(res, z)
        for _ in range(iterations):
            q = self.apply(p)
            alpha = rz / dot(p, q).clamp_min(1e-30)
            x = x + alpha * p
            res = res - alpha * q
            z = res / self.diag
            rz_new = dot(res, z)
            p = z + (rz_new / rz.clamp_min(1e-30)) * p
            rz = rz_new
        return x


def _down(x: Tensor) -> Tensor:
    return F.avg_pool2d(x[:, None], 2, ceil_mode=True)[:, 0]


def propagate_disparity(guide: Tensor, disparity: Tensor, weight: Tensor, fallback: Tensor,
                        cfg: PropagationConfig | None = None) -> Tensor:
    """Dense disparity ``[M, h, w]`` (> 0) from the stereo's ``disparity`` where ``weight``
    trusts it, propagated along the grey ``guide``'s regions, and ``fallback`` far from any
    trusted pixel.

    Args:
        guide: ``[M, h, w]`` grey reference images in [0, 1].
        disparity: ``[M, h, w]`` the stereo's disparity (any value where ``weight`` is 0).
        weight: ``[M, h, w]`` in [0, 1], trust in ``disparity``.
        fallback: ``[M, h, w]`` disparity > 0 everywhere.
    """
    cfg = cfg or PropagationConfig()
    if not guide.shape == disparity.shape == weight.shape == fallback.shape or guide.dim() != 3:
        raise InputError(f"propagate_disparity needs four [M, h, w] maps, got {tuple(guide.shape)}, "
                         f"{tuple(disparity.shape)}, {tuple(weight.shape)}, {tuple(fallback.shape)}")
    return torch.cat([_propagate(guide[k:k + cfg.batch], disparity[k:k + cfg.batch], weight[k:k + cfg.batch],
                                 fallback[k:k + cfg.batch], cfg) for k in range(0, len(guide), cfg.batch)])


def _propagate(guide: Tensor, disparity: Tensor, weight: Tensor, fallback: Tensor,
               cfg: PropagationConfig) -> Tensor:
    scale = fallback.flatten(1).median(1).values.clamp_min(1e-12)[:, None, None]
    b = fallback / scale
    c = weight.clamp(0, 1)
    r = torch.where(c > 0, disparity / scale, b)
    pyramid = [(guide, c, c * r, b)]
    for _ in range(cfg.levels - 1):
        g, cl, cr, bl = pyramid[-1]
        if min(g.shape[1:]) < 8:
            break
        pyramid.append((_down(g), _down(cl), _down(cr), _down(bl)))
    x = None
    for g, cl, cr, bl in reversed(pyramid):
        rl = torch.where(cl > 0, cr / cl.clamp_min(1e-12), bl)
        x = bl.clone() if x is None else F.interpolate(x[:, None], size=g.shape[1:], mode="bilinear",
                                                       align_corners=False)[:, 0]
        x = _System(g, cl, rl, bl, cfg).solve(x, cfg.iterations)
    return x.clamp_min(1e-3 * float(b.min().clamp_min(1e-6))) * scale
