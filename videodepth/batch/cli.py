"""wp-batch: wp-depth (or wp-pose) over many videos on a Ray cluster, one task per video,
resumable.

    wp-batch VIDEO_OR_FOLDER... --out DIR --intrinsics fx fy cx cy [wp-depth options]
    wp-batch --manifest videos.jsonl --out DIR --address auto --cpus-per-task 4

Each video's result is DIR/<name>/, the folder `wp-depth VIDEO --out DIR/<name>` writes
(with --threads at the task's CPUs). DIR/manifest.jsonl records every video: status
(done, failed, pending), error, seconds, frames and node. A rerun skips the videos whose
folder is complete and those that failed (--retry-failed runs them again).

Inputs: videos, image folders, TUM folders, or folders of them. A --manifest line is
{"input": ..., "intrinsics": [fx, fy, cx, cy] or a file, "out": optional folder,
"options": optional list of wp-depth arguments for that video}.

Exit codes: 0 all done; 1 some videos failed (the summary lists them); 2 bad input;
130 interrupted (finished videos and the manifest are kept, no partial folder is left).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from wildpose import __version__
from wildpose.cli.common import HelpFormatter, non_negative_float, non_negative_int, positive_float, run_command
from wildpose.errors import InputError, WildPoseError


def build_parser() -> argparse.ArgumentParser:
    """wp-batch's own arguments (the stage's are parsed by the stage's parser). Its
    ``own_options`` maps each of its options to the number of values it takes."""
    from .config import BatchConfig

    d = BatchConfig()
    ap = argparse.ArgumentParser(prog="wp-batch", description=__doc__, formatter_class=HelpFormatter,
                                 epilog="Any other option is a wp-depth option (wp-pose's with --stage "
                                        "pose), given to every video: see wp-depth --help.")

    ap.own_options = {}

    def add(flag: str, values: int | str, **kw) -> None:
        ap.own_options[flag] = values
        ap.add_argument(flag, **kw)

    ap.add_argument("inputs", nargs="*", metavar="INPUT", help="videos, image folders, or folders of them")
    add("--out", 1, required=True, help="batch folder: DIR/<name>/ per video and DIR/manifest.jsonl")
    add("--intrinsics", "+", nargs="+", metavar="V", help="fx fy cx cy, or a calibration file, for every input "
        "without its own (as wp-depth --intrinsics)")
    add("--manifest", 1, metavar="FILE.jsonl", help="videos with their own intrinsics, output and options")
    add("--address", 1, help="join a running cluster: auto (the one started on this machine with "
        "`ray start --head`) or HOST:PORT of its head (default: start a local one on this machine's cores)")
    add("--cpus-per-task", 1, type=positive_float, default=d.cpus_per_task, metavar="N",
        help="CPUs per video; its thread pools get as many")
    add("--gpus-per-task", 1, type=non_negative_float, default=d.gpus_per_task, metavar="F",
        help="GPUs per video (a fraction shares one); with any, depth runs on cuda unless --device says")
    add("--retries", 1, type=non_negative_int, default=d.retries, metavar="K",
        help="reruns of a video whose worker process died; a video that fails by itself is not rerun")
    add("--retry-failed", 0, action="store_true", help="run the videos that failed before again")
    add("--stage", 1, choices=("pose", "depth"), default="depth",
        help="depth: wp-depth per video; pose: wp-pose")
    add("--no-progress", 0, action="store_true", help="no progress bar")
    add("--version", 0, action="version", version=f"%(prog)s {__version__}")
    return ap


def split_argv(argv: list[str], own_options: dict) -> tuple[list[str], list[str]]:
    """wp-batch's own option tokens, and the rest (inputs and stage options), in order."""
    own, rest = [], []
    i = 0
    while i < len(argv):
        tok = argv[i]
        flag = tok.split("=", 1)[0]
        if flag not in own_options:
            rest.append(tok)
            i += 1
            continue
        n = 0 if "=" in tok else own_options[flag]
        if n == "+":
            n = 1
            while i + n + 1 < len(argv) and not argv[i + n + 1].startswith("-"):
                n += 1
        own.extend(argv[i:i + 1 + n])
        i += 1 + n
    return own, rest


class _Token(str):
    """A command-line token that remembers its position (argparse keeps the objects)."""

    position: int


