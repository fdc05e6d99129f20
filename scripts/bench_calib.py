#!/usr/bin/env python3
"""Benchmark of unknown intrinsics (``wp-pose --intrinsics auto``).

Each sequence runs three times through wp-pose: with its true intrinsics (the reference),
with ``--intrinsics auto`` (withheld), and with ``--intrinsics auto --fov-hint`` at the true
field of view (the focal length free but started from the truth: the upper bound of what the
refinement reaches). Reported per sequence: the estimated focal length's error against the
truth and its standard deviation, ATE of each run, the ATE ratio auto / known, and the time
auto adds. Targets: focal within 3 %, ATE ratio within 1.25, time added under 15 %.

Sequences: generated scenes (one per camera motion, known focal length of 40-90 degrees of
field of view), hololens-000 and the first 51 KITTI-06 frames from /work/shared/data (skipped
when absent).

    python3 scripts/bench_calib.py --json [--max-frames N] [--only synth,hololens,kitti]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np
from bench_pose import SHARED, run_cli

from eval.metrics.trajectory import ate
from wildpose.io import parse_intrinsics, read_tum
from wildpose.synth import SceneConfig, generate, write_tum
from wildpose.tracker.calibration import focal_for_fov, fov_for_focal

FOCAL_TARGET = 0.03
ATE_RATIO_TARGET = 1.25
TIME_TARGET = 0.15

# (camera motion, horizontal field of view in degrees) of the generated scenes.
SYNTH_CASES = [("handheld", 45.0), ("rotation", 80.0), ("rotation_multi", 60.0), ("lateral", 55.0),
               ("orbital", 70.0), ("spiral", 90.0), ("vertical", 65.0), ("linear", 50.0)]
# A static camera has no trajectory to align (its degenerate case is in tests/test_calib.py).


def _ate(est: np.ndarray, gt: np.ndarray) -> float:
    """Sim(3)-aligned ATE; without alignment for a camera that only turns (no centres to align)."""
    still = np.ptp(gt[:, :3, 3], axis=0).max() < 1e-9
    return float(ate(est, gt, alignment="none" if still else "sim3").rmse)


def run_three(tmp: Path, name: str, args: list[str], K: np.ndarray, width: int, gt: np.ndarray) -> dict:
    """Known, auto and auto-from-the-truth runs of one sequence."""
    out = {}
    true_fov = fov_for_focal(float(K[0]), width)
    variants = {"known": ["--intrinsics", *map(repr, map(float, K))], "auto": ["--intrinsics", "auto"],
                "auto_from_truth": ["--intrinsics", "auto", "--fov-hint", repr(true_fov)]}
    for key, extra in variants.items():
        folder = tmp / f"{name}_{key}"
        elapsed = run_cli(args + extra + ["--out", str(folder)])
        _, est = read_tum(folder / "trajectory.tum")
        res = {"ate_m": _ate(est, gt[: len(est)]), "s": elapsed}
        if key != "known":
            calib = json.loads((folder / "run.json").read_text())["calibration"]
            f = calib["intrinsics_input"][0]
            res.update(focal=f, focal_err=f / float(K[0]) - 1.0, focal_std=calib["focal_std"],
                       constrained=calib["constrained"], start_method=calib["start_method"],
                       start_focal_err=calib["start"][0] / calib["intrinsics"][0] * f / float(K[0]) - 1.0)
        out[key] = res
    auto, known = out["auto"], out["known"]
    out["true_focal"], out["true_fov_deg"] = float(K[0]), true_fov
    out["ate_ratio"] = auto["ate_m"] / max(known["ate_m"], 1e-9)
    out["time_added"] = auto["s"] / known["s"] - 1.0
    out["meets"] = {"focal": abs(auto["focal_err"]) <= FOCAL_TARGET, "ate": out["ate_ratio"] <= ATE_RATIO_TARGET,
                    "time": out["time_added"] <= TIME_TARGET}
    return out


def synthetic(tmp: Path, frames: int, motions: set[str] | None) -> dict:
    res = {}
    h, w = 240, 320
    for k, (motion, fov) in enumerate(SYNTH_CASES):
        if motions and motion not in motions:
            continue
        f = focal_for_fov(fov, w)
        scene = tmp / f"synth_{motion}"
        cfg = SceneConfig(height=h, width=w, frames=frames, motion=motion, dynamic=1, seed=k,
                          intrinsics=(f, f, (w - 1) / 2, (h - 1) / 2))
        write_tum(generate(cfg), scene, video=False)
        _, gt = read_tum(scene / "groundtruth.txt")
        K = np.loadtxt(scene / "intrinsics.txt", comments="#")
        res[f"synth_{motion}"] = run_three(tmp, f"synth_{motion}", [str(scene)], K, w, gt)
        print(json.dumps({f"synth_{motion}": res[f"synth_{motion}"]}), file=sys.stderr, flush=True)
    return res


def hololens(tmp: Path, data: Path, max_frames: int | None) -> dict:
    root = data / "hololens-000"
    if not root.exists():
        return {}
    K = parse_intrinsics(file=root / "K.txt").intrinsics
    gt = np.loadtxt(root / "poses.txt").reshape(-1, 4, 4)
    args = [str(root / "rgb")] + ([] if max_frames is None else ["--max-frames", str(max_frames)])
    from wildpose.io import open_source

    width = open_source(str(root / "rgb")).input_size[1]
    return {"hololens": run_three(tmp, "hololens", args, K, width, gt)}


def kitti(tmp: Path, data: Path) -> dict:
    root = data / "kitti-06-first51"
    if not root.exists():
        return {}
    K = parse_intrinsics(file=root / "calib.txt").intrinsics
    gt34 = np.loadtxt(root / "poses.txt").reshape(-1, 3, 4)
    gt = np.tile(np.eye(4), (len(gt34), 1, 1))
    gt[:, :3] = gt34
    from wildpose.io import open_source

    width = open_source(str(root / "image_l")).input_size[1]
    return {"kitti": run_three(tmp, "kitti", [str(root / "image_l")], K, width, gt)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--only", default="synth,hololens,kitti", help="comma-separated sequences to run")
    ap.add_argument("--max-frames", type=int, default=None, help="hololens: only the first N frames")
    ap.add_argument("--data", type=Path, default=SHARED, help="folder of hololens-000 and kitti-06-first51")
    ap.add_argument("--motions", default="", help="comma-separated camera motions of the generated "
                    "scenes (default: all)")
    ap.add_argument("--synth-frames", type=int, default=60, help="frames of each generated scene")
    args = ap.parse_args()
    only = set(args.only.split(","))
    res: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        if "synth" in only:
            res.update(synthetic(tmp, args.synth_frames, set(filter(None, args.motions.split(",")))))
        if "hololens" in only:
            res.update(hololens(tmp, args.data, args.max_frames))
        if "kitti" in only:
            res.update(kitti(tmp, args.data))
    res["all_targets_met"] = bool(res) and all(all(v["meets"].values()) for v in res.values() if isinstance(v, dict))
    if args.json:
        print(json.dumps(res, indent=1))
    else:
        for name, v in res.items():
            if isinstance(v, dict):
                a = v["auto"]
                print(f"{name:24s} focal err {a['focal_err']:+.3f} (std {a['focal_std']:.3g}, from truth "
                      f"{v['auto_from_truth']['focal_err']:+.3f})  ATE known {v['known']['ate_m']:.4f} auto "
                      f"{a['ate_m']:.4f} (x{v['ate_ratio']:.2f})  time +{100 * v['time_added']:.0f}%")
    return 0


if __name__ == "__main__":
    sys.exit(main())
