"""Robust kernels as IRLS weights on the residual norm of each pixel."""

from __future__ import annotations

import torch
from torch import Tensor

from ..errors import InputError

KERNELS = ("none", "huber", "cauchy")


def robust_weights(residuals: Tensor, kernel: str, scale: float) -> Tensor:
    """IRLS weight [..., 1] for residual vectors [..., 2] (pixels).

    huber:  1 inside ``scale``, ``scale / |r|`` outside;
    cauchy: ``1 / (1 + (|r| / scale)^2)``.
    The weights are treated as constants of the step (detached), as IRLS prescribes.
    """
    if kernel == "none":
        return torch.ones_like(residuals[..., :1])
    if kernel not in KERNELS:
        raise InputError(f"unknown robust kernel {kernel!r}; choose one of {KERNELS}")
    if scale <= 0:
        raise InputError(f"robust kernel scale must be positive, got {scale}")
    n = residuals.detach().norm(dim=-1, keepdim=True)
    if kernel == "huber":
        return torch.where(n <= scale, torch.ones_like(n), scale / n.clamp(min=1e-12))
    return 1.0 / (1.0 + (n / scale) ** 2)
