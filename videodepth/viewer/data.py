"""What ``wp-view`` shows, read from a run's output folder (docs/formats.md).

A pose-stage folder alone gives the camera path, keyframes, motion masks and, as points,
the keyframes' bundle-adjusted disparity back-projected; a depth-stage folder adds the
fused cloud (``points.ply``) and the per-frame depth (``depth.npz``). Frames come from the
exports' ``images/``, else from the input that ``run.json`` names, else the frustums stay
empty.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from videodepth.export import preview_fps
from wildpose.errors import InputError, MissingInputError
from wildpose.geometry.alignment import align_trajectory, associate
from wildpose.io.intrinsics import resize_intrinsics
from wildpose.io.npzmap import npz_array
from wildpose.io.outputs import LOWRES_FACTOR, pose_preprocessor, read_pose_outputs, read_tum

from .config import ViewerConfig

log = logging.getLogger(__name__)

__all__ = ["ViewerConfig", "ViewData", "load_view", "read_ply_points", "backproject", "align_ground_truth"]


@dataclass
class ViewData:
    """Arrays of one run, N frames (positions 0..N-1 of the pose folder).

    c2w ``[N, 4, 4]``; keyframe ``[N]`` bool; timestamps ``[N]``; frame_indices ``[N]``;
    intrinsics ``[4]`` of ``image_size`` (working); frames ``[N, h, w, 3]`` uint8 or None;
    masks: input frame index -> its motion mask PNG; points ``[M, 3]``, colors
    ``[M, 3]`` uint8, points_kind (what the points are); depth ``[D, hd, wd]`` or None with
    depth_positions ``[D]`` (positions with depth) and depth_intrinsics ``[4]``;
    gt_c2w ``[G, 4, 4]`` aligned into the run's frame, or None; fps: playback rate.
    """

    c2w: np.ndarray
    keyframe: np.ndarray
    timestamps: np.ndarray
    frame_indices: np.ndarray
    intrinsics: np.ndarray
    image_size: tuple[int, int]
    frames: np.ndarray | None
    masks: dict[int, Path]
    points: np.ndarray
    colors: np.ndarray
    points_kind: str
    depth: np.ndarray | None
    depth_positions: np.ndarray
    depth_intrinsics: np.ndarray | None
    gt_c2w: np.ndarray | None
    gt_scale: float | None
    fps: float


def read_ply_points(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Points ``[M, 3]`` float32 and colours ``[M, 3]`` uint8 of the depth stage's binary PLY."""
    data = Path(path).read_bytes()
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise InputError(f"{path}: not a PLY file")
    header = data[:end].decode("ascii", "replace").splitlines()
    if "format binary_little_endian 1.0" not in header:
        raise InputError(f"{path}: only binary little-endian PLY is read")
    props = [line.split()[1:] for line in header if line.startswith("property")]
    types = {"float": "<f4", "double": "<f8", "uchar": "u1", "uint8": "u1"}
    try:
        n = int(next(line.split()[2] for line in header if line.startswith("element vertex")))
        dtype = np.dtype([(name, types[kind]) for kind, name in props])
    except (StopIteration, KeyError, ValueError, IndexError) as e:
        raise InputError(f"{path}: unsupported PLY header ({e})") from None
    rec = np.frombuffer(data, dtype, count=n, offset=end + len(b"end_header\n"))
    pts = np.stack([rec[c] for c in ("x", "y", "z")], 1).astype(np.float32)
    if {"red", "green", "blue"} <= set(dtype.names):
        cols = np.stack([rec[c] for c in ("red", "green", "blue")], 1).astype(np.uint8)
    else:
        cols = np.full((n, 3), 160, np.uint8)
    return pts, cols


