"""Pose-stage motion masks on real video with moving objects composited in.

    python scripts/bench_masks.py --json [--only hololens kitti] [--kinds crossing following ...]
                                         [--seeds 0 1] [--frames 60] [--work DIR] [--full-clean]
                                         [--oracle-masks]

``wp-synth --composite`` inserts rendered moving objects into real static posed video
(../shared/data): hololens-000 (handheld indoor, sensor depth) and kitti-06-first51
(driving; it has no depth, so the composite's occlusion and placement use the road plane
seen from KITTI's camera height, ``KITTI_CAMERA_HEIGHT_M``; pixels above the horizon have
no depth and never hide an object). Motion kinds (``KINDS``):

- ``crossing``: two objects crossing the view at constant velocity;
- ``following``: one object walking ahead of the camera, which keeps it in view (a person
  followed by a handheld camera): nearly static in the image;
- ``stop_start``: two crossing objects that stand still half of the time;
- ``large``: one following object covering a third of the view.

Every composite is tracked by wp-pose (weight-free frontend) and scored against its exact
masks and the real poses: per-frame mask IoU (mean over the frames that show a moving
object), pooled precision and recall, ATE with the objects and ATE of the same real frames
without them (tracked once per sequence), and the share of the run spent on the masks.
The clean run also gives the false-positive share: the fraction of pixels of a static video
marked moving. Every number comes from the files wp-pose wrote.

``--oracle-masks`` also tracks every composite with masks that know the objects: the
masker's own masks times the exact composite masks
(:class:`~wildpose.frontend.oracle.GroundTruthMasker`, through ``estimate_poses``).
``oracle_ate_m`` is then the error of everything but the masks' failure to find the
objects: the tracker's own share; ``oracle_masked_corners_ate_m`` the same with new
keyframes placed from corners on static cells only (``TrackerConfig.masked_corners``).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import resource
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import torch

from eval.metrics.masks import mask_scores
from eval.metrics.trajectory import ate
from wildpose.cli.pose import main as wp_pose
from wildpose.cli.synth import main as wp_synth
from wildpose.frontend.classical import ResidualMotionMasker
from wildpose.frontend.oracle import GroundTruthMasker
from wildpose.io import open_source, parse_intrinsics, read_image, read_tum
from wildpose.pipeline import PoseConfig, estimate_poses, working_preprocessor

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"

KINDS: dict[str, list[str]] = {
    "crossing": ["--crossing", "2"],
    "following": ["--following", "1"],
    "stop_start": ["--crossing", "2", "--stop-start", "0.5"],
    "large": ["--following", "1", "--coverage", "0.33"],
}
"""wp-synth options of each motion kind (the coverage is 0.15 unless given)."""

KITTI_CAMERA_HEIGHT_M = 1.65
"""Height of KITTI's cameras above the road (the dataset's setup description)."""
KITTI_FPS = 10.0
"""KITTI's frame rate: object speeds are in metres per second."""
HOLOLENS_FPS = 30.0


def run_pose(args: list[str], threads: int) -> float:
    t = time.perf_counter()
    if wp_pose(args + ["--threads", str(threads), "--quiet", "--overwrite"]) != 0:
        raise RuntimeError(f"wp-pose failed: {args}")
    return time.perf_counter() - t


def kitti_rgbd(folder: Path) -> Path:
    """kitti-06-first51 in the posed RGB-D layout of ``wp-synth --composite``: the grey images
    as RGB, road-plane depth (mm), 4x4 poses, K."""
    root = SHARED / "kitti-06-first51"
    if (folder / "K.txt").exists():
        return folder
    (folder / "rgb").mkdir(parents=True, exist_ok=True)
    (folder / "depth").mkdir(exist_ok=True)
    first = (root / "calib.txt").read_text().splitlines()[0].split(":")[-1]
    p0 = np.array(first.split(), dtype=np.float64).reshape(3, 4)
    fy, cy = p0[1, 1], p0[1, 2]
    gt34 = np.loadtxt(root / "poses.txt").reshape(-1, 3, 4)
    c2w = np.tile(np.eye(4), (len(gt34), 1, 1))
    c2w[:, :3] = gt34
    np.savetxt(folder / "poses.txt", c2w.reshape(len(c2w), 16))
    np.savetxt(folder / "K.txt", p0[:, :3])
    images = sorted((root / "image_l").glob("*.png"))
    h, w = cv2.imread(str(images[0]), cv2.IMREAD_GRAYSCALE).shape
    rows = np.arange(h, dtype=np.float64)[:, None] - cy
    # uint16 millimetres hold at most 65.5 m: the road beyond is left without depth
    road = np.where(rows > 0, KITTI_CAMERA_HEIGHT_M * fy / np.maximum(rows, 1e-9), 0.0)
    road = np.where(road < 65.0, road, 0.0)
    depth = np.broadcast_to(np.round(road * 1000), (h, w)).astype(np.uint16)
    for path in images:
        cv2.imwrite(str(folder / "rgb" / path.name), cv2.imread(str(path), cv2.IMREAD_COLOR))
        cv2.imwrite(str(folder / "depth" / path.name), depth)
    return folder


