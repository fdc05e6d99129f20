"""The factors of the tracker's BA: the keyframe store, the frame graph, the cache of
per-edge frontend state, and the update rounds (operator update, motion masks, BA) that
every component runs over a set of edges."""

from __future__ import annotations

import torch
from torch import Tensor

from ..ba import BAConfig, bundle_adjust, bundle_adjust_intrinsics
from ..contracts import MotionMasker, RigidGeometry, UpdateOperator
from ..geometry.projective import projective_transform
from .graph import FrameGraph
from .keyframes import KeyframeStore
from .state import Timers


def rigid_geometry(poses: Tensor, disps: Tensor, intrinsics: Tensor, ii: Tensor, jj: Tensor) -> RigidGeometry:
    """The source disparities and d coords / d disparity of edges (ii, jj) (poses [N, 7],
    disps [N, h, w]), for the masker."""
    jd = projective_transform(poses, disps, intrinsics, ii, jj, jacobians=True).Jd
    return RigidGeometry(disps=disps[ii], disp_jacobian=jd.permute(0, 2, 3, 1))


class Factors:
    """Keyframes, edges and the state of both frontend parts per pair of frames.

    Args:
        store: the keyframes (poses, disparities, features) at 1/8 resolution.
        operator, masker: the frontend.
        use_masks: multiply BA weights by the motion masks.
        timers: where the operator's and BA's time is summed.
    """

    def __init__(self, store: KeyframeStore, operator: UpdateOperator, masker: MotionMasker,
                 use_masks: bool, timers: Timers):
        self.store = store
        self.graph = FrameGraph()
        self.operator, self.masker = operator, masker
        self.use_masks = use_masks
        self.timers = timers
        self.K8, self.h, self.w = store.intrinsics, store.h, store.w
        # (input frame index i, j) -> (operator state, masker state) of that edge: what
        # earlier graphs computed for the pair, reused when it gets an edge again.
        self.pair_state: dict[tuple[int, int], tuple[dict, dict]] = {}
        # An IntrinsicsRefiner when the intrinsics are unknown: BAs with ``calibrate`` move them.
        self.refiner = None

    # ------------------------------------------------------------------ graph
    def existing(self) -> set[tuple[int, int]]:
        return set(zip(self.graph.ii.tolist(), self.graph.jj.tolist()))

    def edge_states(self, pairs: list[tuple[int, int]]):
        """Operator and masker state for edges (positions), reusing what earlier graphs
        computed for the same pair of frames."""
        fidx = self.store.frame_index
        missing = [p for p in pairs if (fidx[p[0]], fidx[p[1]]) not in self.pair_state]
        if missing:
            ii = torch.tensor([p[0] for p in missing])
            jj = torch.tensor([p[1] for p in missing])
            fi, fj = self.store.edge_features(ii), self.store.edge_features(jj)
            st = self.operator.init_edges(fi, fj)
            ms = self.masker.init_edges(fi, fj)
            self._cache_pairs(missing, st, ms)
        states = [self.pair_state[(fidx[i], fidx[j])] for i, j in pairs]
        op = {k: torch.stack([s[0][k] for s in states]) for k in states[0][0]}
        mk = {k: torch.stack([s[1][k] for s in states]) for k in states[0][1]}
        return op, mk

    def add_edges(self, pairs: list[tuple[int, int]]):
        pairs = [p for p in pairs if p[0] != p[1]]
        if not pairs:
            return
        op, mk = self.edge_states(pairs)
        self.graph.add(torch.tensor([p[0] for p in pairs]), torch.tensor([p[1] for p in pairs]), op, mk)

    def _cache_pairs(self, pairs: list[tuple[int, int]], op: dict, mk: dict):
        """Store each edge's operator and masker state under its frames' input indices.
        Each entry is its own copy: a view would keep the whole batch it came from alive
        for as long as any one of its edges stays in the cache."""
        fidx = self.store.frame_index
        for k, (i, j) in enumerate(pairs):
            self.pair_state[(fidx[i], fidx[j])] = ({a: v[k].clone() for a, v in op.items()},
                                                  {a: v[k].clone() for a, v in mk.items()})

    def remember(self, ii: Tensor, jj: Tensor, op: dict, mk: dict):
        self._cache_pairs(list(zip(ii.tolist(), jj.tolist())), op, mk)

    def forget_keyframe(self, k: int):
        """Remove keyframe k (store position) with its edges and everything cached for it."""
        f = self.store.frame_index[k]
        self.graph.remove_keyframe(k)
        self.pair_state = {p: s for p, s in self.pair_state.items() if f not in p}
        self.store.remove(k)

    # ------------------------------------------------------------------ optimisation
    def iterate(self, ii: Tensor, jj: Tensor, op: dict, mk: dict, t0: int, ba: BAConfig,
                use_prior: bool, motion_only: bool = False, calibrate: bool = False):
        """One operator update + motion masks + BA over the frames the edges touch (with
        ``calibrate`` and a refiner, the intrinsics are BA variables too).
        Returns the new operator state, the masks [E, h, w] and the update."""
        store = self.store
        with self.timers("operator"):
            proj = projective_transform(store.poses, store.disps, self.K8, ii, jj)
            fi, fj = store.edge_features(ii), store.edge_features(jj)
            upd, op = self.operator.update(fi, fj, op, proj.coords, proj.valid)
        with self.timers("masks"):
            if self.use_masks:
                geo = rigid_geometry(store.poses, store.disps, self.K8, ii, jj) \
                    if self.masker.uses_geometry else None
                masks = self.masker.mask(fi, fj, mk, upd, proj.coords, proj.valid, geo)
            else:
                masks = torch.ones_like(upd.weight[..., 0])
        self.solve(ii, jj, upd, masks, t0, ba, use_prior, motion_only, calibrate)
        return op, masks, upd

    def solve(self, ii: Tensor, jj: Tensor, upd, masks: Tensor, t0: int, ba: BAConfig,
              use_prior: bool, motion_only: bool = False, calibrate: bool = False):
        """The BA of :meth:`iterate` alone, on the targets and weights of ``upd`` (an
        EdgeUpdate of edges ii, jj) and the ``masks`` [E, h, w]."""
        store = self.store
        with self.timers("ba"):
            frames, local = torch.unique(torch.cat([ii, jj]), return_inverse=True)
            li, lj = local[: ii.numel()], local[ii.numel():]
            nl = frames.numel()
            eta = torch.zeros(nl, self.h, self.w).index_add(0, li, upd.damping)
            cnt = torch.zeros(nl).index_add(0, li, torch.ones(li.numel()))
            eta = torch.where(cnt[:, None, None] > 0, eta / cnt.clamp(min=1)[:, None, None],
                              torch.ones_like(eta))
            prior = store.prior[frames] if use_prior and bool((store.prior[frames] > 0).any()) else None
            weight = upd.weight * self.masker.ba_weight(masks)[..., None]
            args = (store.poses[frames], store.disps[frames], self.K8, upd.target, weight, eta, li, lj)
            if calibrate and self.refiner is not None and not motion_only:
                out = bundle_adjust_intrinsics(*args, t0=int((frames < t0).sum()), prior=prior,
                                               config=ba, calib=self.refiner.cfg)
                poses, disps = out.poses, out.disps
                self.refiner.update(out.intrinsics, out.posterior)
            else:
                poses, disps = bundle_adjust(*args, t0=int((frames < t0).sum()), prior=prior,
                                             motion_only=motion_only, config=ba)
            store.poses = store.poses.index_copy(0, frames, poses)
            store.disps = store.disps.index_copy(0, frames, disps)

    def rounds(self, iters: int, t0: int, ba: BAConfig, use_prior: bool = True,
               select: Tensor | None = None, motion_only: bool = False):
        """Update rounds over the current graph, or over the edges where ``select`` holds."""
        g = self.graph
        sel = torch.ones(len(g), dtype=torch.bool) if select is None else select
        if not bool(sel.any()):
            return None
        ii, jj = g.ii[sel], g.jj[sel]
        op = {k: v[sel] for k, v in g.state.items()}
        mk = {k: v[sel] for k, v in g.mask_state.items()}
        masks = None
        for _ in range(iters):
            op, masks, _ = self.iterate(ii, jj, op, mk, t0, ba, use_prior, motion_only)
        for k in g.state:
            g.state[k][sel] = op[k]
        g.age[sel] += iters
        self.remember(ii, jj, op, mk)
        return masks

    def optimise_pairs(self, pairs, iters, t0, ba, use_prior, calibrate: bool = False,
                       update_rounds: int | None = None):
        """Rounds over an ad-hoc graph of position pairs; poses before t0 are fixed. Rounds
        after the first ``update_rounds`` (None: none) are BAs alone, on the last round's
        targets, weights and masks."""
        pairs = sorted(set(pairs))
        op, mk = self.edge_states(pairs)
        ii = torch.tensor([p[0] for p in pairs])
        jj = torch.tensor([p[1] for p in pairs])
        masks = upd = None
        for r in range(iters):
            if upd is not None and update_rounds is not None and r >= update_rounds:
                self.solve(ii, jj, upd, masks, t0, ba, use_prior, calibrate=calibrate)
            else:
                op, masks, upd = self.iterate(ii, jj, op, mk, t0, ba, use_prior, calibrate=calibrate)
        self.remember(ii, jj, op, mk)
        return ii, jj, masks
