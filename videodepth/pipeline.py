"""The depth stage: from a pose-stage folder to consistent depth, fused geometry and exports.

:func:`run_depth` reads the pose folder (docs/formats.md: ``poses.npz``, ``keyframes.npz``
with the 1/8-resolution BA disparities, ``static_prob.npz``, ``run.json`` naming the input),
reads the frames again (or takes them as an array), reproduces the pose stage's
preprocessing, optimises consistent depth (:mod:`videodepth.cvd`), fuses a point cloud and
a TSDF mesh (:mod:`videodepth.fusion`) and writes the depth-stage files into the folder.

All new files are first written into a temporary folder inside the pose folder and moved
into place only when everything succeeded: a failure (bad input, full disk) leaves the pose
folder as it was, and existing depth outputs are refused unless ``overwrite``.

Resolution: the frames of the working resolution, or of the input's when the pose stage
upscaled a small input (:func:`depth_stage_frames`); the optimiser works at half of that.

Initial disparity: a depth prior from files when given (its scale aligned to the poses by
the median ratio against the BA disparities of the keyframes, static pixels only: the poses
define the scale), else the BA disparity of each frame's nearest keyframe, splatted into the
frame with the poses (z-buffered) and hole-filled from the nearest splatted pixel.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import tempfile
import time
import uuid
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np
from scipy import ndimage

from wildpose.errors import InputError, MissingInputError, OutputExistsError
from wildpose.io.atomic import atomic_path, atomic_write_text
from wildpose.io.config import config_from_mapping
from wildpose.io.frames import FrameSource
from wildpose.io.outputs import OutputFolder
from wildpose.pipeline import PoseConfig, run_pose
from wildpose.runtime import progress_bar

from .cvd import CVDConfig, _windows, align_prior_scale, optimize_depth, scale_intrinsics
from .export import (
    openexr,
    write_colmap_text,
    write_depth_exr,
    write_depth_npz,
    write_depth_png,
    write_mesh,
    write_ply_points,
    write_preview_video,
    write_transforms_json,
)
from .fusion import FusionConfig, fuse_points, tsdf_mesh
from .mvs_stage import MVSStageConfig, fusion_uncertainty, mvs_start, write_mvs_npz, write_refined_masks

log = logging.getLogger(__name__)

__all__ = ["DepthStageConfig", "VideoDepthConfig", "run_depth", "run_video_depth",
           "propagate_keyframe_disparity", "depth_stage_frames", "DEPTH_OUTPUTS"]

# Everything the depth stage adds to a pose folder (files and folders).
DEPTH_OUTPUTS = ("depth.npz", "depth", "points.ply", "mesh.ply", "mesh.obj", "mesh.glb",
                 "sparse", "images", "transforms.json", "depth_exr", "preview.mp4",
                 "depth_run.json", "mvs.npz")
_EXPORTS = ("colmap", "nerfstudio", "exr")
_MESH_FORMATS = ("ply", "obj", "glb")


@dataclass
class DepthStageConfig:
    """Settings of :func:`run_depth`.

    Attributes:
        cvd: the optimiser (:class:`~videodepth.cvd.CVDConfig`).
        fusion: point cloud and mesh (:class:`~videodepth.fusion.FusionConfig`).
        mesh: fuse a TSDF mesh (needs Open3D).
        mesh_formats: any of ``ply``, ``obj``, ``glb``.
        exports: any of ``colmap`` (``sparse/0`` + ``images/``), ``nerfstudio``
            (``transforms.json`` + ``images/``), ``exr`` (``depth_exr/``, float32 depth;
            needs the ``OpenEXR`` package).
        preview: write ``preview.mp4``.
        static_threshold: a pixel is static where the pose stage's static probability
            (upsampled) exceeds this.
        every: depth for every ``every``-th frame of the pose folder only (positions 0,
            every, 2 every, ...). Tracking all frames and computing depth for a subset
            gives the subset better poses than tracking the subset alone: small baselines
            are what the tracker needs (hololens-000, depth on every 10th frame: Abs.Rel
            0.58 -> 0.27 with all frames tracked, 0.66 -> 0.57 with only those 38 tracked;
            BENCHMARKS.md).
        save_init: also store the optimiser's starting depth (``init_depth``) in
            ``depth.npz``, to see what the consistency optimisation changed (the depth
            benchmark scores both).
        init: the optimiser's start without a depth prior: ``mvs`` (multi-view stereo from
            the tracked video, :mod:`videodepth.mvs_stage`; also the prior's per-pixel
            weight, the refined motion masks and fusion's confidence) or ``ba`` (the BA
            keyframe disparity propagated to the frames). A depth prior folder, when
            given, is the start whatever this says.
        mvs: the stereo's settings (:class:`~videodepth.mvs_stage.MVSStageConfig`).
    """

    cvd: CVDConfig = field(default_factory=CVDConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    mesh: bool = True
    mesh_formats: tuple[str, ...] = ("ply",)
    exports: tuple[str, ...] = ("colmap", "nerfstudio")
    preview: bool = True
    static_threshold: float = 0.5
    every: int = 1
    save_init: bool = False
    init: str = "mvs"
    mvs: MVSStageConfig = field(default_factory=MVSStageConfig)

    def __post_init__(self) -> None:
        if self.init not in ("mvs", "ba"):
            raise InputError(f"init (--init) must be 'mvs' or 'ba', got {self.init!r}")
        if int(self.every) != self.every or self.every < 1:
            raise InputError(f"every (--depth-every) must be a positive integer, got {self.every}")
        bad = [e for e in self.exports if e not in _EXPORTS]
        if bad:
            raise InputError(f"unknown export(s) {bad}; choose from {list(_EXPORTS)}")
        if "exr" in self.exports:
            openexr()  # a missing package is reported before any work, not at the end
        bad = [m for m in self.mesh_formats if m not in _MESH_FORMATS]
        if bad:
            raise InputError(f"unknown mesh format(s) {bad}; choose from {list(_MESH_FORMATS)}")


# ----------------------------------------------------------------------------- inputs
def propagate_keyframe_disparity(disps: np.ndarray, keyframes: np.ndarray, c2w: np.ndarray,
                                 intrinsics, positions: np.ndarray | None = None) -> np.ndarray:
    """Disparity for every frame (or the frames at ``positions``) from the keyframes' (BA)
    disparity.

    Args:
        disps: ``[K, h, w]`` keyframe disparity (> 0).
        keyframes: ``[K]`` positions of the keyframes in 0..N-1.
        c2w: ``[N, 4, 4]``; intrinsics: ``[4]`` of the ``h x w`` maps.
        positions: ``[M]`` frames (in 0..N-1) to compute; None for all N.
    Returns:
        ``[M, h, w]`` float32: keyframes copied; other frames get the nearest keyframe's
        points projected in (largest disparity wins), holes filled from the nearest pixel.
    """
    k, h, w = disps.shape
    if k == 0:
        raise InputError("keyframes.npz holds no keyframe disparity")
    positions = np.arange(len(c2w)) if positions is None else np.asarray(positions, np.int64)
    fx, fy, cx, cy = np.asarray(intrinsics, np.float64)
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], -1).reshape(-1, 3)
    out = np.zeros((len(positions), h, w), np.float32)
    nearest = np.abs(positions[:, None] - np.asarray(keyframes)[None]).argmin(1)
    for m, i in enumerate(positions.tolist()):
        kf = int(nearest[m])
        src = int(keyframes[kf])
        if src == i:
            out[m] = disps[kf]
            continue
        d = disps[kf].reshape(-1).astype(np.float64)
        ok = d > 0
        T = np.linalg.inv(c2w[i]) @ c2w[src]
        q = (rays[ok] / d[ok, None]) @ T[:3, :3].T + T[:3, 3]
        front = q[:, 2] > 1e-6
        q = q[front]
        pu = np.rint(fx * q[:, 0] / q[:, 2] + cx).astype(np.int64)
        pv = np.rint(fy * q[:, 1] / q[:, 2] + cy).astype(np.int64)
        inside = (pu >= 0) & (pu < w) & (pv >= 0) & (pv < h)
        flat = np.zeros(h * w)
        np.maximum.at(flat, pv[inside] * w + pu[inside], 1.0 / q[inside, 2])
        img = flat.reshape(h, w)
        if not (img > 0).any():  # no overlap at all: fall back to the keyframe's map
            out[m] = disps[kf]
            continue
        _, (iv, iu) = ndimage.distance_transform_edt(img <= 0, return_indices=True)
        out[m] = img[iv, iu]
    return out


def recorded_source(pose, required: bool = True):
    """The pose folder's input as run.json records it (path and frame selection), or None
    when it records none and ``required`` is False."""
    from wildpose.io.frames import open_source

    spec = pose.run_info.get("input", {})
    path = spec.get("path")
    if not path:
        if not required:
            return None
        raise MissingInputError("run.json names no input path; pass the frames to run_depth")
    if not Path(path).exists():
        raise MissingInputError(f"the input named in run.json is gone: {path}")
    sel = spec.get("selection", {})
    return open_source(path, stride=sel.get("stride", 1), start=sel.get("start", 0),
                       end=sel.get("end"), max_frames=sel.get("max_frames"), min_frames=0,
                       fps=spec.get("fps"))


def _read_frames(pose, frames, pre, positions: np.ndarray) -> np.ndarray:
    """Working-resolution frames ``[M, h, w, 3]`` of the pose folder's frames at
    ``positions``; ``frames``, when given, holds all N of the pose folder's frames."""
    n = len(pose.frame_indices)
    if frames is None:
        source = recorded_source(pose)
        path = source.path
        wanted = {int(pose.frame_indices[p]): k for k, p in enumerate(positions)}
        out = [None] * len(positions)
        for fr in source:
            if fr.index in wanted:
                out[wanted[fr.index]] = pre(fr.rgb)
        missing = [int(pose.frame_indices[positions[k]]) for k, f in enumerate(out) if f is None]
        if missing:
            raise InputError(f"input {path} lacks {len(missing)} frame(s) of the pose folder, "
                             f"e.g. frame {missing[0]} (pose folder and input do not match)")
        return np.stack(out)
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise InputError(f"frames must be [N, H, W, 3] uint8, got {frames.shape} {frames.dtype}")
    if len(frames) != n:
        raise InputError(f"{len(frames)} frames given but the pose folder has {n} poses")
    if tuple(frames.shape[1:3]) != tuple(pose.input_size):
        raise InputError(f"frames are {frames.shape[1]}x{frames.shape[2]} but the pose folder's "
                         f"input was {pose.input_size[0]}x{pose.input_size[1]}")
    return np.stack([pre(frames[p]) for p in positions])


