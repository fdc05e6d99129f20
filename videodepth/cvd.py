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
from dataclasses import dataclass, field
from typing import Callable

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from wildpose.errors import InputError
from wildpose.runtime import check_device

from .flow import DISFlow, FlowConfig, FlowProvider, StepFlows, compute_step_flows

__all__ = ["CVDConfig", "CVDResult", "optimize_depth", "align_prior_scale", "half_resolution",
           "scale_intrinsics"]


@dataclass
class CVDConfig:
    """Settings of the consistent-depth optimisation.

    Attributes:
        flow: flow pairs and validity thresholds (:class:`~videodepth.flow.FlowConfig`).
        stage1_iters, stage1_lr: Adam over per-frame log-scale and shift (MegaSaM: 100, 1e-2).
        stage1_stride: pixel subgrid step of the pair terms in stage 1 (2 parameters per frame
            need few pixels).
        stage2_iters, stage2_lr: Adam over per-pixel log disparity and u (MegaSaM: 400
            iterations at 5e-3 on disparity; fewer here, for speed, with a higher rate on
            log disparity and a cosine decay; BENCHMARKS.md has the accuracy at this setting).
        lr_final: final learning rate as a fraction of the initial one (cosine decay).
        target_refresh: the pair targets (frame j's disparity at the flow target) and the
            gradient-matching weights are re-computed every this many iterations.
        w_ratio, w_flow, w_si, w_grad, w_normal: loss weights (MegaSaM: 1, 0.2, 1, 2, 5).
            w_normal is 0 here by default: the normal term holds the initialisation's
            surface orientation, and at the optimisation's resolution orientation is very
            sensitive to relief (at fx = 250 px a log-depth slope of 2 % per pixel is a
            tilt of about 80 degrees), so it pins whatever shape error the start has: the
            interpolation and noise of BA disparity upsampled from 1/8 resolution, and a
            depth prior's smooth warps (with a simulated mono-depth prior, delta1.25 0.97 /
            0.99 at 0 against 0.88 / 0.90 at 5 and 0.91 / 0.92 at 1; with the BA start
            the benchmarks lose most of their gain at 5; BENCHMARKS.md).
        si_scale: kappa of the scale-invariant prior ``var(g) + kappa * mean(g)^2`` per frame
            (``g`` = log disparity minus its reference). MegaSaM's kappa = 0 leaves a frame's
            scale free, so a frame that no flow constrains drifts at Adam's step size on
            round-off gradients; a small kappa keeps such frames at the reference's scale
            while frames with pair evidence still move (Eigen et al.'s lambda = 1 - kappa).
        grad_beta: sharpness of the gradient-matching weight ``1 - exp(-grad_beta * d)``, d
            the change of local log-disparity relief since the initialisation (MegaSaM: 5).
        u_log_weight: c in ``r * u + c * log(1 / u)`` (0.25).
        u_init_max: initial u = clip(min(static_prob, u_init_max), 1e-3, 1) (MegaSaM clips
            the motion probability to <= 0.5).
        guided_flow: start each flow from the one that the poses and the initial disparity
            induce (large camera motions; see :class:`~videodepth.flow.DISFlow`).
        min_rel_depth: a pair point counts only where its depth in camera j exceeds this
            fraction of its depth in camera i (DROID-SLAM's 0.2), i.e. it is in front.
        gate_px, gate_rel: a flow vector is dropped when the starting geometry (initial
            disparity and poses) reprojects its source pixel farther than
            ``gate_px + gate_rel * |flow|`` pixels from its target (DIS passes the
            forward-backward check on some wrong flows of large motions).
        edge_sigma: edge-aware normal weight ``exp(-|grad I| / edge_sigma)`` (I in [0, 1]).
        window, overlap: frames per optimisation window and frames shared by consecutive
            windows (memory grows with ``window``, not with the video length).
        device: ``"cpu"``, ``"cuda"``, ...; None = CPU. Flows (OpenCV) always run on the CPU.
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
    si_scale: float = 0.15
    w_grad: float = 2.0
    w_normal: float = 0.0
    grad_beta: float = 5.0
    u_log_weight: float = 0.25
    u_init_max: float = 0.5
    guided_flow: bool = True
    min_rel_depth: float = 0.2
    gate_px: float = 3.0
    gate_rel: float = 0.1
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
        if not 0 <= self.si_scale <= 1:
            raise InputError(f"si_scale must be in [0, 1], got {self.si_scale}")
        if not 0 < self.u_init_max <= 1:
            raise InputError(f"u_init_max must be in (0, 1], got {self.u_init_max}")
        if self.device is not None:
            check_device(self.device)


@dataclass
class CVDResult:
    """Output of :func:`optimize_depth` (numpy, at the optimisation resolution h x w).

    Attributes:
        depth: ``[N, h, w]`` float32 depth in the poses' unit (1 / disparity).
        uncertainty: ``[N, h, w]`` float32 in [0, 1): ``1 - u``; 0 = fully trusted, near 1
            = inconsistent across views or moving.
        intrinsics: ``[4]`` (fx, fy, cx, cy) of the h x w maps.
        stats: timings (s), iteration counts, final loss values.
        init_depth: ``[N, h, w]`` float32, the initial disparity as the optimiser took it
            (resampled to h x w, unknown values filled), as depth.
    """

    depth: np.ndarray
    uncertainty: np.ndarray
    intrinsics: np.ndarray
    stats: dict
    init_depth: np.ndarray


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
class _PairTerms:
    """The flow-pair losses of one window on a pixel subgrid, with closed-form gradients.

    Only pixels with a valid flow and a non-zero static weight are kept (a flat list of E
    elements over all pairs), so sparse overlaps cost little. For an element with source
    ray r and disparity x, the point in camera j is ``a + t x`` (``a = R_ji r``); with the
    flow target normalised as ``(nu, nv)``, the flow residual is ``(A + B x) / z`` pixels
    per axis, ``z = a_z + t_z x`` being the point's depth in j relative to its depth in i.

    Attributes:
        src: ``[E]`` flat index into the ``[n, hs, ws]`` subgrid of the source pixel.
        corner, fu, fv: ``[E]`` flat index into ``[n, h, w]`` of the top-left neighbour of the
            flow target in the target frame, and the bilinear fractions.
        Au, Bu, Av, Bv, az, tz, weight: ``[E]`` terms above; weight = static probability of
            the source pixel (validity is implied by membership).
    """

    def __init__(self, step_flows: list[StepFlows], c2w: Tensor, K: Tensor, static: Tensor,
                 y_gate: Tensor, stride: int, cfg: CVDConfig) -> None:
        n, h, w = y_gate.shape
        dev = c2w.device
        fx, fy, cx, cy = K.tolist()
        w2c = torch.linalg.inv(c2w)
        rows = torch.arange(0, h, stride, device=dev)
        cols = torch.arange(0, w, stride, device=dev)
        self.shape = (n, len(rows), len(cols))
        self.size, self.stride = (h, w), stride
        st = static[:, ::stride, ::stride]
        x_gate = torch.exp(y_gate[:, ::stride, ::stride])
        parts: dict[str, list[Tensor]] = {}
        for sf in step_flows:
            s = sf.step
            for f0, t0, flow, valid in ((0, s, sf.fwd, sf.fwd_valid), (s, 0, sf.bwd, sf.bwd_valid)):
                m = n - s
                flow = torch.from_numpy(flow[:, ::stride, ::stride]).to(dev)
                keep = torch.from_numpy(valid[:, ::stride, ::stride]).to(dev) & (st[f0:f0 + m] > 0)
                p, r, c = keep.nonzero(as_tuple=True)
                rel = (w2c[t0:t0 + m] @ c2w[f0:f0 + m]).float()[p]  # [E, 4, 4] T_ji
                u, v = cols[c].float(), rows[r].float()
                ray = torch.stack([(u - cx) / fx, (v - cy) / fy, torch.ones_like(u)], -1)
                a = (rel[:, :3, :3] @ ray[:, :, None])[:, :, 0]
                t = rel[:, :3, 3]
                fl = flow[p, r, c]
                tu, tv = u + fl[:, 0], v + fl[:, 1]
                nu, nv = (tu - cx) / fx, (tv - cy) / fy
                # Gate: a flow that the starting geometry misses by far is an outlier (DIS
                # on textureless or barely overlapping frames passes the FB check wrongly).
                pt = a + t * x_gate[f0 + p, r, c, None]
                miss = torch.hypot(fx * (pt[:, 0] / pt[:, 2] - nu),
                                   fy * (pt[:, 1] / pt[:, 2] - nv))
                ok = (pt[:, 2] > cfg.min_rel_depth) & \
                    (miss < cfg.gate_px + cfg.gate_rel * fl.norm(dim=1))
                p, r, c, u, v, a, t, tu, tv, nu, nv = (
                    q[ok] for q in (p, r, c, u, v, a, t, tu, tv, nu, nv))
                u0 = tu.floor().clamp(0, w - 2)
                v0 = tv.floor().clamp(0, h - 2)
                for key, val in (
                        ("src", ((f0 + p) * self.shape[1] + r) * self.shape[2] + c),
                        ("corner", ((t0 + p) * h + v0.long()) * w + u0.long()),
                        ("fu", tu - u0), ("fv", tv - v0),
                        ("Au", fx * (a[:, 0] - nu * a[:, 2])), ("Bu", fx * (t[:, 0] - nu * t[:, 2])),
                        ("Av", fy * (a[:, 1] - nv * a[:, 2])), ("Bv", fy * (t[:, 1] - nv * t[:, 2])),
                        ("az", a[:, 2]), ("tz", t[:, 2]), ("weight", st[f0 + p, r, c])):
                    parts.setdefault(key, []).append(val)
        empty = torch.zeros(0, device=dev)
        for key in ("src", "corner", "fu", "fv", "Au", "Bu", "Av", "Bv", "az", "tz", "weight"):
            vals = parts.get(key, [])
            setattr(self, key, torch.cat(vals) if vals else
                    (empty.long() if key in ("src", "corner") else empty))
        self.norm = max(float(self.weight.sum()), 1.0)
        self.log_dt = torch.zeros_like(self.az)

    def __len__(self) -> int:
        return int(self.src.numel())

    def refresh(self, y_full: Tensor) -> None:
        """Bilinear log disparity of the target frames at the flow targets (no gradient)."""
        flat = y_full.reshape(-1)
        w = self.size[1]
        c, fu, fv = self.corner, self.fu, self.fv
        top = flat[c] * (1 - fu) + flat[c + 1] * fu
        bottom = flat[c + w] * (1 - fu) + flat[c + w + 1] * fu
        self.log_dt = top * (1 - fv) + bottom * fv

    def grads(self, y_grid: Tensor, u: Tensor, cfg: CVDConfig) -> tuple[Tensor, Tensor, dict]:
        """Normalised pair loss and its gradients.

        Args:
            y_grid: ``[n, hs, ws]`` log disparity on the subgrid.
            u: ``[n, hs, ws]`` uncertainty weight on the subgrid.
        Returns:
            gradients w.r.t. ``y_grid`` and ``u`` (``[n, hs, ws]``) and the loss terms
            (pairs: total; ratio, flow: means over the weighted elements).
        """
        y = y_grid.reshape(-1)
        ys = y[self.src]
        xs = torch.exp(ys)
        us = u.reshape(-1)[self.src]
        z = self.az + self.tz * xs
        wgt = self.weight * (z > cfg.min_rel_depth)
        z = z.clamp_min(cfg.min_rel_depth)
        lr = ys - torch.log(z) - self.log_dt  # log of the disparity ratio d_ij / d_j
        e = torch.exp(lr.abs())
        ratio = e - 1
        d_ratio = torch.sign(lr) * e * self.az / z  # d ratio / d y
        ru = (self.Au + self.Bu * xs) / z
        rv = (self.Av + self.Bv * xs) / z
        fl = torch.sqrt(ru * ru + rv * rv + 1e-8)
        # d r / d x = (B a_z - A t_z) / z^2 per axis; times x for d / d y.
        cu = self.Bu * self.az - self.Au * self.tz
        cv = self.Bv * self.az - self.Av * self.tz
        d_flow = xs * (ru * cu + rv * cv) / (fl * z * z)
        res = cfg.w_ratio * ratio + cfg.w_flow * fl
        wsum = cfg.w_ratio + cfg.w_flow
        g_y = torch.zeros_like(y).index_add_(
            0, self.src, wgt * us * (cfg.w_ratio * d_ratio + cfg.w_flow * d_flow))
        g_u = torch.zeros_like(y).index_add_(
            0, self.src, wgt * (res - cfg.u_log_weight * wsum / us))
        loss = (wgt * (us * res - cfg.u_log_weight * wsum * torch.log(us))).sum() / self.norm
        terms = {"pairs": float(loss), "ratio": float((wgt * ratio).sum()) / self.norm,
                 "flow": float((wgt * fl).sum()) / self.norm}
        return g_y.view(self.shape) / self.norm, g_u.view(self.shape) / self.norm, terms


# ----------------------------------------------------------------------------- priors
def _forward_diff(x: Tensor, dim: int) -> Tensor:
    # x(p + e_dim) - x(p), zero on the last slice; same shape as x.
    out = torch.zeros_like(x)
    n = x.shape[dim]
    out.narrow(dim, 0, n - 1).copy_(x.narrow(dim, 1, n - 1) - x.narrow(dim, 0, n - 1))
    return out


def _forward_diff_adjoint(g: Tensor, dim: int, out: Tensor) -> None:
    # out += D^T g for D = _forward_diff(., dim).
    n = g.shape[dim]
    gk = g.narrow(dim, 0, n - 1)
    out.narrow(dim, 1, n - 1).add_(gk)
    out.narrow(dim, 0, n - 1).sub_(gk)


class _Priors:
    """Scale-invariant, gradient and normal losses of log disparity y against the init y0.

    All three have closed-form gradients (no autograd, no per-iteration graph):
    - si: per-frame variance of ``g = y - y0`` (invariant to a per-frame scale);
    - grad: ``mean beta_k(p) |g_k(p + e) - g_k(p)|`` along u and v of the subsampled
      ``g_k = g[::k, ::k]`` for k in (1, 2, 4, 8), averaged; as in MegaSaM the weight
      ``beta_k = 1 - exp(-grad_beta * | |grad y_k| - |grad y0_k| |)`` (``|grad| = |d_u| + |d_v|``)
      is held fixed between :meth:`refresh` calls, so the term only acts where the
      optimisation changed the local relief, not against every small smooth correction;
    - normal: ``alpha * (1 - n . n0)``. For a pinhole camera the normal of the surface
      ``D(u, v) r(u, v)`` is parallel to ``(fx y_u, fy y_v, 1 - (u - cx) y_u - (v - cy) y_v)``
      with ``y = -log D`` (forward differences), so it needs only two finite differences;
      alpha = ``exp(-|grad I| / edge_sigma)`` keeps image edges free to crease.
    """

    SCALES = (1, 2, 4, 8)

    def __init__(self, y0: Tensor, gray: Tensor, K: Tensor, cfg: CVDConfig,
                 weight: Tensor | None = None) -> None:
        # weight: optional [n, h, w] per-pixel weight of the si and gradient terms.
        n, h, w = y0.shape
        fx, fy, cx, cy = K.tolist()
        dev = y0.device
        self.fx, self.fy = fx, fy
        self.au = (torch.arange(w, dtype=torch.float32, device=dev) - cx)[None, None, :]
        self.av = (torch.arange(h, dtype=torch.float32, device=dev) - cy)[None, :, None]
        self.y0 = y0
        self.n0 = self._normals(y0)[0]
        self.relief0 = [self._relief(y0[:, ::k, ::k]) for k in self.SCALES]
        self.wk = [None if weight is None else weight[:, ::k, ::k] for k in self.SCALES]
        self.weight = weight
        self.beta = [torch.ones_like(r) if wk is None else wk.clone() for r, wk in zip(self.relief0, self.wk)]
        edges = _forward_diff(gray, 2).abs() + _forward_diff(gray, 1).abs()
        alpha = torch.exp(-edges / cfg.edge_sigma)
        alpha[:, -1, :] = 0  # no forward difference on the last row / column
        alpha[:, :, -1] = 0
        self.alpha = alpha
        self.cfg = cfg

    @staticmethod
    def _relief(y: Tensor) -> Tensor:
        return _forward_diff(y, 2).abs_().add_(_forward_diff(y, 1).abs_())

    def refresh(self, y: Tensor) -> None:
        """Re-weights the gradient-matching term from the current log disparity ``y``."""
        self.beta = [torch.exp(-self.cfg.grad_beta * (self._relief(y[:, ::k, ::k]) - r0).abs_())
                     .neg_().add_(1) for k, r0 in zip(self.SCALES, self.relief0)]
        if self.weight is not None:
            self.beta = [b.mul_(wk) for b, wk in zip(self.beta, self.wk)]

    def _normals(self, y: Tensor) -> tuple[list[Tensor], Tensor]:
        # Components of the unit normals (3 x [n, h, w]) and 1 / |m|.
        yu, yv = _forward_diff(y, 2), _forward_diff(y, 1)
        m2 = (1 - self.au * yu).sub_(self.av * yv)
        m0, m1 = yu.mul_(self.fx), yv.mul_(self.fy)
        inv = (m0 * m0).add_(m1 * m1).add_(m2 * m2).clamp_min_(1e-18).rsqrt_()
        return [m0.mul_(inv), m1.mul_(inv), m2.mul_(inv)], inv

    def grads(self, y: Tensor) -> tuple[float, Tensor, dict]:
        """Weighted prior loss and its gradient w.r.t. ``y`` ``[n, h, w]``."""
        cfg = self.cfg
        count = float(y.numel())
        g = y - self.y0
        # Scale invariant with a weak scale anchor: mean over frames of
        # var(g) + si_scale * mean(g)^2, i.e. mean(g^2) - (1 - si_scale) mean(g)^2.
        mean = g.mean((1, 2), keepdim=True)
        grad = g - (1 - cfg.si_scale) * mean
        si = float((g - mean).pow(2).mean() + cfg.si_scale * mean.pow(2).mean())
        grad.mul_(2 * cfg.w_si / count)
        if self.weight is not None:
            grad.mul_(self.weight)
        # Multi-scale gradient matching on the subgrids g[::k, ::k] (cost ~ 1/k^2).
        gm = 0.0
        for k, beta in zip(self.SCALES, self.beta):
            gk = g[:, ::k, ::k]
            acc = grad if k == 1 else torch.zeros_like(gk)
            scale = cfg.w_grad / (len(self.SCALES) * gk.numel())
            for dim in (1, 2):
                dk = _forward_diff(gk, dim)
                gm += float((beta * dk.abs()).sum()) / gk.numel()
                _forward_diff_adjoint(dk.sign_().mul_(beta).mul_(scale), dim, acc)
            if k > 1:
                grad[:, ::k, ::k] += acc
        gm /= len(self.SCALES)
        normal = 0.0
        if cfg.w_normal > 0:  # d(1 - n.n0)/dm = -(n0 - (n.n0) n) / |m|
            nrm, inv = self._normals(y)
            cos = nrm[0] * self.n0[0] + nrm[1] * self.n0[1] + nrm[2] * self.n0[2]
            normal = float((self.alpha * (1 - cos)).sum()) / count
            a = inv.mul_(self.alpha).mul_(-cfg.w_normal / count)
            dm = [(n0 - cos * nk).mul_(a) for n0, nk in zip(self.n0, nrm)]
            g_yu = dm[0].mul_(self.fx).sub_(self.au * dm[2])
            g_yv = dm[1].mul_(self.fy).sub_(self.av * dm[2])
            _forward_diff_adjoint(g_yu, 2, grad)
            _forward_diff_adjoint(g_yv, 1, grad)
        loss = cfg.w_si * si + cfg.w_grad * gm + cfg.w_normal * normal
        return loss, grad, {"si": si, "grad": gm, "normal": normal}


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
    pairs = _PairTerms(step_flows, c2w, K, static, y_start, st, cfg)
    stats["stage1_elements"] = len(pairs)
    sub = (slice(None), slice(None, None, st), slice(None, None, st))
    priors = _Priors(y0[sub].contiguous(), gray[sub].contiguous(), K / st, cfg,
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
    priors = _Priors(y_init, gray, K, cfg, prior_weight)
    pairs = _PairTerms(step_flows, c2w, K, static, y_init, 1, cfg)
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


def _windows(n: int, size: int, overlap: int) -> list[tuple[int, int]]:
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
    K_half = scale_intrinsics(intrinsics, (H, W), (h, w))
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
    windows = _windows(n, cfg.window, cfg.overlap)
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
