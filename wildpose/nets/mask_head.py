"""WildPose's motion-mask detector head, laid out and computed as in the public release (a
DPT head of the "regression_motion_mask" kind): it fuses four MASt3R decoder token levels of
view 1 of the pair (i, j) and predicts one logit per 1/8-resolution pixel of frame i.

Inputs: four token levels (default 0, 6, 9, 12 with 1024, 768, 768, 768 channels), each
[E, N, C_k] on the (gh, gw) patch grid (1/16). Level k goes through ``act_postprocess[k]``
(1x1 conv, then resampled to 1/4, 1/8, 1/16, 1/32: transposed conv x4, transposed conv x2,
nothing, stride-2 3x3 conv) and ``scratch.layer_rn[k]`` (3x3 conv to the common width,
no bias). Then, with ``rcu`` the DPT residual unit ``x + conv2(relu(conv1(relu(x))))``:

- ``scratch.refinenet4`` on level 12 alone: ``out_conv(up2(rcu2(x)))``, cropped to level 9's
  size (its ``resConfUnit1`` exists in the state dict but is never applied);
- ``scratch.refinenet3(path, level 9)``: ``out_conv(up2(rcu2(path + rcu1(level))))`` -> 1/8;
- ``head_fusion2(path, level 6)`` and ``head_fusion1(path, downsample_l0(level 0))``, both
  ``rcu2(path + rcu1(level))`` at 1/8 (``downsample_l0``: 3x3 stride-2 conv + ReLU, 1/4 ->
  1/8);
- ``head``: 3x3 conv (features -> head_dim), ReLU, 1x1 conv -> 1 logit.

``up2`` is bilinear x2 upsampling with ``align_corners=True``. ``sigmoid(logit)`` is the
probability that the pixel is static for this pair (1 = static). The state dict lists each
``scratch.layer_rn.k`` twice, also as ``scratch.layer{k+1}_rn`` (one module, two names).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch.nn.functional as F
from torch import Tensor, nn

from ..errors import InputError

__all__ = ["MaskHeadConfig", "MotionMaskHead", "MotionMaskDetector", "ResidualConvUnit"]


@dataclass
class MaskHeadConfig:
    """Sizes of the mask head (defaults: the published configuration)."""

    levels: tuple[int, ...] = (0, 6, 9, 12)
    """Decoder token levels fused, finest scale first (the release's hooks 0, D/2, 3D/4, D)."""
    reassemble_dims: tuple[int, ...] = (96, 192, 384, 768)
    """Channels after the per-level projection (DPT's ViT-L setting)."""
    features: int = 256
    """Width of the fusion path."""
    head_dim: int = 128
    """Channels of the head's 3x3 convolution."""

    @classmethod
    def tiny(cls, dec_depth: int) -> "MaskHeadConfig":
        return cls(levels=(0, 1, dec_depth - 1, dec_depth), reassemble_dims=(8, 8, 8, 8),
                   features=16, head_dim=8)


class ResidualConvUnit(nn.Module):
    """DPT's residual unit: ``x + conv2(relu(conv1(relu(x))))`` (3x3 convolutions)."""

    def __init__(self, channels: int):
        super().__init__()
        self.conv1 = nn.Conv2d(channels, channels, 3, padding=1)
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=1)

    def forward(self, x: Tensor) -> Tensor:
        return x + self.conv2(F.relu(self.conv1(F.relu(x))))


class FusionBlock(nn.Module):
    """``rcu2(path + rcu1(level))`` (or ``rcu2(path)`` without a level); with ``out_conv``
    (DPT's refinenet) the result is upsampled x2 and mapped by a 1x1 conv."""

    def __init__(self, channels: int, upsample: bool):
        super().__init__()
        if upsample:
            self.out_conv = nn.Conv2d(channels, channels, 1)
        self.resConfUnit1 = ResidualConvUnit(channels)
        self.resConfUnit2 = ResidualConvUnit(channels)
        self.upsample = upsample

    def forward(self, path: Tensor, level: Tensor | None = None) -> Tensor:
        if level is not None:
            path = path + self.resConfUnit1(level)
        path = self.resConfUnit2(path)
        if not self.upsample:
            return path
        path = F.interpolate(path, scale_factor=2, mode="bilinear", align_corners=True)
        return self.out_conv(path)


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
        f = cfg.features
        self.act_postprocess = nn.ModuleList(
            nn.Sequential(nn.Conv2d(c_in, c, 1), *_resampler(c, k))
            for k, (c_in, c) in enumerate(zip(in_dims, cfg.reassemble_dims)))
        self.scratch = nn.Module()
        convs = [nn.Conv2d(c, f, 3, padding=1, bias=False) for c in cfg.reassemble_dims]
        for k, conv in enumerate(convs):
            setattr(self.scratch, f"layer{k + 1}_rn", conv)
        self.scratch.layer_rn = nn.ModuleList(convs)
        self.scratch.refinenet3 = FusionBlock(f, upsample=True)
        self.scratch.refinenet4 = FusionBlock(f, upsample=True)
        self.downsample_l0 = nn.Sequential(nn.Conv2d(f, f, 3, stride=2, padding=1), nn.ReLU())
        self.head_fusion1 = FusionBlock(f, upsample=False)
        self.head_fusion2 = FusionBlock(f, upsample=False)
        self.head = nn.Sequential(nn.Conv2d(f, cfg.head_dim, 3, padding=1), nn.ReLU(),
                                  nn.Conv2d(cfg.head_dim, 1, 1))

    def forward(self, tokens: list[Tensor], grid: tuple[int, int]) -> Tensor:
        """tokens: four [E, N, C_k] levels on the patch grid ``grid`` = (gh, gw)."""
        gh, gw = grid
        maps = []
        for k, t in enumerate(tokens):
            if t.dim() != 3 or t.shape[1] != gh * gw:
                raise InputError(f"MotionMaskHead: level {k} tokens have shape "
                                 f"{list(t.shape)}, expected [E, {gh * gw}, C]")
            x = t.transpose(1, 2).reshape(t.shape[0], t.shape[2], gh, gw)
            maps.append(self.scratch.layer_rn[k](self.act_postprocess[k](x)))
        path = self.scratch.refinenet4(maps[3])[:, :, :gh, :gw]
        path = self.scratch.refinenet3(path, maps[2])
        path = self.head_fusion2(path, maps[1])
        path = self.head_fusion1(path, self.downsample_l0(maps[0]))
        return self.head(path)


class MotionMaskDetector(nn.Module):
    """The release's ``motion_mask_detector``: a holder whose ``dpt`` is the
    :class:`MotionMaskHead` (so that the parameter names match its state dict)."""

    def __init__(self, in_dims: tuple[int, ...], config: MaskHeadConfig | None = None):
        super().__init__()
        self.dpt = MotionMaskHead(in_dims, config)

    def forward(self, tokens: list[Tensor], grid: tuple[int, int]) -> Tensor:
        return self.dpt(tokens, grid)
