"""The online tracker (WildPose paper, "Inference").

A motion filter picks keyframe candidates; each keyframe is encoded once, started from the
corners tracked from the previous one (or constant velocity) and, with a depth prior, at
its metric disparity. The first keyframes form the warm-up; after it, every keyframe joins
the frontend's sliding window, loop closure links it to keyframes seen long before, and
global BAs run periodically. ``finish`` runs the final global BA without the depth prior
and the trajectory filler over a second pass of the frames, so memory grows with the
number of keyframes, not with the video length.
"""

from __future__ import annotations

import logging

import numpy as np
import torch

from ..contracts import DepthPrior, MotionMasker, UpdateOperator
from ..frontend.features import MAP_FACTOR, encode_frame, image_tensor, intrinsics_eighth, prior_disparity
from .backend import Backend
from .blur import sharpness
from .config import TrackerConfig
from .factors import Factors
from .filler import fill_trajectory
from .keyframes import KeyframeStore
from .loops import LoopCloser
from .motion_filter import MotionFilter
from .poses import constant_velocity, placed
from .refine_intrinsics import IntrinsicsRefiner
from .result import TrackResult, track_result
from .state import Timers, TrackStats
from .two_view import KeyframeLocator
from .warmup import Warmup
from .window import FrontendWindow

__all__ = ["Tracker", "TrackResult"]

log = logging.getLogger(__name__)


