"""A small generated example run (wp-synth scene -> wp-depth), the output wp-depth --example
writes, made small so that tests of what reads it (viewer, report, exports) run in seconds."""

from pathlib import Path

from videodepth.cli import main as wp_depth
from wildpose.synth import SceneConfig, generate, write_tum

# An input size that the pose stage resizes and crops (working 360 x 536 of 100 x 150), so
# that maps brought back to the input go through the working crop.
SIZE = (100, 150)
FRAMES = 12


def example_scene(folder: Path):
    """A dynamic generated scene in the TUM layout; returns (sequence, folder)."""
    seq = generate(SceneConfig(height=SIZE[0], width=SIZE[1], frames=FRAMES, motion="lateral", dynamic=1, seed=5))
    return seq, write_tum(seq, folder, video=False)


def example_run(folder: Path, *extra: str) -> tuple:
    """wp-depth on the example scene into ``folder / "result"``; returns (sequence, scene, result)."""
    seq, scene = example_scene(folder / "scene")
    out = folder / "result"
    args = [str(scene), "--intrinsics", *map(str, seq.intrinsics), "--out", str(out), "--quiet",
            "--cvd-iters", "10", "10", *extra]
    assert wp_depth(args) == 0
    return seq, scene, out
