"""Synthetic scenes: rendering and exact ground-truth flow (built by :mod:`wildpose.synth.build`).

A :class:`Scene` is an optional enclosing layout (room or street canyon, world frame) plus
objects, each a primitive with a motion ``pose(t)`` (object-to-world). Object ids in
rendered maps: 0 = layout / background, ``k + 1`` = ``scene.objects[k]``, -1 = nothing
hit (only possible without a layout, i.e. in composite mode).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch

from wildpose.synth.motion import (
    CrossingMotion,
    FixedMotion,
    FollowMotion,
    IndependentMotion,
    PushedMotion,
    StopStartMotion,
    TransientMotion,
)
from wildpose.synth.raycast import Hits, Primitive, Rays, cast, surface
from wildpose.synth.texture import TextureBank

ROLES = ("static", "dynamic", "transient", "pushed", "crossing", "following")
MOVING_ROLES = ("dynamic", "crossing", "following")
"""The roles of independently moving objects (sized to ``SceneConfig.coverage``)."""
# Relative depth tolerance of the exact occlusion test (rounding only; geometry is exact).
_OCCLUSION_RTOL = 1e-3


@dataclass
class SceneObject:
    """A primitive with a motion; ``role`` is one of :data:`ROLES`."""

    prim: Primitive
    motion: (FixedMotion | IndependentMotion | TransientMotion | PushedMotion | CrossingMotion
             | FollowMotion | StopStartMotion)
    role: str


@dataclass
class Scene:
    """Everything needed to render any frame and any frame pair's ground truth.

    Attributes:
        layout: the enclosing room/street primitive (identity pose), or None.
        objects: the objects; id ``k + 1`` is ``objects[k]``.
        bank: textures of all surfaces.
        intrinsics: ``[4]`` (fx, fy, cx, cy); height, width: image size.
        blur_px: texture filtering sigma in pixels.
    """

    layout: Primitive | None
    objects: list[SceneObject]
    bank: TextureBank
    intrinsics: np.ndarray
    height: int
    width: int
    blur_px: float

    def object_poses(self, t: float) -> np.ndarray:
        """``[K, 4, 4]`` object-to-world poses at time ``t``."""
        return np.stack([o.motion.pose(t) for o in self.objects]) if self.objects \
            else np.zeros((0, 4, 4))

    def moving_ids(self, t: float) -> np.ndarray:
        """Ids of the objects whose velocity is non-zero at time ``t``."""
        return np.array([k + 1 for k, o in enumerate(self.objects) if o.motion.moving(t)],
                        dtype=np.int64)

    def primitives(self) -> list[Primitive]:
        """The primitives in cast order: the layout (if any), then the objects."""
        prims = [o.prim for o in self.objects]
        return prims if self.layout is None else [self.layout] + prims

    def cast(self, rays: Rays, c2w: np.ndarray, t: float,
             intrinsics: np.ndarray | None = None) -> tuple[Hits, torch.Tensor]:
        """Casts rays at time ``t`` from a camera at ``c2w``.

        Returns:
            hits (``index`` into :meth:`primitives`), and ``[M]`` long object ids
            (0 layout, k+1 objects, -1 nothing).
        """
        prims = [o.prim for o in self.objects]
        poses = list(self.object_poses(t))
        if self.layout is not None:
            prims, poses = [self.layout] + prims, [np.eye(4)] + poses
        intr = self.intrinsics if intrinsics is None else intrinsics
        hits = cast(rays, c2w, intr, prims, poses)
        shift = 0 if self.layout is not None else 1
        ids = torch.where(hits.index >= 0, hits.index + shift, hits.index)
        return hits, ids

    def colour(self, rays: Rays, hits: Hits) -> torch.Tensor:
        """``[M, 3]`` float32 RGB in [0, 1] of cast rays (0 where nothing was hit)."""
        surf = surface(rays, hits, self.primitives())
        t, uv, cos = hits.t, surf.uv, surf.cos
        partial = not bool(surf.hit.all())
        if partial:  # keep the lookup finite where nothing was hit
            t = torch.where(surf.hit, t, torch.ones_like(t))
            uv = torch.where(surf.hit, uv, torch.zeros_like(uv))
            cos = torch.where(surf.hit, cos, torch.ones_like(cos))
        # pixel footprint on the surface, widened at grazing angles (isotropic filtering)
        footprint = t / (float(self.intrinsics[0]) * cos.clamp_min(0.15))
        rgb = self.bank.sample(uv, surf.slot, footprint, self.blur_px) * surf.shade[:, None]
        return torch.where(surf.hit[:, None], rgb, torch.zeros_like(rgb)) if partial else rgb

    def render(self, c2w: np.ndarray, t: float, rays: Rays | None = None):
        """Renders one image.

        Args:
            c2w: ``[4, 4]`` camera pose; t: time (s) of the object poses.
            rays: the image rays (made from the scene's intrinsics when None).

        Returns:
            rgb ``[H, W, 3]`` float32 in [0, 1]; depth ``[H, W]`` float32 metres (0 where
            nothing was hit); ids ``[H, W]`` int16 object ids.
        """
        rays = Rays.image(self.height, self.width, self.intrinsics) if rays is None else rays
        hits, ids = self.cast(rays, c2w, t)
        rgb = self.colour(rays, hits).view(self.height, self.width, 3)
        depth = torch.where(ids >= 0, hits.t, torch.zeros_like(hits.t))
        return (rgb.numpy(), depth.view(self.height, self.width).numpy(),
                ids.view(self.height, self.width).numpy().astype(np.int16))

    def motion_between(self, t_i: float, t_j: float) -> tuple[np.ndarray, np.ndarray]:
        """World-frame motion of every id from time i to j.

        Returns:
            ``[K + 2, 4, 4]`` transforms indexed by ``id + 1`` (slot 0 for id -1, slot 1
            the static background, then objects): ``T_k(j) T_k(i)^-1``; and ``[K + 2]``
            bool, whether the id moved between i and j.
        """
        pi, pj = self.object_poses(t_i), self.object_poses(t_j)
        rel = pj @ np.linalg.inv(pi) if len(pi) else np.zeros((0, 4, 4))
        moved = np.array([not np.array_equal(a, b) for a, b in zip(pi, pj)], dtype=bool)
        eye = np.broadcast_to(np.eye(4), (2, 4, 4))
        return np.concatenate([eye, rel]), np.concatenate([[False, False], moved])

    def occluded(self, c2w_j: np.ndarray, t_j: float, pix: torch.Tensor,
                 z: torch.Tensor) -> torch.Tensor:
        """Whether points projecting to ``pix [2, M]`` at depth ``z [M]`` in camera j are
        hidden: exact visibility by casting the rays through the exact sub-pixel points."""
        rays = Rays.from_pixels(pix, self.intrinsics)
        hits, _ = self.cast(rays, c2w_j, t_j)
        zf = z.to(torch.float32)
        return hits.t < zf * (1.0 - _OCCLUSION_RTOL)


def transport(depth: np.ndarray, ids: np.ndarray, c2w_i: np.ndarray, c2w_j: np.ndarray,
              intrinsics: np.ndarray, motion: np.ndarray):
    """Moves every pixel's 3-D point of frame i to time j and projects it into camera j.

    Args:
        depth: ``[H, W]`` float32 depth of frame i (0 = missing).
        ids: ``[H, W]`` object ids of frame i.
        c2w_i, c2w_j: ``[4, 4]`` camera poses.
        intrinsics: ``[4]`` (fx, fy, cx, cy), shared by both frames.
        motion: ``[K + 2, 4, 4]`` world-frame motion per ``id + 1``
            (see :meth:`Scene.motion_between`).

    Returns:
        pix ``[2, H*W]`` float64 positions in frame j, z ``[H*W]`` float64 depth in frame j,
        base ``[2, H*W]`` the pixel positions in frame i.
    """
    h, w = depth.shape
    fx, fy, cx, cy = (float(x) for x in intrinsics)
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float64),
                          torch.arange(w, dtype=torch.float64), indexing="ij")
    u, v = u.reshape(-1), v.reshape(-1)
    d = torch.from_numpy(depth.astype(np.float64)).reshape(-1)
    pts = torch.stack([(u - cx) / fx * d, (v - cy) / fy * d, d])
    # camera i -> world -> (motion of the point's object) -> camera j, one transform per id
    chain = torch.from_numpy(np.linalg.inv(c2w_j)[None] @ motion @ c2w_i[None])
    out = chain[1, :3, :3] @ pts + chain[1, :3, 3:]
    flat = torch.from_numpy(ids.reshape(-1).astype(np.int64))
    for k in range(2, len(chain)):
        sel = torch.nonzero(flat == k - 1)[:, 0]
        if sel.numel():
            out[:, sel] = chain[k, :3, :3] @ pts[:, sel] + chain[k, :3, 3:]
    z = out[2]
    zs = torch.where(z.abs() > 1e-12, z, torch.full_like(z, 1e-12))
    pix = torch.stack([fx * out[0] / zs + cx, fy * out[1] / zs + cy])
    return pix, z, torch.stack([u, v])


def pair_flow(depth: np.ndarray, ids: np.ndarray, c2w_i: np.ndarray, c2w_j: np.ndarray,
              intrinsics: np.ndarray, motion: np.ndarray, moved_id: np.ndarray,
              occluder: Callable[[torch.Tensor, torch.Tensor], torch.Tensor]):
    """Ground truth of a frame pair from frame i's depth and ids and the motions.

    Args:
        depth, ids, c2w_i, c2w_j, intrinsics, motion: as in :func:`transport`.
        moved_id: ``[K + 2]`` bool per ``id + 1``, whether that id moved between i and j.
        occluder: ``(pix [2, M], z [M]) -> [M] bool``, hidden in frame j.

    Returns:
        flow ``[H, W, 2]`` float32 (p_j = p_i + flow; 0 where frame i has no depth);
        occluded ``[H, W]`` bool (hidden in j, outside j, behind camera j, or no depth in
        i); moved ``[H, W]`` bool (the 3-D point of the pixel moved between i and j).
    """
    h, w = depth.shape
    pix, z, base = transport(depth, ids, c2w_i, c2w_j, intrinsics, motion)
    has_depth = torch.from_numpy(depth.reshape(-1) > 0)
    flow = torch.where(has_depth, pix - base, torch.zeros_like(base)).to(torch.float32)
    visible = has_depth & (z > 1e-6) & (pix[0] >= -0.5) & (pix[0] <= w - 0.5) \
        & (pix[1] >= -0.5) & (pix[1] <= h - 0.5)
    idx = torch.nonzero(visible)[:, 0]
    visible[idx] = ~occluder(pix[:, idx], z[idx])
    moved = moved_id[ids.astype(np.int64) + 1]
    return (flow.T.reshape(h, w, 2).numpy(), (~visible).view(h, w).numpy(), moved)
