#!/usr/bin/env python3
"""The pose stage's work, counted per tracker component on one wp-pose run: a speed measure
that stays valid on a shared machine, where wall times do not.

Per component (warm-up, locating each new keyframe, the window's rounds, the periodic and the
final global BAs, loop detection, the filler): update rounds and their edges, DIS calls and
the CPU seconds of the threads that ran them, the edges whose flow was computed for the first
time or recomputed (refreshed: the geometry moved ``DISConfig.refresh_px`` from the flow's
start), BA calls, Gauss-Newton iterations, edge-iterations and CPU seconds; then the process
CPU seconds inside each of the tracker's timers and in total, and the peak RSS. The counts
are deterministic for a given draw (``bench_pose.jittered``); the CPU seconds grow with the
machine's load, but far less than its wall times.

    python scripts/profile_pose.py --json [--data ../shared/data] [--draw 0] [--kitti]
                                   [--out /tmp/profile_pose] [-- extra wp-pose options]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import threading
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
from bench_pose import SHARED, jittered

import wildpose.frontend.classical as classical
import wildpose.tracker.factors as factors_module
import wildpose.tracker.filler as filler_module
import wildpose.tracker.tracker as tracker_module
from wildpose.cli.pose import main as wp_pose
from wildpose.io import parse_intrinsics
from wildpose.tracker.backend import Backend
from wildpose.tracker.factors import Factors
from wildpose.tracker.loops import LoopCloser
from wildpose.tracker.state import Timers
from wildpose.tracker.warmup import Warmup
from wildpose.tracker.window import FrontendWindow

COMPONENTS = ["warmup", "locate", "window", "global_periodic", "global_final", "loops", "filler"]


class WorkCounter:
    """Counts keyed by (component, quantity); the component is that of the innermost scope
    (:meth:`scoped`) the tracker's thread is in, which the DIS pool's threads, working for
    it meanwhile, count for too."""

    def __init__(self):
        self.counts: dict[tuple[str, str], float] = defaultdict(float)
        self.component = "other"
        self.lock = threading.Lock()

    def add(self, quantity: str, value: float, component: str | None = None):
        with self.lock:
            self.counts[(component or self.component, quantity)] += value

    def by_part(self) -> dict[str, dict[str, float]]:
        """{component: {quantity: value}}; the timers' CPU seconds under "timer_cpu_s"."""
        out: dict[str, dict[str, float]] = defaultdict(dict)
        for (part, quantity), value in sorted(self.counts.items()):
            out[part][quantity] = round(value, 3)
        return out

    def scoped(self, name, fn):
        """``fn`` running with ``name(args, kwargs)`` (or ``name``) as the current component."""
        def wrapped(*args, **kwargs):
            previous = self.component
            self.component = name(args, kwargs) if callable(name) else name
            try:
                return fn(*args, **kwargs)
            finally:
                self.component = previous
        return wrapped


