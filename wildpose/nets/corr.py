"""Correlation pyramid of DROID-SLAM / RAFT: all-pairs feature correlation of an edge,
average-pooled over the second frame's pixels into levels, looked up in a window around
the current coordinates.

For edge e with feature maps f1, f2 [C, h, w] (1/8 resolution), level l holds

    corr_l(p, q) = avgpool_{2^l}( <f1(p) / 4, f2(.) / 4> )(q),   q on an (h / 2^l, w / 2^l) grid,

and the lookup at coordinates x (pixels of frame j at 1/8 resolution) bilinearly samples
``corr_l(p, x / 2^l + (a - r, b - r))`` for a, b in 0..2r, with zeros outside the map. The
window is flattened as ``a * (2r + 1) + b`` where a steps in x and b in y (DROID's / RAFT's
order). Output: [E, levels * (2r + 1)^2, h, w], level-major. The division of each feature
map by 4 (:data:`FEATURE_SCALE`, whatever the channel count) is the public release's.

Two equivalent evaluations (pooling and bilinear sampling are linear in f2, so the lookup
equals the dot product of f1(p) with the pooled, sampled f2):

- :func:`build_corr_pyramid` + :func:`lookup_corr_pyramid`: DROID's precomputed volume,
  ``h * w * h * w * 4 / 3`` values per edge (about 12.6 M at 48 x 64), fast lookups;
- :func:`pool_features` + :func:`lookup_corr_features`: nothing per edge is stored; each
  lookup samples C-channel features, in pixel chunks (saves the volume's memory per edge,
  at several times the lookup time on a CPU).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from ..errors import InputError

__all__ = ["FEATURE_SCALE", "build_corr_pyramid", "lookup_corr_pyramid", "pool_features",
           "lookup_corr_features", "window_offsets"]

FEATURE_SCALE = 0.25
"""Factor on each feature map before the dot product (the release divides both by 4, so the
product is divided by 16); a power of two, so scaling the product instead is exact."""


def _check_fmaps(f1: Tensor, f2: Tensor) -> None:
    if f1.dim() != 4 or f1.shape != f2.shape:
        raise InputError(f"correlation: feature maps must both be [E, C, h, w], got "
                         f"{list(f1.shape)} and {list(f2.shape)}")


def build_corr_pyramid(fmap1: Tensor, fmap2: Tensor, levels: int = 4) -> list[Tensor]:
    """Correlation volumes [E, h * w, h / 2^l, w / 2^l] for l = 0..levels-1 (floor sizes)."""
    _check_fmaps(fmap1, fmap2)
    e, _, h, w = fmap1.shape
    corr = torch.einsum("ecp,ecq->epq", fmap1.flatten(2), fmap2.flatten(2)) * FEATURE_SCALE ** 2
    corr = corr.reshape(e * h * w, 1, h, w)
    pyramid = [corr]
    for _ in range(levels - 1):
        corr = F.avg_pool2d(corr, 2, stride=2)
        pyramid.append(corr)
    return [v.reshape(e, h * w, *v.shape[-2:]) for v in pyramid]


def window_offsets(radius: int, device=None, dtype=torch.float32) -> Tensor:
    """Window offsets [(2r + 1)^2, 2] = (dx, dy); index a * (2r + 1) + b has dx = a - r,
    dy = b - r."""
    d = torch.arange(-radius, radius + 1, device=device, dtype=dtype)
    dx, dy = torch.meshgrid(d, d, indexing="ij")
    return torch.stack([dx.flatten(), dy.flatten()], dim=-1)


def _sample_grid(coords: Tensor, level: int, radius: int, size: tuple[int, int]) -> Tensor:
    """Normalised sampling grid [E, h * w, K, 2] of the window at one level."""
    hl, wl = size
    centre = coords.reshape(coords.shape[0], -1, 1, 2) / 2 ** level
    pts = centre + window_offsets(radius, coords.device, coords.dtype)
    # Pixel centres at integer coordinates: x -> (2x + 1) / W - 1 with align_corners=False.
    size_xy = torch.tensor([wl, hl], device=coords.device, dtype=coords.dtype)
    return (2 * pts + 1) / size_xy - 1.0


def _check_coords(coords: Tensor, e: int, h: int, w: int) -> None:
    if coords.shape != (e, h, w, 2):
        raise InputError(f"correlation lookup: `coords` has shape {list(coords.shape)}, "
                         f"expected [{e}, {h}, {w}, 2]")


def lookup_corr_pyramid(pyramid: list[Tensor], coords: Tensor, radius: int = 3,
                        chunk: int = 8) -> Tensor:
    """Window lookup in precomputed volumes (from :func:`build_corr_pyramid`).

    Args:
        pyramid: levels [E, h * w, h_l, w_l] (float32, or float16 to halve the memory).
        coords: [E, h, w, 2] pixel coordinates (u, v) in frame j at level-0 resolution.
        radius: window radius r.
        chunk: edges sampled at once; half-precision volumes are converted to float32 one
            chunk at a time, so that the coordinates keep float32 precision.

    Returns:
        [E, levels * (2r + 1)^2, h, w] float32.
    """
    e, hw = pyramid[0].shape[:2]
    h, w = coords.shape[1:3]
    _check_coords(coords, e, h, w)
    if h * w != hw:
        raise InputError(f"correlation lookup: `coords` covers {h}x{w} pixels, the volume {hw}")
    out = []
    for level, vol in enumerate(pyramid):
        hl, wl = vol.shape[-2:]
        grid = _sample_grid(coords.float(), level, radius, (hl, wl))  # [E, hw, K, 2]
        k = grid.shape[2]
        parts = []
        for s in range(0, e, chunk):
            v = vol[s:s + chunk].float()
            n = v.shape[0]
            smp = F.grid_sample(v.reshape(n * hw, 1, hl, wl),
                                grid[s:s + chunk].reshape(n * hw, 1, k, 2),
                                mode="bilinear", padding_mode="zeros", align_corners=False)
            parts.append(smp.reshape(n, hw, k))
        out.append(torch.cat(parts))
    return torch.cat(out, dim=-1).reshape(e, h, w, -1).permute(0, 3, 1, 2)


def pool_features(fmap: Tensor, levels: int = 4) -> list[Tensor]:
    """Average-pooled copies [E, C, h / 2^l, w / 2^l] of frame j's features (floor sizes)."""
    out = [fmap]
    for _ in range(levels - 1):
        out.append(F.avg_pool2d(out[-1], 2, stride=2))
    return out


