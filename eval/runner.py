"""Run a benchmark protocol: pipeline (or existing predictions) -> metrics -> report folder.

The pose and depth pipelines are looked up at run time (``importlib``), so this module
imports before they exist; tests inject a function instead. Hooks:

- :data:`POSE_PIPELINE` = ``"wildpose.pipeline:run_pose"``
- :data:`DEPTH_PIPELINE` = ``"videodepth.pipeline:run_video_depth"`` (pose stage, then depth)

Both are called as ``fn(frames, intrinsics, out_dir, *, timestamps, distortion, config,
overwrite) -> Path`` and must write the folder format read by :func:`eval.io.read_prediction`.
Frame / depth ``frame_indices`` in a prediction index the frame list the protocol feeds (after
its frame range and stride), also for ``--pred`` folders made elsewhere.
"""

from __future__ import annotations

import importlib
import logging
import resource
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from eval import datasets
from eval.datasets.base import MissingSequenceError, Sequence
from eval.io import Prediction, read_prediction
from eval.metrics.depth import DepthEvalConfig, DepthMetrics, depth_metrics
from eval.metrics.masks import MaskScores, mask_scores
from eval.metrics.trajectory import AteResult, RpeResult, associate, ate, ate_scale_normalised, rpe
from eval.protocols import Protocol
from wildpose.errors import InputError, MissingInputError
from wildpose.io.folders import OutputFolder
from wildpose.io.outputs import pose_preprocessor, read_pose_outputs

log = logging.getLogger(__name__)

__all__ = [
    "DEPTH_PIPELINE", "POSE_PIPELINE", "DepthSequenceResult", "PoseSequenceResult",
    "evaluate_depth_prediction", "evaluate_pose_prediction", "predict_sequence", "resolve_pipeline",
    "run_depth_benchmark", "run_pose_benchmark", "select_frames",
]

POSE_PIPELINE = "wildpose.pipeline:run_pose"
DEPTH_PIPELINE = "videodepth.pipeline:run_video_depth"

Pipeline = Callable[..., Path]


def resolve_pipeline(spec: str | Pipeline) -> Pipeline:
    """A callable, or ``"module:function"`` imported now."""
    if callable(spec):
        return spec
    module, _, attr = spec.partition(":")
    try:
        fn = getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as e:
        raise InputError(f"pipeline {spec!r} is not available ({type(e).__name__}: {e}); "
                         "evaluate existing outputs with --pred DIR instead") from None
    if not callable(fn):
        raise InputError(f"pipeline {spec!r} is not callable")
    return fn


def select_frames(n: int, frames: tuple[int, int] | None, stride: int) -> np.ndarray:
    """Indices of the frames a protocol uses: ``range(start, end, stride)`` clipped to ``n``."""
    start, end = frames if frames else (0, n)
    idx = np.arange(max(start, 0), min(end, n), stride)
    if idx.size == 0:
        raise InputError(f"frame range {frames} with stride {stride} selects no frame of {n}")
    return idx


@dataclass
class _Timing:
    seconds: float
    frames: int
    peak_memory_gib: float | None
    memory_kind: str


def _run_pipeline(fn: Pipeline, seq: Sequence, out: Path, config) -> _Timing:
    torch = sys.modules.get("torch")  # only measured if the pipeline itself uses torch
    cuda = torch is not None and torch.cuda.is_available()
    if cuda:
        torch.cuda.reset_peak_memory_stats()
    t0 = time.perf_counter()
    result = fn(seq.frames(), seq.intrinsics.copy(), out, timestamps=seq.timestamps.copy(),
                distortion=None if seq.distortion is None else seq.distortion.copy(),
                config=config, overwrite=False)
    seconds = time.perf_counter() - t0
    if result is not None and Path(result) != out:
        raise InputError(f"pipeline wrote {result}, expected {out}")
    if cuda:
        return _Timing(seconds, len(seq), torch.cuda.max_memory_allocated() / 2**30, "GPU")
    return _Timing(seconds, len(seq), resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,
                   "CPU RSS (process peak)")


@dataclass
class PoseSequenceResult:
    """Pose metrics of one sequence (distances in metres / normalised units).

    ``gt_positions`` ``[M, 3]`` and ``ate.aligned_c2w`` are the matched poses (for plots);
    ``ate_keyframes`` is re-aligned on the keyframes alone.
    """

    sequence: str
    column: str
    n_frames: int
    n_matched: int
    ate: AteResult
    gt_positions: np.ndarray
    rpe: RpeResult | None = None
    ate_keyframes: AteResult | None = None
    n_keyframes: int = 0
    masks: MaskScores | None = None
    timing: _Timing | None = None
    prediction: Path | None = None


