"""Motion filter: a frame becomes a keyframe candidate once it has moved enough."""

from __future__ import annotations

import cv2
import numpy as np

from ..frontend.dis import create_dis, flow_magnitude
from ..frontend.features import MAP_FACTOR, THUMB_FACTOR, grey_u8


class MotionFilter:
    """Mean DIS flow magnitude from the last keyframe, in 1/8-res pixels (DROID-SLAM's
    criterion; moving objects can add keyframes, which costs time but never accuracy)."""

    def __init__(self, thresh: float):
        self.thresh = thresh
        self._dis = create_dis("ultrafast")
        self._last: np.ndarray | None = None
        self.last_motion = 0.0

    @staticmethod
    def _small(image: np.ndarray) -> np.ndarray:
        gray = grey_u8(image)
        f = THUMB_FACTOR
        return cv2.resize(gray, (image.shape[1] // f, image.shape[0] // f), interpolation=cv2.INTER_AREA)

    def check(self, image: np.ndarray) -> bool:
        """True when ``image`` (working-res RGB uint8) moved past the threshold from the last
        keyframe (or is the first frame)."""
        small = self._small(image)
        if self._last is None:
            return True
        flow = self._dis.calc(self._last, small, None)
        # thumbnail pixels -> 1/8-res pixels
        self.last_motion = float(flow_magnitude(flow).mean()) / (MAP_FACTOR // THUMB_FACTOR)
        return self.last_motion > self.thresh

    def set_keyframe(self, image: np.ndarray) -> None:
        self._last = self._small(image)
