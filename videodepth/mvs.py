"""Multi-view stereo from the tracked video: a dense start and prior for the depth stage.

For every frame that gets depth (the *reference*), :func:`select_sources` picks source views
among all tracked frames from the poses and the BA's depth: enough baseline for parallax,
enough overlap, not motion-blurred. :func:`plane_sweep` then sweeps fronto-parallel planes
uniform in disparity over the range that the BA's disparity bounds, scores each with
zero-mean normalised cross-correlation (ZNCC, robust to exposure changes) against every
source, keeps the mean of the best k sources per pixel (robust to occlusion), smooths the
cost with a guided filter (edges of the reference image stay sharp), and takes the
winner with a parabolic refinement below the plane spacing.

Source pixels that the pose stage's static probability calls moving never enter the cost:
a source sample counts only when every pixel of its correlation window is static and
inside the image. Reference pixels called moving still get a depth, so that
:mod:`videodepth.mvs_confidence` can test whether the static reconstruction explains them.

Memory is bounded per frame: planes are processed in chunks of ``plane_chunk`` (one
``[sources, chunk, h, w]`` block at a time), and only the aggregated ``[planes, h, w]``
cost of the current reference frame is kept. The same code runs on CPU and GPU.

Conventions: images ``[h, w]`` grey float in [0, 1]; ``c2w [4, 4]`` camera-to-world
(OpenCV axes); intrinsics ``[4]`` = (fx, fy, cx, cy) of the ``h x w`` maps; disparity =
1 / depth in the poses' unit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from wildpose.errors import InputError

__all__ = ["MVSConfig", "SweepResult", "box_mean", "guided_filter", "select_sources", "plane_sweep",
           "disparity_range", "photometric_residual"]


@dataclass
class MVSConfig:
    """Settings of the multi-view stereo.

    Attributes:
        planes: depth hypotheses per reference frame, uniform in disparity.
        plane_chunk: hypotheses processed at once (bounds memory: about
            ``sources * plane_chunk * h * w * 7`` floats).
        sources: source views per reference frame at most.
        best_k: the cost of a hypothesis is the mean of its best ``best_k`` source costs
            (a source that is occluded or sees a reflection there does not count).
        search_radius: sources are searched among the tracked frames within this many
            frames of the reference.
        min_baseline, max_baseline, target_baseline: camera distance relative to the
            reference's median depth; candidates outside [min, max] are used only when too
            few lie inside; the score prefers baselines near the target (and overlap).
        min_gap: chosen sources are at least this many tracked frames apart (they add
            views, not copies).
        min_overlap: fraction of the reference's BA points that a source must see.
        max_angle_deg: largest angle between the reference's and a source's optical axes.
        ncc_radius: ZNCC window radius (window 2 r + 1).
        ncc_eps: variance floor of the ZNCC (grey in [0, 1]); flat windows score near 0
            instead of amplifying noise.
        moving_threshold: a source pixel is moving when its static probability is under this.
        range_percentiles: the disparity range is spanned by these percentiles of the BA
            disparity of the reference ...
        range_margin: ... widened by this factor at both ends (near / margin, far * margin).
        filter_radius, filter_eps: guided cost filter (radius in pixels, regulariser on the
            grey guide's variance); radius 0 turns it off.
        coarse_to_fine: sweep all planes at half resolution, then ``fine_planes``
            hypotheses within ``fine_span`` plane steps of the coarse winner at full
            resolution (about a third of the work of the full sweep).
        device: torch device; None = CPU.
    """

    planes: int = 64
    plane_chunk: int = 4
    sources: int = 6
    best_k: int = 3
    search_radius: int = 40
    min_baseline: float = 0.02
    max_baseline: float = 0.2
    target_baseline: float = 0.08
    min_gap: int = 2
    min_overlap: float = 0.4
    max_angle_deg: float = 45.0
    ncc_radius: int = 3
    ncc_eps: float = 1e-4
    moving_threshold: float = 0.5
    range_percentiles: tuple[float, float] = (1.0, 99.0)
    range_margin: float = 1.5
    filter_radius: int = 12
    filter_eps: float = 1e-3
    coarse_to_fine: bool = True
    fine_planes: int = 7
    fine_span: float = 1.5
    device: str | None = None

    def __post_init__(self) -> None:
        if self.planes < 3 or self.plane_chunk < 1:
            raise InputError(f"MVS needs planes >= 3 and plane_chunk >= 1, got {self.planes}, "
                             f"{self.plane_chunk}")
        if self.sources < 1 or not 1 <= self.best_k <= self.sources:
            raise InputError(f"MVS needs 1 <= best_k <= sources, got {self.best_k}, {self.sources}")
        if not 0 < self.min_baseline <= self.target_baseline <= self.max_baseline:
            raise InputError("MVS baselines must satisfy 0 < min <= target <= max")
        if self.range_margin < 1:
            raise InputError(f"range_margin must be >= 1, got {self.range_margin}")


@dataclass
class SweepResult:
    """One reference frame's stereo (tensors at the reference's ``h x w``).

    Attributes:
        disparity: ``[h, w]`` winning disparity (refined below the plane spacing).
        cost: ``[h, w]`` its filtered cost, ``1 - ZNCC`` in [0, 2] (lower is better).
        views: ``[h, w]`` number of sources with a valid sample at the winner.
    """

    disparity: Tensor
    cost: Tensor
    views: Tensor


# ----------------------------------------------------------------------------- filters
def box_mean(x: Tensor, r: int) -> Tensor:
    """Mean over the ``(2 r + 1)^2`` window (cut at the borders) of the last two dims of
    ``x``, in O(1) per pixel (cumulative sums of the zero-padded map)."""
    if r <= 0:
        return x
    h, w = x.shape[-2:]
    k = 2 * r + 1
    c = torch.cumsum(F.pad(x, (r + 1, r)), -1)
    x = c[..., k:] - c[..., :-k]
    c = torch.cumsum(F.pad(x, (0, 0, r + 1, r)), -2)
    x = c[..., k:, :] - c[..., :-k, :]
    idx = torch.arange(max(h, w), device=x.device)
    cnt_w = ((idx[:w] + r + 1).clamp(max=w) - (idx[:w] - r).clamp(min=0)).to(x.dtype)
    cnt_h = ((idx[:h] + r + 1).clamp(max=h) - (idx[:h] - r).clamp(min=0)).to(x.dtype)
    return x / (cnt_h[:, None] * cnt_w[None, :])


def guided_filter(guide: Tensor, p: Tensor, r: int, eps: float) -> Tensor:
    """He et al.'s guided filter of ``p [..., h, w]`` with the grey guide ``[h, w]``: an
    edge-preserving smoothing whose output follows the guide's edges."""
    if r <= 0:
        return p
    mean_i = box_mean(guide, r)
    var_i = box_mean(guide * guide, r) - mean_i * mean_i
    mean_p = box_mean(p, r)
    a = (box_mean(guide * p, r) - mean_i * mean_p) / (var_i + eps)
    b = mean_p - a * mean_i
    return box_mean(a, r) * guide + box_mean(b, r)


