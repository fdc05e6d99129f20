"""Fusion of consistent video depth into a point cloud and a TSDF mesh.

Inputs follow docs/conventions.md: depth ``[N, h, w]`` float32 (the poses' unit, 0 = missing),
RGB ``[N, h, w, 3]`` uint8 at the same resolution, ``c2w [N, 4, 4]``, intrinsics ``[4]`` of
the depth maps, static masks ``[N, h, w]`` bool (True = static; dynamic pixels never enter
the geometry).

- :func:`consistent_mask`: pixels whose depth agrees with the neighbouring frames' depth
  (the point projected into frame j lands where frame j sees the same depth).
- :func:`fuse_points`: back-projects static, consistent pixels, then voxel downsampling and
  statistical outlier removal.
- :func:`tsdf_mesh`: Open3D TSDF integration with colour (float depth: depth_scale 1,
  convert_rgb_to_intensity False; depth_trunc and voxel size from the scene's depth). It
  uses ``UniformTSDFVolume`` over the scene's bounding cube: in open3d-cpu 0.20 on this
  platform the hash-map volumes (``ScalableTSDFVolume``, ``t.geometry.VoxelBlockGrid``)
  return empty meshes even for a single flat plane.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from wildpose.errors import InputError

__all__ = ["FusionConfig", "PointCloud", "Tracks", "consistent_mask", "neighbour_agreements", "fuse_points",
           "voxel_downsample", "remove_outliers", "import_open3d", "tsdf_mesh", "sample_mesh", "chamfer_distance",
           "scene_depth"]


@dataclass
class FusionConfig:
    """Settings of point-cloud and mesh fusion.

    Attributes:
        neighbours: frame offsets checked for depth agreement.
        rel_tol: depths agree when ``|z_proj - d_j| < rel_tol * d_j``.
        min_agree: a pixel is consistent when at least this many neighbours that see it agree.
        max_uncertainty: pixels with CVD uncertainty above this are dropped (1 = keep all).
        voxel_size: point-cloud voxel in the poses' unit; None = median depth / 200.
        outlier_neighbours, outlier_std: statistical outlier removal: drop points whose mean
            distance to their k neighbours exceeds the mean + std_ratio * std of all points.
        tsdf_voxel: TSDF voxel; None = median depth / 150.
        tsdf_trunc: SDF truncation in voxels.
        tsdf_max_resolution: voxels per side of the TSDF cube at most (memory: about
            20 bytes per voxel); a larger scene gets coarser voxels.
        depth_trunc: depths beyond this are not integrated; None = 1.5 x the 95th percentile.
    """

    neighbours: tuple[int, ...] = (-2, -1, 1, 2)
    rel_tol: float = 0.05
    min_agree: int = 1
    max_uncertainty: float = 0.9
    voxel_size: float | None = None
    outlier_neighbours: int = 16
    outlier_std: float = 2.0
    tsdf_voxel: float | None = None
    tsdf_trunc: float = 4.0
    tsdf_max_resolution: int = 256
    depth_trunc: float | None = None


@dataclass
class Tracks:
    """Where the points of a fused cloud were seen: observation ``k`` says that point
    ``point[k]`` was fused from, or confirmed by, pixel ``uv[k]`` (x, y; pixel centres at
    integers, at the depth maps' resolution) of frame ``frame[k]``. At most one observation
    per point and frame (the pixel nearest the point's projection); sorted by point.

    ``point [T]`` int64, ``frame [T]`` int64, ``uv [T, 2]`` float32.
    """

    point: np.ndarray
    frame: np.ndarray
    uv: np.ndarray

    def __len__(self) -> int:
        return len(self.point)


@dataclass
class PointCloud:
    """``points [M, 3]`` float32 world coordinates and ``colors [M, 3]`` uint8 RGB; ``tracks``
    (:class:`Tracks`) when fused with ``tracks=True``."""

    points: np.ndarray
    colors: np.ndarray
    tracks: Tracks | None = None

    def __len__(self) -> int:
        return len(self.points)


def _check(depth: np.ndarray, rgb: np.ndarray | None, c2w: np.ndarray, mask: np.ndarray | None) -> None:
    if depth.ndim != 3:
        raise InputError(f"depth must be [N, h, w], got {depth.shape}")
    n = depth.shape[0]
    if c2w.shape != (n, 4, 4):
        raise InputError(f"c2w must be [N={n}, 4, 4], got {c2w.shape}")
    if rgb is not None and rgb.shape != depth.shape + (3,):
        raise InputError(f"rgb must be [N, h, w, 3] matching depth {depth.shape}, got {rgb.shape}")
    if mask is not None and mask.shape != depth.shape:
        raise InputError(f"static mask must match depth {depth.shape}, got {mask.shape}")


def scene_depth(depth: np.ndarray) -> float:
    """Median of the positive depths (the scene's scale)."""
    pos = depth[np.isfinite(depth) & (depth > 0)]
    if pos.size == 0:
        raise InputError("depth has no positive value")
    return float(np.median(pos))


def _rays(h: int, w: int, K: np.ndarray) -> np.ndarray:
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    return np.stack([(u - K[2]) / K[0], (v - K[3]) / K[1], np.ones_like(u)], -1)


def neighbour_agreements(depth: np.ndarray, c2w: np.ndarray, intrinsics, config: FusionConfig | None = None,
                         static: np.ndarray | None = None):
    """The pixel pairs of the multi-view-consistency test: for each frame ``i`` and each
    neighbour ``j = i + offset`` (``FusionConfig.neighbours``), the pixels of ``i`` whose
    point, projected into ``j``, lands on a pixel of ``j`` that sees the same depth (and is
    static, when ``static`` is given).

    Yields:
        ``(i, j, src, dst, uv)``: flat pixel indices (``v * w + u``) in frame ``i`` (unique),
        the pixels of frame ``j`` they agree with, ``[P]`` int64 each, and where exactly in
        ``j`` they project, ``[P, 2]`` float32 (x, y).
    """
    cfg = config or FusionConfig()
    n, h, w = depth.shape
    K = np.asarray(intrinsics, np.float64)
    rays = _rays(h, w, K)
    w2c = np.linalg.inv(c2w)
    valid = depth > 0
    for i in range(n):
        pts = rays * depth[i][..., None]
        for off in cfg.neighbours:
            j = i + off
            if not 0 <= j < n:
                continue
            T = w2c[j] @ c2w[i]
            q = pts @ T[:3, :3].T.astype(np.float32) + T[:3, 3].astype(np.float32)
            z = q[..., 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                uf, vf = K[0] * q[..., 0] / z + K[2], K[1] * q[..., 1] / z + K[3]
            u, v = np.rint(uf), np.rint(vf)
            inside = valid[i] & (z > 0) & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
            ui, vi = u[inside].astype(np.int64), v[inside].astype(np.int64)
            dj = depth[j][vi, ui]
            ok = (dj > 0) & (np.abs(z[inside] - dj) < cfg.rel_tol * dj)
            if static is not None:
                ok &= static[j][vi, ui]
            sel = np.flatnonzero(inside)[ok]
            yield i, j, sel, vi[ok] * w + ui[ok], np.stack([uf.reshape(-1)[sel], vf.reshape(-1)[sel]], 1)


def consistent_mask(depth: np.ndarray, c2w: np.ndarray, intrinsics, config: FusionConfig | None = None,
                    static: np.ndarray | None = None) -> np.ndarray:
    """Pixels whose depth the neighbouring frames confirm (:func:`neighbour_agreements`).

    Args:
        depth: ``[N, h, w]`` depth, 0 = missing; c2w: ``[N, 4, 4]``; intrinsics: ``[4]``.
        static: optional ``[N, h, w]`` bool (True = static); neighbours' dynamic pixels do
            not confirm anything.
    Returns:
        ``[N, h, w]`` bool. With a single frame every valid pixel counts as consistent.
    """
    cfg = config or FusionConfig()
    depth = np.asarray(depth, np.float32)
    c2w = np.asarray(c2w, np.float64)
    _check(depth, None, c2w, static)
    n = depth.shape[0]
    valid = depth > 0
    if n == 1:
        return valid.copy()
    agree = np.zeros((n, depth[0].size), np.int16)
    for i, _, src, _, _ in neighbour_agreements(depth, c2w, intrinsics, cfg, static):
        agree[i][src] += 1  # src is unique per (i, j)
    return valid & (agree.reshape(depth.shape) >= cfg.min_agree)


def voxel_downsample(points: np.ndarray, colors: np.ndarray, voxel: float, return_inverse: bool = False):
    """Average points and colours per voxel of edge ``voxel``; returns ``[M', 3]`` each, and
    with ``return_inverse`` also ``[M]`` the output point each input point went into."""
    if voxel <= 0:
        raise InputError(f"voxel size must be > 0, got {voxel}")
    if len(points) == 0:
        return (points, colors, np.zeros(0, np.int64)) if return_inverse else (points, colors)
    keys = np.floor(points / voxel).astype(np.int64)
    keys -= keys.min(0)
    span = keys.max(0) + 1
    flat = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]
    _, inv, counts = np.unique(flat, return_inverse=True, return_counts=True)
    m = len(counts)
    out_p = np.stack([np.bincount(inv, points[:, k], m) for k in range(3)], 1) / counts[:, None]
    out_c = np.stack([np.bincount(inv, colors[:, k].astype(np.float64), m) for k in range(3)], 1)
    out_c = out_c / counts[:, None]
    out = out_p.astype(np.float32), np.clip(np.rint(out_c), 0, 255).astype(np.uint8)
    return (*out, inv.reshape(-1)) if return_inverse else out


def remove_outliers(points: np.ndarray, k: int = 16, std_ratio: float = 2.0) -> np.ndarray:
    """Statistical outlier test; returns a ``[M]`` bool keep-mask."""
    if len(points) <= k:
        return np.ones(len(points), bool)
    dist, _ = cKDTree(points).query(points, k=k + 1)
    mean = dist[:, 1:].mean(1)
    return mean <= mean.mean() + std_ratio * mean.std()


def fuse_points(depth: np.ndarray, rgb: np.ndarray, c2w: np.ndarray, intrinsics,
                static: np.ndarray | None = None, uncertainty: np.ndarray | None = None,
                config: FusionConfig | None = None, tracks: bool = False) -> PointCloud:
    """Static, multi-view-consistent point cloud.

    Args:
        depth: ``[N, h, w]``; rgb: ``[N, h, w, 3]`` uint8; c2w: ``[N, 4, 4]``;
        intrinsics: ``[4]`` of the depth maps.
        static: ``[N, h, w]`` bool (True = static) or None (all static).
        uncertainty: ``[N, h, w]`` CVD uncertainty in [0, 1) or None.
        tracks: also record each point's observations (:class:`Tracks`): the pixels it was
            fused from and the neighbours' pixels that confirmed them.
    Returns:
        :class:`PointCloud` in world coordinates.
    """
    cfg = config or FusionConfig()
    depth = np.asarray(depth, np.float32)
    c2w = np.asarray(c2w, np.float64)
    _check(depth, rgb, c2w, static)
    pairs = []
    if tracks and len(depth) > 1:
        pairs = list(neighbour_agreements(depth, c2w, intrinsics, cfg, static))
        agree = np.zeros((len(depth), depth[0].size), np.int16)
        for i, _, src, _, _ in pairs:
            agree[i][src] += 1
        keep = (depth > 0) & (agree.reshape(depth.shape) >= cfg.min_agree)
    else:
        keep = consistent_mask(depth, c2w, intrinsics, cfg, static)
    if static is not None:
        keep &= static
    if uncertainty is not None:
        keep &= uncertainty <= cfg.max_uncertainty
    n, h, w = depth.shape
    K = np.asarray(intrinsics, np.float64)
    rays = _rays(h, w, K)
    pts, cols = [], []
    for i in range(n):
        m = keep[i]
        pc = rays[m] * depth[i][m][:, None]
        pts.append(pc @ c2w[i, :3, :3].T.astype(np.float32) + c2w[i, :3, 3].astype(np.float32))
        cols.append(rgb[i][m])
    points = np.concatenate(pts) if pts else np.zeros((0, 3), np.float32)
    colors = np.concatenate(cols) if cols else np.zeros((0, 3), np.uint8)
    if len(points) == 0:
        empty = Tracks(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 2), np.float32))
        return PointCloud(points.astype(np.float32), colors.astype(np.uint8), empty if tracks else None)
    voxel = cfg.voxel_size or scene_depth(depth) / 200.0
    points, colors, inv = voxel_downsample(points, colors, voxel, return_inverse=True)
    ok = remove_outliers(points, cfg.outlier_neighbours, cfg.outlier_std)
    cloud = PointCloud(points[ok], colors[ok])
    if tracks:
        # Kept pixel (frame i, flat pixel p) -> its output point, or -1 (an outlier's voxel).
        renumber = np.where(ok, np.cumsum(ok) - 1, -1)
        owner = np.full(depth.size, -1, np.int64)
        owner[np.flatnonzero(keep)] = renumber[inv]
        cloud.tracks = _observations(cloud.points, owner, keep, pairs, c2w, K, (h, w))
    return cloud


def _observations(points: np.ndarray, owner: np.ndarray, keep: np.ndarray, pairs, c2w: np.ndarray,
                  K: np.ndarray, size: tuple[int, int]) -> Tracks:
    """Tracks of the fused points: every kept pixel observes its point (at the pixel's
    centre), and so does every pixel a kept pixel agreed with (where the kept pixel
    projects into it); per (point, frame) the observation nearest the point's projection
    stays."""
    h, w = size
    hw = h * w
    src_frame, src_pix = np.divmod(np.flatnonzero(keep), hw)
    pt, fr = [owner[src_frame * hw + src_pix]], [src_frame]
    uv = [np.stack([src_pix % w, src_pix // w], 1).astype(np.float32)]
    for i, j, src, _, at in pairs:
        pt.append(owner[i * hw + src])
        fr.append(np.full(len(src), j, np.int64))
        uv.append(at.astype(np.float32))
    pt, fr, uv = np.concatenate(pt), np.concatenate(fr), np.concatenate(uv)
    good = pt >= 0
    pt, fr, uv = pt[good], fr[good], uv[good]
    w2c = np.linalg.inv(c2w)
    err = np.empty(len(pt))
    by_frame = np.argsort(fr, kind="stable")
    bounds = np.searchsorted(fr[by_frame], np.arange(len(c2w) + 1))
    for f in range(len(c2w)):
        sel = by_frame[bounds[f]:bounds[f + 1]]
        q = points[pt[sel]].astype(np.float64) @ w2c[f, :3, :3].T + w2c[f, :3, 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            du = K[0] * q[:, 0] / q[:, 2] + K[2] - uv[sel, 0]
            dv = K[1] * q[:, 1] / q[:, 2] + K[3] - uv[sel, 1]
        err[sel] = np.where(q[:, 2] > 0, np.hypot(du, dv), np.inf)
    key = pt * len(c2w) + fr
    order = np.lexsort((err, key))
    key, err = key[order], err[order]
    first = np.ones(len(key), bool)
    first[1:] = key[1:] != key[:-1]
    first &= np.isfinite(err)
    keep = order[first]
    return Tracks(pt[keep], fr[keep], uv[keep])


def import_open3d():
    """The optional Open3D module, or an ImportError that says how to install it."""
    try:
        import open3d as o3d
    except ImportError as e:  # optional dependency (extra "mesh")
        raise ImportError("meshing needs Open3D: pip install 'wildpose[mesh]' (open3d-cpu); "
                          "on Debian it also needs libusb-1.0-0") from e
    return o3d


def tsdf_mesh(depth: np.ndarray, rgb: np.ndarray, c2w: np.ndarray, intrinsics,
              static: np.ndarray | None = None, config: FusionConfig | None = None):
    """Coloured TSDF mesh (Open3D ``TriangleMesh``) of the static scene.

    Args:
        depth: ``[N, h, w]`` float depth (0 = missing); rgb: ``[N, h, w, 3]`` uint8;
        c2w: ``[N, 4, 4]``; intrinsics: ``[4]``; static: ``[N, h, w]`` bool or None.
    Returns:
        ``open3d.geometry.TriangleMesh`` with vertex colours, in world coordinates.
    """
    o3d = import_open3d()
    cfg = config or FusionConfig()
    depth = np.asarray(depth, np.float32)
    c2w = np.asarray(c2w, np.float64)
    _check(depth, rgb, c2w, static)
    n, h, w = depth.shape
    med = scene_depth(depth)
    pos = depth[depth > 0]
    trunc = cfg.depth_trunc or 1.5 * float(np.percentile(pos, 95))
    # The volume is a cube around the (robust) extent of the integrated points.
    rays = _rays(h, w, np.asarray(intrinsics, np.float64))[::4, ::4]
    sub = np.where((depth > 0) & (depth < trunc), depth, 0)[:, ::4, ::4]
    pts = np.concatenate([(rays[d > 0] * d[d > 0, None]) @ T[:3, :3].T + T[:3, 3]
                          for d, T in zip(sub, c2w)])
    lo, hi = np.percentile(pts, 0.5, axis=0), np.percentile(pts, 99.5, axis=0)
    voxel = cfg.tsdf_voxel or med / 150.0
    margin = 2 * cfg.tsdf_trunc * voxel
    length = float((hi - lo).max() + 2 * margin)
    res = int(np.clip(np.ceil(length / voxel), 16, cfg.tsdf_max_resolution))
    voxel = length / res
    vol = o3d.pipelines.integration.UniformTSDFVolume(
        length=length, resolution=res, sdf_trunc=cfg.tsdf_trunc * voxel,
        color_type=o3d.pipelines.integration.TSDFVolumeColorType.RGB8, origin=lo - margin)
    fx, fy, cx, cy = np.asarray(intrinsics, np.float64)
    intr = o3d.camera.PinholeCameraIntrinsic(w, h, fx, fy, cx, cy)
    for i in range(n):
        d = depth[i] if static is None else np.where(static[i], depth[i], 0).astype(np.float32)
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.ascontiguousarray(rgb[i])), o3d.geometry.Image(np.ascontiguousarray(d)),
            depth_scale=1.0, depth_trunc=trunc, convert_rgb_to_intensity=False)
        vol.integrate(rgbd, intr, np.linalg.inv(c2w[i]))  # Open3D takes world-to-camera
    mesh = vol.extract_triangle_mesh()
    mesh.compute_vertex_normals()
    return mesh


def sample_mesh(mesh, n_points: int = 50000, seed: int = 0) -> np.ndarray:
    """``[n_points, 3]`` points uniformly sampled on an Open3D mesh's surface."""
    o3d = import_open3d()
    if len(mesh.triangles) == 0:
        raise InputError("mesh has no triangles")
    o3d.utility.random.seed(seed)
    return np.asarray(mesh.sample_points_uniformly(n_points).points)


def chamfer_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Symmetric Chamfer distance: mean of the two mean nearest-neighbour distances."""
    if len(a) == 0 or len(b) == 0:
        raise InputError("Chamfer distance of an empty point set")
    da, _ = cKDTree(b).query(a)
    db, _ = cKDTree(a).query(b)
    return float(0.5 * (da.mean() + db.mean()))
