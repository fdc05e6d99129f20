"""Synthetic sequences: generation, camera effects, and per-pair ground truth on demand."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import cv2
import numpy as np
import torch

from wildpose.errors import InputError
from wildpose.synth.build import build_scene
from wildpose.synth.config import PhotometricConfig, SceneConfig
from wildpose.synth.motion import RandomProcess, smoothstep
from wildpose.synth.raycast import Rays
from wildpose.synth.scene import MOVING_ROLES, ROLES, Scene, pair_flow


@dataclass
class SynthSequence:
    """A rendered sequence with exact ground truth.

    Attributes:
        rgb: ``[N, H, W, 3]`` uint8 RGB frames (after camera effects).
        depth: ``[N, H, W]`` float32 metric depth (0 = missing: only where nothing was hit,
            or missing in the real depth of a composite).
        c2w: ``[N, 4, 4]`` float64 camera-to-world poses (OpenCV camera axes).
        intrinsics: ``[4]`` float64 (fx, fy, cx, cy).
        object_ids: ``[N, H, W]`` int16, 0 = background, k = object k (see
            ``scene.objects[k - 1]``), -1 = nothing (composite only).
        dynamic_mask: ``[N, H, W]`` bool, True where the pixel shows an object that is moving
            at that frame's time.
        timestamps: ``[N]`` float64 seconds.
        scene: the scene, for :meth:`flow` and inspection.
        info: summary numbers (object counts, measured coverage, mean flow, ...).
    """

    rgb: np.ndarray
    depth: np.ndarray
    c2w: np.ndarray
    intrinsics: np.ndarray
    object_ids: np.ndarray
    dynamic_mask: np.ndarray
    timestamps: np.ndarray
    scene: Scene
    info: dict = field(default_factory=dict)
    # Occlusion test in frame j: (j, pix [M, 2], z [M]) -> hidden [M]; default: exact scene.
    occluder: Callable[[int, torch.Tensor, torch.Tensor], torch.Tensor] | None = None

    def __len__(self) -> int:
        return self.rgb.shape[0]

    def flow(self, i: int, j: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Ground truth of the frame pair (i, j).

        Returns:
            flow ``[H, W, 2]`` float32 from i to j including object motion
            (p_j = p_i + flow); occluded ``[H, W]`` bool: the point of pixel i is hidden or
            outside the image in frame j (or has no depth); moved ``[H, W]`` bool: the
            per-edge motion mask, True where the 3-D point of pixel i moved between the
            times of i and j.
        """
        n = len(self)
        if not (0 <= i < n and 0 <= j < n):
            raise InputError(f"frame pair ({i}, {j}) is outside 0..{n - 1}")
        t_i, t_j = float(self.timestamps[i]), float(self.timestamps[j])
        motion, moved = self.scene.motion_between(t_i, t_j)
        if self.occluder is None:
            def occ(pix, z):
                return self.scene.occluded(self.c2w[j], t_j, pix, z)
        else:
            def occ(pix, z):
                return self.occluder(j, pix, z)
        return pair_flow(self.depth[i], self.object_ids[i], self.c2w[i], self.c2w[j],
                         self.intrinsics, motion, moved, occ)


def exposure_gains(cfg: PhotometricConfig, times: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """``[N]`` per-frame gains: a slow drift plus one auto-exposure jump of ``cfg.exposure``
    stops (about a fifth of a second long, at a random time)."""
    if cfg.exposure == 0 or len(times) == 0:
        return np.ones(len(times))
    drift = RandomProcess.draw(rng, 1, fmin=0.05, fmax=0.5)(times)[:, 0]
    span = max(times[-1] - times[0], 1e-3)
    t_jump = times[0] + rng.uniform(0.3, 0.7) * span
    jump = rng.choice([-1.0, 1.0]) * smoothstep((times - t_jump) / 0.2)
    stops = cfg.exposure * (0.4 * np.clip(drift, -2.0, 2.0) + jump)
    return 2.0 ** stops


def finish_frame(rgb: np.ndarray, gain: float, cfg: PhotometricConfig,
                 rng: np.random.Generator) -> np.ndarray:
    """Camera effects on one rendered frame ``[H, W, 3]`` float in [0, 1] -> uint8."""
    x = rgb * gain if gain != 1.0 else rgb
    if cfg.noise > 0:
        # signal-dependent (shot-like) noise, ``cfg.noise`` levels at mid grey
        sigma = cfg.noise / 255.0 * np.sqrt((0.25 + np.clip(x, 0, 1)) / 0.75)
        x = x + sigma * rng.standard_normal(x.shape, dtype=np.float32)
    out = np.clip(np.rint(x * 255.0), 0, 255).astype(np.uint8)
    if cfg.jpeg_quality > 0:
        ok, buf = cv2.imencode(".jpg", out[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, cfg.jpeg_quality])
        if not ok:
            raise RuntimeError("OpenCV could not JPEG-encode a frame")
        out = cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1].copy()
    return out


