"""The online tracker: motion filter, keyframes, frame graph, sliding-window BA, loop
closure, periodic and final global BA (WildPose paper, "Inference").

Frames arrive one at a time (``track``); ``finish`` runs the final global BA without the
depth prior and the trajectory filler over a second pass of the frames, so memory grows
with the number of keyframes, not with the video length.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field, replace

import numpy as np
import torch
from torch import Tensor

from ..ba import BAConfig, bundle_adjust
from ..contracts import DepthPrior, MotionMasker, UpdateOperator
from ..frontend.features import encode_frame, image_tensor, intrinsics_eighth, prior_disparity
from ..geometry.lie import se3_exp, se3_from_matrix, se3_inv, se3_log, se3_mul
from ..geometry.projective import projective_transform
from ..io.diskmaps import DiskMaps
from .blur import blurred_frames, frame_runs, sharpness
from .config import TrackerConfig
from .edges import frame_distance, proximity_edges
from .filler import fill_trajectory
from .graph import FrameGraph
from .keyframes import KeyframeStore
from .motion_filter import MotionFilter
from .travel import travel_angle
from .two_view import KeyframeLocator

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


def constant_velocity(pose_a: Tensor, pose_b: Tensor, frame_a: int, frame_b: int,
                      frame_new: int) -> Tensor:
    """Pose [7] (w2c) of frame ``frame_new`` continuing the motion from ``pose_a`` (at
    ``frame_a``) to ``pose_b`` (at ``frame_b``) at constant velocity per frame."""
    ratio = (frame_new - frame_b) / max(frame_b - frame_a, 1)
    step = se3_log(se3_mul(pose_b, se3_inv(pose_a))) * ratio
    return se3_mul(se3_exp(step), pose_b)


def _relative_pose(R: np.ndarray, t: np.ndarray) -> Tensor:
    """SE3 [7] (float64) of the motion ``x_b = R x_a + t`` that the corner placement returns."""
    M = torch.eye(4, dtype=torch.float64)
    M[:3, :3], M[:3, 3] = torch.from_numpy(R), torch.from_numpy(t)
    return se3_from_matrix(M)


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
        self.cfg = config or TrackerConfig()
        H, W = image_size
        if H % 8 or W % 8:
            raise ValueError(f"working size {image_size} must be a multiple of 8")
        self.h, self.w = H // 8, W // 8
        self.K8 = intrinsics_eighth(torch.as_tensor(intrinsics, dtype=torch.float32))
        self.store = KeyframeStore(self.h, self.w, self.K8)
        self.graph = FrameGraph()
        self.operator, self.masker, self.depth_prior = operator, masker, depth_prior
        self.filter = MotionFilter(self.cfg.motion_thresh)
        self.locator = KeyframeLocator(intrinsics, self.cfg.two_view) if self.cfg.two_view else None
        self._newest_view = None  # the newest keyframe's corners (a TwoView)
        self._keypoints = {}  # input frame index -> Keypoints of each keyframe, for revisits
        self._warmup_chain = None  # the warm-up keyframes' corners (a CornerChain)
        self._warmup_images: list[np.ndarray] = []  # to encode again (for_forward_motion)
        self.initialized = False
        self.frames: list[tuple[int, float]] = []
        self.sharpness: list[float] = []  # one per frame, as self.frames
        self.pair_state: dict[tuple[int, int], tuple[dict, dict]] = {}
        self.loop_pairs: set[tuple[int, int]] = set()  # input frame indices (i, j), both ways
        self.counts = {"keyframes_added": 0, "keyframes_removed": 0, "loop_edges": 0,
                       "loop_closures": 0, "global_ba": 0}
        self.timings: dict[str, float] = {}
        self._since_backend = 0
        # (ii, jj, masks) of the latest global BA's graph: the final one is the output graph.
        self.global_edges: tuple[Tensor, Tensor, Tensor | None] | None = None

    # ------------------------------------------------------------------ public API
    def track(self, frame_index: int, timestamp: float, image: np.ndarray) -> None:
        """Feed one working-resolution RGB frame [H, W, 3] uint8."""
        self.frames.append((int(frame_index), float(timestamp)))
        self.sharpness.append(sharpness(image))
        with self._timer("motion_filter"):
            moved = self.filter.check(image)
        if not moved:
            return
        self.filter.set_keyframe(image)
        self._add_keyframe(frame_index, timestamp, image)
        if not self.initialized:
            if len(self.store) >= self.cfg.warmup:
                self._initialize()
            return
        self._frontend_step()
        n = len(self.store)
        if self.cfg.loop_closure and n % self.cfg.loop_every == 0:
            self._close_loops()
        self._since_backend += 1
        if self.cfg.backend_every and self._since_backend >= self.cfg.backend_every:
            self._since_backend = 0
            self._global_ba(self.cfg.backend_iters, use_prior=True)

    def finish(self, frames_again) -> TrackResult:
        """Final global BA (prior off) and the trajectory filler. ``frames_again`` iterates
        over the same frames once more as (frame_index, timestamp, working image)."""
        n = len(self.store)
        static = n < 2
        if not static and not self.initialized:
            self._initialize()
        if static:
            log.warning("the camera never moved enough to make a second keyframe: every pose is "
                        "the identity")
        else:
            self._warn_if_views_barely_overlap()
            first, second = self.cfg.final_iters
            self._global_ba(first, use_prior=False, with_loops=True)
            self._global_ba(second, use_prior=False, with_loops=True)
        with self._timer("filler"):
            filled = fill_trajectory(self, frames_again, static)
        return self._result(*filled)

    def _warn_if_views_barely_overlap(self):
        """Most new keyframes placed by the motion model means the corners tracked from the
        previous keyframe did not determine the pose: consecutive frames barely overlap.
        Measured: hololens-000 at stride 10, 29 of 29; every frame, 3 of 343; KITTI 0 of 20."""
        guessed = self.counts.get("placed_by_motion_model", 0)
        placed = guessed + self.counts.get("placed_by_corners", 0)
        if guessed >= 10 and guessed > placed / 2:
            log.warning("%d of %d new keyframes could not be placed from corners tracked in the "
                        "previous one: consecutive frames barely overlap (fast motion, or too "
                        "high a --stride), so expect poor poses. Track more frames (a lower "
                        "--stride); wp-depth --depth-every K still limits depth to every K-th "
                        "frame.", guessed, placed)

    # ------------------------------------------------------------------ keyframes
    def _add_keyframe(self, frame_index, timestamp, image):
        img = image_tensor(image)
        prior = None
        if self.depth_prior is not None:
            depth = self.depth_prior.depth(frame_index, img)
            if depth is not None:
                prior = prior_disparity(depth.float().cpu(), self.h, self.w)
        view = self.locator.describe(image) if self.locator is not None else None
        if not self.initialized and view is not None:
            self._extend_warmup(view, frame_index)  # may run the warm-up on the keyframes so far
        if not self.initialized:
            self._warmup_images.append(image.copy())  # the reader may reuse its buffer
        # Encoded after the warm-up may have run: it can change the operator's settings.
        with self._timer("encode"):
            feats = encode_frame(self.operator, self.masker, img, frame_index)
        n = len(self.store)
        if prior is not None and (prior > 0).any():
            disp = torch.where(prior > 0, prior, prior[prior > 0].median())
        elif n:
            disp = torch.full((self.h, self.w), float(self.store.disps[-3:].median()))
        else:
            disp = None
        pose = self._initial_pose(frame_index, view) if n else None
        self._newest_view = view
        if view is not None and view.keypoints is not None:
            self._keypoints[int(frame_index)] = view.keypoints
        self.store.append(frame_index, timestamp, feats, pose=pose, disp=disp, prior=prior)
        self.counts["keyframes_added"] += 1

    def _initial_pose(self, frame_index: int, view) -> Tensor:
        """Starting pose of a new keyframe: placed by tracked corners against the newest
        keyframe when they determine it, else by constant velocity."""
        store = self.store
        if self.initialized and view is not None and self._newest_view is not None:
            rel = self.locator.locate(self._newest_view, store.disps[-1].numpy(), view)
            key = "placed_by_corners" if rel is not None else "placed_by_motion_model"
            self.counts[key] = self.counts.get(key, 0) + 1
            if rel is not None:
                return se3_mul(_relative_pose(*rel).to(store.poses.dtype), store.poses[-1])
        if len(store) < 2:
            return store.poses[-1]
        f = store.frame_index
        return constant_velocity(store.poses[-2], store.poses[-1], f[-2], f[-1], frame_index)

    def _initialize(self):
        n = len(self.store)
        self._start_from_corners()
        self._choose_frontend_settings()
        pairs = [(i, j) for i in range(n) for j in range(n) if i != j and abs(i - j) <= 3]
        self._add_edges(pairs)
        self._rounds(self.cfg.warmup_iters, t0=1)
        extra = proximity_edges(self.store.poses, self.store.disps, self.K8, range(n), range(n),
                                self.cfg.radius, 2, self.cfg.frontend_thresh, self.cfg.beta,
                                self.cfg.max_factors, self._existing())
        self._add_edges(extra)
        self._rounds(self.cfg.warmup_iters, t0=1)
        self.initialized = True

    def _choose_frontend_settings(self):
        """Give a camera that travels forward the frontend's settings for it, judged from
        the warm-up keyframes the corners placed, before any edge has been computed; the
        run is then the one those settings would have given from its first frame."""
        images, self._warmup_images = self._warmup_images[:len(self.store)], []
        limit = self.cfg.forward_frontend_max_angle
        if limit is None or "warmup_from_corners" not in self.counts:
            return
        angle = travel_angle(self.store.poses)
        if angle is None or angle >= limit or not self.operator.for_forward_motion():
            return
        log.info("the warm-up keyframes travel along the optical axis (median %.1f degrees "
                 "off): the frontend switches to its settings for forward motion", angle)
        self.counts["frontend_for_forward_motion"] = 1
        with self._timer("encode"):
            for k, image in enumerate(images):
                feats = encode_frame(self.operator, self.masker, image_tensor(image),
                                     self.store.frame_index[k])
                for name, value in feats.items():
                    self.store.features[name][k] = value

    def _extend_warmup(self, view, frame_index: int) -> None:
        """Follow the warm-up's corners into a new keyframe's view. If they barely reach it
        and were lost fast, start the warm-up without it (the keyframe is then the
        frontend's first): after a fast turn it could only start from constant velocity,
        which puts the warm-up in a wrong basin (hololens-000 from frame 180: 1.08 m with 8
        keyframes, 4 of them so placed, against 0.12 m). A slow loss, over a long keyframe
        gap, is smooth motion that constant velocity follows."""
        chain, cfg = self._warmup_chain, self.cfg
        if chain is None:
            self._warmup_chain = self.locator.chain(view)
            return
        before = chain.reach
        self.locator.extend(chain, view)
        if len(self.store) < cfg.warmup_min or chain.reach >= cfg.warmup_min_tracks:
            return
        gap = max(1, int(frame_index) - self.store.frame_index[-1])
        kept_per_frame = (chain.reach / max(before, 1)) ** (1.0 / gap)
        if kept_per_frame < 1.0 - cfg.warmup_fast_loss:
            for part in (chain.views, chain.tracks, chain.alive):
                part.pop()
            self.counts["warmup_ended_by_corners"] = len(self.store)
            self._initialize()

    def _start_from_corners(self):
        """Start the warm-up from two-view geometry of tracked corners where they determine
        it: BA from constant-velocity poses and constant disparities can settle in a wrong
        basin when moving objects cover much of the view.

        The first keyframe past the views the geometry places (those the first one's
        corners still reach) starts from constant velocity; later ones are placed one by
        one by the corners of the keyframe before, lifted at its constant starting
        disparity (constant velocity where that fails). Constant velocity over several
        keyframes is no start: hololens-000 from frame 45 (3 keyframes placed, 4
        extrapolated, the sideways motion reversing at the third) settled with the
        translation 90 degrees off, 0.34 m ATE on frames 45-105, and 0.019 m so placed.
        Over one keyframe it is the better start: placed by corners at a constant
        disparity, KITTI 06 from frame 4 went 1.6 -> 4.8-9.7 m and hololens 135-195 0.19 ->
        0.50-0.77 m (BENCHMARKS.md, seventeenth session).
        """
        chain, self._warmup_chain = self._warmup_chain, None
        if self.locator is None or chain is None or len(chain.views) != len(self.store):
            return
        geo = self.locator.initialize(chain)
        if geo is None:
            log.debug("warm-up: corners do not determine the two-view geometry")
            return
        store, m = self.store, len(geo.w2c)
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
                poses[k] = se3_mul(_relative_pose(*rel).to(poses.dtype), poses[k - 1])
                self.counts["warmup_placed_by_corners"] = self.counts.get(
                    "warmup_placed_by_corners", 0) + 1
        store.poses, store.disps = poses, disps
        self.counts["warmup_from_corners"] = m

    def _frontend_step(self):
        cfg = self.cfg
        t = len(self.store) - 1
        lo = max(0, t - cfg.window)
        old = (torch.minimum(self.graph.ii, self.graph.jj) < lo) & (self.graph.age > cfg.max_age)
        self.graph.keep(~old)
        new = proximity_edges(self.store.poses, self.store.disps, self.K8, range(t, t + 1),
                              range(lo, t + 1), cfg.radius, cfg.nms, cfg.frontend_thresh,
                              cfg.beta, cfg.max_factors, self._existing())
        self._add_edges(new)
        # Locate the new keyframe first against the older ones, whose disparities are
        # settled (a PnP-like start), then refine everything in the window.
        self._rounds(cfg.iters_locate, t0=t, select=self.graph.jj == t, motion_only=True)
        # Edges to keyframes older than the window age out, so without this the window
        # would hold no fixed pose and its pose, scale included, would drift freely.
        oldest = int(torch.minimum(self.graph.ii, self.graph.jj).min())
        t0 = min(t, max(1, t - cfg.window, oldest + cfg.fixed_poses))
        self._rounds(cfg.iters_new, t0=t0)
        if t >= 3:
            # With the new keyframe in place, the previous one may go if it adds nothing to
            # the one before it.
            d = frame_distance(self.store.poses, self.store.disps, self.K8,
                               torch.tensor([t - 2]), torch.tensor([t - 1]), cfg.beta)
            if float(d) < cfg.keyframe_thresh:
                self._forget_keyframe(t - 1)
                self.counts["keyframes_removed"] += 1
                return
        self._rounds(cfg.iters_new, t0=t0)

    # ------------------------------------------------------------------ graph
    def _existing(self) -> set[tuple[int, int]]:
        return set(zip(self.graph.ii.tolist(), self.graph.jj.tolist()))

    def _edge_states(self, pairs: list[tuple[int, int]]):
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

    def _add_edges(self, pairs: list[tuple[int, int]]):
        pairs = [p for p in pairs if p[0] != p[1]]
        if not pairs:
            return
        op, mk = self._edge_states(pairs)
        self.graph.add(torch.tensor([p[0] for p in pairs]), torch.tensor([p[1] for p in pairs]), op, mk)

    def _cache_pairs(self, pairs: list[tuple[int, int]], op: dict, mk: dict):
        """Store each edge's operator and masker state under its frames' input indices.
        Each entry is its own copy: a view would keep the whole batch it came from alive
        for as long as any one of its edges stays in the cache."""
        fidx = self.store.frame_index
        for k, (i, j) in enumerate(pairs):
            self.pair_state[(fidx[i], fidx[j])] = ({a: v[k].clone() for a, v in op.items()},
                                                  {a: v[k].clone() for a, v in mk.items()})

    def _remember(self, ii: Tensor, jj: Tensor, op: dict, mk: dict):
        self._cache_pairs(list(zip(ii.tolist(), jj.tolist())), op, mk)

    def _forget_keyframe(self, k: int):
        """Remove keyframe k (store position) with its edges and everything cached for it."""
        f = self.store.frame_index[k]
        self.graph.remove_keyframe(k)
        self._keypoints.pop(f, None)
        self.pair_state = {p: s for p, s in self.pair_state.items() if f not in p}
        self.store.remove(k)

    # ------------------------------------------------------------------ optimisation
    def _iterate(self, ii: Tensor, jj: Tensor, op: dict, mk: dict, t0: int, ba: BAConfig,
                 use_prior: bool, motion_only: bool = False):
        """One operator update + motion masks + BA over the frames the edges touch.
        Returns the new operator state, the masks [E, h, w] and the update."""
        store = self.store
        with self._timer("operator"):
            proj = projective_transform(store.poses, store.disps, self.K8, ii, jj)
            fi, fj = store.edge_features(ii), store.edge_features(jj)
            upd, op = self.operator.update(fi, fj, op, proj.coords, proj.valid)
            if self.cfg.use_masks:
                masks = self.masker.mask(fi, fj, mk, upd, proj.coords, proj.valid)
            else:
                masks = torch.ones_like(upd.weight[..., 0])
        with self._timer("ba"):
            frames, local = torch.unique(torch.cat([ii, jj]), return_inverse=True)
            li, lj = local[: ii.numel()], local[ii.numel():]
            nl = frames.numel()
            eta = torch.zeros(nl, self.h, self.w).index_add(0, li, upd.damping)
            cnt = torch.zeros(nl).index_add(0, li, torch.ones(li.numel()))
            eta = torch.where(cnt[:, None, None] > 0, eta / cnt.clamp(min=1)[:, None, None],
                              torch.ones_like(eta))
            prior = store.prior[frames] if use_prior and bool((store.prior[frames] > 0).any()) else None
            weight = upd.weight * self.masker.ba_weight(masks)[..., None]
            poses, disps = bundle_adjust(store.poses[frames], store.disps[frames], self.K8,
                                         upd.target, weight, eta, li, lj,
                                         t0=int((frames < t0).sum()), prior=prior,
                                         motion_only=motion_only, config=ba)
            store.poses = store.poses.index_copy(0, frames, poses)
            store.disps = store.disps.index_copy(0, frames, disps)
        return op, masks, upd

    def _rounds(self, iters: int, t0: int, ba: BAConfig | None = None, use_prior: bool = True,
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
            op, masks, _ = self._iterate(ii, jj, op, mk, t0, ba or self.cfg.frontend_ba,
                                         use_prior, motion_only)
        for k in g.state:
            g.state[k][sel] = op[k]
        g.age[sel] += iters
        self._remember(ii, jj, op, mk)
        return masks

    def _close_loops(self):
        """Edges between active and past keyframes that the current estimate says overlap
        (or their keypoints recognise) and the flow confirms; they join the final global BA
        (see :meth:`_global_ba`)."""
        cfg = self.cfg
        n = len(self.store)
        lo = max(0, n - cfg.window)
        fidx = self.store.frame_index
        cand = [(i, j) for i in range(lo, n) for j in range(0, lo) if i - j >= cfg.loop_min_gap
                and (fidx[i], fidx[j]) not in self.loop_pairs]
        if not cand:
            return
        with self._timer("loop_closure"):
            ii = torch.tensor([c[0] for c in cand])
            jj = torch.tensor([c[1] for c in cand])
            dist = frame_distance(self.store.poses, self.store.disps, self.K8, ii, jj, cfg.beta)
            chosen: list[tuple[int, int]] = []
            for k in torch.argsort(dist).tolist():
                if float(dist[k]) > cfg.loop_thresh or len(chosen) >= 8:
                    break
                i, j = cand[k]
                if any(abs(i - a) <= cfg.loop_nms and abs(j - b) <= cfg.loop_nms for a, b in chosen):
                    continue
                chosen.append((i, j))
            if not chosen:
                return
            pairs = [p for c in chosen for p in (c, c[::-1])]
            op, mk = self._edge_states(pairs)
            li = torch.tensor([p[0] for p in pairs])
            lj = torch.tensor([p[1] for p in pairs])
            # One update gives the flows, started from where the keypoints say the active
            # end is (the drifted poses put it too far off for dense flow to recover);
            # keep pairs whose flow is confident both ways.
            coords, valid, relocated = self._loop_start(chosen)
            upd, op = self.operator.update(self.store.edge_features(li), self.store.edge_features(lj),
                                           op, coords, valid)
            conf = upd.weight.mean((1, 2, 3)).reshape(-1, 2).min(-1).values
            need = [cfg.loop_min_confidence_relocated if r else cfg.loop_min_confidence
                    for r in relocated]
            accept = [float(conf[k]) >= need[k] for k in range(len(chosen))]
            # Flows found from a keypoint placement must outlast the drifted poses.
            op = self.operator.anchor(op, torch.tensor([a and r for a, r in zip(accept, relocated)
                                                        for _ in range(2)]))
            self._remember(li, lj, op, mk)
            good = [c for c, a in zip(chosen, accept) if a]
            if not good:
                return
            for i, j in good:
                self.loop_pairs.add((fidx[i], fidx[j]))
                self.loop_pairs.add((fidx[j], fidx[i]))
            self.counts["loop_edges"] += 2 * len(good)
            self.counts["loop_closures"] += 1

    def _loop_start(self, chosen: list[tuple[int, int]]) -> tuple[Tensor, Tensor, list[bool]]:
        """Induced coordinates [2C, h, w, 2] and validity of the edges (i, j), (j, i) of each
        loop pair (active i, past j), with i placed by :meth:`KeyframeLocator.relocate`
        against j where its keypoints match, else at its current pose; and whether it was."""
        store, fidx = self.store, self.store.frame_index
        coords, valid, relocated = [], [], []
        for i, j in chosen:
            poses = store.poses
            kp_i, kp_j = self._keypoints.get(fidx[i]), self._keypoints.get(fidx[j])
            rel = None
            if self.locator is not None and kp_i is not None and kp_j is not None:
                with self._timer("relocate"):
                    rel = self.locator.relocate(kp_j, store.disps[j].numpy(), kp_i)
            if rel is not None:
                placed = se3_mul(_relative_pose(*rel).to(poses.dtype), poses[j])
                poses = poses.index_copy(0, torch.tensor([i]), placed[None])
                self.counts["loop_relocated"] = self.counts.get("loop_relocated", 0) + 1
            proj = projective_transform(poses, store.disps, self.K8, torch.tensor([i, j]),
                                        torch.tensor([j, i]))
            coords.append(proj.coords)
            valid.append(proj.valid)
            relocated.append(rel is not None)
        return torch.cat(coords), torch.cat(valid), relocated

    def _optimise_pairs(self, pairs, iters, t0, ba, use_prior):
        """Rounds over an ad-hoc graph of position pairs; poses before t0 are fixed."""
        pairs = sorted(set(pairs))
        op, mk = self._edge_states(pairs)
        ii = torch.tensor([p[0] for p in pairs])
        jj = torch.tensor([p[1] for p in pairs])
        masks = None
        for _ in range(iters):
            op, masks, _ = self._iterate(ii, jj, op, mk, t0, ba, use_prior)
        self._remember(ii, jj, op, mk)
        return ii, jj, masks

    def _global_ba(self, iters: int, use_prior: bool, with_loops: bool = False):
        """BA over all keyframes: proximity edges, the frontend's edges and, in the final
        one (``with_loops``), the loop edges. Measured on hololens-000 (one run each, the
        same frontend): loop edges in the final global BA only, ATE 0.40 -> 0.30 m; also in
        the periodic ones, 0.48 m; with a global BA right after each closure, 0.71 m. Their
        flows are weak (confidence 0.05-0.3) and their corrections large, which the
        frontend's few rounds per global BA do not absorb."""
        cfg = self.cfg
        n = len(self.store)
        if n < 2:
            return
        with self._timer("global_ba"):
            pairs = proximity_edges(self.store.poses, self.store.disps, self.K8, range(n), range(n),
                                    cfg.backend_radius, cfg.backend_nms, cfg.backend_thresh,
                                    cfg.beta, 10 * n, set())
            pos = {f: k for k, f in enumerate(self.store.frame_index)}
            if with_loops:
                pairs += [(pos[a], pos[b]) for a, b in self.loop_pairs if a in pos and b in pos]
            pairs += list(self._existing())
            self.global_edges = self._optimise_pairs(pairs, iters, t0=1, ba=self._backend_ba(),
                                                     use_prior=use_prior)
        self.counts["global_ba"] += 1

    def _backend_ba(self) -> BAConfig:
        """The global BAs' step: ``backend_ba``, with less disparity damping for a camera
        that travels forward (``TrackerConfig.forward_damping_scale``)."""
        cfg = self.cfg
        if cfg.forward_damping_scale is None:
            return cfg.backend_ba
        angle = travel_angle(self.store.poses)
        if angle is None or angle >= cfg.forward_max_angle:
            return cfg.backend_ba
        if "global_ba_forward" not in self.counts:
            log.info("the camera travels along its optical axis (median %.1f degrees off): the "
                     "global BAs use %g of the disparity damping", angle, cfg.forward_damping_scale)
        self.counts["global_ba_forward"] = self.counts.get("global_ba_forward", 0) + 1
        return replace(cfg.backend_ba,
                       damping_scale=cfg.backend_ba.damping_scale * cfg.forward_damping_scale)

    # ------------------------------------------------------------------ output
    def _result(self, c2w_all, static_all) -> TrackResult:
        store = self.store
        fidx = np.array([f for f, _ in self.frames])
        ts = np.array([t for _, t in self.frames])
        order = np.argsort(fidx, kind="stable")
        pos = {f: k for k, f in enumerate(fidx[order])}
        kf_pos = np.array([pos[f] for f in store.frame_index], dtype=np.int64)
        if self.global_edges is not None and self.global_edges[2] is not None:
            ii, jj, masks = self.global_edges
        else:
            ii = jj = torch.zeros(0, dtype=torch.long)
            masks = torch.zeros(0, self.h, self.w)
        blur = self._blur_report(order, fidx[order])
        return TrackResult(
            c2w=c2w_all[order], frame_indices=fidx[order], timestamps=ts[order],
            keyframe_positions=kf_pos, keyframe_disps=store.disps.numpy().copy(),
            static_prob=static_all.reordered(order), edge_ii=ii.numpy(), edge_jj=jj.numpy(),
            edge_masks=masks.numpy().astype(np.float16), counts=dict(self.counts),
            timings=dict(self.timings), **blur)

    def _blur_report(self, order: np.ndarray, frame_indices: np.ndarray) -> dict:
        """Sharpness [N] and the blurred stretches, in input order, with a warning when
        they make up a noticeable part of the video."""
        sharp = np.asarray(self.sharpness, dtype=np.float64)[order]
        flags = blurred_frames(sharp, self.cfg.blur_ratio, self.cfg.blur_window)
        runs = frame_runs(flags, frame_indices)
        self.counts["blurred_frames"] = int(flags.sum())
        if len(flags) and flags.mean() >= self.cfg.blur_warn_fraction:
            longest = sorted(sorted(runs, key=lambda r: r[0] - r[1])[:5])
            shown = ", ".join(f"{a}-{b}" if b > a else f"{a}" for a, b in longest)
            log.warning("%d of %d frames are motion-blurred (sharpness under %.2g of the frames "
                        "around them), in %d stretches that run.json lists; the longest: frames "
                        "%s. The flow is least reliable there: expect the poses' scale to drift "
                        "across them.", int(flags.sum()), len(flags), self.cfg.blur_ratio,
                        len(runs), shown)
        return {"sharpness": sharp.astype(np.float32), "blurred_runs": runs}

    class _Timer:
        def __init__(self, timings, name):
            self.timings, self.name = timings, name

        def __enter__(self):
            self.t = time.perf_counter()

        def __exit__(self, *exc):
            self.timings[self.name] = self.timings.get(self.name, 0.0) + time.perf_counter() - self.t

    def _timer(self, name):
        return Tracker._Timer(self.timings, name)