def depth_stage_frames(rgb: np.ndarray, intrinsics, pre) -> tuple[np.ndarray, np.ndarray]:
    """Frames and intrinsics for the depth stage: the working frames, brought back to the
    input's pixel density when the pose stage enlarged the input.

    The pose stage resizes every input to about 384 x 512 pixels, upscaling small videos;
    upscaled pixels carry no information the input lacks but multiply the optimiser's cost,
    so the depth stage never works above the input's resolution.

    Args:
        rgb: ``[N, h, w, 3]`` uint8 working frames; intrinsics: ``[4]`` of them.
        pre: the pose stage's ``Preprocessor`` (its ``scale`` is working / input).
    Returns:
        frames ``[N, h', w', 3]`` uint8 and their intrinsics ``[4]`` (``h' <= h``, ``w' <= w``).
    """
    shrink = min(1.0, 1.0 / max(pre.scale.x, pre.scale.y))
    h, w = rgb.shape[1:3]
    size = (max(2, round(h * shrink)), max(2, round(w * shrink)))
    if size == (h, w):
        return rgb, np.asarray(intrinsics, np.float64)
    frames = np.stack([cv2.resize(f, size[::-1], interpolation=cv2.INTER_AREA) for f in rgb])
    return frames, scale_intrinsics(intrinsics, (h, w), size)


