"""The viser page of ``wp-view``: scene, time slider, playback and the frame panels.

The scene holds the camera path (keyframes' frustums orange, others grey, the current
frame's larger with its image), the points (the fused cloud, or the current frame's
back-projected depth, or both) and the aligned ground-truth path (red). The control panel
holds the time slider, play, point size and one picture: the frame's RGB, its colour-mapped
depth with a legend, and its motion mask side by side.
"""

from __future__ import annotations

import threading
import time

import cv2
import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from wildpose.io.colormap import colorize_depth, depth_legend, depth_range

from .config import ViewerConfig
from .data import ViewData, backproject

__all__ = ["build_scene", "frame_panel", "POINT_MODES"]

POINT_MODES = ("cloud", "frame depth", "both")
_KEYFRAME = (240, 140, 20)
_FRAME = (150, 150, 150)
_CURRENT = (30, 170, 60)
_PATH = (40, 90, 200)
_GT = (210, 40, 40)


def _wxyz(c2w: np.ndarray) -> np.ndarray:
    x, y, z, w = Rotation.from_matrix(c2w[:3, :3]).as_quat()
    return np.array([w, x, y, z])


def _scene_radius(data: ViewData) -> float:
    centres = data.c2w[:, :3, 3]
    ref = data.points if len(data.points) else centres
    r = float(np.median(np.linalg.norm(ref - np.median(ref, 0), axis=1)))
    path = float(np.linalg.norm(centres.max(0) - centres.min(0)))
    return max(r, path, 1e-6)


def _point_size(points: np.ndarray, radius: float) -> float:
    """Points about as large as their spacing (the median nearest-neighbour distance of a
    sample), so a surface looks closed."""
    if len(points) < 2:
        return 0.004 * radius
    sample = points[np.random.default_rng(0).choice(len(points), min(len(points), 5000), replace=False)]
    dist, _ = cKDTree(points).query(sample, k=2)
    return float(np.clip(1.5 * np.median(dist[:, 1]), 1e-4 * radius, 0.02 * radius))


