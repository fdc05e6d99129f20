"""wp-batch on a real local Ray cluster: outcomes and messages per video, resuming, retry of
a killed worker, equality with single-video wp-depth, and joining a cluster started with
`ray start --head`."""

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import pytest

ray = pytest.importorskip("ray")

REPO = Path(__file__).resolve().parents[1]
# Tiny and fast: the stage options every run of this file uses.
FAST = ["--cvd-iters", "5", "5", "--no-preview"]


@pytest.fixture(scope="module")
def videos(tmp_path_factory):
    """Two generated mp4 videos, one generated TUM folder and one corrupt mp4, in one folder,
    with the generator's intrinsics."""
    from wildpose.synth import SceneConfig, generate, write_tum

    root = tmp_path_factory.mktemp("videos")
    src = root / "in"
    src.mkdir()
    for seed, name in enumerate(["a", "b", "c"]):
        seq = generate(SceneConfig(height=96, width=128, frames=8, motion="lateral", dynamic=1, seed=seed,
                                   speed_px=8.0))
        scene = write_tum(seq, root / f"scene_{name}", video=name != "c")
        if name == "c":
            shutil.move(scene, src / "c")
        else:
            shutil.copy(scene / "rgb.mp4", src / f"{name}.mp4")
    (src / "broken.mp4").write_bytes(np.random.default_rng(0).bytes(4000))
    return src, [str(v) for v in seq.intrinsics]


@pytest.fixture(scope="module")
def cluster():
    # The workers import this repository, and this module for wp-eval's injected pipeline.
    # (in the environment the cluster's processes inherit: a runtime_env would make Ray start
    # separate workers for it instead of the ones it starts with the cluster)
    before = os.environ.get("PYTHONPATH")
    os.environ["PYTHONPATH"] = os.pathsep.join([str(REPO), str(REPO / "tests"), before or ""])
    try:
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    finally:
        os.environ.pop("PYTHONPATH") if before is None else os.environ.update(PYTHONPATH=before)
    yield
    ray.shutdown()


def _batch(argv) -> int:
    from videodepth.batch.cli import main

    return main([*argv, "--no-progress"])


def _ledger(out: Path) -> dict:
    return {r["output"]: r for r in map(json.loads, (out / "manifest.jsonl").read_text().splitlines())}


def _snapshot(folder: Path) -> dict:
    return {str(p.relative_to(folder)): (p.read_bytes(), p.stat().st_mtime_ns)
            for p in sorted(folder.rglob("*")) if p.is_file()}


def _same_outputs(a: Path, b: Path) -> None:
    """Every file of two wp-depth folders is equal: arrays of the npz files, bytes of the
    rest; the JSON summaries differ only in timings and the command line."""
    names = sorted(str(p.relative_to(a)) for p in a.rglob("*") if p.is_file())
    assert names == sorted(str(p.relative_to(b)) for p in b.rglob("*") if p.is_file())
    assert {"trajectory.tum", "depth.npz", "points.ply"} <= set(names)
    assert any(n.startswith("masks/") for n in names) and any(n.startswith("depth/") for n in names)
    for n in names:
        if n.endswith(".npz"):  # zip members carry their write time
            with np.load(a / n) as x, np.load(b / n) as y:
                assert sorted(x.files) == sorted(y.files), n
                for k in x.files:
                    np.testing.assert_array_equal(x[k], y[k], err_msg=f"{n}:{k}")
        elif n == "run.json":
            x, y = (json.loads((f / n).read_text()) for f in (a, b))
            assert x["counts"] == y["counts"] and x["config"] == y["config"] and x["input"] == y["input"]
        elif n == "depth_run.json":
            x, y = (json.loads((f / n).read_text()) for f in (a, b))
            for k in ("frames", "depth_size", "points", "prior_scale_to_poses", "config"):
                assert x[k] == y[k], (n, k)
        elif n == "report.html":  # its summary holds the timings and the command line
            x, y = ((f / n).read_text() for f in (a, b))
            for pattern in (r"<h2>[^<]*</h2>", r"data:image/png;base64,[A-Za-z0-9+/=]+"):
                assert re.findall(pattern, x) == re.findall(pattern, y), (n, pattern)
            assert re.findall(r"data:image/png;base64,", x), n
        else:
            assert (a / n).read_bytes() == (b / n).read_bytes(), n


