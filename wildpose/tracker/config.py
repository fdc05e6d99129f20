"""Tracker settings, one sub-config per component. Distances and thresholds are frame
distances (:func:`~wildpose.tracker.edges.frame_distance`) in 1/8-resolution pixels."""

from __future__ import annotations

from dataclasses import dataclass, field

from ..ba import BAConfig, IntrinsicsBAConfig
from .two_view import TwoViewConfig


@dataclass
class WarmupConfig:
    """The warm-up: the first keyframes, optimised together before the sliding window starts."""

    keyframes: int = 8
    """Keyframes collected before the first BA, at most."""
    min_keyframes: int = 4
    """The warm-up may start with this few keyframes, when ``min_tracks`` says so."""
    min_tracks: int = 60
    """The warm-up starts early, without the new keyframe, when fewer corners of its first
    keyframe than this reach that keyframe and ``fast_loss`` says they were lost fast: after
    a fast turn the keyframe could only start from constant velocity (0: off)."""
    fast_loss: float = 0.25
    """Fraction of the corners lost per input frame since the previous keyframe above which
    a loss counts as fast (a turn), not as the slow drift of far-apart keyframes."""
    iters: int = 6
    """Update + BA rounds over the warm-up graph, before and after its proximity edges."""
    neighbours: int = 3
    """The warm-up graph joins every two keyframes at most this many positions apart."""
    nms: int = 2
    """Suppression radius (keyframe positions) of the warm-up's proximity edges."""


@dataclass
class WindowConfig:
    """The frontend: a sliding window of the newest keyframes, optimised as each one arrives."""

    size: int = 16
    """Keyframes in the sliding window of the frontend BA."""
    keyframe_thresh: float = 4.0
    """Frame distance below which the second-newest keyframe is redundant and removed."""
    fixed_poses: int = 1
    """The oldest keyframes the window's edges touch that stay fixed in the frontend BA."""
    radius: int = 2
    """A new keyframe always gets edges to the keyframes up to this many positions older."""
    nms: int = 1
    """Suppression radius (keyframe positions) around an edge already chosen."""
    edge_thresh: float = 32.0
    """Frame distance up to which a new keyframe gets proximity edges to older ones."""
    max_edges: int = 24
    """Maximum number of new directed edges per new keyframe."""
    max_age: int = 25
    """Edges seen by this many updates and leaving the window are dropped."""
    iters_locate: int = 2
    """Motion-only rounds that place a new keyframe against the older ones."""
    iters: int = 2
    """Update + BA rounds after adding a keyframe, and again after the redundancy check."""
    init_disp_keyframes: int = 3
    """A new keyframe without a depth prior starts at the median disparity of this many
    newest keyframes."""
    ba: BAConfig = field(default_factory=lambda: BAConfig(iterations=1, lm=1e-4, ep=0.1))
    """The window BA's step (no robust kernel)."""


@dataclass
class LoopConfig:
    """Loop closure: edges between the window and keyframes visited long before."""

    enabled: bool = True
    """Look for loop edges at all."""
    every: int = 4
    """Loop detection every this many keyframes."""
    min_gap: int = 20
    """Minimum keyframe-count gap between the ends of a loop edge."""
    thresh: float = 50.0
    """Frame distance up to which a pair is a loop candidate."""
    nms: int = 10
    """Suppression radius (keyframe positions, at both ends) around a chosen pair."""
    max_pairs: int = 8
    """Candidate pairs tried per detection, nearest first."""
    min_confidence: float = 0.35
    """A loop edge is kept only if its mean flow confidence reaches this, both ways."""
    min_confidence_relocated: float = 0.05
    """The same for a pair whose keypoints placed its active end (the PnP inliers are the
    evidence, so weaker flow suffices)."""