class Tracker:
    """WildPose inference over one video.

    Args:
        intrinsics: [4] (fx, fy, cx, cy) at the working resolution.
        image_size: working (H, W), multiples of 8.
        operator, masker: the frontend (weight-free or learned).
        depth_prior: optional provider of metric depth per frame.
    """

    def __init__(self, intrinsics, image_size: tuple[int, int], operator: UpdateOperator,
                 masker: MotionMasker, depth_prior: DepthPrior | None = None,
                 config: TrackerConfig | None = None):
        self.cfg = cfg = config or TrackerConfig()
        H, W = image_size
        if H % MAP_FACTOR or W % MAP_FACTOR:
            raise ValueError(f"working size {image_size} must be a multiple of {MAP_FACTOR}")
        self.h, self.w = H // MAP_FACTOR, W // MAP_FACTOR
        self.K8 = intrinsics_eighth(torch.as_tensor(intrinsics, dtype=torch.float32))
        self.store = KeyframeStore(self.h, self.w, self.K8)
        self.operator, self.masker, self.depth_prior = operator, masker, depth_prior
        self.stats, self.timers = TrackStats(), Timers()
        self.factors = Factors(self.store, operator, masker, cfg.use_masks, self.timers)
        self.filter = MotionFilter(cfg.motion_thresh)
        self.locator = KeyframeLocator(intrinsics, cfg.two_view) if cfg.two_view else None
        self.warmup = Warmup(self.factors, self.locator, cfg, self.stats, self.timers)
        self.window = FrontendWindow(self.factors, cfg.window, cfg.beta, self.stats)
        self.loops = LoopCloser(self.factors, self.locator, cfg.loop, cfg.window.size, cfg.beta,
                                self.stats, self.timers)
        self.backend = Backend(self.factors, cfg.backend, cfg.forward, cfg.beta, self.stats, self.timers)
        if cfg.intrinsics is not None:
            self.factors.refiner = IntrinsicsRefiner(self.store, self.locator, cfg.intrinsics)
        self._newest_view = None  # the newest keyframe's corners (a TwoView)
        self.frames: list[tuple[int, float]] = []
        self.sharpness: list[float] = []  # one per frame, as self.frames

    def track(self, frame_index: int, timestamp: float, image: np.ndarray) -> None:
        """Feed one working-resolution RGB frame [H, W, 3] uint8."""
        self.frames.append((int(frame_index), float(timestamp)))
        self.sharpness.append(sharpness(image))
        with self.timers("motion_filter"):
            moved = self.filter.check(image)
        if not moved:
            return
        self.filter.set_keyframe(image)
        self._add_keyframe(frame_index, timestamp, image)
        if not self.warmup.done:
            if len(self.store) >= self.cfg.warmup.keyframes:
                self.warmup.run()
            return
        removed = self.window.step()
        if removed is not None:
            self.loops.forget(removed)
        if self.cfg.loop.enabled and len(self.store) % self.cfg.loop.every == 0:
            self.loops.close()
        self.backend.keyframe_added()

    def finish(self, frames_again) -> TrackResult:
        """Final global BA (prior off) and the trajectory filler. ``frames_again`` iterates
        over the same frames once more as (frame_index, timestamp, working image)."""
        static = len(self.store) < 2
        if not static and not self.warmup.done:
            self.warmup.run()
        if static:
            log.warning("the camera never moved enough to make a second keyframe: every pose is "
                        "the identity")
        else:
            self._warn_if_views_barely_overlap()
            self.backend.finish(self.loops.pairs)
        cfg = self.cfg
        with self.timers("filler"):
            filled = fill_trajectory(self.store, self.operator, self.masker, self.backend.edges,
                                     self.frames, frames_again, static, cfg.filler, cfg.backend.ba,
                                     cfg.use_masks)
        self.stats.filler_refined, self.stats.filler_interpolated = filled.refined, filled.interpolated
        result = track_result(self.store, self.frames, self.sharpness, self.backend.edges, filled,
                              cfg.blur, self.stats, self.timers.totals)
        if self.factors.refiner is not None:
            result.calibration = self.factors.refiner.summary()
        return result

    def _warn_if_views_barely_overlap(self):
        """Most new keyframes placed by the motion model means the corners tracked from the
        previous keyframe did not determine the pose: consecutive frames barely overlap."""
        guessed = self.stats.placed_by_motion_model or 0
        placed_ = guessed + (self.stats.placed_by_corners or 0)
        if guessed >= self.cfg.overlap_warn_min and guessed > placed_ / 2:
            log.warning("%d of %d new keyframes could not be placed from corners tracked in the "
                        "previous one: consecutive frames barely overlap (fast motion, or too "
                        "high a --stride), so expect poor poses. Track more frames (a lower "
                        "--stride); wp-depth --depth-every K still limits depth to every K-th "
                        "frame.", guessed, placed_)

    def _add_keyframe(self, frame_index, timestamp, image):
        img = image_tensor(image)
        prior = None
        if self.depth_prior is not None:
            depth = self.depth_prior.depth(frame_index, img)
            if depth is not None:
                prior = prior_disparity(depth.float().cpu(), self.h, self.w)
        view = self.locator.describe(image) if self.locator is not None else None
        if not self.warmup.done and view is not None:
            self.warmup.add_view(view, frame_index)  # may run the warm-up on the keyframes so far
        if not self.warmup.done:
            self.warmup.keep_image(image)
        # Encoded after the warm-up may have run: it can change the operator's settings.
        with self.timers("encode"):
            feats = encode_frame(self.operator, self.masker, img, frame_index)
        n = len(self.store)
        if prior is not None and (prior > 0).any():
            disp = torch.where(prior > 0, prior, prior[prior > 0].median())
        elif n:
            newest = self.store.disps[-self.cfg.window.init_disp_keyframes:]
            disp = torch.full((self.h, self.w), float(newest.median()))
        else:
            disp = None
        pose = self._initial_pose(frame_index, view) if n else None
        self._newest_view = view
        if view is not None and view.keypoints is not None:
            self.loops.keypoints[int(frame_index)] = view.keypoints
        self.store.append(frame_index, timestamp, feats, pose=pose, disp=disp, prior=prior)
        self.stats.keyframes_added += 1

    def _initial_pose(self, frame_index: int, view):
        """Starting pose of a new keyframe: placed by tracked corners against the newest
        keyframe when they determine it, else by constant velocity."""
        store = self.store
        if self.warmup.done and view is not None and self._newest_view is not None:
            rel = self.locator.locate(self._newest_view, store.disps[-1].numpy(), view,
                                      store.static[-1].numpy() if self.cfg.masked_corners else None)
            self.stats.add("placed_by_corners" if rel is not None else "placed_by_motion_model")
            if rel is not None:
                return placed(rel, store.poses[-1])
        if len(store) < 2:
            return store.poses[-1]
        f = store.frame_index
        return constant_velocity(store.poses[-2], store.poses[-1], f[-2], f[-1], frame_index)
