"""scripts/profile_pose.py counts what the tracker ran, per component."""

from pathlib import Path

import numpy as np
from script_loader import load_script

from wildpose.io import Calibration, frames_from_arrays
from wildpose.pipeline import PoseConfig, estimate_poses
from wildpose.synth import SceneConfig, generate


def test_every_round_ba_and_dis_call_is_counted_for_its_component(monkeypatch):
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "scripts"))
    pp = load_script("profile_pose")
    counter = pp.WorkCounter()
    pp.instrument(counter, monkeypatch.setattr)
    seq = generate(SceneConfig(height=192, width=256, frames=48, motion="handheld", dynamic=1, seed=2))
    cfg = PoseConfig()
    estimate_poses(frames_from_arrays(seq.rgb, seq.timestamps),
                   Calibration(np.asarray(seq.intrinsics, dtype=np.float64)), cfg, progress=False)
    parts = counter.by_part()
    tracker = cfg.tracker
    final = parts["global_final"]
    assert final["rounds"] == sum(tracker.backend.final_iters) == final["ba_calls"]
    assert final["ba_iterations"] == final["rounds"] * tracker.backend.ba.iterations
    window, locate = parts["window"], parts["locate"]
    steps = locate["rounds"] / tracker.window.iters_locate
    assert steps == int(steps) and steps > 0
    # One or two sets of window rounds per step: two unless the step removed a keyframe.
    assert steps * tracker.window.iters <= window["rounds"] <= 2 * steps * tracker.window.iters
    assert window["ba_calls"] == window["rounds"] and window["ba_edge_iterations"] == window["round_edges"]
    for name in ("warmup", "locate", "window", "filler"):
        part = parts[name]
        assert part["dis_calls"] > 0 and part["dis_calls"] % 2 == 0, name  # a pair's two flows
        assert part["dis_calls"] <= 2 * (part["edges_new"] + part["edges_refreshed"]), name
    assert parts["warmup"]["edges_new"] > 0 and parts["timer_cpu_s"]["ba"] > 0