def render_frames(scene: Scene, cam: Callable[[np.ndarray], np.ndarray], times: np.ndarray,
                  cfg: PhotometricConfig, fps: float, seed: int,
                  background: tuple[np.ndarray, np.ndarray] | None = None):
    """Renders all frames with camera effects.

    Args:
        scene: the scene; cam: times ``[M]`` -> ``[M, 4, 4]`` camera poses.
        times: ``[N]`` frame times; cfg: camera effects; fps: frame rate (blur interval).
        seed: seed of the photometric random stream.
        background: composite mode: real ``(rgb [N, H, W, 3] uint8, depth [N, H, W])``;
            rendered objects cover it where they are nearer than the real depth (missing
            real depth counts as far).

    Returns:
        rgb ``[N, H, W, 3]`` uint8, depth ``[N, H, W]`` float32, ids ``[N, H, W]`` int16,
        dynamic ``[N, H, W]`` bool.
    """
    n, h, w = len(times), scene.height, scene.width
    rng = np.random.default_rng([int(seed), 3])
    gains = exposure_gains(cfg, times, rng)
    rays = Rays.image(h, w, scene.intrinsics)
    rgb = np.empty((n, h, w, 3), np.uint8)
    depth = np.empty((n, h, w), np.float32)
    ids = np.empty((n, h, w), np.int16)
    dynamic = np.empty((n, h, w), bool)
    c2w = cam(times)
    for k, t in enumerate(times):
        img, depth[k], ids[k] = scene.render(c2w[k], float(t), rays)
        if cfg.motion_blur > 0 and cfg.blur_samples > 1:
            offsets = (np.linspace(0.0, 1.0, cfg.blur_samples) - 0.5) * cfg.motion_blur / fps
            sub = cam(t + offsets)
            acc = np.zeros_like(img)
            for dt, pose in zip(offsets, sub):
                acc += img if dt == 0 else scene.render(pose, float(t + dt), rays)[0]
            img = acc / len(offsets)
        if background is not None:
            img, depth[k], ids[k] = _over(img, depth[k], ids[k], background[0][k], background[1][k])
        dynamic[k] = np.isin(ids[k], scene.moving_ids(float(t)))
        if background is None:
            rgb[k] = finish_frame(img, gains[k], cfg, rng)
        else:  # the real frame is already 8-bit: only the rendered pixels are touched
            rgb[k] = img
    return rgb, depth, ids, dynamic


def _over(img, depth, ids, bg_rgb, bg_depth):
    """Composites rendered objects over a real frame by depth (see :func:`fill_depth`)."""
    near = (ids >= 0) & (depth < fill_depth(bg_depth))
    out = bg_rgb.copy()
    out[near] = np.clip(np.rint(img[near] * 255.0), 0, 255).astype(np.uint8)
    return (out, np.where(near, depth, bg_depth).astype(np.float32),
            np.where(near, ids, 0).astype(np.int16))


def fill_depth(depth: np.ndarray) -> np.ndarray:
    """Real depth for occlusion tests: small holes (sensor grid pattern) take the largest
    valid depth of their 5x5 neighbourhood; larger holes count as infinitely far."""
    filled = np.where(depth > 0, depth, cv2.dilate(depth, np.ones((5, 5), np.uint8)))
    return np.where(filled > 0, filled, np.inf).astype(np.float32)


def generate(config: SceneConfig | None = None) -> SynthSequence:
    """Generates a synthetic sequence (no disk access).

    Args:
        config: what to generate; defaults to ``SceneConfig()``.

    Returns:
        :class:`SynthSequence`; call ``seq.flow(i, j)`` for pair ground truth.
    """
    cfg = SceneConfig() if config is None else config
    scene, path = build_scene(cfg)
    times = np.arange(cfg.frames, dtype=np.float64) / cfg.fps
    rgb, depth, ids, dynamic = render_frames(scene, path.c2w, times, cfg.photometric,
                                             cfg.fps, cfg.seed)
    c2w = path.c2w(times)
    seq = SynthSequence(rgb, depth, c2w, scene.intrinsics.copy(), ids, dynamic, times, scene)
    seq.info = summarize(seq)
    return seq


def summarize(seq: SynthSequence) -> dict:
    """Summary numbers of a sequence: object counts per role, dynamic pixel fraction, and
    the mean ground-truth flow between consecutive frames (pixels)."""
    roles = [o.role for o in seq.scene.objects]
    info = {role: roles.count(role) for role in ROLES}
    dyn_ids = [k + 1 for k, o in enumerate(seq.scene.objects) if o.role in MOVING_ROLES]
    info["dynamic_object_fraction"] = float(np.isin(seq.object_ids, dyn_ids).mean())
    info["moving_pixel_fraction"] = float(seq.dynamic_mask.mean())
    picks = np.unique(np.linspace(0, len(seq) - 2, min(3, len(seq) - 1)).round().astype(int)) \
        if len(seq) > 1 else []
    flows = []
    for k in picks:
        flow, occ, moved = seq.flow(int(k), int(k) + 1)
        keep = ~occ & ~moved
        if keep.any():
            flows.append(float(np.linalg.norm(flow[keep], axis=-1).mean()))
    info["mean_static_flow_px"] = float(np.mean(flows)) if flows else 0.0
    return info
