"""The warm-up: the first keyframes, started from the two-view geometry of tracked corners
where they determine it, then optimised together before the sliding window takes over."""

from __future__ import annotations

import logging

import numpy as np
import torch

from ..frontend.features import encode_frame, image_tensor
from ..geometry.lie import se3_from_matrix
from .config import TrackerConfig
from .edges import proximity_edges
from .factors import Factors
from .poses import constant_velocity, placed
from .state import Timers, TrackStats
from .travel import travel_angle
from .two_view import KeyframeLocator

log = logging.getLogger(__name__)


class Warmup:
    """Collects the warm-up keyframes' corners and images until :meth:`run`."""

    def __init__(self, factors: Factors, locator: KeyframeLocator | None, config: TrackerConfig,
                 stats: TrackStats, timers: Timers):
        self.factors, self.locator, self.cfg = factors, locator, config
        self.stats, self.timers = stats, timers
        self.done = False
        self.chain = None  # the warm-up keyframes' corners (a CornerChain)
        self.images: list[np.ndarray] = []  # to encode again (for_forward_motion)

    def add_view(self, view, frame_index: int) -> None:
        """Follow the warm-up's corners into a new keyframe's view (before it is stored).
        If they barely reach it and were lost fast, run the warm-up without it (the keyframe
        is then the frontend's first): after a fast turn it could only start from constant
        velocity, which can put the warm-up in a wrong basin. A slow loss, over a long
        keyframe gap, is smooth motion that constant velocity follows."""
        chain, cfg, store = self.chain, self.cfg.warmup, self.factors.store
        if chain is None:
            self.chain = self.locator.chain(view)
            return
        before = chain.reach
        self.locator.extend(chain, view)
        if len(store) < cfg.min_keyframes or chain.reach >= cfg.min_tracks:
            return
        gap = max(1, int(frame_index) - store.frame_index[-1])
        kept_per_frame = (chain.reach / max(before, 1)) ** (1.0 / gap)
        if kept_per_frame < 1.0 - cfg.fast_loss:
            for part in (chain.views, chain.tracks, chain.alive):
                part.pop()
            self.stats.warmup_ended_by_corners = len(store)
            self.run()

    def keep_image(self, image: np.ndarray) -> None:
        self.images.append(image.copy())  # the reader may reuse its buffer

    def run(self) -> None:
        """Start poses, frontend settings, and the warm-up graph's rounds."""
        fac, cfg = self.factors, self.cfg
        n = len(fac.store)
        self._start_from_corners()
        self.choose_frontend_settings()
        pairs = [(i, j) for i in range(n) for j in range(n) if i != j and abs(i - j) <= cfg.warmup.neighbours]
        fac.add_edges(pairs)
        fac.rounds(cfg.warmup.iters, t0=1, ba=cfg.window.ba)
        extra = proximity_edges(fac.store.poses, fac.store.disps, fac.K8, range(n), range(n),
                                cfg.window.radius, cfg.warmup.nms, cfg.window.edge_thresh, cfg.beta,
                                cfg.window.max_edges, fac.existing())
        fac.add_edges(extra)
        fac.store.record_masks(fac.graph.ii, fac.rounds(cfg.warmup.iters, t0=1, ba=cfg.window.ba))
        self.done = True

    def choose_frontend_settings(self):
        """Give a camera that travels forward the frontend's settings for it, judged from
        the warm-up keyframes the corners placed, before any edge has been computed; the
        run is then the one those settings would have given from its first frame."""
        fac = self.factors
        store = fac.store
        images, self.images = self.images[:len(store)], []
        limit = self.cfg.forward.frontend_max_angle
        if limit is None or self.stats.warmup_from_corners is None:
            return
        angle = travel_angle(store.poses)
        if angle is None or angle >= limit or not fac.operator.for_forward_motion():
            return
        log.info("the warm-up keyframes travel along the optical axis (median %.1f degrees "
                 "off): the frontend switches to its settings for forward motion", angle)
        self.stats.frontend_for_forward_motion = 1
        with self.timers("encode"):
            for k, image in enumerate(images):
                feats = encode_frame(fac.operator, fac.masker, image_tensor(image), store.frame_index[k])
                for name, value in feats.items():
                    store.features[name][k] = value

    def _start_from_corners(self):
        """Start the warm-up from two-view geometry of tracked corners where they determine
        it: BA from constant-velocity poses and constant disparities can settle in a wrong
        basin when moving objects cover much of the view.

        The first keyframe past the views the geometry places (those the first one's
        corners still reach) starts from constant velocity; later ones are placed one by
        one by the corners of the keyframe before, lifted at its constant starting
        disparity (constant velocity where that fails). Constant velocity over several
        keyframes is no start, but over one keyframe it is a better start than corners
        lifted at a constant disparity.
        """
        chain, self.chain = self.chain, None
        store = self.factors.store
        if self.locator is None or chain is None or len(chain.views) != len(store):
            return
        geo = self.locator.initialize(chain)
        if geo is None:
            log.debug("warm-up: corners do not determine the two-view geometry")
            return
        m = len(geo.w2c)
        M = torch.from_numpy(geo.w2c)
        # The store's world is the first keyframe's camera, as the geometry's.
        poses = store.poses.clone()
        poses[:m] = se3_from_matrix(M).to(poses.dtype)
        disps = store.disps.clone()
        disps[:m] = torch.from_numpy(geo.disparity).to(disps.dtype)[:, None, None]
        f = store.frame_index
        for k in range(m, len(store)):
            disps[k] = disps[k - 1]
            rel = None if k == m else self.locator.locate(chain.views[k - 1], disps[k - 1].numpy(),
                                                          chain.views[k])
            if rel is None:
                poses[k] = constant_velocity(poses[k - 2], poses[k - 1], f[k - 2], f[k - 1], f[k])
            else:
                poses[k] = placed(rel, poses[k - 1])
                self.stats.add("warmup_placed_by_corners")
        store.poses, store.disps = poses, disps
        self.stats.warmup_from_corners = m
