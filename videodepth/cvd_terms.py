"""The consistent-video-depth losses with closed-form gradients (:mod:`videodepth.cvd`):
the flow-pair terms and the priors against the initial disparity."""

from __future__ import annotations

import torch
from torch import Tensor

from .cvd_config import CVDConfig
from .flow import StepFlows

__all__ = ["PairTerms", "Priors"]


# ----------------------------------------------------------------------------- pair terms
class PairTerms:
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


class Priors:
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