def test_a_batch_runs_each_video_as_wp_depth_does_and_a_rerun_does_nothing(cluster, videos, tmp_path, capsys):
    from videodepth.cli import main as wp_depth

    src, K = videos
    out = tmp_path / "batch"
    assert _batch([str(src), "--out", str(out), "--intrinsics", *K, *FAST]) == 1  # one failed
    rec = _ledger(out)
    assert sorted(rec) == ["a", "b", "broken", "c"]
    for name in "abc":
        assert rec[name]["status"] == "done" and rec[name]["frames"] == 8 and rec[name]["seconds"] > 0
        assert rec[name]["node"] and (out / name / "depth_run.json").is_file()
    assert rec["broken"]["status"] == "failed" and not (out / "broken").exists()
    summary = capsys.readouterr().err
    assert "3 done" in summary and "1 failed" in summary and rec["broken"]["error"] in summary
    # The failure's message is the line wp-depth prints for that file alone.
    assert wp_depth([str(src / "broken.mp4"), "--intrinsics", *K, "--out", str(tmp_path / "x"), "--quiet"]) == 2
    assert capsys.readouterr().err.strip() == rec["broken"]["error"]
    # Each folder is what wp-depth writes for its video alone (the task had one CPU: --threads 1).
    for name, video in [("a", src / "a.mp4"), ("c", src / "c")]:
        single = tmp_path / f"single_{name}"
        assert wp_depth([str(video), "--intrinsics", *K, "--out", str(single), "--quiet", *FAST]) == 0
        _same_outputs(out / name, single)
    assert sorted(p.name for p in out.iterdir()) == ["a", "b", "c", "manifest.jsonl"]  # nothing partial

    # A rerun submits nothing: every output byte and time stamp stays, the failure is kept.
    before = _snapshot(out)
    capsys.readouterr()
    assert _batch([str(src), "--out", str(out), "--intrinsics", *K, *FAST]) == 1
    assert "(0 run now, 3 complete before)" in capsys.readouterr().err
    assert _snapshot(out) == before
    # --retry-failed runs the failed one alone again, with the same outcome.
    assert _batch([str(src), "--out", str(out), "--intrinsics", *K, *FAST, "--retry-failed"]) == 1
    again = _ledger(out)
    assert again["broken"]["status"] == "failed" and again["broken"]["error"] == rec["broken"]["error"]
    assert {k: again[k] for k in "abc"} == {k: rec[k] for k in "abc"}
    assert {k: v for k, v in _snapshot(out).items() if k != "manifest.jsonl"} == \
        {k: v for k, v in before.items() if k != "manifest.jsonl"}


def test_bad_options_and_inputs_are_refused_before_any_work(cluster, videos, tmp_path, capsys):
    src, K = videos
    out = tmp_path / "batch"
    assert _batch([str(src / "a.mp4"), "--out", str(out), "--intrinsics", *K, "--window", "x"]) == 2
    assert "wp-depth options: argument --window" in capsys.readouterr().err
    assert _batch([str(src / "a.mp4"), "--out", str(out)]) == 2
    assert "no intrinsics" in capsys.readouterr().err
    assert _batch([str(src / "a.mp4"), str(src / "nothing.mp4"), "--out", str(out), "--intrinsics", *K]) == 2
    assert "input not found" in capsys.readouterr().err
    assert not out.exists()


