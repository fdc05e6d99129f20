"""COLMAP sparse model of the depth stage's result, binary (``*.bin``) and text (``*.txt``).

One PINHOLE camera, one image per frame (world-to-camera, qw first), and the fused points
with their tracks: each point lists the images and 2-D points it was fused from or
confirmed by (:class:`~videodepth.fusion.Tracks`), so COLMAP's bundle adjuster, point
filters and the visibility checks of 3DGS loaders have observations to work with.

Pixel convention: COLMAP puts the centre of the top-left pixel at (0.5, 0.5), the pose
stage at (0, 0); the camera's cx, cy and every 2-D point are shifted by half a pixel.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from wildpose.errors import InputError
from wildpose.io.atomic import atomic_open, atomic_write_text

from .fusion import PointCloud
from .options import DEFAULT_COLMAP_POINTS

__all__ = ["ColmapModel", "colmap_model", "write_colmap_binary", "write_colmap_text", "write_colmap",
           "MIN_TRACK_LENGTH"]

MIN_TRACK_LENGTH = 2
_PINHOLE = 1  # COLMAP's model id
_HALF_PIXEL = 0.5


@dataclass
class ColmapModel:
    """A COLMAP model in arrays (ids are 1-based, as COLMAP's).

    Attributes:
        camera: ``(width, height, fx, fy, cx, cy)`` in COLMAP's pixel convention.
        qvec: ``[N, 4]`` world-to-camera rotations (w, x, y, z); tvec: ``[N, 3]``.
        names: N image names.
        xyz: ``[M, 3]``; rgb: ``[M, 3]`` uint8; error: ``[M]`` mean reprojection error (px).
        obs_image: ``[T]`` 0-based image of each observation, sorted by image;
        obs_xy: ``[T, 2]`` its 2-D point; obs_point: ``[T]`` 0-based point.
    """

    camera: tuple
    qvec: np.ndarray
    tvec: np.ndarray
    names: list[str]
    xyz: np.ndarray
    rgb: np.ndarray
    error: np.ndarray
    obs_image: np.ndarray
    obs_xy: np.ndarray
    obs_point: np.ndarray

    def point2d_index(self) -> np.ndarray:
        """``[T]`` index of each observation among its image's 2-D points."""
        starts = np.searchsorted(self.obs_image, np.arange(len(self.names)))
        return np.arange(len(self.obs_image)) - starts[self.obs_image]

    def tracks(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Observations ordered by point: ``(order [T], counts [M], offsets [M + 1])``."""
        order = np.argsort(self.obs_point, kind="stable")
        counts = np.bincount(self.obs_point, minlength=len(self.xyz))
        return order, counts, np.concatenate([[0], np.cumsum(counts)])


def colmap_model(c2w: np.ndarray, intrinsics, size: tuple[int, int], image_names: Sequence[str],
                 cloud: PointCloud | None = None, depth_size: tuple[int, int] | None = None,
                 max_points: int | None = DEFAULT_COLMAP_POINTS, seed: int = 0) -> ColmapModel:
    """Build the model.

    Args:
        c2w: ``[N, 4, 4]`` camera-to-world (OpenCV axes, as COLMAP's).
        intrinsics: ``[4]`` of images of ``size = (H, W)`` (pixel centres at integers).
        image_names: N file names relative to the image folder.
        cloud: the points; their tracks (frame positions 0..N-1, pixels of the depth maps of
            ``depth_size``) become the images' 2-D points. None: no points.
        depth_size: ``(h, w)`` of the maps the tracks' pixels refer to; None = ``size``.
        max_points: keep at most this many points, those seen by the most images first
            (ties drawn with ``seed``; without tracks a random subset); None = all. With
            tracks, points seen by fewer than ``MIN_TRACK_LENGTH`` images are left out, as
            COLMAP's own models hold none: one view does not fix a point.
    """
    c2w = np.asarray(c2w, np.float64)
    if c2w.ndim != 3 or c2w.shape[1:] != (4, 4) or len(image_names) != len(c2w):
        raise InputError(f"COLMAP export: {len(image_names)} names for poses of shape {c2w.shape}")
    if max_points is not None and max_points < 1:
        raise InputError(f"COLMAP export: the point count must be positive, got {max_points}")
    h, w = size
    fx, fy, cx, cy = np.asarray(intrinsics, np.float64)
    camera = (int(w), int(h), fx, fy, cx + _HALF_PIXEL, cy + _HALF_PIXEL)
    w2c = np.linalg.inv(c2w)
    q = Rotation.from_matrix(w2c[:, :3, :3]).as_quat()  # x, y, z, w
    qvec = np.concatenate([q[:, 3:], q[:, :3]], 1)
    xyz, rgb = np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
    obs_point, obs_image, obs_xy = np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 2))
    if cloud is not None and len(cloud):
        xyz, rgb = np.asarray(cloud.points, np.float64), np.asarray(cloud.colors, np.uint8)
        tr = cloud.tracks
        if tr is not None:
            if len(tr) and (tr.frame.min() < 0 or tr.frame.max() >= len(c2w)):
                raise InputError("COLMAP export: a track names a frame outside the images")
            hd, wd = depth_size or size
            obs_point, obs_image = tr.point, tr.frame
            obs_xy = (tr.uv.astype(np.float64) + _HALF_PIXEL) * [w / wd, h / hd]
            seen = np.bincount(obs_point, minlength=len(xyz))
            cap = len(xyz) if max_points is None else max_points
            tie = np.random.default_rng(seed).random(len(xyz))
            chosen = np.lexsort((tie, -seen))[:cap]
            chosen = np.sort(chosen[seen[chosen] >= MIN_TRACK_LENGTH])
            new_id = np.full(len(xyz), -1, np.int64)
            new_id[chosen] = np.arange(len(chosen))
            xyz, rgb = xyz[chosen], rgb[chosen]
            keep = new_id[obs_point] >= 0
            obs_point, obs_image, obs_xy = new_id[obs_point[keep]], obs_image[keep], obs_xy[keep]
        elif max_points is not None and len(xyz) > max_points:
            chosen = np.sort(np.random.default_rng(seed).choice(len(xyz), max_points, replace=False))
            xyz, rgb = xyz[chosen], rgb[chosen]
    order = np.argsort(obs_image, kind="stable")
    obs_point, obs_image, obs_xy = obs_point[order], obs_image[order], obs_xy[order]
    error = _reprojection_error(camera, w2c, xyz, obs_point, obs_image, obs_xy)
    return ColmapModel(camera, qvec, w2c[:, :3, 3], list(image_names), xyz, rgb, error,
                       obs_image, obs_xy, obs_point)


def _reprojection_error(camera, w2c, xyz, obs_point, obs_image, obs_xy) -> np.ndarray:
    """``[M]`` mean distance (px) between each point's projections and its 2-D points."""
    if len(obs_point) == 0:
        return np.zeros(len(xyz))
    _, _, fx, fy, cx, cy = camera
    p = np.einsum("kab,kb->ka", w2c[obs_image, :3, :3], xyz[obs_point]) + w2c[obs_image, :3, 3]
    proj = np.stack([fx * p[:, 0] / p[:, 2] + cx, fy * p[:, 1] / p[:, 2] + cy], 1)
    dist = np.linalg.norm(proj - obs_xy, axis=1)
    counts = np.bincount(obs_point, minlength=len(xyz))
    return np.bincount(obs_point, dist, minlength=len(xyz)) / np.maximum(counts, 1)


def write_colmap_text(folder: str | Path, c2w: np.ndarray, intrinsics, size: tuple[int, int],
                      image_names: Sequence[str], cloud: PointCloud | None = None,
                      model: ColmapModel | None = None, **kwargs) -> None:
    """COLMAP text model (``cameras.txt``, ``images.txt``, ``points3D.txt``) in ``folder``;
    arguments as :func:`colmap_model` (or a ``model`` built by it)."""
    m = model or colmap_model(c2w, intrinsics, size, image_names, cloud, **kwargs)
    folder = Path(folder)
    width, height, *params = m.camera
    atomic_write_text(folder / "cameras.txt",
                      "# Camera list: CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"
                      f"1 PINHOLE {width} {height} " + " ".join(f"{v:.10g}" for v in params) + "\n")
    idx2d = m.point2d_index()
    starts = np.searchsorted(m.obs_image, np.arange(len(m.names) + 1))
    lines = ["# IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME", "# POINTS2D[] as (X, Y, POINT3D_ID)"]
    for k, name in enumerate(m.names):
        qk, tk = m.qvec[k], m.tvec[k]
        lines.append(f"{k + 1} " + " ".join(f"{v:.12g}" for v in (*qk, *tk)) + f" 1 {name}")
        a, b = starts[k], starts[k + 1]
        rows = np.concatenate([m.obs_xy[a:b], m.obs_point[a:b, None] + 1.0], 1)
        lines.append(" ".join(["%.3f %.3f %d"] * (b - a)) % tuple(rows.ravel().tolist()))
    atomic_write_text(folder / "images.txt", "\n".join(lines) + "\n")
    order, _, offsets = m.tracks()
    pairs = np.stack([m.obs_image[order] + 1, idx2d[order]], 1).ravel().astype(str).tolist()
    rows = ["# POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)"]
    for k, (p, c, e) in enumerate(zip(m.xyz.tolist(), m.rgb.tolist(), m.error.tolist())):
        track = " ".join(pairs[2 * offsets[k]:2 * offsets[k + 1]])
        rows.append(f"{k + 1} {p[0]:.7g} {p[1]:.7g} {p[2]:.7g} {c[0]} {c[1]} {c[2]} {e:.4g} {track}".rstrip())
    atomic_write_text(folder / "points3D.txt", "\n".join(rows) + "\n")


def write_colmap_binary(folder: str | Path, c2w: np.ndarray, intrinsics, size: tuple[int, int],
                        image_names: Sequence[str], cloud: PointCloud | None = None,
                        model: ColmapModel | None = None, **kwargs) -> None:
    """COLMAP binary model (``cameras.bin``, ``images.bin``, ``points3D.bin``, little-endian)
    in ``folder``; arguments as :func:`write_colmap_text`."""
    m = model or colmap_model(c2w, intrinsics, size, image_names, cloud, **kwargs)
    folder = Path(folder)
    width, height, *params = m.camera
    with atomic_open(folder / "cameras.bin") as f:
        f.write(struct.pack("<QiiQQ4d", 1, 1, _PINHOLE, width, height, *params))
    idx2d = m.point2d_index()
    starts = np.searchsorted(m.obs_image, np.arange(len(m.names) + 1))
    p2d = np.zeros(len(m.obs_image), dtype=[("x", "<f8"), ("y", "<f8"), ("id", "<i8")])
    p2d["x"], p2d["y"], p2d["id"] = m.obs_xy[:, 0], m.obs_xy[:, 1], m.obs_point + 1
    with atomic_open(folder / "images.bin") as f:
        f.write(struct.pack("<Q", len(m.names)))
        for k, name in enumerate(m.names):
            a, b = starts[k], starts[k + 1]
            f.write(struct.pack("<i7di", k + 1, *m.qvec[k], *m.tvec[k], 1))
            f.write(name.encode("utf-8") + b"\0")
            f.write(struct.pack("<Q", b - a))
            f.write(p2d[a:b].tobytes())
    order, counts, offsets = m.tracks()
    head = np.zeros(len(m.xyz), dtype=[("id", "<u8"), ("xyz", "<f8", 3), ("rgb", "u1", 3),
                                       ("err", "<f8"), ("n", "<u8")])
    head["id"], head["xyz"], head["rgb"], head["err"], head["n"] = (
        np.arange(1, len(m.xyz) + 1), m.xyz, m.rgb, m.error, counts)
    track = np.zeros(len(order), dtype=[("image", "<i4"), ("p2d", "<i4")])
    track["image"], track["p2d"] = m.obs_image[order] + 1, idx2d[order]
    head_bytes, track_bytes = head.tobytes(), track.tobytes()
    hs, ts = head.dtype.itemsize, track.dtype.itemsize
    with atomic_open(folder / "points3D.bin") as f:
        f.write(struct.pack("<Q", len(m.xyz)))
        for k in range(len(m.xyz)):
            f.write(head_bytes[k * hs:(k + 1) * hs])
            f.write(track_bytes[offsets[k] * ts:offsets[k + 1] * ts])


def write_colmap(folder: str | Path, c2w: np.ndarray, intrinsics, size: tuple[int, int],
                 image_names: Sequence[str], cloud: PointCloud | None = None,
                 formats: Sequence[str] = ("bin", "txt"), **kwargs) -> ColmapModel:
    """The model in each of ``formats`` (``bin``, ``txt``) in ``folder``; returns it."""
    bad = [f for f in formats if f not in ("bin", "txt")]
    if bad:
        raise InputError(f"COLMAP export: unknown format(s) {bad}; choose from ['bin', 'txt']")
    m = colmap_model(c2w, intrinsics, size, image_names, cloud, **kwargs)
    if "bin" in formats:
        write_colmap_binary(folder, c2w, intrinsics, size, image_names, model=m)
    if "txt" in formats:
        write_colmap_text(folder, c2w, intrinsics, size, image_names, model=m)
    return m