def frame_panel(data: ViewData, k: int, lo: float, hi: float) -> np.ndarray:
    """``[H, 3W, 3]`` uint8: frame ``k``'s RGB | depth (colour-mapped, legend below) | mask."""
    if data.frames is not None:
        rgb = data.frames[k]
    else:
        w = 320
        rgb = np.full((max(1, round(w * data.image_size[0] / data.image_size[1])), w, 3), 40, np.uint8)
    h, w = rgb.shape[:2]
    depth_img = np.zeros_like(rgb)
    hit = np.flatnonzero(data.depth_positions == k)
    if data.depth is not None and len(data.depth_positions):
        j = hit[0] if len(hit) else int(np.abs(data.depth_positions - k).argmin())
        d = cv2.resize(data.depth[j], (w, h), interpolation=cv2.INTER_NEAREST)
        depth_img = colorize_depth(d, lo, hi)
    mask_img = np.zeros_like(rgb)
    png = cv2.imread(str(data.masks[int(data.frame_indices[k])]), cv2.IMREAD_GRAYSCALE)
    if png is not None:
        moving = cv2.resize(png, (w, h), interpolation=cv2.INTER_NEAREST) > 127
        mask_img = (rgb * 0.35).astype(np.uint8)
        mask_img[moving] = (255, 60, 200)
    legend = np.zeros((max(24, h // 7), 3 * w, 3), np.uint8)
    if data.depth is not None:
        legend[:, w:2 * w] = depth_legend(lo, hi, w, height=len(legend))
    return np.concatenate([np.concatenate([rgb, depth_img, mask_img], 1), legend], 0)


def build_scene(server, data: ViewData, config: ViewerConfig | None = None) -> dict:
    """Fill a ``viser.ViserServer`` with the run; returns the GUI handles by name (the
    tests drive them) and starts the playback thread."""
    cfg = config or ViewerConfig()
    n = len(data.c2w)
    radius = _scene_radius(data)
    centres = data.c2w[:, :3, 3]
    server.scene.set_up_direction(tuple(-np.median(data.c2w[:, :3, 1], 0)))  # OpenCV y points down
    h, w = data.image_size
    fov = 2 * np.arctan(h / (2 * data.intrinsics[1]))
    size = 0.06 * radius
    if n > 1:
        seg = np.stack([centres[:-1], centres[1:]], 1)
        server.scene.add_line_segments("/path", seg, _PATH, thickness=3, thickness_units="screen")
    if data.gt_c2w is not None and len(data.gt_c2w) > 1:
        g = data.gt_c2w[:, :3, 3]
        server.scene.add_line_segments("/ground_truth", np.stack([g[:-1], g[1:]], 1), _GT, thickness=2,
                                       thickness_units="screen")
    kf = np.flatnonzero(data.keyframe)
    others = np.setdiff1d(np.arange(n), kf)
    shown = list(kf[np.linspace(0, len(kf) - 1, min(len(kf), cfg.frustums)).round().astype(int)]) if len(kf) else []
    room = cfg.frustums - len(shown)
    if room > 0 and len(others):
        shown += list(others[np.linspace(0, len(others) - 1, min(room, len(others))).round().astype(int)])
    for i in shown:
        key = data.keyframe[i]
        server.scene.add_camera_frustum(f"/cameras/{'keyframe' if key else 'frame'}_{i:06d}", fov, w / h,
                                        scale=size * (0.8 if key else 0.5), color=_KEYFRAME if key else _FRAME,
                                        thickness=2 if key else 1, thickness_units="screen",
                                        wxyz=_wxyz(data.c2w[i]), position=centres[i])
    current = server.scene.add_camera_frustum("/current", fov, w / h, scale=size * 1.6, color=_CURRENT,
                                              thickness=3, thickness_units="screen",
                                              image=None if data.frames is None else data.frames[0],
                                              format="jpeg", wxyz=_wxyz(data.c2w[0]), position=centres[0])
    point_size = _point_size(data.points, radius)
    cloud = server.scene.add_point_cloud("/points", data.points, data.colors, point_size=point_size,
                                         point_shape="square", point_shading="flat")
    frame_cloud = server.scene.add_point_cloud("/frame_depth", np.zeros((1, 3), np.float32),
                                               np.zeros((1, 3), np.uint8), point_size=point_size,
                                               point_shape="square", point_shading="flat", visible=False)
    if data.depth is not None:
        every = max(1, len(data.depth) // 16)  # a sample of frames sets the colour range
        lo, hi = depth_range(np.asarray(data.depth[::every, ::4, ::4]))
    else:
        lo, hi = 1.0, 2.0

    gui = server.gui
    gui.add_markdown(f"**{n} frames**, {len(kf)} keyframes; points: {data.points_kind} "
                     f"({len(data.points)} shown)" + ("" if data.gt_c2w is None else
                                                      f"; ground truth in red (Sim(3) scale {data.gt_scale:.4g})"))
    slider = gui.add_slider("frame", min=0, max=max(n - 1, 1), step=1, initial_value=0, disabled=n < 2)
    play = gui.add_checkbox("play", False)
    fps = gui.add_number("frames/s", round(data.fps, 2), min=0.5, max=120.0, step=0.5)
    mode = gui.add_dropdown("points", POINT_MODES, initial_value="cloud" if data.depth is None or
                            len(data.points) else "frame depth", disabled=data.depth is None,
                            hint="the cloud, the current frame's back-projected depth, or both")
    psize = gui.add_slider("point size", min=0.1, max=5.0, step=0.1, initial_value=1.0)
    panel = gui.add_image(frame_panel(data, 0, lo, hi), label="RGB | depth | motion mask", format="jpeg")

    def show_frame(k: int) -> None:
        k = int(np.clip(k, 0, n - 1))
        with server.atomic():
            current.position, current.wxyz = centres[k], _wxyz(data.c2w[k])
            if data.frames is not None:
                current.image = data.frames[k]
            panel.image = frame_panel(data, k, lo, hi)
            if mode.value != "cloud":
                _update_frame_cloud(k)

    def _update_frame_cloud(k: int) -> None:
        if data.depth is None or not len(data.depth_positions):
            return
        j = int(np.abs(data.depth_positions - k).argmin())
        d = data.depth[j]
        step = max(1, int(np.ceil(np.sqrt(d.size / cfg.frame_points))))
        xyz, uv = backproject(d, data.c2w[data.depth_positions[j]], data.depth_intrinsics, step)
        if data.frames is not None:
            img = data.frames[data.depth_positions[j]]
            fu = np.clip(((uv[:, 0] + 0.5) * img.shape[1] / d.shape[1]).astype(int), 0, img.shape[1] - 1)
            fv = np.clip(((uv[:, 1] + 0.5) * img.shape[0] / d.shape[0]).astype(int), 0, img.shape[0] - 1)
            col = img[fv, fu]
        else:
            col = colorize_depth(d[uv[:, 1], uv[:, 0]][None], lo, hi)[0]
        if len(xyz):
            frame_cloud.points, frame_cloud.colors = xyz, col

    @slider.on_update
    def _(_event) -> None:
        show_frame(slider.value)

    @mode.on_update
    def _(_event) -> None:
        cloud.visible = mode.value != "frame depth"
        frame_cloud.visible = mode.value != "cloud"
        if frame_cloud.visible:
            _update_frame_cloud(int(slider.value))

    @psize.on_update
    def _(_event) -> None:
        cloud.point_size = frame_cloud.point_size = point_size * psize.value

    def playback() -> None:
        while True:
            if play.value and n > 1:
                slider.value = (int(slider.value) + 1) % n
            time.sleep(1.0 / max(float(fps.value), 0.5))

    threading.Thread(target=playback, name="wp-view playback", daemon=True).start()
    if mode.value != "cloud":
        cloud.visible, frame_cloud.visible = mode.value == "both", True
        _update_frame_cloud(0)
    return {"slider": slider, "play": play, "mode": mode, "panel": panel, "current": current, "cloud": cloud,
            "radius": radius}
