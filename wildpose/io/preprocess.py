"""From input frames to the tracker's working resolution, and back.

The working image is made in two steps, each with its effect on the intrinsics:

1. a resize that keeps the aspect ratio (up to rounding) to about ``target_area`` pixels
   (area averaging when shrinking): ``fx * sx, fy * sy, (cx + 0.5) * sx - 0.5,
   (cy + 0.5) * sy - 0.5`` with ``sx = W_resized / W`` and ``sy = H_resized / H``;
2. a centre crop to a multiple of ``multiple`` pixels (8 for the tracker's 1/8-resolution
   maps, 16 for the learned encoder's patches), which subtracts the crop offsets from cx, cy.

When the calibration has distortion coefficients, step 2 also undistorts, in one
``cv2.remap`` of the resized image with maps from ``cv2.initUndistortRectifyMap`` computed
once. Distortion acts on normalised coordinates, so undistorting the resized image with the
resized K is the same mapping as undistorting the input with its K and then resizing (the
undistorted image keeps the input's K); doing it after the shrink is cheaper and antialiased.

:meth:`Preprocessor.to_input_resolution` inverts the chain for maps (masks, probabilities,
depth) that cover the working image at any resolution (the tracker's 1/8 maps, the depth
stage's), giving maps aligned with the original input frames (re-distorted when there is
distortion; the parts of the input outside the crop take the value of the nearest map pixel).
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import cv2
import numpy as np

from ..errors import InputError
from .intrinsics import Calibration, crop_intrinsics, resize_intrinsics, validate

__all__ = ["Preprocessor", "Scale", "Crop"]


class Scale(NamedTuple):
    """Resize factors from the input to the resized (uncropped) image."""

    y: float
    x: float


class Crop(NamedTuple):
    """Offsets of the working image's top-left pixel in the resized image."""

    top: int
    left: int


