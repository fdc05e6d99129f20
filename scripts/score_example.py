"""Scores a wp-pose output against a wp-synth scene: ATE (Sim(3)) and dynamic-mask IoU.

    python scripts/score_example.py SCENE_DIR POSE_DIR
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from eval.metrics.masks import mask_scores
from eval.metrics.trajectory import associate, ate
from wildpose.io import read_image, read_tum


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("scene", type=Path)
    ap.add_argument("pose", type=Path)
    args = ap.parse_args()
    t_gt, gt = read_tum(args.scene / "groundtruth.txt")
    t_est, est = read_tum(args.pose / "trajectory.tum")
    a, b = associate(t_est, t_gt, max_gap=1e-3)
    res = ate(est[a], gt[b])
    extent = float(np.linalg.norm(np.ptp(gt[:, :3, 3], axis=0)))
    print(f"ATE RMSE (Sim3): {res.rmse:.4f} (trajectory extent {extent:.2f}, scene units = metres)")
    gt_masks = sorted((args.scene / "masks").glob("*.png"))
    est_masks = sorted((args.pose / "masks").glob("dynamic_*.png"))
    if gt_masks and len(gt_masks) == len(est_masks):
        pred = np.stack([read_image(p)[..., 0] > 127 for p in est_masks])
        true = np.stack([read_image(p)[..., 0] > 127 for p in gt_masks])
        print(f"dynamic-mask IoU: {mask_scores(pred, true).iou:.3f} over {len(gt_masks)} frames")
    return 0


if __name__ == "__main__":
    sys.exit(main())