def instrument(counter: WorkCounter, patch=setattr) -> None:
    """Wrap the tracker's components, the DIS call, the operator update and the BAs, each
    replaced by ``patch(owner, name, wrapper)`` (a test passes one that undoes it)."""
    patch(FrontendWindow, "step", counter.scoped("window", FrontendWindow.step))
    patch(Warmup, "run", counter.scoped("warmup", Warmup.run))
    patch(LoopCloser, "close", counter.scoped("loops", LoopCloser.close))
    patch(Backend, "run", counter.scoped(lambda a, k: "global_periodic" if k.get("use_prior") else "global_final",
                                         Backend.run))
    patch(tracker_module, "fill_trajectory", counter.scoped("filler", tracker_module.fill_trajectory))

    def located(args, kwargs):
        return "locate" if kwargs.get("motion_only") and counter.component == "window" else counter.component
    patch(Factors, "rounds", counter.scoped(located, Factors.rounds))
    iterate = Factors.iterate

    def counted_iterate(self, ii, *args, **kwargs):
        counter.add("rounds", 1)
        counter.add("round_edges", ii.numel())
        return iterate(self, ii, *args, **kwargs)
    patch(Factors, "iterate", counted_iterate)

    dis_flow = classical.dis_flow

    def timed_dis(*args):
        component, t = counter.component, time.thread_time()
        flow = dis_flow(*args)
        counter.add("dis_calls", 1, component)
        counter.add("dis_cpu_s", time.thread_time() - t, component)
        return flow
    patch(classical, "dis_flow", timed_dis)
    update = classical.DISFlowOperator.update

    def counted_update(self, frames_i, frames_j, state, coords, valid):
        upd, new = update(self, frames_i, frames_j, state, coords, valid)
        moved = (new["init"] != state["init"]).flatten(1).any(1)
        counter.add("edges_new", int((new["computed"] & ~state["computed"]).sum()))
        counter.add("edges_refreshed", int((moved & state["computed"]).sum()))
        return upd, new
    patch(classical.DISFlowOperator, "update", counted_update)

    for module in (factors_module, filler_module):
        for name in ("bundle_adjust", "bundle_adjust_intrinsics"):
            if hasattr(module, name):
                patch(module, name, timed_ba(counter, getattr(module, name)))

    class Span:
        def __init__(self, totals, name):
            self.totals, self.name = totals, name

        def __enter__(self):
            self.t, self.cpu = time.perf_counter(), time.process_time()

        def __exit__(self, *exc):
            self.totals[self.name] = self.totals.get(self.name, 0.0) + time.perf_counter() - self.t
            counter.add(self.name, time.process_time() - self.cpu, "timer_cpu_s")
    patch(Timers, "__call__", lambda self, name: Span(self.totals, name))


def timed_ba(counter: WorkCounter, ba):
    def wrapped(poses, disps, intrinsics, target, weight, eta, ii, jj, *args, **kwargs):
        t = time.process_time()
        out = ba(poses, disps, intrinsics, target, weight, eta, ii, jj, *args, **kwargs)
        iters = kwargs["config"].iterations
        counter.add("ba_calls", 1)
        counter.add("ba_iterations", iters)
        counter.add("ba_edge_iterations", ii.numel() * iters)
        counter.add("ba_cpu_s", time.process_time() - t)
        return out
    return wrapped


def sequence_args(data: Path, kitti: bool, draw: int) -> list[str]:
    """wp-pose's input and ``jittered`` intrinsics: hololens-000, or KITTI's 51 frames."""
    if kitti:
        root = data / "kitti-06-first51"
        first = (root / "calib.txt").read_text().splitlines()[0].split(":")[-1]
        P0 = np.array(first.split(), dtype=np.float64).reshape(3, 4)
        K = [P0[0, 0], P0[1, 1], P0[0, 2], P0[1, 2]]
        return [str(root / "image_l"), "--intrinsics", *jittered(K, draw), "--start", "0", "--end", "51"]
    root = data / "hololens-000"
    K = parse_intrinsics(file=root / "K.txt").intrinsics
    return [str(root / "rgb"), "--intrinsics", *jittered(K, draw)]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", action="store_true", help="print the result as indented JSON")
    ap.add_argument("--data", type=Path, default=SHARED, help="folder holding hololens-000 and kitti-06-first51")
    ap.add_argument("--draw", type=int, default=0, help="bench_pose.jittered draw of the intrinsics")
    ap.add_argument("--kitti", action="store_true", help="KITTI 06 frames 0:51 instead of hololens-000")
    ap.add_argument("--out", type=Path, default=Path("/tmp/profile_pose"), help="wp-pose's output folder")
    ap.add_argument("extra", nargs="*", help="more wp-pose options (after --)")
    args = ap.parse_args()
    counter = WorkCounter()
    instrument(counter)
    t, cpu = time.perf_counter(), time.process_time()
    if wp_pose(sequence_args(args.data, args.kitti, args.draw) + args.extra + ["--out", str(args.out), "--quiet"]):
        raise RuntimeError("wp-pose failed")
    by_part = counter.by_part()
    res = {"components": {c: by_part.pop(c, {}) for c in COMPONENTS}, "timer_cpu_s": by_part.pop("timer_cpu_s", {}),
           "other": by_part.pop("other", {}), "wall_s": time.perf_counter() - t, "cpu_s": time.process_time() - cpu,
           "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
           "load_average": list(os.getloadavg())}
    print(json.dumps(res, indent=1) if args.json else res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
