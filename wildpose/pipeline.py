"""The pose stage end to end: frames in, a pose-stage output folder (docs/formats.md) out."""

from __future__ import annotations

import logging
import platform
import shlex
import time
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
import torch

from . import __version__
from .ba import IntrinsicsBAConfig
from .contracts import DepthPrior, MotionMasker, UpdateOperator
from .errors import InputError
from .frontend.classical import DISConfig, DISFlowOperator, MaskConfig, ResidualMotionMasker
from .io import (
    Calibration,
    FileDepthPrior,
    FrameSource,
    OutputFolder,
    PoseResult,
    Preprocessor,
    frames_from_arrays,
    open_source,
    write_pose_outputs,
)
from .io.config import config_from_mapping
from .io.intrinsics import AutoIntrinsics, auto_intrinsics, centred_calibration, input_intrinsics
from .runtime import check_device, logs_above_bars, progress_bar
from .tracker.calibration import CornerViews, StartConfig, estimate_start, focal_for_fov, fov_for_focal
from .tracker.config import TrackerConfig
from .tracker.tracker import Tracker, TrackResult

log = logging.getLogger(__name__)

__all__ = ["PoseConfig", "run_pose", "estimate_poses"]


@dataclass
class PoseConfig:
    """Settings of the pose stage."""

    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    frontend: str = "classical"
    """"classical" (weight-free: DIS flow + geometric motion masks) or "learned"."""
    weights: str | None = None
    """wildpose_v0.pth, for the learned frontend."""
    backbone: str | None = None
    """MASt3R_ViTLarge_BaseDecoder_512_catmlpdpt_metric.pth, for the learned frontend (not
    needed when ``weights`` holds the release's ``feature_extractor.*`` backbone)."""
    precision: str = "release"
    """Number formats of the learned frontend on CUDA
    (:attr:`wildpose.frontend.learned.LearnedFrontendConfig.precision`)."""
    device: str = "cpu"
    target_area: int = 384 * 512
    """Working resolution: H * W about this, aspect kept."""
    threads: int | None = 1
    """torch intra-op threads on CPU (None: torch's default). The tracker's tensors are small,
    so one thread loses little, and it avoids the spin-wait stalls of several OpenMP threads
    on a machine whose cores are busy with other work."""
    dis: DISConfig = field(default_factory=DISConfig)
    mask: MaskConfig = field(default_factory=MaskConfig)
    calibration: StartConfig = field(default_factory=StartConfig)
    """Unknown intrinsics: how the focal length's start is found from the first frames (the
    global BAs then refine it, see ``tracker.intrinsics``)."""

    def __post_init__(self) -> None:
        check_device(self.device)


def _frontend(cfg: PoseConfig) -> tuple[UpdateOperator, MotionMasker]:
    if cfg.frontend == "classical":
        return DISFlowOperator(cfg.dis), ResidualMotionMasker(cfg.mask)
    if cfg.frontend == "learned":
        if not cfg.weights:
            raise InputError("the learned frontend needs --weights (wildpose_v0.pth)")
        from .frontend.learned import LearnedFrontendConfig, build_learned_frontend

        return build_learned_frontend(cfg.weights, cfg.backbone, device=cfg.device,
                                      config=LearnedFrontendConfig(precision=cfg.precision))
    raise InputError(f"unknown frontend {cfg.frontend!r}; choose classical or learned")


def working_preprocessor(cfg: PoseConfig, calib: Calibration, source: FrameSource) -> Preprocessor:
    """The frames' undistort-resize-crop to the working resolution (a multiple of 16 for the
    learned encoder's patches, of 8 otherwise)."""
    multiple = 16 if cfg.frontend == "learned" else 8
    return Preprocessor(calib, source.input_size, target_area=cfg.target_area, multiple=multiple)


def _as_depth_prior(depth_prior, depth_scale, pre: Preprocessor, source: FrameSource):
    """A DepthPrior from a folder path (its files checked now, before any tracking)."""
    if isinstance(depth_prior, (str, Path)):
        return FileDepthPrior(depth_prior, pre, source=source, scale=depth_scale)
    return depth_prior


def _as_source(frames, timestamps) -> FrameSource:
    if isinstance(frames, FrameSource):
        return frames
    if isinstance(frames, (str, Path)):
        return open_source(frames)
    if isinstance(frames, np.ndarray) or isinstance(frames, (list, tuple)):
        return frames_from_arrays(frames, timestamps)
    if isinstance(frames, Iterable):
        # A one-shot iterator: the filler needs a second pass, so keep the frames.
        return frames_from_arrays(list(frames), timestamps)
    raise InputError(f"frames must be a path, a FrameSource or images, got {type(frames).__name__}")


