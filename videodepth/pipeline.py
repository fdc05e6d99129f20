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
upscaled a small input (:func:`videodepth.inputs.depth_stage_frames`); the optimiser works at half of that.

Initial disparity: a depth prior from files when given (its scale aligned to the poses by
the median ratio against the BA disparities of the keyframes, static pixels only: the poses
define the scale); else multi-view stereo from all tracked frames (``init="mvs"``,
:mod:`videodepth.mvs_stage`), which also weights the prior per pixel and refines the motion
masks; or (``init="ba"``) the BA disparity of each frame's nearest keyframe, splatted into
the frame with the poses (z-buffered) and hole-filled from the nearest splatted pixel.
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

from wildpose.errors import InputError, MissingInputError, OutputExistsError
from wildpose.io.atomic import atomic_path, atomic_write_text
from wildpose.io.config import config_from_mapping
from wildpose.io.folders import FolderUpdate, OutputFolder
from wildpose.io.frames import FrameSource
from wildpose.io.intrinsics import intrinsics_for_size
from wildpose.io.report import write_report
from wildpose.pipeline import PoseConfig, run_pose
from wildpose.runtime import progress_bar

from .colmap import write_colmap
from .cvd import CVDConfig, depth_windows, optimize_depth
from .export import (
    openexr,
    preview_fps,
    write_depth_exr,
    write_depth_npz,
    write_depth_png,
    write_mesh,
    write_ply_points,
    write_preview_video,
    write_transforms_json,
)
from .fusion import FusionConfig, fuse_points, tsdf_mesh
from .inputs import (
    depth_stage_frames,
    prior_disparity_maps,
    propagate_keyframe_disparity,
    read_frames,
)
from .mvs_stage import MVSStageConfig, fusion_uncertainty, mvs_start, write_mvs_npz, write_refined_masks
from .options import (
    DEFAULT_COLMAP_POINTS,
    DEFAULT_DEPTH_INIT,
    DEFAULT_DEPTH_RESOLUTION,
    DEPTH_INITS,
    DEPTH_RESOLUTIONS,
    EXPORTS,
    MESH_FORMATS,
)
from .upsample import DepthResampler

log = logging.getLogger(__name__)

__all__ = ["DepthStageConfig", "VideoDepthConfig", "run_depth", "run_video_depth", "DEPTH_OUTPUTS"]

# Everything the depth stage adds to a pose folder (files and folders).
DEPTH_OUTPUTS = ("depth.npz", "depth", "points.ply", "mesh.ply", "mesh.obj", "mesh.glb",
                 "sparse", "images", "transforms.json", "nerfstudio_depth", "depth_exr", "preview.mp4",
                 "depth_run.json", "mvs.npz")


