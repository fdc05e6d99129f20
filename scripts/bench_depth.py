"""Benchmark of the consistent-video-depth stage (videodepth.cvd) and its fusion.

    python scripts/bench_depth.py --json

Sequences:
- ``hololens-000`` (../shared/data), every 10th frame (38 frames, the paper's Bonn-style
  "stride 10"), 540x360 input, CVD at 270x180; static scene.
- generator sequences (wildpose.synth) with moving objects.

Initialisation (``"init"`` in the JSON), chosen by ``--init``:
- ``simulated`` (default): the poses are the ground truth and the initial disparity is
  simulated BA output (ground-truth depth area-downsampled to 1/8, smooth 15 % log-depth
  noise, 10 % per-frame scale error; see ``videodepth.metrics.simulate_ba_init``); the static
  probability is the ground-truth motion mask at 1/8 for generator scenes, all-static for
  hololens.
- ``wp-pose``: the real pose stage on the same frames gives the poses, the BA disparity
  (propagated to every frame, as ``wp-depth`` does) and the static probability; the ground
  truth is scaled into the reconstruction by the Sim(3) trajectory alignment. With
  ``--track-all-frames`` the pose stage tracks all 373 hololens frames and the depth stage
  gets every 10th (what ``wp-depth --depth-every 10`` does): the same 38 frames for depth,
  with poses from small baselines. The generator sequences are tracked whole either way.
  ``--inputs-cache DIR`` stores these inputs as ``DIR/<sequence>-<frames>f.npz`` (``-38of373f`` when all are tracked) and reuses them on
  later runs, so that experiments on the depth stage skip the pose stage (minutes); a
  cached file is the output of the pose stage *at the time it was written*, so delete it
  after changing the pose stage. Reported numbers come from runs without the cache.

Metrics: Abs.Rel, delta < 1.25, log-RMSE against ground truth with one median-based
scale-and-shift per sequence (eval.metrics, MegaSaM protocol), at the ground truth's
resolution (predictions upsampled bilinearly); temporal consistency with the poses the
optimiser used (ground truth, or wp-pose's with ``--init wp-pose``) on static ground-truth
pixels; mesh Chamfer distance (cm) between the TSDF mesh of the
optimised depth and the TSDF mesh of ground-truth depth, both with the same poses and masks.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from eval.datasets import load  # noqa: E402
from eval.metrics import DepthEvalConfig, depth_metrics  # noqa: E402
from videodepth.cvd import CVDConfig, optimize_depth  # noqa: E402
from videodepth.fusion import chamfer_distance, sample_mesh, tsdf_mesh  # noqa: E402
from videodepth.metrics import simulate_ba_init, temporal_consistency  # noqa: E402

INIT = ("GT poses; simulated BA disparity (GT depth at 1/8 res, 15% smooth log noise, "
        "10% per-frame scale error); static prob = GT motion mask at 1/8 (generator) / 1 (hololens)")


def _up(maps: np.ndarray, size) -> np.ndarray:
    return np.stack([cv2.resize(m, size[::-1], interpolation=cv2.INTER_LINEAR) for m in maps])


def _down_mask(mask: np.ndarray, factor: int) -> np.ndarray:
    h, w = mask.shape[1] // factor, mask.shape[2] // factor
    return np.stack([cv2.resize(m.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA) for m in mask])


def make_inputs(name: str, args) -> dict:
    """Frames, poses, intrinsics, initial disparity, static probability and ground truth."""
    tracked = None  # frames the pose stage tracks, when more than those given depth
    if name == "hololens-000":
        full = load("deepvideomvs", args.data, "hololens-000")
        sel = np.arange(0, len(full), 10)
        seq = full.subset(sel)
        rgb = np.stack(list(seq.frames()))
        gt = np.stack([seq.depth(i) for i in range(len(seq))])
        dynamic = np.zeros(gt.shape, bool)
        c2w, K = seq.gt_c2w, seq.intrinsics
        if args.track_all_frames:
            tracked = (lambda: np.stack(list(full.frames())), sel, len(full))
    else:
        from wildpose.synth import SceneConfig, generate

        seed = int(name.split("-")[-1])
        seq = generate(SceneConfig(height=240, width=320, frames=args.synth_frames, seed=seed,
                                   dynamic=2))
        rgb, gt, dynamic, c2w, K = seq.rgb, seq.depth, seq.dynamic_mask, seq.c2w, seq.intrinsics
    K = np.asarray(K, np.float64)
    if args.init == "wp-pose":
        if tracked is None:
            return _cached(args.inputs_cache, f"{name}-{len(rgb)}f",
                           lambda: _wp_pose_inputs(rgb, np.arange(len(rgb)), gt, dynamic, c2w, K))
        frames, positions, n_tracked = tracked
        return _cached(args.inputs_cache, f"{name}-{len(rgb)}of{n_tracked}f",
                       lambda: _wp_pose_inputs(frames(), positions, gt, dynamic, c2w, K))
    init = simulate_ba_init(gt, factor=8, noise=0.15, scale_jitter=0.1, seed=args.seed)
    return {"rgb": rgb, "gt": gt, "dynamic": dynamic, "c2w": c2w, "K": K,
            "init": init, "static_prob": 1.0 - _down_mask(dynamic, 8)}


def _cached(folder: str | None, name: str, compute) -> dict:
    """``compute()``'s dict of arrays, read from / written to ``folder/name.npz`` when a
    folder is given."""
    if folder is None:
        return compute()
    path = Path(folder, f"{name}.npz")
    if path.is_file():
        with np.load(path) as f:
            return {k: f[k] for k in f.files}
    inputs = compute()
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, **inputs)
    return inputs


def _wp_pose_inputs(tracked_rgb, positions, gt, dynamic, gt_c2w, K) -> dict:
    """The real pipeline's inputs: poses, BA disparity (propagated to every frame) and
    static probability from the pose stage, which tracks ``tracked_rgb``; the depth stage
    gets its frames at ``positions`` (as ``wp-depth --depth-every`` does), whose ground
    truth ``gt`` / ``gt_c2w`` is. The reconstruction has its own scale, so the ground
    truth is brought into it by the Sim(3) that aligns the trajectories at ``positions``,
    which keeps the depth metrics (median scale and shift) and the temporal check
    meaningful."""
    from eval.metrics.trajectory import align_trajectory
    from videodepth.pipeline import propagate_keyframe_disparity
    from wildpose.io import Calibration, frames_from_arrays
    from wildpose.pipeline import estimate_poses
    from wildpose.tracker.tracker import intrinsics_eighth

    res, pre = estimate_poses(frames_from_arrays(tracked_rgb), Calibration(K), progress=False)
    # The BA maps cover the working crop (a few pixels smaller than the input at most);
    # the optimiser resamples them onto the input frames' grid.
    K8 = intrinsics_eighth(torch.as_tensor(pre.intrinsics)).numpy()
    init = propagate_keyframe_disparity(res.keyframe_disps, res.keyframe_positions, res.c2w, K8,
                                        positions=positions)
    c2w = res.c2w[positions].copy()
    # Express the ground truth in the reconstruction's frame and scale.
    _, _, _, s = align_trajectory(c2w, gt_c2w)
    return {"rgb": tracked_rgb[positions], "gt": gt / s, "dynamic": dynamic, "c2w": c2w, "K": K,
            "init": init, "static_prob": res.static_prob[positions]}


def evaluate(name: str, args, cfg: CVDConfig, mesh: bool) -> dict:
    d = make_inputs(name, args)
    gt, size = d["gt"], d["gt"].shape[1:]
    t = time.perf_counter()
    res = optimize_depth(d["rgb"], d["c2w"], d["K"], d["init"], d["static_prob"], cfg)
    elapsed = time.perf_counter() - t
    pred, base = _up(res.depth, size), _up(1.0 / d["init"], size)
    proto = DepthEvalConfig(alignment="median_scale_shift")
    m_cvd, m_init = depth_metrics(pred, gt, proto), depth_metrics(base, gt, proto)
    static_gt = (gt > 0) & ~d["dynamic"]
    out = {
        "frames": int(len(gt)), "cvd_size": list(res.depth.shape[1:]),
        "absrel_init": m_init.abs_rel, "absrel_cvd": m_cvd.abs_rel,
        "delta125_init": m_init.delta1, "delta125_cvd": m_cvd.delta1,
        "logrmse_init": m_init.log_rmse, "logrmse_cvd": m_cvd.log_rmse,
        "temporal_consistency_init": temporal_consistency(base, d["c2w"], d["K"], static_gt),
        "temporal_consistency_cvd": temporal_consistency(pred, d["c2w"], d["K"], static_gt),
        "cvd_s": elapsed, "cvd_s_per_frame": elapsed / len(gt),
        "flow_s": res.stats["flow_s"], "pair_elements": res.stats.get("stage2_elements"),
    }
    if mesh:
        hd, wd = res.depth.shape[1:]
        small = np.stack([cv2.resize(f, (wd, hd), interpolation=cv2.INTER_AREA) for f in d["rgb"]])
        gt_small = np.stack([cv2.resize(g, (wd, hd), interpolation=cv2.INTER_NEAREST) for g in gt])
        static = _down_mask(d["dynamic"], 2)[:, :hd, :wd] < 0.5
        mesh_cvd = tsdf_mesh(res.depth, small, d["c2w"], res.intrinsics, static)
        mesh_gt = tsdf_mesh(gt_small, small, d["c2w"], res.intrinsics, static)
        out["mesh_chamfer_cm"] = 100 * chamfer_distance(sample_mesh(mesh_cvd, 30000),
                                                        sample_mesh(mesh_gt, 30000))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data"))
    ap.add_argument("--synth", type=int, nargs="*", default=[0, 1], help="generator seeds")
    ap.add_argument("--synth-frames", type=int, default=30)
    ap.add_argument("--stage1-iters", type=int, default=CVDConfig.stage1_iters)
    ap.add_argument("--stage2-iters", type=int, default=CVDConfig.stage2_iters)
    ap.add_argument("--si-scale", type=float, default=CVDConfig.si_scale,
                    help="scale anchor of the scale-invariant prior (0 = MegaSaM's fully invariant)")
    ap.add_argument("--grad-beta", type=float, default=CVDConfig.grad_beta,
                    help="sharpness of the gradient-matching weight (large = unweighted L1)")
    ap.add_argument("--w-normal", type=float, default=CVDConfig.w_normal,
                    help="weight of the normal term (MegaSaM: 5, for mono-depth initialisations)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--init", choices=["simulated", "wp-pose"], default="simulated",
                    help="initial poses/disparity: GT poses + degraded GT depth, or the real pose stage")
    ap.add_argument("--track-all-frames", action="store_true",
                    help="with --init wp-pose: the pose stage tracks all 373 hololens frames and "
                         "the depth stage takes every 10th (wp-depth --depth-every 10)")
    ap.add_argument("--inputs-cache", metavar="DIR",
                    help="with --init wp-pose: reuse / store the pose stage's output as DIR/<sequence>-<frames>f.npz")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cfg = CVDConfig(stage1_iters=args.stage1_iters, stage2_iters=args.stage2_iters,
                    si_scale=args.si_scale, grad_beta=args.grad_beta, w_normal=args.w_normal)
    result = {"init": INIT if args.init == "simulated" else "wp-pose (weight-free frontend)" + (
                  ", hololens: all frames tracked, depth on every 10th" if args.track_all_frames
                  else ""),
              "threads": args.threads,
              "config": {"stage1_iters": cfg.stage1_iters, "stage2_iters": cfg.stage2_iters,
                         "si_scale": cfg.si_scale, "grad_beta": cfg.grad_beta, "w_normal": cfg.w_normal,
                         "steps": list(cfg.flow.steps)},
              "sequences": {}}
    names = (["hololens-000"] if Path(args.data, "hololens-000").is_dir() else []) + \
        [f"synth-{s}" for s in args.synth]
    for k, name in enumerate(names):
        result["sequences"][name] = evaluate(name, args, cfg, mesh=name.startswith("synth") and
                                             name == f"synth-{args.synth[0]}")
        if name == "hololens-000":
            result["cvd_s_per_frame"] = result["sequences"][name]["cvd_s_per_frame"]
            result["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    seqs = result["sequences"].values()
    for key in ("absrel", "delta125", "temporal_consistency"):
        for kind in ("init", "cvd"):
            result[f"{key}_{kind}"] = float(np.mean([s[f"{key}_{kind}"] for s in seqs]))
    result["logrmse_cvd"] = float(np.mean([s["logrmse_cvd"] for s in seqs]))
    chamfer = [s["mesh_chamfer_cm"] for s in seqs if "mesh_chamfer_cm" in s]
    if chamfer:
        result["mesh_chamfer_cm"] = chamfer[0]
    result["cvd_beats_init_every_sequence"] = all(
        s["absrel_cvd"] < s["absrel_init"] and s["delta125_cvd"] > s["delta125_init"] for s in seqs)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        for name, s in result["sequences"].items():
            print(f"{name}: absrel {s['absrel_init']:.4f} -> {s['absrel_cvd']:.4f}, "
                  f"d1.25 {s['delta125_init']:.4f} -> {s['delta125_cvd']:.4f}, "
                  f"{s['cvd_s_per_frame']:.2f} s/frame")


if __name__ == "__main__":
    main()