def sequences(work: Path, names: list[str], frames: int) -> dict:
    """name -> (posed RGB-D folder, frames, fps)."""
    out = {}
    if "hololens" in names:
        out["hololens"] = (SHARED / "hololens-000", frames, HOLOLENS_FPS)
    if "kitti" in names:
        out["kitti"] = (kitti_rgbd(work / "kitti_rgbd"), min(frames, 51), KITTI_FPS)
    return out


def intrinsics_args(root: Path) -> list[str]:
    k = np.loadtxt(root / "K.txt")
    return ["--intrinsics", *(repr(float(v)) for v in (k[0, 0], k[1, 1], k[0, 2], k[1, 2]))]


def predicted_masks(out: Path) -> np.ndarray:
    return np.stack([read_image(p)[..., 0] > 127 for p in sorted((out / "masks").glob("dynamic_*.png"))])


def timing(out: Path) -> dict:
    t = json.loads((out / "run.json").read_text())["timings_s"]
    return {"pose_s": t["total"], "masks_s": t.get("masks", 0.0),
            "masks_share": t.get("masks", 0.0) / max(t["total"], 1e-9)}


def clean_run(work: Path, name: str, root: Path, frames: int, threads: int) -> dict:
    """The real frames without objects: ATE and the share of pixels marked moving."""
    out = work / f"{name}_clean_{frames}"
    c2w = np.loadtxt(root / "poses.txt").reshape(-1, 4, 4)[:frames]
    if not (out / "trajectory.tum").exists():
        run_pose([str(root / "rgb"), *intrinsics_args(root), "--end", str(frames), "--out", str(out)], threads)
    _, est = read_tum(out / "trajectory.tum")
    pred = predicted_masks(out)
    return {"ate_m": ate(est, c2w).rmse, "false_positive_share": float(pred.mean()),
            "false_positive_share_max_frame": float(pred.mean((1, 2)).max()), **timing(out)}


def oracle_ates(scene: Path, root: Path, true: np.ndarray, gt: np.ndarray, threads: int) -> dict:
    """ATE of the composite tracked with masks that know its objects (true [n, H, W] bool,
    input size), with the default tracker and with ``TrackerConfig.masked_corners``."""
    source = open_source(str(scene / "rgb"))
    k = np.loadtxt(root / "K.txt")
    calib = parse_intrinsics([repr(float(v)) for v in (k[0, 0], k[1, 1], k[0, 2], k[1, 2])])
    cfg = PoseConfig(threads=threads)
    pre = working_preprocessor(cfg, calib, source)
    indices = [f.index for f in source]
    moving = {f: pre(np.repeat(m[..., None].astype(np.uint8) * 255, 3, 2))[..., 0] > 127
              for f, m in zip(indices, true)}
    out = {}
    for key, masked in (("oracle_ate_m", False), ("oracle_masked_corners_ate_m", True)):
        run_cfg = replace(cfg, tracker=replace(cfg.tracker, masked_corners=masked))
        masker = GroundTruthMasker(moving, ResidualMotionMasker(cfg.mask))
        result, _ = estimate_poses(source, calib, run_cfg, progress=False, preprocessor=pre, masker=masker)
        out[key] = ate(result.c2w, gt).rmse
    return out