@dataclass
class DepthStageConfig:
    """Settings of :func:`run_depth`.

    Attributes:
        cvd: the optimiser (:class:`~videodepth.cvd.CVDConfig`).
        fusion: point cloud and mesh (:class:`~videodepth.fusion.FusionConfig`).
        mesh: fuse a TSDF mesh (needs Open3D).
        mesh_formats: any of ``ply``, ``obj``, ``glb``.
        exports: any of ``colmap`` (``sparse/0`` binary and text, with tracks, +
            ``images/``), ``nerfstudio`` (``transforms.json`` + ``images/``, with depth at
            the images' resolution), ``exr`` (``depth_exr/``, float32 depth; needs the
            ``OpenEXR`` package).
        resolution: resolution of ``depth.npz`` and the depth images
            (:mod:`videodepth.upsample`): ``half`` (the optimiser's, half the working
            one), ``working`` or ``input``; fusion always uses the optimiser's maps.
        colmap_points: the COLMAP model keeps at most this many of the fused points, those
            seen by the most frames first.
        preview: write ``preview.mp4``.
        static_threshold: a pixel is static where the pose stage's static probability
            (upsampled) exceeds this.
        every: depth for every ``every``-th frame of the pose folder only (positions 0,
            every, 2 every, ...). Tracking all frames and computing depth for a subset
            gives the subset better poses than tracking the subset alone: small baselines
            are what the tracker needs.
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
    resolution: str = DEFAULT_DEPTH_RESOLUTION
    colmap_points: int = DEFAULT_COLMAP_POINTS
    init: str = DEFAULT_DEPTH_INIT
    mvs: MVSStageConfig = field(default_factory=MVSStageConfig)

    def __post_init__(self) -> None:
        if self.init not in DEPTH_INITS:
            raise InputError(f"init (--init) must be one of {list(DEPTH_INITS)}, got {self.init!r}")
        if int(self.every) != self.every or self.every < 1:
            raise InputError(f"every (--depth-every) must be a positive integer, got {self.every}")
        bad = [e for e in self.exports if e not in EXPORTS]
        if bad:
            raise InputError(f"unknown export(s) {bad}; choose from {list(EXPORTS)}")
        if "exr" in self.exports:
            openexr()  # a missing package is reported before any work, not at the end
        if self.resolution not in DEPTH_RESOLUTIONS:
            raise InputError(f"unknown depth resolution {self.resolution!r}; choose from {list(DEPTH_RESOLUTIONS)}")
        if int(self.colmap_points) != self.colmap_points or self.colmap_points < 1:
            raise InputError(f"colmap_points (--colmap-points) must be a positive integer, got {self.colmap_points}")
        bad = [m for m in self.mesh_formats if m not in MESH_FORMATS]
        if bad:
            raise InputError(f"unknown mesh format(s) {bad}; choose from {list(MESH_FORMATS)}")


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
    rgb = read_frames(pose, frames, pre, sel)
    n = len(rgb)
    h8, w8 = pose.static_prob.shape[1:]
    K8 = intrinsics_for_size(pose.intrinsics, pose.image_size, (h8, w8))
    ba_init = propagate_keyframe_disparity(pose.keyframe_disps, pose.keyframe_indices, pose.c2w,
                                           K8, positions=sel)
    prior_scale = None
    init = ba_init
    if depth_prior is not None:
        init, prior_scale = prior_disparity_maps(depth_prior, depth_scale, pose, pre, ba_init, sel)
    c2w, static_prob, frame_indices = pose.c2w[sel], pose.static_prob[sel], pose.frame_indices[sel]
    t_read = time.perf_counter() - t0
    mvs = None
    if depth_prior is None and cfg.init == "mvs":
        with progress_bar(progress, n, "multi-view stereo", unit="frame") as bar:
            mvs = mvs_start(pose, lambda p: read_frames(pose, frames, pre, p),
                            lambda f: depth_stage_frames(f, pose.intrinsics, pre), sel, rgb, ba_init,
                            cfg.mvs, bar.update)
        init, static_prob = mvs.result.disparity, mvs.result.static_prob

    total = cfg.cvd.stage1_iters + cfg.cvd.stage2_iters
    with progress_bar(progress, total * len(depth_windows(n, cfg.cvd.window, cfg.cvd.overlap)),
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
    out = DepthResampler(pre, (hd, wd), Kd, cfg.resolution)
    depth_out = np.stack([out.depth(d) for d in depth])

    t1 = time.perf_counter()
    summary: dict = {}
    with FolderUpdate(folder, DEPTH_OUTPUTS, prefix=".depth-partial-") as tmp:
        with progress_bar(progress, 4, "fusion and export") as bar:
            init_out = np.stack([out.depth(d) for d in res.init_depth]) if cfg.save_init else None
            write_depth_npz(tmp / "depth.npz", depth_out, np.stack([out.smooth(u) for u in unc]),
                            frame_indices, out.intrinsics, init_out)
            over = sum(write_depth_png(tmp / "depth" / f"{nm}.png", d) for nm, d in zip(names, depth_out))
            if over:
                log.warning("%d depth pixels lie beyond the 16-bit PNGs' range (65535 / 5000 = "
                            "13.1 m) and are 0 there; depth.npz holds them", over)
            cloud = fuse_points(depth, small, c2w, Kd, static, unc, cfg.fusion, tracks="colmap" in cfg.exports)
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
                write_colmap(tmp / "sparse" / "0", c2w, pose.intrinsics, size, [f"{nm}.jpg" for nm in names],
                             cloud, depth_size=(hd, wd), max_points=cfg.colmap_points)
            if "exr" in cfg.exports:
                for nm, d in zip(names, depth_out):
                    write_depth_exr(tmp / "depth_exr" / f"{nm}.exr", d)
            if "nerfstudio" in cfg.exports:
                sub = "depth"  # nerfstudio wants depth of the images' (working) size
                if out.size != size:
                    sub, ns = "nerfstudio_depth", DepthResampler(pre, (hd, wd), Kd, "working")
                    for nm, d in zip(names, depth):
                        write_depth_png(tmp / sub / f"{nm}.png", ns.depth(d))
                write_transforms_json(tmp / "transforms.json", c2w, pose.intrinsics, size,
                                      [f"images/{nm}.jpg" for nm in names],
                                      [f"{sub}/{nm}.png" for nm in names])
            bar.update()
            if cfg.preview:
                write_preview_video(tmp / "preview.mp4", small, depth, ~static,
                                    fps=preview_fps(pose.timestamps[sel], pose.run_info))
            bar.update()
        summary = {
            "frames": n, "every": cfg.every, "pose_frames": len(pose.frame_indices),
            "depth_size": [hd, wd], "intrinsics_depth": Kd.tolist(), "depth_resolution": cfg.resolution,
            "output_depth_size": list(out.size), "intrinsics_output": out.intrinsics.tolist(),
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
        write_report(folder, depth_dir=tmp)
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

    A path or frame source is decoded once per stage, and once more by the pose stage's
    filler, which streams the frames a second time so that the pose stage's memory does not
    grow with the video; images given as arrays are never decoded.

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
