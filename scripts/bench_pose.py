"""Pose-stage accuracy and speed through the wp-pose code path.

    python scripts/bench_pose.py --json [--skip-real] [--skip-synthetic] [--rgbd] [--simulated-prior]
                                        [--segments 0:90 90:180 ...] [--oracle-flow 0 0.3] [--draws 3]
                                        [--flow-resolution auto|half|full]

Real sequences (../shared/data): hololens-000 (373 frames, handheld indoor) and
kitti-06-first51 (driving; the target's 51 frames and three sub-ranges, see
``KITTI_RANGES``); generator sequences with exact ground truth for the dynamic
metrics. Every number comes from the files wp-pose wrote.

``--draws N`` reruns the monocular hololens video and the KITTI ranges N - 1 more times
with the focal lengths changed in their sixth significant digit (``DRAW_JITTER``), far below
any calibration's accuracy. The tracker is chaotic, so one run is one draw: the spread of
the draws says how far a difference between two runs can be read.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from eval.metrics.masks import mask_scores
from eval.metrics.trajectory import ate
from wildpose.cli.pose import main as wp_pose
from wildpose.frontend.oracle import GroundTruthFlowOperator
from wildpose.io import FileDepthPrior, open_source, parse_intrinsics, read_image, read_tum
from wildpose.pipeline import PoseConfig, estimate_poses, working_preprocessor
from wildpose.synth import SceneConfig, generate, write_tum

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"


POSE_OPTIONS: list[str] = []
"""wp-pose options added to every run of the bench (set from ``--flow-resolution``)."""


def run_cli(args: list[str]) -> float:
    t = time.perf_counter()
    if wp_pose(args + POSE_OPTIONS + ["--quiet"]) != 0:
        raise RuntimeError(f"wp-pose failed: {args}")
    return time.perf_counter() - t


DRAW_JITTER = 1e-6
"""Relative change of fx and fy from one draw to the next (``--draws``)."""


def jittered(intrinsics, draw: int) -> list[str]:
    """``--intrinsics`` values (fx, fy, cx, cy) with the focal lengths scaled by
    1 + draw * DRAW_JITTER; draw 0 is the calibration itself."""
    fx, fy, cx, cy = (float(v) for v in intrinsics)
    f = 1.0 + draw * DRAW_JITTER
    return [repr(fx * f), repr(fy * f), repr(cx), repr(cy)]


def hololens_draws(tmp: Path, draws: int) -> list[float]:
    """Full-trajectory ATE of monocular hololens for draws 1 .. draws - 1."""
    root = SHARED / "hololens-000"
    gt = np.loadtxt(root / "poses.txt").reshape(-1, 4, 4)
    intrinsics = parse_intrinsics(file=root / "K.txt").intrinsics
    res = []
    for draw in range(1, draws):
        out = tmp / f"hololens_draw{draw}"
        run_cli([str(root / "rgb"), "--intrinsics", *jittered(intrinsics, draw), "--out", str(out)])
        _, est = read_tum(out / "trajectory.tum")
        res.append(ate(est, gt).rmse)
    return res


def hololens(tmp: Path, priors: list[str]) -> dict:
    """Monocular hololens, then once per depth prior in ``priors`` (not the monocular
    target): ``sensor`` (RGB-D mode) and ``simulated`` (a mono-depth network's output,
    ``videodepth.metrics.simulate_mono_depth`` of the sensor depth)."""
    root = SHARED / "hololens-000"
    args = [str(root / "rgb"), "--intrinsics", str(root / "K.txt")]
    gt = np.loadtxt(root / "poses.txt").reshape(-1, 4, 4)
    out = tmp / "hololens"
    elapsed = run_cli(args + ["--out", str(out)])
    _, est = read_tum(out / "trajectory.tum")
    info = json.loads((out / "run.json").read_text())
    kf = np.load(out / "poses.npz")["keyframe_indices"]
    res = {"hololens_ate_m": ate(est, gt).rmse, "hololens_kf_ate_m": ate(est[kf], gt[kf]).rmse,
           "hololens_fps": len(gt) / elapsed, "hololens_s": elapsed,
           "hololens_keyframes": int(len(kf)), "hololens_loop_closures": info["counts"]["loop_closures"]}
    for prior in priors:
        folder = root / "depth"
        if prior == "simulated":
            from eval.datasets import load
            from videodepth.metrics import simulate_mono_depth

            seq = load("deepvideomvs", SHARED, "hololens-000")
            depth = simulate_mono_depth(np.stack([seq.depth(i) for i in range(len(seq))]))
            folder = tmp / "simulated_prior"
            folder.mkdir()
            for path, d in zip(seq.frame_paths, depth):
                np.save(folder / f"{path.stem}.npy", d)
        out = tmp / f"hololens_{prior}"
        run_cli(args + ["--out", str(out), "--depth-prior", str(folder)])
        _, est = read_tum(out / "trajectory.tum")
        res[f"hololens_{'rgbd' if prior == 'sensor' else 'simulated_prior'}_ate_m"] = ate(est, gt).rmse
    return res


def hololens_segments(tmp: Path, segments: list[str]) -> dict:
    """ATE of hololens frame ranges ``A:B`` (end excluded), each tracked from scratch: the
    quick check of a tracker change before the full run, whose number is one draw from a
    wide spread."""
    root = SHARED / "hololens-000"
    gt = np.loadtxt(root / "poses.txt").reshape(-1, 4, 4)
    res = {}
    for seg in segments:
        a, b = (int(v) for v in seg.split(":"))
        out = tmp / f"hololens_{a}_{b}"
        elapsed = run_cli([str(root / "rgb"), "--intrinsics", str(root / "K.txt"), "--start", str(a),
                           "--end", str(b), "--out", str(out)])
        _, est = read_tum(out / "trajectory.tum")
        res[seg] = {"ate_m": ate(est, gt[a:b]).rmse, "fps": (b - a) / elapsed}
    return {"hololens_segments": res,
            "hololens_segments_mean_ate_m": float(np.mean([r["ate_m"] for r in res.values()]))}


def hololens_oracle(noises: list[float]) -> dict:
    """Full hololens through ``estimate_poses`` with the flow of the ground-truth poses and
    sensor depth (:class:`GroundTruthFlowOperator`), at each persistent noise level (1/8-res
    pixels): the error of everything but the flow, and the tracker's time without DIS."""
    root = SHARED / "hololens-000"
    gt = np.loadtxt(root / "poses.txt").reshape(-1, 4, 4)
    source = open_source(str(root / "rgb"))
    calib = parse_intrinsics(file=root / "K.txt")
    cfg = PoseConfig()
    pre = working_preprocessor(cfg, calib, source)
    sensor = FileDepthPrior(root / "depth", pre, source=source)
    frames = [f.index for f in source]
    depth = {f: sensor.depth(f, torch.zeros(0)) for f in frames}
    by_noise = {}
    for noise in noises:
        op = GroundTruthFlowOperator.from_depth({f: gt[f] for f in frames}, depth, pre.intrinsics,
                                                noise_px=noise)
        t = time.perf_counter()
        result, _ = estimate_poses(source, calib, cfg, operator=op, progress=False)
        elapsed = time.perf_counter() - t
        kf = result.keyframe_positions
        by_noise[str(noise)] = {"ate_m": ate(result.c2w, gt).rmse, "kf_ate_m": ate(result.c2w[kf], gt[kf]).rmse,
                                "s": elapsed, "keyframes": int(len(kf)),
                                "loop_closures": result.counts["loop_closures"]}
    return {"hololens_oracle_flow": by_noise}


