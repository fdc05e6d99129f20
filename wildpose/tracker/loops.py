"""Loop closure: edges between the window's keyframes and keyframes visited long before,
found by the current estimate (or recognised by their keypoints) and confirmed by the flow.
They join the final global BA."""

from __future__ import annotations

import torch
from torch import Tensor

from ..geometry.projective import projective_transform
from .config import LoopConfig
from .edges import frame_distance
from .factors import Factors
from .poses import placed
from .state import Timers, TrackStats
from .two_view import KeyframeLocator


class LoopCloser:
    """Finds loop pairs; ``pairs`` holds the accepted ones as input frame indices, both ways.

    ``keypoints`` maps an input frame index to its keyframe's keypoints (for revisits).
    """

    def __init__(self, factors: Factors, locator: KeyframeLocator | None, config: LoopConfig,
                 window: int, beta: float, stats: TrackStats, timers: Timers):
        self.factors, self.locator, self.cfg = factors, locator, config
        self.window, self.beta = window, beta
        self.stats, self.timers = stats, timers
        self.keypoints: dict = {}
        self.pairs: set[tuple[int, int]] = set()

    def forget(self, frame_index: int) -> None:
        """Drop what is kept of a keyframe that was removed."""
        self.keypoints.pop(frame_index, None)

    def close(self):
        """Look for loop pairs between the active keyframes and older ones."""
        cfg, fac = self.cfg, self.factors
        store = fac.store
        n = len(store)
        lo = max(0, n - self.window)
        fidx = store.frame_index
        cand = [(i, j) for i in range(lo, n) for j in range(0, lo) if i - j >= cfg.min_gap
                and (fidx[i], fidx[j]) not in self.pairs]
        if not cand:
            return
        with self.timers("loop_closure"):
            ii = torch.tensor([c[0] for c in cand])
            jj = torch.tensor([c[1] for c in cand])
            dist = frame_distance(store.poses, store.disps, fac.K8, ii, jj, self.beta)
            chosen: list[tuple[int, int]] = []
            for k in torch.argsort(dist).tolist():
                if float(dist[k]) > cfg.thresh or len(chosen) >= cfg.max_pairs:
                    break
                i, j = cand[k]
                if any(abs(i - a) <= cfg.nms and abs(j - b) <= cfg.nms for a, b in chosen):
                    continue
                chosen.append((i, j))
            if not chosen:
                return
            pairs = [p for c in chosen for p in (c, c[::-1])]
            op, mk = fac.edge_states(pairs)
            li = torch.tensor([p[0] for p in pairs])
            lj = torch.tensor([p[1] for p in pairs])
            # One update gives the flows, started from where the keypoints say the active
            # end is (the drifted poses put it too far off for dense flow to recover);
            # keep pairs whose flow is confident both ways.
            coords, valid, relocated = self._start(chosen)
            upd, op = fac.operator.update(store.edge_features(li), store.edge_features(lj),
                                          op, coords, valid)
            conf = upd.weight.mean((1, 2, 3)).reshape(-1, 2).min(-1).values
            need = [cfg.min_confidence_relocated if r else cfg.min_confidence for r in relocated]
            accept = [float(conf[k]) >= need[k] for k in range(len(chosen))]
            # Flows found from a keypoint placement must outlast the drifted poses.
            op = fac.operator.anchor(op, torch.tensor([a and r for a, r in zip(accept, relocated)
                                                       for _ in range(2)]))
            fac.remember(li, lj, op, mk)
            good = [c for c, a in zip(chosen, accept) if a]
            if not good:
                return
            for i, j in good:
                self.pairs.add((fidx[i], fidx[j]))
                self.pairs.add((fidx[j], fidx[i]))
            self.stats.loop_edges += 2 * len(good)
            self.stats.loop_closures += 1

    def _start(self, chosen: list[tuple[int, int]]) -> tuple[Tensor, Tensor, list[bool]]:
        """Induced coordinates [2C, h, w, 2] and validity of the edges (i, j), (j, i) of each
        loop pair (active i, past j), with i placed by :meth:`KeyframeLocator.relocate`
        against j where its keypoints match, else at its current pose; and whether it was."""
        fac = self.factors
        store, fidx = fac.store, fac.store.frame_index
        coords, valid, relocated = [], [], []
        for i, j in chosen:
            poses = store.poses
            kp_i, kp_j = self.keypoints.get(fidx[i]), self.keypoints.get(fidx[j])
            rel = None
            if self.locator is not None and kp_i is not None and kp_j is not None:
                with self.timers("relocate"):
                    rel = self.locator.relocate(kp_j, store.disps[j].numpy(), kp_i)
            if rel is not None:
                poses = poses.index_copy(0, torch.tensor([i]), placed(rel, poses[j])[None])
                self.stats.add("loop_relocated")
            proj = projective_transform(poses, store.disps, fac.K8, torch.tensor([i, j]),
                                        torch.tensor([j, i]))
            coords.append(proj.coords)
            valid.append(proj.valid)
            relocated.append(rel is not None)
        return torch.cat(coords), torch.cat(valid), relocated
