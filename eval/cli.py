"""``wp-eval``: reproduce a benchmark table of the paper with one command.

    wp-eval pose  --dataset bonn --root DIR [--sequences ...] [--pred DIR] [--out DIR]
    wp-eval depth --dataset bonn --root DIR --stride 10 [--pred DIR]
    wp-eval protocols                      # list protocols and their settings
    wp-eval published bonn                 # print the paper's numbers of one table

``--dataset`` takes a dataset (its default protocol: tum -> tum_dynamic) or a protocol name
(tum_static, 7scenes, ...). Without ``--pred`` the pipeline runs on every sequence.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import yaml

from wildpose import __version__
from wildpose.cli.common import positive_float, positive_int, run_command
from wildpose.errors import InputError, MissingInputError

__all__ = ["main"]


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="wp-eval", description=__doc__.split("\n\n")[0])
    ap.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = ap.add_subparsers(dest="command", required=True)

    def common(p):
        p.add_argument("--dataset", required=True, help="dataset or protocol name (see `wp-eval protocols`)")
        p.add_argument("--root", required=True, type=Path, help="dataset root, as distributed")
        p.add_argument("--sequences", nargs="+", help="sequence ids, each required "
                       "(default: those of the protocol's that "
                            "are under --root; the report names the others)")
        p.add_argument("--pred", type=Path, help="evaluate existing outputs PRED/<sequence>/ instead of running")
        p.add_argument("--out", type=Path, help="report folder (default: wp-eval-<protocol>-<command>)")
        p.add_argument("--config", type=Path, help="YAML file passed to the pipeline as its config mapping")
        p.add_argument("--pipeline", help="'module:function' to run instead of the default hook")
        p.add_argument("--overwrite", action="store_true", help="replace an existing report folder")
        p.add_argument("--ray", action="store_true", help="run the pipeline on the sequences in parallel, one Ray "
                       "task each, as wp-batch does (needs pip install 'wildpose[batch]')")
        p.add_argument("--address", help="with --ray: the running cluster to join (auto, or HOST:PORT of its head; "
                       "default: a new local one on this machine's cores)")

    pose = sub.add_parser("pose", help="camera tracking (ATE) benchmark")
    common(pose)
    pose.add_argument("--alignment", choices=["sim3", "se3", "none"], help="override the protocol's")
    pose.add_argument("--max-gap", type=positive_float, help="timestamp association gap [s]")
    pose.add_argument("--min-coverage", type=_fraction, default=0.5,
                      help="fraction of GT frames a prediction must match (default 0.5)")

    depth = sub.add_parser("depth", help="video depth benchmark")
    common(depth)
    depth.add_argument("--stride", type=positive_int, help="temporal stride (paper: 10)")
    depth.add_argument("--alignment", choices=["median_scale_shift", "lstsq_disparity", "scale", "none"])
    depth.add_argument("--min-depth", type=float)
    depth.add_argument("--max-depth", type=float)
    depth.add_argument("--cap", type=float, help="clip aligned predictions to this depth [m]")
    depth.add_argument("--track-all-frames", action="store_true",
                       help="run the pipeline on every frame and give depth to every stride-th "
                            "(wp-depth --depth-every; not the paper's protocol, which feeds the "
                            "strided frames)")

    sub.add_parser("protocols", help="list benchmark protocols")
    pub = sub.add_parser("published", help="print the paper's numbers of one table")
    pub.add_argument("table")
    return ap


def _read_config(path: Path) -> dict:
    if not path.is_file():
        raise MissingInputError(f"--config file not found: {path}")
    try:
        config = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise InputError(f"--config {path} is not valid YAML: {exc}") from None
    if config is not None and not isinstance(config, dict):
        raise InputError(f"--config {path} must hold a mapping of pipeline options")
    return config


def _fraction(text: str) -> float:
    value = positive_float(text)
    if value > 1:
        raise argparse.ArgumentTypeError(f"{text} is not a fraction in (0, 1]")
    return value


def _run(args) -> Path:
    from eval import runner
    from eval.metrics.depth import DepthEvalConfig
    from eval.protocols import protocol_for
    from wildpose.runtime import tune_allocator

    tune_allocator()

    protocol = protocol_for(args.dataset, args.command)
    out = args.out or Path(f"wp-eval-{protocol.name}-{args.command}")
    config = _read_config(args.config) if args.config else None
    if args.address and not args.ray:
        raise InputError("--address names the Ray cluster of --ray: give --ray too")
    kw = dict(sequences=args.sequences, pred_dir=args.pred, pipeline=args.pipeline, config=config,
              overwrite=args.overwrite, ray=args.ray, address=args.address)
    if args.command == "pose":
        return runner.run_pose_benchmark(protocol, args.root, out, alignment=args.alignment,
                                         max_gap=args.max_gap, min_coverage=args.min_coverage, **kw)
    pick = lambda v, d: d if v is None else v  # noqa: E731
    dc = DepthEvalConfig(pick(args.alignment, protocol.alignment), pick(args.min_depth, protocol.min_depth),
                         pick(args.max_depth, protocol.max_depth), pick(args.cap, protocol.cap),
                         pick(args.stride, protocol.stride))
    return runner.run_depth_benchmark(protocol, args.root, out, depth_config=dc,
                                      track_all_frames=args.track_all_frames, **kw)


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    return run_command("wp-eval", lambda: _command(args))


def _command(args) -> int:
    from eval.protocols import list_protocols, load_protocol, published_table
    from eval.report import markdown_table

    if args.command == "protocols":
        for name in list_protocols():
            p = load_protocol(name)
            print(f"{name:16s} {p.command:5s} dataset={p.dataset:12s} sequences={len(p.sequences):2d} "
                  f"metric={p.metric} unit={p.unit} stride={p.stride} resolution={p.resolution} "
                  f"table={p.table}")
        return 0
    if args.command == "published":
        t = published_table(args.table)
        print(f"{t.title} ({t.label}), {t.metric} [{t.unit}]\n")
        print(markdown_table(["Method", "group", *t.columns],
                             [[r.method, r.group, *("-" if v is None else f"{v:g}" for v in r.values)]
                              for r in t.rows]))
        return 0
    out = _run(args)
    print((out / "table.md").read_text())
    print(f"report written to {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