def _match(seq: Sequence, pred: Prediction, max_gap: float, min_coverage: float) -> tuple[np.ndarray, np.ndarray]:
    """Indices ``(ip, ig)`` pairing prediction poses with frames that have ground truth."""
    src = pred.folder / ("poses.npz" if (pred.folder / "poses.npz").is_file() else "trajectory.tum")
    valid = np.nonzero(seq.gt_valid)[0]
    if valid.size == 0:
        raise InputError(f"sequence {seq.name!r}: no selected frame has a ground-truth pose")
    if pred.frame_indices is not None and seq.meta.get("fps"):
        # The dataset has no clock (its timestamps are index / fps) and a prediction's own
        # need not agree with it (wp-pose reads numeric image stems as seconds), so its
        # frames pair by the frame index it records.
        fi = pred.frame_indices
        inside = (fi >= 0) & (fi < len(seq))
        ip = np.flatnonzero(inside)[seq.gt_valid[fi[inside]]]
        ig = fi[ip]
    else:
        ip, j = associate(pred.timestamps, seq.timestamps[valid], max_gap)
        ig = valid[j]
    if len(ip) < 2:
        raise InputError(
            f"{src}: only {len(ip)} of its {len(pred.timestamps)} poses lie within {max_gap} s of a "
            f"ground-truth timestamp of {seq.name!r} (prediction spans {pred.timestamps.min():.3f}.."
            f"{pred.timestamps.max():.3f} s, ground truth {seq.timestamps[valid].min():.3f}.."
            f"{seq.timestamps[valid].max():.3f} s); wrong sequence, clock or units?")
    coverage = len(np.unique(ig)) / valid.size
    if coverage < min_coverage:
        raise InputError(
            f"{src}: {len(pred.timestamps)} poses for {valid.size} frames with ground truth in "
            f"{seq.name!r}; only {coverage:.0%} of them are matched within {max_gap} s "
            f"(need {min_coverage:.0%}); lengths of prediction and ground truth do not agree")
    return ip, ig


def evaluate_pose_prediction(seq: Sequence, pred: Prediction, protocol: Protocol, *,
                             alignment: str | None = None, min_coverage: float = 0.5) -> PoseSequenceResult:
    """Score one prediction against the (already frame-selected) sequence."""
    alignment = alignment or protocol.alignment
    ip, ig = _match(seq, pred, protocol.max_gap, min_coverage)
    p, g = pred.c2w[ip], seq.gt_c2w[ig]
    score = ate_scale_normalised if protocol.metric == "ate_scale_normalised" else (
        lambda a, b: ate(a, b, alignment))
    res = PoseSequenceResult(seq.name, protocol.column_of(seq.name), len(seq), len(ip), score(p, g),
                             g[:, :3, 3], prediction=pred.folder)
    if len(ip) > 1:
        res.rpe = rpe(p, g, 1, "sim3" if protocol.metric == "ate_scale_normalised" else alignment)
    if pred.keyframe_indices is not None:
        kf = np.isin(ip, pred.keyframe_indices)  # positions in the pose arrays (docs/formats.md)
        res.n_keyframes = int(kf.sum())
        if res.n_keyframes >= 3:
            res.ate_keyframes = score(p[kf], g[kf])
    res.masks = _score_masks(seq, pred)
    return res


def _score_masks(seq: Sequence, pred: Prediction) -> MaskScores | None:
    if seq.mask_paths is None:
        return None
    preds, gts = [], []
    for i in range(len(seq)):
        gt = seq.masks(i)
        path = pred.mask_path(i)
        if gt is None or not path.is_file():
            continue
        m = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if m is None:
            raise InputError(f"cannot decode mask {path}")
        if m.shape != gt.shape:
            m = cv2.resize(m, gt.shape[::-1], interpolation=cv2.INTER_NEAREST)
        preds.append(m > 127)
        gts.append(gt)
    return mask_scores(np.stack(preds), np.stack(gts)) if preds else None


@dataclass
class DepthSequenceResult:
    """Depth metrics of one sequence; ``samples`` are a few ``(frame, gt, pred)`` triples
    (frame index in the full sequence; prediction resized to the ground truth, not yet
    aligned) for the error images."""

    sequence: str
    column: str
    n_frames: int
    metrics: DepthMetrics
    samples: list = field(default_factory=list)
    timing: _Timing | None = None


