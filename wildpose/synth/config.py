"""Configuration of synthetic dynamic scenes (all defaults documented here)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from wildpose.errors import InputError
from wildpose.synth.motion import CAMERA_MOTIONS

LAYOUTS = ("room", "street")


@dataclass
class PhotometricConfig:
    """Camera effects applied after rendering (all off by default).

    Attributes:
        exposure: amplitude of exposure/gain changes across frames, in stops (log2 of the
            gain): a slow drift plus one auto-exposure jump. 0 = constant exposure.
        noise: sensor noise standard deviation in 8-bit levels at mid grey (signal-dependent,
            shot-noise-like). 0 = off.
        motion_blur: fraction of the frame interval the shutter is open; the frame is the
            mean of ``blur_samples`` renders over that interval. 0 = off.
        blur_samples: sub-frame renders per blurred frame.
        jpeg_quality: JPEG compression quality 1..100 applied to each frame; 0 = off.
    """

    exposure: float = 0.0
    noise: float = 0.0
    motion_blur: float = 0.0
    blur_samples: int = 5
    jpeg_quality: int = 0

    def validate(self) -> None:
        if self.exposure < 0 or self.noise < 0:
            raise InputError(f"photometric exposure ({self.exposure}) and noise "
                             f"({self.noise}) must be >= 0")
        if not 0.0 <= self.motion_blur <= 1.0:
            raise InputError(f"motion_blur must be in [0, 1], got {self.motion_blur}")
        if self.blur_samples < 1:
            raise InputError(f"blur_samples must be >= 1, got {self.blur_samples}")
        if not 0 <= self.jpeg_quality <= 100:
            raise InputError(f"jpeg_quality must be in 0..100, got {self.jpeg_quality}")


@dataclass
class SceneConfig:
    """A synthetic sequence: scene layout, camera motion, objects, camera effects.

    Attributes:
        height, width: image size in pixels (default 384 x 512).
        intrinsics: (fx, fy, cx, cy); None = fx = fy = 0.8 * width, principal point at the
            image centre.
        frames: number of frames N.
        fps: frame rate; timestamps are ``k / fps`` seconds.
        seed: everything random derives from it (separate streams for layout, camera,
            objects and photometry, so changing e.g. the object count keeps the room and
            the camera path).
        layout: "room" (closed room, about 6-10 m x 3 m x 6-10 m) or "street" (a street
            canyon about 12 m wide and 60 m long with facades and a sky ceiling at 26 m).
        motion: camera motion, one of :data:`wildpose.synth.motion.CAMERA_MOTIONS`.
        speed_px: mean image motion of the static scene between consecutive frames, in
            pixels at 512 px image width (scaled to ``width``); "static" uses a tenth.
        dynamic: number of independently moving objects (always moving).
        transient: number of objects that move only during part of the sequence.
        pushed: add one object pushed along with the camera (moves as the camera
            translates, so it looks nearly static in the image).
        static_objects: number of objects that never move.
        crossing: number of objects that cross the view at constant velocity (upright,
            like walkers or cars), each passing the image centre at a random time of the
            middle half of the sequence, at a speed that takes it across the view in about
            the sequence's length.
        following: number of objects that walk ahead of the camera, which keeps them in
            view (a person followed by a handheld camera): they hold their place in the
            camera's frame of a fraction of a second earlier, and sway.
        stop_start: fraction of the time the dynamic and crossing objects stand still,
            in stop-and-start cycles of ``stop_period`` seconds (0 = never stop).
        stop_period: seconds of one stop-and-start cycle.
        coverage: target mean fraction of the image covered by the independently moving
            (dynamic, crossing and following) objects (sizes are calibrated; about 0.02 .. 0.5 is reachable).
        object_speed: (min, max) peak speed of independently moving objects in m/s
            (drawn log-uniformly per object: slow to fast).
        texture_size: texels per texture tile side.
        texture_blur_px: image-space Gaussian sigma (pixels) of the texture filtering that
            prevents aliasing; lower is sharper but breaks brightness constancy under warping.
        photometric: camera effects, see :class:`PhotometricConfig`.
    """

    height: int = 384
    width: int = 512
    intrinsics: tuple[float, float, float, float] | None = None
    frames: int = 60
    fps: float = 30.0
    seed: int = 0
    layout: str = "room"
    motion: str = "handheld"
    speed_px: float = 3.0
    dynamic: int = 2
    transient: int = 0
    pushed: bool = False
    static_objects: int = 4
    crossing: int = 0
    following: int = 0
    stop_start: float = 0.0
    stop_period: float = 1.0
    coverage: float = 0.15
    object_speed: tuple[float, float] = (0.2, 1.2)
    texture_size: int = 256
    texture_blur_px: float = 0.8
    photometric: PhotometricConfig = field(default_factory=PhotometricConfig)

    def validate(self) -> None:
        """Raises :class:`InputError` naming the first bad field."""
        if self.height < 8 or self.width < 8:
            raise InputError(f"image size must be at least 8x8, got {self.height}x{self.width}")
        if self.frames < 1:
            raise InputError(f"frames must be >= 1, got {self.frames}")
        if self.fps <= 0:
            raise InputError(f"fps must be > 0, got {self.fps}")
        if self.layout not in LAYOUTS:
            raise InputError(f"layout {self.layout!r} is not one of {LAYOUTS}")
        if self.motion not in CAMERA_MOTIONS:
            raise InputError(f"motion {self.motion!r} is not one of {CAMERA_MOTIONS}")
        if self.speed_px < 0:
            raise InputError(f"speed_px must be >= 0, got {self.speed_px}")
        for name in ("dynamic", "transient", "static_objects", "crossing", "following"):
            if getattr(self, name) < 0:
                raise InputError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not 0.0 <= self.stop_start < 1.0:
            raise InputError(f"stop_start must be in [0, 1), got {self.stop_start}")
        if self.stop_period <= 0:
            raise InputError(f"stop_period must be > 0, got {self.stop_period}")
        if not 0.0 < self.coverage <= 0.8:
            raise InputError(f"coverage must be in (0, 0.8], got {self.coverage}")
        lo, hi = self.object_speed
        if not 0 < lo <= hi:
            raise InputError(f"object_speed must be (min, max) with 0 < min <= max, got "
                             f"{self.object_speed}")
        if self.texture_size < 16 or self.texture_size & (self.texture_size - 1):
            raise InputError(f"texture_size must be a power of two >= 16, got {self.texture_size}")
        if self.texture_blur_px <= 0:
            raise InputError(f"texture_blur_px must be > 0, got {self.texture_blur_px}")
        if self.intrinsics is not None and len(self.intrinsics) != 4:
            raise InputError(f"intrinsics must be (fx, fy, cx, cy), got {self.intrinsics}")
        self.photometric.validate()

    def camera_intrinsics(self) -> np.ndarray:
        """``[4]`` float64 (fx, fy, cx, cy) of the rendered images."""
        if self.intrinsics is not None:
            return np.asarray(self.intrinsics, dtype=np.float64)
        f = 0.8 * self.width
        return np.array([f, f, (self.width - 1) / 2.0, (self.height - 1) / 2.0])
