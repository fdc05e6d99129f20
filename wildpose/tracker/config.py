"""Tracker settings. Distances and thresholds are in 1/8-resolution pixels.

Until the fifth session, :func:`~wildpose.tracker.edges.frame_distance` measured in units
of two 1/8-res pixels (its subsampled grid's); the frame-distance thresholds below were
doubled when that was fixed, so the tracker behaves as it was measured. In true units
they are twice DROID-SLAM's TUM values (anchors.md), whose own spacing was never run here.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from ..ba import BAConfig
from .two_view import TwoViewConfig


@dataclass
class TrackerConfig:
    """Defaults follow the WildPose release (anchors.md) where the weight-free frontend
    behaves the same; iteration counts are lower because its flow targets do not need the
    learned operator's recurrent refinement."""

    motion_thresh: float = 1.5
    """Mean flow from the last keyframe candidate that makes a frame a candidate. DROID-SLAM's
    TUM value: the release's 3.0 (and the demo's 2.4) rely on the metric depth prior to
    carry the scale across wide keyframe gaps; without it, hololens-000 went 0.82 -> 0.22 m
    and KITTI 8.7 -> 1.3 m with 1.5 / 2.0 (BENCHMARKS.md)."""
    warmup: int = 8
    """Keyframes collected before the first BA, at most."""
    warmup_min: int = 4
    """The warm-up may start with this few keyframes, when ``warmup_min_tracks`` says so."""
    warmup_min_tracks: int = 60
    """The warm-up starts early, without the new keyframe, when fewer corners of its first
    keyframe than this reach that keyframe (what its two-view geometry needs: twice
    TwoViewConfig.min_inliers) and ``warmup_fast_loss`` says they were lost fast. On
    hololens-000 from frame 180 the fifth keyframe keeps 33 of 337, while KITTI's forward
    motion keeps 89 of 600 into the seventh (0: off)."""
    warmup_fast_loss: float = 0.25
    """Fraction of the corners lost per input frame since the previous keyframe above which
    a loss counts as fast: a fast turn (hololens-000: 70 % from frame 183 to 184, 43 % from
    95 to 96), not a slow camera whose keyframes are far apart (the built-in example: 9 % a
    frame over 9 frames, where constant velocity places the keyframe well)."""
    keyframe_thresh: float = 4.0
    """Frame distance below which the second-newest keyframe is redundant and removed
    (DROID-SLAM's TUM value 2.0 as the old half-unit distance measured it)."""
    window: int = 16
    """Keyframes in the sliding window of the frontend BA."""
    fixed_poses: int = 1
    """The oldest keyframes the window's edges touch that stay fixed in the frontend BA
    (DROID-SLAM fixes one; two would also fix the monocular scale, measured no better)."""
    radius: int = 2
    nms: int = 1
    frontend_thresh: float = 32.0
    """Frame distance up to which a new keyframe gets proximity edges (the release's 16 in
    the old half units; 24 measured worse on hololens-000, and on KITTI within the spread
    of start frames: median 0.76 against 1.02 m over four sub-ranges, BENCHMARKS.md)."""
    max_factors: int = 24
    """Maximum number of new directed edges per new keyframe."""
    max_age: int = 25
    """Edges seen by this many updates and leaving the window are dropped."""
    iters_locate: int = 2
    """Motion-only rounds that place a new keyframe against the older ones."""
    iters_new: int = 2
    """Update + BA rounds after adding a keyframe, and again after the redundancy check."""
    warmup_iters: int = 6
    backend_every: int = 20
    """Periodic global BA every this many new keyframes (0 = off)."""
    backend_iters: int = 2
    backend_radius: int = 1
    backend_nms: int = 5
    backend_thresh: float = 50.0
    loop_closure: bool = True
    loop_every: int = 4
    """Loop detection every this many keyframes."""
    loop_min_gap: int = 20
    """Minimum keyframe-count gap between the ends of a loop edge."""
    loop_thresh: float = 50.0
    loop_nms: int = 10
    loop_min_confidence: float = 0.35
    """A loop edge is kept only if its mean flow confidence reaches this, both ways."""
    loop_min_confidence_relocated: float = 0.05
    """The same for a pair whose keypoints placed its active end (the PnP inliers are the
    evidence): on hololens-000 the true revisits, 8-38 degrees and 0.2-0.8 m apart, score
    0.03-0.3 (ordinary edges 4 frames apart: 0.13); all nine relocated pairs of a run were
    true revisits."""
    final_iters: tuple[int, int] = (7, 12)
    """Final global BA: update rounds of its two passes (edges rebuilt in between), prior
    off. It is where the loop edges act: (12, 20) gave hololens-000 0.297 -> 0.237 m (same
    frontend, 40 s more) but broke the dynamic-scene bench (ATE ratio 0.31 -> 0.36, mask
    IoU 0.610 -> 0.598; BENCHMARKS.md)."""
    filler_iters: int = 4
    """Motion-only BA rounds that refine each non-keyframe from its interpolated pose; a
    frame keeps the refined pose only if it agrees at least as well with each neighbouring
    keyframe's image (0: interpolation only). On KITTI the refinement everywhere gave
    0.73 m, interpolation 0.58, the choice 0.35; the generator's 8-keyframes-in-90
    sequences need the refinement (interpolation only: mask IoU 0.61 -> 0.37)."""
    beta: float = 0.3
    two_view: TwoViewConfig | None = field(default_factory=TwoViewConfig)
    """Place each new keyframe by corners tracked from the newest one (None: constant
    velocity only)."""
    blur_ratio: float = 0.5
    """A frame whose sharpness (variance of the Laplacian) is under this fraction of the
    median of the ``blur_window`` frames around it counts as motion-blurred
    (:mod:`~wildpose.tracker.blur`); the output names those stretches and warns when they
    reach ``blur_warn_fraction`` of the video. It changes no pose."""
    blur_window: int = 61
    blur_warn_fraction: float = 0.05
    use_masks: bool = True
    """Multiply BA weights by the per-edge motion masks (off: the ablation baseline)."""
    frontend_ba: BAConfig = field(default_factory=lambda: BAConfig(iterations=1, lm=1e-4, ep=0.1))
    """The window BA's step. No robust kernel, here or in ``backend_ba``: Huber or Cauchy at
    1 px improved the generated scenes (Cauchy: masked ATE 1.5-4.5x lower) but not
    hololens-000, and made KITTI worse (median over four ranges 1.02 -> 1.10-1.72 m;
    BENCHMARKS.md, thirteenth session)."""
    backend_ba: BAConfig = field(default_factory=lambda: BAConfig(iterations=2, lm=1e-5, ep=1e-2))
    forward_max_angle: float = 15.0
    """A camera whose keyframes travel within this many degrees of their optical axis (the
    median over the keyframes so far, :func:`~wildpose.tracker.travel.travel_angle`) moves
    forward, as a car's does. Measured on the ground truth, three frames apart: KITTI 06
    1.2 degrees; hololens-000's walk 35-83 in each quarter (its head turns); the
    generator's handheld paths 71."""
    forward_damping_scale: float | None = 0.1
    """Factor on ``backend_ba.damping_scale`` in the global BAs of a camera that moves
    forward (None: never). Such a camera sees little parallax near its direction of
    travel, and the damping holds those disparities, and the scale, where they started:
    KITTI 06 frames 0:51 over nine draws, median ATE 0.60 -> 0.47 m (0.5 m or less in 2 ->
    7 of them; BENCHMARKS.md, twentieth session). On handheld video the same factor is
    worse (hololens-000 and the generated dynamic scenes' masks), and there the rule does
    not fire."""
    forward_frontend_max_angle: float | None = 5.0
    """Warm-up keyframes that travel within this many degrees of their optical axis, as
    the warm-up's corners place them (before any flow), switch the frontend to its settings
    for forward motion (``UpdateOperator.for_forward_motion``: the classical frontend's DIS
    at full resolution). Stricter than ``forward_max_angle`` because eight keyframes'
    directions are noisier than a whole video's, and a wrong switch costs half the speed:
    measured at the warm-up, KITTI 06's ten start and end ranges 0.6-1.7 degrees,
    hololens-000 from eight starts 14-153 (None: never)."""
