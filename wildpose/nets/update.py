"""DROID-SLAM's update operator: ConvGRU with flow-revision, confidence, damping and
convex-upsampling heads. Module and parameter names follow DROID-SLAM's public
``UpdateModule`` (``corr_encoder``, ``flow_encoder``, ``weight``, ``delta``, ``gru``,
``agg``), which the WildPose operator extends (paper supplement, "Model Architecture").

Per edge e = (i, j), at 1/8 resolution (h, w):

- inputs: hidden state ``net`` [E, hidden, h, w] (initialised from frame i's context),
  per-frame GRU input ``inp`` [E, context, h, w] (frame i's context), correlation lookup
  [E, levels * (2r+1)^2, h, w], motion features [E, 4, h, w] = (induced flow, previous
  target - current coordinates), clamped to +-64 px;
- outputs: new hidden state, flow revision ``delta`` [E, h, w, 2] (target = coords + delta),
  confidence ``weight`` [E, h, w, 2] in (0, 1), and, from features averaged over the edges
  that share a source frame (DROID's ``GraphAgg``), damping ``eta`` [E, h, w] >= 0 and
  convex-upsampling logits ``upmask`` [E, 9 * 64, h, w], identical across such edges.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..errors import InputError

__all__ = ["UpdateConfig", "UpdateModule", "ConvGRU", "GraphAgg", "GradientClip",
           "convex_upsample", "motion_features"]


@dataclass
class UpdateConfig:
    """Sizes of the update operator (defaults: DROID-SLAM / WildPose)."""

    hidden_dim: int = 128
    """GRU hidden state channels (the tanh half of the context adapter)."""
    context_dim: int = 128
    """Per-frame GRU input channels (the ReLU half of the context adapter)."""
    corr_levels: int = 4
    corr_radius: int = 3
    corr_dim: int = 128
    """Channels of the encoded correlation."""
    motion_dim: int = 64
    """Channels of the encoded motion features."""
    upsample: int = 8
    """Convex upsampling factor (1/8 -> full resolution)."""

    @property
    def corr_planes(self) -> int:
        return self.corr_levels * (2 * self.corr_radius + 1) ** 2

    @classmethod
    def tiny(cls) -> "UpdateConfig":
        return cls(hidden_dim=16, context_dim=16, corr_levels=2, corr_radius=1, corr_dim=16,
                   motion_dim=8)


class _ClipGrad(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x):
        return x.view_as(x)

    @staticmethod
    def backward(ctx, grad):
        grad = torch.where(torch.isfinite(grad), grad, torch.zeros_like(grad))
        return grad.clamp(-0.01, 0.01)


class GradientClip(nn.Module):
    """Identity forward; backward zeroes non-finite gradients and clamps them to +-0.01
    (DROID-SLAM's guard on the heads that feed BA)."""

    def forward(self, x: Tensor) -> Tensor:
        return _ClipGrad.apply(x)


class ConvGRU(nn.Module):
    """Convolutional GRU with a global-context gate term (DROID-SLAM's variant).

    ``glo`` = spatial mean of sigmoid(w * h) * h adds a per-channel bias to the z, r and q
    gates.
    """

    def __init__(self, hidden_dim: int, input_dim: int):
        super().__init__()
        c = hidden_dim + input_dim
        self.convz = nn.Conv2d(c, hidden_dim, 3, padding=1)
        self.convr = nn.Conv2d(c, hidden_dim, 3, padding=1)
        self.convq = nn.Conv2d(c, hidden_dim, 3, padding=1)
        self.w = nn.Conv2d(hidden_dim, hidden_dim, 1)
        self.convz_glo = nn.Conv2d(hidden_dim, hidden_dim, 1)
        self.convr_glo = nn.Conv2d(hidden_dim, hidden_dim, 1)
        self.convq_glo = nn.Conv2d(hidden_dim, hidden_dim, 1)

    def forward(self, net: Tensor, *inputs: Tensor) -> Tensor:
        inp = torch.cat(inputs, dim=1)
        net_inp = torch.cat([net, inp], dim=1)
        glo = (torch.sigmoid(self.w(net)) * net).mean(dim=(2, 3), keepdim=True)
        z = torch.sigmoid(self.convz(net_inp) + self.convz_glo(glo))
        r = torch.sigmoid(self.convr(net_inp) + self.convr_glo(glo))
        q = torch.tanh(self.convq(torch.cat([r * net, inp], dim=1)) + self.convq_glo(glo))
        return (1 - z) * net + z * q


class GraphAgg(nn.Module):
    """Damping and upsampling heads on hidden features averaged per source frame."""

    def __init__(self, hidden_dim: int, upsample: int):
        super().__init__()
        self.conv1 = nn.Conv2d(hidden_dim, 128, 3, padding=1)
        self.conv2 = nn.Conv2d(128, 128, 3, padding=1)
        self.eta = nn.Sequential(nn.Conv2d(128, 1, 3, padding=1), GradientClip(), nn.Softplus())
        self.upmask = nn.Sequential(nn.Conv2d(128, 9 * upsample * upsample, 1))

    def forward(self, net: Tensor, groups: Tensor) -> tuple[Tensor, Tensor]:
        """net [E, hidden, h, w], groups [E] long (edges with equal values share a source
        frame) -> eta [E, h, w], upmask [E, 9 * s * s, h, w]."""
        uniq, inv = torch.unique(groups, return_inverse=True)
        x = F.relu(self.conv1(net))
        counts = torch.bincount(inv, minlength=uniq.numel()).to(x.dtype)
        mean = x.new_zeros(uniq.numel(), *x.shape[1:]).index_add(0, inv, x)
        mean = mean / counts[:, None, None, None]
        y = F.relu(self.conv2(mean))
        eta = 0.01 * self.eta(y)[:, 0]
        return eta[inv], self.upmask(y)[inv]


def motion_features(coords: Tensor, target: Tensor, clamp: float = 64.0) -> Tensor:
    """DROID's motion input [E, 4, h, w]: (coords - pixel grid, target - coords), clamped."""
    h, w = coords.shape[1:3]
    v, u = torch.meshgrid(torch.arange(h, device=coords.device, dtype=coords.dtype),
                          torch.arange(w, device=coords.device, dtype=coords.dtype),
                          indexing="ij")
    grid = torch.stack([u, v], dim=-1)
    m = torch.cat([coords - grid, target - coords], dim=-1)
    return m.permute(0, 3, 1, 2).clamp(-clamp, clamp)


class UpdateModule(nn.Module):
    """One recurrent update of E edges (see the module docstring for shapes)."""

    def __init__(self, config: UpdateConfig | None = None):
        super().__init__()
        cfg = self.config = config or UpdateConfig()
        self.corr_encoder = nn.Sequential(
            nn.Conv2d(cfg.corr_planes, cfg.corr_dim, 1), nn.ReLU(inplace=True),
            nn.Conv2d(cfg.corr_dim, cfg.corr_dim, 3, padding=1), nn.ReLU(inplace=True))
        self.flow_encoder = nn.Sequential(
            nn.Conv2d(4, 128, 7, padding=3), nn.ReLU(inplace=True),
            nn.Conv2d(128, cfg.motion_dim, 3, padding=1), nn.ReLU(inplace=True))
        self.weight = nn.Sequential(
            nn.Conv2d(cfg.hidden_dim, 128, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(128, 2, 3, padding=1), GradientClip(), nn.Sigmoid())
        self.delta = nn.Sequential(
            nn.Conv2d(cfg.hidden_dim, 128, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(128, 2, 3, padding=1), GradientClip())
        self.gru = ConvGRU(cfg.hidden_dim, cfg.context_dim + cfg.corr_dim + cfg.motion_dim)
        self.agg = GraphAgg(cfg.hidden_dim, cfg.upsample)

    def forward(self, net: Tensor, inp: Tensor, corr: Tensor, motion: Tensor, groups: Tensor
                ) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        """Returns (net, delta [E, h, w, 2], weight [E, h, w, 2], eta [E, h, w],
        upmask [E, 9 s^2, h, w])."""
        cfg = self.config
        if corr.shape[1] != cfg.corr_planes:
            raise InputError(f"UpdateModule: correlation has {corr.shape[1]} channels, the "
                             f"operator expects {cfg.corr_planes}")
        net = self.gru(net, inp, self.corr_encoder(corr), self.flow_encoder(motion))
        delta = self.delta(net).permute(0, 2, 3, 1)
        weight = self.weight(net).permute(0, 2, 3, 1)
        eta, upmask = self.agg(net, groups)
        return net, delta, weight, eta, upmask


def convex_upsample(x: Tensor, upmask: Tensor, factor: int = 8) -> Tensor:
    """Convex upsampling of maps [N, h, w] by the logits [N, 9 * f * f, h, w].

    Each output pixel (f y + a, f x + b) is a softmax-weighted mix of the 3x3 neighbourhood
    of (y, x); logit channel ``k * f * f + a * f + b`` belongs to neighbour k (row-major
    3x3). Returns [N, f h, f w]. Disparities are upsampled as they are (DROID).
    """
    n, h, w = x.shape
    if upmask.shape != (n, 9 * factor * factor, h, w):
        raise InputError(f"convex_upsample: `upmask` has shape {list(upmask.shape)}, expected "
                         f"[{n}, {9 * factor * factor}, {h}, {w}]")
    weights = torch.softmax(upmask.reshape(n, 9, factor, factor, h, w), dim=1)
    patches = F.unfold(x[:, None], 3, padding=1).reshape(n, 9, 1, 1, h, w)
    up = (weights * patches).sum(1)  # [N, f, f, h, w]
    return up.permute(0, 3, 1, 4, 2).reshape(n, h * factor, w * factor)