def estimate_poses(source: FrameSource, calib: Calibration | AutoIntrinsics, config: PoseConfig | None = None,
                   depth_prior: str | Path | DepthPrior | None = None, depth_scale: float | None = None,
                   progress: bool = True, operator: UpdateOperator | None = None,
                   preprocessor: Preprocessor | None = None,
                   masker: MotionMasker | None = None) -> tuple[TrackResult, Preprocessor]:
    """Run the tracker over ``source``. It reads the frames twice: tracking, then the
    filler's pass, which streams them again so that memory does not grow with the video.

    ``operator`` replaces the configured frontend's update operator (its masker stays),
    e.g. :class:`~wildpose.frontend.oracle.GroundTruthFlowOperator` for a diagnostic;
    ``masker`` likewise its motion masker (:class:`~wildpose.frontend.oracle.GroundTruthMasker`).
    ``preprocessor``: the working-resolution preprocessor when the caller already built it
    (with a ``depth_prior`` built on it); None builds it and checks the source first.

    With :class:`~wildpose.io.intrinsics.AutoIntrinsics` the intrinsics are estimated: a
    start from the first frames, refined by the global BAs; the result's ``calibration``
    says what was found, and the returned preprocessor carries the estimate."""
    cfg = config or PoseConfig()
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    if preprocessor is None:
        source.check_min_frames(2)
    auto = auto_intrinsics(calib)
    if auto is not None and preprocessor is None:
        calib = _provisional(cfg, auto, source)
    pre = preprocessor or working_preprocessor(cfg, calib, source)
    depth_prior = _as_depth_prior(depth_prior, depth_scale, pre, source)
    configured, configured_masker = _frontend(cfg)
    operator, masker = operator or configured, masker or configured_masker
    intrinsics, tracker_cfg, start = pre.intrinsics, cfg.tracker, None
    if auto is not None:
        t = time.perf_counter()
        start = _focal_start(cfg, auto, source, pre)
        intrinsics, start_s = start.intrinsics, time.perf_counter() - t
        tracker_cfg = replace(cfg.tracker, intrinsics=replace(cfg.tracker.intrinsics or IntrinsicsBAConfig(),
                                                              variables=3 if auto.principal_point else 1))
    tracker = Tracker(intrinsics, pre.working_size, operator, masker, depth_prior, tracker_cfg)
    with logs_above_bars():
        result = _track(tracker, source, pre, progress)
    if auto is None:
        return result, pre
    return result, _calibrated(cfg, auto, source, pre, result, start, start_s)


def _provisional(cfg: PoseConfig, auto: AutoIntrinsics, source: FrameSource) -> Calibration:
    """A centred pinhole camera of the hinted (or default) field of view: it sets only the
    preprocessing's geometry (resize and crop), which does not depend on the focal length."""
    h, w = source.input_size
    fov = auto.fov_hint_deg if auto.fov_hint_deg is not None else cfg.calibration.default_fov_deg
    return centred_calibration((h, w), focal_for_fov(fov, w))


def _focal_start(cfg: PoseConfig, auto: AutoIntrinsics, source: FrameSource, pre: Preprocessor):
    """The focal length's start (working resolution) from corners of the first frames."""
    views = CornerViews(cfg.calibration, cfg.tracker.two_view)
    for frame in source:
        if not views.add(pre(frame.rgb)):
            break
    return estimate_start(views, pre.working_size, auto.fov_hint_deg, auto.principal_point, cfg.calibration)


def _calibrated(cfg: PoseConfig, auto: AutoIntrinsics, source: FrameSource, pre: Preprocessor,
                result: TrackResult, start, start_s: float) -> Preprocessor:
    """The preprocessor with the estimated intrinsics, and the estimate in ``result.calibration``."""
    info = result.calibration
    working = np.asarray(info["intrinsics"], dtype=np.float64)
    if not auto.principal_point:
        working[2:] = pre.intrinsics[2:]
    K_in = input_intrinsics(working, pre.scale, pre.crop)
    calibrated = working_preprocessor(cfg, Calibration(K_in, None, source.input_size), source)
    focal_std = info["focal_std"] if info["constrained"] else start.focal_std
    pp_std = info["principal_point_std"] or [0.0, 0.0]
    std = [focal_std * K_in[0], focal_std * K_in[1], pp_std[0] / pre.scale.x, pp_std[1] / pre.scale.y]
    info.update({
        "mode": auto.mode, "fov_hint_deg": auto.fov_hint_deg,
        "intrinsics": working.tolist(), "intrinsics_input": K_in.tolist(),
        "fov_deg": fov_for_focal(float(K_in[0]), source.input_size[1]),
        "intrinsics_input_std": [float(s) for s in std],
        "start_method": start.method, "start_constrained": start.constrained,
        "start_focal_std": start.focal_std, "start_views": start.views, "start_corners": start.corners,
    })
    result.timings["calibration_start"] = start_s
    return calibrated


def _track(tracker: Tracker, source, pre, progress: bool) -> TrackResult:
    """The tracking pass over ``source``, then the filler's pass, each with its bar."""
    bar = progress_bar(progress, len(source), "tracking", unit="frame")
    for frame in source:
        with torch.no_grad():  # inference: the learned networks need no autograd graph
            tracker.track(frame.index, frame.timestamp, pre(frame.rgb))
        bar.update(1)
        bar.set_postfix(keyframes=len(tracker.store), refresh=False)
    bar.close()
    bar = progress_bar(progress, len(source), "filling", unit="frame")

    def again():
        for frame in source:
            bar.update(1)
            yield frame.index, frame.timestamp, pre(frame.rgb)

    with torch.no_grad():
        result = tracker.finish(again())
    bar.update(max(0, bar.total - bar.n))  # a static camera's filler reads no frame again
    bar.close()
    return result


