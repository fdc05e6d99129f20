"""wp-depth: poses, motion masks, consistent depth, fused geometry and exports of a video.

    wp-depth VIDEO --intrinsics fx fy cx cy [--out DIR] [--mesh] [--export colmap,nerfstudio]
    wp-depth --pose-dir DIR            # the depth stage alone, on a wp-pose output folder
    wp-depth [--example]               # a generated dynamic scene, processed end to end
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from wildpose.cli.common import HelpFormatter, positive_int, run_command
from wildpose.errors import WildPoseError
from wildpose.runtime import tune_allocator

from .cvd_config import CVDConfig
from .options import DEFAULT_COLMAP_POINTS, DEFAULT_DEPTH_INIT, DEFAULT_DEPTH_RESOLUTION, DEPTH_INITS, DEPTH_RESOLUTIONS

if TYPE_CHECKING:
    from .pipeline import DepthStageConfig

# The pipeline (torch, OpenCV, Open3D) is imported after the arguments are parsed, inside
# the command's interruption handling, so that --help and argument errors are immediate.


def _csv(text: str) -> tuple[str, ...]:
    return tuple(t.strip() for t in text.split(",") if t.strip())


def build_parser() -> argparse.ArgumentParser:
    from wildpose.cli.pose import add_input_arguments

    ap = argparse.ArgumentParser(prog="wp-depth", description=__doc__, formatter_class=HelpFormatter)
    add_input_arguments(ap, input_required=False)
    ap.add_argument("--out", help="output folder (default: <input>_wildpose, or wp_example)")
    ap.add_argument("--pose-dir", help="run only the depth stage on this wp-pose folder")
    ap.add_argument("--example", action="store_true",
                    help="generate a dynamic synthetic scene and process it (also without input)")
    ap.add_argument("--mesh", action="store_true", help="fuse a TSDF mesh (needs Open3D)")
    ap.add_argument("--mesh-formats", type=_csv, default=("ply",),
                    help="comma-separated, any of ply,obj,glb (default: ply)")
    ap.add_argument("--export", type=_csv, default=(),
                    help="any of colmap,nerfstudio,exr (exr: float32 depth, needs OpenEXR)")
    ap.add_argument("--no-preview", action="store_true", help="skip preview.mp4")
    ap.add_argument("--cvd-iters", type=positive_int, nargs=2, metavar=("STAGE1", "STAGE2"),
                    default=(CVDConfig.stage1_iters, CVDConfig.stage2_iters),
                    help="Adam iterations of the two optimisation stages (default: "
                         f"{CVDConfig.stage1_iters} {CVDConfig.stage2_iters})")
    ap.add_argument("--window", type=positive_int, default=CVDConfig.window,
                    help="frames per optimisation window, more than the 16 that consecutive windows "
                         "share (bounds memory)")
    ap.add_argument("--depth-resolution", choices=DEPTH_RESOLUTIONS, default=DEFAULT_DEPTH_RESOLUTION,
                    help="resolution of depth.npz and depth/*.png: half (the optimiser's, half the working "
                         "resolution), working, or input (the input frames' pixels); upsampled bilinearly, "
                         f"nearest across depth edges (default: {DEFAULT_DEPTH_RESOLUTION})")
    ap.add_argument("--colmap-points", type=positive_int, default=DEFAULT_COLMAP_POINTS, metavar="N",
                    help="points of the COLMAP export at most, those seen by the most frames first "
                         f"(default: {DEFAULT_COLMAP_POINTS})")
    ap.add_argument("--init", choices=DEPTH_INITS, default=DEFAULT_DEPTH_INIT,
                    help="the consistency optimiser's start and prior without --depth-prior: mvs = "
                         "multi-view stereo from all tracked frames (it also refines the motion "
                         f"masks), ba = the pose stage's keyframe disparity (default: {DEFAULT_DEPTH_INIT})")
    ap.add_argument("--depth-every", type=positive_int, default=1, metavar="K",
                    help="depth for every K-th tracked frame only; the pose stage still tracks "
                         "all frames, which gives better poses than --stride K (default 1)")
    return ap


def depth_config(args) -> DepthStageConfig:
    """The depth stage's settings from wp-depth's arguments."""
    from .pipeline import DepthStageConfig

    if args.window <= CVDConfig.overlap:
        raise WildPoseError(f"--window must be more than the {CVDConfig.overlap} frames that "
                            f"consecutive windows share, got {args.window}")
    cvd = CVDConfig(stage1_iters=args.cvd_iters[0], stage2_iters=args.cvd_iters[1],
                    window=args.window, device=args.device)
    return DepthStageConfig(cvd=cvd, mesh=args.mesh, mesh_formats=args.mesh_formats,
                            exports=args.export, preview=not args.no_preview,
                            every=args.depth_every, resolution=args.depth_resolution,
                            colmap_points=args.colmap_points, init=args.init)


def _example_scene():
    """A generated dynamic scene: (frames [N, H, W, 3] uint8, intrinsics [4])."""
    from wildpose.synth import SceneConfig, generate

    seq = generate(SceneConfig(height=240, width=320, frames=40, dynamic=2, seed=0))
    return seq.rgb, seq.intrinsics


def main(argv=None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    tune_allocator()
    command = ["wp-depth", *(sys.argv[1:] if argv is None else argv)]
    return run_command("wp-depth", lambda: _run(args, command),
                       errors=(WildPoseError, OSError, ImportError))


def _run(args, command: list[str]) -> int:
    t = time.perf_counter()
    out, summary = run(args, command)
    tm = summary["timings_s"]
    every = (f" (1 in {summary['every']} of {summary['pose_frames']} tracked)"
             if summary["every"] > 1 else "")
    mesh = f", {summary['mesh_triangles']} mesh triangles" if args.mesh else ""
    mvs = summary.get("mvs")
    stereo = (f", stereo {mvs['mvs_s_per_frame']:.2f} s/frame (peak {mvs['peak_rss_mb']:.0f} MB)"
              if mvs else "")
    print(f"wp-depth: {summary['frames']} frames{every}, depth {summary['depth_size'][1]}x"
          f"{summary['depth_size'][0]}, {summary['points']} points{mesh}; depth stage "
          f"{tm['total']:.1f} s (CVD {tm['cvd']:.1f} s{stereo}), total {time.perf_counter() - t:.1f} s "
          f"-> {out}", file=sys.stderr)
    return 0


def run(args, command: list[str]) -> tuple[Path, dict]:
    """What wp-depth does for its parsed arguments (:func:`build_parser`), without the
    summary line: the output folder and its depth_run.json summary. wp-batch runs each video
    through this, so that a batch's folders are the ones wp-depth writes."""
    from .pipeline import VideoDepthConfig, run_depth, run_video_depth

    progress = not args.quiet
    cfg = depth_config(args)
    prior = dict(depth_prior=args.depth_prior, depth_scale=args.depth_scale)
    if args.pose_dir:
        if args.input or args.out:
            raise WildPoseError("--pose-dir runs the depth stage in that folder, on the input its "
                                "run.json names: give no input video and no --out with it")
        out = Path(args.pose_dir)
        summary = run_depth(out, None, config=cfg, overwrite=args.overwrite,
                            progress=progress, **prior)
    else:
        from wildpose.cli.pose import calibration, open_input, pose_config
        from wildpose.pipeline import PoseConfig

        if args.example or not args.input:
            (frames, intrinsics), pose_cfg = _example_scene(), PoseConfig()
            out = Path(args.out or "wp_example")
        else:
            frames, intrinsics, pose_cfg = open_input(args), calibration(args), pose_config(args)
            stem = Path(os.path.abspath(args.input))  # also for "." and "dir/"
            out = Path(args.out or stem.with_name(f"{stem.stem}_wildpose"))
        run_video_depth(frames, intrinsics, out, config=VideoDepthConfig(pose_cfg, cfg),
                        overwrite=args.overwrite, progress=progress, command=command, **prior)
        summary = json.loads((out / "depth_run.json").read_text())
    return out, summary


if __name__ == "__main__":
    sys.exit(main())
