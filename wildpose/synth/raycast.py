"""Analytic ray casting of the synthetic scene's primitives, vectorised over rays.

Primitives live in their own local frame (OpenCV-like world: y points down, towards the
floor):
- ``room``: the inside of an axis-aligned box (the enclosing room or street canyon; the
  camera is inside, every ray hits it), one texture slot per face;
- ``box``: an oriented box seen from outside (boxes and slabs), half extents ``size``;
- ``sphere``: radius ``size[0]``;
- ``cylinder``: capped, axis along local y, radius ``size[0]``, half height ``size[1]``.

Rays are given in the camera frame with a unit z component, so the ray parameter of a hit
is its metric depth. Nearest hit wins. Shading is baked into the surface (a fixed light
direction in the primitive's own frame), so a surface point keeps its colour whatever the
camera does: brightness constancy holds exactly.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

KINDS = ("room", "box", "sphere", "cylinder")
_EPS = 1e-6


@dataclass
class Primitive:
    """One renderable shape.

    Attributes:
        kind: one of :data:`KINDS`.
        size: box/room: half extents ``[3]`` (metres); sphere ``[r]``; cylinder ``[r, h]``.
        slot: texture slot (the room uses slots ``slot .. slot+5``, one per face, in the
            face order ``2*axis + (normal > 0)``).
        light: ``[3]`` unit light direction in the local frame, for baked shading.
        face_shade: ``[6]`` brightness per face (room only; objects shade from normals).
        arc: cylinder only, texture metres per radian around the axis (0 = the radius).
    """

    kind: str
    size: np.ndarray
    slot: int
    light: np.ndarray = field(default_factory=lambda: np.array([0.3, -0.8, -0.5]))
    face_shade: np.ndarray = field(default_factory=lambda: np.ones(6))
    arc: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"primitive kind {self.kind!r} is not one of {KINDS}")
        self.size = np.asarray(self.size, dtype=np.float64)
        self.light = np.asarray(self.light, dtype=np.float64)
        self.light = self.light / np.linalg.norm(self.light)

    @property
    def bound_radius(self) -> float:
        """Radius of a sphere about the local origin that contains the primitive."""
        if self.kind == "sphere":
            return float(self.size[0])
        if self.kind == "cylinder":
            return float(np.hypot(self.size[0], self.size[1]))
        return float(np.linalg.norm(self.size))


@dataclass
class Rays:
    """A bundle of camera rays, stored as rows (one contiguous row per component).

    Attributes:
        dirs: ``[3, M]`` float32 directions in the camera frame, z component 1.
        pix: ``[2, M]`` float32 pixel coordinates (u, v) of each ray.
        grid: ``(H, W)`` when the rays are the full pixel grid in raster order (lets culling
            slice rectangles instead of testing every ray), else None.
    """

    dirs: torch.Tensor
    pix: torch.Tensor
    grid: tuple[int, int] | None = None

    @classmethod
    def from_pixels(cls, pix: torch.Tensor, intrinsics: np.ndarray,
                    grid: tuple[int, int] | None = None) -> "Rays":
        """Rays through pixel coordinates ``pix [2, M]`` for intrinsics (fx, fy, cx, cy)."""
        fx, fy, cx, cy = (float(x) for x in intrinsics)
        pix = pix.to(torch.float32)
        dirs = torch.stack([(pix[0] - cx) / fx, (pix[1] - cy) / fy, torch.ones_like(pix[0])])
        return cls(dirs, pix, grid)

    @classmethod
    def image(cls, height: int, width: int, intrinsics: np.ndarray) -> "Rays":
        """All pixel centres of an ``H x W`` image, raster order."""
        v, u = torch.meshgrid(torch.arange(height, dtype=torch.float32),
                              torch.arange(width, dtype=torch.float32), indexing="ij")
        return cls.from_pixels(torch.stack([u.reshape(-1), v.reshape(-1)]), intrinsics,
                               (height, width))

    def __len__(self) -> int:
        return self.dirs.shape[1]


@dataclass
class Hits:
    """Nearest hit per ray.

    Attributes:
        t: ``[M]`` float32 depth of the hit (inf where nothing was hit).
        index: ``[M]`` long, index of the hit primitive in the cast list (-1 = none).
        candidates: per primitive, the ray indices it was tested on (None = all rays).
        frames: per primitive, ``(rot [3, 3], origin [3])`` taking camera-frame ray
            directions and the camera centre into the primitive's local frame.
    """

    t: torch.Tensor
    index: torch.Tensor
    candidates: list
    frames: list


@dataclass
class Surface:
    """Appearance inputs at the visible surface points.

    Attributes:
        hit: ``[M]`` bool, the ray hit something (other fields are undefined elsewhere).
        uv: ``[2, M]`` surface coordinates (metres) for texturing.
        slot: ``[M]`` long texture slot.
        cos: ``[M]`` |cosine| between ray and surface normal.
        shade: ``[M]`` baked brightness factor.
    """

    hit: torch.Tensor
    uv: torch.Tensor
    slot: torch.Tensor
    cos: torch.Tensor
    shade: torch.Tensor


def _slab_exit(size: np.ndarray, o: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
    """``[3, m]`` distance at which each ray leaves the slab ``|x_a| <= size_a``, per axis."""
    return torch.stack([(torch.copysign(torch.tensor(float(h)), d[a]) - o[a]) / d[a]
                        for a, h in enumerate(size)])


def _depth(prim: Primitive, o: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
    """Hit distance ``[m]`` (inf = miss) of rays ``o + t d`` (local frame; ``o [3]``,
    ``d [3, m]``) with one primitive."""
    inf = torch.tensor(float("inf"))
    if prim.kind == "room":
        t_exit = _slab_exit(prim.size, o, d)
        return torch.minimum(torch.minimum(t_exit[0], t_exit[1]), t_exit[2])
    if prim.kind == "box":
        far = _slab_exit(prim.size, o, d)
        near = far - 2.0 * torch.stack([float(h) / d[a].abs() for a, h in enumerate(prim.size)])
        tn = torch.maximum(torch.maximum(near[0], near[1]), near[2])
        tf = torch.minimum(torch.minimum(far[0], far[1]), far[2])
        return torch.where((tn <= tf) & (tn > _EPS), tn, inf)
    if prim.kind == "sphere":
        r = float(prim.size[0])
        a = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
        b = d[0] * o[0] + d[1] * o[1] + d[2] * o[2]
        disc = b * b - a * (float((o * o).sum()) - r * r)
        t = (-b - torch.sqrt(disc.clamp_min(0.0))) / a
        return torch.where((disc >= 0) & (t > _EPS), t, inf)
    r, h = (float(x) for x in prim.size)
    a = (d[0] * d[0] + d[2] * d[2]).clamp_min(1e-12)
    b = o[0] * d[0] + o[2] * d[2]
    disc = b * b - a * (float(o[0] ** 2 + o[2] ** 2) - r * r)
    ts = (-b - torch.sqrt(disc.clamp_min(0.0))) / a
    ys = o[1] + ts * d[1]
    t = torch.where((disc >= 0) & (ts > _EPS) & (ys.abs() <= h), ts, inf)
    if abs(float(o[1])) > h:  # camera beyond a cap plane: that cap is visible
        cap = -h if float(o[1]) < 0 else h
        tc = (cap - o[1]) / d[1]
        xc, zc = o[0] + tc * d[0], o[2] + tc * d[2]
        t = torch.minimum(t, torch.where((tc > _EPS) & (xc * xc + zc * zc <= r * r), tc, inf))
    return t


def _argmax3(x: torch.Tensor) -> torch.Tensor:
    """Row index ``[m]`` of the largest of the three rows of ``x [3, m]`` (first on ties);
    explicit, as a reduction over a length-3 leading dimension is slow in torch."""
    first = (x[0] >= x[1]) & (x[0] >= x[2])
    return torch.where(first, 0, torch.where(x[1] >= x[2], 1, 2))


def _pick(x: torch.Tensor, axis: torch.Tensor) -> torch.Tensor:
    """``x[axis[i], i]`` for ``x [3, m]`` and ``axis [m]`` in {0, 1, 2}."""
    return torch.where(axis == 0, x[0], torch.where(axis == 1, x[1], x[2]))


def _in_plane(p: torch.Tensor, axis: torch.Tensor) -> torch.Tensor:
    """``[2, m]`` in-plane coordinates of points ``p [3, m]`` on faces normal to ``axis``:
    (z, y) for x faces, (x, z) for y faces, (x, y) for z faces."""
    return torch.stack([torch.where(axis == 0, p[2], p[0]), torch.where(axis == 1, p[2], p[1])])


def _norm3(x: torch.Tensor) -> torch.Tensor:
    """Euclidean norm ``[m]`` of the columns of ``x [3, m]``."""
    return torch.sqrt(x[0] * x[0] + x[1] * x[1] + x[2] * x[2])


def _face_offset(face: torch.Tensor) -> torch.Tensor:
    """``[2, m]`` texture offset per face (metres), so faces do not look alike."""
    f = face.to(torch.float32)
    return torch.stack([0.37 * f, 0.61 * f])


def _surface(prim: Primitive, o: torch.Tensor, d: torch.Tensor, t: torch.Tensor):
    """Appearance inputs of the hit points ``o + t d`` of rays known to hit ``prim``
    (local frame; ``o [3]``, ``d [3, m]``, ``t [m]``).

    Returns:
        uv ``[2, m]`` (metres), face ``[m]`` long, cos ``[m]`` = |cosine| between ray and
        normal, lit ``[m]`` = normal . light (objects only; None for the room).
    """
    p = o[:, None] + t[None] * d
    inv_len = 1.0 / _norm3(d)
    light = prim.light
    if prim.kind in ("room", "box"):
        # the face is the one whose plane the hit point lies on (largest |p| / half size)
        axis = _argmax3(p.abs() / torch.as_tensor(prim.size, dtype=torch.float32)[:, None])
        sign = torch.sign(_pick(p, axis))
        face = 2 * axis + (sign > 0).long()  # by outward normal
        cos = _pick(d, axis).abs() * inv_len
        uv = _in_plane(p, axis) + _face_offset(face)
        if prim.kind == "room":  # seen from inside: the normal is inward
            return uv, face ^ 1, cos, None
        lit = sign * torch.where(axis == 0, light[0], torch.where(axis == 1, light[1], light[2]))
        return uv, face, cos, lit.to(torch.float32)
    if prim.kind == "sphere":
        r = float(prim.size[0])
        axis = _argmax3(p.abs())
        pa = _pick(p, axis)
        face = 2 * axis + (pa > 0).long()
        uv = r * _in_plane(p, axis) / pa.abs().clamp_min(1e-6)  # cube map: bounded stretch
        cos = (p[0] * d[0] + p[1] * d[1] + p[2] * d[2]).abs() * (inv_len / r)
        lit = (p[0] * light[0] + p[1] * light[1] + p[2] * light[2]) / r
        return uv + _face_offset(face), face, cos, lit
    r, h = (float(x) for x in prim.size)
    on_cap = p[1].abs() >= h * (1.0 - 1e-5)
    sy = torch.sign(p[1])
    cos = torch.where(on_cap, d[1].abs(), (p[0] * d[0] + p[2] * d[2]).abs() / r) * inv_len
    lit = torch.where(on_cap, sy * light[1], (p[0] * light[0] + p[2] * light[2]) / r)
    arc = prim.arc if prim.arc > 0 else r
    side_uv = torch.stack([torch.atan2(p[2], p[0]) * arc, p[1]])
    cap_uv = torch.stack([p[0], p[2]]) + 0.5
    return torch.where(on_cap[None], cap_uv, side_uv), on_cap.long(), cos, lit.to(torch.float32)


def _screen_box(center_cam: np.ndarray, radius: float, intrinsics: np.ndarray):
    """Conservative pixel rectangle (u0, u1, v0, v1) of a sphere in front of the camera."""
    fx, fy, cx, cy = intrinsics
    x, y, z = center_cam
    zn, zf = z - radius, z + radius
    u0 = fx * min((x - radius) / zn, (x - radius) / zf) + cx
    u1 = fx * max((x + radius) / zn, (x + radius) / zf) + cx
    v0 = fy * min((y - radius) / zn, (y - radius) / zf) + cy
    v1 = fy * max((y + radius) / zn, (y + radius) / zf) + cy
    return u0, u1, v0, v1


def _candidates(rays: Rays, prim: Primitive, w2c: np.ndarray, pose: np.ndarray,
                intrinsics: np.ndarray) -> torch.Tensor | None:
    """Indices of the rays that may hit ``prim`` (None = all rays; empty = none)."""
    if prim.kind == "room":
        return None
    c = w2c[:3, :3] @ pose[:3, 3] + w2c[:3, 3]
    radius = prim.bound_radius * 1.001
    if c[2] + radius <= _EPS:
        return torch.zeros(0, dtype=torch.long)
    if c[2] - radius <= 1e-2:  # camera close to or inside the bound: no screen rectangle
        return None
    u0, u1, v0, v1 = _screen_box(c, radius, intrinsics)
    if rays.grid is not None:
        h, w = rays.grid
        c0, c1 = max(0, int(np.floor(u0))), min(w - 1, int(np.ceil(u1)))
        r0, r1 = max(0, int(np.floor(v0))), min(h - 1, int(np.ceil(v1)))
        if c0 > c1 or r0 > r1:
            return torch.zeros(0, dtype=torch.long)
        return (torch.arange(r0, r1 + 1)[:, None] * w + torch.arange(c0, c1 + 1)).reshape(-1)
    u, v = rays.pix[0], rays.pix[1]
    return torch.nonzero((u >= u0) & (u <= u1) & (v >= v0) & (v <= v1))[:, 0]


def cast(rays: Rays, c2w: np.ndarray, intrinsics: np.ndarray,
         prims: list[Primitive], poses: list[np.ndarray]) -> Hits:
    """Nearest hit of every ray among the primitives (depth and primitive only).

    Args:
        rays: ``M`` camera rays (see :class:`Rays`).
        c2w: ``[4, 4]`` camera-to-world pose of the rays' camera.
        intrinsics: (fx, fy, cx, cy) the rays were made with (for culling).
        prims: primitives to test; poses: ``[4, 4]`` local-to-world pose of each.

    Returns:
        :class:`Hits` with ``index`` into ``prims``.
    """
    m = len(rays)
    t_best = torch.full((m,), float("inf"))
    index = torch.full((m,), -1, dtype=torch.long)
    w2c = np.linalg.inv(c2w)
    cands, frames = [], []
    for k, (prim, pose) in enumerate(zip(prims, poses)):
        idx = _candidates(rays, prim, w2c, pose, intrinsics)
        # Rays into the local frame: d_l = R_o^T R_c d_cam, o_l = R_o^T (o_c - t_o).
        rot = torch.from_numpy((pose[:3, :3].T @ c2w[:3, :3]).astype(np.float32))
        orig = torch.from_numpy((pose[:3, :3].T @ (c2w[:3, 3] - pose[:3, 3])).astype(np.float32))
        cands.append(idx)
        frames.append((rot, orig))
        if idx is not None and idx.numel() == 0:
            continue
        d = rot @ (rays.dirs if idx is None else rays.dirs.index_select(1, idx))
        t = _depth(prim, orig, d)
        if idx is None:
            closer = t < t_best
            t_best = torch.where(closer, t, t_best)
            index = torch.where(closer, torch.tensor(k), index)
        else:
            old = t_best.index_select(0, idx)
            closer = t < old
            t_best.index_copy_(0, idx, torch.where(closer, t, old))
            index.index_copy_(0, idx, torch.where(closer, torch.tensor(k), index.index_select(0, idx)))
    return Hits(t_best, index, cands, frames)


def surface(rays: Rays, hits: Hits, prims: list[Primitive]) -> Surface:
    """Texture coordinates and baked shading at the visible points of a :func:`cast`.

    Returns a :class:`Surface` over all rays (values undefined where nothing was hit).
    """
    m = len(rays)
    uv = torch.zeros(2, m)
    slot = torch.zeros(m, dtype=torch.long)
    cos = torch.ones(m)
    shade = torch.ones(m)
    for k, prim in enumerate(prims):
        idx = hits.candidates[k]
        if idx is None:
            where = None if k == 0 else torch.nonzero(hits.index == k)[:, 0]
        elif idx.numel() == 0:
            continue
        else:
            where = idx.index_select(0, torch.nonzero(hits.index.index_select(0, idx) == k)[:, 0])
        if where is not None and where.numel() == 0:
            continue
        rot, orig = hits.frames[k]
        d = rot @ (rays.dirs if where is None else rays.dirs.index_select(1, where))
        t = hits.t if where is None else hits.t.index_select(0, where)
        uv_k, face, cos_k, lit = _surface(prim, orig, d, t)
        if prim.kind == "room":
            slot_k = prim.slot + face
            shade_k = torch.as_tensor(prim.face_shade, dtype=torch.float32).index_select(0, face)
        else:
            slot_k = torch.full_like(face, prim.slot)
            shade_k = 0.6 + 0.4 * lit.clamp_min(0.0)
        if where is None:  # first primitive tested on every ray: fill the buffers
            uv, slot, cos, shade = uv_k, slot_k, cos_k, shade_k
        else:
            uv.index_copy_(1, where, uv_k)
            slot.index_copy_(0, where, slot_k)
            cos.index_copy_(0, where, cos_k)
            shade.index_copy_(0, where, shade_k)
    return Surface(hits.index >= 0, uv, slot, cos, shade)
