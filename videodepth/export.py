"""Writers of the depth stage's outputs (docs/formats.md), all atomic.

- depth: 16-bit PNG, value / 5000 = depth (TUM/Bonn scale; 0 = missing; depths beyond
  65535 / 5000 = 13.107 units are written as 0), float ``depth.npz``, and optionally
  float32 OpenEXR (one channel ``Z``, ZIP compression; needs the ``OpenEXR`` package);
- masks: 8-bit PNG, 255 = moving;
- point clouds: binary little-endian PLY (x, y, z float32, red, green, blue uchar);
- meshes: PLY / OBJ / GLB through Open3D (format from the suffix);
- COLMAP model, binary and text, with tracks (:mod:`videodepth.colmap`);
- nerfstudio ``transforms.json``: camera-to-world in OpenGL axes (OpenCV c2w @
  diag(1, -1, -1, 1));
- preview video: RGB | colour-mapped depth | dynamic mask, side by side, over a depth
  legend, at the input's frame rate (mp4v).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from wildpose.errors import InputError, MissingPackageError
from wildpose.io.atomic import atomic_path, atomic_write_text
from wildpose.io.colormap import colorize_depth, depth_legend, depth_range

from .colmap import write_colmap_text
from .fusion import PointCloud, import_open3d

__all__ = ["DEPTH_PNG_SCALE", "write_depth_png", "read_depth_png", "write_depth_exr",
           "read_depth_exr", "openexr", "write_depth_npz",
           "write_mask_png", "write_ply_points", "write_mesh", "write_colmap_text",
           "write_transforms_json", "opencv_to_opengl", "write_preview_video", "preview_fps", "colorize_depth"]

DEPTH_PNG_SCALE = 5000.0
_GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])


def _imwrite(path: Path, img: np.ndarray) -> None:
    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp), img):
            raise OSError(f"OpenCV could not write {path}")


def write_depth_png(path: str | Path, depth: np.ndarray, scale: float = DEPTH_PNG_SCALE) -> int:
    """16-bit depth PNG ``round(depth * scale)``; returns how many pixels were out of range."""
    depth = np.asarray(depth, np.float64)
    if depth.ndim != 2:
        raise InputError(f"depth PNG needs an [H, W] map, got {depth.shape}")
    val = np.where(np.isfinite(depth) & (depth > 0), np.rint(depth * scale), 0)
    over = val > 65535
    _imwrite(Path(path), np.where(over, 0, val).astype(np.uint16))
    return int(over.sum())


def read_depth_png(path: str | Path, scale: float = DEPTH_PNG_SCALE) -> np.ndarray:
    """Inverse of :func:`write_depth_png`: ``[H, W]`` float32, 0 = missing."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None or img.dtype != np.uint16 or img.ndim != 2:
        raise InputError(f"{path}: not a 16-bit single-channel PNG")
    return img.astype(np.float32) / scale


def openexr():
    """The ``OpenEXR`` module (optional dependency, extra ``exr``)."""
    try:
        import OpenEXR
    except ImportError as e:
        raise MissingPackageError("EXR depth needs the OpenEXR package: pip install "
                                  "'wildpose[exr]' (or pip install OpenEXR)") from e
    return OpenEXR


def write_depth_exr(path: str | Path, depth: np.ndarray) -> None:
    """Float32 depth ``[H, W]`` as a one-channel (``Z``) OpenEXR image; 0 = missing
    (non-finite and non-positive values are written as 0, as in the PNG)."""
    exr = openexr()
    depth = np.asarray(depth, np.float32)
    if depth.ndim != 2:
        raise InputError(f"depth EXR needs an [H, W] map, got {depth.shape}")
    z = np.ascontiguousarray(np.where(np.isfinite(depth) & (depth > 0), depth, 0), np.float32)
    header = {"compression": exr.ZIP_COMPRESSION, "type": exr.scanlineimage}
    with atomic_path(Path(path)) as tmp:
        with exr.File(header, {"Z": z}) as f:
            f.write(str(tmp))


def read_depth_exr(path: str | Path) -> np.ndarray:
    """Inverse of :func:`write_depth_exr`: ``[H, W]`` float32, 0 = missing."""
    exr = openexr()
    try:
        with exr.File(str(path)) as f:
            channels = f.channels()
            if "Z" not in channels:
                raise InputError(f"{path}: no Z channel (has {sorted(channels)})")
            return np.asarray(channels["Z"].pixels, np.float32)
    except (OSError, RuntimeError) as e:
        raise InputError(f"{path}: not a readable OpenEXR image ({e})") from e


