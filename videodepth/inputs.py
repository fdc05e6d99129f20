"""The depth stage's inputs from a pose folder: the frames it was tracked on, the BA's
keyframe disparity propagated to every depth frame, and a depth prior's disparity."""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
from scipy import ndimage

from wildpose.errors import InputError, MissingInputError
from wildpose.io.intrinsics import intrinsics_for_size

from .cvd import align_prior_scale

log = logging.getLogger(__name__)

__all__ = ["propagate_keyframe_disparity", "recorded_source", "read_frames", "depth_stage_frames",
           "prior_disparity_maps"]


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


def read_frames(pose, frames, pre, positions: np.ndarray) -> np.ndarray:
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
    return frames, intrinsics_for_size(intrinsics, (h, w), size)


def prior_disparity_maps(folder, scale, pose, pre, ba_init: np.ndarray, positions: np.ndarray
                     ) -> tuple[np.ndarray, float]:
    """Depth prior files -> disparity [M, h, w] of the frames at ``positions`` (``ba_init``:
    theirs) in the poses' scale, and the scale used (from the keyframes)."""
    from wildpose.io.depth_prior import FileDepthPrior

    needed = pose.frame_indices[np.union1d(pose.keyframe_indices, positions)]
    source = recorded_source(pose, required=False)  # a TUM prior is matched by its timestamps
    prior = FileDepthPrior(folder, pre, source=source, scale=scale, frames=needed)

    def disparity(position: int) -> np.ndarray:
        f = int(pose.frame_indices[position])
        d = prior.depth_map(f)
        if d is None:
            raise InputError(f"depth prior folder {folder} has no map for frame {f}")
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