def evaluate_depth_prediction(seq: Sequence, pred: Prediction, config: DepthEvalConfig, protocol: Protocol,
                              n_samples: int = 3) -> DepthSequenceResult:
    """Resize each predicted depth to its ground truth, then score the sequence jointly."""
    src = pred.folder / "depth.npz"
    if pred.depth is None:
        raise MissingInputError(f"{src} not found")
    if seq.depth_paths is None:
        raise InputError(f"dataset {seq.dataset!r} sequence {seq.name!r} has no ground-truth depth")
    fi = pred.depth_frame_indices
    if fi.min() < 0 or fi.max() >= len(seq):
        raise InputError(f"{src}: frame_indices {fi.min()}..{fi.max()} fall outside the {len(seq)} "
                         f"frames of {seq.name!r} selected by the protocol (stride {config.stride})")
    to_input = _depth_to_input(pred.folder)
    preds, gts = [], []
    for k, i in enumerate(fi):
        gt = seq.depth(int(i))
        d = to_input(pred.depth[k])
        if d.shape != gt.shape:
            d = cv2.resize(d, gt.shape[::-1], interpolation=cv2.INTER_LINEAR)
        preds.append(d)
        gts.append(gt)
    pred_stack, gt_stack = np.stack(preds), np.stack(gts)
    metrics = depth_metrics(pred_stack, gt_stack, config)
    pick = np.unique(np.linspace(0, len(fi) - 1, min(n_samples, len(fi))).round().astype(int))
    source = seq.meta.get("source_indices", np.arange(len(seq)))  # index in the full sequence
    samples = [(int(source[fi[k]]), gt_stack[k], pred_stack[k]) for k in pick]
    return DepthSequenceResult(seq.name, protocol.column_of(seq.name), len(fi), metrics, samples)


def _depth_to_input(folder: Path):
    """Maps a depth map of ``folder`` onto the input frames' pixels. A wildpose folder's maps
    cover the pose stage's working crop (resized, cropped to a multiple of 8, undistorted),
    which its preprocessing inverts; other folders' maps are taken to cover the whole frame."""
    try:
        pose = read_pose_outputs(folder)
    except MissingInputError:
        return lambda depth: depth
    return pose_preprocessor(pose).to_input_resolution


def _report_folder(out_dir, overwrite: bool, *inputs) -> OutputFolder:
    # table.md: what every report holds, so --overwrite replaces only an earlier report.
    return OutputFolder(out_dir, overwrite=overwrite, marker="table.md", inputs=inputs)


def _evaluate_each(protocol: Protocol, sequences, root: Path, evaluate) -> tuple[list, list[str]]:
    """``evaluate(name)`` for the given sequences, or by default for every sequence of the
    protocol that is under ``root``: a default run over a partial download scores what is
    there (each absent one a warning, all of them in the report's notes), while an absent
    sequence named in ``sequences`` stays an error. Returns (results, notes)."""
    if sequences:
        return [evaluate(name) for name in sequences], []
    results, absent = [], []
    for name in protocol.sequences:
        try:
            results.append(evaluate(name))
        except MissingSequenceError as e:
            log.warning("%s: %s; skipped", protocol.name, e)
            absent.append(name)
    if not results:
        raise MissingInputError(f"none of the {len(absent)} {protocol.name} sequences "
                                f"({', '.join(absent)}) is under {root}")
    notes = [f"Not under the dataset root, so not evaluated: {', '.join(absent)}."] if absent else []
    return results, notes


def _load_selected(protocol: Protocol, root: Path, name: str, stride: int, dataset_options: dict) -> Sequence:
    seq = datasets.load(protocol.dataset, root, name, **dataset_options)
    return seq.subset(select_frames(len(seq), protocol.frames, stride))


def _prediction_folder(pred_dir: Path, protocol: Protocol, requested: str, seq: Sequence) -> Path:
    names = dict.fromkeys([requested, seq.name, seq.name.replace("/", "_"), protocol.column_of(seq.name)])
    for n in names:
        if (pred_dir / n).is_dir():
            return pred_dir / n
    raise MissingInputError(f"no prediction folder for {seq.name!r} in {pred_dir} "
                            f"(looked for {', '.join(names)})")