def write_depth_npz(path: str | Path, depth: np.ndarray, uncertainty: np.ndarray,
                    frame_indices: np.ndarray, intrinsics: np.ndarray,
                    init_depth: np.ndarray | None = None) -> None:
    """``depth.npz``: ``depth [N,H,W]`` float32, ``uncertainty``, ``frame_indices``,
    ``intrinsics``, and ``init_depth`` (the optimiser's start, same shape) when given."""
    arrays = dict(depth=np.asarray(depth, np.float32), uncertainty=np.asarray(uncertainty, np.float32),
                  frame_indices=np.asarray(frame_indices, np.int64),
                  intrinsics=np.asarray(intrinsics, np.float64))
    if init_depth is not None:
        arrays["init_depth"] = np.asarray(init_depth, np.float32)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)


def write_mask_png(path: str | Path, dynamic: np.ndarray) -> None:
    """Dynamic mask PNG (bool or [0, 1] float, True / > 0.5 = moving -> 255)."""
    _imwrite(Path(path), np.where(np.asarray(dynamic) > 0.5, 255, 0).astype(np.uint8))


def write_ply_points(path: str | Path, cloud: PointCloud) -> None:
    """Binary PLY point cloud with colours."""
    n = len(cloud)
    header = ("ply\nformat binary_little_endian 1.0\n"
              f"element vertex {n}\nproperty float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    rec = np.empty(n, dtype=[("p", "<f4", 3), ("c", "u1", 3)])
    rec["p"], rec["c"] = cloud.points, cloud.colors
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(header.encode("ascii"))
            f.write(rec.tobytes())


def _glb_bytes(vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray | None,
               colors: np.ndarray | None) -> bytes:
    # glTF 2.0 binary: one mesh primitive; float32 attributes, uint32 indices, 4-byte aligned.
    arrays = [("POSITION", vertices.astype("<f4"), "VEC3")]
    if normals is not None and len(normals) == len(vertices):
        arrays.append(("NORMAL", normals.astype("<f4"), "VEC3"))
    if colors is not None and len(colors) == len(vertices):
        arrays.append(("COLOR_0", colors.astype("<f4"), "VEC3"))
    arrays.append(("indices", faces.astype("<u4").reshape(-1), "SCALAR"))
    blob, views, accessors = b"", [], []
    for k, (name, arr, kind) in enumerate(arrays):
        views.append({"buffer": 0, "byteOffset": len(blob), "byteLength": arr.nbytes,
                      "target": 34963 if name == "indices" else 34962})
        acc = {"bufferView": k, "componentType": 5125 if name == "indices" else 5126,
               "count": int(len(arr)), "type": kind}
        if name == "POSITION":
            acc["min"], acc["max"] = arr.min(0).tolist(), arr.max(0).tolist()
        accessors.append(acc)
        blob += arr.tobytes()
    attrs = {name: k for k, (name, _, _) in enumerate(arrays[:-1])}
    doc = {"asset": {"version": "2.0", "generator": "wildpose videodepth"},
           "buffers": [{"byteLength": len(blob)}], "bufferViews": views, "accessors": accessors,
           "meshes": [{"primitives": [{"attributes": attrs, "indices": len(arrays) - 1, "mode": 4}]}],
           "nodes": [{"mesh": 0}], "scenes": [{"nodes": [0]}], "scene": 0}
    js = json.dumps(doc, separators=(",", ":")).encode("utf-8")
    js += b" " * (-len(js) % 4)
    blob += b"\0" * (-len(blob) % 4)
    total = 12 + 8 + len(js) + 8 + len(blob)
    head = np.array([0x46546C67, 2, total, len(js), 0x4E4F534A], "<u4").tobytes()
    return head + js + np.array([len(blob), 0x004E4942], "<u4").tobytes() + blob


def write_mesh(path: str | Path, mesh) -> None:
    """Write an Open3D mesh with vertex colours; the format (.ply, .obj, .glb) follows the suffix.

    GLB is written here (glTF 2.0 binary, world coordinates as they are), because Open3D
    0.20's own GLB output cannot be read back.
    """
    o3d = import_open3d()
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".ply", ".obj", ".glb"):
        raise InputError(f"mesh format must be .ply, .obj or .glb, got {path}")
    if len(mesh.triangles) == 0:
        raise InputError(f"mesh for {path} has no triangles")
    with atomic_path(path) as tmp:
        if suffix == ".glb":
            tmp.write_bytes(_glb_bytes(
                np.asarray(mesh.vertices), np.asarray(mesh.triangles),
                np.asarray(mesh.vertex_normals) if mesh.has_vertex_normals() else None,
                np.asarray(mesh.vertex_colors) if mesh.has_vertex_colors() else None))
        else:
            if suffix == ".obj" and mesh.has_triangle_normals():
                # OBJ has no per-face normals; Open3D would say so on stdout for every write.
                mesh = o3d.geometry.TriangleMesh(mesh)
                mesh.triangle_normals = o3d.utility.Vector3dVector()
            if not o3d.io.write_triangle_mesh(str(tmp), mesh, write_vertex_colors=True):
                raise OSError(f"Open3D could not write {path}")


