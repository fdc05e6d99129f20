"""Differentiable dense bundle adjustment over keyframe poses and 1/8-res disparities.

Energy (DROID-SLAM / WildPose, paper eq. 2 and 4), for edges e = (i, j) and pixels p:

    sum_e,p  rho(|| target_e(p) - coords_e(p) ||^2_{W_e(p)})  +  alpha * sum_k,p m_k(p) (d_k(p) - prior_k(p))^2

with ``coords = proj(G_j G_i^-1 proj^-1(p, d_i(p)))`` and ``W = scale * weight`` (the
confidence times the motion mask). Each Gauss-Newton step linearises the residuals
(left perturbations of the world-to-camera poses), eliminates the disparities by the
Schur complement (their Hessian is diagonal, damped per pixel by eta), solves the reduced
camera system (dense Cholesky, or scipy.sparse for large global problems), and
back-substitutes the disparities. All of it is batched tensor algebra, so gradients flow
from the returned poses and disparities back to targets, weights, damping and the prior.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import Tensor

from ..errors import InputError
from ..geometry.lie import se3_exp, se3_mul
from ..geometry.projective import perturb_intrinsics, projective_transform
from .intrinsics import IntrinsicsBAConfig, IntrinsicsPosterior, edge_intrinsics_terms, solve_with_intrinsics
from .linear import damp, scatter_blocks_dense, scatter_vectors, solve_dense, solve_sparse
from .robust import robust_weights

__all__ = ["BAConfig", "bundle_adjust", "bundle_adjust_intrinsics", "CalibratedBA"]


@dataclass
class BAConfig:
    """Settings of :func:`bundle_adjust`. Defaults are DROID-SLAM's frontend values."""

    iterations: int = 2
    """Gauss-Newton steps per call."""
    lm: float = 1e-4
    """Relative Levenberg-Marquardt damping of the reduced camera system (backend: 1e-5)."""
    ep: float = 0.1
    """Absolute damping of the reduced camera system (backend: 1e-2)."""
    weight_scale: float = 1e-3
    """Factor on the edge weights (DROID's 0.001), which sets their balance against eta,
    ep and the prior."""
    damping_scale: float = 1.0
    """Factor on the per-pixel disparity damping ``eta`` that the caller passes. Smaller
    lets weakly observed disparities (far points, short baselines) move further per step;
    eta also holds them near where they were, so it trades convergence for stability."""
    prior_weight: float = 0.05
    """alpha of the disparity-prior term (metric depth prior: 0.05)."""
    min_disp: float = 1e-3
    """Disparities are clamped to at least this after every step."""
    min_depth: float = 0.2
    """Validity threshold of the projection (see projective_transform)."""
    robust: str = "none"
    """Robust kernel applied by IRLS: "none", "huber" or "cauchy"."""
    robust_scale: float = 1.0
    """Kernel scale in pixels of the residual norm."""
    solver: str = "auto"
    """"dense", "sparse", or "auto" (sparse for more than ``sparse_min_poses`` free poses
    when no gradient is needed)."""
    sparse_min_poses: int = 64


def _check(name: str, t: Tensor, shape: tuple, ref: Tensor, finite: bool = True) -> None:
    if not isinstance(t, Tensor):
        raise InputError(f"bundle_adjust: `{name}` must be a torch.Tensor, got {type(t).__name__}")
    if t.dim() != len(shape) or any(s is not None and s != d for s, d in zip(shape, t.shape)):
        want = "[" + ", ".join("*" if s is None else str(s) for s in shape) + "]"
        raise InputError(f"bundle_adjust: `{name}` has shape {list(t.shape)}, expected {want}")
    if t.device != ref.device:
        raise InputError(f"bundle_adjust: `{name}` is on {t.device}, `poses` on {ref.device}")
    if t.is_floating_point() and t.dtype != ref.dtype:
        raise InputError(f"bundle_adjust: `{name}` is {t.dtype}, `poses` is {ref.dtype}")
    # One reduction instead of an elementwise isfinite pass: NaN or inf anywhere makes the
    # sum non-finite (finite data cannot overflow float32 here).
    if finite and t.is_floating_point() and not torch.isfinite(t.sum()):
        raise InputError(f"bundle_adjust: `{name}` contains NaN or inf")


