"""Procedural, periodic, band-limited surface textures and their filtered lookup.

Every surface of a synthetic scene carries a square texture tile of ``S x S`` texels that
repeats every ``tile`` metres along the surface's own (local-frame) coordinates, so the
appearance of a surface point is fixed to the point: view-consistent, and carried along
with a moving object. Tiles are built in the Fourier domain, which makes them exactly
periodic (seamless wrap-around) and lets each blur level be an exact Gaussian low-pass.

Anti-aliasing: a lookup picks a continuous blur level per pixel from the pixel's footprint
on the surface (trilinear "mip" blending over levels stored at full resolution), so the
rendered image is Gaussian-blurred by about ``blur_px`` pixels at every distance and
viewing angle. That keeps the image smooth at the pixel scale, which is what makes
bilinear warping with the exact flow reproduce the other frame (brightness constancy).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

#: Pattern families a tile can carry on top of its multi-scale noise.
PATTERNS = ("noise", "tiles", "planks", "bricks", "checker", "blobs", "sky")


def _frequency_radius(size: int) -> np.ndarray:
    """``[S, S]`` radial frequency in cycles per tile of an ``S x S`` FFT grid."""
    f = np.fft.fftfreq(size) * size
    return np.sqrt(f[:, None] ** 2 + f[None, :] ** 2)


def spectral_noise(rng: np.random.Generator, size: int, beta: float = 1.0,
                   fmin: float = 1.0) -> np.ndarray:
    """Periodic noise with a power-law amplitude spectrum.

    Args:
        rng: random generator (consumed).
        size: tile size S in texels.
        beta: amplitude falls as ``f^-beta`` (1 = natural-image "pink" spectrum, so every
            octave contributes about equally: structure at all scales).
        fmin: lowest frequency kept, in cycles per tile.

    Returns:
        ``[S, S]`` float64 field with zero mean and unit standard deviation.
    """
    radius = _frequency_radius(size)
    amp = np.where(radius >= fmin, np.maximum(radius, 1.0) ** -beta, 0.0)
    spec = (rng.standard_normal((size, size)) + 1j * rng.standard_normal((size, size))) * amp
    field = np.fft.ifft2(spec).real
    return (field - field.mean()) / (field.std() + 1e-12)


def _pattern(rng: np.random.Generator, kind: str, size: int) -> np.ndarray:
    """``[S, S]`` periodic pattern in [0, 1] (1 = pattern ink); sharp, filtered later."""
    yy, xx = np.meshgrid(np.arange(size), np.arange(size), indexing="ij")
    period = size // int(rng.choice([2, 4, 8]))
    if kind == "tiles":
        width = max(2, period // 16)
        return (((xx % period) < width) | ((yy % period) < width)).astype(np.float64)
    if kind == "planks":
        rows = yy // period
        shade = rng.uniform(0.0, 1.0, size // period + 1)[rows]
        gap = ((yy % period) < max(2, period // 20)).astype(np.float64)
        return np.clip(0.6 * shade + gap, 0.0, 1.0)
    if kind == "bricks":
        height = period // 2
        row = yy // height
        shifted = (xx + (row % 2) * (period // 2)) % period
        mortar = ((yy % height) < max(2, height // 8)) | (shifted < max(2, period // 16))
        return mortar.astype(np.float64)
    if kind == "checker":
        return (((xx // period) + (yy // period)) % 2).astype(np.float64)
    if kind == "blobs":
        n = spectral_noise(rng, size, beta=2.0)
        return 1.0 / (1.0 + np.exp(-4.0 * n))
    return np.zeros((size, size))


def _random_colour(rng: np.random.Generator, value: tuple[float, float]) -> np.ndarray:
    """A random RGB colour in [0, 1] with brightness drawn from ``value``."""
    hue = rng.uniform(0.0, 1.0)
    sat = rng.uniform(0.2, 0.8)
    val = rng.uniform(*value)
    k = (np.array([5.0, 3.0, 1.0]) + hue * 6.0) % 6.0
    return val - val * sat * np.clip(np.minimum(k, 4.0 - k), 0.0, 1.0)


def make_tile(rng: np.random.Generator, kind: str, size: int) -> np.ndarray:
    """One texture tile: multi-octave coloured noise plus a pattern.

    Args:
        rng: random generator (consumed).
        kind: one of :data:`PATTERNS`.
        size: tile size S in texels.

    Returns:
        ``[S, S, 3]`` float64 RGB in [0, 1], periodic in both axes, not yet filtered.
    """
    if kind not in PATTERNS:
        raise ValueError(f"texture kind {kind!r} is not one of {PATTERNS}")
    c0 = _random_colour(rng, (0.25, 0.75))
    c1 = _random_colour(rng, (0.35, 0.95))
    ink = _random_colour(rng, (0.05, 0.9))
    contrast = 0.08 if kind == "sky" else 0.22
    a = np.clip(0.5 + contrast * spectral_noise(rng, size, beta=1.0), 0.0, 1.0)
    b = np.clip(1.0 + 0.5 * contrast * spectral_noise(rng, size, beta=0.8), 0.0, 2.0)
    rgb = (c0[None, None] * (1.0 - a[..., None]) + c1[None, None] * a[..., None]) * b[..., None]
    strength = rng.uniform(0.35, 0.7) * _pattern(rng, kind, size)[..., None]
    rgb = rgb * (1.0 - strength) + ink[None, None] * strength
    return np.clip(rgb, 0.0, 1.0)


def blur_levels(tile: np.ndarray, levels: int) -> list[np.ndarray]:
    """Mip levels of a periodic tile, exact in the Fourier domain.

    Level k is the tile Gaussian-blurred with sigma ``2^k`` texels (level 0 with sigma 1
    removes texel-scale aliasing of the sharp patterns), stored at ``S / 2^k`` texels per
    side (at least 4): at that blur the spectrum beyond the coarse grid's Nyquist limit is
    below 1 % (exp(-pi^2 / 2)), so cropping the spectrum is an exact resampling.

    Args:
        tile: ``[S, S, 3]`` periodic RGB tile.
        levels: number of levels L.

    Returns:
        L arrays ``[S_k, S_k, 3]`` float32.
    """
    size = tile.shape[0]
    freq = np.fft.fftfreq(size) * size  # cycles per tile
    spec = np.fft.fft2(tile, axes=(0, 1))
    out = []
    for k in range(levels):
        n = max(size >> k, 4)
        keep = np.concatenate([np.arange(n // 2), np.arange(size - n // 2, size)])
        f = freq[keep]
        sigma = 2.0**k / size  # in tiles
        gain = np.exp(-2.0 * (np.pi * sigma) ** 2 * (f[:, None] ** 2 + f[None, :] ** 2))
        sub = spec[np.ix_(keep, keep)] * gain[..., None]
        out.append((np.fft.ifft2(sub, axes=(0, 1)).real * (n * n) / (size * size))
                   .astype(np.float32))
    return out


@dataclass
class TextureBank:
    """All tiles of a scene, with their mip levels, packed in one atlas for one batched
    lookup.

    Attributes:
        atlas: ``[1, 3, A, S + 2]`` float32: every (tile, level) image, circularly padded by
            one texel so bilinear lookups wrap around seamlessly, stacked along the rows.
        row0: ``[T * L]`` float32, first atlas row of (tile t, level k) at ``t * L + k``.
        level_size: ``[L]`` float32, texels per side of each level.
        tile_m: ``[T]`` float32, world size of one tile repeat (metres) per slot.
        levels: L; size: S.
    """

    atlas: torch.Tensor
    row0: torch.Tensor
    level_size: torch.Tensor
    tile_m: torch.Tensor
    levels: int
    size: int

    @classmethod
    def build(cls, tiles: list[np.ndarray], tile_m: list[float], levels: int = 7) -> "TextureBank":
        """Packs ``[S, S, 3]`` tiles (with world sizes ``tile_m``) into a bank."""
        if not tiles or len(tiles) != len(tile_m):
            raise ValueError(f"need one tile size per tile, got {len(tiles)} tiles and "
                             f"{len(tile_m)} sizes")
        size = tiles[0].shape[0]
        blocks, row0, row = [], [], 0
        for tile in tiles:
            for level in blur_levels(tile, levels):
                padded = np.pad(level, ((1, 1), (1, 1), (0, 0)), mode="wrap")
                block = np.zeros((padded.shape[0], size + 2, 3), np.float32)
                block[:, : padded.shape[1]] = padded
                blocks.append(block)
                row0.append(row)
                row += block.shape[0]
        atlas = torch.from_numpy(np.concatenate(blocks)).permute(2, 0, 1)[None].contiguous()
        level_size = [float(max(size >> k, 4)) for k in range(levels)]
        return cls(atlas, torch.tensor(row0, dtype=torch.float32), torch.tensor(level_size),
                   torch.tensor(tile_m, dtype=torch.float32), levels, size)

    def sample(self, uv: torch.Tensor, slot: torch.Tensor, footprint_m: torch.Tensor,
               blur_px: float) -> torch.Tensor:
        """Filtered (trilinear mip) texture lookup.

        Args:
            uv: ``[2, M]`` surface coordinates in metres (local frame of the surface).
            slot: ``[M]`` long, texture slot per point.
            footprint_m: ``[M]`` size of one pixel on the surface (metres), already
                divided by the cosine of the viewing angle.
            blur_px: target image-space Gaussian sigma in pixels.

        Returns:
            ``[M, 3]`` float32 RGB in [0, 1].
        """
        if uv.shape[1] == 0:
            return uv.new_zeros((0, 3))
        tile = self.tile_m.index_select(0, slot)
        lod = torch.log2(footprint_m * (blur_px * self.size) / tile).clamp(0.0, self.levels - 1.0)
        lo = lod.floor().clamp(max=self.levels - 2.0).long()
        frac = (lod - lo)[:, None]
        rep = uv / tile
        fu = rep[0] - torch.floor(rep[0])
        fv = rep[1] - torch.floor(rep[1])
        h, w = self.atlas.shape[2], self.atlas.shape[3]
        base = slot * self.levels
        out = []
        for lev in (lo, lo + 1):
            n = self.level_size.index_select(0, lev)
            # padded texel k + 1 holds texel k, so [0, 1) of a repeat maps to [1, n + 1)
            x = fu * n + 1.0
            y = fv * n + 1.0 + self.row0.index_select(0, base + lev)
            grid = torch.stack([x * (2.0 / (w - 1)) - 1.0, y * (2.0 / (h - 1)) - 1.0], dim=-1)
            out.append(F.grid_sample(self.atlas, grid.view(1, 1, -1, 2), mode="bilinear",
                                     padding_mode="border", align_corners=True).view(3, -1).t())
        return torch.lerp(out[0], out[1], frac)
