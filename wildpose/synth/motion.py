"""Camera trajectories and object motions of synthetic scenes, as functions of time.

World frame: y points down (gravity), so an upright camera has the identity orientation
and looks along +z (OpenCV axes). All poses are ``[4, 4]`` float64; camera poses are
camera-to-world. Time ``t`` is in seconds. Every trajectory is a continuous function of
time, so motion blur can sample inside a frame's exposure.

Camera motions (``CAMERA_MOTIONS``), after Kubric's camera set plus two video regimes:
``linear`` translation at a fixed orientation; ``rotation`` about one camera axis (pan,
tilt or roll); ``rotation_multi`` about several axes at once; target-locked ``lateral``,
``vertical``, ``orbital`` and ``spiral``; ``handheld`` random walk (a smooth random
process: sums of random sinusoids with a 1/f spectrum); ``static``: the same at a tenth
of the speed (low ego-motion, like Sintel). Each path has one ``speed`` knob (metres/s,
radians/s, or metres of random-walk amplitude) that the scene calibrates to a target mean
image motion, and bounded paths fold back (bounce) to stay inside the room.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

CAMERA_MOTIONS = ("linear", "rotation", "rotation_multi", "lateral", "vertical", "orbital",
                  "spiral", "handheld", "static")
DOWN = np.array([0.0, 1.0, 0.0])


def rotation(axis: np.ndarray, angle: np.ndarray | float) -> np.ndarray:
    """Rodrigues: rotation matrices ``[..., 3, 3]`` about unit ``axis [3]`` by ``angle``."""
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    angle = np.asarray(angle, dtype=np.float64)[..., None, None]
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * (k @ k)


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Camera-to-world rotations ``[..., 3, 3]`` of upright cameras at ``eye`` looking at
    ``target`` (both ``[..., 3]``): z towards the target, x horizontal (right), y down."""
    z = np.asarray(target, dtype=np.float64) - np.asarray(eye, dtype=np.float64)
    z = z / np.linalg.norm(z, axis=-1, keepdims=True)
    x = np.cross(DOWN, z)
    x = x / np.linalg.norm(x, axis=-1, keepdims=True)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=-1)


def make_pose(rot: np.ndarray, trans: np.ndarray) -> np.ndarray:
    """``[..., 4, 4]`` poses from rotations ``[..., 3, 3]`` and translations ``[..., 3]``."""
    rot = np.asarray(rot, dtype=np.float64)
    trans = np.broadcast_to(np.asarray(trans, dtype=np.float64), rot.shape[:-2] + (3,))
    out = np.zeros(rot.shape[:-2] + (4, 4))
    out[..., :3, :3] = rot
    out[..., :3, 3] = trans
    out[..., 3, 3] = 1.0
    return out


