"""wp-pose: camera poses and motion masks for a monocular video.

    wp-pose VIDEO --intrinsics fx fy cx cy --out DIR
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from .. import __version__
from ..errors import WildPoseError
from ..runtime import tune_allocator
from .common import HelpFormatter, non_negative_int, positive_float, positive_int, run_command

if TYPE_CHECKING:
    from ..pipeline import PoseConfig

# torch, OpenCV and the pipeline are imported after the arguments are parsed (inside the
# command's interruption handling), so that --help and argument errors are immediate.


def add_input_arguments(ap: argparse.ArgumentParser, input_required: bool = True) -> None:
    """Arguments shared by wp-pose and wp-depth: the input and its calibration."""
    ap.add_argument("input", nargs=None if input_required else "?",
                    help="video file (mp4/mov/avi/mkv), image folder or TUM-layout folder")
    ap.add_argument("--intrinsics", nargs="+", metavar="V",
                    help="fx fy cx cy in input pixels (spaces or commas), or a calibration file "
                         "(txt/json/yaml, optional distortion coefficients: frames are then "
                         "undistorted); unknown: 'auto' estimates the focal length from the video "
                         "(square pixels, principal point at the image centre), 'auto-pp' also "
                         "the principal point")
    ap.add_argument("--fov-hint", type=positive_float, default=None, metavar="DEG",
                    help="with --intrinsics auto: the horizontal field of view to start from "
                         "(default: found by a sweep over the first frames)")
    ap.add_argument("--stride", type=positive_int, default=1, help="use every N-th frame")
    ap.add_argument("--start", type=non_negative_int, default=0, help="first frame index")
    ap.add_argument("--end", type=positive_int, default=None, help="stop before this frame index")
    ap.add_argument("--max-frames", type=positive_int, default=None,
                    help="use at most this many frames (after --start and --stride)")
    ap.add_argument("--fps", type=positive_float, default=None,
                    help="frame rate of an image folder: timestamps become position / fps "
                         "(default: numeric file stems as seconds, else the position)")
    ap.add_argument("--depth-prior", metavar="DIR",
                    help="metric depth per frame: a folder of npy/npz/16-bit png maps at the "
                         "input resolution, named like the input images or by frame index, or a "
                         "TUM RGB-D folder (depth.txt, matched by timestamp: RGB-D mode)")
    ap.add_argument("--depth-scale", type=positive_float, default=None,
                    help="stored value / scale = metres for every depth file (default: 1 for "
                         "npy/npz, 1000 for png, 5000 for TUM's png)")
    ap.add_argument("--frontend", choices=["classical", "learned"], default="classical",
                    help="classical: weight-free (DIS flow, geometric motion masks); learned: "
                         "the paper's networks (--weights, --backbone)")
    ap.add_argument("--weights", help="wildpose_v0.pth (learned frontend); a file that holds the "
                                      "MASt3R backbone too (feature_extractor.*) needs no --backbone")
    ap.add_argument("--backbone", help="MASt3R checkpoint (learned frontend); used instead of a "
                                       "backbone inside --weights")
    ap.add_argument("--precision", choices=["release", "bfloat16", "float32"], default="release",
                    help="number formats of the learned frontend on CUDA (the CPU runs float32): "
                         "release: as the published code, the update step in float16 autocast, "
                         "the MASt3R decoder and mask head in float32; bfloat16: every network "
                         "in bfloat16 autocast; float32: no autocast")
    ap.add_argument("--device", default="cpu",
                    help="torch device (cpu, cuda, cuda:1, ...) of the learned frontend and of "
                         "wp-depth's depth optimiser; the classical frontend runs on the CPU")
    ap.add_argument("--threads", type=non_negative_int, default=1,
                    help="CPU threads for torch (0: as many as torch picks)")
    ap.add_argument("--no-masks", action="store_true", help="do not weight BA by motion masks")
    ap.add_argument("--no-loop-closure", action="store_true",
                    help="no loop-closure edges between revisited places")
    ap.add_argument("--frontend-thresh", type=positive_float, default=None, metavar="D",
                    help="frame distance (1/8-res px) up to which a new keyframe gets edges to "
                         "older ones (default 32)")
    ap.add_argument("--backend-damping", type=positive_float, default=None, metavar="F",
                    help="factor on the disparity damping in the global BAs, for every video "
                         "(default: 1, and 0.1 once the keyframes travel within 15 degrees of "
                         "their optical axis, as a car's camera does)")
    ap.add_argument("--match-exposure", action="store_true",
                    help="match each flow pair's exposure before DIS (classical frontend), for "
                         "cameras whose exposure changes from frame to frame")
    ap.add_argument("--flow-resolution", choices=["auto", "half", "full"], default="auto",
                    help="resolution of the classical frontend's DIS flow: full is more accurate "
                         "at about half the speed; auto (default) is full for a camera whose "
                         "warm-up keyframes travel within 5 degrees of their optical axis, as a "
                         "car's does, and half otherwise")
    ap.add_argument("--overwrite", action="store_true",
                    help="replace an existing output folder of an earlier run")
    ap.add_argument("--quiet", action="store_true", help="no progress bars")
    ap.add_argument("--version", action="version", version=f"%(prog)s {__version__}")


def pose_config(args) -> PoseConfig:
    from wildpose.pipeline import PoseConfig

    cfg = PoseConfig(frontend=args.frontend, weights=args.weights, backbone=args.backbone,
                     precision=args.precision, device=args.device, threads=args.threads or None)
    cfg.tracker.use_masks = not args.no_masks
    cfg.tracker.loop.enabled = not args.no_loop_closure
    if args.frontend_thresh is not None:
        cfg.tracker.window.edge_thresh = args.frontend_thresh
    if args.backend_damping is not None:
        cfg.tracker.backend.ba.damping_scale = args.backend_damping
        cfg.tracker.forward.damping_scale = None  # the user's factor, whatever the motion
    cfg.dis.match_exposure = args.match_exposure
    if args.flow_resolution == "full":
        cfg.dis = cfg.dis.at_downsample(1)
    if args.flow_resolution != "auto":
        cfg.dis.forward_downsample = None
    return cfg


def calibration(args):
    from wildpose.io.intrinsics import auto_intrinsics, parse_intrinsics

    vals = args.intrinsics
    if not vals:
        raise WildPoseError("--intrinsics is required: fx fy cx cy, a calibration file, or auto")
    auto = auto_intrinsics(vals, args.fov_hint)
    if auto is not None:
        return auto
    numbers = [v for text in vals for v in re.split(r"[,\s]+", text.strip()) if v]
    if len(vals) == 1 and not all(_is_number(v) for v in numbers):
        return parse_intrinsics(file=vals[0])
    return parse_intrinsics(values=numbers)


def _is_number(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def open_input(args):
    from wildpose.io.frames import open_source

    return open_source(args.input, stride=args.stride, start=args.start, end=args.end,
                       max_frames=args.max_frames, fps=args.fps)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="wp-pose", description=__doc__, formatter_class=HelpFormatter)
    add_input_arguments(ap)
    ap.add_argument("--out", required=True, help="output folder (written atomically)")
    return ap


def run(args, command: list[str]) -> Path:
    """What wp-pose does for its parsed arguments (:func:`build_parser`), without the summary
    line: the output folder. wp-batch runs each video through this."""
    from wildpose.pipeline import run_pose

    return run_pose(open_input(args), calibration(args), args.out, config=pose_config(args),
                    overwrite=args.overwrite, depth_prior=args.depth_prior,
                    depth_scale=args.depth_scale, progress=not args.quiet, command=command)


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    tune_allocator()

    def body() -> int:
        t = time.perf_counter()
        out = run(args, ["wp-pose", *(sys.argv[1:] if argv is None else argv)])
        print_summary("wp-pose", out, time.perf_counter() - t)
        return 0

    return run_command("wp-pose", body)


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}" + ("" if n == 1 else "s")


def print_summary(prog: str, out: Path, elapsed: float) -> None:
    info = json.loads((Path(out) / "run.json").read_text())
    c = info["counts"]
    print(f"{prog}: {_count(c['frames'], 'frame')}, {_count(c['keyframes'], 'keyframe')}, "
          f"{_count(c.get('loop_closures', 0), 'loop closure')}, "
          f"{c.get('blurred_frames', 0)} blurred, {elapsed:.1f} s "
          f"({c['frames'] / max(elapsed, 1e-9):.1f} frames/s) -> {out}", file=sys.stderr)


if __name__ == "__main__":
    sys.exit(main())
