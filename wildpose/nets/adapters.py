"""Adapters from MASt3R encoder tokens (1/16 resolution) to the 1/8-resolution feature maps
of the update operator, laid out and computed as in the public WildPose release:

    conv1 (1x1, enc_dim -> mid) -> norm1 -> ReLU -> layer1 (2 residual blocks) ->
    up (transposed conv, kernel 4, stride 2: 1/16 -> 1/8) -> normout -> ReLU ->
    conv2 (1x1, mid -> out)

The flow-feature adapter (``fnet``) uses instance norm (no affine parameters) in every
norm slot and 128 outputs (correlation features); the context adapter (``cnet``) uses no
norm and 256 outputs, split by the operator into the GRU's initial hidden state (tanh) and
its per-frame input (ReLU), as in DROID-SLAM.
"""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor, nn

from ..errors import InputError

__all__ = ["FeatureAdapter", "ResidualBlock"]


def _norm(kind: str, channels: int) -> nn.Module:
    if kind == "instance":
        return nn.InstanceNorm2d(channels)
    if kind == "none":
        return nn.Identity()
    raise InputError(f"adapter norm must be 'instance' or 'none', got {kind!r}")


class ResidualBlock(nn.Module):
    """Two 3x3 convolutions with norm and ReLU, added to the input (DROID's encoder block)."""

    def __init__(self, channels: int, norm: str):
        super().__init__()
        self.conv1 = nn.Conv2d(channels, channels, 3, padding=1)
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=1)
        self.norm1 = _norm(norm, channels)
        self.norm2 = _norm(norm, channels)

    def forward(self, x: Tensor) -> Tensor:
        y = F.relu(self.norm1(self.conv1(x)))
        y = F.relu(self.norm2(self.conv2(y)))
        return F.relu(x + y)


class FeatureAdapter(nn.Module):
    """Encoder tokens [B, in_dim, gh, gw] -> feature map [B, out_dim, 2 gh, 2 gw].

    Args:
        in_dim: channels of the encoder tokens (1024 for ViT-L).
        mid_dim: working channels (256).
        out_dim: output channels (flow features 128, context 256).
        norm: "instance" (flow features) or "none" (context).
    """

    def __init__(self, in_dim: int = 1024, mid_dim: int = 256, out_dim: int = 128,
                 norm: str = "instance"):
        super().__init__()
        self.conv1 = nn.Conv2d(in_dim, mid_dim, 1)
        self.norm1 = _norm(norm, mid_dim)
        self.layer1 = nn.Sequential(ResidualBlock(mid_dim, norm), ResidualBlock(mid_dim, norm))
        self.up = nn.ConvTranspose2d(mid_dim, mid_dim, 4, stride=2, padding=1)
        self.normout = _norm(norm, mid_dim)
        self.conv2 = nn.Conv2d(mid_dim, out_dim, 1)

    def forward(self, tokens: Tensor) -> Tensor:
        x = F.relu(self.norm1(self.conv1(tokens)))
        x = self.layer1(x)
        x = F.relu(self.normout(self.up(x)))
        return self.conv2(x)
