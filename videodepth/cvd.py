"""Consistent video depth with fixed camera poses (MegaSaM-style CVD).

Given frames, camera-to-world poses, intrinsics, an initial disparity per frame and the pose
stage's per-frame static probability, :func:`optimize_depth` refines a per-pixel disparity
and uncertainty at 1/2 of the frames' resolution so that depths agree across flow pairs
(i, i + s), s in {1, 2, 4, 8, 15}, while keeping the shape of the initialisation.

Losses (weights of :class:`CVDConfig`, as in MegaSaM):
- disparity-ratio consistency ``|max(d_ij / d_j, d_j / d_ij) - 1|`` where ``d_ij`` is the
  disparity that frame i's point has in camera j and ``d_j`` frame j's disparity at the
  flow target ``p + flow``;
- flow reprojection ``|proj(T_ji X_i) - (p + flow)|`` (pixels);
  both in the uncertainty form ``r * u + c * log(1 / u)`` with u in (0, 1] per source pixel,
  and weighted by the source pixel's static probability and the forward-backward validity;
- scale-invariant log loss to the initial disparity (per frame);
- multi-scale gradient matching of log disparity to the initial one (scales 1, 2, 4, 8);
- normal consistency with the initial normals, weighted by an edge-aware alpha.

Two stages: per-frame log-scale and shift of the initial disparity (on a pixel subgrid,
u fixed at its initial value), then per-pixel log disparity and u.

Speed (the reason for the structure below): all pairs of one step size are shifted slices
of the frame stack, so no per-pair index gathers happen in the loop; the per-pair terms are
differentiated in closed form (they depend on the source pixel only, the target disparity
being sampled without gradient and refreshed every few iterations, as in a Jacobi sweep;
every pair is used in both directions, so each frame still receives the constraint);
only the cheap per-frame priors go through autograd. Long videos are cut into overlapping
windows, which bounds memory; the same code runs on CPU and GPU.

Scale: the poses define the scale. The optimiser works in log disparity and its losses are
relative, so it behaves the same whatever unit the poses are in; the initial disparity must
already be in the poses' scale (see :func:`align_prior_scale`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from wildpose.errors import InputError

from .flow import DISFlow, FlowConfig, FlowProvider, StepFlows, compute_step_flows

__all__ = ["CVDConfig", "CVDResult", "optimize_depth", "align_prior_scale", "half_resolution",
           "scale_intrinsics"]


@dataclass
class CVDConfig:
    """Settings of the consistent-depth optimisation.

    Attributes:
        flow: flow pairs and forward-backward threshold (:class:`~videodepth.flow.FlowConfig`).
        stage1_iters, stage1_lr: Adam over per-frame log-scale and shift (MegaSaM: 100, 1e-2).
        stage1_stride: pixel subgrid step of the pair terms in stage 1 (2 parameters per frame
            need few pixels).
        stage2_iters, stage2_lr: Adam over per-pixel log disparity and u (MegaSaM: 400
            iterations at 5e-3 on disparity; fewer here, with a higher rate on log disparity
            and a cosine decay, converge to the same loss level, see BENCHMARKS.md).
        lr_final: final learning rate as a fraction of the initial one (cosine decay).
        target_refresh: the pair targets (frame j's disparity at the flow target) are
            re-sampled every this many iterations.
        w_ratio, w_flow, w_si, w_grad, w_normal: loss weights (MegaSaM: 1, 0.2, 1, 2, 5).
        u_log_weight: c in ``r * u + c * log(1 / u)`` (0.25).
        u_init_max: initial u = clip(min(static_prob, u_init_max), 1e-3, 1) (MegaSaM clips
            the motion probability to <= 0.5).
        min_rel_depth: a pair point counts only where its depth in camera j exceeds this
            fraction of its depth in camera i (DROID-SLAM's 0.2), i.e. it is in front.
        edge_sigma: edge-aware normal weight ``exp(-|grad I| / edge_sigma)`` (I in [0, 1]).
        window, overlap: frames per optimisation window and frames shared by consecutive
            windows (memory grows with ``window``, not with the video length).
        device: ``"cpu"``, ``"cuda"``, ...; None = the device of the given tensors (CPU for numpy).
    """

    flow: FlowConfig = field(default_factory=FlowConfig)
    stage1_iters: int = 100
    stage1_lr: float = 1e-2
    stage1_stride: int = 4
    stage2_iters: int = 120
    stage2_lr: float = 1e-2
    lr_final: float = 0.1
    target_refresh: int = 3
    w_ratio: float = 1.0
    w_flow: float = 0.2
    w_si: float = 1.0
    w_grad: float = 2.0
    w_normal: float = 5.0
    u_log_weight: float = 0.25
    u_init_max: float = 0.5
    min_rel_depth: float = 0.2
    edge_sigma: float = 0.1
    window: int = 48
    overlap: int = 16
    device: str | None = None

    def __post_init__(self) -> None:
        if self.stage1_iters < 0 or self.stage2_iters < 0:
            raise InputError("CVD iteration counts must be >= 0, got "
                             f"{self.stage1_iters}, {self.stage2_iters}")
        if self.stage1_stride < 1 or self.target_refresh < 1:
            raise InputError("stage1_stride and target_refresh must be >= 1")
        if self.window < 2 or not 0 <= self.overlap < self.window:
            raise InputError(f"CVD window must be >= 2 and 0 <= overlap < window, got "
                             f"window={self.window}, overlap={self.overlap}")
        if not 0 < self.u_init_max <= 1:
            raise InputError(f"u_init_max must be in (0, 1], got {self.u_init_max}")


@dataclass
class CVDResult:
    """Output of :func:`optimize_depth` (numpy, at the optimisation resolution h x w).

    Attributes:
        depth: ``[N, h, w]`` float32 depth in the poses' unit (1 / disparity).
        uncertainty: ``[N, h, w]`` float32 in [0, 1): ``1 - u``; 0 = fully trusted, near 1
            = inconsistent across views or moving.
        intrinsics: ``[4]`` (fx, fy, cx, cy) of the h x w maps.
        stats: timings (s), iteration counts, final loss values.
    """

    depth: np.ndarray
    uncertainty: np.ndarray
    intrinsics: np.ndarray
    stats: dict


# ----------------------------------------------------------------------------- helpers
def half_resolution(height: int, width: int) -> tuple[int, int]:
    """The optimisation resolution (h, w) = (H // 2, W // 2)."""
    return height // 2, width // 2


def scale_intrinsics(intrinsics, size_from: tuple[int, int], size_to: tuple[int, int]) -> np.ndarray:
    """Intrinsics ``[4]`` of an image resized from ``(H, W)`` to ``(h, w)`` (pixel-centre rule)."""
    fx, fy, cx, cy = np.asarray(intrinsics, dtype=np.float64)
    sy, sx = size_to[0] / size_from[0], size_to[1] / size_from[1]
    return np.array([fx * sx, fy * sy, (cx + 0.5) * sx - 0.5, (cy + 0.5) * sy - 0.5])


def align_prior_scale(prior_disp: np.ndarray, ref_disp: np.ndarray,
                      weight: np.ndarray | None = None) -> float:
    """Scale that brings a depth prior's disparity into the poses' scale.

    A metric (or arbitrary-scale) prior and the reconstruction differ by one global scale;
    it is the median of ``ref / prior`` over pixels where both exist (and ``weight > 0.5``,
    e.g. static pixels).

    Args:
        prior_disp: ``[K, h, w]`` disparity of the prior, resampled to the reference grid.
        ref_disp: ``[K, h, w]`` disparity in the poses' scale (BA / triangulated).
        weight: optional ``[K, h, w]`` in [0, 1].
    Returns:
        s such that ``s * prior_disp`` is in the poses' scale.
    """
    ok = np.isfinite(prior_disp) & np.isfinite(ref_disp) & (prior_disp > 0) & (ref_disp > 0)
    if weight is not None:
        ok &= weight > 0.5
    if ok.sum() < 10:
        raise InputError(f"cannot align the depth prior's scale: only {int(ok.sum())} pixels "
                         "have both a prior and a reconstructed disparity")
    return float(np.median(ref_disp[ok] / prior_disp[ok]))


def _to_frames_uint8(frames) -> np.ndarray:
    # Accepts [N, H, W, 3] uint8 or [N, 3, H, W] float in [0, 1] (numpy or torch).
    if isinstance(frames, Tensor):
        frames = frames.detach().cpu().numpy()
    frames = np.asarray(frames)
    if frames.ndim == 4 and frames.shape[-1] == 3 and frames.dtype == np.uint8:
        return frames
    if frames.ndim == 4 and frames.shape[1] == 3 and np.issubdtype(frames.dtype, np.floating):
        return (np.clip(frames, 0, 1) * 255 + 0.5).astype(np.uint8).transpose(0, 2, 3, 1)
    raise InputError(f"frames must be [N, H, W, 3] uint8 or [N, 3, H, W] float in [0, 1], got "
                     f"{frames.shape} {frames.dtype}")


def _resize_maps(maps: np.ndarray, size: tuple[int, int], name: str) -> Tensor:
    # [N, h', w'] -> [N, h, w] float32 tensor, bilinear with pixel-centre alignment.
    maps = np.asarray(maps, dtype=np.float32)
    if maps.ndim != 3:
        raise InputError(f"{name} must be [N, h, w], got shape {maps.shape}")
    t = torch.from_numpy(np.ascontiguousarray(maps))[:, None]
    if t.shape[-2:] != size:
        t = F.interpolate(t, size=size, mode="bilinear", align_corners=False)
    return t[:, 0]


def _cosine_lr(opt: torch.optim.Optimizer, base: float, final_frac: float, it: int, n: int) -> None:
    frac = final_frac + (1 - final_frac) * 0.5 * (1 + np.cos(np.pi * it / max(n, 1)))
    for g in opt.param_groups:
        g["lr"] = base * frac


# ----------------------------------------------------------------------------- pair terms
class _PairBlock:
    """All directed pairs of one step size and direction on a pixel subgrid.

    Frame k of ``src`` (a slice of the window's frames) looks at frame k of ``tgt``. For a
    source pixel with ray r and disparity x, the point in camera j is ``a + t x`` with
    ``a = R_ji r``; the terms below are closed-form in x, so the subgrid tensors are
    precomputed once: ``A*, B*`` give the flow residual ``(A + B x) / z`` (pixels) and
    ``C*`` its derivative numerator; ``z = a_z + t_z x`` (relative depth in camera j).
    """

    def __init__(self, src: slice, tgt: slice, rel: Tensor, flow: Tensor, valid: Tensor,
                 static: Tensor, K: Tensor, size: tuple[int, int], stride: int) -> None:
        h, w = size
        fx, fy, cx, cy = K.tolist()
        self.src, self.tgt, self.stride = src, tgt, stride
        dev = flow.device
        v, u = torch.meshgrid(torch.arange(0, h, stride, dtype=torch.float32, device=dev),
                              torch.arange(0, w, stride, dtype=torch.float32, device=dev),
                              indexing="ij")
        ray = torch.stack([(u - cx) / fx, (v - cy) / fy, torch.ones_like(u)], -1)  # [hs, ws, 3]
        R, t = rel[:, :3, :3], rel[:, :3, 3]
        a = torch.einsum("pij,hwj->phwi", R, ray)  # [P, hs, ws, 3]
        tu = u + flow[..., 0]
        tv = v + flow[..., 1]
        nu, nv = (tu - cx) / fx, (tv - cy) / fy
        tx, ty, tz = (t[:, k, None, None] for k in range(3))
        self.az = a[..., 2].contiguous()
        self.tz = tz
        self.Au = fx * (a[..., 0] - nu * self.az)
        self.Bu = fx * (tx - nu * tz)
        self.Av = fy * (a[..., 1] - nv * self.az)
        self.Bv = fy * (ty - nv * tz)
        self.Cu = self.Bu * self.az - self.Au * tz
        self.Cv = self.Bv * self.az - self.Av * tz
        self.weight = valid.float() * static
        # Normalised sampling grid (align_corners=True: -1 / 1 are the outer pixel centres).
        self.grid = torch.stack([2 * tu / (w - 1) - 1, 2 * tv / (h - 1) - 1], -1)
        self.log_dt = torch.zeros_like(self.az)

    def refresh(self, y: Tensor) -> None:
        """Re-sample log disparity of the target frames at the flow targets (no gradient)."""
        self.log_dt = F.grid_sample(y[self.tgt, None], self.grid, mode="bilinear",
                                    padding_mode="border", align_corners=True)[:, 0]

    def accumulate(self, y: Tensor, x: Tensor, u: Tensor, cfg: CVDConfig, g_y: Tensor,
                   g_u: Tensor) -> tuple[float, float]:
        """Add this block's gradients to ``g_y``, ``g_u`` (subgrid, [n, hs, ws]) in place.

        Args:
            y, x: ``[n, hs, ws]`` log disparity and disparity on the subgrid.
            u: ``[n, hs, ws]`` uncertainty weight.
        Returns:
            unnormalised (sum of weighted ratio residuals, sum of weighted flow residuals).
        """
        ys, xs, us = y[self.src], x[self.src], u[self.src]
        z = self.az + self.tz * xs
        w = self.weight * (z > cfg.min_rel_depth)
        z = z.clamp_min(cfg.min_rel_depth)
        lr = ys - torch.log(z) - self.log_dt  # log of the disparity ratio d_ij / d_j
        e = torch.exp(lr.abs())
        ratio = e - 1
        d_ratio = torch.sign(lr) * e * self.az / z  # d ratio / d y
        ru = (self.Au + self.Bu * xs) / z
        rv = (self.Av + self.Bv * xs) / z
        fl = torch.sqrt(ru * ru + rv * rv + 1e-8)
        d_flow = xs * (ru * self.Cu + rv * self.Cv) / (fl * z * z)  # d flow / d y
        c = cfg.u_log_weight
        res = cfg.w_ratio * ratio + cfg.w_flow * fl
        g_y[self.src] += (w * us * (cfg.w_ratio * d_ratio + cfg.w_flow * d_flow))
        g_u[self.src] += w * (res - c * (cfg.w_ratio + cfg.w_flow) / us)
        return float((w * ratio).sum()), float((w * fl).sum())


class _PairTerms:
    """The flow-pair losses of one window on a pixel subgrid, with closed-form gradients."""

    def __init__(self, step_flows: list[StepFlows], c2w: Tensor, K: Tensor, static: Tensor,
                 size: tuple[int, int], stride: int) -> None:
        dev = c2w.device
        w2c = torch.linalg.inv(c2w)
        st = static[:, ::stride, ::stride]
        self.stride = stride
        self.blocks: list[_PairBlock] = []
        for sf in step_flows:
            s, n = sf.step, c2w.shape[0]
            for src, tgt, flow, valid in ((slice(0, n - s), slice(s, n), sf.fwd, sf.fwd_valid),
                                          (slice(s, n), slice(0, n - s), sf.bwd, sf.bwd_valid)):
                rel = (w2c[tgt] @ c2w[src]).float()
                fl = torch.from_numpy(flow[:, ::stride, ::stride]).to(dev)
                va = torch.from_numpy(valid[:, ::stride, ::stride]).to(dev)
                self.blocks.append(_PairBlock(src, tgt, rel, fl, va, st[src], K, size, stride))
        self.norm = max(sum(float(b.weight.sum()) for b in self.blocks), 1.0)

    def refresh(self, y_full: Tensor) -> None:
        for b in self.blocks:
            b.refresh(y_full)

    def grads(self, y_full: Tensor, u: Tensor, cfg: CVDConfig) -> tuple[Tensor, Tensor, dict]:
        """Normalised pair loss gradients w.r.t. log disparity (full grid) and u (subgrid)."""
        s = self.stride
        y = y_full[:, ::s, ::s]
        x = torch.exp(y)
        g_y = torch.zeros_like(y)
        g_u = torch.zeros_like(u)
        tot_r = tot_f = 0.0
        for b in self.blocks:
            r, f = b.accumulate(y, x, u, cfg, g_y, g_u)
            tot_r, tot_f = tot_r + r, tot_f + f
        g_full = torch.zeros_like(y_full)
        g_full[:, ::s, ::s] = g_y / self.norm
        return g_full, g_u / self.norm, {"ratio": tot_r / self.norm, "flow": tot_f / self.norm}


# ----------------------------------------------------------------------------- priors
def _normals(y: Tensor, rays: Tensor) -> Tensor:
    # Unit normals [n, h-1, w-1, 3] of the points rays / exp(y), forward differences.
    pts = rays * torch.exp(-y)[..., None]
    du = pts[:, :-1, 1:] - pts[:, :-1, :-1]
    dv = pts[:, 1:, :-1] - pts[:, :-1, :-1]
    return F.normalize(torch.cross(du, dv, dim=-1), dim=-1, eps=1e-12)


class _Priors:
    """Scale-invariant, gradient and normal losses of log disparity against the init."""

    def __init__(self, y0: Tensor, gray: Tensor, K: Tensor, cfg: CVDConfig) -> None:
        n, h, w = y0.shape
        fx, fy, cx, cy = K.tolist()
        v, u = torch.meshgrid(torch.arange(h, dtype=torch.float32, device=y0.device),
                              torch.arange(w, dtype=torch.float32, device=y0.device), indexing="ij")
        self.rays = torch.stack([(u - cx) / fx, (v - cy) / fy, torch.ones_like(u)], -1)
        self.y0 = y0
        self.n0 = _normals(y0, self.rays)
        gu = (gray[:, :-1, 1:] - gray[:, :-1, :-1]).abs()
        gv = (gray[:, 1:, :-1] - gray[:, :-1, :-1]).abs()
        self.alpha = torch.exp(-(gu + gv) / cfg.edge_sigma)
        self.cfg = cfg

    def __call__(self, y: Tensor) -> tuple[Tensor, dict]:
        cfg = self.cfg
        g = y - self.y0
        si = (g.pow(2).mean((1, 2)) - g.mean((1, 2)).pow(2)).mean()
        grad = 0.0
        for k in (1, 2, 4, 8):
            gk = g[:, ::k, ::k]
            grad = grad + (gk[:, :, 1:] - gk[:, :, :-1]).abs().mean() + \
                (gk[:, 1:] - gk[:, :-1]).abs().mean()
        grad = grad / 4
        cos = (_normals(y, self.rays) * self.n0).sum(-1)
        normal = (self.alpha * (1 - cos)).mean()
        loss = cfg.w_si * si + cfg.w_grad * grad + cfg.w_normal * normal
        return loss, {"si": float(si), "grad": float(grad), "normal": float(normal)}


# ----------------------------------------------------------------------------- one window
def _optimize_window(step_flows: list[StepFlows], c2w: Tensor, K: Tensor, y0: Tensor,
                     y_start: Tensor, static: Tensor, gray: Tensor, cfg: CVDConfig,
                     tick: Callable[[int], None]) -> tuple[Tensor, Tensor, dict]:
    """Both stages on one window; returns log disparity, u (both [n, h, w]) and losses."""
    n, h, w = y0.shape
    priors = _Priors(y0, gray, K, cfg)
    u0 = static.clamp(max=cfg.u_init_max).clamp(1e-3, 1.0)
    stats: dict = {}

    # Stage 1: per-frame log-scale a and shift b (in units of the frame's median disparity).
    st = cfg.stage1_stride
    pairs = _PairTerms(step_flows, c2w, K, static, (h, w), st)
    base = torch.exp(y_start)
    med = base.flatten(1).median(1).values[:, None, None]
    a = torch.zeros(n, 1, 1, device=y0.device, requires_grad=True)
    b = torch.zeros(n, 1, 1, device=y0.device, requires_grad=True)
    opt = torch.optim.Adam([a, b], lr=cfg.stage1_lr)
    u1 = u0[:, ::st, ::st]
    for it in range(cfg.stage1_iters):
        _cosine_lr(opt, cfg.stage1_lr, cfg.lr_final, it, cfg.stage1_iters)
        y = torch.log((torch.exp(a) * base + b * med).clamp_min(1e-6 * med))
        if it % cfg.target_refresh == 0:
            pairs.refresh(y.detach())
        g_y, _, terms = pairs.grads(y.detach(), u1, cfg)
        prior, pterms = priors(y)
        opt.zero_grad()
        torch.autograd.backward([prior, y], [None, g_y])
        for p in (a, b):
            torch.nan_to_num_(p.grad, nan=0.0, posinf=0.0, neginf=0.0)
        opt.step()
        tick(1)
    with torch.no_grad():
        y_init = torch.log((torch.exp(a) * base + b * med).clamp_min(1e-6 * med))
    del pairs

    # Stage 2: per-pixel log disparity and u.
    pairs = _PairTerms(step_flows, c2w, K, static, (h, w), 1)
    y = y_init.clone().requires_grad_(True)
    u = u0.clone().requires_grad_(True)
    opt = torch.optim.Adam([y, u], lr=cfg.stage2_lr)
    terms, pterms = {}, {}
    for it in range(cfg.stage2_iters):
        _cosine_lr(opt, cfg.stage2_lr, cfg.lr_final, it, cfg.stage2_iters)
        if it % cfg.target_refresh == 0:
            pairs.refresh(y.detach())
        g_y, g_u, terms = pairs.grads(y.detach(), u.detach(), cfg)
        prior, pterms = priors(y)
        opt.zero_grad()
        prior.backward()
        y.grad += g_y
        u.grad = g_u
        for p in (y, u):
            torch.nan_to_num_(p.grad, nan=0.0, posinf=0.0, neginf=0.0)
        opt.step()
        with torch.no_grad():
            u.clamp_(1e-3, 1.0)
        tick(1)
    stats.update({f"loss_{k}": v for k, v in {**terms, **pterms}.items()})
    return y.detach(), u.detach(), stats


def _windows(n: int, size: int, overlap: int) -> list[tuple[int, int]]:
    """[start, end) frame ranges covering 0..n-1, consecutive ones sharing ``overlap`` frames."""
    if n <= size:
        return [(0, n)]
    step = size - overlap
    starts = list(range(0, n - size, step)) + [n - size]
    return [(s, s + size) for s in starts]


# ----------------------------------------------------------------------------- public API
def optimize_depth(frames, c2w, intrinsics, init_disp, static_prob=None,
                   config: CVDConfig | None = None, flow_provider: FlowProvider | None = None,
                   progress: Callable[[int], None] | None = None) -> CVDResult:
    """Consistent per-frame depth for a video with known camera poses.

    Args:
        frames: ``[N, H, W, 3]`` uint8 RGB or ``[N, 3, H, W]`` float in [0, 1] (numpy or torch).
        c2w: ``[N, 4, 4]`` camera-to-world poses (OpenCV axes), fixed; their unit is the
            output's unit.
        intrinsics: ``[4]`` (fx, fy, cx, cy) of ``frames``.
        init_disp: ``[N, h', w']`` initial disparity in the poses' scale, any resolution
            (e.g. the 1/8-res BA disparities, or a depth prior aligned with
            :func:`align_prior_scale`); must be finite, > 0 where known; <= 0 = unknown
            (filled with the frame's median).
        static_prob: ``[N, h'', w'']`` in [0, 1] (1 = static), any resolution; None = all static.
        config: :class:`CVDConfig`.
        flow_provider: flow function for the pairs; default :class:`~videodepth.flow.DISFlow`.
        progress: optional callable receiving the number of finished iterations.
    Returns:
        :class:`CVDResult` at ``(H // 2, W // 2)``.
    Raises:
        InputError: shapes disagree, or the inputs hold NaN / infinite values.
    """
    cfg = config or CVDConfig()
    t_start = time.perf_counter()
    frames = _to_frames_uint8(frames)
    n, H, W = frames.shape[:3]
    h, w = half_resolution(H, W)
    c2w = torch.as_tensor(np.asarray(c2w.detach().cpu() if isinstance(c2w, Tensor) else c2w),
                          dtype=torch.float64)
    if c2w.shape != (n, 4, 4) or not torch.isfinite(c2w).all():
        raise InputError(f"c2w must be finite [N={n}, 4, 4], got {tuple(c2w.shape)}")
    if isinstance(init_disp, Tensor):
        init_disp = init_disp.detach().cpu().numpy()
    init_disp = np.asarray(init_disp, dtype=np.float32)
    if init_disp.ndim != 3 or init_disp.shape[0] != n:
        raise InputError(f"init_disp must be [N={n}, h, w], got {init_disp.shape}")
    if not np.isfinite(init_disp).all():
        raise InputError("init_disp holds NaN or infinite values")
    if static_prob is None:
        static_prob = np.ones((n, 1, 1), np.float32)
    if isinstance(static_prob, Tensor):
        static_prob = static_prob.detach().cpu().numpy()
    static_prob = np.asarray(static_prob, dtype=np.float32)
    if static_prob.ndim != 3 or static_prob.shape[0] != n or not np.isfinite(static_prob).all():
        raise InputError(f"static_prob must be finite [N={n}, h, w], got {static_prob.shape}")
    intrinsics = np.asarray(intrinsics, dtype=np.float64).reshape(-1)
    if intrinsics.shape != (4,) or not np.all(np.isfinite(intrinsics)) or min(intrinsics[:2]) <= 0:
        raise InputError(f"intrinsics must be [4] = (fx, fy, cx, cy) with fx, fy > 0, got {intrinsics}")

    device = torch.device(cfg.device) if cfg.device else torch.device("cpu")
    K_half = scale_intrinsics(intrinsics, (H, W), (h, w))
    K = torch.tensor(K_half, dtype=torch.float32, device=device)
    import cv2  # local: only the resizing of the frames needs it here

    small = np.stack([cv2.resize(f, (w, h), interpolation=cv2.INTER_AREA) for f in frames])
    gray = torch.from_numpy(small.mean(-1, dtype=np.float32) / 255.0).to(device)

    disp = init_disp.copy()
    for k in range(n):  # unknown disparity -> the frame's median (per frame, N is small)
        bad = disp[k] <= 0
        if bad.all():
            raise InputError(f"init_disp of frame {k} has no positive value")
        disp[k][bad] = np.median(disp[k][~bad])
    y0_all = torch.log(_resize_maps(disp, (h, w), "init_disp")).to(device)
    static_all = _resize_maps(static_prob, (h, w), "static_prob").clamp(0, 1).to(device)
    c2w = c2w.to(device)

    provider = flow_provider or DISFlow()
    windows = _windows(n, cfg.window, cfg.overlap)
    y_out = torch.zeros(n, h, w, device=device)
    u_out = torch.zeros(n, h, w, device=device)
    w_out = torch.zeros(n, 1, 1, device=device)
    t_flow = 0.0
    stats: dict = {"windows": len(windows), "n_pairs": 0}
    tick = progress or (lambda k: None)
    for s0, s1 in windows:
        t0 = time.perf_counter()
        step_flows = compute_step_flows(small[s0:s1], provider, cfg.flow)
        t_flow += time.perf_counter() - t0
        stats["n_pairs"] += sum(2 * sf.fwd.shape[0] for sf in step_flows)
        # Frames shared with the previous window start from its result.
        done = (w_out[s0:s1, 0, 0] > 0)
        y_start = torch.where(done[:, None, None], y_out[s0:s1] / w_out[s0:s1].clamp_min(1e-9),
                              y0_all[s0:s1])
        y, u, wstats = _optimize_window(step_flows, c2w[s0:s1], K, y0_all[s0:s1], y_start,
                                        static_all[s0:s1], gray[s0:s1], cfg, tick)
        # Linear ramps over the overlaps blend consecutive windows in log disparity.
        m = s1 - s0
        ramp = torch.ones(m, device=device)
        k = min(cfg.overlap, m)
        if s0 > 0 and k > 0:
            ramp[:k] = torch.linspace(1.0 / (k + 1), k / (k + 1), k, device=device)
        if s1 < n and k > 0:
            ramp[-k:] = torch.minimum(ramp[-k:], torch.linspace(k / (k + 1), 1.0 / (k + 1), k,
                                                                device=device))
        ramp = ramp[:, None, None]
        y_out[s0:s1] += ramp * y
        u_out[s0:s1] += ramp * u
        w_out[s0:s1] += ramp
        stats.update(wstats)
    y_out /= w_out
    u_out /= w_out
    depth = torch.exp(-y_out)
    stats.update({"flow_s": t_flow, "total_s": time.perf_counter() - t_start,
                  "stage1_iters": cfg.stage1_iters, "stage2_iters": cfg.stage2_iters})
    return CVDResult(depth=depth.float().cpu().numpy(), uncertainty=(1 - u_out).float().cpu().numpy(),
                     intrinsics=K_half, stats=stats)