def opencv_to_opengl(c2w: np.ndarray) -> np.ndarray:
    """Camera-to-world ``[..., 4, 4]`` from OpenCV axes (x right, y down, z forward) to OpenGL."""
    return np.asarray(c2w, np.float64) @ _GL_FROM_CV


def write_transforms_json(path: str | Path, c2w: np.ndarray, intrinsics, size: tuple[int, int],
                          image_paths: Sequence[str], depth_paths: Sequence[str] | None = None,
                          mask_paths: Sequence[str] | None = None) -> None:
    """nerfstudio ``transforms.json`` (one shared pinhole camera, OpenGL camera-to-world).

    ``intrinsics`` have pixel centres at integers; nerfstudio, as COLMAP, puts them at
    +0.5, so cx and cy are written half a pixel larger. ``depth_paths`` must be maps of
    ``size``. ``mask_paths`` are nerfstudio masks (0 = ignore, i.e. moving pixels), relative paths.
    """
    c2w = np.asarray(c2w, np.float64)
    fx, fy, cx, cy = (float(v) for v in np.asarray(intrinsics, np.float64) + [0, 0, 0.5, 0.5])
    h, w = size
    frames = []
    for k, m in enumerate(opencv_to_opengl(c2w)):
        fr = {"file_path": str(image_paths[k]), "transform_matrix": m.tolist()}
        if depth_paths is not None:
            fr["depth_file_path"] = str(depth_paths[k])
        if mask_paths is not None:
            fr["mask_path"] = str(mask_paths[k])
        frames.append(fr)
    doc = {"camera_model": "OPENCV", "fl_x": fx, "fl_y": fy, "cx": cx, "cy": cy, "w": int(w),
           "h": int(h), "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0,
           "depth_unit_scale_factor": 1.0 / DEPTH_PNG_SCALE, "frames": frames}
    atomic_write_text(path, json.dumps(doc, indent=2))


def preview_fps(timestamps, run_info: dict | None = None, default: float = 10.0) -> float:
    """Frame rate that plays frames of these ``[N]`` timestamps in real time: 1 / the median
    step, within 1..120. ``default`` without two increasing timestamps, or when ``run_info``
    (run.json) says they are not seconds (image folders without a frame rate, arrays: their
    timestamps count frames)."""
    spec = (run_info or {}).get("input", {})
    if run_info is not None and spec.get("kind") not in ("video", "tum") and not spec.get("fps"):
        return default
    dt = np.diff(np.asarray(timestamps, np.float64))
    dt = dt[np.isfinite(dt) & (dt > 0)]
    return float(np.clip(1.0 / np.median(dt), 1.0, 120.0)) if dt.size else default


def write_preview_video(path: str | Path, rgb: np.ndarray, depth: np.ndarray,
                        dynamic: np.ndarray | None = None, fps: float = 10.0, unit: str = "") -> None:
    """``[N, H, W, 3]`` RGB | depth | mask side by side as an mp4 (frames resized to the depth's
    size), above a legend of the depth colours (``unit`` after the largest depth)."""
    n, h, w = depth.shape
    lo, hi = depth_range(depth)
    legend = depth_legend(lo, hi, w, height=max(20, h // 8), unit=unit)
    strip = np.zeros((legend.shape[0], 3 * w, 3), np.uint8)
    strip[:, w:2 * w] = legend
    with atomic_path(path) as tmp:
        writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), fps, (3 * w, h + len(strip)))
        if not writer.isOpened():
            raise OSError(f"OpenCV cannot encode mp4 video for {path}")
        try:
            for i in range(n):
                img = cv2.resize(rgb[i], (w, h), interpolation=cv2.INTER_AREA)
                mask = np.zeros((h, w, 3), np.uint8)
                if dynamic is not None:
                    mask[dynamic[i] > 0.5] = 255
                panel = np.concatenate([img, colorize_depth(depth[i], lo, hi), mask], axis=1)
                panel = np.concatenate([panel, strip], axis=0)
                writer.write(np.ascontiguousarray(panel[..., ::-1]))
        finally:
            writer.release()