def _validate(poses, disps, intrinsics, targets, weights, eta, ii, jj, prior, prior_mask):
    if not isinstance(poses, Tensor) or poses.dim() != 2 or poses.shape[1] != 7:
        raise InputError(f"bundle_adjust: `poses` must be [N, 7] SE3, got "
                         f"{list(poses.shape) if isinstance(poses, Tensor) else type(poses)}")
    if not poses.is_floating_point():
        raise InputError("bundle_adjust: `poses` must be floating point")
    n = poses.shape[0]
    _check("poses", poses, (n, 7), poses)
    _check("disps", disps, (n, None, None), poses)
    h, w = disps.shape[1:]
    _check("intrinsics", intrinsics, (4,) if intrinsics.dim() == 1 else (n, 4), poses)
    e = ii.shape[0] if isinstance(ii, Tensor) and ii.dim() == 1 else None
    if e is None:
        raise InputError("bundle_adjust: `ii` must be a 1-D tensor of keyframe indices")
    for name, idx in (("ii", ii), ("jj", jj)):
        _check(name, idx, (e,), poses)
        if idx.dtype not in (torch.int64, torch.int32):
            raise InputError(f"bundle_adjust: `{name}` must be an integer tensor, got {idx.dtype}")
        if e and (int(idx.min()) < 0 or int(idx.max()) >= n):
            raise InputError(f"bundle_adjust: `{name}` indexes outside 0..{n - 1}")
    _check("targets", targets, (e, h, w, 2), poses)
    _check("weights", weights, (e, h, w, 2), poses)
    _check("eta", eta, (n, h, w), poses)
    if prior is not None:
        _check("prior", prior, (n, h, w), poses)
        if prior_mask is not None:
            _check("prior_mask", prior_mask, (n, h, w), poses)


def bundle_adjust(poses: Tensor, disps: Tensor, intrinsics: Tensor, targets: Tensor,
                  weights: Tensor, eta: Tensor, ii: Tensor, jj: Tensor, *, t0: int = 1,
                  prior: Tensor | None = None, prior_mask: Tensor | None = None,
                  motion_only: bool = False, config: BAConfig | None = None
                  ) -> tuple[Tensor, Tensor]:
    """Run ``config.iterations`` damped Gauss-Newton steps of dense BA.

    Args:
        poses: [N, 7] world-to-camera SE3 of the keyframes.
        disps: [N, h, w] disparity maps (1/8 resolution).
        intrinsics: [4] or [N, 4] at the resolution of ``disps``.
        targets: [E, h, w, 2] target pixel coordinates in frame jj[e] of each pixel of ii[e].
        weights: [E, h, w, 2] non-negative confidence (already multiplied by motion masks).
        eta: [N, h, w] per-pixel damping of the disparities.
        ii, jj: [E] source / target keyframe of each edge.
        t0: poses with index < t0 are held fixed (the gauge).
        prior: optional [N, h, w] prior disparity (1 / metric depth); enters with
            ``config.prior_weight`` where ``prior_mask`` (bool or [0, 1] weight; default:
            prior > 0) holds. Pass None to switch the term off (final global BA).
        motion_only: optimise the poses alone, disparities fixed.
        config: :class:`BAConfig`.

    Returns:
        (poses [N, 7], disps [N, h, w]) after the update; inputs are not modified.
    """
    cfg = config or BAConfig()
    ii, jj, targets, weights, eta, groups, prior_mask = _prepared(
        poses, disps, intrinsics, targets, weights, eta, ii, jj, prior, prior_mask, cfg)
    for _ in range(cfg.iterations):
        poses, disps, _ = _gauss_newton_step(poses, disps, intrinsics, targets, weights, eta, ii,
                                             jj, groups, t0, prior, prior_mask, motion_only, cfg)
    return poses, disps


