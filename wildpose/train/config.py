"""Settings of a training run and of the paper's curriculum stages.

Only the standard library is imported here, so that ``wp-train --help`` needs nothing heavy.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from ..errors import InputError

__all__ = ["Stage", "OPERATOR", "STAGES", "ClipConfig", "GraphConfig", "TrainConfig"]


@dataclass
class ClipConfig:
    """How clips are drawn and shaped."""

    frames: int = 7
    """Frames per clip (the paper's and DROID-SLAM's 7)."""
    flow_range: tuple[float, float] = (8.0, 96.0)
    """Mean flow between neighbouring clip frames, in pixels at 512 px image width (the
    paper's range at 384x512), scaled to the training width."""
    max_gap: int = 8
    """Largest step between neighbouring clip frames, in source frames."""
    size: tuple[int, int] = (384, 512)
    """Training image (height, width); multiples of 16 (the backbone's patch)."""
    max_zoom: float = 0.25
    """Centre zoom 2 ** U(0, max_zoom) on top of the scale that fills ``size``."""
    augment: bool = True
    """Colour jitter (brightness, contrast, saturation, hue; one draw per clip),
    greyscale with probability 0.1, Gaussian blur with probability 0.1 (all off: zoom too)."""


@dataclass
class GraphConfig:
    """The clip's frame graph: every pair within ``radius`` frames, then further pairs whose
    ground-truth frame distance (1/8-res pixels) is under ``thresh``, closest first, up to
    ``max_edges`` directed edges."""

    radius: int = 2
    thresh: float = 16.0
    max_edges: int = 24


@dataclass(frozen=True)
class Stage:
    """What one curriculum stage trains and how."""

    trains: tuple[str, ...]
    """Top-level modules of :class:`WildPoseNet` that get gradients."""
    mask_mode: str
    """See :data:`wildpose.train.unroll.MASK_MODES`."""
    lr: float
    batch: int
    dynamic: tuple[int, int]
    """Moving objects per synthetic sequence (min, max)."""
    flow_losses: bool
    """Flow and residual losses on (stages 1-2) or off (stage 3)."""


OPERATOR = ("fnet", "cnet", "update")
STAGES = {
    "static": Stage(OPERATOR, "none", 1.5e-3, 3, (0, 0), True),
    "dynamic": Stage(OPERATOR, "annotated", 1e-4, 3, (0, 4), True),
    "mask": Stage(("motion_mask_detector",), "predicted", 5e-3, 8, (1, 4), False),
}


@dataclass
class TrainConfig:
    """A training run. ``lr`` and ``batch`` of None take the stage's paper values."""

    stage: str = "static"
    steps: int = 1000
    lr: float | None = None
    batch: int | None = None
    """Clips per optimiser step (their gradients are accumulated)."""
    iters: int = 15
    gamma: float = 0.9
    w_pose: float = 10.0
    """Loss weights: DROID-SLAM's (pose 10, residual 0.01, flow 0.05); the paper gives none.
    DROID's pose term sums |tau| + |phi|; the paper's averages them (:func:`pose_loss`),
    half of DROID's at the same weight."""
    w_residual: float = 0.01
    w_flow: float = 0.05
    w_mask: float = 1.0
    """Weight of the mask BCE in the last stage (our choice: the paper gives none)."""
    clip_grad: float = 2.5
    seed: int = 0
    workers: int = 0
    """Processes that make clips ahead of the optimiser (0: made in this process)."""
    checkpoint: bool = True
    """Recompute the update network's activations in the backward pass (the same
    gradients; see :class:`~wildpose.frontend.learned.LearnedFrontendConfig`)."""
    save_every: int = 500
    val_clips: int = 0
    """Held-out clips (drawn from the same source, never trained on, not augmented) scored
    before training, every ``val_every`` steps and at the end (0: none)."""
    val_every: int = 500
    clip: ClipConfig = field(default_factory=ClipConfig)
    graph: GraphConfig = field(default_factory=GraphConfig)

    def stage_def(self) -> Stage:
        if self.stage not in STAGES:
            raise InputError(f"unknown training stage {self.stage!r}; choose {list(STAGES)}")
        return STAGES[self.stage]


