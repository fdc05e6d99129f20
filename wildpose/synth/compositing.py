"""Composite mode: rendered moving objects inserted into a real static RGB-D sequence.

The real frames, depth and poses stay as they are; objects are placed in front of the real
surfaces (at a fraction of the real depth), move as in synthetic scenes, and cover a real
pixel only where they are nearer than the real depth. Every pixel the objects do not
cover is the source pixel, unchanged. Object ids, dynamic masks and per-edge motion masks
are exact; flow of background pixels comes from the real depth and poses (as exact as
those are), and their occlusion is judged against the real depth with a 3 % tolerance.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch
from scipy.spatial.transform import Rotation, Slerp

from wildpose.errors import InputError, MissingInputError
from wildpose.synth.build import Placement, calibrate_coverage, draw_objects
from wildpose.synth.config import SceneConfig
from wildpose.synth.motion import CameraPath, make_pose
from wildpose.synth.raycast import Rays
from wildpose.synth.scene import Scene
from wildpose.synth.sequence import SynthSequence, fill_depth, render_frames, summarize
from wildpose.synth.texture import TextureBank

# Relative depth tolerance against real (noisy) depth in occlusion tests.
_REAL_DEPTH_RTOL = 0.03


def posed_rgbd_listing(root: str | Path) -> tuple[list[Path], list[Path], np.ndarray, np.ndarray]:
    """The files of a posed RGB-D sequence (``rgb/``, ``depth/`` in mm, ``poses.txt``, ``K.txt``), unread.

    Layout: ``rgb/*.jpg|png`` and ``depth/*.png`` (uint16, 0 = missing), matched by sorted
    order; ``poses.txt``: one camera-to-world 4x4 matrix per line (16 numbers, row-major);
    ``K.txt``: 3x3 pinhole matrix.

    Returns:
        rgb and depth paths [N], c2w ``[N, 4, 4]`` float64, intrinsics ``[4]`` float64.
    """
    root = Path(root)
    for name in ("rgb", "depth", "poses.txt", "K.txt"):
        if not (root / name).exists():
            raise MissingInputError(f"{root / name} not found (expected the layout rgb/, "
                                    "depth/, poses.txt, K.txt)")
    rgb_files = sorted(p for p in (root / "rgb").iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png"))
    depth_files = sorted((root / "depth").glob("*.png"))
    poses = np.loadtxt(root / "poses.txt", ndmin=2)
    if poses.shape[1] != 16:
        raise InputError(f"{root / 'poses.txt'}: expected 16 numbers per line, got {poses.shape[1]}")
    if not len(rgb_files) == len(depth_files) == len(poses):
        raise InputError(f"{root}: {len(rgb_files)} images, {len(depth_files)} depth maps and "
                         f"{len(poses)} poses do not match")
    k = np.loadtxt(root / "K.txt")
    if k.shape != (3, 3):
        raise InputError(f"{root / 'K.txt'}: expected a 3x3 matrix, got shape {k.shape}")
    return rgb_files, depth_files, poses.reshape(-1, 4, 4), np.array([k[0, 0], k[1, 1], k[0, 2], k[1, 2]])


def load_posed_rgbd(root: str | Path, start: int = 0, count: int | None = None,
                    stride: int = 1, depth_scale: float = 1000.0):
    """Reads a static posed RGB-D sequence (:func:`posed_rgbd_listing`).

    Args:
        root: sequence folder.
        start, count, stride: which frames (file order) to read; count None = all.
        depth_scale: depth PNG units per metre (1000 = millimetres).

    Returns:
        rgb ``[N, H, W, 3]`` uint8, depth ``[N, H, W]`` float32 metres, c2w ``[N, 4, 4]``
        float64, intrinsics ``[4]`` float64 (fx, fy, cx, cy).
    """
    rgb_files, depth_files, c2w, intrinsics = posed_rgbd_listing(root)
    stop = len(rgb_files) if count is None else min(len(rgb_files), start + count * stride)
    picks = list(range(start, stop, stride))
    if not picks:
        raise InputError(f"{root}: no frames in start={start}, count={count}, stride={stride}")
    rgb = np.stack([cv2.imread(str(rgb_files[i]), cv2.IMREAD_COLOR)[..., ::-1] for i in picks])
    depth = np.stack([cv2.imread(str(depth_files[i]), cv2.IMREAD_UNCHANGED) for i in picks])
    if depth.dtype != np.uint16:
        raise InputError(f"{depth_files[picks[0]]}: expected a 16-bit depth PNG, got {depth.dtype}")
    if depth.shape[1:] != rgb.shape[1:3]:
        raise InputError(f"{root}: depth size {depth.shape[1:]} differs from image size {rgb.shape[1:3]}")
    return (np.ascontiguousarray(rgb), (depth / depth_scale).astype(np.float32), c2w[picks],
            intrinsics)


def recorded_path(c2w: np.ndarray, times: np.ndarray) -> CameraPath:
    """A :class:`CameraPath` through recorded poses ``[N, 4, 4]`` at ``times [N]``
    (linear in position, spherical-linear in rotation; clamped outside the range)."""
    if len(times) == 1:
        return CameraPath("recorded", lambda t, speed: np.broadcast_to(c2w[0], t.shape + (4, 4)).copy())
    slerp = Slerp(times, Rotation.from_matrix(c2w[:, :3, :3]))

    def shape(t: np.ndarray, speed: float) -> np.ndarray:
        tc = np.clip(t, times[0], times[-1])
        pos = np.stack([np.interp(tc, times, c2w[:, a, 3]) for a in range(3)], -1)
        return make_pose(slerp(tc).as_matrix(), pos)

    return CameraPath("recorded", shape)


def _depth_probe(depth: np.ndarray):
    """Scene depth near a pixel of a real frame: the median valid depth in a 9x9 window,
    else the frame's median, else 3 m."""
    def probe(k: int, u: float, v: float) -> float:
        h, w = depth.shape[1:]
        r0, c0 = int(round(v)), int(round(u))
        win = depth[k, max(0, r0 - 4): r0 + 5, max(0, c0 - 4): c0 + 5]
        for values in (win[win > 0], depth[k][depth[k] > 0]):
            if values.size:
                return float(np.median(values))
        return 3.0
    return probe


def composite(background_rgb: np.ndarray, background_depth: np.ndarray, c2w: np.ndarray,
              intrinsics: np.ndarray, config: SceneConfig | None = None,
              timestamps: np.ndarray | None = None) -> SynthSequence:
    """Inserts moving rendered objects into a real static sequence.

    Args:
        background_rgb: ``[N, H, W, 3]`` uint8 real frames.
        background_depth: ``[N, H, W]`` float32 real depth (metres, 0 = missing).
        c2w: ``[N, 4, 4]`` real camera-to-world poses.
        intrinsics: ``[4]`` (fx, fy, cx, cy) of the real frames.
        config: object settings (``dynamic``, ``transient``, ``pushed``, ``static_objects``,
            ``coverage``, ``object_speed``, ``seed``, ``fps``, texture options, motion
            blur); image size, frames, layout and camera motion come from the real data.
            Exposure, noise and JPEG are refused: the real frames already carry their
            camera's effects, and the background must stay identical.
        timestamps: ``[N]`` seconds; default ``k / config.fps``.

    Returns:
        :class:`SynthSequence` with the real poses; ``flow`` works as for synthetic scenes.
    """
    cfg = SceneConfig() if config is None else config
    rgb = np.asarray(background_rgb)
    depth = np.asarray(background_depth, dtype=np.float32)
    c2w = np.asarray(c2w, dtype=np.float64)
    if rgb.ndim != 4 or rgb.shape[-1] != 3 or rgb.dtype != np.uint8:
        raise InputError(f"background_rgb must be [N, H, W, 3] uint8, got {rgb.shape} {rgb.dtype}")
    n, h, w = rgb.shape[:3]
    if depth.shape != (n, h, w):
        raise InputError(f"background_depth must be {(n, h, w)}, got {depth.shape}")
    if c2w.shape != (n, 4, 4):
        raise InputError(f"c2w must be {(n, 4, 4)}, got {c2w.shape}")
    photo = cfg.photometric
    if photo.exposure or photo.noise or photo.jpeg_quality:
        raise InputError("composite mode keeps the real frames as they are: set photometric "
                         "exposure, noise and jpeg_quality to 0 (motion blur is allowed)")
    cfg = SceneConfig(**{**cfg.__dict__, "height": h, "width": w, "frames": n,
                         "intrinsics": tuple(float(x) for x in intrinsics)})
    cfg.validate()
    intr = cfg.camera_intrinsics()
    times = (np.arange(n, dtype=np.float64) / cfg.fps if timestamps is None
             else np.asarray(timestamps, dtype=np.float64))
    if times.shape != (n,) or np.any(np.diff(times) <= 0):
        raise InputError(f"timestamps must be [N={n}] and increasing")
    path = recorded_path(c2w, times)
    place = Placement(c2w, times, intr, (h, w), _depth_probe(depth), None)
    tiles, tile_m = [], []
    objects = draw_objects(cfg, place, None, path, tiles, tile_m)
    if not objects:
        raise InputError("composite: no object could be placed clear of the camera path")
    scene = Scene(None, objects, TextureBank.build(tiles, tile_m), intr, h, w, cfg.texture_blur_px)
    calibrate_coverage(scene, cfg, place)
    out_rgb, out_depth, ids, dynamic = render_frames(scene, path.c2w, times, photo, cfg.fps,
                                                     cfg.seed, background=(rgb, depth))

    def occluder(j: int, pix: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        hits, _ = scene.cast(Rays.from_pixels(pix, intr), c2w[j], float(times[j]))
        zf = z.to(torch.float32)
        by_object = hits.t < zf * (1.0 - 1e-3)
        real = torch.from_numpy(fill_depth(depth[j]))
        col = pix[0].round().clamp(0, w - 1).long()
        row = pix[1].round().clamp(0, h - 1).long()
        by_real = real[row, col] < zf * (1.0 - _REAL_DEPTH_RTOL)
        return by_object | by_real

    seq = SynthSequence(out_rgb, out_depth, c2w.copy(), intr, ids, dynamic, times, scene,
                        occluder=occluder)
    seq.info = summarize(seq)
    return seq