def _segment(text: str) -> str:
    try:
        a, b = (int(v) for v in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"a segment is START:END (frame indices), got {text!r}")
    if not 0 <= a < b - 1 or b > 373:
        raise argparse.ArgumentTypeError(f"segment {text!r} must satisfy 0 <= START < END - 1, END <= 373")
    return text


KITTI_RANGES = ["4:51", "8:51", "0:43"]
"""Sub-ranges of the 51 KITTI frames, tracked from scratch: how much of ``kitti_ate_m`` is the
draw of one start (a few frames' shift moves it by 2-4x)."""


def kitti(tmp: Path, draw: int = 0) -> dict:
    """ATE of the target's 51 frames and of ``KITTI_RANGES``; ``draw`` as :func:`jittered`."""
    root = SHARED / "kitti-06-first51"
    # calib.txt: one 3x4 projection matrix per line (optionally "P0:"-labelled); P0 = left.
    first = (root / "calib.txt").read_text().splitlines()[0].split(":")[-1]
    P0 = np.array(first.split(), dtype=np.float64).reshape(3, 4)
    K = [P0[0, 0], P0[1, 1], P0[0, 2], P0[1, 2]]
    gt34 = np.loadtxt(root / "poses.txt").reshape(-1, 3, 4)
    gt = np.tile(np.eye(4), (len(gt34), 1, 1))
    gt[:, :3] = gt34
    res, by_range = {}, {}
    for rng in ["0:51"] + KITTI_RANGES:
        a, b = (int(v) for v in rng.split(":"))
        out = tmp / f"kitti_{a}_{b}_draw{draw}"
        elapsed = run_cli([str(root / "image_l"), "--intrinsics", *jittered(K, draw), "--start", str(a),
                           "--end", str(b), "--out", str(out)])
        _, est = read_tum(out / "trajectory.tum")
        by_range[rng] = ate(est, gt[a:b]).rmse
        if rng == "0:51":
            res.update(kitti_ate_m=by_range[rng], kitti_fps=(b - a) / elapsed)
    return {**res, "kitti_ate_m_by_range": by_range,
            "kitti_ate_m_median_of_ranges": float(np.median(list(by_range.values())))}