def _obtain(protocol, root, name, stride, pred_dir, pipeline, default_hook, tmp, config,
            dataset_options, need_depth):
    seq = _load_selected(protocol, root, name, stride, dataset_options)
    if pred_dir is not None:
        folder, timing = _prediction_folder(Path(pred_dir), protocol, name, seq), None
    else:
        folder = tmp / "predictions" / seq.name.replace("/", "_")
        folder.parent.mkdir(parents=True, exist_ok=True)
        timing = _run_pipeline(resolve_pipeline(pipeline or default_hook), seq, folder, config)
    return seq, read_prediction(folder, need_depth=need_depth), timing


def _obtain_tracking_all(protocol, root, name, stride, tmp, config, dataset_options):
    """The protocol's strided frames, with depth from the default pipeline run on every frame
    of the range and told to compute depth for every ``stride``-th one."""
    from videodepth.pipeline import VideoDepthConfig
    from wildpose.io.config import config_from_mapping

    full = _load_selected(protocol, root, name, 1, dataset_options)
    seq = full.subset(np.arange(0, len(full), stride))
    cfg = config_from_mapping(VideoDepthConfig, config)
    cfg = replace(cfg, depth=replace(cfg.depth, every=stride))
    folder = tmp / "predictions" / seq.name.replace("/", "_")
    folder.parent.mkdir(parents=True, exist_ok=True)
    timing = _run_pipeline(resolve_pipeline(DEPTH_PIPELINE), full, folder, cfg)
    pred = read_prediction(folder, need_depth=True)
    fi = pred.depth_frame_indices
    if (fi % stride).any():
        raise InputError(f"{folder}/depth.npz: frame_indices are not every {stride}-th frame")
    pred.depth_frame_indices = fi // stride  # positions among the strided frames
    return seq, pred, timing


def predict_sequence(job, *, threads: int, protocol: Protocol, root: Path, name: str, stride: int,
                     pipeline, config, dataset_options: dict) -> dict:
    """A Ray task of ``wp-eval --ray`` (:mod:`videodepth.batch`): run the pipeline on one
    sequence into ``job.output``; returns its timing's fields."""
    seq = _load_selected(protocol, root, name, stride, dataset_options)
    timing = _run_pipeline(resolve_pipeline(pipeline), seq, Path(job.output), config)
    return {"seconds": timing.seconds, "frames": timing.frames, "peak_memory_gib": timing.peak_memory_gib,
            "memory_kind": timing.memory_kind}


def _predict_on_ray(protocol, root, sequences, stride, tmp: Path, pipeline, config, dataset_options,
                    address) -> dict[str, _Timing]:
    """Run the pipeline on every sequence present under ``root`` as one Ray task each, into
    ``tmp/predictions/<sequence>`` (the evaluation reports the absent ones); their timings."""
    from videodepth.batch.config import BatchConfig
    from videodepth.batch.jobs import Job, Ledger
    from videodepth.batch.runner import connect, run_jobs

    jobs, ledger = [], Ledger(tmp / "predictions" / "manifest.jsonl")
    for name in sequences or protocol.sequences:
        try:
            folder = _load_selected(protocol, root, name, stride, dataset_options).name.replace("/", "_")
        except MissingSequenceError:
            continue
        jobs.append(Job(name, tmp / "predictions" / folder, action="eval.runner:predict_sequence",
                        params=dict(protocol=protocol, root=Path(root).absolute(), name=name, stride=stride,
                                    pipeline=pipeline, config=config, dataset_options=dataset_options)))
        ledger.set(name, jobs[-1].output, "pending")
    with connect(address):
        outcomes = run_jobs(jobs, ledger, BatchConfig(address=address), prog="wp-eval").outcomes
    out = {j.input: outcomes[ledger.key(j.output)] for j in jobs}
    failed = [f"{name}: {o.get('error')}" for name, o in out.items() if o["status"] != "done"]
    if failed:
        raise InputError(f"the pipeline failed on {len(failed)} sequence(s): " + "; ".join(failed))
    return {name: _Timing(o["seconds"], o["frames"], o["peak_memory_gib"], o["memory_kind"]) for name, o in out.items()}