def test_a_killed_worker_is_retried_and_its_video_completes(cluster, videos, tmp_path):
    src, K = videos
    out = tmp_path / "batch"
    killed = []

    def kill_first_attempt():
        pattern = re.compile(r"^\.b\.partial-(\d+)-")
        deadline = time.monotonic() + 300
        while not killed and time.monotonic() < deadline:
            for entry in (os.listdir(out) if out.is_dir() else []):
                m = pattern.match(entry)
                if m:
                    os.kill(int(m.group(1)), signal.SIGKILL)
                    killed.append(int(m.group(1)))
                    break
            time.sleep(0.02)

    killer = threading.Thread(target=kill_first_attempt)
    killer.start()
    try:
        rc = _batch([str(src / "b.mp4"), "--out", str(out), "--intrinsics", *K, *FAST, "--retries", "2"])
    finally:
        killed.append(None)  # stops the thread if no attempt was seen
        killer.join()
    assert killed[0] is not None, "no attempt of the job was seen running"
    assert rc == 0 and _ledger(out)["b"]["status"] == "done"
    assert (out / "b" / "depth_run.json").is_file()
    assert sorted(os.listdir(out)) == ["b", "manifest.jsonl"]  # the killed attempt's folders are gone


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def started_cluster(tmp_path):
    """A one-CPU cluster started by `ray start --head` on a free port. It runs in its own
    process group, which teardown ends (`ray stop` would end every Ray cluster of this
    machine, the module's included)."""
    port = _free_port()
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    # Its own temporary folder, so that its address file does not outlive it where other
    # clusters of this machine look (/tmp/ray).
    temp = tempfile.mkdtemp(prefix="rt", dir="/tmp")
    head = subprocess.Popen(["ray", "start", "--head", f"--port={port}", "--num-cpus=1", "--block",
                             f"--temp-dir={temp}", "--include-dashboard=false", "--disable-usage-stats"],
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        yield f"127.0.0.1:{port}", env
    finally:
        for sig, wait in ((signal.SIGTERM, 30), (signal.SIGKILL, 10)):
            try:
                os.killpg(head.pid, sig)
                head.wait(wait)
                break
            except (ProcessLookupError, subprocess.TimeoutExpired):
                continue
        shutil.rmtree(temp, ignore_errors=True)


def test_address_joins_a_cluster_started_with_ray_start_and_runs_the_pose_stage(started_cluster, videos, tmp_path):
    address, env = started_cluster
    src, K = videos
    out = tmp_path / "batch"
    cmd = [sys.executable, "-m", "videodepth.batch.cli", str(src / "a.mp4"), "--out", str(out),
           "--intrinsics", *K, "--stage", "pose", "--max-frames", "6", "--address", address, "--no-progress"]
    host, port = address.split(":")
    deadline = time.monotonic() + 120
    while True:  # the head takes a while to listen on a busy machine
        try:
            socket.create_connection((host, int(port)), timeout=1).close()
            break
        except OSError:
            assert time.monotonic() < deadline, "ray start --head did not come up"
            time.sleep(1)
    run = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr
    rec = _ledger(out)["a"]
    assert rec["status"] == "done" and rec["frames"] == 6 and not (out / "a" / "depth_run.json").exists()
    info = json.loads((out / "a" / "run.json").read_text())  # wp-pose's folder, from wp-pose's command
    assert info["counts"]["frames"] == 6 and info["command_line"].startswith(f"wp-pose {src / 'a.mp4'} ")


def test_ctrl_c_cancels_the_running_videos_and_leaves_no_partial_folder(videos, tmp_path):
    src, K = videos
    out = tmp_path / "batch"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    # A command started from a terminal gets Ctrl-C as KeyboardInterrupt; one started in the
    # background of a script (`cmd &`, nohup), as this test's own process may have been,
    # inherits SIGINT ignored, and wp-batch rightly keeps it so. The child is given the
    # terminal's disposition whatever this process has.
    foreground = ("import runpy, signal; signal.signal(signal.SIGINT, signal.default_int_handler); "
                  "runpy.run_module('videodepth.batch.cli', run_name='__main__')")
    run = subprocess.Popen([sys.executable, "-c", foreground, str(src), "--out", str(out),
                            "--intrinsics", *K, *FAST, "--no-progress"], env=env, start_new_session=True,
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 300
        # A video's temporary folder (.NAME.partial-*), not the ledger's temporary file.
        while not (out.is_dir() and any(".partial-" in e for e in os.listdir(out))):
            assert run.poll() is None and time.monotonic() < deadline, "no video was seen running"
            time.sleep(0.05)
        os.killpg(run.pid, signal.SIGINT)  # what Ctrl-C in a terminal sends
        assert run.wait(120) == 130, run.stderr.read()
    finally:
        if run.poll() is None:
            os.killpg(run.pid, signal.SIGKILL)
    assert not [e for e in os.listdir(out) if e.startswith(".")]  # no temporary folder is left
    rec = _ledger(out)
    assert sorted(rec) == ["a", "b", "broken", "c"]
    assert {r["status"] for r in rec.values()} <= {"done", "failed", "pending"}
    for name, r in rec.items():  # a finished video's folder is whole; no other folder exists
        assert (out / name / "depth_run.json").is_file() == (r["status"] == "done")


def fake_pose_pipeline(frames, intrinsics, out_dir, *, timestamps=None, distortion=None, config=None,
                       overwrite=False):
    """A pose pipeline for wp-eval: a fixed curve over the sequence's timestamps, and the id
    of the process that ran it."""
    from eval.io import write_tum

    n, t = sum(1 for _ in frames), np.asarray(timestamps)
    c2w = np.tile(np.eye(4), (n, 1, 1))
    c2w[:, 0, 3], c2w[:, 1, 3] = t, np.sin(3 * t)
    Path(out_dir).mkdir(parents=True)
    np.savez(Path(out_dir) / "poses.npz", c2w=c2w, frame_indices=np.arange(n), timestamps=t,
             keyframe_indices=np.arange(0, n, 5), intrinsics=np.ones(4), intrinsics_input=np.ones(4))
    write_tum(Path(out_dir) / "trajectory.tum", t, c2w)
    (Path(out_dir) / "pid.txt").write_text(str(os.getpid()))
    return out_dir


def test_wp_eval_ray_runs_each_sequence_as_a_task_with_the_same_report(cluster, tmp_path):
    import csv

    from eval_fixtures import write_tum_sequence

    from eval.protocols import load_protocol
    from eval.runner import run_pose_benchmark

    names = ["rgbd_bonn_balloon", "rgbd_bonn_crowd"]
    for name in names:
        write_tum_sequence(tmp_path / "bonn" / name, 30)
    reports = {}
    for ray_run in (False, True):
        out = run_pose_benchmark(load_protocol("bonn"), tmp_path / "bonn", tmp_path / f"r{ray_run}",
                                 sequences=names, pipeline=fake_pose_pipeline, ray=ray_run)
        with open(out / "per_sequence.csv") as f:
            reports[ray_run] = [{k: v for k, v in r.items() if k not in ("seconds", "fps", "peak_memory_gib")}
                                for r in csv.DictReader(f)]
        pids = {int((out / "predictions" / n / "pid.txt").read_text()) for n in names}
        assert (os.getpid() in pids) != ray_run  # in this process, or in the cluster's workers
    assert reports[True] == reports[False] and len(reports[True]) == 2
    rec = _ledger(tmp_path / "rTrue" / "predictions")
    assert sorted(rec) == names and all(r["status"] == "done" and r["frames"] == 30 for r in rec.values())
