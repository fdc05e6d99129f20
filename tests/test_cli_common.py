"""What every command shares: exit codes on interruption, and the output folder's clean-up."""

import os
import signal

import pytest

from wildpose.cli.common import positive_int, run_command
from wildpose.errors import InputError
from wildpose.io import FolderUpdate, OutputFolder


@pytest.mark.parametrize("signum,code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_a_signal_while_writing_leaves_the_old_output(tmp_path, capsys, signum, code):
    if signal.getsignal(signum) is signal.SIG_IGN:
        # A job started in the background of a non-interactive shell (or under nohup)
        # ignores SIGINT, and the commands rightly keep it so.
        pytest.skip(f"{signal.Signals(signum).name} is ignored in this process")
    found = signal.getsignal(signal.SIGTERM)  # an earlier test's library (Ray) may have set one
    out = tmp_path / "out"
    out.mkdir()
    (out / "run.json").write_text("old")

    def body():
        with OutputFolder(out, overwrite=True, marker="run.json") as tmp:
            (tmp / "run.json").write_text("new")
            os.kill(os.getpid(), signum)
        return 0

    assert run_command("wp-test", body) == code
    assert (out / "run.json").read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # no temporary left
    assert signal.getsignal(signal.SIGTERM) is found  # the handler it found is back
    assert "left as it was" in capsys.readouterr().err


def test_errors_exit_with_2_and_one_line(capsys):
    def body():
        raise InputError("video x.mp4 is empty")

    assert run_command("wp-test", body) == 2
    assert capsys.readouterr().err == "wp-test: error: video x.mp4 is empty\n"


def test_temporaries_of_killed_runs_are_removed_on_the_next_run(tmp_path):
    dead = 2 ** 22 + 12345  # above Linux's default pid_max: no such process
    abandoned = tmp_path / f".out.partial-{dead}-abc123"
    # The pose stage's own temporary, built inside a killed wp-depth's temporary folder.
    nested = tmp_path / f"..out.partial-{dead}-abc123.partial-{dead}-ghi789"
    running = tmp_path / f".out.partial-{os.getpid()}-def456"  # a live run's: kept
    for d in (abandoned, nested, running):
        d.mkdir()
    with OutputFolder(tmp_path / "out") as tmp:
        (tmp / "run.json").write_text("{}")
    assert not abandoned.exists() and not nested.exists() and running.exists()
    assert (tmp_path / "out" / "run.json").exists()


def test_update_temporaries_of_killed_runs_are_removed_on_the_next_update(tmp_path):
    dead = 2 ** 22 + 12345  # above Linux's default pid_max: no such process
    abandoned = tmp_path / f".depth-partial-{dead}-abc123"
    running = tmp_path / f".depth-partial-{os.getpid()}-def456"  # a live run's: kept
    for d in (abandoned, running):
        d.mkdir()
    (abandoned / "depth.npz").write_bytes(b"half")
    with FolderUpdate(tmp_path, ("depth.npz",), prefix=".depth-partial-") as tmp:
        assert tmp.name.startswith(f".depth-partial-{os.getpid()}-")
        (tmp / "depth.npz").write_bytes(b"whole")
    assert not abandoned.exists() and running.exists()
    assert (tmp_path / "depth.npz").read_bytes() == b"whole"
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["depth.npz", running.name])


def test_argument_types_refuse_non_positive_numbers():
    import argparse

    assert positive_int("3") == 3
    for bad in ("0", "-1", "x"):
        with pytest.raises(argparse.ArgumentTypeError):
            positive_int(bad)


def test_ctrl_c_while_a_command_starts_is_one_line(monkeypatch, capsys, tmp_path):
    import builtins

    from wildpose.cli import pose

    real_import = builtins.__import__

    def interrupted(name, *args, **kwargs):  # Ctrl-C while the pipeline's modules load
        if name == "wildpose.pipeline":
            raise KeyboardInterrupt
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", interrupted)
    assert pose.main(["v.mp4", "--intrinsics", "1", "1", "1", "1", "--out", str(tmp_path / "o")]) == 130
    assert capsys.readouterr().err == "\nwp-pose: interrupted; the output folder was left as it was\n"


def test_every_console_script_reaches_its_command(monkeypatch, capsys):
    import importlib
    import sys
    from pathlib import Path

    import tomllib

    scripts = tomllib.loads((Path(__file__).parents[1] / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts
    for prog, target in scripts.items():
        module, function = target.split(":")
        monkeypatch.setattr(sys, "argv", [prog, "--version"])
        with pytest.raises(SystemExit) as done:
            getattr(importlib.import_module(module), function)()
        assert done.value.code == 0
        assert capsys.readouterr().out.startswith(prog)


@pytest.mark.parametrize("module", ["wildpose.cli.pose", "videodepth.cli", "wildpose.cli.synth", "eval.cli",
                                    "wildpose.cli.train", "videodepth.batch.cli", "videodepth.viewer.cli"])
def test_help_loads_no_heavy_module(module):
    """--help and argument errors come before torch, OpenCV, SciPy, Matplotlib or Open3D load."""
    import subprocess
    import sys

    code = ("import runpy, sys\n"
            f"sys.argv = ['prog', '--help']\n"
            "try:\n"
            f"    runpy.run_module({module!r}, run_name='__main__')\n"
            "except SystemExit:\n"
            "    pass\n"
            "heavy = ('torch', 'cv2', 'scipy', 'matplotlib', 'open3d')\n"
            "print(sorted(m for m in heavy if m in sys.modules), file=sys.stderr)\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stderr.strip().splitlines()[-1] == "[]"
