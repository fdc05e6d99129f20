"""Dense BA speed: per-iteration time for window, small and global problems, and the speedup
over scipy.optimize.least_squares solving the same problem to the same final cost.

    python scripts/bench_ba.py --json
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import statistics
import time

import numpy as np
import scipy.optimize
import scipy.sparse
import torch

from wildpose.ba import BAConfig, bundle_adjust
from wildpose.ba.problems import make_problem
from wildpose.geometry import projective_transform, se3_exp, se3_mul
from wildpose.runtime import tune_allocator


def time_iterations(pb, cfg, repeats, dtype=torch.float32):
    p0, d0 = pb.perturbed()
    w = torch.ones_like(pb.targets)
    eta = torch.full_like(pb.disps, 1e-4)
    times = []
    for _ in range(repeats + 1):
        t = time.perf_counter()
        bundle_adjust(p0, d0, pb.intrinsics, pb.targets, w, eta, pb.ii, pb.jj, t0=1, config=cfg)
        times.append(time.perf_counter() - t)
    return 1000 * statistics.median(times[1:])  # the first call warms up allocators


def noisy_problem():
    pb = make_problem(8, 24, h=24, w=32, seed=3, dtype=torch.float64)
    g = torch.Generator().manual_seed(0)
    targets = pb.targets + 0.2 * torch.randn(pb.targets.shape, generator=g, dtype=torch.float64)
    p0, d0 = pb.perturbed(trans=0.02, rot_deg=1.0, seed=4)
    return pb, targets, p0, d0


def cost(pb, poses, disps, targets, scale):
    proj = projective_transform(poses, disps, pb.intrinsics, pb.ii, pb.jj)
    return float(((targets - proj.coords) ** 2 * proj.valid[..., None]).sum() * scale)


def scipy_solve(pb, targets, p0, d0, scale):
    n, h, w = pb.disps.shape
    fixed = 2
    npose = 6 * (n - fixed)
    sw = math.sqrt(scale)

    def residuals(x):
        x = torch.from_numpy(x)
        xi = torch.cat([torch.zeros(fixed, 6, dtype=x.dtype), x[:npose].reshape(-1, 6)])
        poses = se3_mul(se3_exp(xi), p0)
        proj = projective_transform(poses, x[npose:].reshape(n, h, w), pb.intrinsics, pb.ii, pb.jj)
        return ((targets - proj.coords) * proj.valid[..., None] * sw).reshape(-1).numpy()

    # Jacobian structure: each residual of edge e depends on the poses ii[e], jj[e] and the
    # disparity of its own pixel in frame ii[e].
    e = pb.ii.numel()
    rows, cols = [], []
    res_idx = np.arange(e * h * w * 2).reshape(e, h * w, 2)
    for k in range(e):
        r = res_idx[k].reshape(-1)
        for f in (int(pb.ii[k]), int(pb.jj[k])):
            if f >= fixed:
                npose_cols = np.arange(6 * (f - fixed), 6 * (f - fixed) + 6)
                rows.append(np.repeat(r, 6))
                cols.append(np.tile(npose_cols, r.size))
        dcol = npose + int(pb.ii[k]) * h * w + np.arange(h * w)
        rows.append(res_idx[k].reshape(-1))
        cols.append(np.repeat(dcol, 2))
    sparsity = scipy.sparse.coo_matrix((np.ones(sum(len(r) for r in rows)),
                                        (np.concatenate(rows), np.concatenate(cols))),
                                       shape=(e * h * w * 2, npose + n * h * w))
    x0 = np.concatenate([np.zeros(npose), d0.reshape(-1).numpy()])
    t = time.perf_counter()
    sol = scipy.optimize.least_squares(residuals, x0, jac_sparsity=sparsity, method="trf",
                                       x_scale="jac", ftol=1e-12, xtol=1e-12, gtol=1e-12)
    return time.perf_counter() - t, float((sol.fun ** 2).sum()), int(sol.nfev)


def ours_to_cost(pb, targets, p0, d0, target_cost, scale, max_iters=200):
    cfg = BAConfig(iterations=1, lm=1e-6, ep=1e-6, weight_scale=scale)
    w = torch.ones_like(targets)
    eta = torch.full_like(pb.disps, 1e-9)
    p, d = p0, d0
    t = time.perf_counter()
    for it in range(1, max_iters + 1):
        p, d = bundle_adjust(p, d, pb.intrinsics, targets, w, eta, pb.ii, pb.jj, t0=2, config=cfg)
        c = cost(pb, p, d, targets, scale)
        if c <= target_cost * (1 + 1e-6):
            break
    return time.perf_counter() - t, c, it


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--threads", type=int, default=torch.get_num_threads())
    ap.add_argument("--default-allocator", action="store_true",
                    help="leave glibc's malloc as it is (the command-line tools tune it)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    tuned = not args.default_allocator and tune_allocator()

    out = {"threads": args.threads, "dtype": "float32", "allocator_tuned": tuned}
    window = make_problem(25, 150, h=48, w=64, seed=0, dtype=torch.float32, max_gap=6)
    out["window_iter_ms"] = time_iterations(window, BAConfig(iterations=1, solver="dense"), 10)
    small = make_problem(8, 24, h=48, w=64, seed=1, dtype=torch.float32)
    out["small_iter_ms"] = time_iterations(small, BAConfig(iterations=1, solver="dense"), 10)
    glob = make_problem(300, 1500, h=48, w=64, seed=2, dtype=torch.float32, max_gap=4)
    out["global_iter_ms"] = time_iterations(glob, BAConfig(iterations=1, solver="sparse"), 3)
    del glob

    pb, targets, p0, d0 = noisy_problem()
    scale = 1e-3
    t_scipy, c_scipy, nfev = scipy_solve(pb, targets, p0, d0, scale)
    t_ours, c_ours, iters = ours_to_cost(pb, targets, p0, d0, c_scipy, scale)
    out.update(scipy_s=t_scipy, scipy_cost=c_scipy, scipy_nfev=nfev, ours_s=t_ours,
               ours_cost=c_ours, ours_iterations=iters, speedup_vs_scipy=t_scipy / t_ours,
               scipy_problem="8 keyframes, 24 edges, 24x32, 0.2 px target noise, float64")
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    if args.json:
        print(json.dumps(out))
    else:
        for k, v in out.items():
            print(f"{k:>20}: {v}")


if __name__ == "__main__":
    main()