class CalibratedBA(NamedTuple):
    """Result of :func:`bundle_adjust_intrinsics`: poses [N, 7], disps [N, h, w], intrinsics
    [4] and the intrinsics variables' :class:`~wildpose.ba.intrinsics.IntrinsicsPosterior`
    at the last step."""

    poses: Tensor
    disps: Tensor
    intrinsics: Tensor
    posterior: IntrinsicsPosterior | None


def bundle_adjust_intrinsics(poses: Tensor, disps: Tensor, intrinsics: Tensor, targets: Tensor,
                             weights: Tensor, eta: Tensor, ii: Tensor, jj: Tensor, *, t0: int = 1,
                             prior: Tensor | None = None, prior_mask: Tensor | None = None,
                             config: BAConfig | None = None,
                             calib: IntrinsicsBAConfig | None = None) -> CalibratedBA:
    """:func:`bundle_adjust` with the intrinsics [4], shared by all keyframes, as variables
    too (``calib.variables``: the focal length, or the focal length and principal point).
    Not differentiable through the intrinsics' update (inference only)."""
    cfg, kcfg = config or BAConfig(), calib or IntrinsicsBAConfig()
    if intrinsics.dim() != 1:
        raise InputError("bundle_adjust_intrinsics: the intrinsics are shared, give them as [4]")
    if kcfg.variables not in (1, 3):
        raise InputError(f"bundle_adjust_intrinsics: variables must be 1 or 3, got {kcfg.variables}")
    ii, jj, targets, weights, eta, groups, prior_mask = _prepared(
        poses, disps, intrinsics, targets, weights, eta, ii, jj, prior, prior_mask, cfg)
    posterior = None
    for _ in range(cfg.iterations):
        poses, disps, (intrinsics, posterior) = _gauss_newton_step(
            poses, disps, intrinsics, targets, weights, eta, ii, jj, groups, t0, prior,
            prior_mask, False, cfg, kcfg)
    return CalibratedBA(poses, disps, intrinsics, posterior)


def _prepared(poses, disps, intrinsics, targets, weights, eta, ii, jj, prior, prior_mask, cfg: BAConfig):
    """Checked inputs, the edges in :func:`_edge_groups` order with their groups, the scaled
    damping and the prior's mask."""
    _validate(poses, disps, intrinsics, targets, weights, eta, ii, jj, prior, prior_mask)
    ii, jj = ii.long(), jj.long()
    if prior is not None and prior_mask is None:
        prior_mask = prior > 0
    if cfg.damping_scale != 1.0:
        eta = eta * cfg.damping_scale
    order, groups = _edge_groups(ii, poses.shape[0])
    return ii[order], jj[order], targets[order], weights[order], eta, groups, prior_mask


def _sum_xy(x: Tensor, dim: int = -1) -> Tensor:
    """Sum over the x/y residual axis (size 2) of ``x``: an explicit add of the two slices
    is 2-3x faster on CPU than ``sum`` over a short strided axis, with the same result."""
    a, b = x.unbind(dim)
    return a + b


def _edge_groups(ii: Tensor, n: int) -> tuple[Tensor, list[tuple[Tensor, int, int]]]:
    """Order of the edges ``ii`` [E] by (out-degree of the source frame, source frame), and
    the groups of source frames with equal out-degree c as (frames [F], first edge, c): in
    that order, each group's out-edges are the contiguous block of F * c edges from the
    first, frame by frame, so its Schur terms are one batched product without padding."""
    counts = torch.bincount(ii, minlength=n)
    order = torch.argsort(counts[ii] * n + ii, stable=True)
    groups, start = [], 0
    for c in torch.unique(counts[counts > 0]).tolist():
        frames = torch.nonzero(counts == c).flatten()
        groups.append((frames, start, c))
        start += frames.numel() * c
    return order, groups


