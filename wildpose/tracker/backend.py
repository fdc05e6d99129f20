"""The backend: global BAs over every keyframe, with proximity edges rebuilt from the
current estimate, the frontend's edges and, in the final one, the loop edges."""

from __future__ import annotations

import logging
from dataclasses import replace

from torch import Tensor

from ..ba import BAConfig
from .config import BackendConfig, ForwardConfig
from .edges import proximity_edges
from .factors import Factors
from .state import Timers, TrackStats
from .travel import travel_angle

log = logging.getLogger(__name__)


class Backend:
    """Global BAs; ``edges`` holds (ii, jj, masks) of the latest one's graph, the output graph
    after the final one."""

    def __init__(self, factors: Factors, config: BackendConfig, forward: ForwardConfig, beta: float,
                 stats: TrackStats, timers: Timers):
        self.factors, self.cfg, self.forward, self.beta = factors, config, forward, beta
        self.stats, self.timers = stats, timers
        self.edges: tuple[Tensor, Tensor, Tensor | None] | None = None
        self._since = 0

    def keyframe_added(self) -> None:
        """Count a new keyframe; run the periodic global BA (prior on) when it is due."""
        self._since += 1
        if self.cfg.every and self._since >= self.cfg.every:
            self._since = 0
            self.run(self.cfg.iters, use_prior=True)

    def finish(self, loop_pairs: set[tuple[int, int]]) -> None:
        """The final global BA: two passes with the loop edges, prior off."""
        first, second = self.cfg.final_iters
        self.run(first, use_prior=False, loop_pairs=loop_pairs, update_rounds=self.cfg.final_update_rounds)
        self.run(second, use_prior=False, loop_pairs=loop_pairs, update_rounds=self.cfg.final_update_rounds)

    def run(self, iters: int, use_prior: bool, loop_pairs: set[tuple[int, int]] | None = None,
            update_rounds: int | None = None):
        """BA over all keyframes: proximity edges, the frontend's edges and the ``loop_pairs``
        (input frame indices) whose keyframes are still stored. Loop edges join the final
        global BA only: their flows are weak and their corrections large, which the few
        rounds of a periodic global BA do not absorb."""
        cfg, fac = self.cfg, self.factors
        store = fac.store
        n = len(store)
        if n < 2:
            return
        with self.timers("global_ba"):
            pairs = proximity_edges(store.poses, store.disps, fac.K8, range(n), range(n),
                                    cfg.radius, cfg.nms, cfg.thresh,
                                    self.beta, cfg.edges_per_keyframe * n, set())
            pos = {f: k for k, f in enumerate(store.frame_index)}
            if loop_pairs is not None:
                pairs += [(pos[a], pos[b]) for a, b in loop_pairs if a in pos and b in pos]
            pairs += list(fac.existing())
            self.edges = fac.optimise_pairs(pairs, iters, t0=1, ba=self.ba_config(), use_prior=use_prior,
                                            calibrate=self.calibrates(), update_rounds=update_rounds)
        self.stats.global_ba += 1

    def calibrates(self) -> bool:
        """Whether the global BA moves the intrinsics (when unknown): not for a camera that
        travels along its optical axis, where only its small rotations constrain the focal
        length and the flow's radial errors bias it (``IntrinsicsBAConfig.hold_forward``)."""
        refiner = self.factors.refiner
        if refiner is None or not refiner.cfg.hold_forward:
            return refiner is not None
        angle = travel_angle(self.factors.store.poses)
        forward = angle is not None and angle < self.forward.max_angle
        if forward and not refiner.held_forward:
            log.info("the camera travels along its optical axis: the focal length stays at its start")
        refiner.held_forward = forward
        return not forward

    def ba_config(self) -> BAConfig:
        """The global BAs' step: ``backend.ba``, with less disparity damping for a camera
        that travels forward (``ForwardConfig.damping_scale``)."""
        cfg, fwd = self.cfg, self.forward
        if fwd.damping_scale is None:
            return cfg.ba
        angle = travel_angle(self.factors.store.poses)
        if angle is None or angle >= fwd.max_angle:
            return cfg.ba
        if self.stats.global_ba_forward is None:
            log.info("the camera travels along its optical axis (median %.1f degrees off): the "
                     "global BAs use %g of the disparity damping", angle, fwd.damping_scale)
        self.stats.add("global_ba_forward")
        return replace(cfg.ba, damping_scale=cfg.ba.damping_scale * fwd.damping_scale)
