"""WildPose's motion-mask detector head: DPT-style fusion of MASt3R decoder token levels and
a CNN head that predicts one logit per 1/8-resolution pixel of the reference frame i.

Inputs are four token levels of view 1 of the pair (i, j) (default levels 0, 6, 9, 12 with
1024, 768, 768, 768 channels), each [E, N, C_k] on the (gh, gw) patch grid (1/16). As in
DPT, level k is projected (1x1 conv) and resampled to a pyramid of scales 1/4, 1/8, 1/16,
1/32 (transposed conv x4, transposed conv x2, identity, stride-2 conv), mapped to a common
width by a 3x3 conv (``layer_rn``), and fused coarse-to-fine by residual fusion blocks
(each upsampling bilinearly to the next finer scale). The fused 1/4 map goes through the
head: stride-2 3x3 conv (-> 1/8), ReLU, 3x3 conv, ReLU, 1x1 conv -> 1 channel.
``sigmoid(logit)`` is the probability that the pixel is static for this pair (1 = static).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch.nn.functional as F
from torch import Tensor, nn

from ..errors import InputError

__all__ = ["MaskHeadConfig", "MotionMaskHead"]


@dataclass
class MaskHeadConfig:
    """Sizes of the mask head (defaults: the published configuration as we reconstruct it)."""

    levels: tuple[int, ...] = (0, 6, 9, 12)
    """Decoder token levels fused, finest scale first."""
    reassemble_dims: tuple[int, ...] = (96, 192, 384, 768)
    """Channels after the per-level projection (DPT's ViT-L setting)."""
    features: int = 256
    """Width of the fusion path."""
    head_dim: int = 128

    @classmethod
    def tiny(cls, dec_depth: int) -> "MaskHeadConfig":
        return cls(levels=(0, 1, dec_depth - 1, dec_depth), reassemble_dims=(8, 8, 8, 8),
                   features=16, head_dim=8)


class ResidualConvUnit(nn.Module):
    def __init__(self, channels: int):
        super().__init__()
        self.conv1 = nn.Conv2d(channels, channels, 3, padding=1)
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=1)

    def forward(self, x: Tensor) -> Tensor:
        return x + self.conv2(F.relu(self.conv1(F.relu(x))))


class FusionBlock(nn.Module):
    """x (+ unit(skip)) -> unit -> [bilinear resize] -> 1x1 conv."""

    def __init__(self, channels: int, with_skip: bool):
        super().__init__()
        self.skip_unit = ResidualConvUnit(channels) if with_skip else None
        self.unit = ResidualConvUnit(channels)
        self.out_conv = nn.Conv2d(channels, channels, 1)

    def forward(self, x: Tensor, skip: Tensor | None, size: tuple[int, int] | None) -> Tensor:
        if skip is not None:
            x = x + self.skip_unit(skip)
        x = self.unit(x)
        if size is not None:
            x = F.interpolate(x, size=size, mode="bilinear", align_corners=False)
        return self.out_conv(x)


def _resampler(dim: int, scale_index: int) -> list[nn.Module]:
    # Token grid is 1/16; targets 1/4, 1/8, 1/16, 1/32.
    if scale_index == 0:
        return [nn.ConvTranspose2d(dim, dim, 4, stride=4)]
    if scale_index == 1:
        return [nn.ConvTranspose2d(dim, dim, 2, stride=2)]
    if scale_index == 2:
        return []
    return [nn.Conv2d(dim, dim, 3, stride=2, padding=1)]


class MotionMaskHead(nn.Module):
    """Token levels -> motion logits [E, 1, 2 gh, 2 gw] (1/8 of the padded image).

    Args:
        in_dims: channels of the four token levels (finest scale first).
        config: :class:`MaskHeadConfig`.
    """

    def __init__(self, in_dims: tuple[int, ...] = (1024, 768, 768, 768),
                 config: MaskHeadConfig | None = None):
        super().__init__()
        cfg = self.config = config or MaskHeadConfig()
        if not (len(in_dims) == len(cfg.reassemble_dims) == len(cfg.levels) == 4):
            raise InputError(f"MotionMaskHead: needs 4 levels, got in_dims {in_dims}, "
                             f"reassemble_dims {cfg.reassemble_dims}, levels {cfg.levels}")
        self.reassemble = nn.ModuleList(
            nn.Sequential(nn.Conv2d(c_in, c, 1), *_resampler(c, k))
            for k, (c_in, c) in enumerate(zip(in_dims, cfg.reassemble_dims)))
        self.layer_rn = nn.ModuleList(
            nn.Conv2d(c, cfg.features, 3, padding=1, bias=False) for c in cfg.reassemble_dims)
        self.fusion = nn.ModuleList(FusionBlock(cfg.features, with_skip=k < 3) for k in range(4))
        self.head = nn.Sequential(
            nn.Conv2d(cfg.features, cfg.head_dim, 3, stride=2, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(cfg.head_dim, cfg.head_dim // 2, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(cfg.head_dim // 2, 1, 1))

    def forward(self, tokens: list[Tensor], grid: tuple[int, int]) -> Tensor:
        """tokens: four [E, N, C_k] levels on the patch grid ``grid`` = (gh, gw)."""
        gh, gw = grid
        maps = []
        for k, t in enumerate(tokens):
            if t.dim() != 3 or t.shape[1] != gh * gw:
                raise InputError(f"MotionMaskHead: level {k} tokens have shape "
                                 f"{list(t.shape)}, expected [E, {gh * gw}, C]")
            x = t.transpose(1, 2).reshape(t.shape[0], t.shape[2], gh, gw)
            maps.append(self.layer_rn[k](self.reassemble[k](x)))
        path = self.fusion[3](maps[3], None, maps[2].shape[-2:])
        path = self.fusion[2](path, maps[2], maps[1].shape[-2:])
        path = self.fusion[1](path, maps[1], maps[0].shape[-2:])
        path = self.fusion[0](path, maps[0], None)
        return self.head(path)