# Edges linearised together. The per-edge Jacobian maps ([E, 6, 2hw] floats, several of
# them at once) are the largest temporaries of a step; built one chunk at a time, a global
# BA over thousands of edges holds only the reduced terms of all of them (Bj: [E, 6, hw]).
# A window BA (up to ~170 edges at 1/8 of 384x512) is one chunk. Smaller chunks were
# measured slower on CPU (more, smaller products), not faster.
_CHUNK_ELEMENTS = 1 << 20


def _chunks(ne: int, hw: int) -> list[slice]:
    size = max(1, _CHUNK_ELEMENTS // (2 * hw))
    return [slice(s, min(s + size, ne)) for s in range(0, ne, size)] or [slice(0, 0)]


def _linearise(poses, disps, intrinsics, targets, weights, ii, jj, motion_only, cfg: BAConfig,
               kvars: int = 0):
    """Per-edge terms of the normal equations for a chunk of edges: Hjj [E, 6, 6], vj [E, 6],
    the adjoints [E, 6, 6] that give the i-blocks (Ji = -Jj adj), and, unless motion_only
    (then None), the disparity terms Ce, ge [E, hw] and the coupling Bj [E, 6, hw] of the
    target pose with the source disparities; with ``kvars`` intrinsics variables also their
    terms (:func:`~wildpose.ba.intrinsics.edge_intrinsics_terms`), the weighted squared
    residual and the number of weighted measurements (else None)."""
    ne = ii.shape[0]
    hw = disps.shape[1] * disps.shape[2]
    proj = projective_transform(poses, disps, intrinsics, ii, jj, jacobians=True,
                                min_depth=cfg.min_depth, intrinsics_vars=kvars)
    r = targets - proj.coords  # [E, h, w, 2]
    wt = weights * proj.valid[..., None] * cfg.weight_scale
    if cfg.robust != "none":
        wt = wt * robust_weights(r, cfg.robust, cfg.robust_scale)
    # Channel-first [E, ., 2hw] (u rows, then v rows), as the Jacobians come: every product
    # below is a contiguous row operation or a batched matmul reducing over pixels.
    r = r.permute(0, 3, 1, 2).reshape(ne, 2 * hw, 1)
    wt = wt.permute(0, 3, 1, 2).reshape(ne, 1, 2 * hw)
    Jj = proj.Jj.reshape(ne, 6, 2 * hw)
    wJj = Jj * wt
    Hjj = wJj @ Jj.transpose(1, 2)
    vj = (wJj @ r)[..., 0]
    if motion_only:
        return Hjj, vj, proj.adj, None, None, None, None
    Jd = proj.Jd.reshape(ne, 1, 2 * hw)
    wJd = wt * Jd
    Ce = _sum_xy((wJd * Jd).reshape(ne, 2, hw), dim=1)
    ge = _sum_xy((wJd * r.reshape(ne, 1, 2 * hw)).reshape(ne, 2, hw), dim=1)
    Bj = _sum_xy((wJj * Jd).reshape(ne, 6, 2, hw), dim=2)
    extra = None
    if kvars:
        terms = edge_intrinsics_terms(proj.Jk.reshape(ne, kvars, 2 * hw), wt, r, wJj, Jd)
        extra = (*terms, (wt[:, 0] * r[..., 0] ** 2).sum(), (wt > 0).sum())
    return Hjj, vj, proj.adj, Ce, ge, Bj, extra


def _joined(parts: tuple) -> Tensor | None:
    if parts[0] is None:
        return None
    return parts[0] if len(parts) == 1 else torch.cat(parts)


def _joined_intrinsics(parts: tuple):
    """The chunks' intrinsics terms joined: Hkk [k, k] and vk [k] summed over edges, Hjk and
    Bk per edge, the weighted squared residual and the measurement count summed."""
    Hkk, vk, Hjk, Bk, cost, count = zip(*parts)
    return (sum(h.sum(0) for h in Hkk), sum(v.sum(0) for v in vk), torch.cat(Hjk), torch.cat(Bk),
            float(sum(cost)), int(sum(count)))

def _gauss_newton_step(poses, disps, intrinsics, targets, weights, eta, ii, jj, groups, t0,
                       prior, prior_mask, motion_only, cfg: BAConfig,
                       kcfg: IntrinsicsBAConfig | None = None):
    """One damped Gauss-Newton step; edges come ordered as :func:`_edge_groups` says. With
    ``kcfg``, the intrinsics are variables too; returns (poses, disps, None) or (poses,
    disps, (intrinsics, posterior))."""
    n, h, w = disps.shape
    hw = h * w
    ne = ii.shape[0]
    dev, dt = poses.device, poses.dtype

    # Free pose variables: poses at or after t0 that some edge touches.
    touched = torch.zeros(n, dtype=torch.bool, device=dev)
    touched[ii] = True
    touched[jj] = True
    touched[:t0] = False
    pose_ids = torch.nonzero(touched).flatten()
    num_p = pose_ids.numel()
    pvar = torch.full((n,), -1, dtype=torch.long, device=dev)
    pvar[pose_ids] = torch.arange(num_p, device=dev)

    kvars = kcfg.variables if kcfg is not None else 0
    lin = [_linearise(poses, disps, intrinsics, targets[c], weights[c], ii[c], jj[c],
                      motion_only, cfg, kvars) for c in _chunks(ne, hw)]
    Hjj, vj, adj, Ce, ge, Bj = (_joined(parts) for parts in list(zip(*lin))[:6])
    if kvars:
        Hkk, vk, Hjk, Bk, cost, count = _joined_intrinsics([part[6] for part in lin])
        kidx, kblk = [pvar[jj], pvar[ii]], [Hjk, -adj.transpose(1, 2) @ Hjk]
    adjT = adj.transpose(1, 2)  # Ji = -Jj adj, so every i-block follows from the j-block per edge.
    Hij = -adjT @ Hjj
    Hii = -Hij @ adj
    vi = -(adjT @ vj[..., None])[..., 0]

    pi, pj = pvar[ii], pvar[jj]
    rows = [pi, pi, pj, pj]
    cols = [pi, pj, pi, pj]
    blocks = [Hii, Hij, Hij.transpose(1, 2), Hjj]
    vidx = [pi, pj]
    vvec = [vi, vj]

    if not motion_only:
        Bi = -adjT @ Bj
        # Disparity variables are the frames that are the source of an edge, eliminated
        # group by group (frames with equal out-degree, see _edge_groups).
        eliminated = []
        for frames, first, c in groups:
            nf = frames.numel()
            edges = slice(first, first + nf * c)
            C = Ce[edges].reshape(nf, c, hw).sum(1) + eta[frames].reshape(nf, hw)
            g = ge[edges].reshape(nf, c, hw).sum(1)
            if prior is not None:
                a = cfg.prior_weight * prior_mask[frames].reshape(nf, hw).to(dt)
                C = C + a
                g = g + a * (prior[frames] - disps[frames]).reshape(nf, hw)
            Q = 1.0 / C
            # Pose-disparity coupling [nf, (1 + c) * 6, hw]: slot 0 is the frame's own pose
            # (summed over its out-edges), slot 1 + s the target pose of its s-th out-edge.
            Bje = Bj[edges].reshape(nf, c, 6, hw)
            Bie = Bi[edges].reshape(nf, c, 6, hw).sum(1, keepdim=True)
            B = torch.cat([Bie, Bje], 1).reshape(nf, -1, hw)
            bpose = torch.cat([pvar[frames][:, None], pvar[jj[edges]].reshape(nf, c)], 1)
            # Schur complement: subtract B Q B^T per frame, all slot pairs at once. Slots
            # of fixed poses (-1) are computed and dropped below.
            S = (B * Q[:, None]) @ B.transpose(1, 2)
            S = S.reshape(nf, c + 1, 6, c + 1, 6).transpose(2, 3).reshape(-1, 6, 6)
            rows.append(bpose[:, :, None].expand(-1, c + 1, c + 1).reshape(-1))
            cols.append(bpose[:, None, :].expand(-1, c + 1, c + 1).reshape(-1))
            blocks.append(-S)
            vidx.append(bpose.reshape(-1))
            vvec.append(-(B @ (Q * g)[..., None]).reshape(-1, 6))
            Bkf = None
            if kvars:
                # The intrinsics couple with every disparity frame: their Schur terms.
                Bkf = Bk[edges].reshape(nf, c, kvars, hw).sum(1)
                BkQ = Bkf * Q[:, None]
                kidx.append(bpose.reshape(-1))
                kblk.append(-(B @ BkQ.transpose(1, 2)).reshape(-1, 6, kvars))
                Hkk = Hkk - (BkQ @ Bkf.transpose(1, 2)).sum(0)
                vk = vk - (BkQ * g[:, None]).sum((0, 2))
            eliminated.append((frames, bpose, B, Q, g, Bkf))

    rows, cols, blocks = torch.cat(rows), torch.cat(cols), torch.cat(blocks)
    vidx, vvec = torch.cat(vidx), torch.cat(vvec)
    ok = (rows >= 0) & (cols >= 0)
    rows, cols, blocks = rows[ok], cols[ok], blocks[ok]
    okv = vidx >= 0
    b = scatter_vectors(num_p, vidx[okv], vvec[okv])

    use_sparse = cfg.solver == "sparse" or (
        cfg.solver == "auto" and num_p > cfg.sparse_min_poses and not blocks.requires_grad)
    if use_sparse:
        def solve(rhs, lm=cfg.lm, ep=cfg.ep):
            return solve_sparse(num_p, rows, cols, blocks, rhs, lm, ep)
    else:
        H = scatter_blocks_dense(num_p, rows, cols, blocks) if num_p else None

        def solve(rhs, lm=cfg.lm, ep=cfg.ep):
            if lm == cfg.lm and ep == cfg.ep:
                return solve_dense(damp(H, lm, ep), rhs)
            return solve_dense(damp(H.double(), lm, ep), rhs.double())
    dk = None
    if kvars:
        kidx, kblk = torch.cat(kidx), torch.cat(kblk)
        okk = kidx >= 0
        Hpk = kblk.new_zeros(num_p, 6, kvars).index_add(0, kidx[okk], kblk[okk]).reshape(-1, kvars)
        sigma2 = cost / max(count - 6 * num_p - kvars, 1)
        def solve_light(rhs):
            return solve(rhs, kcfg.information_lm, 0.0)

        dx, dk, posterior = solve_with_intrinsics(solve, solve_light, b, Hpk, Hkk, vk, sigma2, kcfg)
    elif num_p == 0:
        dx = b.new_zeros(0)
    else:
        dx = solve(b)
    dx = dx.reshape(num_p, 6)

    new_poses = poses
    if num_p:
        updated = se3_mul(se3_exp(dx), poses[pose_ids])
        new_poses = poses.index_copy(0, pose_ids, updated)
    if motion_only:
        return new_poses, disps, None

    # Back-substitution: dz = Q (g - B^T dx - Bk^T dk) per disparity frame.
    dxp = torch.cat([dx, dx.new_zeros(1, 6)])  # fixed poses (-1) -> zero
    new_disps = disps
    for frames, bpose, B, Q, g, Bkf in eliminated:
        rhs = g - (dxp[bpose].reshape(len(frames), 1, -1) @ B)[:, 0]
        if Bkf is not None:
            rhs = rhs - (dk @ Bkf)
        dz = Q * rhs
        new_d = (disps[frames] + dz.reshape(-1, h, w)).clamp(min=cfg.min_disp)
        new_disps = new_disps.index_copy(0, frames, new_d)
    if kvars:
        return new_poses, new_disps, (perturb_intrinsics(intrinsics, dk), posterior)
    return new_poses, new_disps, None

