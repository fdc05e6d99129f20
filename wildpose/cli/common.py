"""What every command shares: exit codes, interruption, logging beside progress bars, and
argument types.

Exit codes: 0 done; 2 bad input or a failed write (one line ``prog: error: ...``); 130
interrupted (Ctrl-C); 143 terminated (SIGTERM). An interrupted or terminated run leaves its
output folder as it was: the folder is built aside and renamed into place only when complete
(:class:`wildpose.io.OutputFolder`).
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
from collections.abc import Callable

from ..errors import WildPoseError

__all__ = ["run_command", "positive_int", "at_least_two", "non_negative_int", "positive_float", "non_negative_float",
           "HelpFormatter"]


class Terminated(BaseException):
    """SIGTERM, raised in the main thread so that the same clean-up as Ctrl-C runs."""


def _raise_terminated(signum, frame):
    raise Terminated()


def run_command(prog: str, body: Callable[[], int],
                errors: tuple[type[BaseException], ...] = (WildPoseError, OSError)) -> int:
    """Run a command's ``body`` and turn its outcome into an exit code (module docstring).

    Warnings are logged as ``prog: message`` on stderr, written between progress-bar updates
    rather than onto a bar's line.
    """
    from tqdm.contrib.logging import logging_redirect_tqdm

    logging.basicConfig(level=logging.WARNING, format=f"{prog}: %(message)s")
    # FFmpeg's own decoder chatter ("moov atom not found"): the readers say what is wrong
    # with a video in their own errors and warnings. Set the variable to see it anyway.
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        with logging_redirect_tqdm():
            return body()
    except errors as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"\n{prog}: interrupted; the output folder was left as it was", file=sys.stderr)
        return 130
    except Terminated:
        print(f"{prog}: terminated; the output folder was left as it was", file=sys.stderr)
        return 143
    finally:
        signal.signal(signal.SIGTERM, previous)


def _number(kind: type, test: Callable, what: str):
    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if not test(value):
            raise argparse.ArgumentTypeError(f"{text} is not {what}")
        return value

    parse.__name__ = what  # argparse names the type in its messages
    return parse


positive_int = _number(int, lambda v: v > 0, "a positive integer")
at_least_two = _number(int, lambda v: v >= 2, "an integer of at least 2")
non_negative_int = _number(int, lambda v: v >= 0, "a non-negative integer")
positive_float = _number(float, lambda v: v > 0, "a positive number")
non_negative_float = _number(float, lambda v: v >= 0, "a non-negative number")


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """The description as written, and an option's default after its help where the help
    does not already say it (flags and unset options have none to show)."""

    def _get_help_string(self, action):
        text = action.help or ""
        shown = action.default is not None and action.default is not False \
            and not isinstance(action.default, (tuple, list))  # those say it in their help
        if shown and action.default != argparse.SUPPRESS and "default" not in text \
                and action.option_strings:
            text += " (default: %(default)s)"
        return text
