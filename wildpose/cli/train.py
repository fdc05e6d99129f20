"""``wp-train``: train the learned update operator and motion-mask detector, one stage of
the paper's curriculum at a time (static -> dynamic -> mask).

Examples::

    wp-train --stage static  --backbone MASt3R.pth --out runs/static --steps 200000
    wp-train --stage dynamic --backbone MASt3R.pth --init runs/static/wildpose.pth --out runs/dynamic
    wp-train --stage mask    --backbone MASt3R.pth --init runs/dynamic/wildpose.pth --out runs/mask
    wp-train --stage static  --backbone MASt3R.pth --data seqA seqB --out runs/real  # posed RGB-D folders
    wp-train ... --out runs/static --resume    # continue an interrupted run
    wp-train --stage static --backbone MASt3R.pth --out runs/s --workers 12 --val-clips 16

Clips are rendered on the fly by the synthetic generator unless ``--data`` names posed
RGB-D folders: the TUM layout (rgb.txt, depth.txt, groundtruth.txt, intrinsics.txt,
optional masks/: what ``wp-synth`` writes) or the posed RGB-D one (rgb/, depth/ in mm,
poses.txt, K.txt). Rendering a 384x512 clip takes seconds of a CPU core: give a GPU run
``--workers`` (processes that render ahead; the same clips as without).

The run folder keeps ``state.pt`` (for ``--resume``), ``log.jsonl`` and ``wildpose.pth``,
which ``wp-pose --frontend learned --weights`` loads.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from wildpose import __version__
from wildpose.cli.common import HelpFormatter, at_least_two, non_negative_int, positive_float, positive_int, run_command


def build_parser() -> argparse.ArgumentParser:
    from wildpose.train.config import STAGES, TrainConfig

    d = TrainConfig()
    p = argparse.ArgumentParser(prog="wp-train", description=__doc__.split("\n\n")[0],
                                epilog=__doc__.split("\n\n", 1)[1], formatter_class=HelpFormatter)
    p.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    p.add_argument("--stage", choices=list(STAGES), required=True, help="curriculum stage")
    p.add_argument("--backbone", required=True,
                   help="MASt3R checkpoint (MASt3R_ViTLarge_BaseDecoder_512_catmlpdpt_metric.pth)")
    p.add_argument("--out", required=True, help="run folder (new or empty, or with --resume)")
    p.add_argument("--init", help="start from these WildPose weights (the previous stage's "
                                  "wildpose.pth, or wildpose_v0.pth)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out")
    p.add_argument("--data", nargs="+", default=["synth"], metavar="SOURCE",
                   help="'synth' (sequences rendered on the fly) or TUM-layout folders")
    p.add_argument("--steps", type=positive_int, default=d.steps, help="optimiser steps")
    p.add_argument("--lr", type=positive_float, default=None,
                   help="peak learning rate (default: the stage's, 1.5e-3 / 1e-4 / 5e-3)")
    p.add_argument("--batch", type=positive_int, default=None,
                   help="clips per step (default: the stage's, 3 / 3 / 8)")
    p.add_argument("--iters", type=positive_int, default=d.iters, help="unrolled operator + BA iterations")
    p.add_argument("--frames", type=at_least_two, default=d.clip.frames, help="frames per clip")
    p.add_argument("--size", type=positive_int, nargs=2, default=None, metavar=("H", "W"),
                   help="training image size, multiples of 16 (default 384 512)")
    p.add_argument("--seed", type=non_negative_int, default=d.seed, help="seed of the clip draws")
    p.add_argument("--save-every", type=positive_int, default=d.save_every,
                   help="write state.pt and wildpose.pth every this many steps")
    p.add_argument("--val-clips", type=non_negative_int, default=d.val_clips,
                   help="held-out clips scored before training, every --val-every steps and at "
                        "the end (log.jsonl val_* lines)")
    p.add_argument("--val-every", type=positive_int, default=d.val_every, help="steps between scorings")
    p.add_argument("--net-size", choices=["full", "tiny"], default="full",
                   help="network sizes when not --init: the published ones, or the tiny test "
                        "configuration (for smoke runs with a tiny backbone)")
    p.add_argument("--workers", type=non_negative_int, default=d.workers,
                   help="processes that make clips ahead of the optimiser (0: in this one)")
    p.add_argument("--device", default=None, help="torch device (default: cuda when available, else cpu)")
    p.add_argument("--threads", type=positive_int, default=None, help="torch CPU threads")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)

    def body() -> int:
        import torch

        if args.threads:
            torch.set_num_threads(args.threads)
        device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
        from wildpose.errors import InputError
        from wildpose.nets import WildPoseConfig, WildPoseNet
        from wildpose.nets.checkpoint import load_mast3r_backbone, load_wildpose_checkpoint, note_backbone_choice
        from wildpose.train import STAGES, ClipConfig, FolderClips, SynthClips, TrainConfig, train
        from wildpose.train.trainer import run_net_config

        clip = ClipConfig(frames=args.frames, size=tuple(args.size) if args.size else ClipConfig().size)
        if clip.size[0] % 16 or clip.size[1] % 16:
            raise InputError(f"--size {clip.size[0]} {clip.size[1]}: both must be multiples of 16")
        cfg = TrainConfig(stage=args.stage, steps=args.steps, lr=args.lr, batch=args.batch,
                          iters=args.iters, seed=args.seed, save_every=args.save_every,
                          workers=args.workers, val_clips=args.val_clips,
                          val_every=args.val_every, clip=clip)
        if args.data == ["synth"]:
            source = SynthClips(clip, dynamic=STAGES[args.stage].dynamic)
        elif "synth" in args.data:
            raise InputError("--data takes 'synth' or folders, not both")
        else:
            source = FolderClips(args.data, clip)
        if args.resume and args.init:
            raise InputError("--resume continues from the run's own weights; drop --init")
        backbone = load_mast3r_backbone(args.backbone)
        if args.resume:
            net = WildPoseNet(run_net_config(args.out))
        elif args.init:
            init = load_wildpose_checkpoint(args.init, backbone=False)
            if init.has_backbone:
                note_backbone_choice(args.backbone, args.init)
            net = init.net
        else:
            net = WildPoseNet(WildPoseConfig() if args.net_size == "full" else WildPoseConfig.tiny())
        metrics = train(net, backbone, source, args.out, cfg, device=device,
                        resume=args.resume, progress=not args.quiet)
        out = Path(args.out)
        print(json.dumps({"out": str(out), "weights": str(out / "wildpose.pth"), **metrics}))
        return 0

    return run_command("wp-train", body)


if __name__ == "__main__":
    sys.exit(main())