def composite_run(work: Path, name: str, root: Path, frames: int, fps: float, kind: str,
                  seed: int, threads: int, oracle: bool = False) -> dict:
    scene = work / f"{name}_{kind}_s{seed}_{frames}"
    if not (scene / "info.json").exists():
        with contextlib.redirect_stdout(io.StringIO()):  # wp-synth prints a summary line
            code = wp_synth(["--composite", str(root), "--frames", str(frames), "--fps", str(fps),
                             "--dynamic", "0", *KINDS[kind], "--seed", str(seed), "--no-video",
                             "--threads", str(threads), "--overwrite", "--out", str(scene)])
        if code != 0:
            raise RuntimeError(f"wp-synth failed for {scene.name}")
    out = scene.with_name(scene.name + "_pose")
    elapsed = None
    if not (out / "trajectory.tum").exists():
        elapsed = run_pose([str(scene / "rgb"), *intrinsics_args(root), "--out", str(out)], threads)
    _, gt = read_tum(scene / "groundtruth.txt")
    _, est = read_tum(out / "trajectory.tum")
    files = sorted((scene / "masks").glob("*.png"), key=lambda p: float(p.stem))  # timestamps
    true = np.stack([read_image(p)[..., 0] > 127 for p in files])
    pred = predicted_masks(out)
    s = mask_scores(pred, true)
    shown = true.any((1, 2))
    per_frame = (pred & true).sum((1, 2)) / np.maximum((pred | true).sum((1, 2)), 1)
    extra = oracle_ates(scene, root, true, gt, threads) if oracle else {}
    return {"iou": float(per_frame[shown].mean()) if shown.any() else None,
            "pooled_iou": s.iou, "precision": s.precision, "recall": s.recall,
            "moving_share": float(true.mean()), "frames_with_objects": int(shown.sum()),
            "ate_m": ate(est, gt).rmse, "wall_s": elapsed, **timing(out), **extra}


def summarise(runs: list[dict], clean: dict) -> dict:
    ious = [r["iou"] for r in runs if r["iou"] is not None]
    ratios = [r["ate_m"] / clean["ate_m"] for r in runs]
    return {"mean_iou": float(np.mean(ious)) if ious else None,
            "mean_precision": float(np.mean([r["precision"] for r in runs])),
            "mean_recall": float(np.mean([r["recall"] for r in runs])),
            "mean_ate_ratio": float(np.mean(ratios)), "median_ate_ratio": float(np.median(ratios)),
            "worst_ate_ratio": float(np.max(ratios)),
            "masks_share": float(np.mean([r["masks_share"] for r in runs])),
            **{f"mean_{key[:-2]}_ratio": float(np.mean([r[key] / clean["ate_m"] for r in runs]))
               for key in ("oracle_ate_m", "oracle_masked_corners_ate_m") if all(key in r for r in runs)}}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", action="store_true", help="one line of JSON")
    ap.add_argument("--only", nargs="+", choices=["hololens", "kitti"], default=["hololens", "kitti"],
                    help="real sequences to composite into (default both)")
    ap.add_argument("--kinds", nargs="+", choices=list(KINDS), default=list(KINDS),
                    help="motion kinds (default all)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1], help="object seeds (default 0 1)")
    ap.add_argument("--frames", type=int, default=60,
                    help="frames of each composite from the start of the video (KITTI: at most 51)")
    ap.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    ap.add_argument("--work", type=Path, default=None,
                    help="keep composites and outputs here, reusing the composites and wp-pose "
                         "outputs found there: empty it after changing the code (default: a "
                         "temporary folder)")
    ap.add_argument("--full-clean", action="store_true",
                    help="also track the whole clean hololens video (373 frames) for the "
                         "false-positive share")
    ap.add_argument("--oracle-masks", action="store_true",
                    help="also track each composite with masks that know its objects, without and with "
                         "TrackerConfig.masked_corners (oracle_ate_m, oracle_masked_corners_ate_m)")
    args = ap.parse_args()
    if args.frames < 2:
        ap.error(f"--frames must be at least 2, got {args.frames}")
    if not SHARED.is_dir():
        ap.error(f"{SHARED} not found: the bench needs the real sequences")
    torch.set_num_threads(args.threads)
    result: dict = {"frames": args.frames, "seeds": args.seeds, "kinds": args.kinds}
    with tempfile.TemporaryDirectory() as tmp:
        work = args.work or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        for name, (root, frames, fps) in sequences(work, args.only, args.frames).items():
            clean = clean_run(work, name, root, frames, args.threads)
            per_kind, every = {}, []
            for kind in args.kinds:
                runs = [composite_run(work, name, root, frames, fps, kind, seed, args.threads,
                                      args.oracle_masks)
                        for seed in args.seeds]
                per_kind[kind] = {**summarise(runs, clean), "runs": runs}
                every += runs
            result[name] = {"clean": clean, **summarise(every, clean), "kinds": per_kind}
        if args.full_clean:
            root = SHARED / "hololens-000"
            result["hololens_full_clean"] = clean_run(work, "hololens", root, 373, args.threads)
    result["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps(result) if args.json else json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
