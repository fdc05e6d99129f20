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
  and weighted by the source pixel's static probability and the flow's validity
  (forward-backward and patch-correlation checks, :class:`~videodepth.flow.FlowConfig`);
- scale-invariant log loss to the initial disparity (per frame);
- multi-scale gradient matching of log disparity to the initial one (scales 1, 2, 4, 8);
- normal consistency with the initial normals, weighted by an edge-aware alpha.

Two stages: per-frame log-scale and shift of the initial disparity (on a pixel subgrid,
u fixed at its initial value), then per-pixel log disparity and u.

Speed (the reason for the structure below): every loss is differentiated in closed form,
so the loop builds no autograd graph. The pair terms depend on the source pixel only: the
target disparity is sampled without gradient and refreshed every few iterations, as in a
Jacobi sweep, and every pair is used in both directions, so each frame still receives the
constraint. The pair geometry is precomputed once per window for the pixels with a valid
flow only (overlaps of a fast-moving camera are sparse), leaving one gather and one
scatter-add per iteration. Long videos are cut into overlapping windows, which bounds
memory; the same code runs on CPU and GPU.

Scale: the poses define the scale. The optimiser works in log disparity and its losses are
relative, so it behaves the same whatever unit the poses are in; the initial disparity must
already be in the poses' scale (see :func:`align_prior_scale`).
"""

from __future__ import annotations

import time
from typing import Callable

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from wildpose.errors import InputError
from wildpose.io.intrinsics import intrinsics_for_size

from .cvd_config import CVDConfig, CVDResult
from .cvd_terms import PairTerms, Priors
from .flow import DISFlow, FlowProvider, StepFlows, compute_step_flows

__all__ = ["CVDConfig", "CVDResult", "optimize_depth", "align_prior_scale", "half_resolution",
           "depth_windows"]


# ----------------------------------------------------------------------------- helpers
def half_resolution(height: int, width: int) -> tuple[int, int]:
    """The optimisation resolution (h, w) = (H // 2, W // 2)."""
    return height // 2, width // 2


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


# ----------------------------------------------------------------------------- one window
def _adam_step(opt: torch.optim.Optimizer, params: list[Tensor], grads: list[Tensor]) -> None:
    for p, g in zip(params, grads):
        p.grad = torch.nan_to_num(g, nan=0.0, posinf=0.0, neginf=0.0)  # MegaSaM zeroes NaNs
    opt.step()


def _optimize_window(step_flows: list[StepFlows], c2w: Tensor, K: Tensor, y0: Tensor,
                     y_start: Tensor, static: Tensor, gray: Tensor, cfg: CVDConfig,
                     tick: Callable[[int], None], prior_weight: Tensor | None = None
                     ) -> tuple[Tensor, Tensor, dict]:
    """Both stages on one window; returns log disparity, u (both [n, h, w]) and losses."""
    n = y0.shape[0]
    u0 = static.clamp(max=cfg.u_init_max).clamp(1e-3, 1.0)
    stats: dict = {}

    # Stage 1, on the pixel subgrid [::st, ::st] (its intrinsics are K / st):
    # y = log(exp(a) * base + b * med), per-frame log-scale a and shift b (in units of the
    # frame's median disparity), u fixed at u0. The gradient-matching term stays unweighted
    # (beta = 1) here: it is what stops a and b from trading scale for shift to flatten the
    # disparity, which lowers the pair residuals of small baselines without making depth right.
    st = cfg.stage1_stride
    pairs = PairTerms(step_flows, c2w, K, static, y_start, st, cfg)
    stats["stage1_elements"] = len(pairs)
    sub = (slice(None), slice(None, None, st), slice(None, None, st))
    priors = Priors(y0[sub].contiguous(), gray[sub].contiguous(), K / st, cfg,
                     None if prior_weight is None else prior_weight[sub].contiguous())
    base_full = torch.exp(y_start)
    base = base_full[sub].contiguous()
    med = base_full.flatten(1).median(1).values[:, None, None]
    ab = torch.zeros(2, n, 1, 1, device=y0.device)
    opt = torch.optim.Adam([ab], lr=cfg.stage1_lr)
    u1 = u0[sub].contiguous()

    def affine(b: Tensor) -> Tensor:
        return torch.log((torch.exp(ab[0]) * b + ab[1] * med).clamp_min(1e-6 * med))

    for it in range(cfg.stage1_iters):
        _cosine_lr(opt, cfg.stage1_lr, cfg.lr_final, it, cfg.stage1_iters)
        y = affine(base)
        if it % cfg.target_refresh == 0:
            pairs.refresh(affine(base_full))
        g_pair, _, _ = pairs.grads(y, u1, cfg)
        _, g_prior, _ = priors.grads(y)
        g_y = (g_pair + g_prior) * torch.exp(-y)  # chain rule through y = log(disparity)
        g_ab = torch.stack([(g_y * torch.exp(ab[0]) * base).sum((1, 2), keepdim=True),
                            (g_y * med).sum((1, 2), keepdim=True)])
        _adam_step(opt, [ab], [g_ab])
        tick(1)
    y_init = affine(base_full)
    del pairs

    # Stage 2: per-pixel log disparity and u; the priors' reference is the stage-1-aligned
    # initialisation (as in MegaSaM), so the scale anchor keeps stage 1's per-frame scales.
    priors = Priors(y_init, gray, K, cfg, prior_weight)
    pairs = PairTerms(step_flows, c2w, K, static, y_init, 1, cfg)
    stats["stage2_elements"] = len(pairs)
    y, u = y_init.clone(), u0.clone()
    opt = torch.optim.Adam([y, u], lr=cfg.stage2_lr)
    terms: dict = {}
    for it in range(cfg.stage2_iters):
        _cosine_lr(opt, cfg.stage2_lr, cfg.lr_final, it, cfg.stage2_iters)
        if it % cfg.target_refresh == 0:
            pairs.refresh(y)
            priors.refresh(y)
        g_pair, g_u, terms = pairs.grads(y, u, cfg)
        _, g_prior, pterms = priors.grads(y)
        terms.update(pterms)
        _adam_step(opt, [y, u], [g_pair + g_prior, g_u])
        u.clamp_(1e-3, 1.0)
        tick(1)
    stats.update({f"loss_{k}": v for k, v in terms.items()})
    return y, u, stats


def depth_windows(n: int, size: int, overlap: int) -> list[tuple[int, int]]:
    """[start, end) frame ranges covering 0..n-1, consecutive ones sharing ``overlap`` frames."""
    if n <= size:
        return [(0, n)]
    step = size - overlap
    starts = list(range(0, n - size, step)) + [n - size]
    return [(s, s + size) for s in starts]


# ----------------------------------------------------------------------------- public API
@torch.no_grad()
def optimize_depth(frames, c2w, intrinsics, init_disp, static_prob=None,
                   config: CVDConfig | None = None, flow_provider: FlowProvider | None = None,
                   progress: Callable[[int], None] | None = None, prior_weight=None) -> CVDResult:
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
        prior_weight: optional ``[N, h', w']`` per-pixel weight (>= 0, any resolution) of the
            scale-invariant and gradient terms that hold the initialisation, e.g. the
            confidence of a stereo start; None = 1 everywhere.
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
    K_half = intrinsics_for_size(intrinsics, (H, W), (h, w))
    K = torch.tensor(K_half, dtype=torch.float32, device=device)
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
    pw_all = None
    if prior_weight is not None:
        pw = np.asarray(prior_weight, np.float32)
        if pw.ndim != 3 or pw.shape[0] != n or not np.isfinite(pw).all() or (pw < 0).any():
            raise InputError(f"prior_weight must be finite, >= 0, [N={n}, h, w], got {pw.shape}")
        pw_all = _resize_maps(pw, (h, w), "prior_weight").to(device)
    c2w = c2w.to(device)

    provider = flow_provider or DISFlow()
    windows = depth_windows(n, cfg.window, cfg.overlap)
    y_out = torch.zeros(n, h, w, device=device)
    u_out = torch.zeros(n, h, w, device=device)
    w_out = torch.zeros(n, 1, 1, device=device)
    t_flow = 0.0
    stats: dict = {"windows": len(windows), "n_pairs": 0}
    tick = progress or (lambda k: None)
    for s0, s1 in windows:
        t0 = time.perf_counter()
        guide = None
        if cfg.guided_flow:
            guide = (torch.exp(y0_all[s0:s1]).cpu().numpy(), c2w[s0:s1].cpu().numpy(), K_half)
        step_flows = compute_step_flows(small[s0:s1], provider, cfg.flow, guide)
        t_flow += time.perf_counter() - t0
        stats["n_pairs"] += sum(2 * sf.fwd.shape[0] for sf in step_flows)
        # Frames shared with the previous window start from its result.
        done = (w_out[s0:s1, 0, 0] > 0)
        y_start = torch.where(done[:, None, None], y_out[s0:s1] / w_out[s0:s1].clamp_min(1e-9),
                              y0_all[s0:s1])
        y, u, wstats = _optimize_window(step_flows, c2w[s0:s1], K, y0_all[s0:s1], y_start,
                                        static_all[s0:s1], gray[s0:s1], cfg, tick,
                                        None if pw_all is None else pw_all[s0:s1])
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
                     intrinsics=K_half, stats=stats,
                     init_depth=torch.exp(-y0_all).float().cpu().numpy())
