"""The depth stage's maps at the resolution the user asks for (``wp-depth --depth-resolution``).

The optimiser works at half the working resolution. ``working`` brings its maps to the pose
stage's working image (``poses.npz`` ``image_size``, intrinsics ``intrinsics``), ``input``
onto the input frames' pixels (``input_size``, ``intrinsics_input``; the working crop is
mapped back, and undistortion inverted, through the pose stage's preprocessing as
``wp-eval depth`` does), ``half`` keeps them as they are.

Upsampling is bilinear, except across depth edges: where a source pixel's 3 x 3
neighbourhood spans more than ``edge_ratio`` in depth, or holds a missing value, the
nearest source pixel is taken, so no point is interpolated between a foreground and a
background surface (no flying pixels) and missing values do not spread.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy import ndimage

from wildpose.errors import InputError
from wildpose.io.preprocess import Preprocessor

from .options import DEPTH_RESOLUTIONS

__all__ = ["DepthResampler"]


class DepthResampler:
    """Maps of the optimiser's resolution ``src_size`` brought to ``resolution``.

    Args:
        pre: the pose stage's preprocessing (``pose_preprocessor``).
        src_size: ``(h, w)`` of the maps; src_intrinsics: ``[4]`` of them.
        resolution: one of :data:`DEPTH_RESOLUTIONS`.
        edge_ratio: neighbouring depths further apart than this factor form an edge.
    """

    def __init__(self, pre: Preprocessor, src_size: tuple[int, int], src_intrinsics, resolution: str = "half",
                 edge_ratio: float = 1.05):
        if resolution not in DEPTH_RESOLUTIONS:
            raise InputError(f"depth resolution must be one of {list(DEPTH_RESOLUTIONS)}, got {resolution!r}")
        self.pre, self.src_size, self.resolution, self.edge_ratio = pre, tuple(src_size), resolution, edge_ratio
        if resolution == "half":
            self.size, self.intrinsics = self.src_size, np.asarray(src_intrinsics, np.float64)
        elif resolution == "working":
            self.size, self.intrinsics = tuple(pre.working_size), np.asarray(pre.intrinsics, np.float64)
        else:
            self.size, self.intrinsics = tuple(pre.input_size), np.asarray(pre.intrinsics_input, np.float64)
        h, w = self.src_size
        self._index = np.arange(h * w, dtype=np.int32).reshape(h, w)

    @property
    def identity(self) -> bool:
        return self.size == self.src_size and self.resolution != "input"

    def _linear(self, a: np.ndarray) -> np.ndarray:
        if self.resolution == "input":
            return self.pre.to_input_resolution(a.astype(np.float32))
        return cv2.resize(a.astype(np.float32), self.size[::-1], interpolation=cv2.INTER_LINEAR)

    def _nearest_index(self) -> np.ndarray:
        if self.resolution == "input":
            return self.pre.to_input_resolution(self._index)
        return cv2.resize(self._index, self.size[::-1], interpolation=cv2.INTER_NEAREST_EXACT)

    def smooth(self, a: np.ndarray) -> np.ndarray:
        """A smooth map (uncertainty) ``[h, w]``, bilinearly, as float32."""
        return np.asarray(a, np.float32) if self.identity else self._linear(a)

    def depth(self, depth: np.ndarray) -> np.ndarray:
        """Depth ``[h, w]`` (0 = missing) at the target size: bilinear away from depth edges,
        the nearest source pixel at them."""
        depth = np.asarray(depth, np.float32)
        if depth.shape != self.src_size:
            raise InputError(f"expected a depth map {list(self.src_size)}, got {list(depth.shape)}")
        if self.identity:
            return depth
        lo = ndimage.minimum_filter(depth, size=3, mode="nearest")
        hi = ndimage.maximum_filter(depth, size=3, mode="nearest")
        edge = (lo <= 0) | (hi > self.edge_ratio * lo)
        near = depth.reshape(-1)[self._nearest_index()]
        return np.where(self._linear(edge) > 0, near, self._linear(depth)).astype(np.float32)
