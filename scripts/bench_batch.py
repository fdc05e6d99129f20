"""Benchmark of wp-batch: short generated videos on a local 2-CPU Ray cluster against the
same videos run one after another by wp-depth in one process.

    python scripts/bench_batch.py --json [--videos 8] [--frames 16] [--cpus 2]

Both paths run the same wp-depth command per video (``--threads 1``, the batch's one CPU
per task). Reported: videos per hour and frames per second of each path (wall time from
the first video to the last; the Ray cluster's start, ``cluster_start_s``, apart), and the
Ray path's overhead per video from the clock times the workers report. The slots' time
(wall x slots) splits into:

- ``stage_s``: wp-depth's own work on each video inside its task (what the sequential path
  spends too, though two videos at once on two cores each run slower);
- ``in_task_outside_stage_s``: the rest of the tasks (a worker's imports on its first task,
  thread setup, the sweep of stale temporary folders);
- ``wait_first_task_s`` and ``wait_between_tasks_s``: each worker's wait for its first task
  and between its tasks (Ray's dispatch, result transfer, the driver's bookkeeping);
- ``idle_after_last_task_s``: a worker with nothing left while another finishes (uneven
  videos, not a cost per video).

``overhead_fraction`` = (in-task rest + waits) / videos over the mean ``stage_s``: the
Ray path's cost per video for this batch, with each worker's start (its wait for its first
task: a Python process that imports Ray, once per worker for the cluster's life) spread
over the batch's few videos. ``steady_overhead_fraction`` leaves the workers' start out
(the waits between tasks and the in-task rest, per video): what a long batch pays.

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


def make_videos(folder: Path, n: int, frames: int) -> None:
    """``folder/v<k>.mp4`` (generated dynamic scenes) and ``folder/intrinsics``."""
    from wildpose.synth import SceneConfig, generate, write_tum

    for k in range(n):
        seq = generate(SceneConfig(height=120, width=160, frames=frames, motion="lateral", dynamic=1,
                                   seed=k, speed_px=6.0))
        scene = write_tum(seq, folder / f"scene{k}")
        shutil.copy(scene / "rgb.mp4", folder / f"v{k}.mp4")
        shutil.rmtree(scene)
    (folder / "intrinsics").write_text(" ".join(repr(float(v)) for v in seq.intrinsics))


def load() -> str:
    return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()


def sequential(videos, K, out: Path) -> dict:
    from videodepth.cli import main as wp_depth

    times, frames = [], 0
    t0, cpu = time.perf_counter(), time.process_time()
    for v in videos:
        t = time.perf_counter()
        if wp_depth([str(v), "--intrinsics", *K, "--out", str(out / v.stem), "--quiet", "--threads", "1",
                     *OPTIONS]) != 0:
            raise SystemExit(f"wp-depth failed on {v}")
        times.append(time.perf_counter() - t)
        frames += json.loads((out / v.stem / "depth_run.json").read_text())["pose_frames"]
    wall, cpu = time.perf_counter() - t0, time.process_time() - cpu
    return {"wall_s": wall, "videos_per_hour": len(videos) / wall * 3600, "frames_per_s": frames / wall,
            "frames_per_cpu_s": frames / cpu,
            "per_video_s": times, "frames": frames}


def on_ray(videos, K, out: Path, cpus: int) -> dict:
    import ray

    # The workers import this checkout (inherited from the cluster's environment, as an
    # installed package would be; a runtime_env would start other workers than the cluster's).
    os.environ["PYTHONPATH"] = os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])
    t = time.perf_counter()
    ray.init(num_cpus=cpus, include_dashboard=False, log_to_driver=False)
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
    return summarise(outs, res.started, res.wall_s, start_s, cpus)


def summarise(outs: list[dict], started: float, wall: float, start_s: float, slots: int) -> dict:
    """Split the slots' time (wall x slots) into wp-depth's work, the rest of each task,
    the waits for each worker's first task and between its tasks (Ray's dispatch and
    result transfer), and the idle end of each worker after its last task."""
    n, stage = len(outs), [o["seconds"] for o in outs]
    workers: dict[int, list[dict]] = {}
    for o in sorted(outs, key=lambda o: o["started"]):
        workers.setdefault(o["pid"], []).append(o)
    first_wait = sum(w[0]["started"] - started for w in workers.values())
    between = sum(b["started"] - a["ended"] for w in workers.values() for a, b in zip(w, w[1:]))
    in_task = sum(o["task_s"] - o["seconds"] for o in outs)
    idle_end = sum(started + wall - w[-1]["ended"] for w in workers.values())
    per_video, steady = (first_wait + between + in_task) / n, (between + in_task) / n
    frames = sum(o["frames"] for o in outs)
    return {"cluster_start_s": start_s, "wall_s": wall, "videos_per_hour": n / wall * 3600,
            "frames_per_s": frames / wall, "frames_per_s_per_cpu": frames / wall / slots, "frames": frames,
            "frames_per_cpu_s": frames / sum(o["cpu_s"] for o in outs),
            "slots": slots, "workers": len(workers), "stage_s": stage, "task_s": [o["task_s"] for o in outs],
            "cpu_s": [o["cpu_s"] for o in outs],
            "wait_first_task_s": first_wait, "wait_between_tasks_s": between, "in_task_outside_stage_s": in_task,
            "idle_after_last_task_s": idle_end, "overhead_per_video_s": per_video,
            "overhead_fraction": per_video / (sum(stage) / n), "steady_overhead_per_video_s": steady,
            "steady_overhead_fraction": steady / (sum(stage) / n)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--videos", type=int, default=8)
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--cpus", type=int, default=2, help="CPUs of the local Ray cluster (one per task)")
    ap.add_argument("--cache", help="keep the generated videos in this folder and reuse them")
    ap.add_argument("--json", action="store_true", help="one line of JSON")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        cache = Path(args.cache or tmp) / f"videos{args.videos}x{args.frames}"
        if not cache.is_dir():
            make_videos(cache.with_suffix(".partial"), args.videos, args.frames)
            cache.with_suffix(".partial").rename(cache)
        K = (cache / "intrinsics").read_text().split()
        videos = [cache / f"v{k}.mp4" for k in range(args.videos)]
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
