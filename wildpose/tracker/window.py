"""The frontend window: each new keyframe gets edges to its neighbours in the window, is
located against the older keyframes, and the window is optimised; a redundant previous
keyframe is removed."""

from __future__ import annotations

import torch

from .config import WindowConfig
from .edges import frame_distance, proximity_edges
from .factors import Factors
from .state import TrackStats


class FrontendWindow:
    """One optimisation step per new keyframe over the sliding window of the newest ones."""

    def __init__(self, factors: Factors, config: WindowConfig, beta: float, stats: TrackStats):
        self.factors, self.cfg, self.beta, self.stats = factors, config, beta, stats

    def step(self) -> int | None:
        """Optimise the window after a keyframe was added; returns the input frame index of
        the keyframe removed as redundant, if one was."""
        cfg, fac = self.cfg, self.factors
        store, graph = fac.store, fac.graph
        t = len(store) - 1
        lo = max(0, t - cfg.size)
        old = (torch.minimum(graph.ii, graph.jj) < lo) & (graph.age > cfg.max_age)
        graph.keep(~old)
        new = proximity_edges(store.poses, store.disps, fac.K8, range(t, t + 1),
                              range(lo, t + 1), cfg.radius, cfg.nms, cfg.edge_thresh,
                              self.beta, cfg.max_edges, fac.existing())
        fac.add_edges(new)
        # Locate the new keyframe first against the older ones, whose disparities are
        # settled (a PnP-like start), then refine everything in the window.
        fac.rounds(cfg.iters_locate, t0=t, ba=cfg.ba, select=fac.graph.jj == t, motion_only=True)
        # Edges to keyframes older than the window age out, so without this the window
        # would hold no fixed pose and its pose, scale included, would drift freely.
        oldest = int(torch.minimum(fac.graph.ii, fac.graph.jj).min())
        t0 = min(t, max(1, t - cfg.size, oldest + cfg.fixed_poses))
        store.record_masks(fac.graph.ii, fac.rounds(cfg.iters, t0=t0, ba=cfg.ba))
        if t >= 3:
            # With the new keyframe in place, the previous one may go if it adds nothing to
            # the one before it (the first two keyframes always stay).
            d = frame_distance(store.poses, store.disps, fac.K8,
                               torch.tensor([t - 2]), torch.tensor([t - 1]), self.beta)
            if float(d) < cfg.keyframe_thresh:
                removed = store.frame_index[t - 1]
                fac.forget_keyframe(t - 1)
                self.stats.keyframes_removed += 1
                return removed
        fac.rounds(cfg.iters, t0=t0, ba=cfg.ba)
        return None
