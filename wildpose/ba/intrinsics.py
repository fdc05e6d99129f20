"""Intrinsics as variables of dense BA: the focal length (and optionally the principal point)
shared by every keyframe.

The k intrinsics variables (:data:`~wildpose.geometry.projective.INTRINSICS_VARIABLES`) join
the reduced camera system as k extra rows and columns after the Schur complement over the
disparities, so the system stays [6P + k] with the same block structure. It is solved by
eliminating the poses from the intrinsics block (one factorisation of the pose block with
k + 1 right-hand sides), which also gives the intrinsics' posterior covariance: the inverse
of that Schur complement, scaled by the residual variance. A variable the video does not
constrain (its information mostly explained by the poses, e.g. the focal length under pure
translation, which trades against the sideways translation) is held at its value.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["IntrinsicsBAConfig", "IntrinsicsPosterior", "edge_intrinsics_terms", "solve_with_intrinsics"]


@dataclass
class IntrinsicsBAConfig:
    """How :func:`~wildpose.ba.bundle_adjust_intrinsics` treats the intrinsics variables."""

    variables: int = 1
    """1: the focal length (fx, fy scaled together); 3: also the principal point."""
    damping: float = 1e-4
    """Relative Levenberg-Marquardt damping of the intrinsics block."""
    max_focal_std: float = 0.02
    """Relative standard deviation of the focal length above which it is held this step."""
    max_pp_std: float = 0.25
    """Standard deviation (1/8-resolution pixels) of a principal-point coordinate above
    which the principal point is held this step."""
    min_information: float = 1e-3
    """Fraction of a variable's own information left after the poses are eliminated below
    which it is held: the poses explain its effect (a degenerate motion)."""
    hold_forward: bool = True
    """The tracker's global BAs keep the focal length of a camera travelling along its
    optical axis (see :meth:`~wildpose.tracker.backend.Backend.calibrates`)."""
    information_lm: float = 1e-6
    """Relative damping of the pose block when judging information and covariance: far
    less than the step's, whose damping would hide a degenerate direction."""


@dataclass
class IntrinsicsPosterior:
    """The intrinsics variables' state after a step.

    std: [k] posterior standard deviations (relative for the focal length, 1/8-res pixels
    for the principal point), from the Gauss-Newton covariance scaled by the residual
    variance; it treats every pixel's flow as an independent measurement, so it is a lower
    bound. information: [k] fraction of each variable's information left after eliminating
    the poses. held: [k] bool, the variables kept at their value (not constrained).
    """

    std: Tensor
    information: Tensor
    held: Tensor


def edge_intrinsics_terms(Jk: Tensor, wt: Tensor, r: Tensor, wJj: Tensor, Jd: Tensor | None):
    """Per-edge normal-equation terms of k intrinsics variables, channel-first like the
    solver's: Jk [E, k, 2hw], weights wt [E, 1, 2hw], residuals r [E, 2hw, 1], weighted pose
    Jacobian wJj [E, 6, 2hw], disparity Jacobian Jd [E, 1, 2hw] (None: motion only).
    Returns Hkk [E, k, k], vk [E, k], Hjk [E, 6, k] and Bk [E, k, hw] (None without Jd)."""
    wJk = Jk * wt
    Hkk = wJk @ Jk.transpose(1, 2)
    vk = (wJk @ r)[..., 0]
    Hjk = wJj @ Jk.transpose(1, 2)
    Bk = None
    if Jd is not None:
        ne, k, n2 = Jk.shape
        a, b = (wJk * Jd).reshape(ne, k, 2, n2 // 2).unbind(2)
        Bk = a + b
    return Hkk, vk, Hjk, Bk


def solve_with_intrinsics(solve, solve_light, b: Tensor, Hpk: Tensor, Hkk: Tensor, bk: Tensor,
                          sigma2: float, cfg: IntrinsicsBAConfig
                          ) -> tuple[Tensor, Tensor, IntrinsicsPosterior]:
    """Solve the reduced system [[A, Hpk], [Hpk^T, Hkk]] [dx; dk] = [b; bk].

    ``solve(rhs)`` applies the step's damped pose block's inverse A^-1 to rhs [6P, m],
    ``solve_light`` that of the pose block damped by ``cfg.information_lm`` (which judges
    what the video constrains); Hpk [6P, k], Hkk [k, k] and bk [k] are the Schur-reduced
    intrinsics terms; ``sigma2`` is the residual variance of one weighted measurement.
    Returns (dx [6P], dk [k], posterior).
    """
    k = Hkk.shape[0]
    dt = b.dtype
    Hpk, Hkk, bk = Hpk.double(), Hkk.double(), bk.double()
    if b.numel():
        X = solve(torch.cat([b[:, None], Hpk.to(dt)], 1)).double()
        Ab, AH = X[:, 0], X[:, 1:]
        S = Hkk - Hpk.T @ AH
        rhs = bk - Hpk.T @ Ab
        S_info = Hkk - Hpk.T @ solve_light(Hpk).double()
    else:
        Ab, AH = b.double(), Hpk
        S, rhs, S_info = Hkk, bk, Hkk
    own = torch.diagonal(Hkk).clamp(min=1e-30)
    information = (torch.diagonal(S_info) / own).clamp(min=0)
    held = information < cfg.min_information
    Sd = S + torch.diag(cfg.damping * torch.diagonal(S).clamp(min=0))
    free = ~held
    std = torch.full((k,), float("inf"), dtype=torch.float64)
    dk = torch.zeros(k, dtype=torch.float64)
    if bool(free.any()):
        idx = torch.nonzero(free).flatten()
        cov = torch.linalg.inv(S_info[idx][:, idx]) * sigma2
        std[idx] = torch.diagonal(cov).clamp(min=0).sqrt()
        limits = torch.tensor([cfg.max_focal_std, cfg.max_pp_std, cfg.max_pp_std][:k], dtype=torch.float64)
        held = held | (std > limits)
        free = ~held
        if bool(free.any()):
            idx = torch.nonzero(free).flatten()
            dk[idx] = torch.linalg.solve(Sd[idx][:, idx], rhs[idx])
    dx = Ab - AH @ dk
    post = IntrinsicsPosterior(std.float(), information.float(), held)
    return dx.to(dt), dk.to(dt), post
