"""Multi-view stereo as the depth stage's start and prior (``wp-depth --init mvs``).

:func:`mvs_start` takes what the depth stage has read from a pose folder (poses of all
tracked frames, the frames that get depth, their BA disparity, the static probability,
the blurred stretches that ``run.json`` names), picks source views among *all* tracked
frames, reads those frames too, and runs :func:`videodepth.mvs_video.video_mvs` at the
consistency optimiser's resolution. Its outputs are the optimiser's start (filled
disparity), the per-pixel weight of the optimiser's prior (from the confidence), the
refined static probability (the optimiser's weights and the masks ``wp-depth`` writes),
and the weights of fusion.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from wildpose.io.atomic import atomic_path
from wildpose.io.intrinsics import intrinsics_for_size
from wildpose.io.outputs import save_png

from .cvd import half_resolution
from .mvs import select_sources
from .mvs_video import MVSVideoConfig, MVSVideoResult, video_mvs

__all__ = ["MVSStageConfig", "MVSStart", "mvs_start", "blurred_positions", "fusion_uncertainty",
           "write_refined_masks", "write_mvs_npz"]


@dataclass
class MVSStageConfig:
    """Settings of the stereo start.

    Attributes:
        stereo: :class:`~videodepth.mvs_video.MVSVideoConfig`.
        prior_floor: weight of the optimiser's prior on pixels without confidence (the
            fill); a confident pixel's weight is 1, linear in between.
        fill_trust: the fusion weight of an unconfident (filled) pixel, relative to a
            confident one; fusion keeps a pixel when ``(1 - cvd uncertainty) * max(conf,
            fill_trust)`` exceeds ``1 - FusionConfig.max_uncertainty``.
    """

    stereo: MVSVideoConfig = field(default_factory=MVSVideoConfig)
    prior_floor: float = 0.2
    fill_trust: float = 0.3


@dataclass
class MVSStart:
    """What the stereo gives the depth stage (numpy, ``[M, h, w]`` at the optimiser's
    resolution ``h x w``).

    Attributes:
        result: :class:`~videodepth.mvs_video.MVSVideoResult` (start, confidence, refined
            static probability, statistics).
        prior_weight: per-pixel weight of the optimiser's prior.
        intrinsics: ``[4]`` of the ``h x w`` maps.
    """

    result: MVSVideoResult
    prior_weight: np.ndarray
    intrinsics: np.ndarray


def blurred_positions(run_info: dict, frame_indices: np.ndarray) -> np.ndarray:
    """``[N]`` bool: the tracked frames inside the blurred stretches ``run.json`` names
    (``blurred_frames``: [first, last] input frame indices)."""
    idx = np.asarray(frame_indices)
    flags = np.zeros(len(idx), bool)
    for first, last in run_info.get("blurred_frames") or []:
        flags |= (idx >= int(first)) & (idx <= int(last))
    return flags


def mvs_start(pose, read: Callable[[np.ndarray], np.ndarray], to_depth_frames: Callable,
              sel: np.ndarray, rgb_sel: np.ndarray, ba_init: np.ndarray, cfg: MVSStageConfig,
              progress: Callable[[int], None] | None = None) -> MVSStart:
    """Multi-view stereo of the depth frames of a pose folder.

    Args:
        pose: the pose folder (:func:`wildpose.io.outputs.read_pose_outputs`).
        read: positions ``[F]`` -> working-resolution frames ``[F, H, W, 3]`` uint8.
        to_depth_frames: working frames -> (depth-stage frames, their intrinsics), as
            :func:`videodepth.pipeline.depth_stage_frames` with the pose stage's
            preprocessing bound.
        sel: ``[M]`` positions of the depth frames; rgb_sel: their working frames.
        ba_init: ``[M, h8, w8]`` their BA disparity (1/8 working resolution).
        cfg: :class:`MVSStageConfig`; progress: called with 1 per finished frame.
    Returns:
        :class:`MVSStart` at half the depth-stage resolution (the optimiser's).
    """
    sc = cfg.stereo
    K8 = intrinsics_for_size(pose.intrinsics, pose.image_size, ba_init.shape[1:])
    blurred = blurred_positions(pose.run_info, pose.frame_indices)
    sources = select_sources(pose.c2w, sel, ba_init, K8, blurred, sc.sweep)
    extra = np.setdiff1d(np.concatenate([np.zeros(0, np.int64), *sources]), sel)
    positions = np.concatenate([sel, extra]).astype(np.int64)
    working = np.concatenate([rgb_sel, read(extra)]) if len(extra) else rgb_sel
    frames, K_d = to_depth_frames(working)
    H, W = frames.shape[1:3]
    h, w = half_resolution(H, W)
    small = np.stack([cv2.resize(f, (w, h), interpolation=cv2.INTER_AREA) for f in frames])
    K = intrinsics_for_size(K_d, (H, W), (h, w))
    res = video_mvs(small, positions, pose.c2w, sel, sources, K, ba_init,
                    pose.static_prob[positions], sc, progress)
    weight = cfg.prior_floor + (1 - cfg.prior_floor) * res.confidence
    return MVSStart(result=res, prior_weight=weight.astype(np.float32), intrinsics=K)


def fusion_uncertainty(cvd_uncertainty: np.ndarray, confidence: np.ndarray, fill_trust: float) -> np.ndarray:
    """Uncertainty ``[N, h, w]`` for fusion from the optimiser's and the stereo's
    (``confidence`` resized to the depth's grid when it differs)."""
    n, h, w = cvd_uncertainty.shape
    if confidence.shape[1:] != (h, w):
        confidence = np.stack([cv2.resize(c, (w, h), interpolation=cv2.INTER_LINEAR) for c in confidence])
    trust = np.maximum(np.clip(confidence, 0, 1), fill_trust)
    return (1 - (1 - cvd_uncertainty) * trust).astype(np.float32)


def write_refined_masks(folder: Path, pre, frame_indices: np.ndarray, static_prob: np.ndarray,
                        threshold: float) -> None:
    """``masks/dynamic_{frame:06d}.png`` (input resolution, 255 = moving) of the (refined)
    static probability ``[M, h, w]`` of the frames ``frame_indices``."""
    for f, p in zip(np.asarray(frame_indices).tolist(), static_prob):
        moving = pre.to_input_resolution(p.astype(np.float32)) < threshold
        save_png(folder / "masks" / f"dynamic_{int(f):06d}.png", moving.astype(np.uint8) * 255)


def write_mvs_npz(path: Path, start: MVSStart, frame_indices: np.ndarray) -> None:
    """``mvs.npz``: the stereo's raw and filled disparity, confidence, matching cost, refined
    static probability (``[M, h, w]``), source positions (``[M, S]``, -1 = none), intrinsics."""
    res = start.result
    width = max([len(s) for s in res.sources] + [1])
    src = np.full((len(res.sources), width), -1, np.int64)
    for k, s in enumerate(res.sources):
        src[k, :len(s)] = s
    with atomic_path(path) as p:
        with open(p, "wb") as fh:
            np.savez_compressed(fh, raw_disparity=res.raw, disparity=res.disparity,
                                confidence=res.confidence, cost=res.cost, static_prob=res.static_prob,
                                sources=src, frame_indices=np.asarray(frame_indices),
                                intrinsics=start.intrinsics)
