"""Throughput of the pose estimator's input/output layer (wildpose.io).

    python scripts/bench_io.py --json

Measures, on one thread: frames/s of reading + preprocessing the real hololens-000 image
folder (373 JPEGs, 360x540) when present; of a synthetic 1080p mp4 (decode + resize, with
and without undistortion); ms per 1/8-resolution mask brought back to 1080p; and seconds
to write a whole pose-stage folder for 300 frames; and, with ``--stream-frames N1 N2 ...``,
the peak resident memory of ``wp-pose`` on static-camera videos of N1, N2, ... frames (one
keyframe each, every run in its own process), which should not grow with the video length.
Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from wildpose.io import (
    Calibration,
    OutputFolder,
    PoseResult,
    Preprocessor,
    open_source,
    parse_intrinsics,
    write_pose_outputs,
)

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def _fps(source, pre) -> float:
    t0 = time.perf_counter()
    n = sum(1 for f in source if pre(f.rgb) is not None)
    return n / (time.perf_counter() - t0)


def _video(path: Path, n: int) -> None:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 30.0, (1920, 1080))
    rng = np.random.default_rng(0)
    base = cv2.resize(rng.integers(0, 255, (135, 240, 3), dtype=np.uint8), (1920, 1080))
    for k in range(n):
        writer.write(np.roll(base, 8 * k, axis=1))
    writer.release()


# Runs wp-pose in a fresh process and prints that process's peak resident memory (MB).
_PEAK_RSS = """
import resource, sys
from wildpose.cli.pose import main
code = main(sys.argv[1:])
print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 if code == 0 else -1)
"""


def _static_video(path: Path, n: int) -> None:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 30.0, (540, 360))
    frame = cv2.resize(np.random.default_rng(3).integers(0, 255, (45, 68, 3), dtype=np.uint8),
                       (540, 360))
    for _ in range(n):
        writer.write(frame)
    writer.release()


def stream_rss(counts: list[int], tmp: Path) -> dict:
    """Peak RSS (MB) of wp-pose on a static video of each length, and the growth per frame."""
    rss = {}
    for n in counts:
        video = tmp / f"static_{n}.mp4"
        _static_video(video, n)
        cmd = [sys.executable, "-c", _PEAK_RSS, str(video), "--intrinsics", "500", "500",
               "269.5", "179.5", "--out", str(tmp / f"pose_{n}"), "--quiet"]
        run = subprocess.run(cmd, capture_output=True, text=True, check=True)
        rss[str(n)] = round(float(run.stdout.split()[-1]), 1)
    lo, hi = min(counts), max(counts)
    growth = (rss[str(hi)] - rss[str(lo)]) * 1024 / max(hi - lo, 1)
    return {"stream_peak_rss_mb": rss, "stream_rss_growth_kb_per_frame": round(growth, 2)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--video-frames", type=int, default=60)
    ap.add_argument("--stream-frames", type=int, nargs="+", default=[], metavar="N")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    out: dict = {"threads": 1}
    holo = DATA / "hololens-000"
    if holo.is_dir():
        src = open_source(holo / "rgb")
        pre = Preprocessor(parse_intrinsics(file=holo / "K.txt"), src.input_size)
        out["hololens_folder_fps"] = round(_fps(src, pre), 1)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        _video(tmp / "clip.mp4", args.video_frames)
        src = open_source(tmp / "clip.mp4")
        calib = Calibration([1400.0, 1400.0, 959.5, 539.5])
        pre = Preprocessor(calib, src.input_size)
        out["video_1080p_fps"] = round(_fps(src, pre), 1)
        pre_d = Preprocessor(Calibration(calib.intrinsics, [-0.2, 0.05, 0.0, 0.0, 0.0]),
                             src.input_size)
        out["video_1080p_undistort_fps"] = round(_fps(src, pre_d), 1)
        h, w = pre.working_size
        mask = np.random.default_rng(1).random((h // 8, w // 8)) > 0.5
        pre.to_input_resolution(mask)  # builds the cached map
        t0 = time.perf_counter()
        for _ in range(20):
            pre.to_input_resolution(mask)
        out["mask_to_1080p_ms"] = round((time.perf_counter() - t0) / 20 * 1e3, 2)

        n, k, e = 300, 60, 400
        rng = np.random.default_rng(2)
        c2w = np.tile(np.eye(4), (n, 1, 1))
        c2w[:, 2, 3] = np.linspace(0, 10, n)
        result = PoseResult(
            c2w, np.arange(n), np.arange(n) / 30.0, np.arange(0, n, n // k), pre.intrinsics,
            calib.intrinsics, pre.working_size, src.input_size,
            rng.random((k, h // 8, w // 8)), rng.random((n, h // 8, w // 8)),
            rng.integers(0, k, e), rng.integers(0, k, e), rng.random((e, h // 8, w // 8)),
            ((i, pre.to_input_resolution(mask)) for i in range(n)), {"bench": True})
        t0 = time.perf_counter()
        with OutputFolder(tmp / "out") as folder:
            write_pose_outputs(folder, result)
        out["write_pose_folder_300_frames_1080p_masks_s"] = round(time.perf_counter() - t0, 2)
        out["working_size_1080p"] = list(pre.working_size)
        if args.stream_frames:
            out.update(stream_rss(args.stream_frames, tmp))
    print(json.dumps(out) if args.json else json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
