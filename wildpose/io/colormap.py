"""Depth as colour, with the legend that says which colour is which depth.

Depth is mapped through its inverse (near objects get the most colours) onto OpenCV's turbo
colour map; 0 (missing) is black. The preview video, ``report.html`` and ``wp-view`` use it.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["colorize_depth", "depth_range", "depth_legend"]

# Percentiles of the positive depths that span the colour map (outliers saturate).
RANGE_PERCENTILES = (2.0, 98.0)


def depth_range(depth: np.ndarray) -> tuple[float, float]:
    """``(lo, hi)``: the 2nd and 98th percentile of the positive depths (1, 2 when none)."""
    pos = np.asarray(depth)[np.asarray(depth) > 0]
    if pos.size == 0:
        return 1.0, 2.0
    lo, hi = (float(v) for v in np.percentile(pos, RANGE_PERCENTILES))
    return lo, max(hi, lo * (1 + 1e-6))


def colorize_depth(depth: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """``[H, W, 3]`` uint8 RGB turbo colour map of inverse depth between depths ``lo`` and ``hi``."""
    with np.errstate(divide="ignore"):
        inv = np.where(depth > 0, 1.0 / np.maximum(depth, 1e-9), 0.0)
    a, b = 1.0 / hi, 1.0 / lo
    t = np.clip((inv - a) / max(b - a, 1e-12), 0, 1)
    bgr = cv2.applyColorMap((t * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    bgr[depth <= 0] = 0
    return bgr[..., ::-1]


def depth_legend(lo: float, hi: float, width: int, height: int = 28, unit: str = "") -> np.ndarray:
    """``[height, width, 3]`` uint8 RGB colour bar from depth ``lo`` (left) to ``hi`` (right),
    with two to five depth labels, on black."""
    width = max(int(width), 40)
    img = np.zeros((height, width, 3), np.uint8)
    bar_h = max(height // 3, 4)
    inv = np.linspace(1.0 / lo, 1.0 / hi, width)
    img[:bar_h] = colorize_depth(1.0 / inv[None, :], lo, hi)
    font, scale = cv2.FONT_HERSHEY_SIMPLEX, max(0.3, (height - bar_h) / 40)
    labels = int(np.clip(width // 80, 2, 5))
    for k, t in enumerate(np.linspace(0, 1, labels)):
        d = 1.0 / (1.0 / lo + t * (1.0 / hi - 1.0 / lo))
        text = f"{d:.3g}{unit if k == labels - 1 else ''}"
        (tw, th), _ = cv2.getTextSize(text, font, scale, 1)
        x = int(np.clip(t * (width - 1) - tw / 2, 0, width - tw))
        cv2.putText(img, text, (x, min(height - 2, bar_h + th + 3)), font, scale, (255, 255, 255), 1,
                    cv2.LINE_AA)
    return img