def _prior_disparity(folder, scale, pose, pre, ba_init: np.ndarray, positions: np.ndarray
                     ) -> tuple[np.ndarray, float]:
    """Depth prior files -> disparity [M, h, w] of the frames at ``positions`` (``ba_init``:
    theirs) in the poses' scale, and the scale used (from the keyframes)."""
    import torch

    from wildpose.io.depth_prior import FileDepthPrior

    needed = pose.frame_indices[np.union1d(pose.keyframe_indices, positions)]
    source = recorded_source(pose, required=False)  # a TUM prior is matched by its timestamps
    prior = FileDepthPrior(folder, pre, source=source, scale=scale, frames=needed)
    dummy = torch.zeros(1)

    def disparity(position: int) -> np.ndarray:
        f = int(pose.frame_indices[position])
        d = prior.depth(f, dummy)
        if d is None:
            raise InputError(f"depth prior folder {folder} has no map for frame {f}")
        d = d.numpy()
        with np.errstate(divide="ignore"):
            return np.where(d > 0, 1.0 / np.maximum(d, 1e-12), 0.0).astype(np.float32)

    # The scale comes from the keyframes (they carry the BA disparities), whether or not
    # they are among the positions; their maps are read again for that, at 1/8 resolution.
    h8, w8 = ba_init.shape[1:]
    kf = pose.keyframe_indices
    low = np.stack([cv2.resize(disparity(k), (w8, h8), interpolation=cv2.INTER_NEAREST) for k in kf])
    disp = np.stack([disparity(p) for p in positions])
    s = align_prior_scale(low, pose.keyframe_disps, pose.static_prob[kf])
    disp *= s
    # Pixels without a prior take the BA-propagated disparity.
    fill = np.stack([cv2.resize(b, disp.shape[:0:-1], interpolation=cv2.INTER_LINEAR) for b in ba_init])
    return np.where(disp > 0, disp, fill), s


