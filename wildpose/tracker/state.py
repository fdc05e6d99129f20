"""What the tracker's components count and time."""

from __future__ import annotations

import time
from dataclasses import dataclass, fields


@dataclass
class TrackStats:
    """Counts of what the tracker did; run.json's ``counts`` (:meth:`as_dict`). A field that
    is None never happened in this run and is left out of the dict."""

    keyframes_added: int = 0
    keyframes_removed: int = 0
    loop_edges: int = 0
    """Directed loop edges accepted (two per loop pair)."""
    loop_closures: int = 0
    """Loop detections that accepted at least one pair."""
    global_ba: int = 0
    warmup_ended_by_corners: int | None = None
    """Keyframes of a warm-up started early because its corners were lost fast."""
    warmup_placed_by_corners: int | None = None
    """Warm-up keyframes past the two-view geometry placed by corners."""
    warmup_from_corners: int | None = None
    """Warm-up keyframes placed by the corners' two-view geometry."""
    frontend_for_forward_motion: int | None = None
    """1 when the frontend switched to its settings for forward motion."""
    placed_by_corners: int | None = None
    placed_by_motion_model: int | None = None
    loop_relocated: int | None = None
    """Loop pairs whose active end the keypoints placed."""
    global_ba_forward: int | None = None
    """Global BAs run with the forward-motion damping."""
    filler_refined: int | None = None
    filler_interpolated: int | None = None
    blurred_frames: int | None = None

    def add(self, name: str, k: int = 1) -> None:
        """Add ``k`` to a count (a count that never happened starts at 0)."""
        setattr(self, name, (getattr(self, name) or 0) + k)

    def as_dict(self) -> dict[str, int]:
        return {f.name: getattr(self, f.name) for f in fields(self) if getattr(self, f.name) is not None}


class Timers:
    """Seconds spent per named part, summed over calls: ``with timers("ba"): ...``."""

    def __init__(self):
        self.totals: dict[str, float] = {}

    def __call__(self, name: str) -> _Span:
        return _Span(self.totals, name)


class _Span:
    def __init__(self, totals: dict[str, float], name: str):
        self.totals, self.name = totals, name

    def __enter__(self):
        self.t = time.perf_counter()

    def __exit__(self, *exc):
        self.totals[self.name] = self.totals.get(self.name, 0.0) + time.perf_counter() - self.t
