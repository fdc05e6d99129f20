"""Settings and result of the consistent-video-depth optimiser (:mod:`videodepth.cvd`) and of
its flow pairs (:mod:`videodepth.flow`). Only the standard library is imported here, so the
command line can show the defaults without loading torch."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from wildpose.errors import InputError
from wildpose.runtime import check_device

if TYPE_CHECKING:
    import numpy as np

__all__ = ["FlowConfig", "CVDConfig", "CVDResult"]


@dataclass
class FlowConfig:
    """Which pairs get a flow, and when a flow vector is trusted.

    Attributes:
        steps: frame offsets s of the pairs (i, i + s); MegaSaM uses (1, 2, 4, 8, 15).
        fb_thresh: a forward vector is valid where ``|f(p) + b(p + f(p))| <`` this (pixels of
            the flow's resolution; 1.0 as in MegaSaM).
        min_zncc: a vector is valid only where the zero-normalised cross-correlation of the
            ``zncc_patch`` x ``zncc_patch`` grey patches around p in frame i and around
            ``p + f(p)`` in frame j (:func:`patch_zncc`) is at least this; -1 disables it.
            The forward-backward check alone is circular for guided flows: where DIS finds
            no residual, both directions return the guide, and a guide from a wrong geometry
            passes it; the patch correlation looks at the images only.
        zncc_patch: odd patch size in pixels.
    """

    steps: tuple[int, ...] = (1, 2, 4, 8, 15)
    fb_thresh: float = 1.0
    min_zncc: float = 0.6
    zncc_patch: int = 7

    def __post_init__(self) -> None:
        self.steps = tuple(int(s) for s in self.steps)
        if not self.steps or min(self.steps) < 1 or len(set(self.steps)) != len(self.steps):
            raise InputError(f"flow steps must be distinct positive integers, got {self.steps}")
        if self.fb_thresh <= 0:
            raise InputError(f"fb_thresh must be > 0, got {self.fb_thresh}")
        if not -1 <= self.min_zncc <= 1 or self.zncc_patch < 3 or self.zncc_patch % 2 == 0:
            raise InputError(f"need -1 <= min_zncc <= 1 and an odd zncc_patch >= 3, got "
                             f"{self.min_zncc}, {self.zncc_patch}")


@dataclass
class CVDConfig:
    """Settings of the consistent-depth optimisation.

    Attributes:
        flow: flow pairs and validity thresholds (:class:`FlowConfig`).
        stage1_iters, stage1_lr: Adam over per-frame log-scale and shift (MegaSaM: 100, 1e-2).
        stage1_stride: pixel subgrid step of the pair terms in stage 1 (2 parameters per frame
            need few pixels).
        stage2_iters, stage2_lr: Adam over per-pixel log disparity and u (MegaSaM: 400
            iterations at 5e-3 on disparity; fewer here, for speed, with a higher rate on
            log disparity and a cosine decay).
        lr_final: final learning rate as a fraction of the initial one (cosine decay).
        target_refresh: the pair targets (frame j's disparity at the flow target) and the
            gradient-matching weights are re-computed every this many iterations.
        w_ratio, w_flow, w_si, w_grad, w_normal: loss weights (MegaSaM: 1, 0.2, 1, 2, 5).
            w_normal is 0 here by default: the normal term holds the initialisation's
            surface orientation, and at the optimisation's resolution orientation is very
            sensitive to relief (at fx = 250 px a log-depth slope of 2 % per pixel is a
            tilt of about 80 degrees), so it pins whatever shape error the start has: the
            interpolation and noise of BA disparity upsampled from 1/8 resolution, and a
            depth prior's smooth warps.
        si_scale: kappa of the scale-invariant prior ``var(g) + kappa * mean(g)^2`` per frame
            (``g`` = log disparity minus its reference). MegaSaM's kappa = 0 leaves a frame's
            scale free, so a frame that no flow constrains drifts at Adam's step size on
            round-off gradients; a small kappa keeps such frames at the reference's scale
            while frames with pair evidence still move (Eigen et al.'s lambda = 1 - kappa).
        grad_beta: sharpness of the gradient-matching weight ``1 - exp(-grad_beta * d)``, d
            the change of local log-disparity relief since the initialisation (MegaSaM: 5).
        u_log_weight: c in ``r * u + c * log(1 / u)`` (0.25).
        u_init_max: initial u = clip(min(static_prob, u_init_max), 1e-3, 1) (MegaSaM clips
            the motion probability to <= 0.5).
        guided_flow: start each flow from the one that the poses and the initial disparity
            induce (large camera motions; see :class:`~videodepth.flow.DISFlow`).
        min_rel_depth: a pair point counts only where its depth in camera j exceeds this
            fraction of its depth in camera i (DROID-SLAM's 0.2), i.e. it is in front.
        gate_px, gate_rel: a flow vector is dropped when the starting geometry (initial
            disparity and poses) reprojects its source pixel farther than
            ``gate_px + gate_rel * |flow|`` pixels from its target (DIS passes the
            forward-backward check on some wrong flows of large motions).
        edge_sigma: edge-aware normal weight ``exp(-|grad I| / edge_sigma)`` (I in [0, 1]).
        window, overlap: frames per optimisation window and frames shared by consecutive
            windows (memory grows with ``window``, not with the video length).
        device: ``"cpu"``, ``"cuda"``, ...; None = CPU. Flows (OpenCV) always run on the CPU.
    """

    flow: FlowConfig = field(default_factory=FlowConfig)
    stage1_iters: int = 100
    stage1_lr: float = 1e-2
    stage1_stride: int = 4
    stage2_iters: int = 120
    stage2_lr: float = 1e-2
    lr_final: float = 0.1
    target_refresh: int = 3
    w_ratio: float = 1.0
    w_flow: float = 0.2
    w_si: float = 1.0
    si_scale: float = 0.15
    w_grad: float = 2.0
    w_normal: float = 0.0
    grad_beta: float = 5.0
    u_log_weight: float = 0.25
    u_init_max: float = 0.5
    guided_flow: bool = True
    min_rel_depth: float = 0.2
    gate_px: float = 3.0
    gate_rel: float = 0.1
    edge_sigma: float = 0.1
    window: int = 48
    overlap: int = 16
    device: str | None = None

    def __post_init__(self) -> None:
        if self.stage1_iters < 0 or self.stage2_iters < 0:
            raise InputError("CVD iteration counts must be >= 0, got "
                             f"{self.stage1_iters}, {self.stage2_iters}")
        if self.stage1_stride < 1 or self.target_refresh < 1:
            raise InputError("stage1_stride and target_refresh must be >= 1")
        if self.window < 2 or not 0 <= self.overlap < self.window:
            raise InputError(f"CVD window must be >= 2 and 0 <= overlap < window, got "
                             f"window={self.window}, overlap={self.overlap}")
        if not 0 <= self.si_scale <= 1:
            raise InputError(f"si_scale must be in [0, 1], got {self.si_scale}")
        if not 0 < self.u_init_max <= 1:
            raise InputError(f"u_init_max must be in (0, 1], got {self.u_init_max}")
        if self.device is not None:
            check_device(self.device)


@dataclass
class CVDResult:
    """Output of :func:`optimize_depth` (numpy, at the optimisation resolution h x w).

    Attributes:
        depth: ``[N, h, w]`` float32 depth in the poses' unit (1 / disparity).
        uncertainty: ``[N, h, w]`` float32 in [0, 1): ``1 - u``; 0 = fully trusted, near 1
            = inconsistent across views or moving.
        intrinsics: ``[4]`` (fx, fy, cx, cy) of the h x w maps.
        stats: timings (s), iteration counts, final loss values.
        init_depth: ``[N, h, w]`` float32, the initial disparity as the optimiser took it
            (resampled to h x w, unknown values filled), as depth.
    """

    depth: np.ndarray
    uncertainty: np.ndarray
    intrinsics: np.ndarray
    stats: dict
    init_depth: np.ndarray
