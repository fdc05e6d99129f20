#!/usr/bin/env python3
"""Where the final global BA's cost has its minimum over the focal length: an upper bound of
what refining the focal length in the BA can reach.

A generated scene (the camera motion and field of view of ``bench_calib.py``) is tracked with
its true intrinsics, with the configured frontend's flow (DIS) or the flow of the ground
truth (:class:`~wildpose.frontend.oracle.GroundTruthFlowOperator`). The last round of the
final global BA is captured: its targets, weights, damping, edges, poses and disparities.
For each focal length f = s * truth of a sweep, ``--steps`` Gauss-Newton steps of that BA with
f held fixed converge the poses and disparities; the weighted squared residual left is the
profile. A parabola through the lowest three points gives the profile's minimum: the focal
error an exact solver of this BA would reach with this flow. Then the BA with the focal
length free (``bundle_adjust_intrinsics``) runs from the truth and from ``--offsets``, to show
where its iterations go.

    python3 scripts/profile_calib.py --motion rotation --flow dis --json
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace

import numpy as np
import torch
from bench_calib import SYNTH_CASES

import wildpose.tracker.factors as factors_module
from wildpose.ba import BAConfig, IntrinsicsBAConfig, bundle_adjust, bundle_adjust_intrinsics
from wildpose.frontend.features import intrinsics_eighth
from wildpose.frontend.oracle import GroundTruthFlowOperator
from wildpose.geometry.projective import projective_transform
from wildpose.io import Calibration, frames_from_arrays
from wildpose.io.intrinsics import AutoIntrinsics
from wildpose.pipeline import PoseConfig, estimate_poses, working_preprocessor
from wildpose.synth import SceneConfig, generate
from wildpose.tracker.backend import Backend
from wildpose.tracker.calibration import focal_for_fov


class FinalBACapture:
    """Records the arguments of the BA calls made while :meth:`Backend.finish` runs; the
    last one is the final global BA's last round."""

    def __init__(self):
        self.inside = False
        self.last = None

    def install(self):
        plain, calibrating, finish = (factors_module.bundle_adjust, factors_module.bundle_adjust_intrinsics,
                                      Backend.finish)
        capture = self

        def recorder(ba):
            def recording(*args, **kwargs):
                if capture.inside and not kwargs.get("motion_only", False):
                    capture.last = (tuple(a.clone() for a in args), dict(kwargs))
                return ba(*args, **kwargs)
            return recording

        def finishing(backend, loop_pairs):
            capture.inside = True
            try:
                return finish(backend, loop_pairs)
            finally:
                capture.inside = False

        factors_module.bundle_adjust = recorder(plain)
        factors_module.bundle_adjust_intrinsics = recorder(calibrating)
        Backend.finish = finishing


def weighted_cost(poses, disps, K8, targets, weights, ii, jj, cfg: BAConfig) -> float:
    """The BA's data term: sum of weight * |target - projection|^2 (its weight scale)."""
    proj = projective_transform(poses, disps, K8, ii, jj, min_depth=cfg.min_depth)
    r = targets - proj.coords
    wt = weights * proj.valid[..., None] * cfg.weight_scale
    return float((wt * r ** 2).sum())


def scaled(K8: torch.Tensor, s: float) -> torch.Tensor:
    K = K8.clone()
    K[:2] *= s
    return K


