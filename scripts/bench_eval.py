"""Benchmark of the evaluation harness: agreement with evo on real trajectories, and speed.

    python scripts/bench_eval.py --json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from eval.io import nearest_rotation, read_matrix_rows
from eval.metrics import DepthEvalConfig, ate, depth_metrics

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def _perturbed(gt: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    r = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
    out = gt.copy()
    out[:, :3, :3] = r @ gt[:, :3, :3]
    out[:, :3, 3] = 0.4 * gt[:, :3, 3] @ r.T + rng.normal(size=3) + 0.02 * rng.standard_normal((len(gt), 3))
    return out


def _evo_gap(gt: np.ndarray, pred: np.ndarray) -> tuple[float, float, float]:
    from evo.core import metrics, trajectory

    stamps = np.arange(len(gt), dtype=float)
    ref = trajectory.PoseTrajectory3D(poses_se3=list(gt), timestamps=stamps)
    est = trajectory.PoseTrajectory3D(poses_se3=list(pred), timestamps=stamps)
    t0 = time.perf_counter()
    est.align(ref, correct_scale=True)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    t_evo = time.perf_counter() - t0
    t0 = time.perf_counter()
    ours = ate(pred, gt, "sim3").rmse
    t_ours = time.perf_counter() - t0
    return abs(ours - ape.get_statistic(metrics.StatisticsType.rmse)), t_ours, t_evo


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    out: dict = {}
    for name, rows in (("hololens-000", 4), ("kitti-06-first51", 3)):
        path = DATA / name / "poses.txt"
        if not path.is_file():
            continue
        gt = read_matrix_rows(path, rows)
        gt[:, :3, :3] = nearest_rotation(gt[:, :3, :3])
        gap, t_ours, t_evo = _evo_gap(gt, _perturbed(gt, rng))
        out[f"ate_vs_evo_abs_diff_{name}"] = gap
        out[f"ate_ms_ours_{name}"] = 1e3 * t_ours
        out[f"ate_ms_evo_{name}"] = 1e3 * t_evo
    gt = rng.uniform(0.3, 8.0, size=(100, 480, 640)).astype(np.float32)
    pred = (0.5 * gt + 0.1 + 0.05 * rng.standard_normal(gt.shape)).astype(np.float32)
    for mode in ("median_scale_shift", "lstsq_disparity"):
        t0 = time.perf_counter()
        m = depth_metrics(pred, gt, DepthEvalConfig(alignment=mode))
        out[f"depth_metrics_s_100x480x640_{mode}"] = time.perf_counter() - t0
        out[f"depth_abs_rel_{mode}"] = m.abs_rel
    print(json.dumps(out, indent=None if args.json else 2))


if __name__ == "__main__":
    main()
