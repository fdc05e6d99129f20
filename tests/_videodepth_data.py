"""Shared test data for the videodepth tests: a small hololens-000 clip with ground truth."""

from __future__ import annotations

import cv2
import numpy as np

from eval.datasets import load
from wildpose.io.intrinsics import intrinsics_for_size


def hololens_clip(root, start: int = 0, stride: int = 4, n: int = 12, size=(180, 270)):
    """Frames [n, h, w, 3], GT depth [n, h, w] (nearest), c2w [n, 4, 4], intrinsics [4]."""
    seq = load("deepvideomvs", root, "hololens-000").subset(np.arange(start, start + stride * n, stride))
    h, w = size
    frames = np.stack([cv2.resize(f, (w, h), interpolation=cv2.INTER_AREA) for f in seq.frames()])
    gt = np.stack([cv2.resize(seq.depth(i), (w, h), interpolation=cv2.INTER_NEAREST)
                   for i in range(len(seq))])
    K = intrinsics_for_size(seq.intrinsics, seq.image_size, size)
    return frames, gt, seq.gt_c2w, K