# ----------------------------------------------------------------------------- sources
def disparity_range(ba_disp: np.ndarray, cfg: MVSConfig) -> tuple[float, float]:
    """(near, far) disparity bounds of one reference frame from its BA disparity (> 0)."""
    d = np.asarray(ba_disp, np.float64)
    d = d[np.isfinite(d) & (d > 0)]
    if d.size == 0:
        raise InputError("the BA disparity of a reference frame has no positive value")
    lo, hi = np.percentile(d, cfg.range_percentiles)
    return float(hi * cfg.range_margin), float(lo / cfg.range_margin)


def select_sources(c2w: np.ndarray, refs: np.ndarray, ref_disp: np.ndarray, intrinsics,
                   blurred: np.ndarray | None, cfg: MVSConfig) -> list[np.ndarray]:
    """Source views of each reference frame among all tracked frames.

    Args:
        c2w: ``[N, 4, 4]`` poses of all tracked frames.
        refs: ``[M]`` positions (0..N-1) of the reference frames.
        ref_disp: ``[M, h, w]`` their BA disparity (any resolution; > 0 where known).
        intrinsics: ``[4]`` of the ``h x w`` maps.
        blurred: ``[N]`` bool, frames to avoid (motion blur); None = none.
    Returns:
        one ``[S]`` int array of source positions per reference (S <= ``cfg.sources``; empty
        when no other frame sees the reference's scene).
    """
    c2w = np.asarray(c2w, np.float64)
    n = len(c2w)
    _, h, w = ref_disp.shape
    fx, fy, cx, cy = np.asarray(intrinsics, np.float64)
    step = max(1, min(h, w) // 12)
    v, u = np.mgrid[0:h:step, 0:w:step]
    rays = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones(u.shape)], -1).reshape(-1, 3)
    w2c = np.linalg.inv(c2w)
    bad = np.zeros(n, bool) if blurred is None else np.asarray(blurred, bool)
    cos_max = np.cos(np.deg2rad(cfg.max_angle_deg))
    out = []
    for m, i in enumerate(np.asarray(refs, np.int64).tolist()):
        d = ref_disp[m, ::step, ::step].reshape(-1).astype(np.float64)
        ok = np.isfinite(d) & (d > 0)
        if not ok.any():
            out.append(np.zeros(0, np.int64))
            continue
        depth = float(np.median(1.0 / d[ok]))
        world = (rays[ok] / d[ok, None]) @ c2w[i, :3, :3].T + c2w[i, :3, 3]
        cand = np.array([j for j in range(max(0, i - cfg.search_radius),
                                          min(n, i + cfg.search_radius + 1)) if j != i], np.int64)
        if cand.size == 0:
            out.append(cand)
            continue
        base = np.linalg.norm(c2w[cand, :3, 3] - c2w[i, :3, 3], axis=1) / depth
        axis_cos = np.einsum("k,nk->n", c2w[i, :3, 2], c2w[cand, :3, 2])
        q = np.einsum("nab,pb->npa", w2c[cand, :3, :3], world) + w2c[cand, None, :3, 3]
        z = q[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            pu, pv = fx * q[..., 0] / z + cx, fy * q[..., 1] / z + cy
        overlap = ((z > 0) & (pu >= 0) & (pu <= w - 1) & (pv >= 0) & (pv <= h - 1)).mean(1)
        usable = (overlap >= cfg.min_overlap) & (axis_cos >= cos_max) & ~bad[cand] & (base > 0)
        inside = (base >= cfg.min_baseline) & (base <= cfg.max_baseline)
        ratio = np.where(base > 0, base / cfg.target_baseline, 1e-9)
        # Baselines in range first, then the others (a slow camera has few in range).
        score = np.where(usable, overlap * np.minimum(ratio, 1.0 / ratio) + inside, -np.inf)
        chosen: list[int] = []
        for k in np.argsort(-score, kind="stable"):
            if not np.isfinite(score[k]) or len(chosen) == cfg.sources:
                break
            if all(abs(int(cand[k]) - c) >= cfg.min_gap for c in chosen):
                chosen.append(int(cand[k]))
        out.append(np.array(sorted(chosen), np.int64))
    return out


# ----------------------------------------------------------------------------- sweep
def _pixels(h: int, w: int, dev) -> Tensor:
    v, u = torch.meshgrid(torch.arange(h, device=dev, dtype=torch.float32),
                          torch.arange(w, device=dev, dtype=torch.float32), indexing="ij")
    return torch.stack([u, v, torch.ones_like(u)], 0).reshape(3, -1)


def _warp(images: Tensor, a: Tensor, e: Tensor, x: Tensor) -> Tensor:
    """Source ``images [S, C, h, w]`` sampled at the reference pixels for the disparity
    hypotheses ``x [c, h*w]`` (or ``[c, 1]``): ``[S * c, C, h, w]``, zero outside.

    ``a = H p [S, 3, h*w]`` and ``e [S, 3]`` map reference pixel p at disparity x to the
    source pixel ``a + e x`` (homogeneous)."""
    s_count, n_ch, h, w = images.shape
    c = x.shape[0]
    scale = torch.tensor([2.0 / max(w - 1, 1), 2.0 / max(h - 1, 1)], device=images.device)
    q = a[:, None] + e[:, None, :, None] * x[None, :, None, :]  # [S, c, 3, h*w]
    z = q[:, :, 2].clamp_min(1e-6)
    grid = (q[:, :, :2] / z[:, :, None]).permute(0, 1, 3, 2) * scale - 1
    grid = grid.masked_fill_((q[:, :, 2] <= 1e-6)[..., None], -2.0).reshape(s_count * c, h, w, 2)
    img = images[:, None].expand(s_count, c, n_ch, h, w).reshape(s_count * c, n_ch, h, w)
    return F.grid_sample(img, grid, mode="bilinear", padding_mode="zeros", align_corners=True)


def _cost_volume(ref: Tensor, srcs: Tensor, valid_src: Tensor, H: Tensor, e: Tensor, hyp: Tensor,
                 cfg: MVSConfig) -> tuple[Tensor, Tensor]:
    """Best-k ZNCC cost ``[P, h, w]`` of the disparity hypotheses ``hyp`` (``[P, 1]`` planes
    or ``[P, h * w]`` per pixel), and the number of valid sources ``[P, h, w]``;
    ``valid_src [S, h, w]`` is 1 where a source pixel may enter the cost (static)."""
    dev, (h, w) = ref.device, ref.shape
    s_count, n_hyp = srcs.shape[0], hyp.shape[0]
    a = H @ _pixels(h, w, dev)  # [S, 3, h*w]
    r = cfg.ncc_radius
    mu_r = box_mean(ref, r)
    var_r = (box_mean(ref * ref, r) - mu_r * mu_r).clamp_min(0) + cfg.ncc_eps
    images = torch.stack([srcs, valid_src], 1)  # [S, 2, h, w]
    k = min(cfg.best_k, s_count)
    cost = torch.empty(n_hyp, h, w, device=dev)
    views = torch.empty(n_hyp, h, w, device=dev)
    for c0 in range(0, n_hyp, cfg.plane_chunk):
        x = hyp[c0:c0 + cfg.plane_chunk]
        c = len(x)
        smp = _warp(images, a, e, x)
        s = smp[:, 0]
        stats = box_mean(torch.stack([s, s * s, s * ref, smp[:, 1]], 1), r)
        mu_s = stats[:, 0]
        var_s = (stats[:, 1] - mu_s * mu_s).clamp_min_(0).add_(cfg.ncc_eps)
        ncc = (stats[:, 2] - mu_s * mu_r).div_(torch.sqrt(var_s.mul_(var_r)))
        valid = stats[:, 3] > 1 - 1e-3  # the whole window static and inside the image
        pc = ncc.neg_().add_(1).masked_fill_(~valid, float("inf")).view(s_count, c, h, w)
        best = torch.topk(pc, k, dim=0, largest=False).values if k < s_count else pc
        finite = torch.isfinite(best)
        n_ok = finite.sum(0)
        total = best.masked_fill_(~finite, 0).sum(0)
        cost[c0:c0 + c] = torch.where(n_ok > 0, total / n_ok.clamp_min(1), torch.ones_like(total))
        views[c0:c0 + c] = valid.view(s_count, c, h, w).sum(0)
    return cost, views


def _source_maps(K, rel: Tensor) -> tuple[Tensor, Tensor]:
    # H = K R K^-1 and e = K t of the reference-to-source transforms rel [S, 4, 4].
    fx, fy, cx, cy = (float(k) for k in K)
    Kt = torch.tensor([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=torch.float64, device=rel.device)
    rel = rel.to(torch.float64)
    return (Kt @ rel[:, :3, :3] @ torch.linalg.inv(Kt)).float(), (Kt @ rel[:, :3, 3:4])[..., 0].float()


def photometric_residual(ref: Tensor, srcs: Tensor, src_static: Tensor, rel: Tensor, K,
                         disparity: Tensor, cfg: MVSConfig) -> tuple[Tensor, Tensor]:
    """How well the static scene at ``disparity [h, w]`` explains the reference's colours.

    Each source is warped into the reference with the disparity; its exposure is matched
    by one gain (median ratio of the window means); the residual is the window mean of
    ``|ref - gain * src|`` over the ``ncc_radius`` windows (it judges texture, which a
    misplaced object does not reproduce, and, unlike ZNCC, also flat walls, where a moving
    object still differs in colour), and the result is the mean of the best ``best_k``
    sources.
    Returns the residual ``[h, w]`` (grey units; inf where no source sees the pixel) and the
    number of sources that see it.
    """
    h, w = ref.shape
    H, e = _source_maps(K, rel.to(ref.device))
    valid_src = (src_static >= cfg.moving_threshold).float()
    smp = _warp(torch.stack([srcs, valid_src], 1), H @ _pixels(h, w, ref.device), e,
                disparity.reshape(1, -1))
    r = cfg.ncc_radius
    stats = box_mean(smp, r)
    valid = stats[:, 1] > 1 - 1e-3
    mu_r = box_mean(ref, r)
    res = []
    for k in range(len(srcs)):
        ok = valid[k]
        gain = (mu_r[ok] / stats[k, 0][ok].clamp_min(1e-3)).median() if bool(ok.any()) else 1.0
        sad = box_mean((ref - gain * smp[k, 0]).abs(), r)
        res.append(torch.where(ok, sad, torch.full_like(mu_r, float("inf"))))
    res = torch.stack(res)
    k = min(cfg.best_k, len(srcs))
    best = torch.topk(res, k, dim=0, largest=False).values
    finite = torch.isfinite(best)
    out = best.masked_fill(~finite, 0).sum(0) / finite.sum(0).clamp_min(1)
    return torch.where(finite.any(0), out, torch.full_like(out, float("inf"))), valid.sum(0)


def _winner(cost: Tensor, hyp: Tensor, step: Tensor) -> tuple[Tensor, Tensor]:
    """Winner-takes-all over ``cost [P, h, w]`` with a parabolic refinement: the disparity
    ``[h, w]`` (``hyp [P, h, w]`` evenly spaced by ``step``) and the index of the winner."""
    n_hyp = cost.shape[0]
    best = cost.argmin(0)
    idx = best.clamp(1, n_hyp - 2)
    c_m, c_0, c_p = (cost.gather(0, (idx + o)[None])[0] for o in (-1, 0, 1))
    curv = c_m - 2 * c_0 + c_p
    off = torch.where(curv > 1e-9, 0.5 * (c_m - c_p) / curv.clamp_min(1e-9), torch.zeros_like(curv))
    off = torch.where(best == idx, off.clamp(-0.5, 0.5), torch.zeros_like(off))
    return hyp.gather(0, best[None])[0] + off * step, best


def plane_sweep(ref: Tensor, srcs: Tensor, src_static: Tensor, rel: Tensor, K: Tensor,
                near: float, far: float, cfg: MVSConfig) -> SweepResult:
    """Plane-sweep stereo of one reference frame, coarse to fine: all planes at half
    resolution, then ``fine_planes`` hypotheses around the upsampled coarse winner at full
    resolution (the cost of the full sweep at a third of the work).

    Args:
        ref: ``[h, w]`` grey reference; srcs: ``[S, h, w]`` grey sources.
        src_static: ``[S, h, w]`` static probability of the sources (1 = static).
        rel: ``[S, 4, 4]`` reference-to-source transforms ``w2c_src @ c2w_ref``.
        K: ``[4]`` intrinsics of the ``h x w`` maps.
        near, far: disparity of the nearest and farthest hypothesis (near > far > 0).
    Returns:
        :class:`SweepResult`.
    """
    if srcs.shape[0] == 0:
        raise InputError("plane_sweep needs at least one source view")
    dev, (h, w) = ref.device, ref.shape
    valid = (src_static >= cfg.moving_threshold).float()
    srcs = srcs * valid  # what moves never reaches the cost, not even through round-off
    rel = rel.to(device=dev, dtype=torch.float64)

    planes = torch.linspace(near, far, cfg.planes, device=dev)
    step = torch.tensor((far - near) / (cfg.planes - 1), device=dev)
    Kl = K.tolist()
    if cfg.coarse_to_fine and min(h, w) >= 32:
        hc, wc = h // 2, w // 2
        down = [F.interpolate(t[None], size=(hc, wc), mode="area")[0] for t in (ref[None], srcs, valid)]
        Kc = [Kl[0] * wc / w, Kl[1] * hc / h, (Kl[2] + 0.5) * wc / w - 0.5, (Kl[3] + 0.5) * hc / h - 0.5]
        cost, _ = _cost_volume(down[0][0], down[1], (down[2] > 1 - 1e-3).float(), *_source_maps(Kc, rel),
                               planes[:, None], cfg)
        cost = guided_filter(down[0][0], cost, max(1, cfg.filter_radius // 2), cfg.filter_eps)
        coarse, _ = _winner(cost, planes[:, None, None].expand(-1, hc, wc), step)
        del cost
        centre = F.interpolate(coarse[None, None], size=(h, w), mode="bilinear",
                               align_corners=False)[0, 0]
        span = cfg.fine_span * step
        offsets = torch.linspace(-1.0, 1.0, cfg.fine_planes, device=dev) * span
        hyp = (centre[None] + offsets[:, None, None]).clamp(min(near, far) * 0.5, max(near, far) * 2)
        fine_step = 2 * span / (cfg.fine_planes - 1)
    else:
        hyp, fine_step = planes[:, None, None].expand(-1, h, w), step
    cost, views = _cost_volume(ref, srcs, valid, *_source_maps(Kl, rel), hyp.reshape(len(hyp), -1), cfg)
    cost = guided_filter(ref, cost, cfg.filter_radius, cfg.filter_eps)
    disparity, best = _winner(cost, hyp, fine_step)
    disparity = disparity.clamp(min(near, far) * 0.5, max(near, far) * 2)
    return SweepResult(disparity=disparity, cost=cost.gather(0, best[None])[0].clamp(0, 2),
                       views=views.gather(0, best[None])[0])