def stage_options(rest: list[str], stage: str) -> tuple[list[str], list[str]]:
    """Separate the inputs from the stage options among ``rest``: the stage's own parser
    consumes its options with their values, and the positionals it leaves are the inputs.
    Returns (inputs, options)."""
    from .task import stage_parser

    tokens = []
    for k, t in enumerate(["input", *rest, "--out", "out"]):  # what the stage requires, at -1
        tok = _Token(t)
        tok.position = k - 1 if 0 < k <= len(rest) else -1
        tokens.append(tok)
    parser = stage_parser(stage)
    ns, extras = parser.parse_known_args(tokens)
    unknown = [t for t in extras if t.startswith("-")]
    if unknown:
        parser.error(f"unrecognized arguments: {' '.join(unknown)}")
    positional = [t for t in (ns.input, *extras) if isinstance(t, _Token) and t.position >= 0]
    taken = {t.position for t in positional} | {-1}
    for flag in ("pose_dir", "example"):
        if getattr(ns, flag, None):
            raise InputError(f"--{flag.replace('_', '-')} is not a wp-batch option: each input is a video")
    inputs = [str(t) for t in sorted(positional, key=lambda t: t.position)]
    return inputs, [str(t) for t in tokens if t.position not in taken]


def _jobs(args, inputs: list[str], options: list[str], stage: str):
    from .jobs import Job, expand_inputs, read_input_manifest
    from .task import stage_argv, stage_parser

    out, cwd = Path(os.path.abspath(args.out)), os.getcwd()
    entries = [{"input": str(p), "intrinsics": None, "out": None, "options": [], "where": ""}
               for p in expand_inputs(inputs)]
    if args.manifest:
        entries += read_input_manifest(args.manifest)
    if not entries:
        raise InputError("no input: give videos, folders of them, or --manifest")
    jobs, names, checked = [], {}, set()
    for e in entries:
        given = e["intrinsics"] if e["intrinsics"] is not None else args.intrinsics
        if not given:
            raise InputError(f"{e['where'] or e['input']}: no intrinsics: give --intrinsics (or per video "
                             "in the --manifest)")
        intr = [given] if isinstance(given, str) else [str(v) for v in given]
        src = Path(os.path.abspath(e["input"]))
        target = out / (e["out"] or (src.stem if src.is_file() else src.name))
        if target.resolve() in names:
            raise InputError(f"{e['input']} and {names[target.resolve()]} would both write {target}: "
                             "name their outputs with \"out\" in a --manifest")
        names[target.resolve()] = e["input"]
        device = "cuda" if args.gpus_per_task else None
        job = Job(str(src), target, intr, [*options, *e["options"]], cwd=cwd,
                  params={"stage": stage, "device": device})
        if tuple(job.options) not in checked:  # reported now, with the line they come from, not by each task
            stage_parser(stage, f"{e['where'] or e['input']}: ").parse_args(stage_argv(job, stage, 1, device)[1:])
            checked.add(tuple(job.options))
        jobs.append(job)
    return out, jobs


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    ap = build_parser()
    own, rest = split_argv(argv, ap.own_options)
    if any(t in ("-h", "--help") for t in rest):
        ap.print_help()
        return 0
    args = ap.parse_args(own)  # the stage's parser and Ray are imported after this
    return run_command("wp-batch", lambda: _run(args, rest), errors=(WildPoseError, OSError, ImportError))


def _run(args, rest: list[str]) -> int:
    from .config import BatchConfig
    from .jobs import Ledger, plan
    from .runner import connect, import_ray, run_jobs
    from .summary import print_summary
    from .task import PROGS

    import_ray()  # a missing Ray is said before any work
    inputs, options = stage_options(rest, args.stage)
    out, jobs = _jobs(args, [*args.inputs, *inputs], options, args.stage)
    out.mkdir(parents=True, exist_ok=True)
    ledger = Ledger(out / "manifest.jsonl")
    todo, complete = plan(jobs, ledger, args.stage, retry_failed=args.retry_failed,
                          overwrite="--overwrite" in options)
    ledger.flush(force=True)
    cfg = BatchConfig(address=args.address, cpus_per_task=args.cpus_per_task,
                      gpus_per_task=args.gpus_per_task, retries=args.retries)
    result = None
    if todo:
        with connect(cfg.address):
            result = run_jobs(todo, ledger, cfg, prog=PROGS[args.stage], progress=not args.no_progress,
                              done_before=complete)
    return print_summary(ledger, jobs, result, out)


if __name__ == "__main__":
    sys.exit(main())
