"""Multi-view stereo of a video's depth frames, with a confidence, a fill and refined masks.

:func:`video_mvs` runs :func:`videodepth.mvs.plane_sweep` on every reference frame (the
frames that get depth) with the source views that :func:`videodepth.mvs.select_sources`
picked among all tracked frames, then:

- **confidence** from geometric consistency with the neighbouring reference frames' depth
  (COLMAP's geometric filter): a pixel's point is projected into neighbour j, j's depth
  there is back-projected and projected into the reference again; the neighbour agrees
  when the round trip lands within ``px_tol`` pixels and ``rel_tol`` of the depth. The
  confidence is ``min(1, agreeing / min_agree)`` times a photometric factor (the matching
  cost under ``max_cost``);
- **fill**: where the confidence is low the disparity is propagated from the trusted
  pixels along the image's regions (:func:`videodepth.mvs_fill.propagate_disparity`, an
  edge-aware thin plate; robust: one reweighting drops trusted pixels that disagree with
  the fit), clamped to the sweep's range; far from trusted pixels it falls back to the BA
  disparity corrected by the log-ratio of stereo to BA on the confident pixels, spread by
  normalised box filters from fine to coarse (so a confident neighbourhood decides, else
  the frame's median ratio);
- **refined static probability**: a pixel whose stereo depth the static reconstruction of
  at least ``static_min_agree`` neighbours confirms, with a good photometric match, or
  whose colour the sources warped by the filled static depth reproduce, is static
  whatever the flow said; all other pixels keep the pose stage's probability.

Conventions as in :mod:`videodepth.mvs`; all maps of the outputs are at the MVS resolution
(that of the given frames).
"""

from __future__ import annotations

import resource
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from wildpose.errors import InputError

from .mvs import MVSConfig, box_mean, disparity_range, photometric_residual, plane_sweep
from .mvs_fill import PropagationConfig, propagate_disparity

__all__ = ["MVSVideoConfig", "MVSVideoResult", "video_mvs", "geometric_agreement", "fill_disparity",
           "robust_fill"]


@dataclass
class MVSVideoConfig:
    """Settings of :func:`video_mvs`.

    Attributes:
        sweep: the per-frame stereo (:class:`~videodepth.mvs.MVSConfig`).
        neighbours: offsets, among the reference frames, of the frames whose depth checks a
            reference's depth.
        px_tol, rel_tol: a neighbour agrees when the round trip lands within ``px_tol``
            pixels and the depths differ by less than ``rel_tol`` (relative).
        min_agree: agreeing neighbours for full confidence.
        max_cost: matching cost (``1 - ZNCC``) at which the photometric factor of the
            confidence reaches 0 (it is 1 at cost 0, linear in between).
        keep_cost, keep_weight: the fill trusts the stereo's disparity also without
            geometric agreement, with weight ``keep_weight * (1 - cost / keep_cost)`` (a
            distinct match on a static pixel is better than an interpolated one), inside
            the sweep's range only.
        propagation: the edge-aware fill (:class:`~videodepth.mvs_fill.PropagationConfig`).
        robust_rounds, robust_tol: refits of the fill, each dividing a trusted pixel's
            weight by ``1 + (log(stereo / fit) / robust_tol)^2`` (isolated wrong matches
            stop pulling their neighbourhood).
        fill_radii: radii (pixels) of the normalised box filters that spread the
            stereo-to-BA correction into the fallback of the fill, fine to coarse.
        fill_support: a radius is used where the confident weight in its window is at
            least this fraction.
        static_min_agree, static_max_cost: a pixel is refined to static when at least this
            many neighbours agree and its matching cost is at most this ...
        static_max_residual: ... or when the filled static depth warps at least
            ``min(best_k, sources)`` (and 2) sources onto it with a window-mean grey
            difference (after one exposure gain per source) of at most this
            (:func:`~videodepth.mvs.photometric_residual`); only the sources' static
            pixels count, except where the reference is flat ...
        flat_std: ... (grey standard deviation of its window under this; 0 = off: it
            also lets flat parts of moving objects pass).
    """

    sweep: MVSConfig = field(default_factory=MVSConfig)
    neighbours: tuple[int, ...] = (-2, -1, 1, 2)
    px_tol: float = 2.0
    rel_tol: float = 0.05
    min_agree: int = 1
    max_cost: float = 0.6
    keep_cost: float = 0.5
    keep_weight: float = 0.3
    propagation: PropagationConfig = field(default_factory=PropagationConfig)
    robust_rounds: int = 1
    robust_tol: float = 0.1
    fill_radii: tuple[int, ...] = (4, 16, 64)
    fill_support: float = 0.1
    static_min_agree: int = 2
    static_max_cost: float = 0.3
    static_max_residual: float = 0.03
    flat_std: float = 0.0

    def __post_init__(self) -> None:
        if self.min_agree < 1 or self.static_min_agree < 1:
            raise InputError("min_agree and static_min_agree must be >= 1")
        if min(self.px_tol, self.rel_tol, self.max_cost, self.keep_cost) <= 0:
            raise InputError("px_tol, rel_tol, max_cost and keep_cost must be > 0")
        if not 0 <= self.keep_weight <= 1 or self.robust_rounds < 0 or self.robust_tol <= 0:
            raise InputError("fill needs 0 <= keep_weight <= 1, robust_rounds >= 0, robust_tol > 0")


