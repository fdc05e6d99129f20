"""The training losses of the paper's supplement (after DROID-SLAM), one function each.

All act on one unrolled iteration; :func:`iteration_weights` gives the weight
gamma^(K - k) of iteration k = 1..K. Poses are [T, 7] world-to-camera SE3, disparities
[T, h, w] at 1/8 resolution, intrinsics [4] at 1/8 resolution, edges ii, jj [E].
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from ..geometry.lie import se3_inv, se3_log, se3_mul
from ..geometry.projective import projective_transform

__all__ = ["iteration_weights", "pose_loss", "flow_loss", "residual_loss", "mask_loss"]


def iteration_weights(iters: int, gamma: float = 0.9) -> list[float]:
    """gamma^(K - k) for k = 1..K: the last iteration counts 1, earlier ones less."""
    return [gamma ** (iters - k) for k in range(1, iters + 1)]


def _norm(x: Tensor, eps: float = 1e-12) -> Tensor:
    # A plain norm has an undefined gradient at 0, where a perfect estimate sits.
    return torch.sqrt((x * x).sum(-1) + eps)


def pose_loss(poses: Tensor, gt: Tensor, ii: Tensor, jj: Tensor) -> tuple[Tensor, dict]:
    """Geodesic error of the edges' relative poses: log(G_rel P_rel^-1) = (tau, phi) in
    se(3), G the ground truth and P the estimate; the loss is the mean over edges of
    (|tau| + |phi|) / 2. Also returns the mean |tau| and |phi| (degrees) as metrics."""
    g_rel = se3_mul(gt[jj], se3_inv(gt[ii]))
    p_rel = se3_mul(poses[jj], se3_inv(poses[ii]))
    err = se3_log(se3_mul(g_rel, se3_inv(p_rel)))
    tau, phi = _norm(err[..., :3]), _norm(err[..., 3:])
    metrics = {"rot_deg": float(phi.detach().mean()) * 180 / torch.pi,
               "trans": float(tau.detach().mean())}
    return 0.5 * (tau.mean() + phi.mean()), metrics


def flow_loss(poses: Tensor, disps: Tensor, gt_poses: Tensor, gt_disps: Tensor,
              intrinsics: Tensor, ii: Tensor, jj: Tensor) -> tuple[Tensor, dict]:
    """Mean L2 distance (1/8-res pixels) between the flow the estimate induces and the one
    the ground truth induces, over pixels with ground-truth depth that land in front of
    camera j. Also returns the share of those pixels within 1 px."""
    est = projective_transform(poses, disps, intrinsics, ii, jj).coords
    ref = projective_transform(gt_poses, gt_disps, intrinsics, ii, jj)
    valid = ref.valid & (gt_disps[ii] > 0)
    dist = _norm(est - ref.coords)
    n = valid.sum().clamp(min=1)
    loss = (dist * valid).sum() / n
    within = float(((dist < 1.0) & valid).sum()) / float(n)
    return loss, {"flow_px": float(loss.detach()), "flow_1px": within}


def residual_loss(target: Tensor, coords: Tensor, valid: Tensor) -> Tensor:
    """Mean L1 distance between the operator's target and the induced coordinates after the
    BA, over valid pixels: target, coords [E, h, w, 2], valid [E, h, w]."""
    v = valid.to(target.dtype)[..., None]
    return ((target - coords).abs() * v).sum() / (2 * v.sum()).clamp(min=1)


def mask_loss(static: Tensor, gt_static: Tensor) -> Tensor:
    """Binary cross-entropy of predicted static probabilities against the annotated static
    fraction (soft labels at cell borders), both [E, h, w] in [0, 1]."""
    return F.binary_cross_entropy(static.clamp(1e-6, 1 - 1e-6), gt_static)
