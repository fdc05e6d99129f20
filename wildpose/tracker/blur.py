"""Motion blur per frame: where the weight-free frontend's poses are least reliable.

DIS fits a blurred frame's smear rather than the scene, with a confidence that does not
see it, so a video's scale drifts most across its blurred stretches. The tracker measures each
frame's sharpness as it streams past, and the output names the blurred stretches so that
a user knows which poses (and depth) to trust least.
"""

from __future__ import annotations

import cv2
import numpy as np

from ..frontend.features import grey_u8


def sharpness(image: np.ndarray) -> float:
    """Variance of the Laplacian of an RGB (or grey) uint8 image [H, W, 3] (or [H, W]).

    Blur removes the high frequencies the Laplacian responds to, so the variance falls
    with it; it also depends on the scene's texture, hence :func:`blurred_frames` compares
    each frame with its neighbours, not with a constant.
    """
    grey = image if image.ndim == 2 else grey_u8(image)
    return float(cv2.Laplacian(grey.astype(np.float32), cv2.CV_32F).var())


def blurred_frames(sharpness: np.ndarray, ratio: float = 0.5, window: int = 61) -> np.ndarray:
    """Flags [N] (bool) of the frames whose sharpness [N] is under ``ratio`` times the median
    of the ``window`` frames centred on them (fewer at the ends).

    Relative to the neighbours, so a video that is soft throughout, or a stretch of blank
    wall, is not flagged; a frame far softer than the frames around it is.
    """
    s = np.asarray(sharpness, dtype=np.float64)
    if s.ndim != 1:
        raise ValueError(f"sharpness must be one value per frame, got shape {s.shape}")
    half = max(int(window), 1) // 2
    medians = np.array([np.median(s[max(0, k - half): k + half + 1]) for k in range(len(s))])
    return s < ratio * medians


def frame_runs(flags: np.ndarray, frame_indices: np.ndarray, max_gap: int = 2) -> list[list[int]]:
    """[first, last] input frame indices of the runs of flagged frames, runs that are at
    most ``max_gap`` unflagged frames apart merged into one (a blurred turn has sharper
    moments). ``flags`` and ``frame_indices`` are [N], in input order."""
    flags, frame_indices = np.asarray(flags, dtype=bool), np.asarray(frame_indices)
    runs: list[list[int]] = []
    last = None
    for k in np.flatnonzero(flags).tolist():
        if last is not None and k - last <= max_gap + 1:
            runs[-1][1] = int(frame_indices[k])
        else:
            runs.append([int(frame_indices[k]), int(frame_indices[k])])
        last = k
    return runs