@dataclass
class MVSVideoResult:
    """Output of :func:`video_mvs` (numpy, ``[M, h, w]`` float32 at the frames' resolution).

    Attributes:
        disparity: filled disparity (> 0 everywhere), the depth stage's start.
        raw: the stereo's own disparity before the fill.
        confidence: in [0, 1], geometric and photometric agreement of ``raw``.
        static_prob: refined static probability (1 = static).
        cost: matching cost of ``raw`` (``1 - ZNCC``, lower is better).
        sources: per reference frame, the tracked positions of its source views.
        stats: timings (``mvs_s_per_frame`` among them), peak memory, coverage.
    """

    disparity: np.ndarray
    raw: np.ndarray
    confidence: np.ndarray
    static_prob: np.ndarray
    cost: np.ndarray
    sources: list
    stats: dict


def _rays(h: int, w: int, K, dev) -> Tensor:
    fx, fy, cx, cy = (float(k) for k in K)
    v, u = torch.meshgrid(torch.arange(h, device=dev, dtype=torch.float32),
                          torch.arange(w, device=dev, dtype=torch.float32), indexing="ij")
    return torch.stack([(u - cx) / fx, (v - cy) / fy, torch.ones_like(u)], 0)  # [3, h, w]


def _project(disp: Tensor, rays: Tensor, T: Tensor, K) -> tuple[Tensor, Tensor, Tensor]:
    # Pixels (u, v) and depth z in the camera T maps into, of the points rays / disp.
    fx, fy, cx, cy = (float(k) for k in K)
    pts = rays / disp.clamp_min(1e-9)
    q = torch.einsum("ab,bhw->ahw", T[:3, :3], pts) + T[:3, 3, None, None]
    z = q[2]
    zc = z.clamp_min(1e-9)
    return fx * q[0] / zc + cx, fy * q[1] / zc + cy, z


def _sample(img: Tensor, u: Tensor, v: Tensor) -> Tensor:
    # Nearest sample of img [h, w] at (u, v); 0 outside.
    h, w = img.shape
    ui, vi = u.round().long(), v.round().long()
    inside = (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h)
    out = img[vi.clamp(0, h - 1), ui.clamp(0, w - 1)]
    return torch.where(inside, out, torch.zeros_like(out))


