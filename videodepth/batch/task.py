"""What runs inside a worker for one job, and the wp-depth / wp-pose command line of a
video.

A video's job parses its command line with the stage's own parser and runs it through the
stage's entry point (:func:`videodepth.cli.run`, :func:`wildpose.cli.pose.run`), so its
output folder is the one ``wp-depth VIDEO ...`` writes; the command line recorded in its
``run.json`` is that equivalent wp-depth command.
"""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import os
import time
from pathlib import Path

from wildpose.errors import InputError, WildPoseError

from .jobs import Job, remove_partial_folders

log = logging.getLogger(__name__)

__all__ = ["execute", "run_stage", "stage_argv", "stage_parser", "PROGS"]

PROGS = {"pose": "wp-pose", "depth": "wp-depth"}
# Environment variables that size the thread pools of libraries loaded later in a worker.
THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


def stage_parser(stage: str, where: str = "") -> argparse.ArgumentParser:
    """The stage command's own parser, raising InputError (naming ``where``) instead of
    exiting on a bad argument."""
    if stage == "depth":
        from videodepth.cli import build_parser
    else:
        from wildpose.cli.pose import build_parser
    parser = build_parser()

    def error(message: str):
        raise InputError(f"{where}{PROGS[stage]} options: {message}")

    parser.error = error
    return parser


def stage_argv(job: Job, stage: str, threads: int, device: str | None = None) -> list[str]:
    """The command line that makes ``wp-depth`` (``wp-pose``) write ``job``'s output folder:
    the video, its intrinsics and output folder, the job's options, ``--threads`` at the
    task's CPUs unless the options set it, and ``--device`` when the task has a GPU."""
    argv = [PROGS[stage], job.input]
    if job.intrinsics:
        argv += ["--intrinsics", *job.intrinsics]
    argv += ["--out", str(job.output), "--quiet", *job.options]
    given = {o.split("=", 1)[0] for o in job.options}
    if "--threads" not in given:
        argv += ["--threads", str(threads)]
    if device and "--device" not in given:
        argv += ["--device", device]
    return argv


def set_threads(n: int) -> None:
    """Size the worker's thread pools to its ``n`` CPUs: torch's, OpenCV's, and OpenMP's
    and BLAS's for libraries initialised after this."""
    import cv2
    import torch

    for var in THREAD_VARIABLES:
        os.environ[var] = str(n)
    torch.set_num_threads(n)
    cv2.setNumThreads(n)


def run_stage(job: Job, *, stage: str, threads: int, device: str | None = None) -> dict:
    """Run one video through wp-depth (``stage`` "depth") or wp-pose ("pose"). Returns
    ``seconds`` (the stage's wall time), ``cpu_s`` (its processor time, all threads: on a
    busy machine the fair measure of its cost) and ``frames`` (frames tracked)."""
    argv = stage_argv(job, stage, threads, device)
    if Path(job.output).exists():  # incomplete, or complete and the batch asked to redo it
        argv.append("--overwrite")
    args = stage_parser(stage).parse_args(argv[1:])
    t, cpu = time.perf_counter(), time.process_time()
    if stage == "depth":
        from videodepth.cli import run

        _, summary = run(args, argv)
        frames = summary["pose_frames"]
    else:
        from wildpose.cli.pose import run

        out = run(args, argv)
        frames = json.loads((out / "run.json").read_text())["counts"]["frames"]
    return {"seconds": time.perf_counter() - t, "cpu_s": time.process_time() - cpu, "frames": frames}


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def execute(job: Job, threads: int, prog: str) -> dict:
    """Run ``job`` in this worker and return its outcome: ``status`` (done | failed),
    ``error`` (the line ``prog`` prints for the failure), ``seconds``, ``frames``, ``node``,
    ``pid``, and the task's own ``task_s`` with its ``started`` / ``ended`` clock times.
    A failure of the job is an outcome, not an exception, so Ray does not retry it; a
    worker that dies is retried by Ray."""
    import ray

    t0, started = time.perf_counter(), time.time()
    if job.cwd and os.path.isdir(job.cwd):
        os.chdir(job.cwd)
    set_threads(threads)
    # Only this task writes this output now: what lies beside it is a killed attempt's.
    remove_partial_folders(Path(job.output))
    module, _, name = job.action.partition(":")
    outcome = {"status": "done", "error": None, "node": ray.util.get_node_ip_address(), "pid": os.getpid()}
    try:
        fields = getattr(importlib.import_module(module), name)(job, threads=threads, **job.params)
    except (WildPoseError, OSError, ImportError) as e:  # what the command reports in one line
        fields = {}
        outcome.update(status="failed", error=_one_line(f"{prog}: error: {e}"))
    except Exception as e:
        log.exception("%s failed", job.input)
        fields = {}
        outcome.update(status="failed", error=_one_line(f"{prog}: internal error: {type(e).__name__}: {e}"))
    outcome.update(task_s=time.perf_counter() - t0, started=started, ended=time.time())
    outcome["seconds"] = fields.pop("seconds", outcome["task_s"])
    outcome.update(fields)
    return outcome