def synthetic(tmp: Path, name: str, cfg: SceneConfig, masks: bool) -> tuple[float, float | None]:
    scene = tmp / f"{name}_scene"
    if not scene.exists():
        write_tum(generate(cfg), scene, video=False)
    out = tmp / f"{name}_{'masks' if masks else 'nomasks'}"
    K = np.loadtxt(scene / "intrinsics.txt", comments="#")
    run_cli([str(scene), "--intrinsics", *map(str, K), "--out", str(out)] + ([] if masks else ["--no-masks"]))
    t_gt, gt = read_tum(scene / "groundtruth.txt")
    _, est = read_tum(out / "trajectory.tum")
    err = ate(est, gt).rmse
    iou = None
    gt_masks = sorted((scene / "masks").glob("*.png"))
    if masks and cfg.dynamic:
        pred = np.stack([read_image(p)[..., 0] > 127 for p in sorted((out / "masks").glob("dynamic_*.png"))])
        true = np.stack([read_image(p)[..., 0] > 127 for p in gt_masks])
        iou = mask_scores(pred, true).iou
    return err, iou


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--skip-real", action="store_true")
    ap.add_argument("--skip-synthetic", action="store_true")
    ap.add_argument("--rgbd", action="store_true",
                    help="also run hololens with its sensor depth as the depth prior")
    ap.add_argument("--simulated-prior", action="store_true",
                    help="also run hololens with a simulated mono-depth prior")
    ap.add_argument("--segments", type=_segment, nargs="+", default=[], metavar="A:B",
                    help="also track these hololens frame ranges from scratch (e.g. 0:90 90:180 "
                         "180:270 270:373)")
    ap.add_argument("--oracle-flow", type=float, nargs="+", default=[], metavar="NOISE",
                    help="also track hololens with the ground truth's flow plus persistent noise "
                         "of these sizes (1/8-res pixels, e.g. 0 0.3): everything but the flow")
    ap.add_argument("--seeds", type=int, nargs="+", default=[3, 5])
    ap.add_argument("--draws", type=int, default=1,
                    help="run monocular hololens and the KITTI ranges this many times, the focal "
                         "lengths changed in their sixth significant digit each time (default 1)")
    ap.add_argument("--flow-resolution", choices=["auto", "half", "full"], default="auto",
                    help="wp-pose --flow-resolution for every run (default auto, wp-pose's)")
    args = ap.parse_args()
    if args.draws < 1:
        ap.error(f"--draws must be at least 1, got {args.draws}")
    POSE_OPTIONS[:] = ["--flow-resolution", args.flow_resolution]
    out: dict = {"flow_resolution": args.flow_resolution}
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        if not args.skip_real and SHARED.is_dir():
            out.update(hololens(tmp, ["sensor"] * args.rgbd + ["simulated"] * args.simulated_prior))
            if args.segments:
                out.update(hololens_segments(tmp, args.segments))
            if args.oracle_flow:
                out.update(hololens_oracle(args.oracle_flow))
            out.update(kitti(tmp))
            if args.draws > 1:
                holo = [out["hololens_ate_m"]] + hololens_draws(tmp, args.draws)
                kit = [out] + [kitti(tmp, draw) for draw in range(1, args.draws)]
                out.update(hololens_ate_m_draws=holo, hololens_ate_m_draws_median=float(np.median(holo)),
                           kitti_ate_m_draws=[k["kitti_ate_m"] for k in kit],
                           kitti_ate_m_median_of_ranges_draws=[k["kitti_ate_m_median_of_ranges"] for k in kit])
        if not args.skip_synthetic:
            ratios, ious, penalties = [], [], []
            for seed in args.seeds:
                dyn = SceneConfig(height=240, width=320, frames=90, motion="handheld", dynamic=3,
                                  coverage=0.3, seed=seed)
                e_m, iou = synthetic(tmp, f"dyn{seed}", dyn, True)
                e_n, _ = synthetic(tmp, f"dyn{seed}", dyn, False)
                ratios.append(e_m / e_n)
                ious.append(iou)
                sta = SceneConfig(height=240, width=320, frames=90, motion="handheld", dynamic=0, seed=seed)
                s_m, _ = synthetic(tmp, f"sta{seed}", sta, True)
                s_n, _ = synthetic(tmp, f"sta{seed}", sta, False)
                penalties.append(s_m / s_n)
            out.update(dynamic_ate_ratio=float(np.mean(ratios)), dynamic_ate_ratios=ratios,
                       dynamic_mask_iou=float(np.mean(ious)), static_mask_penalty=float(np.mean(penalties)),
                       static_mask_penalties=penalties,
                       synthetic="240x320, 90 frames, handheld; dynamic: 3 objects, 30 % coverage")
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps(out) if args.json else json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