def geometric_agreement(disp: Tensor, c2w: Tensor, K, neighbours, px_tol: float,
                        rel_tol: float) -> tuple[Tensor, Tensor]:
    """Round-trip consistency of every frame's disparity with its neighbours'.

    Args:
        disp: ``[M, h, w]`` disparity (> 0); c2w: ``[M, 4, 4]``; K: ``[4]``.
        neighbours: offsets among the M frames.
    Returns:
        ``[M, h, w]`` agreeing neighbours and neighbours that see the pixel (counts).
    """
    m, h, w = disp.shape
    dev = disp.device
    rays = _rays(h, w, K, dev)
    c2w = c2w.to(device=dev, dtype=torch.float32)
    w2c = torch.linalg.inv(c2w)
    v, u = torch.meshgrid(torch.arange(h, device=dev, dtype=torch.float32),
                          torch.arange(w, device=dev, dtype=torch.float32), indexing="ij")
    agree = torch.zeros(m, h, w, device=dev)
    seen = torch.zeros(m, h, w, device=dev)
    for i in range(m):
        for off in neighbours:
            j = i + off
            if not 0 <= j < m:
                continue
            uj, vj, zj = _project(disp[i], rays, w2c[j] @ c2w[i], K)
            dj = _sample(disp[j], uj, vj)
            ok = (zj > 0) & (dj > 0)
            fx, fy, cx, cy = (float(k) for k in K)
            back = torch.stack([(uj - cx) / fx, (vj - cy) / fy, torch.ones_like(uj)], 0)
            ub, vb, zb = _project(torch.where(ok, dj, torch.ones_like(dj)), back, w2c[i] @ c2w[j], K)
            err = torch.hypot(ub - u, vb - v)
            rel = (zb * disp[i] - 1).abs()
            seen[i] += ok.float()
            agree[i] += (ok & (err < px_tol) & (rel < rel_tol)).float()
    return agree, seen


def fill_disparity(raw: Tensor, conf: Tensor, ba: Tensor, cfg: MVSVideoConfig) -> Tensor:
    """Disparity ``[h, w]``: the stereo's ``raw`` with weight ``conf``, the rest from the BA
    disparity ``ba`` corrected by the stereo's log-ratio to it on the confident pixels
    nearby (the fallback of :func:`robust_fill`)."""
    w = conf.clamp(0, 1)
    ratio = torch.log(raw.clamp_min(1e-9)) - torch.log(ba.clamp_min(1e-9))
    if float(w.sum()) < 1:
        corr = torch.zeros_like(ba)
    else:
        ok = w > 0
        med = ratio[ok].median()
        corr = torch.full_like(ba, float(med))
        dev = (ratio - med) * w
        for r in sorted(cfg.fill_radii, reverse=True):  # coarse first, finer overrides
            sw = box_mean(w, r)
            spread = box_mean(dev, r) / sw.clamp_min(1e-6)
            corr = torch.where(sw >= cfg.fill_support, med + spread, corr)
    filled = torch.log(ba.clamp_min(1e-9)) + corr
    return torch.exp(w * torch.log(raw.clamp_min(1e-9)) + (1 - w) * filled)


def robust_fill(guide: Tensor, raw: Tensor, trust: Tensor, fallback: Tensor, bounds: Tensor,
                cfg: MVSVideoConfig) -> Tensor:
    """Dense disparity ``[M, h, w]``: the edge-aware fill of the stereo's ``raw`` with
    per-pixel ``trust`` (``[M, h, w]`` in [0, 1]) over the ``fallback``, refitted
    ``robust_rounds`` times with the trust of pixels far from the fit reduced, and clamped
    to each frame's ``bounds`` (``[M, 2]``: far, near disparity)."""
    far, near = bounds[:, 0, None, None], bounds[:, 1, None, None]
    trust = trust * ((raw >= far) & (raw <= near))
    fit = propagate_disparity(guide, raw, trust, fallback, cfg.propagation)
    log_raw = torch.log(raw.clamp_min(1e-12))
    for _ in range(cfg.robust_rounds):
        resid = (log_raw - torch.log(fit.clamp_min(1e-12))) / cfg.robust_tol
        fit = propagate_disparity(guide, raw, trust / (1 + resid * resid), fallback, cfg.propagation)
    return torch.minimum(torch.maximum(fit, far), near)