def lookup_corr_features(fmap1: Tensor, pooled2: list[Tensor], coords: Tensor,
                         radius: int = 3, chunk: int = 1024) -> Tensor:
    """The same lookup as :func:`lookup_corr_pyramid`, evaluated from features.

    Args:
        fmap1: [E, C, h, w] features of frame i.
        pooled2: :func:`pool_features` of frame j's features.
        coords: [E, h, w, 2] coordinates in frame j.
        radius: window radius r.
        chunk: pixels of frame i sampled at once; bounds the transient
            [E, C, chunk, (2r + 1)^2] samples.

    Returns:
        [E, levels * (2r + 1)^2, h, w] float32.
    """
    _check_fmaps(fmap1, pooled2[0])
    e, _, h, w = fmap1.shape
    _check_coords(coords, e, h, w)
    f1 = fmap1.flatten(2).float()  # [E, C, hw]
    out = []
    for level, f2 in enumerate(pooled2):
        grid = _sample_grid(coords.float(), level, radius, f2.shape[-2:])  # [E, hw, K, 2]
        parts = []
        for s in range(0, h * w, chunk):
            smp = F.grid_sample(f2.float(), grid[:, s:s + chunk], mode="bilinear",
                                padding_mode="zeros", align_corners=False)  # [E, C, n, K]
            parts.append(torch.einsum("ecnk,ecn->enk", smp, f1[:, :, s:s + chunk]))
        out.append(torch.cat(parts, dim=1) * FEATURE_SCALE ** 2)  # [E, hw, K]
    return torch.cat(out, dim=-1).reshape(e, h, w, -1).permute(0, 3, 1, 2)
