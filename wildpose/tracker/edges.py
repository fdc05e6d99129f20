"""Frame distance and the choice of edges (temporal neighbours, proximity with NMS)."""

from __future__ import annotations

import torch
from torch import Tensor

from ..geometry.lie import se3_identity, se3_inv, se3_mul
from ..geometry.projective import pixel_grid, projective_transform

FAR = 1000.0


def frame_distance(poses: Tensor, disps: Tensor, intrinsics: Tensor, ii: Tensor, jj: Tensor,
                   beta: float = 0.3, stride: int = 2, min_valid: float = 0.3) -> Tensor:
    """DROID-SLAM's frame distance [E], bidirectional: the mean over pixels of
    ``beta * |flow(full pose)| + (1 - beta) * |flow(translation only)|`` in 1/8-res pixels,
    averaged over (i, j) and (j, i); ``FAR`` where too few pixels are valid.

    poses [N, 7] w2c, disps [N, h, w], intrinsics [4] at 1/8 resolution; ``stride`` samples
    every stride-th pixel for speed.
    """
    if ii.numel() == 0:
        return torch.zeros(0, dtype=disps.dtype)
    d = disps[:, ::stride, ::stride]
    K = intrinsics / stride
    K = torch.stack([K[0], K[1], (intrinsics[2] + 0.5) / stride - 0.5, (intrinsics[3] + 0.5) / stride - 0.5])
    src = torch.cat([ii, jj])
    dst = torch.cat([jj, ii])
    e = src.numel()
    Gij = se3_mul(poses[dst], se3_inv(poses[src]))
    Gt = Gij.clone()
    Gt[:, 3:] = torch.tensor([0, 0, 0, 1], dtype=Gij.dtype)
    ident = se3_identity(e, dtype=poses.dtype, device=poses.device)
    # Pairs become (identity -> G_ij) problems on their own, so both motions share one call.
    fake_poses = torch.cat([ident, Gij, Gt])
    fake_disps = torch.cat([d[src], d[src], d[src]])
    a = torch.arange(e)
    proj = projective_transform(fake_poses, fake_disps, K, torch.cat([a, a]),
                                torch.cat([a + e, a + 2 * e]))
    grid = pixel_grid(d.shape[1], d.shape[2], d.dtype, d.device)
    mag = (proj.coords - grid).norm(dim=-1)
    valid = proj.valid.float()
    full, trans = mag[:e], mag[e:]
    both_valid = valid[:e] * valid[e:]
    num = ((beta * full + (1 - beta) * trans) * both_valid).sum((1, 2))
    cnt = both_valid.sum((1, 2))
    dist = torch.where(cnt > min_valid * full[0].numel(), num / cnt.clamp(min=1), torch.full_like(num, FAR))
    half = ii.numel()
    return 0.5 * (dist[:half] + dist[half:])


def proximity_edges(poses: Tensor, disps: Tensor, intrinsics: Tensor, new: range,
                    window: range, radius: int, nms: int, thresh: float, beta: float,
                    max_edges: int, existing: set[tuple[int, int]]) -> list[tuple[int, int]]:
    """Edges from the keyframes in ``new`` to those in ``window`` (positions), both directions.

    Every pair closer than ``radius`` in position is linked; further pairs are taken in
    order of increasing frame distance while the distance is below ``thresh``, each
    suppressing pairs within ``nms`` positions of it (DROID-SLAM's proximity factors).
    Pairs in ``existing`` are neither added again nor suppressing. At most ``max_edges``
    directed edges are returned.
    """
    cand = [(i, j) for i in new for j in window if i > j or (j not in new and i != j)]
    cand = [(max(i, j), min(i, j)) for i, j in cand]
    cand = sorted(set(cand))
    edges: list[tuple[int, int]] = []
    suppressed: set[tuple[int, int]] = set()

    def take(i, j):
        for a, b in ((i, j), (j, i)):
            if (a, b) not in existing:
                edges.append((a, b))
        for di in range(-nms, nms + 1):
            for dj in range(-nms, nms + 1):
                suppressed.add((i + di, j + dj))

    far = []
    for i, j in cand:
        if i - j <= radius:
            take(i, j)
        else:
            far.append((i, j))
    for i, j in cand:
        if (i, j) in existing or (j, i) in existing:
            suppressed.add((i, j))
    if far:
        ii = torch.tensor([p[0] for p in far])
        jj = torch.tensor([p[1] for p in far])
        dist = frame_distance(poses, disps, intrinsics, ii, jj, beta)
        for k in torch.argsort(dist).tolist():
            if float(dist[k]) > thresh or len(edges) >= max_edges:
                break
            i, j = far[k]
            if (i, j) in suppressed:
                continue
            take(i, j)
    return edges[:max_edges]
