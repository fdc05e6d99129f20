"""Where and how a wp-pose trajectory goes wrong, window by window, against the ground truth.

    python scripts/pose_drift.py OUT_DIR GT_FILE [--window 10] [--json]

OUT_DIR is a wp-pose (or wp-depth) output folder. GT_FILE is camera-to-world poses, one
flattened row-major matrix per line (4x4 as hololens-000 / DeepVideoMVS, or 3x4 as KITTI),
one line per input frame and matched through ``poses.npz``'s frame indices; or a TUM
``groundtruth.txt`` (``timestamp tx ty tz qx qy qz qw``), matched by timestamp.

For each window of consecutive poses it prints the local scale (path length over the true
one, after the whole trajectory's Sim(3)), the mean and largest relative-rotation error of
a step, and the median error in the direction of travel
(:func:`eval.metrics.trajectory.drift_profile`). A ratio that steps from one window to the
next is scale drift; a direction 60-110 degrees off over many steps is a solution in the
wrong basin (hololens-000 tracked from frame 45 before the warm-up deferred the keyframes
its corners do not place; BENCHMARKS.md, seventeenth session).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from eval.datasets.base import read_tum_groundtruth
from eval.io import read_matrix_rows, read_prediction
from eval.metrics.trajectory import associate, ate, drift_profile
from wildpose.errors import InputError, MissingInputError, WildPoseError

TUM_MAX_GAP_S = 0.02


def _numbers_per_line(path: Path) -> int:
    for line in path.read_text().splitlines():
        line = line.split("#", 1)[0].replace(",", " ").strip()
        if line:
            return len(line.split())
    raise InputError(f"{path}: no data lines")


def matched_poses(out_dir: Path, gt_file: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(predicted c2w [N, 4, 4], true c2w [N, 4, 4], input frame index [N]) of the poses
    that have a ground truth."""
    pred = read_prediction(out_dir)
    fi = pred.frame_indices if pred.frame_indices is not None else np.arange(len(pred.c2w))
    if not Path(gt_file).is_file():
        raise MissingInputError(f"ground truth not found: {gt_file}")
    cols = _numbers_per_line(Path(gt_file))
    if cols in (12, 16):
        gt = read_matrix_rows(gt_file, cols // 4)
        if fi.max() >= len(gt):
            raise InputError(f"{gt_file} has {len(gt)} poses; the prediction reaches input frame "
                             f"{int(fi.max())}")
        keep = np.isfinite(gt[fi]).all(axis=(1, 2))
        return pred.c2w[keep], gt[fi[keep]], fi[keep]
    if cols == 8:
        t_gt, gt = read_tum_groundtruth(gt_file)
        iq, ir = associate(pred.timestamps, t_gt, TUM_MAX_GAP_S)
        return pred.c2w[iq], gt[ir], fi[iq]
    raise InputError(f"{gt_file}: {cols} numbers a line; expected 16 or 12 (a flattened 4x4 or "
                     f"3x4 pose per frame) or 8 (TUM)")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out_dir", type=Path)
    ap.add_argument("gt_file", type=Path)
    ap.add_argument("--window", type=int, default=10, help="steps per window")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    try:
        pred, gt, fi = matched_poses(args.out_dir, args.gt_file)
        if len(pred) < 2:
            raise InputError(f"only {len(pred)} predicted poses have a ground truth")
        windows = drift_profile(pred, gt, args.window)
    except WildPoseError as e:  # bad or missing input
        print(f"pose_drift: {e}", file=sys.stderr)
        return 2
    rows = [dict(frames=f"{int(fi[w.first])}-{int(fi[w.last])}", length_ratio=w.length_ratio,
                 rot_err_mean_deg=w.rot_err_mean_deg, rot_err_max_deg=w.rot_err_max_deg,
                 direction_err_median_deg=w.direction_err_median_deg) for w in windows]
    ate_m = ate(pred, gt).rmse
    if args.json:
        print(json.dumps(dict(ate_m=ate_m, poses=len(pred), windows=rows)))
        return 0
    print(f"{len(pred)} poses, ATE {ate_m:.3f} (Sim(3))")
    print(f"{'frames':>11}  {'length ratio':>12}  {'rot err mean / max (deg)':>24}  "
          f"{'direction err (deg)':>19}")
    for r in rows:
        print(f"{r['frames']:>11}  {r['length_ratio']:12.2f}  "
              f"{r['rot_err_mean_deg']:11.2f} / {r['rot_err_max_deg']:<10.2f}  "
              f"{r['direction_err_median_deg']:19.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
