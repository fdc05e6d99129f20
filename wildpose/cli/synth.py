"""``wp-synth``: generate a synthetic dynamic-scene sequence with exact ground truth.

Examples::

    wp-synth --motion orbital --dynamic 3 --frames 120 --seed 7 --out DIR
    wp-synth --composite RGBD_DIR --frames 60 --dynamic 2 --out DIR
"""

from __future__ import annotations

import argparse
import json
import logging
import sys

from wildpose import __version__
from wildpose.cli.common import HelpFormatter, at_least_two, non_negative_int, positive_float, positive_int, run_command
from wildpose.synth.config import LAYOUTS, PhotometricConfig, SceneConfig
from wildpose.synth.motion import CAMERA_MOTIONS

# The generator (torch, OpenCV) is imported after the arguments are parsed, so that --help
# and argument errors are immediate.


def build_parser() -> argparse.ArgumentParser:
    d = SceneConfig()
    p = argparse.ArgumentParser(prog="wp-synth", description=__doc__.splitlines()[0],
                                formatter_class=HelpFormatter)
    p.add_argument("--out", required=True, help="output folder (TUM RGB-D layout)")
    p.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output folder")
    p.add_argument("--motion", choices=CAMERA_MOTIONS, default=d.motion, help="camera motion")
    p.add_argument("--layout", choices=LAYOUTS, default=d.layout, help="scene: an indoor room or a street")
    p.add_argument("--frames", type=at_least_two, default=d.frames, help="frames to render (at least 2)")
    p.add_argument("--fps", type=positive_float, default=d.fps, help="frame rate (timestamps, rgb.mp4)")
    p.add_argument("--height", type=positive_int, default=d.height, help="image height, pixels")
    p.add_argument("--width", type=positive_int, default=d.width, help="image width, pixels")
    p.add_argument("--seed", type=non_negative_int, default=d.seed, help="random seed of the scene and motions")
    p.add_argument("--speed", type=float, default=d.speed_px,
                   help="mean static image motion per frame, pixels at 512 px width")
    p.add_argument("--dynamic", type=non_negative_int, default=d.dynamic, help="independently moving objects")
    p.add_argument("--transient", type=non_negative_int, default=d.transient,
                   help="objects that move during part of the sequence only")
    p.add_argument("--pushed", action="store_true", help="add an object pushed with the camera")
    p.add_argument("--crossing", type=non_negative_int, default=d.crossing,
                   help="objects crossing the view at constant velocity (walkers, cars)")
    p.add_argument("--following", type=non_negative_int, default=d.following,
                   help="objects walking ahead of the camera, which keeps them in view")
    p.add_argument("--stop-start", type=float, default=d.stop_start,
                   help="fraction of the time the dynamic and crossing objects stand still "
                        "(stop-and-start cycles of --stop-period seconds)")
    p.add_argument("--stop-period", type=positive_float, default=d.stop_period,
                   help="seconds of one stop-and-start cycle")
    p.add_argument("--static", type=non_negative_int, default=None,
                   help=f"static objects (default {d.static_objects}; 0 in composite mode)")
    p.add_argument("--coverage", type=float, default=d.coverage,
                   help="target image fraction covered by moving objects")
    p.add_argument("--exposure", type=float, default=0.0, help="exposure changes, stops")
    p.add_argument("--noise", type=float, default=0.0, help="sensor noise, 8-bit levels")
    p.add_argument("--blur", type=float, default=0.0, help="motion blur, shutter fraction")
    p.add_argument("--jpeg", type=int, default=0, help="JPEG quality (0 = off)")
    p.add_argument("--composite", metavar="DIR", default=None,
                   help="insert the objects into this real static RGB-D sequence "
                        "(rgb/, depth/ in mm, poses.txt, K.txt) instead of a synthetic room")
    p.add_argument("--start", type=non_negative_int, default=0, help="composite: first frame")
    p.add_argument("--stride", type=positive_int, default=1, help="composite: frame stride")
    p.add_argument("--no-video", action="store_true", help="do not write rgb.mp4")
    p.add_argument("--threads", type=positive_int, default=None, help="torch CPU threads")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)

    def body() -> int:
        import torch

        from wildpose.io.folders import OutputFolder
        from wildpose.synth.compositing import composite, load_posed_rgbd
        from wildpose.synth.sequence import generate
        from wildpose.synth.writer import write_tum

        if args.threads:
            torch.set_num_threads(args.threads)
        OutputFolder(args.out, overwrite=args.overwrite, marker="info.json",
                     inputs=[args.composite]).check()  # before the rendering, not after
        static = args.static if args.static is not None else (0 if args.composite else SceneConfig().static_objects)
        cfg = SceneConfig(height=args.height, width=args.width, frames=args.frames, fps=args.fps,
                          seed=args.seed, layout=args.layout, motion=args.motion,
                          speed_px=args.speed, dynamic=args.dynamic, transient=args.transient,
                          pushed=args.pushed, static_objects=static, coverage=args.coverage,
                          crossing=args.crossing, following=args.following,
                          stop_start=args.stop_start, stop_period=args.stop_period,
                          photometric=PhotometricConfig(exposure=args.exposure, noise=args.noise,
                                                        motion_blur=args.blur,
                                                        jpeg_quality=args.jpeg))
        if args.composite:
            rgb, depth, c2w, intr = load_posed_rgbd(args.composite, args.start, args.frames,
                                                    args.stride)
            if len(rgb) < args.frames:
                logging.getLogger("wp-synth").warning(
                    "%s holds %d frames from --start %d at --stride %d, fewer than the %d asked "
                    "for", args.composite, len(rgb), args.start, args.stride, args.frames)
            seq = composite(rgb, depth, c2w, intr, cfg)
        else:
            seq = generate(cfg)
        out = write_tum(seq, args.out, overwrite=args.overwrite, video=not args.no_video,
                        config=cfg, inputs=[args.composite])
        print(json.dumps({"out": str(out), "frames": len(seq), **seq.info}))
        return 0

    return run_command("wp-synth", body)


if __name__ == "__main__":
    sys.exit(main())
