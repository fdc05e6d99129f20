"""The console-script entry points. Each imports its command's module (torch, OpenCV and
Open3D take seconds to import) inside the same interruption handling as the command, so a
Ctrl-C while it starts ends with exit 130 and one line, not an import traceback."""

from __future__ import annotations

import importlib
import sys

__all__ = ["wp_pose", "wp_depth", "wp_eval", "wp_synth", "wp_train", "wp_view"]


def _launch(prog: str, module: str) -> int:
    try:
        main = importlib.import_module(module).main
    except KeyboardInterrupt:
        print(f"\n{prog}: interrupted while starting", file=sys.stderr)
        return 130
    return main()


def wp_pose() -> int:
    return _launch("wp-pose", "wildpose.cli.pose")


def wp_depth() -> int:
    return _launch("wp-depth", "videodepth.cli")


def wp_eval() -> int:
    return _launch("wp-eval", "eval.cli")


def wp_synth() -> int:
    return _launch("wp-synth", "wildpose.cli.synth")


def wp_train() -> int:
    return _launch("wp-train", "wildpose.cli.train")


def wp_view() -> int:
    return _launch("wp-view", "wpview.cli")
