"""Benchmark of wp-batch: short generated videos on a local 2-CPU Ray cluster against the
same videos run one after another by wp-depth in one process.

    python scripts/bench_batch.py --json [--videos 8] [--frames 16] [--cpus 2]

Both paths run the same wp-depth command per video (``--threads 1``, the batch's one CPU
per task). Reported: videos per hour and frames per second of each path (wall time from
the first video to the last; the Ray cluster's start is reported apart), and the Ray
path's overhead per video from the times the workers measure:

- ``stage_s``: wp-depth's own work on the video inside the task (what the sequential path
  also spends);
- ``task_s``: the whole task (also the worker's imports of torch and the pipeline on its
  first task, thread setup, the sweep of stale temporary folders);
- overhead per video = (wall x slots - sum of stage_s) / videos: every slot-second of the
  run not spent in wp-depth's work (scheduling, result transfer, the ledger, idle slots at
  the end, first-task imports), as a fraction of the mean stage_s; ``ray_overhead`` leaves
  out the first-task imports (a once-per-worker cost like the cluster's start), which
  ``worker_import_s`` gives.

The machine's load (``uptime``) is recorded with the numbers: on a shared machine the two
paths compete with other work differently.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from videodepth.batch.config import BatchConfig  # noqa: E402
from videodepth.batch.jobs import Job, Ledger  # noqa: E402
from videodepth.batch.runner import connect, run_jobs  # noqa: E402

OPTIONS = ["--cvd-iters", "20", "20", "--no-preview"]


def make_videos(folder: Path, n: int, frames: int) -> tuple[list[Path], list[str]]:
    from wildpose.synth import SceneConfig, generate, write_tum

    paths = []
    for k in range(n):
        seq = generate(SceneConfig(height=120, width=160, frames=frames, motion="lateral", dynamic=1,
                                   seed=k, speed_px=6.0))
        scene = write_tum(seq, folder / f"scene{k}")
        paths.append(shutil.copy(scene / "rgb.mp4", folder / f"v{k}.mp4"))
    return [Path(p) for p in paths], [repr(float(v)) for v in seq.intrinsics]


def load() -> str:
    return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()


def sequential(videos, K, out: Path) -> dict:
    from videodepth.cli import main as wp_depth

    times, frames = [], 0
    t0 = time.perf_counter()
    for v in videos:
        t = time.perf_counter()
        if wp_depth([str(v), "--intrinsics", *K, "--out", str(out / v.stem), "--quiet", "--threads", "1",
                     *OPTIONS]) != 0:
            raise SystemExit(f"wp-depth failed on {v}")
        times.append(time.perf_counter() - t)
        frames += json.loads((out / v.stem / "depth_run.json").read_text())["pose_frames"]
    wall = time.perf_counter() - t0
    return {"wall_s": wall, "videos_per_hour": len(videos) / wall * 3600, "frames_per_s": frames / wall,
            "per_video_s": times, "frames": frames}


def on_ray(videos, K, out: Path, cpus: int) -> dict:
    env = {"PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    import ray

    t = time.perf_counter()
    ray.init(num_cpus=cpus, include_dashboard=False, log_to_driver=False, runtime_env={"env_vars": env})
    start_s = time.perf_counter() - t
    try:
        with connect(None):  # the cluster just started (wp-batch's own path from here on)
            jobs = [Job(str(v), out / v.stem, K, list(OPTIONS), params={"stage": "depth"}) for v in videos]
            ledger = Ledger(out / "manifest.jsonl")
            for j in jobs:
                ledger.set(j.input, j.output, "pending")
            res = run_jobs(jobs, ledger, BatchConfig(), progress=False)
    finally:
        ray.shutdown()
    outs = list(res.outcomes.values())
    if any(o["status"] != "done" for o in outs):
        raise SystemExit(f"a batch job failed: {outs}")
    slots = cpus  # one CPU per task
    stage = [o["seconds"] for o in outs]
    task = [o["task_s"] for o in outs]
    first = {}
    for o in outs:  # each worker's first task carries its imports
        first.setdefault(o["pid"], o["task_s"] - o["seconds"])
    frames = sum(o["frames"] for o in outs)
    n = len(outs)
    over = (res.wall_s * slots - sum(stage)) / n
    imports = sum(first.values())
    return {"cluster_start_s": start_s, "wall_s": res.wall_s, "videos_per_hour": n / res.wall_s * 3600,
            "frames_per_s": frames / res.wall_s, "frames": frames, "slots": slots, "workers": len(first),
            "stage_s": stage, "task_s": task, "worker_import_s": sorted(first.values()),
            "overhead_per_video_s": over, "overhead_fraction": over / (sum(stage) / n),
            "ray_overhead_per_video_s": over - imports / n,
            "ray_overhead_fraction": (over - imports / n) / (sum(stage) / n)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--videos", type=int, default=8)
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--cpus", type=int, default=2, help="CPUs of the local Ray cluster (one per task)")
    ap.add_argument("--json", action="store_true", help="one line of JSON")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        videos, K = make_videos(tmp, args.videos, args.frames)
        load_before = load()
        seq = sequential(videos, K, tmp / "sequential")
        batch = on_ray(videos, K, tmp / "batch", args.cpus)
        report = {"videos": args.videos, "frames_per_video": args.frames, "input": "120x160 mp4",
                  "options": OPTIONS, "sequential_wp_depth": seq, "ray": batch,
                  "speedup": seq["wall_s"] / batch["wall_s"], "load_before": load_before,
                  "load_after": load()}
    print(json.dumps(report) if args.json else json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