def run_pose_benchmark(protocol: Protocol, root: Path, out_dir: Path, *, sequences=None,
                       pred_dir: Path | None = None, pipeline: str | Pipeline | None = None,
                       config=None, alignment: str | None = None, max_gap: float | None = None,
                       min_coverage: float = 0.5, dataset_options: dict | None = None,
                       overwrite: bool = False, ray: bool = False, address: str | None = None) -> Path:
    """Evaluate poses on every (or the given) sequence of ``protocol`` and write a report.

    Args:
        protocol: from :func:`eval.protocols.load_protocol`.
        root: dataset root as distributed.
        out_dir: report folder (built under a temporary name, renamed at the end).
        sequences: subset of sequence ids (default: the protocol's list).
        pred_dir: read ``pred_dir/<sequence>/`` instead of running the pipeline.
        pipeline: callable or ``"module:function"`` (default :data:`POSE_PIPELINE`).
        config: passed through to the pipeline.
        alignment / max_gap: override the protocol's.
        ray / address: run the pipeline on the sequences in parallel, one Ray task each
            (:mod:`videodepth.batch`), on a new local cluster or the one at ``address``.
    Returns:
        ``out_dir``.
    """
    from eval.report import write_pose_report

    if max_gap is not None:
        protocol = replace(protocol, max_gap=max_gap)
    with _report_folder(out_dir, overwrite, root, pred_dir) as tmp:
        timings = _predict_on_ray(protocol, root, sequences, protocol.stride, tmp, pipeline or POSE_PIPELINE,
                                  config, dataset_options or {}, address) if ray and pred_dir is None else {}
        predictions = tmp / "predictions" if timings else pred_dir

        def one(name):
            seq, pred, timing = _obtain(protocol, root, name, protocol.stride, predictions, pipeline,
                                        POSE_PIPELINE, tmp, config, dataset_options or {}, False)
            res = evaluate_pose_prediction(seq, pred, protocol, alignment=alignment, min_coverage=min_coverage)
            res.timing = timings.get(name, timing)
            return res

        results, notes = _evaluate_each(protocol, sequences, root, one)
        write_pose_report(tmp, protocol, results, alignment=alignment or protocol.alignment,
                          notes=notes)
    return Path(out_dir)


def run_depth_benchmark(protocol: Protocol, root: Path, out_dir: Path, *, sequences=None,
                        pred_dir: Path | None = None, pipeline: str | Pipeline | None = None,
                        config=None, depth_config: DepthEvalConfig | None = None,
                        dataset_options: dict | None = None, overwrite: bool = False,
                        track_all_frames: bool = False, ray: bool = False, address: str | None = None) -> Path:
    """Evaluate video depth (default: the protocol's stride, valid range and alignment).

    With ``track_all_frames`` the default pipeline runs on every frame of the protocol's
    range and computes depth for every stride-th one (``wp-depth --depth-every``), which
    are scored as usual; the paper's protocol feeds the strided frames instead. ``ray`` and
    ``address`` as for :func:`run_pose_benchmark`.
    """
    from eval.report import write_depth_report

    depth_config = depth_config or DepthEvalConfig(protocol.alignment, protocol.min_depth,
                                                   protocol.max_depth, protocol.cap, protocol.stride)
    stride = depth_config.stride
    if track_all_frames and (pred_dir is not None or pipeline not in (None, DEPTH_PIPELINE)):
        raise InputError("tracking all frames (--track-all-frames) runs the default depth "
                         "pipeline; it cannot apply to --pred folders or another --pipeline")
    if track_all_frames and ray:
        raise InputError("--track-all-frames runs its sequences in this process; it does not combine with --ray")
    with _report_folder(out_dir, overwrite, root, pred_dir) as tmp:
        timings = _predict_on_ray(protocol, root, sequences, stride, tmp, pipeline or DEPTH_PIPELINE, config,
                                  dataset_options or {}, address) if ray and pred_dir is None else {}
        predictions = tmp / "predictions" if timings else pred_dir

        def one(name):
            if track_all_frames:
                seq, pred, timing = _obtain_tracking_all(protocol, root, name, stride, tmp, config,
                                                         dataset_options or {})
            else:
                seq, pred, timing = _obtain(protocol, root, name, stride, predictions, pipeline,
                                            DEPTH_PIPELINE, tmp, config, dataset_options or {}, True)
            res = evaluate_depth_prediction(seq, pred, depth_config, protocol)
            res.timing = timings.get(name, timing)
            return res

        results, notes = _evaluate_each(protocol, sequences, root, one)
        if track_all_frames:
            notes.insert(0, f"All frames tracked, depth for 1 frame in {stride} (wp-depth "
                            f"--depth-every {stride}); the paper's protocol feeds the strided frames.")
        write_depth_report(tmp, protocol, results, depth_config, tuple(notes))
    return Path(out_dir)
