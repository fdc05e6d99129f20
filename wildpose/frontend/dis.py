"""OpenCV's DIS optical flow: the one preset table and factory, and the flow call that
works the same on OpenCV 4 and 5."""

from __future__ import annotations

import cv2
import numpy as np

from ..errors import InputError

__all__ = ["DIS_PRESETS", "check_preset", "create_dis", "dis_flow", "flow_magnitude"]

DIS_PRESETS = {"ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
               "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
               "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM}


def check_preset(preset: str) -> None:
    """Raise InputError (a ValueError) naming the choices when ``preset`` is unknown."""
    if preset not in DIS_PRESETS:
        raise InputError(f"unknown DIS preset {preset!r}; use one of {sorted(DIS_PRESETS)}")


def create_dis(preset: str):
    """A new DIS instance with the named preset (ultrafast, fast or medium). Instances keep
    per-call state, so each thread needs its own."""
    check_preset(preset)
    return cv2.DISOpticalFlow_create(DIS_PRESETS[preset])


def dis_flow(dis, src: np.ndarray, dst: np.ndarray, init: np.ndarray | None) -> np.ndarray:
    """Flow [H, W, 2] float32 from grey image ``src`` to ``dst`` (uint8 [H, W])."""
    # OpenCV 4 needs the initial flow switched on; OpenCV 5 uses any flow passed in.
    if hasattr(dis, "setUseInitialFlow"):
        dis.setUseInitialFlow(init is not None)
    if init is None:
        return dis.calc(src, dst, None)
    return dis.calc(src, dst, np.ascontiguousarray(init, dtype=np.float32))


def flow_magnitude(flow: np.ndarray) -> np.ndarray:
    """|flow| [H, W] of a flow [H, W, 2]; the same values as ``np.linalg.norm(flow, axis=-1)``
    at a tenth of its cost."""
    u, v = flow[..., 0], flow[..., 1]
    return np.sqrt(u * u + v * v)
