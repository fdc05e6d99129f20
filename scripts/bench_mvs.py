"""Benchmark of the depth stage's multi-view stereo alone (videodepth.mvs_stage) on a pose folder.

    python scripts/bench_mvs.py --pose-dir DIR --json [--threads 2] [--every 10] [--gt-poses]

The pose folder is a ``wp-pose`` output of hololens-000 with all 373 frames tracked (what
``bench_depth.py --init wp-pose --track-all-frames --inputs-cache DIR`` keeps); the stereo
runs for every ``--every``-th frame with source views among all tracked frames, exactly as
``wp-depth --depth-every`` does, and is timed alone (``mvs_s_per_frame``; peak RSS of the
process). Accuracy against the sensor's depth, at the input resolution (valid 0.1-10 m):
of the stereo's raw and filled disparity and of its confident pixels (confidence > 0.5,
with their coverage), with one median scale per sequence (the protocol) and with one per
frame (what remains when the tracker's scale drift is taken out). ``--gt-poses`` replaces
the folder's poses by the ground truth, Sim(3)-aligned into the reconstruction, and
divides the BA disparity by the local ratio of the two trajectories' scales. ``--oracle``
adds the upper bound of the fill: the same edge-aware fill (at the input resolution) fed the
*true* disparity (in the stereo's scale) on the pixels the fill trusts, and on the confident
ones only, so that what the fill loses between trusted pixels is told apart from what the
stereo gets wrong on them.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from eval.datasets import load  # noqa: E402
from eval.metrics.trajectory import align_trajectory  # noqa: E402
from videodepth.inputs import depth_stage_frames, propagate_keyframe_disparity  # noqa: E402
from videodepth.metrics import local_trajectory_scale  # noqa: E402
from videodepth.mvs_fill import propagate_disparity  # noqa: E402
from videodepth.mvs_stage import MVSStageConfig, mvs_start  # noqa: E402
from wildpose.io.intrinsics import intrinsics_for_size  # noqa: E402
from wildpose.io.outputs import pose_preprocessor, read_pose_outputs  # noqa: E402


def scores(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None, per_frame: bool = False) -> dict:
    """Abs.Rel and delta < 1.25 of depth ``pred`` against ``gt`` (both ``[N, H, W]``) after a
    median scale (one per sequence, or one per frame)."""
    ok = (gt > 0.1) & (gt < 10) & np.isfinite(pred) & (pred > 0)
    if mask is not None:
        ok &= mask
    if per_frame:
        scale = np.stack([np.median(gt[k][ok[k]] / pred[k][ok[k]]) if ok[k].sum() > 10 else np.nan
                          for k in range(len(gt))])[:, None, None]
        ok &= np.isfinite(scale)
    else:
        scale = np.median(gt[ok] / pred[ok])
    p = (pred * scale)[ok]
    g = gt[ok]
    return {"abs_rel": float(np.mean(np.abs(p - g) / g)),
            "delta125": float(np.mean(np.maximum(p / g, g / p) < 1.25))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--pose-dir", required=True)
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data"))
    ap.add_argument("--every", type=int, default=10)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--frames", type=int, default=None, help="only the first this many depth frames")
    ap.add_argument("--gt-poses", action="store_true")
    ap.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE",
                    help="override MVSVideoConfig fields (sweep.FIELD for MVSConfig's), e.g. sweep.planes=96")
    ap.add_argument("--oracle", action="store_true",
                    help="also the fill fed the true disparity on its trusted / confident pixels")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    full = load("deepvideomvs", args.data, "hololens-000")
    pose = read_pose_outputs(args.pose_dir)
    if len(pose.frame_indices) != len(full):
        raise SystemExit(f"{args.pose_dir} tracks {len(pose.frame_indices)} frames, not all {len(full)}")
    if args.gt_poses:  # as bench_depth.py's gt_pose_folder
        aligned = align_trajectory(full.gt_c2w, pose.c2w, "sim3")[0]
        local = local_trajectory_scale(pose.c2w, aligned)
        pose.keyframe_disps = pose.keyframe_disps / local[pose.keyframe_indices][:, None, None]
        pose.c2w = aligned
    pre = pose_preprocessor(pose)
    rgb = list(full.frames())
    sel = np.arange(0, len(full), args.every)[:args.frames]
    h8, w8 = pose.static_prob.shape[1:]
    K8 = intrinsics_for_size(pose.intrinsics, pose.image_size, (h8, w8))
    ba = propagate_keyframe_disparity(pose.keyframe_disps, pose.keyframe_indices, pose.c2w, K8, positions=sel)

    def read(positions):
        return np.stack([pre(rgb[int(p)]) for p in positions])

    rgb_sel = read(sel)
    t0 = time.perf_counter()
    cfg = MVSStageConfig()
    for item in args.set:
        key, value = item.split("=", 1)
        target = cfg.stereo.sweep if key.startswith("sweep.") else cfg.stereo
        name = key.split(".")[-1]
        setattr(target, name, type(getattr(target, name))(json.loads(value)))
    start = mvs_start(pose, read, lambda f: depth_stage_frames(f, pose.intrinsics, pre), sel, rgb_sel, ba, cfg)
    wall = time.perf_counter() - t0
    res = start.result
    gt = np.stack([full.depth(int(i)) for i in sel])
    up = lambda maps: np.stack([pre.to_input_resolution(m.astype(np.float32)) for m in maps])  # noqa: E731
    raw, filled, conf = up(1 / res.raw), up(1 / res.disparity), up(res.confidence)
    ba_depth = up(1 / ba)
    confident = conf > 0.5
    valid = (gt > 0.1) & (gt < 10)
    out = {"pose_dir": str(args.pose_dir), "poses": "ground truth (Sim(3) into the reconstruction)"
           if args.gt_poses else "wp-pose", "threads": args.threads, "frames": len(sel), "set": args.set,
           "mvs_size": res.stats["size"], "mvs_s_per_frame": res.stats["mvs_s_per_frame"],
           "sweep_s_per_frame": res.stats["sweep_s"] / len(sel), "stage_wall_s": wall,
           "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
           "sources_per_frame": res.stats["sources_per_frame"],
           "confident_coverage": float((confident & valid).sum() / valid.sum()),
           "moving_fraction_pose": float((up(pose.static_prob[sel]) < 0.5)[valid].mean()),
           "moving_fraction_refined": float((up(res.static_prob) < 0.5)[valid].mean())}
    for tag, per_frame in (("sequence_scale", False), ("frame_scale", True)):
        out[tag] = {"ba": scores(ba_depth, gt, None, per_frame), "stereo_raw": scores(raw, gt, None, per_frame),
                    "stereo_filled": scores(filled, gt, None, per_frame),
                    "stereo_confident": scores(raw, gt, confident, per_frame)}
    if args.oracle:
        out["oracle"] = fill_oracle(res, cfg, gt, up, raw, filled, rgb, sel)
    print(json.dumps(out, indent=2) if args.json else out)


def fill_oracle(res, cfg: MVSStageConfig, gt: np.ndarray, up, raw: np.ndarray, filled: np.ndarray,
                rgb: list, sel: np.ndarray) -> dict:
    """Scores of the edge-aware fill fed the true disparity (scaled into the stereo's unit by
    the median ratio) on the pixels it trusts (``max(confidence, keep_weight * (1 - cost /
    keep_cost))``) and on the confident ones only, at the input resolution."""
    sc = cfg.stereo
    ok = (gt > 0.1) & (gt < 10)
    scale = np.median(gt[ok] / raw[ok])
    truth = np.where(ok, scale / np.where(ok, gt, 1), 0).astype(np.float32)
    keep = np.clip(1 - res.cost / sc.keep_cost, 0, 1)
    guide = np.stack([rgb[int(i)].mean(-1) / 255.0 for i in sel]).astype(np.float32)
    t = lambda a: torch.from_numpy(np.ascontiguousarray(a, np.float32))  # noqa: E731
    out = {}
    for tag, trust in (("trusted", np.maximum(res.confidence, sc.keep_weight * keep)),
                       ("confident", res.confidence)):
        weight = up(trust) * ok
        fill = propagate_disparity(t(guide), t(truth), t(weight), t(1 / filled), sc.propagation).numpy()
        out[tag] = {"pixels": float((weight > 0)[ok].mean()), **scores(1 / fill, gt)}
    return out


if __name__ == "__main__":
    main()
