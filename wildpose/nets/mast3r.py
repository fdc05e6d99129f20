"""MASt3R backbone in plain PyTorch: ViT encoder, two-stream CroCo decoder, 2-D RoPE.

Written from the MASt3R / CroCo papers and the published checkpoint layout
(``MASt3R_ViTLarge_BaseDecoder_512_catmlpdpt_metric.pth``): parameter names and shapes
match its ``patch_embed``, ``enc_blocks.*``, ``enc_norm``, ``decoder_embed``,
``dec_blocks.*``, ``dec_blocks2.*``, ``dec_norm`` and ``mask_token`` entries, so that part
of its state dict loads strictly (see :mod:`wildpose.nets.checkpoint`); its prediction
heads (``downstream_head1/2``) are not part of this module. No code of the reference
release is used (its code and weights are CC BY-NC-SA; the weights are the user's to get).

Shapes: images ``[B, 3, H, W]`` RGB in [0, 1] with H, W multiples of the patch size (16);
tokens ``[B, N, C]`` with ``N = (H / 16) * (W / 16)`` in row-major patch order. Patch
positions are (row, column) = (y, x) integer pairs; the rotary embedding spends the first
half of every head's channels on y and the second half on x.

Decoder token levels of a pair (view 1, view 2), 13 per view: level 0 is the encoder output
of that view (``enc_dim`` channels), level k in 1..12 the output of decoder block k (view 1
through ``dec_blocks``, view 2 through ``dec_blocks2``, each attending to the other view's
previous level); level 12 is passed through ``dec_norm``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..errors import InputError

__all__ = ["MASt3RConfig", "MASt3RBackbone", "RoPE2D", "patch_positions"]

RopeTables = tuple[Tensor, Tensor, Tensor, Tensor]  # cos_y, sin_y, cos_x, sin_x: [B, 1, N, d]


@dataclass
class MASt3RConfig:
    """Sizes of the backbone. Defaults are ViT-Large / base decoder of the published model."""

    patch_size: int = 16
    enc_dim: int = 1024
    enc_depth: int = 24
    enc_heads: int = 16
    dec_dim: int = 768
    dec_depth: int = 12
    dec_heads: int = 12
    mlp_ratio: float = 4.0
    rope_base: float = 100.0
    """Frequency base of the 2-D rotary embedding (MASt3R's ``RoPE100``)."""
    norm_eps: float = 1e-6

    @classmethod
    def tiny(cls) -> "MASt3RConfig":
        """A few-thousand-parameter variant with the same layout, for tests."""
        return cls(enc_dim=32, enc_depth=2, enc_heads=2, dec_dim=24, dec_depth=3, dec_heads=2)


def patch_positions(gh: int, gw: int, device=None) -> Tensor:
    """(y, x) positions [gh * gw, 2] (long) of a patch grid in row-major order."""
    y, x = torch.meshgrid(torch.arange(gh, device=device), torch.arange(gw, device=device),
                          indexing="ij")
    return torch.stack([y.flatten(), x.flatten()], dim=-1)


class RoPE2D(nn.Module):
    """2-D rotary position embedding of attention queries and keys.

    Each head's D channels split into a y half and an x half (D / 2 each). Within a half of
    size d, channel pairs (c, c + d/2) rotate by the angle ``pos * base ** (-2c / d)``, for
    c < d/2 (the "rotate half" pairing).
    """

    def __init__(self, base: float = 100.0):
        super().__init__()
        self.base = base

    def tables(self, positions: Tensor, head_dim: int) -> RopeTables:
        """cos / sin tables for positions [B, N, 2] (or [N, 2]) and a head size."""
        if head_dim % 4:
            raise InputError(f"RoPE2D: head dimension {head_dim} is not a multiple of 4")
        if positions.dim() == 2:
            positions = positions[None]
        d = head_dim // 2
        inv_freq = self.base ** (-torch.arange(0, d, 2, device=positions.device,
                                               dtype=torch.float32) / d)
        out = []
        for axis in (0, 1):
            angle = positions[..., axis, None].float() * inv_freq  # [B, N, d/2]
            angle = torch.cat([angle, angle], dim=-1)[:, None]  # [B, 1, N, d]
            out += [angle.cos(), angle.sin()]
        return tuple(out)

    @staticmethod
    def apply(x: Tensor, tables: RopeTables) -> Tensor:
        """Rotate x [B, heads, N, D] by the tables of :meth:`tables`."""
        cos_y, sin_y, cos_x, sin_x = (t.to(x.dtype) for t in tables)
        xy, xx = x.chunk(2, dim=-1)
        return torch.cat([_rotate(xy, cos_y, sin_y), _rotate(xx, cos_x, sin_x)], dim=-1)


def _rotate(t: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
    a, b = t.chunk(2, dim=-1)
    return t * cos + torch.cat([-b, a], dim=-1) * sin


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(self.act(self.fc1(x)))


def _heads(x: Tensor, num_heads: int) -> Tensor:
    b, n, c = x.shape
    return x.reshape(b, n, num_heads, c // num_heads).transpose(1, 2)


def _merge(x: Tensor) -> Tensor:
    b, h, n, d = x.shape
    return x.transpose(1, 2).reshape(b, n, h * d)


class SelfAttention(nn.Module):
    """Multi-head self-attention with RoPE on queries and keys (fused ``qkv`` projection,
    output channels ordered (q|k|v, head, channel))."""

    def __init__(self, dim: int, num_heads: int):
        super().__init__()
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, dim * 3)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: Tensor, rope: RopeTables) -> Tensor:
        b, n, c = x.shape
        qkv = self.qkv(x).reshape(b, n, 3, self.num_heads, c // self.num_heads)
        q, k, v = qkv.permute(2, 0, 3, 1, 4).unbind(0)  # each [B, heads, N, D]
        q, k = RoPE2D.apply(q, rope), RoPE2D.apply(k, rope)
        return self.proj(_merge(F.scaled_dot_product_attention(q, k, v)))


class CrossAttention(nn.Module):
    """Queries from one view, keys / values from the other; RoPE with each view's positions."""

    def __init__(self, dim: int, num_heads: int):
        super().__init__()
        self.num_heads = num_heads
        self.projq = nn.Linear(dim, dim)
        self.projk = nn.Linear(dim, dim)
        self.projv = nn.Linear(dim, dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: Tensor, y: Tensor, rope_x: RopeTables, rope_y: RopeTables) -> Tensor:
        q = RoPE2D.apply(_heads(self.projq(x), self.num_heads), rope_x)
        k = RoPE2D.apply(_heads(self.projk(y), self.num_heads), rope_y)
        v = _heads(self.projv(y), self.num_heads)
        return self.proj(_merge(F.scaled_dot_product_attention(q, k, v)))


class EncoderBlock(nn.Module):
    """Pre-norm transformer block: x + attn(norm1 x), then x + mlp(norm2 x)."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float, eps: float):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=eps)
        self.attn = SelfAttention(dim, num_heads)
        self.norm2 = nn.LayerNorm(dim, eps=eps)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))

    def forward(self, x: Tensor, rope: RopeTables) -> Tensor:
        x = x + self.attn(self.norm1(x), rope)
        return x + self.mlp(self.norm2(x))


class DecoderBlock(nn.Module):
    """CroCo decoder block: self-attention, cross-attention to the other view (normed by
    ``norm_y``), MLP; all pre-norm with residuals."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float, eps: float):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=eps)
        self.attn = SelfAttention(dim, num_heads)
        self.norm2 = nn.LayerNorm(dim, eps=eps)
        self.cross_attn = CrossAttention(dim, num_heads)
        self.norm3 = nn.LayerNorm(dim, eps=eps)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.norm_y = nn.LayerNorm(dim, eps=eps)

    def forward(self, x: Tensor, y: Tensor, rope_x: RopeTables, rope_y: RopeTables) -> Tensor:
        x = x + self.attn(self.norm1(x), rope_x)
        x = x + self.cross_attn(self.norm2(x), self.norm_y(y), rope_x, rope_y)
        return x + self.mlp(self.norm3(x))


class PatchEmbed(nn.Module):
    def __init__(self, patch_size: int, dim: int):
        super().__init__()
        self.proj = nn.Conv2d(3, dim, patch_size, stride=patch_size)

    def forward(self, x: Tensor) -> Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)


class MASt3RBackbone(nn.Module):
    """Encoder and decoder of MASt3R (no prediction heads).

    ``encode`` maps images to 1/16-resolution tokens; ``decode`` runs the two-stream decoder
    on the tokens of a batch of image pairs. Both are pure functions of their inputs; the
    caller freezes the module and caches per-frame encodings (see
    :class:`wildpose.frontend.learned.MASt3RFeatures`).
    """

    def __init__(self, config: MASt3RConfig | None = None):
        super().__init__()
        cfg = self.config = config or MASt3RConfig()
        self.patch_embed = PatchEmbed(cfg.patch_size, cfg.enc_dim)
        self.enc_blocks = nn.ModuleList(
            EncoderBlock(cfg.enc_dim, cfg.enc_heads, cfg.mlp_ratio, cfg.norm_eps)
            for _ in range(cfg.enc_depth))
        self.enc_norm = nn.LayerNorm(cfg.enc_dim, eps=cfg.norm_eps)
        self.decoder_embed = nn.Linear(cfg.enc_dim, cfg.dec_dim)
        self.dec_blocks = nn.ModuleList(
            DecoderBlock(cfg.dec_dim, cfg.dec_heads, cfg.mlp_ratio, cfg.norm_eps)
            for _ in range(cfg.dec_depth))
        self.dec_blocks2 = nn.ModuleList(
            DecoderBlock(cfg.dec_dim, cfg.dec_heads, cfg.mlp_ratio, cfg.norm_eps)
            for _ in range(cfg.dec_depth))
        self.dec_norm = nn.LayerNorm(cfg.dec_dim, eps=cfg.norm_eps)
        # CroCo's masked-modelling token: unused at inference, kept so the checkpoint loads
        # strictly.
        self.mask_token = nn.Parameter(torch.zeros(1, 1, cfg.dec_dim))
        self.rope = RoPE2D(cfg.rope_base)

    @property
    def num_levels(self) -> int:
        """Token levels per view returned by :meth:`decode` (13 for the published model)."""
        return self.config.dec_depth + 1

    def grid(self, height: int, width: int) -> tuple[int, int]:
        """Patch grid (gh, gw) of an image size; raises unless both are multiples of the patch."""
        p = self.config.patch_size
        if height % p or width % p:
            raise InputError(f"MASt3RBackbone: image size {height}x{width} is not a multiple "
                             f"of the patch size {p}")
        return height // p, width // p

    def encode(self, images: Tensor) -> Tensor:
        """Encoder tokens [B, N, enc_dim] of images [B, 3, H, W] RGB in [0, 1]."""
        if images.dim() != 4 or images.shape[1] != 3:
            raise InputError(f"MASt3RBackbone.encode: `images` must be [B, 3, H, W], got "
                             f"{list(images.shape)}")
        gh, gw = self.grid(*images.shape[-2:])
        x = self.patch_embed(images * 2.0 - 1.0)  # mean 0.5, std 0.5
        rope = self.rope.tables(patch_positions(gh, gw, images.device),
                                self.config.enc_dim // self.config.enc_heads)
        for blk in self.enc_blocks:
            x = blk(x, rope)
        return self.enc_norm(x)

    def decode(self, tokens1: Tensor, tokens2: Tensor, grid: tuple[int, int],
               levels: list[int] | tuple[int, ...] | None = None
               ) -> tuple[list[Tensor], list[Tensor]]:
        """Decoder token levels of the pairs (view 1, view 2).

        Args:
            tokens1, tokens2: [B, N, enc_dim] encoder tokens of the two views of each pair.
            grid: the patch grid (gh, gw) with gh * gw = N.
            levels: which of the ``num_levels`` levels to return (default: all); the
                decoder stops after the deepest one asked for.

        Returns:
            Two lists (view 1, view 2) with one [B, N, C_level] tensor per requested level,
            in the order asked.
        """
        if tokens1.shape != tokens2.shape or tokens1.dim() != 3:
            raise InputError(f"MASt3RBackbone.decode: token shapes {list(tokens1.shape)} and "
                             f"{list(tokens2.shape)} must be equal [B, N, C]")
        if grid[0] * grid[1] != tokens1.shape[1]:
            raise InputError(f"MASt3RBackbone.decode: grid {grid} does not hold "
                             f"{tokens1.shape[1]} tokens")
        levels = list(range(self.num_levels)) if levels is None else list(levels)
        if any(lv < 0 or lv >= self.num_levels for lv in levels):
            raise InputError(f"MASt3RBackbone.decode: levels {levels} outside "
                             f"0..{self.num_levels - 1}")
        rope = self.rope.tables(patch_positions(*grid, device=tokens1.device),
                                self.config.dec_dim // self.config.dec_heads)
        out1, out2 = {0: tokens1}, {0: tokens2}
        f1, f2 = self.decoder_embed(tokens1), self.decoder_embed(tokens2)
        last = max(levels)
        for k, (blk1, blk2) in enumerate(zip(self.dec_blocks, self.dec_blocks2), start=1):
            if k > last:
                break
            f1, f2 = blk1(f1, f2, rope, rope), blk2(f2, f1, rope, rope)
            if k == self.config.dec_depth:
                out1[k], out2[k] = self.dec_norm(f1), self.dec_norm(f2)
            else:
                out1[k], out2[k] = f1, f2
        return [out1[lv] for lv in levels], [out2[lv] for lv in levels]

    def level_dims(self) -> list[int]:
        """Channels of each decoder level: enc_dim for level 0, dec_dim after."""
        return [self.config.enc_dim] + [self.config.dec_dim] * self.config.dec_depth