# ----------------------------------------------------------------------------- outputs
def _move_into(tmp: Path, folder: Path) -> None:
    """Move every entry of ``tmp`` into ``folder``, replacing same-named entries, then remove
    the depth outputs of an earlier run that this one did not write (a mesh, an export), so
    the folder holds one run's results only."""
    written = {entry.name for entry in tmp.iterdir()}
    for entry in sorted(tmp.iterdir()):
        dst = folder / entry.name
        if dst.is_dir():
            old = dst.with_name(f".{dst.name}.old-{uuid.uuid4().hex[:8]}")
            os.rename(dst, old)
            os.rename(entry, dst)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(entry, dst)
    for name in DEPTH_OUTPUTS:
        stale = folder / name
        if name not in written and (stale.exists() or stale.is_symlink()):
            shutil.rmtree(stale) if stale.is_dir() else stale.unlink()


def run_depth(pose_dir: str | Path, frames=None, *, depth_prior: str | Path | None = None,
              depth_scale: float | None = None, config: DepthStageConfig | None = None,
              overwrite: bool = False, progress: bool = True) -> dict:
    """Consistent depth, fusion and exports for a pose-stage folder, written into it.

    Args:
        pose_dir: folder written by ``wildpose.pipeline.run_pose`` (docs/formats.md).
        frames: None to read the input named in ``run.json``, or the selected frames as
            ``[N, H, W, 3]`` uint8 at the input resolution.
        depth_prior: optional folder of per-frame depth maps (``wildpose.io.depth_prior``
            formats, input resolution); aligned to the poses' scale.
        depth_scale: stored value / scale = metres for the prior files (None: per format).
        config: :class:`DepthStageConfig`.
        overwrite: replace existing depth-stage outputs.
        progress: show progress bars on stderr.
    Returns:
        a JSON-ready summary (also written as ``depth_run.json``).
    Raises:
        MissingInputError: the pose folder, one of its files, or the input is missing.
        InputError: files disagree (frame counts, sizes), a prior is malformed.
        OutputExistsError: depth outputs exist and ``overwrite`` is False.
        OSError: writing failed (e.g. disk full); nothing in the folder was changed.
    """
    from wildpose.io.outputs import pose_preprocessor, read_pose_outputs

    cfg = config or DepthStageConfig()
    folder = Path(pose_dir)
    if not folder.is_dir():
        raise MissingInputError(f"pose folder not found: {folder}")
    existing = [name for name in DEPTH_OUTPUTS if (folder / name).exists()]
    if existing and not overwrite:
        raise OutputExistsError(f"{folder} already holds depth-stage outputs ({', '.join(existing)}); "
                                "pass overwrite (--overwrite) to replace them")
    t0 = time.perf_counter()
    pose = read_pose_outputs(folder)
    pre = pose_preprocessor(pose)
    sel = np.arange(0, len(pose.frame_indices), cfg.every)
    if len(sel) < 2:
        raise InputError(f"depth for 1 in {cfg.every} of the pose folder's "
                         f"{len(pose.frame_indices)} frames leaves {len(sel)}; the depth stage "
                         "needs at least 2 (lower --depth-every)")
    rgb = _read_frames(pose, frames, pre, sel)
    n = len(rgb)
    h8, w8 = pose.static_prob.shape[1:]
    K8 = scale_intrinsics(pose.intrinsics, pose.image_size, (h8, w8))
    ba_init = propagate_keyframe_disparity(pose.keyframe_disps, pose.keyframe_indices, pose.c2w,
                                           K8, positions=sel)
    prior_scale = None
    init = ba_init
    if depth_prior is not None:
        init, prior_scale = _prior_disparity(depth_prior, depth_scale, pose, pre, ba_init, sel)
    c2w, static_prob, frame_indices = pose.c2w[sel], pose.static_prob[sel], pose.frame_indices[sel]
    t_read = time.perf_counter() - t0
    mvs = None
    if depth_prior is None and cfg.init == "mvs":
        with progress_bar(progress, n, "multi-view stereo", unit="frame") as bar:
            mvs = mvs_start(pose, lambda p: _read_frames(pose, frames, pre, p),
                            lambda f: depth_stage_frames(f, pose.intrinsics, pre), sel, rgb, ba_init,
                            cfg.mvs, bar.update)
        init, static_prob = mvs.result.disparity, mvs.result.static_prob

    total = cfg.cvd.stage1_iters + cfg.cvd.stage2_iters
    with progress_bar(progress, total * len(_windows(n, cfg.cvd.window, cfg.cvd.overlap)),
              "consistent depth") as bar:
        rgb_d, K_d = depth_stage_frames(rgb, pose.intrinsics, pre)
        res = optimize_depth(rgb_d, c2w, K_d, init, static_prob, cfg.cvd, progress=bar.update,
                             prior_weight=None if mvs is None else mvs.prior_weight)
    depth, unc, Kd = res.depth, res.uncertainty, res.intrinsics
    hd, wd = depth.shape[1:]
    small = np.stack([cv2.resize(f, (wd, hd), interpolation=cv2.INTER_AREA) for f in rgb_d])
    static = np.stack([cv2.resize(p, (wd, hd), interpolation=cv2.INTER_LINEAR)
                       for p in static_prob]) > cfg.static_threshold
    if mvs is not None:  # fusion and mesh keep what the stereo or the optimiser trusts
        unc = fusion_uncertainty(unc, mvs.result.confidence, cfg.mvs.fill_trust)
    names = [f"{int(f):06d}" for f in frame_indices]

    t1 = time.perf_counter()
    tmp = Path(tempfile.mkdtemp(prefix=".depth-partial-", dir=folder))
    summary: dict = {}
    try:
        with progress_bar(progress, 4, "fusion and export") as bar:
            write_depth_npz(tmp / "depth.npz", depth, unc, frame_indices, Kd,
                            res.init_depth if cfg.save_init else None)
            over = sum(write_depth_png(tmp / "depth" / f"{nm}.png", d) for nm, d in zip(names, depth))
            if over:
                log.warning("%d depth pixels lie beyond the 16-bit PNGs' range (65535 / 5000 = "
                            "13.1 m) and are 0 there; depth.npz holds them", over)
            cloud = fuse_points(depth, small, c2w, Kd, static, unc, cfg.fusion)
            write_ply_points(tmp / "points.ply", cloud)
            if mvs is not None:
                write_mvs_npz(tmp / "mvs.npz", mvs, frame_indices)
            # The depth frames' masks: the refined ones with the stereo, else the pose
            # stage's again (a previous run with the stereo may have replaced them).
            if (folder / "masks").is_dir():
                shutil.copytree(folder / "masks", tmp / "masks")
            write_refined_masks(tmp, pre, frame_indices, static_prob, cfg.static_threshold)
            bar.update()
            n_tri = 0
            if cfg.mesh:
                mesh = tsdf_mesh(depth, small, c2w, Kd, static & (unc <= cfg.fusion.max_uncertainty),
                                 cfg.fusion)
                n_tri = len(mesh.triangles)
                for fmt in cfg.mesh_formats:
                    write_mesh(tmp / f"mesh.{fmt}", mesh)
            bar.update()
            if cfg.exports:
                for nm, img in zip(names, rgb):
                    with atomic_path(tmp / "images" / f"{nm}.jpg") as p:
                        if not cv2.imwrite(str(p), img[..., ::-1]):
                            raise OSError(f"OpenCV could not write {p}")
            size = tuple(int(s) for s in pose.image_size)
            if "colmap" in cfg.exports:
                write_colmap_text(tmp / "sparse" / "0", c2w, pose.intrinsics, size,
                                  [f"{nm}.jpg" for nm in names], cloud)
            if "exr" in cfg.exports:
                for nm, d in zip(names, depth):
                    write_depth_exr(tmp / "depth_exr" / f"{nm}.exr", d)
            if "nerfstudio" in cfg.exports:
                write_transforms_json(tmp / "transforms.json", c2w, pose.intrinsics, size,
                                      [f"images/{nm}.jpg" for nm in names],
                                      [f"depth/{nm}.png" for nm in names])
            bar.update()
            if cfg.preview:
                write_preview_video(tmp / "preview.mp4", small, depth, ~static)
            bar.update()
        summary = {
            "frames": n, "every": cfg.every, "pose_frames": len(pose.frame_indices),
            "depth_size": [hd, wd], "intrinsics_depth": Kd.tolist(),
            "init": "depth prior" if depth_prior is not None else (
                "multi-view stereo" if mvs is not None else "BA keyframe disparity"),
            "depth_prior": None if depth_prior is None else str(depth_prior),
            "prior_scale_to_poses": prior_scale, "points": len(cloud), "mesh_triangles": n_tri,
            "depth_png_out_of_range": int(over), "cvd": res.stats,
            "mvs": None if mvs is None else mvs.result.stats,
            "timings_s": {"read": t_read, "cvd": res.stats["total_s"],
                          "mvs": None if mvs is None else mvs.result.stats["mvs_s"],
                          "fusion_export": time.perf_counter() - t1,
                          "total": time.perf_counter() - t0},
            "config": asdict(cfg),
        }
        atomic_write_text(tmp / "depth_run.json", json.dumps(summary, indent=2, default=str))
        _move_into(tmp, folder)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return summary


