"""Synthetic BA problems with exact ground truth, shared by the tests and bench_ba.py."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from ..geometry.lie import quat_conj, quat_mul, se3_exp, se3_inv, se3_mul, so3_exp, so3_log
from ..geometry.projective import projective_transform


@dataclass
class BAProblem:
    """Ground truth and exact observations of a dense BA problem.

    poses [N, 7] w2c, disps [N, h, w], intrinsics [4], ii / jj [E], targets [E, h, w, 2]
    (exact projections of the ground truth), valid [E, h, w], scene_scale (mean depth).
    """

    poses: Tensor
    disps: Tensor
    intrinsics: Tensor
    ii: Tensor
    jj: Tensor
    targets: Tensor
    valid: Tensor
    scene_scale: float

    def perturbed(self, trans: float = 0.05, rot_deg: float = 3.0, disp_frac: float = 0.2,
                  fixed: int = 2, seed: int = 1) -> tuple[Tensor, Tensor]:
        """Initial poses and disparities: poses rotated by ``rot_deg`` and moved by ``trans``
        (scene units) about random axes, disparities scaled by up to +-``disp_frac``; the
        first ``fixed`` poses stay at the ground truth (the gauge)."""
        g = torch.Generator().manual_seed(seed)
        n = self.poses.shape[0]
        dt = self.poses.dtype

        def unit(k):
            v = torch.randn(k, 3, generator=g, dtype=torch.float64)
            return (v / v.norm(dim=-1, keepdim=True)).to(dt)

        xi = torch.cat([unit(n) * trans, unit(n) * math.radians(rot_deg)], dim=-1)
        xi[:fixed] = 0
        poses = se3_mul(se3_exp(xi), self.poses)
        noise = (2 * torch.rand(self.disps.shape, generator=g, dtype=torch.float64) - 1).to(dt)
        return poses, self.disps * (1 + disp_frac * noise)


def make_problem(num_frames: int = 8, num_edges: int = 24, h: int = 24, w: int = 32,
                 dtype=torch.float64, seed: int = 0, max_gap: int = 3,
                 pure_rotation: bool = False) -> BAProblem:
    """A camera sweeping sideways past a smooth random surface 2.5-3.5 units away.

    Edges are drawn without replacement from pairs at most ``max_gap`` frames apart (both
    directions), so the graph looks like a DROID frame graph.
    """
    g = torch.Generator().manual_seed(seed)
    K = torch.tensor([0.8 * w, 0.8 * w, (w - 1) / 2, (h - 1) / 2], dtype=dtype)
    k = torch.arange(num_frames, dtype=torch.float64)
    phase = torch.rand(3, generator=g, dtype=torch.float64) * 6.28
    if pure_rotation:
        centres = torch.zeros(num_frames, 3, dtype=torch.float64)
    else:
        centres = torch.stack([0.12 * k, 0.03 * torch.sin(k + phase[0]), 0.04 * torch.cos(0.7 * k)], -1)
    rotvec = torch.stack([0.04 * torch.sin(0.8 * k + phase[1]), -0.05 * k,
                          0.03 * torch.cos(k + phase[2])], -1)
    c2w = torch.cat([centres, so3_exp(rotvec)], dim=-1)
    poses = se3_inv(c2w).to(dtype)

    yy, xx = torch.meshgrid(torch.linspace(0, 1, h, dtype=torch.float64),
                            torch.linspace(0, 1, w, dtype=torch.float64), indexing="ij")
    a = torch.rand(num_frames, 4, 1, 1, generator=g, dtype=torch.float64)
    depth = 3 + 0.35 * torch.sin(6 * xx * (0.5 + a[:, 0]) + 6 * a[:, 1]) \
        + 0.25 * torch.cos(5 * yy * (0.5 + a[:, 2]) + 6 * a[:, 3])
    disps = (1 / depth).to(dtype)

    pairs = [(i, j) for i in range(num_frames) for j in range(num_frames)
             if i != j and abs(i - j) <= max_gap]
    if num_edges > len(pairs):
        raise ValueError(f"only {len(pairs)} pairs within max_gap={max_gap}; asked {num_edges}")
    pick = torch.randperm(len(pairs), generator=g)[:num_edges]
    ii = torch.tensor([pairs[p][0] for p in pick])
    jj = torch.tensor([pairs[p][1] for p in pick])
    proj = projective_transform(poses, disps, K, ii, jj)
    return BAProblem(poses, disps, K, ii, jj, proj.coords, proj.valid, float(depth.mean()))


def pose_errors(estimate: Tensor, truth: Tensor) -> tuple[Tensor, Tensor]:
    """Per-pose rotation error (degrees) and camera-centre error of w2c SE3 [N, 7]."""
    dq = quat_mul(estimate[:, 3:7], quat_conj(truth[:, 3:7]))
    rot = so3_log(dq).norm(dim=-1) * 180 / math.pi
    centre = (se3_inv(estimate)[:, :3] - se3_inv(truth)[:, :3]).norm(dim=-1)
    return rot, centre