@dataclass
class BackendConfig:
    """The global BAs over every keyframe: periodic ones during tracking, and the final one."""

    every: int = 20
    """Periodic global BA every this many new keyframes (0 = off)."""
    iters: int = 2
    """Update rounds of each periodic global BA."""
    radius: int = 1
    """Every keyframe gets edges to the keyframes up to this many positions away."""
    nms: int = 5
    """Suppression radius (keyframe positions) around an edge already chosen."""
    thresh: float = 50.0
    """Frame distance up to which two keyframes get a proximity edge."""
    edges_per_keyframe: int = 10
    """At most this many proximity edges per keyframe."""
    final_iters: tuple[int, int] = (7, 12)
    """Update rounds of the final global BA's two passes (edges rebuilt in between), prior
    off; the loop edges join these passes only."""
    final_update_rounds: int | None = 4
    """Rounds of each final pass that update the flows and masks; the pass's later rounds
    are BAs alone on the last round's targets, weights and masks (None: every round
    updates): the later rounds converge the BA on flows that stay put, at the cost of a
    BA each instead of the DIS refreshes and masks of a full round."""
    ba: BAConfig = field(default_factory=lambda: BAConfig(iterations=2, lm=1e-5, ep=1e-2))
    """The global BAs' step (no robust kernel); also the filler's."""


@dataclass
class FillerConfig:
    """The trajectory filler: a pose and a static-probability map for every non-keyframe."""

    iters: int = 4
    """Motion-only BA rounds that refine each non-keyframe from its interpolated pose; a
    frame keeps the refined pose only if it agrees at least as well with each neighbouring
    keyframe's image (0: interpolation only)."""
    batch: int = 32
    """Frames refined together."""
    min_overlap: float = 0.1
    """A keyframe's photometric check of a pose needs this fraction of its cells inside the frame."""


@dataclass
class BlurConfig:
    """The motion-blur report (it changes no pose)."""

    ratio: float = 0.5
    """A frame whose sharpness (variance of the Laplacian) is under this fraction of the
    median of the ``window`` frames around it counts as motion-blurred."""
    window: int = 61
    """Frames around each frame whose median sharpness it is compared with."""
    warn_fraction: float = 0.05
    """Warn when this fraction of the frames is blurred."""


@dataclass
class ForwardConfig:
    """A camera that travels along its optical axis, as a car's does, sees little parallax
    near its direction of travel; these settings detect it and adapt to it."""

    max_angle: float = 15.0
    """Keyframes that travel within this many degrees of their optical axis (median over the
    keyframes so far, :func:`~wildpose.tracker.travel.travel_angle`) move forward."""
    damping_scale: float | None = 0.1
    """Factor on ``backend.ba.damping_scale`` in the global BAs of a camera that moves
    forward, so that its disparities, and the scale, can move from where they started
    (None: never)."""
    frontend_max_angle: float | None = 5.0
    """Warm-up keyframes that travel within this many degrees of their optical axis, as the
    warm-up's corners place them (before any flow), switch the frontend to its settings for
    forward motion (``UpdateOperator.for_forward_motion``); stricter than ``max_angle``
    because a few keyframes' directions are noisy and a wrong switch costs speed (None: never)."""


@dataclass
class TrackerConfig:
    """Settings of :class:`~wildpose.tracker.tracker.Tracker`."""

    motion_thresh: float = 1.5
    """Mean flow (1/8-res px) from the last keyframe candidate that makes a frame a candidate."""
    beta: float = 0.3
    """Weight of the full motion's flow in the frame distance; the translation-only flow
    has the rest."""
    use_masks: bool = True
    """Multiply BA weights by the per-edge motion masks (off: the ablation baseline)."""
    two_view: TwoViewConfig | None = field(default_factory=TwoViewConfig)
    """Place each new keyframe by corners tracked from the newest one (None: constant
    velocity only)."""
    overlap_warn_min: int = 10
    """Warn that consecutive frames barely overlap when at least this many new keyframes,
    and more than half of them, could not be placed from corners."""
    warmup: WarmupConfig = field(default_factory=WarmupConfig)
    """The first keyframes, optimised together before the window starts."""
    window: WindowConfig = field(default_factory=WindowConfig)
    """The frontend's sliding window."""
    loop: LoopConfig = field(default_factory=LoopConfig)
    """Loop closure."""
    backend: BackendConfig = field(default_factory=BackendConfig)
    """The periodic and final global BAs."""
    filler: FillerConfig = field(default_factory=FillerConfig)
    """Poses and masks of the frames between keyframes."""
    blur: BlurConfig = field(default_factory=BlurConfig)
    """The motion-blur report."""
    forward: ForwardConfig = field(default_factory=ForwardConfig)
    """Detection of, and settings for, a camera that travels forward."""
    intrinsics: IntrinsicsBAConfig | None = None
    """Unknown intrinsics: the global BAs estimate them from this start (None: they are known)."""