# ----------------------------------------------------------------------------- both stages
@dataclass
class VideoDepthConfig:
    """Settings of :func:`run_video_depth`: the pose stage's and the depth stage's."""

    pose: PoseConfig = field(default_factory=PoseConfig)
    depth: DepthStageConfig = field(default_factory=DepthStageConfig)


def run_video_depth(frames, intrinsics, out_dir: str | Path, *, timestamps=None, distortion=None,
                    config: VideoDepthConfig | dict | None = None, overwrite: bool = False,
                    depth_prior: str | Path | None = None, depth_scale: float | None = None,
                    progress: bool = True, command: list[str] | None = None) -> Path:
    """Pose stage, then depth stage, into one folder: what ``wp-depth VIDEO`` runs, with the
    pipeline signature of ``wp-eval`` (:mod:`eval.runner`). Both stages write into a
    temporary folder that replaces ``out_dir`` only when both are done, so a failure in the
    depth stage loses no earlier result.

    Args:
        frames: a video / image-folder / TUM-folder path, a frame source, or RGB uint8 images
            ``[H, W, 3]`` (an array, a list or any iterable; read into memory, since the
            depth stage reads the frames a second time).
        intrinsics, timestamps, distortion, depth_prior, depth_scale: as for
            :func:`wildpose.pipeline.run_pose`.
        config: a :class:`VideoDepthConfig`, or a mapping ``{"pose": {...}, "depth": {...}}``
            of their fields (``wp-eval --config``).
        command: the command line, for run.json.
    Returns:
        ``out_dir``.
    """
    cfg = config_from_mapping(VideoDepthConfig, config)
    if not isinstance(frames, (str, Path, FrameSource, np.ndarray)):
        frames = np.stack(list(frames)) if frames is not None else frames
    source_path = frames.path if isinstance(frames, FrameSource) else (
        frames if isinstance(frames, (str, Path)) else None)
    output = OutputFolder(out_dir, overwrite=overwrite, marker="run.json",
                          inputs=[source_path, depth_prior])
    with output as tmp:
        # run_pose builds its folder beside tmp and renames it onto tmp (empty until then).
        run_pose(frames, intrinsics, tmp, timestamps=timestamps, distortion=distortion,
                 config=cfg.pose, overwrite=True, depth_prior=depth_prior,
                 depth_scale=depth_scale, progress=progress, command=command)
        arrays = frames if isinstance(frames, np.ndarray) else None  # paths and sources: re-read
        run_depth(tmp, arrays, depth_prior=depth_prior, depth_scale=depth_scale,
                  config=cfg.depth, overwrite=True, progress=progress)
    return output.path