def run_pose(frames, intrinsics, out_dir: str | Path, *, timestamps=None, distortion=None,
             config: PoseConfig | Mapping | None = None, overwrite: bool = False,
             depth_prior: str | Path | DepthPrior | None = None,
             depth_scale: float | None = None, progress: bool = True,
             command: list[str] | None = None, fov_hint: float | None = None) -> Path:
    """Estimate poses and motion masks for a video and write the pose-stage folder.

    Args:
        frames: a video / image-folder / TUM-folder path, a :class:`FrameSource`, or RGB
            uint8 images [H, W, 3] (a list, an array, or any iterable).
        intrinsics: (fx, fy, cx, cy) at the input resolution, or a :class:`Calibration`;
            unknown: ``"auto"`` (the focal length is estimated, principal point at the image
            centre), ``"auto-pp"`` (also the principal point) or an ``AutoIntrinsics``.
        out_dir: output folder (written atomically; refused if it exists unless overwrite).
        timestamps: per-frame seconds for image inputs (default: indices).
        distortion: OpenCV coefficients (k1 k2 p1 p2 [k3]); frames are undistorted.
        config: a :class:`PoseConfig`, or a mapping of its fields (nested mappings for
            ``tracker``, ``dis``, ``mask``), e.g. from ``wp-eval --config``.
        depth_prior: folder of per-frame depth maps (or a DepthPrior).
        command: the command line that asked for this run, for run.json.
        fov_hint: with unknown intrinsics, the horizontal field of view (degrees) to start from.
    Returns:
        The output folder.
    """
    cfg = config_from_mapping(PoseConfig, config)
    source = _as_source(frames, timestamps)
    output = OutputFolder(out_dir, overwrite=overwrite, marker="run.json",
                          inputs=[source.path, *([depth_prior] if isinstance(depth_prior, (str, Path)) else [])])
    output.check()  # before the long work, not after it
    auto = auto_intrinsics(intrinsics, fov_hint)
    if auto is not None:
        if distortion is not None:
            raise InputError("unknown intrinsics are estimated for a pinhole camera: undistort the "
                             "frames first, or give the calibration with its distortion")
        calib = auto
    else:
        calib = intrinsics if isinstance(intrinsics, Calibration) else Calibration(
            np.asarray(intrinsics, dtype=np.float64).reshape(-1),
            None if distortion is None else np.asarray(distortion, dtype=np.float64))
    t = time.perf_counter()
    source.check_min_frames(2)
    pre = working_preprocessor(cfg, calib if auto is None else _provisional(cfg, auto, source), source)
    prior = _as_depth_prior(depth_prior, depth_scale, pre, source)  # files checked before tracking
    result, pre = estimate_poses(source, calib, cfg, prior, progress=progress, preprocessor=pre)
    elapsed = time.perf_counter() - t

    def dynamic_masks():
        for k, f in enumerate(result.frame_indices):
            yield int(f), pre.to_input_resolution(result.static_prob[k].astype(np.float32)) < 0.5

    run_info = {
        "command_line": None if command is None else shlex.join(command),
        "input": source.describe(),
        "depth_prior": _describe_prior(prior),
        "config": asdict(cfg),
        "preprocessing": pre.describe(),
        "versions": {"wildpose": __version__, "torch": torch.__version__,
                     "numpy": np.__version__, "opencv": cv2.__version__,
                     "python": platform.python_version()},
        "timings_s": {"total": elapsed, **result.timings},
        "counts": {"frames": int(len(result.c2w)), "keyframes": int(len(result.keyframe_positions)),
                   "edges": int(len(result.edge_ii)), **result.counts},
        "fps": len(result.c2w) / max(elapsed, 1e-9),
        "blurred_frames": result.blurred_runs,
        "calibration": result.calibration,
    }
    pose = PoseResult(
        c2w=result.c2w, frame_indices=result.frame_indices, timestamps=result.timestamps,
        keyframe_indices=result.keyframe_positions, intrinsics=pre.intrinsics,
        intrinsics_input=pre.intrinsics_input, image_size=pre.working_size,
        input_size=pre.input_size, keyframe_disps=result.keyframe_disps,
        static_prob=result.static_prob, edge_ii=result.edge_ii, edge_jj=result.edge_jj,
        edge_masks=result.edge_masks, dynamic_masks_input_res=dynamic_masks(), run_info=run_info,
        intrinsics_std=None if result.calibration is None else result.calibration["intrinsics_input_std"])
    with output as tmp:
        write_pose_outputs(tmp, pose)
    return output.path


def _describe_prior(prior) -> dict | None:
    if prior is None:
        return None
    describe = getattr(prior, "describe", None)
    return describe() if describe is not None else {"kind": type(prior).__name__}
