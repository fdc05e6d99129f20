"""Settings of ``wp-view`` (kept apart so that ``wp-view --help`` imports nothing heavy)."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["ViewerConfig"]


@dataclass
class ViewerConfig:
    """Settings of ``wp-view``.

    Attributes:
        max_points: points sent to the browser at most (a random subset beyond), so the
            page stays responsive.
        frame_points: points of one frame's back-projected depth at most.
        image_width: width of the frames kept for the frustums and panels (pixels).
        frustums: frustums drawn along the path at most (keyframes first).
        gt_max_gap: ground-truth poses are matched to frames within this many seconds.
        seed: of the random point subsets.
    """

    max_points: int = 400_000
    frame_points: int = 60_000
    image_width: int = 320
    frustums: int = 120
    gt_max_gap: float = 0.02
    seed: int = 0
