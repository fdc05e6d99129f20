"""Building a synthetic scene from its config: the layout, the camera path, and objects
placed where the camera sees them without colliding with it."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch

from wildpose.synth.config import SceneConfig
from wildpose.synth.motion import (
    CameraPath,
    CrossingMotion,
    FixedMotion,
    FollowMotion,
    IndependentMotion,
    PushedMotion,
    RandomProcess,
    StopStartMotion,
    TransientMotion,
    camera_path,
    make_pose,
    rotation,
)
from wildpose.synth.raycast import Primitive, Rays, cast
from wildpose.synth.scene import MOVING_ROLES, Scene, SceneObject, transport
from wildpose.synth.texture import TextureBank, make_tile

# Keep-out distance between the camera centre and any object surface (metres).
_CLEARANCE = 0.3

# ----------------------------------------------------------------------------- building

def _rng(seed: int, stream: int) -> np.random.Generator:
    """Independent, platform-independent random stream ``stream`` of a seed."""
    return np.random.default_rng([int(seed), stream])


def _layout(cfg: SceneConfig, rng: np.random.Generator):
    """The enclosing box and its six face textures.

    Face order ``2*axis + (normal > 0)``: +x wall, -x wall, floor (y = +h, y is down),
    ceiling / sky, +z wall, -z wall.
    """
    if cfg.layout == "room":
        half = np.array([rng.uniform(3.0, 5.0), rng.uniform(1.4, 1.7), rng.uniform(3.0, 5.0)])
        wall = [str(rng.choice(["noise", "tiles", "bricks", "blobs", "checker"])) for _ in range(4)]
        kinds = [wall[0], wall[1], str(rng.choice(["planks", "tiles", "checker"])),
                 str(rng.choice(["tiles", "noise"])), wall[2], wall[3]]
        tiles = [rng.uniform(1.0, 2.0) for _ in range(6)]
    else:
        half = np.array([rng.uniform(5.0, 7.0), 13.0, rng.uniform(25.0, 35.0)])
        kinds = ["bricks", "tiles", "noise", "sky", "bricks", "tiles"]
        tiles = [rng.uniform(2.5, 4.0), rng.uniform(2.5, 4.0), rng.uniform(1.5, 2.5), 30.0,
                 rng.uniform(3.0, 5.0), rng.uniform(3.0, 5.0)]
    shade = rng.uniform(0.75, 1.0, 6)
    prim = Primitive("room", half, slot=0, face_shade=shade)
    return prim, [make_tile(rng, k, cfg.texture_size) for k in kinds], tiles


def _object_shape(rng: np.random.Generator, kind: str, radius: float):
    """Primitive kind and size with bounding radius ``radius``; ``kind`` may be "slab"."""
    if kind == "sphere":
        return "sphere", np.array([radius])
    if kind == "cylinder":
        a = rng.uniform(0.45, 1.0)
        return "cylinder", radius * np.array([np.cos(a), np.sin(a)])
    ext = rng.uniform(0.45, 1.0, 3)
    if kind == "slab":  # thin board: a table top or a panel
        ext = np.array([rng.uniform(0.7, 1.0), rng.uniform(0.04, 0.08), rng.uniform(0.5, 0.9)])
    return "box", radius * ext / np.linalg.norm(ext)


def _half_height(kind: str, size: np.ndarray) -> float:
    return float(size[0] if kind == "sphere" else size[1])


@dataclass
class Placement:
    """What object placement needs to know of the scene and camera."""

    cam: np.ndarray  # [N, 4, 4] camera poses at the frame times
    times: np.ndarray  # [N]
    intrinsics: np.ndarray
    size: tuple[int, int]  # (H, W)
    depth_along: Callable[[int, float, float], float]  # frame, u, v -> scene depth (m)
    bounds: np.ndarray | None  # [3] half extents of the room (None = unbounded)


def _clear(motion, radius: float, place: Placement) -> bool:
    """True when the object stays clear of every camera centre (and inside the room)."""
    ts = np.linspace(place.times[0], place.times[-1], 48)
    centres = np.stack([motion.pose(t)[:3, 3] for t in ts])
    if isinstance(motion, PushedMotion):  # moves with the camera: compare at equal times
        cams = np.stack([c[:3, 3] for c in motion.camera.c2w(ts)])
        dist = np.linalg.norm(centres - cams, axis=1).min()
    elif isinstance(motion, (CrossingMotion, FollowMotion, StopStartMotion)):
        # walkers: their paths may cross the camera's, but not at the same time
        cams = np.stack([np.interp(ts, place.times, place.cam[:, a, 3]) for a in range(3)], -1)
        dist = np.linalg.norm(centres - cams, axis=1).min()
    else:
        dist = np.linalg.norm(centres[:, None] - place.cam[None, :, :3, 3], axis=-1).min()
    if dist < radius + _CLEARANCE:
        return False
    if place.bounds is not None:
        # walls and ceiling keep the whole bound; objects may rest on (touch) the floor
        b = place.bounds + 1e-9
        if np.any(np.abs(centres[:, [0, 2]]) + radius > b[[0, 2]]):
            return False
        if np.any(centres[:, 1] - radius < -b[1]) or np.any(centres[:, 1] >= b[1]):
            return False
    return True


def _anchor(rng: np.random.Generator, place: Placement, near: float, far: float):
    """A point seen near the image centre of a random frame, at ``near..far`` of the scene
    depth along that ray. Returns (point [3], distance to that camera)."""
    h, w = place.size
    k = int(rng.integers(len(place.times)))
    u, v = rng.uniform(0.25, 0.75) * (w - 1), rng.uniform(0.3, 0.7) * (h - 1)
    fx, fy, cx, cy = place.intrinsics
    depth = rng.uniform(near, far) * place.depth_along(k, u, v)
    ray = np.array([(u - cx) / fx, (v - cy) / fy, 1.0])
    return place.cam[k, :3, :3] @ (ray * depth) + place.cam[k, :3, 3], depth


def _make_object(rng: np.random.Generator, role: str, cfg: SceneConfig, place: Placement,
                 floor_y: float | None, camera: CameraPath | None, slot: int,
                 tries: int = 40) -> tuple[SceneObject, np.ndarray, float] | None:
    """Draws one object of a role, retrying until it stays clear of the camera.

    Returns (object, texture tile, tile size in metres) or None when no placement worked.
    """
    h, w = place.size
    fx = place.intrinsics[0]
    per_object = cfg.coverage / max(cfg.dynamic + cfg.crossing + cfg.following, 1)
    for attempt in range(tries):
        shrink = 0.85 ** (attempt // 10)
        kind = str(rng.choice(["box", "sphere", "cylinder", "slab"]))
        if role == "pushed":  # a table-like box on the floor ahead of the camera
            cam0 = place.cam[0]
            fwd = cam0[:3, 2] * np.array([1.0, 0.0, 1.0])
            if attempt >= tries // 2:  # no room ahead (a wall): beside the camera instead
                fwd = rotation(np.array([0.0, 1.0, 0.0]), rng.uniform(-1.2, 1.2)) @ fwd
            fwd /= max(np.linalg.norm(fwd), 1e-9)
            size = np.array([0.45, 0.38, 0.35]) * shrink
            centre = cam0[:3, 3] + fwd * (rng.uniform(0.3, 0.9) + size[2])
            if floor_y is not None:
                centre[1] = floor_y - size[1]
            else:
                centre[1] = cam0[1, 3] + 0.9
            rot = np.stack([np.cross([0.0, 1.0, 0.0], fwd), [0.0, 1.0, 0.0], fwd], axis=1)
            prim_kind = "box"
            motion = PushedMotion(make_pose(rot, centre), camera)
        elif role in ("crossing", "following"):
            motion, prim_kind, size, radius = _walker(rng, role, kind, place, camera, per_object, shrink)
        else:
            if role == "dynamic":
                point, dist = _anchor(rng, place, 0.35, 0.7)
                radius_px = np.sqrt(per_object * h * w / np.pi)
                radius = max(0.08, dist * radius_px / fx) * shrink
            else:
                point, dist = _anchor(rng, place, 0.3, 0.85)
                radius = rng.uniform(0.25, 0.55) * shrink
            prim_kind, size = _object_shape(rng, kind, radius)
            if role == "dynamic":
                rot = rotation(rng.standard_normal(3), rng.uniform(0, np.pi))
            else:  # resting objects stand upright, turned about the vertical
                rot = rotation(np.array([0.0, 1.0, 0.0]), rng.uniform(0, np.pi))
                if floor_y is not None:
                    point[1] = floor_y - _half_height(prim_kind, size)
            pose0 = make_pose(rot, point)
            if role == "static":
                motion = FixedMotion(pose0)
            elif role == "transient":
                duration = max(place.times[-1] - place.times[0], 1e-3)
                t0 = place.times[0] + rng.uniform(0.15, 0.55) * duration
                t1 = t0 + rng.uniform(0.15, 0.3) * duration
                ang = rng.uniform(0, 2 * np.pi)
                shift = rng.uniform(0.3, 0.9) * np.array([np.cos(ang), 0.0, np.sin(ang)])
                motion = TransientMotion(pose0, shift, np.array([0.0, 1.0, 0.0]),
                                         rng.uniform(-0.8, 0.8), t0, t1)
            else:
                vmax = np.exp(rng.uniform(*np.log(cfg.object_speed)))
                amp_total = rng.uniform(0.1, 0.3) * dist
                direction = np.abs(rng.standard_normal(3)) * np.array([1.0, 0.4, 1.0])
                amp = amp_total * direction / np.linalg.norm(direction)
                freq = vmax / (2 * np.pi * amp_total) * rng.uniform(0.7, 1.3, 3)
                omega = vmax / max(radius, 0.05) * rng.uniform(0.2, 0.8)
                motion = IndependentMotion(pose0, amp, freq, rng.uniform(0, 2 * np.pi, 3),
                                           rng.standard_normal(3), float(omega))
        if cfg.stop_start > 0 and role in ("dynamic", "crossing"):
            motion = StopStartMotion(motion, cfg.stop_period, cfg.stop_start,
                                     float(rng.uniform(0, cfg.stop_period)))
        tile_m = rng.uniform(0.3, 0.8)
        # Texture metres per radian around a cylinder: a whole number of tiles per turn
        # makes the wrap seamless, and it stays so when the size is rescaled later.
        arc = tile_m * max(1, round(2 * np.pi * size[0] / tile_m)) / (2 * np.pi)
        prim = Primitive(prim_kind, size, slot, light=rng.standard_normal(3), arc=arc)
        if not _clear(motion, prim.bound_radius, place):
            continue
        pattern = str(rng.choice(["noise", "checker", "tiles", "blobs", "bricks"]))
        return SceneObject(prim, motion, role), make_tile(rng, pattern, cfg.texture_size), tile_m
    return None


def _walker(rng: np.random.Generator, role: str, kind: str, place: Placement,
            camera: CameraPath | None, per_object: float, shrink: float):
    """An upright object that crosses the view or walks ahead of the camera
    (:class:`CrossingMotion`, :class:`FollowMotion`). Returns (motion, primitive kind,
    size, radius)."""
    h, w = place.size
    fx, fy, cx, cy = place.intrinsics
    n = len(place.times)
    k = int(rng.integers(n // 4, max(n // 4 + 1, 3 * n // 4))) if role == "crossing" else 0
    u, v = rng.uniform(0.4, 0.6) * (w - 1), rng.uniform(0.45, 0.65) * (h - 1)
    dist = rng.uniform(0.35, 0.7) * place.depth_along(k, u, v)
    cam = place.cam[k]
    point = cam[:3, :3] @ (np.array([(u - cx) / fx, (v - cy) / fy, 1.0]) * dist) + cam[:3, 3]
    radius = max(0.08, dist * np.sqrt(per_object * h * w / np.pi) / fx) * shrink
    prim_kind, size = _object_shape(rng, "box" if kind == "slab" else kind, radius)
    # upright in the camera's frame: the object's y axis is the camera's
    rot = cam[:3, :3] @ rotation(np.array([0.0, 1.0, 0.0]), rng.uniform(0, np.pi))
    if role == "crossing":
        duration = max(place.times[-1] - place.times[0], 1e-3)
        speed = 2.0 * dist * (w / 2) / fx * rng.uniform(0.8, 1.6) / duration
        velocity = rng.choice([-1.0, 1.0]) * speed * cam[:3, 0]
        motion = CrossingMotion(make_pose(rot, point - velocity * place.times[k]), velocity)
    else:
        if camera is None:
            raise ValueError("a following object needs the camera path")
        # the lag: at most a fifth of the distance to the camera at its mean speed
        travel = np.linalg.norm(np.diff(place.cam[:, :3, 3], axis=0), axis=1).sum()
        speed = travel / max(place.times[-1] - place.times[0], 1e-3)
        lag = min(rng.uniform(0.2, 0.6), 0.2 * dist / max(speed, 1e-6))
        motion = FollowMotion(make_pose(rot, point), camera, float(lag),
                              RandomProcess.draw(rng, 3, fmin=0.3, fmax=2.0), 0.3 * radius)
    return motion, prim_kind, size, radius


def _coarse(cfg: SceneConfig, intrinsics: np.ndarray, rows: int = 24):
    """Coarse image rays for calibration, and their intrinsics and pixel scale factor."""
    scale = rows / cfg.height
    cols = max(2, round(cfg.width * scale))
    fx, fy, cx, cy = intrinsics
    intr = np.array([fx * scale, fy * scale, (cx + 0.5) * scale - 0.5, (cy + 0.5) * scale - 0.5])
    return Rays.image(rows, cols, intr), intr, 1.0 / scale


def _mean_static_flow(layout: Primitive, path: CameraPath, times: np.ndarray,
                      rays: Rays, intr: np.ndarray, to_full: float) -> float:
    """Mean image motion (full-resolution px) of the layout between consecutive frames."""
    picks = np.unique(np.linspace(0, len(times) - 2, min(12, len(times) - 1)).round().astype(int))
    c2w = path.c2w(times)
    flows = []
    for k in picks:
        depth = cast(rays, c2w[k], intr, [layout], [np.eye(4)]).t
        h, w = rays.grid
        pix, z, base = transport(depth.view(h, w).numpy(), np.zeros((h, w), np.int16),
                                 c2w[k], c2w[k + 1], intr, np.broadcast_to(np.eye(4), (2, 4, 4)))
        flows.append((pix - base).norm(dim=0).mean().item())
    return float(np.mean(flows)) * to_full


def build_scene(cfg: SceneConfig) -> tuple[Scene, CameraPath]:
    """Builds the scene and camera path of a config (deterministic in ``cfg.seed``)."""
    cfg.validate()
    intr = cfg.camera_intrinsics()
    layout, tiles, tile_m = _layout(cfg, _rng(cfg.seed, 0))
    half = layout.size
    floor_y = half[1]
    margin = np.array([0.7, 0.0, 0.7])
    lo = -half + margin + np.array([0.0, 0.6, 0.0])
    hi = half - margin - np.array([0.0, 0.5, 0.0])
    rng_cam = _rng(cfg.seed, 1)
    eye_y = floor_y - rng_cam.uniform(1.3, 1.7)
    target_y = floor_y - rng_cam.uniform(0.5, 1.0)
    if cfg.motion in ("orbital", "spiral"):
        target = np.array([rng_cam.uniform(-0.3, 0.3) * hi[0], target_y, rng_cam.uniform(-0.3, 0.3) * hi[2]])
        room = min(hi[0] - abs(target[0]), hi[2] - abs(target[2]))
        radius = min(rng_cam.uniform(1.8, 3.0), room)
        ang = rng_cam.uniform(0, 2 * np.pi)
        eye = np.array([target[0] + radius * np.sin(ang), eye_y, target[2] + radius * np.cos(ang)])
    else:
        eye = np.array([rng_cam.uniform(0.5 * lo[0], 0.5 * hi[0]), eye_y,
                        rng_cam.uniform(0.5 * lo[2], 0.5 * hi[2])])
        ang = rng_cam.uniform(0, 2 * np.pi)
        dist = rng_cam.uniform(2.5, 4.0)
        target = eye + dist * np.array([np.sin(ang), 0.0, np.cos(ang)])
        target = np.clip(target, -half + 0.3, half - 0.3)
        target[1] = target_y
        if np.hypot(*(target - eye)[[0, 2]]) < 1.0:  # clipped into a corner: look across
            target[[0, 2]] = -0.5 * eye[[0, 2]]
    path = camera_path(cfg.motion, rng_cam, lo, hi, eye, target)
    times = np.arange(cfg.frames) / cfg.fps
    if cfg.frames > 1 and cfg.speed_px > 0:
        target_px = cfg.speed_px * cfg.width / 512.0 * (0.1 if cfg.motion == "static" else 1.0)
        rays, cintr, to_full = _coarse(cfg, intr)
        for _ in range(3):  # image motion is close to linear in speed; iterate for the folds
            measured = _mean_static_flow(layout, path, times, rays, cintr, to_full)
            path.speed *= float(np.clip(target_px / max(measured, 1e-9), 0.1, 10.0))
    elif cfg.speed_px == 0:
        path.speed = 0.0
    cam = path.c2w(times)

    def depth_along(k: int, u: float, v: float) -> float:
        ray = Rays.from_pixels(torch.tensor([[u], [v]]), intr)
        return float(cast(ray, cam[k], intr, [layout], [np.eye(4)]).t[0])

    place = Placement(cam, times, intr, (cfg.height, cfg.width), depth_along, half)
    objects = draw_objects(cfg, place, floor_y, path, tiles, tile_m)
    scene = Scene(layout, objects, TextureBank.build(tiles, tile_m), intr, cfg.height,
                  cfg.width, cfg.texture_blur_px)
    calibrate_coverage(scene, cfg, place)
    return scene, path


def draw_objects(cfg: SceneConfig, place: Placement, floor_y: float | None,
                  camera: CameraPath | None, tiles: list, tile_m: list) -> list[SceneObject]:
    """Draws all objects of a config; appends their textures to ``tiles``/``tile_m``."""
    rng = _rng(cfg.seed, 2)
    roles = (["pushed"] if cfg.pushed else []) + ["static"] * cfg.static_objects \
        + ["transient"] * cfg.transient + ["dynamic"] * cfg.dynamic \
        + ["crossing"] * cfg.crossing + ["following"] * cfg.following
    objects = []
    for role in roles:
        made = _make_object(rng, role, cfg, place, floor_y, camera, len(tiles))
        if made is None:
            continue  # no room for it; reported through the object count in info
        obj, tile, size = made
        objects.append(obj)
        tiles.append(tile)
        tile_m.append(size)
    return objects


def dynamic_coverage(scene: Scene, place: Placement, cfg: SceneConfig, samples: int = 8) -> float:
    """Mean fraction of the image covered by the independently moving objects (coarse)."""
    rays, intr, _ = _coarse(cfg, place.intrinsics, rows=32)
    dyn = torch.tensor([k + 1 for k, o in enumerate(scene.objects) if o.role in MOVING_ROLES])
    if dyn.numel() == 0:
        return 0.0
    picks = np.unique(np.linspace(0, len(place.times) - 1, samples).round().astype(int))
    fracs = [torch.isin(scene.cast(rays, place.cam[k], place.times[k], intr)[1], dyn)
             .float().mean().item() for k in picks]
    return float(np.mean(fracs))


def calibrate_coverage(scene: Scene, cfg: SceneConfig, place: Placement) -> None:
    """Rescales the independently moving objects towards ``cfg.coverage`` (in place),
    never closer to the camera than the keep-out distance."""
    dyn = [o for o in scene.objects if o.role in MOVING_ROLES]
    for _ in range(2):
        measured = dynamic_coverage(scene, place, cfg)
        if not dyn or measured <= 0:
            return
        factor = float(np.clip(np.sqrt(cfg.coverage / measured), 0.5, 2.0))
        for obj in dyn:
            base = obj.prim.size.copy()
            for f in (factor, np.sqrt(factor), 1.0):
                obj.prim.size = base * f
                if f <= 1.0 or _clear(obj.motion, obj.prim.bound_radius, place):
                    break
