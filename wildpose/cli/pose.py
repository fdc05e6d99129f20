"""wp-pose: camera poses and motion masks for a monocular video.

    wp-pose VIDEO --intrinsics fx fy cx cy --out DIR
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

from ..errors import WildPoseError
from ..io import open_source, parse_intrinsics
from ..pipeline import PoseConfig, run_pose
from ..runtime import tune_allocator


def add_input_arguments(ap: argparse.ArgumentParser) -> None:
    """Arguments shared by wp-pose and wp-depth: the input and its calibration."""
    ap.add_argument("input", nargs="?", help="video file, image folder or TUM-layout folder")
    ap.add_argument("--intrinsics", nargs="+", metavar="V",
                    help="fx fy cx cy in input pixels, or a calibration file (txt/json/yaml, "
                         "optional distortion coefficients)")
    ap.add_argument("--stride", type=int, default=1, help="use every N-th frame")
    ap.add_argument("--start", type=int, default=0, help="first frame index")
    ap.add_argument("--end", type=int, default=None, help="stop before this frame index")
    ap.add_argument("--max-frames", type=int, default=None)
    ap.add_argument("--depth-prior", metavar="DIR",
                    help="folder of per-frame metric depth maps (npy/npz/16-bit png)")
    ap.add_argument("--depth-scale", type=float, default=None,
                    help="units per metre of 16-bit depth PNGs (default 1000; 5000 for TUM)")
    ap.add_argument("--frontend", choices=["classical", "learned"], default="classical")
    ap.add_argument("--weights", help="wildpose_v0.pth (learned frontend)")
    ap.add_argument("--backbone", help="MASt3R checkpoint (learned frontend)")
    ap.add_argument("--device", default="cpu",
                    help="torch device (cpu, cuda, cuda:1, ...) of the learned frontend and, in "
                         "wp-depth, of the depth optimiser (the classical frontend runs on the CPU)")
    ap.add_argument("--threads", type=int, default=1,
                    help="CPU threads for torch (0: torch's default)")
    ap.add_argument("--no-masks", action="store_true", help="do not weight BA by motion masks")
    ap.add_argument("--no-loop-closure", action="store_true")
    ap.add_argument("--frontend-thresh", type=float, default=None, metavar="D",
                    help="frame distance (1/8-res px) up to which a new keyframe gets edges to "
                         "older ones (default 32; 24 measured better on forward-moving "
                         "driving video, worse on handheld; BENCHMARKS.md)")
    ap.add_argument("--overwrite", action="store_true", help="replace an existing output folder")
    ap.add_argument("--quiet", action="store_true", help="no progress bars")


def pose_config(args) -> PoseConfig:
    cfg = PoseConfig(frontend=args.frontend, weights=args.weights, backbone=args.backbone,
                     device=args.device, threads=args.threads or None)
    cfg.tracker.use_masks = not args.no_masks
    cfg.tracker.loop_closure = not args.no_loop_closure
    if args.frontend_thresh is not None:
        if not args.frontend_thresh > 0:
            raise WildPoseError(f"--frontend-thresh must be positive, got {args.frontend_thresh}")
        cfg.tracker.frontend_thresh = args.frontend_thresh
    return cfg


def calibration(args):
    vals = args.intrinsics
    if not vals:
        raise WildPoseError("--intrinsics is required: fx fy cx cy, or a calibration file")
    if len(vals) == 1 and not _is_number(vals[0]):
        return parse_intrinsics(file=vals[0])
    return parse_intrinsics(values=vals)


def _is_number(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def open_input(args):
    return open_source(args.input, stride=args.stride, start=args.start, end=args.end,
                       max_frames=args.max_frames)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="wp-pose", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    add_input_arguments(ap)
    ap.add_argument("--out", required=True, help="output folder")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="wp-pose: %(message)s")
    tune_allocator()
    if not args.input:
        ap.error("an input video or folder is required")
    try:
        t = time.perf_counter()
        out = run_pose(open_input(args), calibration(args), args.out, config=pose_config(args),
                       overwrite=args.overwrite, depth_prior=args.depth_prior,
                       depth_scale=args.depth_scale, progress=not args.quiet)
        print_summary("wp-pose", out, time.perf_counter() - t)
    except (WildPoseError, OSError) as e:
        print(f"wp-pose: error: {e}", file=sys.stderr)
        return 2
    return 0


def print_summary(prog: str, out: Path, elapsed: float) -> None:
    info = json.loads((Path(out) / "run.json").read_text())
    c = info["counts"]
    print(f"{prog}: {c['frames']} frames, {c['keyframes']} keyframes, "
          f"{c.get('loop_closures', 0)} loop closures, {elapsed:.1f} s "
          f"({c['frames'] / max(elapsed, 1e-9):.1f} frames/s) -> {out}", file=sys.stderr)


if __name__ == "__main__":
    sys.exit(main())
