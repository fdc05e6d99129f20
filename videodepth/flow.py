"""Optical-flow pairs for consistent video depth, with forward-backward and patch-correlation
validity.

Flow convention (docs/conventions.md): a flow from frame i to frame j is ``[H, W, 2]`` (du, dv)
with ``p_j = p_i + flow(p_i)``. Pairs are ``(i, i + s)`` for the step sizes of
:class:`FlowConfig`; both directions are computed, because the forward-backward check needs
them and because the depth optimiser uses each direction as a constraint on its source frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np

from wildpose.errors import InputError
from wildpose.frontend.dis import create_dis, dis_flow
from wildpose.frontend.features import grey_u8
from wildpose.geometry.projective import pixel_grid

from .cvd_config import FlowConfig

__all__ = ["FlowProvider", "DISFlow", "FlowConfig", "StepFlows", "fb_valid", "patch_zncc",
           "geometric_flow", "compute_step_flows"]


class FlowProvider(Protocol):
    """Maps two RGB frames ``[H, W, 3]`` uint8 to a flow ``[H, W, 2]`` float32 (i -> j).

    ``init`` (optional, ``[H, W, 2]``) is a guess of the flow, e.g. induced by known poses
    and an initial depth; a provider may refine it or ignore it.
    """

    def __call__(self, img_i: np.ndarray, img_j: np.ndarray,
                 init: np.ndarray | None = None) -> np.ndarray: ...


class DISFlow:
    """OpenCV DIS optical flow (weight free, CPU) as a :class:`FlowProvider`.

    With an initial flow f0, DIS (:func:`wildpose.frontend.dis.dis_flow`) finds the
    residual r from frame i to frame j warped by f0 (``j'(p) = j(p + f0(p))``), and the flow
    is ``r(p) + f0(p + r(p))``: large camera motions that DIS alone misses become small
    residuals. This is deliberate rather than passing f0 to DIS as its initial flow: the
    residual form gives lower endpoint errors, and a guide that is wrong in one region
    disturbs the flow around that region less.

    Args:
        preset: ``"ultrafast"``, ``"fast"`` or ``"medium"`` (default; the best quality of the three).
    """

    def __init__(self, preset: str = "medium") -> None:
        self._dis = create_dis(preset)

    def __call__(self, img_i: np.ndarray, img_j: np.ndarray,
                 init: np.ndarray | None = None) -> np.ndarray:
        gi, gj = grey_u8(img_i), grey_u8(img_j)
        if init is None:
            return dis_flow(self._dis, gi, gj, None).astype(np.float32, copy=False)
        init = init.astype(np.float32, copy=False)
        grid = pixel_grid(*gi.shape).numpy()
        res = dis_flow(self._dis, gi, _sample_bilinear(gj, grid + init), None)
        return (res + _sample_bilinear(init, grid + res)).astype(np.float32, copy=False)


@dataclass
class StepFlows:
    """Flows of all pairs with one step size s over a stack of N frames.

    Attributes:
        step: s.
        fwd, bwd: ``[N - s, h, w, 2]`` float32 flows i -> i + s and i + s -> i (row k holds the
            pair (k, k + s)), so that pairs are shifted slices of the frame stack.
        fwd_valid, bwd_valid: ``[N - s, h, w]`` bool validity of each (forward-backward and
            patch-correlation checks).
    """

    step: int
    fwd: np.ndarray
    bwd: np.ndarray
    fwd_valid: np.ndarray
    bwd_valid: np.ndarray


def _sample_bilinear(img: np.ndarray, coords: np.ndarray) -> np.ndarray:
    # img [h, w, C], coords [h, w, 2] (u, v); border-replicated bilinear lookup.
    return cv2.remap(img, coords[..., 0], coords[..., 1], cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE)


def fb_valid(fwd: np.ndarray, bwd: np.ndarray, thresh: float = 1.0) -> np.ndarray:
    """Forward-backward consistency of one flow pair.

    Args:
        fwd: ``[h, w, 2]`` flow i -> j; bwd: ``[h, w, 2]`` flow j -> i.
        thresh: pixels.
    Returns:
        ``[h, w]`` bool: the target ``p + fwd(p)`` lies inside frame j and
        ``|fwd(p) + bwd(p + fwd(p))| < thresh``.
    """
    h, w = fwd.shape[:2]
    target = pixel_grid(h, w).numpy() + fwd
    tu, tv = target[..., 0], target[..., 1]
    back = _sample_bilinear(bwd, target)
    err = np.linalg.norm(fwd + back, axis=-1)
    inside = (tu >= 0) & (tu <= w - 1) & (tv >= 0) & (tv <= h - 1)
    return inside & (err < thresh)


def patch_zncc(gray_i: np.ndarray, gray_j: np.ndarray, flow: np.ndarray, patch: int = 7) -> np.ndarray:
    """Zero-normalised cross-correlation of the patches that a flow puts in correspondence.

    Args:
        gray_i, gray_j: ``[h, w]`` float32 grey images; flow: ``[h, w, 2]`` i -> j.
        patch: odd patch size.
    Returns:
        ``[h, w]`` float32 in [-1, 1]: the correlation of frame i's patch around p with frame
        j warped by the flow (``j(q + flow(q))`` for q in the patch); -1 where a patch is flat.
    """
    warped = _sample_bilinear(gray_j, pixel_grid(*gray_i.shape).numpy() + flow)

    def box(x: np.ndarray) -> np.ndarray:
        return cv2.boxFilter(x, -1, (patch, patch), borderType=cv2.BORDER_REFLECT)

    mi, mj = box(gray_i), box(warped)
    var = (box(gray_i * gray_i) - mi * mi) * (box(warped * warped) - mj * mj)
    cov = box(gray_i * warped) - mi * mj
    flat = var < 1e-12
    return np.where(flat, -1.0, cov / np.sqrt(np.where(flat, 1.0, var))).astype(np.float32)


def geometric_flow(disp: np.ndarray, T_ji: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
    """Flow ``[h, w, 2]`` that camera motion induces on frame i.

    Args:
        disp: ``[h, w]`` disparity of frame i (> 0) in the poses' unit.
        T_ji: ``[4, 4]`` transform from camera i to camera j (``w2c_j @ c2w_i``).
        intrinsics: ``[4]`` of the ``h x w`` maps.
    """
    fx, fy, cx, cy = intrinsics
    grid = pixel_grid(*disp.shape).numpy()
    ray = np.stack([(grid[..., 0] - cx) / fx, (grid[..., 1] - cy) / fy,
                    np.ones(disp.shape, np.float32)], -1)
    pts = ray @ T_ji[:3, :3].T.astype(np.float32) + T_ji[:3, 3].astype(np.float32) * disp[..., None]
    z = np.maximum(pts[..., 2], 1e-6)
    proj = np.stack([fx * pts[..., 0] / z + cx, fy * pts[..., 1] / z + cy], -1)
    return (proj - grid).astype(np.float32)


def compute_step_flows(frames: np.ndarray, provider: FlowProvider, config: FlowConfig,
                       guide: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
                       progress=None) -> list[StepFlows]:
    """Flows of every pair (i, i + s), both directions, for each step s shorter than the clip.

    Args:
        frames: ``[N, h, w, 3]`` uint8 RGB at the flow resolution.
        provider: flow function (default choice: :class:`DISFlow`).
        config: step sizes and validity thresholds.
        guide: optional ``(disp [N, h, w], c2w [N, 4, 4], intrinsics [4])``: the flow that
            these induce (:func:`geometric_flow`) is given to the provider as its initial flow.
        progress: optional callable ``progress(n_done_pairs)`` for progress bars.
    Returns:
        one :class:`StepFlows` per usable step (steps >= N are dropped).
    """
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise InputError(f"flow frames must be [N, h, w, 3] uint8, got {frames.shape} {frames.dtype}")
    n = frames.shape[0]
    gray = [grey_u8(f).astype(np.float32) / 255.0 for f in frames]
    if guide is not None:
        disp, c2w, K = guide
        w2c = np.linalg.inv(c2w)

    def flow(i: int, j: int) -> np.ndarray:
        init = None if guide is None else geometric_flow(disp[i], w2c[j] @ c2w[i], K)
        return provider(frames[i], frames[j], init)

    def valid(i: int, j: int, f_ij: np.ndarray, f_ji: np.ndarray) -> np.ndarray:
        ok = fb_valid(f_ij, f_ji, config.fb_thresh)
        if config.min_zncc > -1:
            ok &= patch_zncc(gray[i], gray[j], f_ij, config.zncc_patch) >= config.min_zncc
        return ok

    out = []
    for s in (s for s in config.steps if s < n):
        fwd = np.stack([flow(k, k + s) for k in range(n - s)])
        bwd = np.stack([flow(k + s, k) for k in range(n - s)])
        fv = np.stack([valid(k, k + s, f, b) for k, (f, b) in enumerate(zip(fwd, bwd))])
        bv = np.stack([valid(k + s, k, b, f) for k, (f, b) in enumerate(zip(fwd, bwd))])
        out.append(StepFlows(s, fwd, bwd, fv, bv))
        if progress is not None:
            progress(2 * (n - s))
    return out

