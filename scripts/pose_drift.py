"""Where and how a wp-pose trajectory goes wrong, window by window, against the ground truth.

    python scripts/pose_drift.py OUT_DIR GT_FILE [--window 10] [--depth DIR] [--json]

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
its corners do not place; docs/decisions.md).

With ``--depth DIR`` (true depth maps, one file per input frame in sorted order, in
``--depth-units`` per metre: by default 1000 for .png, 1 for .npy / .npz) it adds the depth
scale of the window's keyframes (:func:`eval.metrics.depth.keyframe_depth_scale`, times
the trajectory's Sim(3) scale): 1 where their depth maps agree with the aligned
trajectory. A window whose length ratio and depth scale step together has a map whose
depth drifted (hololens-000's blurred turn 130-145: the keyframes' depth stayed at the
map's old value while the true depth halved).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from eval.datasets.base import read_tum_groundtruth
from eval.io import read_matrix_rows, read_prediction
from eval.metrics.depth import keyframe_depth_scale
from eval.metrics.trajectory import associate, ate, drift_profile
from wildpose.errors import InputError, MissingInputError, WildPoseError
from wildpose.io.depth_prior import DEPTH_EXTENSIONS, read_depth_file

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


def keyframe_depth_scales(out_dir: Path, depth_dir: Path, units: float | None
                          ) -> tuple[np.ndarray, np.ndarray]:
    """(input frame index [K], depth scale [K]) of the keyframes in ``out_dir``'s
    ``keyframes.npz``, against the true depth files of ``depth_dir``."""
    kf_file = Path(out_dir) / "keyframes.npz"
    if not kf_file.is_file():
        raise MissingInputError(f"{kf_file} not found (a wp-pose output folder has it)")
    if not Path(depth_dir).is_dir():
        raise MissingInputError(f"depth folder not found: {depth_dir}")
    files = sorted(p for p in Path(depth_dir).iterdir() if p.suffix.lower() in DEPTH_EXTENSIONS)
    pred = read_prediction(out_dir)
    with np.load(kf_file) as kf:
        disps, positions = kf["disps"], kf["keyframe_indices"].astype(np.int64)
    fi = pred.frame_indices if pred.frame_indices is not None else np.arange(len(pred.c2w))
    frames = fi[positions]
    if len(frames) and frames.max() >= len(files):
        raise InputError(f"{depth_dir} has {len(files)} depth files; the keyframes reach input "
                         f"frame {int(frames.max())}")
    scale = None if units is None else float(units)
    true = [read_depth_file(files[f], scale) for f in frames]
    return frames, keyframe_depth_scale(disps, true)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out_dir", type=Path)
    ap.add_argument("gt_file", type=Path)
    ap.add_argument("--window", type=int, default=10, help="steps per window")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--depth", type=Path, metavar="DIR",
                    help="true depth maps, one per input frame (sorted): adds the keyframes' "
                         "depth scale")
    ap.add_argument("--depth-units", type=float, default=None, metavar="N",
                    help="stored depth units per metre (default: 1000 for .png, 1 for .npy / .npz)")
    args = ap.parse_args(argv)
    try:
        pred, gt, fi = matched_poses(args.out_dir, args.gt_file)
        if len(pred) < 2:
            raise InputError(f"only {len(pred)} predicted poses have a ground truth")
        windows = drift_profile(pred, gt, args.window)
        fit = ate(pred, gt)
        if args.depth is not None:
            kf_frames, kf_scale = keyframe_depth_scales(args.out_dir, args.depth, args.depth_units)
    except WildPoseError as e:  # bad or missing input
        print(f"pose_drift: {e}", file=sys.stderr)
        return 2
    rows = []
    for w in windows:
        a, b = int(fi[w.first]), int(fi[w.last])
        row = dict(frames=f"{a}-{b}", length_ratio=w.length_ratio,
                   rot_err_mean_deg=w.rot_err_mean_deg, rot_err_max_deg=w.rot_err_max_deg,
                   direction_err_median_deg=w.direction_err_median_deg)
        if args.depth is not None:
            inside = kf_scale[(kf_frames >= a) & (kf_frames <= b) & np.isfinite(kf_scale)]
            row["depth_scale"] = float(fit.scale * np.median(inside)) if inside.size else None
        rows.append(row)
    if args.json:
        print(json.dumps(dict(ate_m=fit.rmse, poses=len(pred), windows=rows)))
        return 0
    print(f"{len(pred)} poses, ATE {fit.rmse:.3f} (Sim(3))")
    depth_head = f"  {'depth scale':>11}" if args.depth is not None else ""
    print(f"{'frames':>11}  {'length ratio':>12}  {'rot err mean / max (deg)':>24}  "
          f"{'direction err (deg)':>19}{depth_head}")
    for r in rows:
        depth = ""
        if args.depth is not None:
            depth = f"  {'-':>11}" if r["depth_scale"] is None else f"  {r['depth_scale']:11.2f}"
        print(f"{r['frames']:>11}  {r['length_ratio']:12.2f}  "
              f"{r['rot_err_mean_deg']:11.2f} / {r['rot_err_max_deg']:<10.2f}  "
              f"{r['direction_err_median_deg']:19.1f}{depth}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