def profile(captured, K8: torch.Tensor, scales: list[float], steps: int, offsets: list[float],
            robust: str = "none") -> dict:
    """The profile around the true 1/8-res intrinsics K8 [4] of the captured BA, re-solved
    with the robust kernel ``robust``."""
    (poses, disps, K_used, targets, weights, eta, ii, jj), kw = captured
    cfg = replace(kw["config"], iterations=steps, robust=robust)
    t0 = kw.get("t0", 1)
    costs = []
    for s in scales:
        K = scaled(K8, s)
        p, d = bundle_adjust(poses, disps, K, targets, weights, eta, ii, jj, t0=t0, config=cfg)
        costs.append(weighted_cost(p, d, K, targets, weights, ii, jj, cfg))
    k = int(np.argmin(costs))
    lo, hi = max(0, k - 1), min(len(scales), k + 2)
    if hi - lo == 3:
        a, b, _ = np.polyfit(np.log(scales[lo:hi]), costs[lo:hi], 2)
        best = float(np.exp(-b / (2 * a))) if a > 0 else scales[k]
    else:
        best = scales[k]
    free = {}
    for off in [0.0, *offsets]:
        out = bundle_adjust_intrinsics(poses, disps, scaled(K8, 1 + off), targets, weights, eta, ii, jj,
                                       t0=t0, config=cfg, calib=IntrinsicsBAConfig())
        free[f"{off:+.2f}"] = {"focal_err": float(out.intrinsics[0] / K8[0] - 1),
                               "std": float(out.posterior.std[0]) if out.posterior is not None else None,
                               "held": bool(out.posterior.held[0]) if out.posterior is not None else None}
    return {"focal_err_in_ba": float(K_used[0] / K8[0] - 1), "scales": scales, "costs": costs,
            "profile_min_err": best - 1.0,
            "edges": int(ii.numel()), "keyframes": int(poses.shape[0]), "free_ba": free}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--motion", default="rotation", help="camera motion of the generated scene")
    ap.add_argument("--frames", type=int, default=48, help="frames of the generated scene")
    ap.add_argument("--flow", choices=["dis", "oracle"], default="dis", help="the configured frontend's "
                    "flow, or the ground truth's")
    ap.add_argument("--scales", type=float, nargs="+",
                    default=[0.85, 0.9, 0.94, 0.97, 1.0, 1.03, 1.06, 1.1, 1.15], help="focal / truth sweep")
    ap.add_argument("--steps", type=int, default=30, help="Gauss-Newton steps per focal length")
    ap.add_argument("--offsets", type=float, nargs="*", default=[-0.1, 0.1],
                    help="relative starts of the free-focal BA besides the truth")
    ap.add_argument("--auto", choices=["known", "auto", "from_truth"], default="known",
                    help="the tracking run's intrinsics: the truth, --intrinsics auto, or auto from the truth's FoV")
    ap.add_argument("--robust", default="none", choices=["none", "huber", "cauchy"],
                    help="robust kernel of the re-solved BA (the tracker's global BAs use none)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    fov = dict(SYNTH_CASES)[args.motion]
    seed = [m for m, _ in SYNTH_CASES].index(args.motion)
    h, w = 240, 320
    f = focal_for_fov(fov, w)
    seq = generate(SceneConfig(height=h, width=w, frames=args.frames, motion=args.motion, dynamic=1, seed=seed,
                               intrinsics=(f, f, (w - 1) / 2, (h - 1) / 2)))
    source = frames_from_arrays(seq.rgb, seq.timestamps)
    calib = Calibration(np.asarray(seq.intrinsics, dtype=np.float64))
    cfg = PoseConfig()
    operator = None
    pre = working_preprocessor(cfg, calib, source)
    if args.flow == "oracle":
        depth = {k: torch.from_numpy(pre.depth(seq.depth[k].astype(np.float32))) for k in range(len(seq))}
        operator = GroundTruthFlowOperator.from_depth({k: seq.c2w[k] for k in range(len(seq))}, depth,
                                                      pre.intrinsics)
    capture = FinalBACapture()
    capture.install()
    given = {"known": calib, "auto": AutoIntrinsics(), "from_truth": AutoIntrinsics(fov_hint_deg=fov)}[args.auto]
    estimate_poses(source, given, cfg, operator=operator, progress=False)
    if capture.last is None:
        raise SystemExit("no final global BA ran")
    res = {"motion": args.motion, "fov_deg": fov, "flow": args.flow,
           "intrinsics": args.auto,
           **profile(capture.last, intrinsics_eighth(torch.as_tensor(pre.intrinsics, dtype=torch.float32)),
                     args.scales, args.steps, args.offsets, args.robust)}
    if args.json:
        print(json.dumps(res, indent=1))
    else:
        print(f"{args.motion} ({args.flow}, {args.auto}; the BA's focal {100 * res['focal_err_in_ba']:+.2f} %): "
              f"profile minimum {100 * res['profile_min_err']:+.2f} %; free BA "
              + ", ".join(f"from {k}: {100 * v['focal_err']:+.2f} %" for k, v in res["free_ba"].items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