class Preprocessor:
    """Maps input frames [H, W, 3] uint8 to working frames [h, w, 3] uint8 (see module doc).

    Args:
        calib: the input camera; validated against ``input_size`` (raises InputError).
        input_size: (H, W) of the input frames.
        target_area: approximate pixel count of the working image before the crop
            (default 384 * 512, as DROID-SLAM / WildPose).
        multiple: working height and width are multiples of this (8; 16 for the learned
            MASt3R encoder).

    Attributes:
        intrinsics: [4] float64 working-resolution intrinsics.
        intrinsics_input: [4] float64 input-resolution intrinsics.
        working_size: (h, w). scale: :class:`Scale`. crop: :class:`Crop`.
        resized_size: (h_r, w_r) of the image before the crop.
    """

    def __init__(self, calib: Calibration, input_size: tuple[int, int],
                 target_area: int = 384 * 512, multiple: int = 8):
        if target_area <= 0 or multiple <= 0:
            raise InputError(f"target_area ({target_area}) and multiple ({multiple}) must be "
                             "positive")
        self.calib = validate(calib, input_size)
        self.input_size = self.calib.size
        H, W = self.input_size
        s = math.sqrt(target_area / (H * W))
        hr, wr = max(multiple, round(H * s)), max(multiple, round(W * s))
        h, w = hr - hr % multiple, wr - wr % multiple
        self.resized_size = (hr, wr)
        self.working_size = (h, w)
        self.scale = Scale(hr / H, wr / W)
        self.crop = Crop((hr - h) // 2, (wr - w) // 2)
        self.intrinsics_input = self.calib.intrinsics.copy()
        self.intrinsics = crop_intrinsics(
            resize_intrinsics(self.intrinsics_input, self.scale.x, self.scale.y), *self.crop)
        self._undistort_maps = None
        if self.calib.distortion is not None:
            # Working pixel -> distorted pixel of the resized image (crop included).
            resized_K = Calibration(resize_intrinsics(self.intrinsics_input, self.scale.x,
                                                      self.scale.y)).K
            self._undistort_maps = cv2.initUndistortRectifyMap(
                resized_K, self.calib.distortion, None, Calibration(self.intrinsics).K,
                (w, h), cv2.CV_32FC1)
        self._inverse_maps: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}

    def __call__(self, rgb: np.ndarray) -> np.ndarray:
        """Working image [h, w, 3] uint8 from an input image [H, W, 3] uint8."""
        rgb = np.asarray(rgb)
        if rgb.dtype != np.uint8 or rgb.shape != (*self.input_size, 3):
            raise InputError(f"expected an input image [{self.input_size[0]}, "
                             f"{self.input_size[1]}, 3] uint8, got {rgb.dtype} {list(rgb.shape)}")
        if self.resized_size != self.input_size:
            shrink = self.scale.x * self.scale.y < 1
            rgb = cv2.resize(rgb, self.resized_size[::-1],
                             interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
        return self._to_working(rgb, cv2.INTER_LINEAR)

    def depth(self, depth: np.ndarray) -> np.ndarray:
        """Working-resolution depth [h, w] float32 from input-resolution depth [H, W] (metres,
        0 = missing).

        Missing values never blend into valid ones: shrinking averages the valid depths in
        each output pixel's footprint (0 only where it holds none), enlarging and
        undistortion take the nearest value.
        """
        depth = np.asarray(depth, dtype=np.float32)
        if depth.shape != self.input_size:
            raise InputError(f"expected an input depth map {list(self.input_size)}, got "
                             f"{list(depth.shape)}")
        if self.resized_size != self.input_size:
            dsize = self.resized_size[::-1]
            if self.scale.x * self.scale.y < 1:
                valid = (depth > 0).astype(np.float32)
                total = cv2.resize(depth * valid, dsize, interpolation=cv2.INTER_AREA)
                cover = cv2.resize(valid, dsize, interpolation=cv2.INTER_AREA)
                # A footprint whose valid inputs only touch it by a sliver counts as missing.
                depth = np.where(cover > 1e-3, total / np.maximum(cover, 1e-3), 0.0)
            else:
                depth = cv2.resize(depth, dsize, interpolation=cv2.INTER_NEAREST_EXACT)
        return self._to_working(depth.astype(np.float32, copy=False), cv2.INTER_NEAREST)

    def to_input_resolution(self, array: np.ndarray) -> np.ndarray:
        """A map ``[h', w']`` covering the working image at any resolution (the working one,
        the tracker's 1/8, the depth stage's; pixel-centre convention, as
        ``resize_intrinsics``) brought to the input image [H, W], aligned with the input frames.

        bool maps are interpolated bilinearly and thresholded at 0.5 (bool out); floating maps
        bilinearly (float32 out); integer maps are labels and take the nearest value (same
        dtype out). Input pixels outside the working crop take the nearest map value.
        """
        array = np.asarray(array)
        if array.ndim != 2 or 0 in array.shape:
            raise InputError(f"expected a 2-D map covering the working image "
                             f"{self.working_size[0]}x{self.working_size[1]}, got {list(array.shape)}")
        hm, wm = array.shape
        map_u, map_v = self._inverse_map(hm, wm)
        kind = array.dtype.kind
        src = array.astype(np.float32) if kind in "bf" else array
        if kind in "ui" and src.dtype not in (np.uint8, np.uint16, np.int16, np.int32):
            src = src.astype(np.int32)
        out = cv2.remap(src, map_u, map_v,
                        cv2.INTER_NEAREST if kind in "ui" else cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_REPLICATE)
        if kind == "b":
            return out >= 0.5
        return out.astype(array.dtype if kind in "ui" else np.float32, copy=False)

    def describe(self) -> dict[str, Any]:
        """A JSON-ready description (for run.json)."""
        return {"input_size": list(self.input_size), "working_size": list(self.working_size),
                "resized_size": list(self.resized_size), "scale": list(self.scale),
                "crop": list(self.crop), "intrinsics_input": self.intrinsics_input.tolist(),
                "intrinsics": self.intrinsics.tolist(),
                "distortion": (None if self.calib.distortion is None
                               else self.calib.distortion.tolist())}

    def _to_working(self, image: np.ndarray, interpolation: int) -> np.ndarray:
        # Resized image -> working image: a crop, or the undistorting remap (crop included).
        if self._undistort_maps is not None:
            return cv2.remap(image, *self._undistort_maps, interpolation,
                             borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        top, left = self.crop
        h, w = self.working_size
        return np.ascontiguousarray(image[top:top + h, left:left + w])

    def _inverse_map(self, hm: int, wm: int) -> tuple[np.ndarray, np.ndarray]:
        # Per input pixel, its position in a map of hm x wm covering the working image.
        if (hm, wm) not in self._inverse_maps:
            H, W = self.input_size
            v, u = np.mgrid[0:H, 0:W].astype(np.float64)
            if self.calib.distortion is not None:
                # Where each (distorted) input pixel lies in the undistorted image.
                pts = cv2.undistortPoints(np.stack([u, v], -1).reshape(-1, 1, 2),
                                          self.calib.K, self.calib.distortion,
                                          P=self.calib.K).reshape(H, W, 2)
                u, v = pts[..., 0], pts[..., 1]
            sy, sx = self.scale
            top, left = self.crop
            h, w = self.working_size
            map_u = ((u + 0.5) * sx - left) * (wm / w) - 0.5
            map_v = ((v + 0.5) * sy - top) * (hm / h) - 0.5
            self._inverse_maps[(hm, wm)] = (map_u.astype(np.float32), map_v.astype(np.float32))
        return self._inverse_maps[(hm, wm)]