def _grey(frame: np.ndarray, dev) -> Tensor:
    return torch.from_numpy(np.ascontiguousarray(frame.mean(-1, dtype=np.float32) / 255.0)).to(dev)


def _resize(maps: np.ndarray, size: tuple[int, int], dev) -> Tensor:
    t = torch.from_numpy(np.ascontiguousarray(np.asarray(maps, np.float32)))[:, None].to(dev)
    return F.interpolate(t, size=size, mode="bilinear", align_corners=False)[:, 0]


@torch.no_grad()
def video_mvs(frames: np.ndarray, frame_positions: np.ndarray, c2w: np.ndarray, refs: np.ndarray,
              sources: list, intrinsics, ba_disp: np.ndarray, static_prob: np.ndarray,
              config: MVSVideoConfig | None = None,
              progress: Callable[[int], None] | None = None) -> MVSVideoResult:
    """Multi-view stereo of the reference frames of a tracked video.

    Args:
        frames: ``[F, h, w, 3]`` uint8 RGB of the tracked frames at ``frame_positions``
            (``[F]``, positions 0..N-1); must include every reference and source frame.
        c2w: ``[N, 4, 4]`` poses of all tracked frames.
        refs: ``[M]`` positions of the reference frames; sources: ``M`` arrays of positions
            (:func:`~videodepth.mvs.select_sources`).
        intrinsics: ``[4]`` of the ``h x w`` frames.
        ba_disp: ``[M, h', w']`` BA disparity of the references (any resolution, > 0):
            the hypotheses' range and the fill.
        static_prob: ``[F, h'', w'']`` static probability of the frames (any resolution).
        config: :class:`MVSVideoConfig`; progress: called with 1 per finished frame.
    Returns:
        :class:`MVSVideoResult`.
    """
    cfg = config or MVSVideoConfig()
    sc = cfg.sweep
    dev = torch.device(sc.device) if sc.device else torch.device("cpu")
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise InputError(f"frames must be [F, h, w, 3] uint8, got {frames.shape} {frames.dtype}")
    slot = {int(p): k for k, p in enumerate(np.asarray(frame_positions).tolist())}
    refs = np.asarray(refs, np.int64)
    missing = [int(p) for p in np.concatenate([refs, *sources]).tolist() if int(p) not in slot]
    if missing:
        raise InputError(f"video_mvs lacks the frames of positions {sorted(set(missing))[:5]}")
    if len(sources) != len(refs) or len(ba_disp) != len(refs) or len(static_prob) != len(frames):
        raise InputError("video_mvs: refs, sources, ba_disp and static_prob disagree in length")
    m, (h, w) = len(refs), frames.shape[1:3]
    K = torch.tensor(np.asarray(intrinsics, np.float64), dtype=torch.float64)
    c2w_t = torch.as_tensor(np.asarray(c2w, np.float64))
    t0 = time.perf_counter()
    raw = torch.zeros(m, h, w, device=dev)
    cost = torch.ones(m, h, w, device=dev)
    ba = _resize(ba_disp, (h, w), dev).clamp_min(1e-9)
    sweep_s = 0.0
    bounds = torch.zeros(m, 2, device=dev)
    for k, i in enumerate(refs.tolist()):
        src = np.asarray(sources[k], np.int64)
        near, far = disparity_range(ba_disp[k], sc)
        bounds[k, 0], bounds[k, 1] = far, near
        ts = time.perf_counter()
        if len(src):
            idx = [slot[int(j)] for j in src]
            rel = torch.linalg.inv(c2w_t[src]) @ c2w_t[i]
            res = plane_sweep(_grey(frames[slot[i]], dev),
                              torch.stack([_grey(frames[j], dev) for j in idx]),
                              _resize(static_prob[idx], (h, w), dev), rel, K, near, far, sc)
            raw[k], cost[k] = res.disparity, res.cost
            raw[k] = torch.where(res.views > 0, raw[k], ba[k])
            cost[k] = torch.where(res.views > 0, cost[k], torch.full_like(cost[k], 2.0))
            del res
        else:
            raw[k] = ba[k]
            cost[k] = 2.0
        sweep_s += time.perf_counter() - ts
        if progress:
            progress(1)
    tc = time.perf_counter()
    agree, seen = geometric_agreement(raw, c2w_t[refs], K.tolist(), cfg.neighbours, cfg.px_tol,
                                      cfg.rel_tol)
    photo = (1 - cost / cfg.max_cost).clamp(0, 1)
    conf = (agree / cfg.min_agree).clamp(max=1) * photo
    static_in = _resize(static_prob[[slot[i] for i in refs.tolist()]], (h, w), dev).clamp(0, 1)
    confirmed = (agree >= cfg.static_min_agree) & (cost <= cfg.static_max_cost)
    # A moving pixel's depth is not the static scene's: it neither counts nor seeds the fill.
    conf = torch.where(confirmed | (static_in >= sc.moving_threshold), conf, torch.zeros_like(conf))
    keep = torch.where(confirmed | (static_in >= sc.moving_threshold), (1 - cost / cfg.keep_cost).clamp(0, 1),
                       torch.zeros_like(cost))
    fallback = torch.stack([fill_disparity(raw[k], conf[k], ba[k], cfg) for k in range(m)])
    guide = torch.stack([_grey(frames[slot[i]], dev) for i in refs.tolist()])
    filled = robust_fill(guide, raw, torch.maximum(conf, cfg.keep_weight * keep), fallback, bounds, cfg)
    # The filled static scene explains a pixel's colour in the sources: static too. On
    # textured pixels only the sources' static pixels count (a slow textured object would
    # match itself); on flat ones, where the flow fails and false alarms repeat in the
    # neighbouring frames, all count (with flat_std > 0).
    for k, i in enumerate(refs.tolist()):
        src = np.asarray(sources[k], np.int64)
        views = max(2, min(sc.best_k, len(src)))
        if len(src) < views:
            continue
        idx = [slot[int(j)] for j in src]
        ref_k, srcs_k = _grey(frames[slot[i]], dev), torch.stack([_grey(frames[j], dev) for j in idx])
        rel_k = torch.linalg.inv(c2w_t[src]) @ c2w_t[i]
        mu = box_mean(ref_k, sc.ncc_radius)
        flat = (box_mean(ref_k * ref_k, sc.ncc_radius) - mu * mu) < cfg.flat_std ** 2
        passes = [(_resize(static_prob[idx], (h, w), dev), None)]
        if cfg.flat_std > 0:
            passes.append((torch.ones(len(idx), h, w, device=dev), flat))
        for masks, where in passes:
            resid, seen_by = photometric_residual(ref_k, srcs_k, masks, rel_k, K.tolist(), filled[k], sc)
            ok = (resid <= cfg.static_max_residual) & (seen_by >= views)
            confirmed[k] |= ok if where is None else ok & where
    static_out = torch.where(confirmed, torch.ones_like(static_in), static_in)
    check_s = time.perf_counter() - tc
    total = time.perf_counter() - t0
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    stats = {"frames": m, "size": [h, w], "sweep_s": sweep_s, "consistency_fill_s": check_s,
             "mvs_s": total, "mvs_s_per_frame": total / max(m, 1),
             "sources_per_frame": float(np.mean([len(s) for s in sources])) if m else 0.0,
             "confident_fraction": float((conf > 0.5).float().mean()),
             "seen_by_neighbours": float((seen > 0).float().mean()),
             "refined_to_static": float((confirmed & (static_in < sc.moving_threshold)).float().mean()),
             "peak_rss_mb": peak_mb}
    if dev.type == "cuda":
        stats["peak_cuda_mb"] = torch.cuda.max_memory_allocated(dev) / 2**20
    return MVSVideoResult(disparity=filled.cpu().numpy(), raw=raw.cpu().numpy(),
                          confidence=conf.cpu().numpy(), static_prob=static_out.cpu().numpy(),
                          cost=cost.cpu().numpy(), sources=[np.asarray(s) for s in sources],
                          stats=stats)
