"""Frame distance and the choice of edges (temporal neighbours, proximity with NMS)."""

from __future__ import annotations

import torch
from torch import Tensor

from ..geometry.lie import quat_to_matrix, se3_inv, se3_mul
from ..geometry.projective import pixel_rays

FAR = 1000.0
MIN_DEPTH = 0.2
"""Points whose depth in the target frame, relative to the source (projective_transform's
``min_depth``), is below this do not count."""


def frame_distance(poses: Tensor, disps: Tensor, intrinsics: Tensor, ii: Tensor, jj: Tensor,
                   beta: float = 0.3, stride: int = 4, min_valid: float = 0.3,
                   chunk: int = 4096) -> Tensor:
    """DROID-SLAM's frame distance [E], bidirectional: the mean over pixels of
    ``beta * |flow(full pose)| + (1 - beta) * |flow(translation only)|`` in 1/8-res pixels,
    averaged over (i, j) and (j, i); ``FAR`` where too few pixels are valid.

    poses [N, 7] w2c, disps [N, h, w], intrinsics [4] at 1/8 resolution. The mean is taken
    over every ``stride``-th pixel of every ``stride``-th row (the flow of a rigid motion
    is smooth), and edges go ``chunk`` at a time, so the all-pairs distances of a global
    graph stay cheap and bounded in memory.
    """
    if ii.numel() == 0:
        return torch.zeros(0, dtype=disps.dtype)
    d = disps[:, ::stride, ::stride]
    n_px = d.shape[1] * d.shape[2]
    # Rays of the sampled pixels at their own coordinates: all four intrinsics / stride.
    rays = pixel_rays(d.shape[1], d.shape[2], intrinsics / stride)  # [1, 3, P]
    fx, fy = float(intrinsics[0]), float(intrinsics[1])

    def flow_norm(X):  # [E, 3, P] points in the target camera -> |flow|, valid
        valid = X[:, 2] > MIN_DEPTH
        z = torch.where(valid, X[:, 2], torch.ones_like(X[:, 2]))
        du = fx * (X[:, 0] / z - rays[:, 0])
        dv = fy * (X[:, 1] / z - rays[:, 1])
        return torch.sqrt(du * du + dv * dv), valid

    out = []
    for s in range(0, ii.numel(), chunk):
        src = torch.cat([ii[s:s + chunk], jj[s:s + chunk]])
        dst = torch.cat([jj[s:s + chunk], ii[s:s + chunk]])
        Gij = se3_mul(poses[dst], se3_inv(poses[src]))
        td = Gij[:, :3, None] * d[src].reshape(-1, 1, n_px)
        full, valid_f = flow_norm(quat_to_matrix(Gij[:, 3:]) @ rays + td)
        trans, valid_t = flow_norm(rays + td)
        both = (valid_f & valid_t).to(d.dtype)
        num = ((beta * full + (1 - beta) * trans) * both).sum(1)
        cnt = both.sum(1)
        dist = torch.where(cnt > min_valid * n_px, num / cnt.clamp(min=1), torch.full_like(num, FAR))
        half = dist.numel() // 2
        out.append(0.5 * (dist[:half] + dist[half:]))
    return torch.cat(out)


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