def fold(s: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Bounces a progress ``s >= 0`` (starting at 0, ``lo <= 0 <= hi``) between lo and hi."""
    span = max(hi - lo, 1e-9)
    y = np.mod(np.asarray(s, dtype=np.float64) - lo, 2.0 * span)
    return lo + np.where(y <= span, y, 2.0 * span - y)


def _extent(p0: np.ndarray, direction: np.ndarray, lo: np.ndarray, hi: np.ndarray):
    """Interval of a with ``lo <= p0 + a * direction <= hi`` (p0 inside the box)."""
    with np.errstate(divide="ignore"):
        a1 = (lo - p0) / direction
        a2 = (hi - p0) / direction
    amin = np.where(direction != 0, np.minimum(a1, a2), -np.inf).max()
    amax = np.where(direction != 0, np.maximum(a1, a2), np.inf).min()
    return float(min(amin, 0.0)), float(max(amax, 0.0))


@dataclass
class RandomProcess:
    """Smooth zero-mean random signal: a sum of sinusoids with 1/f amplitudes.

    Attributes:
        freq: ``[K]`` Hz; amp: ``[K, D]``; phase: ``[K, D]`` radians. Unit RMS per channel.
    """

    freq: np.ndarray
    amp: np.ndarray
    phase: np.ndarray

    @classmethod
    def draw(cls, rng: np.random.Generator, dims: int, fmin: float = 0.05,
             fmax: float = 2.0, terms: int = 10) -> "RandomProcess":
        freq = np.exp(rng.uniform(np.log(fmin), np.log(fmax), terms))
        amp = rng.standard_normal((terms, dims)) / freq[:, None]
        amp = amp / np.sqrt(0.5 * (amp**2).sum(0, keepdims=True))
        return cls(freq, amp, rng.uniform(0, 2 * np.pi, (terms, dims)))

    def __call__(self, t: np.ndarray) -> np.ndarray:
        """Values ``[N, D]`` at times ``t [N]``."""
        arg = 2 * np.pi * np.asarray(t, dtype=np.float64)[:, None, None] * self.freq[:, None]
        return (self.amp * np.sin(arg + self.phase)).sum(1)


@dataclass
class CameraPath:
    """A camera trajectory ``c2w(t)``; ``shape(t, speed) -> [N, 4, 4]``."""

    kind: str
    shape: Callable[[np.ndarray, float], np.ndarray]
    speed: float = 1.0

    def c2w(self, t: np.ndarray | float) -> np.ndarray:
        """Camera-to-world poses ``[N, 4, 4]`` at times ``t`` (seconds)."""
        return self.shape(np.atleast_1d(np.asarray(t, dtype=np.float64)), self.speed)


def camera_path(kind: str, rng: np.random.Generator, lo: np.ndarray, hi: np.ndarray,
                eye: np.ndarray, target: np.ndarray) -> CameraPath:
    """Draws a camera path of one kind.

    Args:
        kind: one of :data:`CAMERA_MOTIONS`.
        rng: random generator (consumed).
        lo, hi: ``[3]`` corners of the box the camera centre must stay in.
        eye: ``[3]`` start position inside the box; target: ``[3]`` point looked at.

    Returns:
        A :class:`CameraPath` with ``speed`` 1 (to be calibrated by the caller).
    """
    if kind not in CAMERA_MOTIONS:
        raise ValueError(f"camera motion {kind!r} is not one of {CAMERA_MOTIONS}")
    r0 = look_at(eye, target)

    if kind == "linear":
        direction = rng.standard_normal(3) * np.array([1.0, 0.25, 1.0])
        direction /= np.linalg.norm(direction)
        a0, a1 = _extent(eye, direction, lo, hi)

        def shape(t, speed):
            return make_pose(np.broadcast_to(r0, t.shape + (3, 3)),
                             eye + fold(speed * t, a0, a1)[:, None] * direction)
    elif kind in ("rotation", "rotation_multi"):
        axis_id = int(rng.choice(3, p=[0.25, 0.5, 0.25]))  # tilt, pan, roll
        phases = rng.uniform(0, 2 * np.pi, 2)
        sign = rng.choice([-1.0, 1.0])

        def shape(t, speed):
            s = sign * speed * t
            if kind == "rotation":
                bound = {0: 0.6, 1: np.inf, 2: 0.8}[axis_id]  # tilt and roll bounce (rad)
                angle = s if np.isinf(bound) else sign * fold(speed * t, -bound, bound)
                rot = rotation(np.eye(3)[axis_id], angle)
            else:  # pan while tilting and rolling: the rotation axis wanders
                rot = (rotation(np.eye(3)[1], s)
                       @ rotation(np.eye(3)[0], 0.35 * np.sin(0.8 * s + phases[0]) - 0.35 * np.sin(phases[0]))
                       @ rotation(np.eye(3)[2], 0.25 * np.sin(0.6 * s + phases[1]) - 0.25 * np.sin(phases[1])))
            return make_pose(r0 @ rot, eye)
    elif kind in ("lateral", "vertical"):
        direction = r0[:, 0] if kind == "lateral" else DOWN
        a0, a1 = _extent(eye, direction, lo, hi)
        sign = rng.choice([-1.0, 1.0])
        if sign < 0:
            a0, a1 = -a1, -a0
            direction = -direction

        def shape(t, speed):
            pos = eye + fold(speed * t, a0, a1)[:, None] * direction
            return make_pose(look_at(pos, target), pos)
    elif kind in ("orbital", "spiral"):
        offset = eye - target
        radius = np.hypot(offset[0], offset[2])
        theta0 = np.arctan2(offset[0], offset[2])
        sign = rng.choice([-1.0, 1.0])
        y_lo, y_hi = lo[1] - eye[1], hi[1] - eye[1]

        def shape(t, speed):
            theta = sign * speed * t / max(radius, 1e-6)  # speed is metres/s along the arc
            if kind == "orbital":
                r, dy = np.full_like(theta, radius), np.zeros_like(theta)
            else:  # radius shrinks and height changes while circling
                phase = np.abs(theta) / 3.0
                r = radius * (0.6 + 0.4 * np.cos(phase))
                dy = fold(0.25 * np.abs(theta), y_lo, y_hi)
            pos = np.stack([target[0] + r * np.sin(theta0 + theta), eye[1] + dy,
                            target[2] + r * np.cos(theta0 + theta)], -1)
            pos = np.clip(pos, lo, hi)
            return make_pose(look_at(pos, target), pos)
    else:  # handheld / static: smooth random walk of position and orientation
        walk = RandomProcess.draw(rng, 3, fmin=0.03, fmax=1.5)
        shake = RandomProcess.draw(rng, 3, fmin=0.2, fmax=4.0)

        def shape(t, speed):
            # speed = RMS position amplitude (m); rotation amplitude follows (rad per m).
            pos = np.clip(eye + speed * (walk(t) - walk(np.zeros(1))) * np.array([1.0, 0.3, 1.0]),
                          lo, hi)
            ang = 0.15 * speed * (shake(t) - shake(np.zeros(1)))
            rot = (rotation(np.eye(3)[1], ang[:, 0]) @ rotation(np.eye(3)[0], ang[:, 1])
                   @ rotation(np.eye(3)[2], 0.5 * ang[:, 2]))
            return make_pose(r0 @ rot, pos)
    return CameraPath(kind, shape)


def smoothstep(x: np.ndarray | float) -> np.ndarray:
    """``3x^2 - 2x^3`` on [0, 1], clamped outside: zero velocity at both ends."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


@dataclass
class FixedMotion:
    """An object that never moves."""

    pose0: np.ndarray

    def pose(self, t: float) -> np.ndarray:
        return self.pose0

    def moving(self, t: float) -> bool:
        return False


@dataclass
class IndependentMotion:
    """Independent motion: position oscillates about an anchor (per-axis sinusoids),
    orientation spins about a fixed axis at constant rate; always moving.

    Attributes:
        pose0: ``[4, 4]`` pose at t = 0 (its translation is the anchor).
        amp, freq, phase: ``[3]`` per-axis amplitude (m), frequency (Hz), phase (rad).
        axis: ``[3]`` spin axis (local frame); omega: rad/s.
    """

    pose0: np.ndarray
    amp: np.ndarray
    freq: np.ndarray
    phase: np.ndarray
    axis: np.ndarray
    omega: float

    def pose(self, t: float) -> np.ndarray:
        shift = self.amp * (np.sin(2 * np.pi * self.freq * t + self.phase) - np.sin(self.phase))
        return make_pose(self.pose0[:3, :3] @ rotation(self.axis, self.omega * t),
                         self.pose0[:3, 3] + shift)

    def moving(self, t: float) -> bool:
        return True


@dataclass
class TransientMotion:
    """Static, then moved (shifted and turned) during ``[t0, t1]``, then static again:
    the moved-box case.

    Attributes:
        pose0: ``[4, 4]`` pose before the move; shift: ``[3]`` metres; axis ``[3]``,
        angle (rad): the turn; t0, t1: seconds.
    """

    pose0: np.ndarray
    shift: np.ndarray
    axis: np.ndarray
    angle: float
    t0: float
    t1: float

    def pose(self, t: float) -> np.ndarray:
        a = float(smoothstep((t - self.t0) / (self.t1 - self.t0)))
        return make_pose(self.pose0[:3, :3] @ rotation(self.axis, a * self.angle),
                         self.pose0[:3, 3] + a * self.shift)

    def moving(self, t: float) -> bool:
        return self.t0 < t < self.t1


@dataclass
class PushedMotion:
    """An object pushed along with the camera (the table-pushing case): it follows the
    camera's horizontal translation since t = 0, keeping its orientation."""

    pose0: np.ndarray
    camera: CameraPath

    def _offset(self, t: float) -> np.ndarray:
        pos = self.camera.c2w(np.array([0.0, t]))[:, :3, 3]
        d = pos[1] - pos[0]
        d[1] = 0.0
        return d

    def pose(self, t: float) -> np.ndarray:
        out = self.pose0.copy()
        out[:3, 3] += self._offset(t)
        return out

    def moving(self, t: float) -> bool:
        dt = 1e-3
        return bool(np.linalg.norm(self._offset(t + dt) - self._offset(t - dt)) > 1e-9)


@dataclass
class CrossingMotion:
    """Constant velocity, orientation kept: a walker or a car crossing the view.

    Attributes:
        pose0: ``[4, 4]`` pose at t = 0; velocity: ``[3]`` m/s (world).
    """

    pose0: np.ndarray
    velocity: np.ndarray

    def pose(self, t: float) -> np.ndarray:
        out = self.pose0.copy()
        out[:3, 3] += self.velocity * t
        return out

    def moving(self, t: float) -> bool:
        return bool(np.linalg.norm(self.velocity) > 0)


@dataclass
class FollowMotion:
    """Walks ahead of the camera, which keeps it in view: the object holds its pose in the
    camera's frame of ``lag`` seconds earlier, plus a sway of its own (a person followed by
    a handheld camera). Nearly static in the image, but not rigid with the background.

    Attributes:
        pose0: ``[4, 4]`` pose at t = 0; camera: the camera path; lag: seconds;
        sway: unit-RMS 3-D random process; sway_m: its amplitude (m, world).
    """

    pose0: np.ndarray
    camera: CameraPath
    lag: float
    sway: RandomProcess
    sway_m: float

    def pose(self, t: float) -> np.ndarray:
        cam0, cam = self.camera.c2w(np.array([0.0, t - self.lag]))
        out = cam @ np.linalg.inv(cam0) @ self.pose0
        out[:3, 3] += self.sway_m * (self.sway(np.array([t]))[0] - self.sway(np.zeros(1))[0])
        return out

    def moving(self, t: float) -> bool:
        dt = 1e-3
        return bool(np.abs(self.pose(t + dt) - self.pose(t - dt)).max() > 1e-9)


@dataclass
class StopStartMotion:
    """Another motion that pauses: in every ``period`` seconds it stands still for the
    fraction ``stopped`` of the time, then goes on from where it stopped (its own clock
    runs only while it moves).

    Attributes:
        inner: the motion (anything with ``pose(t)`` and ``moving(t)``); period: seconds;
        stopped: fraction in [0, 1); phase: seconds into the first cycle at t = 0.
    """

    inner: object
    period: float
    stopped: float
    phase: float

    def _cycle(self, t: float) -> tuple[int, float]:
        u = t + self.phase
        n = int(np.floor(u / self.period))
        return n, u - n * self.period

    def _clock(self, t: float) -> float:
        go = self.period * (1.0 - self.stopped)
        n, r = self._cycle(t)
        n0, r0 = self._cycle(0.0)
        return (n - n0) * go + min(r, go) - min(r0, go)

    def pose(self, t: float) -> np.ndarray:
        return self.inner.pose(self._clock(t))

    def moving(self, t: float) -> bool:
        return self._cycle(t)[1] < self.period * (1.0 - self.stopped) and self.inner.moving(self._clock(t))
