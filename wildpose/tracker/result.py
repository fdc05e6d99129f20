"""What the tracker returns, and the motion-blur report that goes with it."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
import torch

from ..io.diskmaps import DiskMaps
from .blur import blurred_frames, frame_runs
from .config import BlurConfig
from .filler import Filled
from .keyframes import KeyframeStore

log = logging.getLogger(__name__)


@dataclass
class TrackResult:
    """Everything the tracker estimated. Frames are in input order; keyframe positions
    index into them. Maps are at 1/8 of the working resolution."""

    c2w: np.ndarray  # [N, 4, 4] camera-to-world, OpenCV axes
    frame_indices: np.ndarray  # [N]
    timestamps: np.ndarray  # [N]
    keyframe_positions: np.ndarray  # [K]
    keyframe_disps: np.ndarray  # [K, h, w]
    static_prob: DiskMaps  # [N, h, w], 1 = static; on disk, read a row at a time
    edge_ii: np.ndarray  # [E] keyframe positions (0..K-1)
    edge_jj: np.ndarray
    edge_masks: np.ndarray  # [E, h, w]
    sharpness: np.ndarray  # [N] variance of the Laplacian of each working image
    blurred_runs: list  # [first, last] input frame indices of the motion-blurred stretches
    counts: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)
    calibration: dict | None = None  # unknown intrinsics: IntrinsicsRefiner.summary()


def track_result(store: KeyframeStore, frames: list[tuple[int, float]], sharpness: list[float],
                 edges, filled: Filled, blur: BlurConfig, counts, timings: dict) -> TrackResult:
    """Assemble the result in input order; ``counts`` (a TrackStats) gets the blurred frames."""
    fidx = np.array([f for f, _ in frames])
    ts = np.array([t for _, t in frames])
    order = np.argsort(fidx, kind="stable")
    pos = {f: k for k, f in enumerate(fidx[order])}
    kf_pos = np.array([pos[f] for f in store.frame_index], dtype=np.int64)
    if edges is not None and edges[2] is not None:
        ii, jj, masks = edges
    else:
        ii = jj = torch.zeros(0, dtype=torch.long)
        masks = torch.zeros(0, store.h, store.w)
    report = blur_report(np.asarray(sharpness, dtype=np.float64)[order], fidx[order], blur)
    counts.blurred_frames = report.pop("blurred_frames")
    return TrackResult(
        c2w=filled.c2w[order], frame_indices=fidx[order], timestamps=ts[order],
        keyframe_positions=kf_pos, keyframe_disps=store.disps.numpy().copy(),
        static_prob=filled.static_prob.reordered(order), edge_ii=ii.numpy(), edge_jj=jj.numpy(),
        edge_masks=masks.numpy().astype(np.float16), counts=counts.as_dict(),
        timings=dict(timings), **report)


def blur_report(sharp: np.ndarray, frame_indices: np.ndarray, cfg: BlurConfig) -> dict:
    """Sharpness [N] and the blurred stretches, in input order, with a warning when
    they make up a noticeable part of the video."""
    flags = blurred_frames(sharp, cfg.ratio, cfg.window)
    runs = frame_runs(flags, frame_indices)
    if len(flags) and flags.mean() >= cfg.warn_fraction:
        longest = sorted(sorted(runs, key=lambda r: r[0] - r[1])[:5])
        shown = ", ".join(f"{a}-{b}" if b > a else f"{a}" for a, b in longest)
        log.warning("%d of %d frames are motion-blurred (sharpness under %.2g of the frames "
                    "around them), in %d stretches that run.json lists; the longest: frames "
                    "%s. The flow is least reliable there: expect the poses' scale to drift "
                    "across them.", int(flags.sum()), len(flags), cfg.ratio, len(runs), shown)
    return {"sharpness": sharp.astype(np.float32), "blurred_runs": runs, "blurred_frames": int(flags.sum())}