def backproject(depth: np.ndarray, c2w: np.ndarray, intrinsics, step: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """World points ``[P, 3]`` of a depth map's positive pixels (every ``step``-th row and
    column), and their ``[P, 2]`` pixel coordinates (x, y)."""
    fx, fy, cx, cy = np.asarray(intrinsics, np.float64)
    v, u = np.mgrid[0:depth.shape[0]:step, 0:depth.shape[1]:step]
    d = depth[v, u]
    ok = d > 0
    u, v, d = u[ok], v[ok], d[ok]
    cam = np.stack([(u - cx) / fx * d, (v - cy) / fy * d, d], 1)
    return (cam @ c2w[:3, :3].T + c2w[:3, 3]).astype(np.float32), np.stack([u, v], 1)


def align_ground_truth(path: str | Path, c2w: np.ndarray, timestamps: np.ndarray,
                       max_gap: float) -> tuple[np.ndarray, float]:
    """A TUM ground truth brought into the run's frame: the Sim(3) that best maps the
    matched ground-truth camera centres onto the run's (``eval.metrics.trajectory``'s
    alignment, estimate and reference swapped so the scene stays put) applied to every
    ground-truth pose. Returns the poses ``[G, 4, 4]`` and the scale run / ground truth."""
    t_gt, gt = read_tum(path)
    iq, ir = associate(timestamps, t_gt, max_gap)
    if len(iq) < 3:
        raise InputError(f"{path}: only {len(iq)} of the run's {len(timestamps)} frames have a "
                         f"ground-truth pose within {max_gap} s; at least 3 are needed to align it")
    _, r, t, s = align_trajectory(gt[ir], c2w[iq], "sim3")
    out = gt.copy()
    out[:, :3, :3] = r @ gt[:, :3, :3]
    out[:, :3, 3] = s * gt[:, :3, 3] @ r.T + t
    return out[np.argsort(t_gt, kind="stable")], s


def _frames(folder: Path, pose, width: int) -> np.ndarray | None:
    """Working-resolution frames of every pose position, resized to ``width``, or None."""
    names = [folder / "images" / f"{int(f):06d}.jpg" for f in pose.frame_indices]
    h, w = pose.image_size
    size = (width, max(1, round(h * width / w)))
    if all(p.is_file() for p in names):
        return np.stack([cv2.resize(cv2.imread(str(p))[..., ::-1], size, interpolation=cv2.INTER_AREA)
                         for p in names])
    from videodepth.inputs import recorded_source

    try:
        source = recorded_source(pose, required=False)
    except (MissingInputError, InputError) as e:
        log.warning("no frames to show: %s", e)
        return None
    if source is None:
        images = sorted((folder / "images").glob("*.jpg"))
        return None if not images else _partial(images, pose, size)
    pre = pose_preprocessor(pose)
    wanted = {int(f): k for k, f in enumerate(pose.frame_indices)}
    out = np.zeros((len(wanted), size[1], size[0], 3), np.uint8)
    for fr in source:
        if fr.index in wanted:
            out[wanted[fr.index]] = cv2.resize(pre(fr.rgb), size, interpolation=cv2.INTER_AREA)
    return out


def _partial(images: list[Path], pose, size) -> np.ndarray:
    """Frames from the exports' images of a ``--depth-every`` run: each position shows the
    image of the nearest frame that has one."""
    have = np.array([int(p.stem) for p in images])
    nearest = np.abs(pose.frame_indices[:, None] - have[None]).argmin(1)
    cache = {}
    for k in np.unique(nearest):
        cache[k] = cv2.resize(cv2.imread(str(images[k]))[..., ::-1], size, interpolation=cv2.INTER_AREA)
    return np.stack([cache[k] for k in nearest])


def load_view(folder: str | Path, gt: str | Path | None = None, config: ViewerConfig | None = None) -> ViewData:
    """Read a wp-pose or wp-depth output folder for viewing.

    Raises:
        MissingInputError: the folder or one of the pose stage's files is missing.
        InputError: a file is damaged, or ``gt`` cannot be aligned.
    """
    cfg = config or ViewerConfig()
    folder = Path(folder)
    if not folder.is_dir():
        raise MissingInputError(f"output folder not found: {folder}")
    pose = read_pose_outputs(folder)
    n = len(pose.c2w)
    keyframe = np.zeros(n, bool)
    keyframe[pose.keyframe_indices] = True
    frames = _frames(folder, pose, cfg.image_width)
    masks = {int(f): folder / "masks" / f"dynamic_{int(f):06d}.png" for f in pose.frame_indices}
    rng = np.random.default_rng(cfg.seed)
    depth, depth_pos, depth_K = None, np.zeros(0, np.int64), None
    if (folder / "depth.npz").is_file():
        depth = npz_array(folder / "depth.npz", "depth")  # memory-mapped: frames are read as shown
        depth_K = np.asarray(npz_array(folder / "depth.npz", "intrinsics"))
        pos = {int(f): k for k, f in enumerate(pose.frame_indices)}
        depth_pos = np.array([pos[int(f)] for f in npz_array(folder / "depth.npz", "frame_indices")], np.int64)
    if (folder / "points.ply").is_file():
        points, colors = read_ply_points(folder / "points.ply")
        kind = "fused point cloud (points.ply)"
    else:  # the pose stage alone: its keyframes' disparity
        h8, w8 = pose.keyframe_disps.shape[1:]
        K8 = resize_intrinsics(pose.intrinsics, 1.0 / LOWRES_FACTOR)
        pts, cols = [], []
        for k, p in enumerate(pose.keyframe_indices):
            disp = pose.keyframe_disps[k]
            static = pose.static_prob[p] > 0.5
            d = np.where((disp > 0) & static, 1.0 / np.maximum(disp, 1e-9), 0.0)
            xyz, uv = backproject(d, pose.c2w[p], K8)
            pts.append(xyz)
            if frames is not None:
                fh, fw = frames.shape[1:3]
                fu = np.clip(((uv[:, 0] + 0.5) * fw / w8).astype(int), 0, fw - 1)
                fv = np.clip(((uv[:, 1] + 0.5) * fh / h8).astype(int), 0, fh - 1)
                cols.append(frames[p][fv, fu])
            else:
                cols.append(np.full((len(xyz), 3), 150, np.uint8))
        points, colors = np.concatenate(pts), np.concatenate(cols)
        kind = "keyframes' bundle-adjusted depth (pose stage only)"
    if len(points) > cfg.max_points:
        pick = rng.choice(len(points), cfg.max_points, replace=False)
        points, colors = points[pick], colors[pick]
    gt_c2w, gt_scale = (None, None)
    if gt is not None:
        gt_c2w, gt_scale = align_ground_truth(gt, pose.c2w, pose.timestamps, cfg.gt_max_gap)
    return ViewData(pose.c2w, keyframe, pose.timestamps, pose.frame_indices, pose.intrinsics,
                    tuple(pose.image_size), frames, masks, points, colors, kind, depth, depth_pos, depth_K,
                    gt_c2w, gt_scale, preview_fps(pose.timestamps, pose.run_info))
