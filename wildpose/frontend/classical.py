"""Weight-free implementations of the learned contracts.

- :class:`DISFlowOperator`: OpenCV DIS optical flow at half working resolution (full for a
  camera that travels forward, by default), initialised from the geometry-induced flow,
  with forward-backward and photometric confidence, pooled to 1/8 resolution. It is
  recomputed when the induced flow has moved away from the flow it was initialised with,
  so it follows the BA like the learned operator's iterations do.
- :class:`ResidualMotionMasker`: a pixel is dynamic for edge (i, j) when the observed flow
  disagrees with the rigid flow of the current poses and disparities (optionally of the
  disparity that best fits its flows on all edges from frame i), by much more than the edge's robust residual scale;
  spatially smoothed, re-estimated at every BA iteration. The BA drops every flagged cell;
  the outputs (per-frame static probability) lift the flagged cells that have no texture,
  whose flow is a guess rather than evidence of motion.
"""

from __future__ import annotations

import dataclasses
import functools
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from ..contracts import EdgeUpdate, Features, MotionMasker, RigidGeometry, UpdateOperator
from ..geometry.projective import pixel_grid
from .dis import check_preset, create_dis, dis_flow, flow_magnitude
from .features import MAP_FACTOR, grey

__all__ = ["DISConfig", "DISFlowOperator", "MaskConfig", "ResidualMotionMasker", "cell_texture",
           "match_exposure", "refit_disparity"]

@dataclass
class DISConfig:
    """Settings of :class:`DISFlowOperator`."""

    preset: str = "medium"
    """OpenCV DIS preset: ultrafast, fast or medium."""
    downsample: int = 2
    """DIS runs at working resolution / downsample (1, 2 or 4)."""
    forward_downsample: int | None = 1
    """``downsample`` for a camera that travels along its optical axis (None: keep it;
    :meth:`DISFlowOperator.for_forward_motion`): full resolution, at about half the speed.
    Under forward motion the parallax is small near the direction of travel, and that
    is where the depth, and so the scale, is decided."""
    fb_sigma: float = 1.0
    """Forward-backward error (px of the DIS resolution) at which confidence falls to exp(-1)."""
    photo_sigma: float = 0.08
    """Photometric error (intensity in [0, 1]) at which confidence falls to exp(-1)."""
    refresh_px: float = 1.5
    """Recompute an edge's flow when the induced coordinates moved this far (1/8 px, mean)
    from those its flow was initialised with."""
    anchored_keep: float = 0.9
    """On an anchored edge (:meth:`DISFlowOperator.anchor`), a recomputed flow replaces the
    current one only if its mean confidence reaches this fraction of the current one's
    (other edges always take the recomputed flow: they must follow the geometry)."""
    damping: float = 1e-3
    """Constant disparity damping eta."""
    workers: int = 2
    """Edges whose flows are computed concurrently (one DIS instance per thread; OpenCV
    releases the GIL, so two cores compute two pairs at once)."""
    match_exposure: bool = False
    """Give DIS each pair's second image at the first one's exposure (:func:`match_exposure`);
    the confidence keeps the raw images. For cameras that change their exposure from frame
    to frame; off by default, because where the exposure is constant the gain estimated
    from a roughly aligned pair only adds error."""

    def at_downsample(self, downsample: int) -> "DISConfig":
        """These settings with DIS at working resolution / ``downsample``; ``fb_sigma``, in
        pixels of the DIS resolution, keeps its size in working pixels."""
        return dataclasses.replace(self, downsample=downsample,
                                   fb_sigma=self.fb_sigma * self.downsample / downsample)


def _gray(image: Tensor, factor: int) -> np.ndarray:
    """[3, H, W] float in [0, 1] -> [H/factor, W/factor] uint8 grey (area averaged)."""
    g = F.avg_pool2d(grey(image)[None, None], factor)[0, 0]
    return (g.clamp(0, 1) * 255 + 0.5).to(torch.uint8).cpu().numpy()


def match_exposure(src: np.ndarray, dst: np.ndarray, flow: np.ndarray) -> np.ndarray:
    """``dst`` (uint8 [H, W]) with the gain and bias that give it ``src``'s mean and standard
    deviation over the pixels of ``src`` that ``flow`` ([H, W, 2], src -> dst, in pixels)
    maps into it; ``dst`` itself when that is under 5 % of the image.

    Moments rather than a regression, because ``flow`` is the geometry's start, only roughly
    aligned: a misaligned pair keeps its grey-level distribution but loses its correlation.
    """
    gx, gy = _pixel_maps(*src.shape)
    warped = cv2.remap(dst.astype(np.float32), gx + flow[..., 0], gy + flow[..., 1], cv2.INTER_LINEAR,
                       borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)
    seen = np.isfinite(warped)
    if seen.sum() < 0.05 * seen.size:
        return dst
    a, b = src[seen].astype(np.float32), warped[seen]
    gain = a.std() / max(b.std(), 1e-3)
    bias = a.mean() - gain * b.mean()
    return np.clip(gain * dst.astype(np.float32) + bias + 0.5, 0, 255).astype(np.uint8)


@functools.lru_cache(maxsize=8)
def _pixel_maps(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """x and y coordinates [h, w] float32 of every pixel (read-only, shared)."""
    grid = pixel_grid(h, w).numpy()
    gx, gy = np.ascontiguousarray(grid[..., 0]), np.ascontiguousarray(grid[..., 1])
    gx.flags.writeable = gy.flags.writeable = False
    return gx, gy


class DISFlowOperator(UpdateOperator):
    """DIS flow refined from the induced flow; targets and confidence at 1/8 resolution."""

    def __init__(self, config: DISConfig | None = None):
        self.cfg = config or DISConfig()
        check_preset(self.cfg.preset)
        for name in ("downsample", "forward_downsample"):
            value = getattr(self.cfg, name)
            if value not in (1, 2, 4) and not (name == "forward_downsample" and value is None):
                raise ValueError(f"DISConfig.{name} must be 1, 2 or 4, got {value}")
        if self.cfg.workers < 1:
            raise ValueError(f"DISConfig.workers must be at least 1, got {self.cfg.workers}")
        self._local = threading.local()
        self._executor = ThreadPoolExecutor(self.cfg.workers) if self.cfg.workers > 1 else None
        self._pool = 8 // self.cfg.downsample  # flow pixels per 1/8-res cell

    def _dis(self):
        """This thread's DIS instance (they keep per-call state, so threads cannot share one)."""
        if not hasattr(self._local, "dis"):
            self._local.dis = create_dis(self.cfg.preset)
        return self._local.dis

    def for_forward_motion(self) -> bool:
        """DIS at ``forward_downsample`` from now on; True when that changed it."""
        d = self.cfg.forward_downsample
        if d is None or d == self.cfg.downsample:
            return False
        self.cfg = self.cfg.at_downsample(d)
        self._pool = 8 // d
        return True

    def encode(self, image: Tensor) -> Features:
        return {"gray": torch.from_numpy(_gray(image, self.cfg.downsample))}
    # The tracker adds "frame_index" (a 0-d long tensor) to every frame's features.

    def init_edges(self, frames_i: Features, frames_j: Features) -> Features:
        # Flows are computed lazily by the first update, initialised from the induced flow.
        e = frames_i["gray"].shape[0]
        hg, wg = frames_i["gray"].shape[1:]
        p = self._pool
        empty = torch.zeros(e, hg // p, wg // p, 2)
        return {"target": empty, "weight": empty.clone(), "init": empty.clone(),
                "computed": torch.zeros(e, dtype=torch.bool),
                "anchored": torch.zeros(e, dtype=torch.bool)}

    def anchor(self, state: Features, which: Tensor) -> Features:
        return {**state, "anchored": state["anchored"] | which}

    def update(self, frames_i: Features, frames_j: Features, state: Features, coords: Tensor,
               valid: Tensor) -> tuple[EdgeUpdate, Features]:
        c = coords.detach().cpu().float()
        v = valid.cpu()
        drift = ((c - state["init"]).norm(dim=-1) * v).sum((1, 2)) / v.sum((1, 2)).clamp(min=1)
        stale = torch.nonzero(~state["computed"] | (drift > self.cfg.refresh_px)).flatten()
        if stale.numel():
            state = self._compute(frames_i, frames_j, c, stale, state)
        dev, dt = coords.device, coords.dtype
        upd = EdgeUpdate(target=state["target"].to(dev, dt), weight=state["weight"].to(dev, dt),
                         damping=torch.full(coords.shape[:3], self.cfg.damping, device=dev, dtype=dt))
        return upd, state

    def _compute(self, frames_i, frames_j, coords8: Tensor, which: Tensor, state: Features) -> Features:
        """DIS flows for edges ``which`` initialised from coords8 [E, h, w, 2] (1/8 px).

        An edge and its reverse share their two flows (each one's forward flow is the
        other's backward flow), so a pair costs two DIS calls, not four.
        """
        state = {k: v.clone() for k, v in state.items()}
        h, w = coords8.shape[1:3]
        grid8 = pixel_grid(h, w)
        fid_i = frames_i["frame_index"].tolist()
        fid_j = frames_j["frame_index"].tolist()
        todo = which.tolist()
        position = {(fid_i[e], fid_j[e]): e for e in todo}
        done: set[int] = set()

        def dis_init(e):
            flow8 = coords8[e] - grid8
            up = F.interpolate(flow8.permute(2, 0, 1)[None], scale_factor=self._pool,
                               mode="bilinear", align_corners=False)[0].permute(1, 2, 0)
            return (self._pool * up).numpy()

        def store(e, fwd, conf):
            p = self._pool
            c8 = F.avg_pool2d(torch.from_numpy(conf)[None, None], p)[0, 0]
            if state["anchored"][e] and float(c8.mean()) < self.cfg.anchored_keep * float(
                    state["weight"][e, ..., 0].mean()):
                state["init"][e] = coords8[e]  # tried from here: next when it moves again
                return
            f8 = F.avg_pool2d(torch.from_numpy(fwd).permute(2, 0, 1)[None], p)[0].permute(1, 2, 0) / p
            state["target"][e] = grid8 + f8
            state["weight"][e] = c8[..., None].expand(h, w, 2)
            state["init"][e] = coords8[e]
            state["computed"][e] = True

        # Pairs: each edge once, with its reverse edge (if also stale) sharing its flows.
        pairs = []
        for e in todo:
            rev = position.get((fid_j[e], fid_i[e]))
            if e not in done:
                pairs.append((e, rev))
                done.add(e)
                if rev is not None:
                    done.add(rev)

        gray_i, gray_j = frames_i["gray"], frames_j["gray"]  # stacked once, before the threads

        def flows(pair):
            e, rev = pair
            src, dst = gray_i[e].numpy(), gray_j[e].numpy()
            init = dis_init(e)
            seen = match_exposure(src, dst, init) if self.cfg.match_exposure else dst
            fwd = dis_flow(self._dis(), src, seen, init)
            bwd = dis_flow(self._dis(), seen, src, dis_init(rev) if rev is not None else -fwd)
            conf_rev = self._confidence(dst, src, bwd, fwd) if rev is not None else None
            return fwd, self._confidence(src, dst, fwd, bwd), bwd, conf_rev

        run = self._executor.map if self._executor is not None and len(pairs) > 1 else map
        for (e, rev), (fwd, conf, bwd, conf_rev) in zip(pairs, run(flows, pairs)):
            store(e, fwd, conf)
            if rev is not None:
                store(rev, bwd, conf_rev)
        return state

    def _confidence(self, src, dst, fwd, bwd) -> np.ndarray:
        """Per DIS-resolution pixel confidence in [0, 1] from forward-backward and photometric
        consistency; 0 where the flow leaves the image."""
        gx, gy = _pixel_maps(*fwd.shape[:2])
        mx, my = gx + fwd[..., 0], gy + fwd[..., 1]
        at = dict(interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)
        fb = flow_magnitude(fwd + cv2.remap(bwd, mx, my, **at))
        warped = cv2.remap(dst.astype(np.float32) / 255, mx, my, **at)
        photo = np.abs(src.astype(np.float32) / 255 - warped)
        conf = np.exp(-(fb / self.cfg.fb_sigma) ** 2 - (photo / self.cfg.photo_sigma) ** 2)
        return np.nan_to_num(conf, nan=0.0).astype(np.float32)


@dataclass
class MaskConfig:
    """Settings of :class:`ResidualMotionMasker`."""

    k_sigma: float = 2.0
    """A residual of k_sigma robust standard deviations is half-way between static and moving."""
    min_threshold: float = 0.3
    """Floor of that half-way residual (1/8 px), so converged static edges are not split
    by flow noise."""
    sharpness: float = 4.0
    """Exponent of the soft threshold M = 1 / (1 + (r / tau)^sharpness)."""
    min_confidence: float = 0.3
    """Pixels below this flow confidence do not enter the residual scale estimate."""
    refit_depth: bool = False
    """Judge each pixel against the rigid flow of the disparity that best explains its flows
    on all edges leaving its frame (one Gauss-Newton step from the current disparity, poses
    fixed, disparity kept non-negative) rather than against the current disparity: a static
    pixel that the masks kept out of the BA has a stale disparity, which would keep it
    flagged; a moving one has no single depth that fits all its flows."""
    refit_damping: float = 1e-2
    """Damping of that step ((1/8 px per unit disparity)^2): a pixel without parallax keeps
    its disparity."""
    texture_scale: float = 0.0
    """Grey gradient (intensity per working pixel) in a 1/8-res cell's weakest direction at
    which a flagged cell counts half as moving in :meth:`ResidualMotionMasker.moving`: in a
    cell without texture in some direction, DIS's flow along it is a guess (the aperture
    problem), so its residual is no evidence of motion. 0 = no texture test (the default:
    it also lifts the flat faces of moving objects)."""
    texture_window: int = 3
    """Odd width (cells) of the neighbourhood whose strongest texture counts for a cell: the
    flat inside of a textured object is found from its borders, a blank wall is not."""


class ResidualMotionMasker(MotionMasker):
    """Motion mask from the disagreement of observed and rigid flow (1 = static).

    Per-frame features: ``texture`` [h, w], the grey gradient in each 1/8-res cell's weakest
    direction (square root of the structure tensor's smaller eigenvalue)."""

    def __init__(self, config: MaskConfig | None = None):
        self.cfg = config or MaskConfig()

    @property
    def uses_geometry(self) -> bool:
        return self.cfg.refit_depth

    def encode(self, image: Tensor) -> Features:
        return {"texture": cell_texture(image)}

    def mask(self, frames_i: Features, frames_j: Features, state: Features, update: EdgeUpdate,
             coords: Tensor, valid: Tensor, geometry: RigidGeometry | None = None) -> Tensor:
        conf = update.weight.mean(-1)
        rigid = coords
        if geometry is not None and self.cfg.refit_depth and "frame_index" in frames_i:
            rigid = refit_disparity(coords, update.target, conf * valid, geometry,
                                    frames_i["frame_index"], self.cfg.refit_damping)
        res = (update.target - rigid).norm(dim=-1)  # [E, h, w]
        # Spatial coherence: moving objects are regions, flow noise is not. A median keeps
        # the regions' borders where they are (a mean spreads them by a cell).
        res = _median3x3(res)
        trusted = (conf > self.cfg.min_confidence) & valid
        sigma = _masked_median(res, trusted) * 1.4826
        tau = (self.cfg.k_sigma * sigma).clamp(min=self.cfg.min_threshold)
        return 1.0 / (1.0 + (res / tau[:, None, None]) ** self.cfg.sharpness)

    def moving(self, frames_i: Features, masks: Tensor) -> Tensor:
        # A flagged cell without texture is flow DIS could not pin down, not motion: the
        # BA still drops it (ba_weight), the outputs lift it towards static.
        if "texture" not in frames_i or self.cfg.texture_scale <= 0:
            return masks
        k = self.cfg.texture_window
        t2 = F.max_pool2d(frames_i["texture"].to(masks)[:, None], k, 1, k // 2)[:, 0] ** 2
        return 1.0 - (1.0 - masks) * t2 / (t2 + self.cfg.texture_scale ** 2)

    def ba_weight(self, masks: Tensor) -> Tensor:
        # BA also drops one cell around moving regions: object borders mix both motions.
        # The masks themselves (the per-frame output) keep the objects' extent.
        return _min3x3(masks)


def cell_texture(image: Tensor) -> Tensor:
    """[3, H, W] in [0, 1] -> [H/8, W/8]: the grey gradient (per pixel) in each 8x8 cell's
    weakest direction, the square root of the smaller eigenvalue of the cell's mean
    structure tensor (0 on a flat cell and along a straight edge)."""
    g = grey(image)[None, None]
    gx = F.pad(g[..., :, 2:] - g[..., :, :-2], (1, 1, 0, 0)) / 2
    gy = F.pad(g[..., 2:, :] - g[..., :-2, :], (0, 0, 1, 1)) / 2
    a, b, c = F.avg_pool2d(torch.cat([gx * gx, gy * gy, gx * gy], 1), MAP_FACTOR)[0]
    low = (a + b) / 2 - torch.sqrt(((a - b) / 2) ** 2 + c ** 2)
    return low.clamp(min=0).sqrt()


def refit_disparity(coords: Tensor, target: Tensor, weight: Tensor, geometry: RigidGeometry,
                    source: Tensor, damping: float) -> Tensor:
    """Rigid coordinates [E, h, w, 2] after one Gauss-Newton step on each source pixel's
    disparity over all the edges that leave the same frame (``source`` [E], its input
    index), poses fixed, weighted by ``weight`` [E, h, w]; the disparity stays >= 0."""
    jac = geometry.disp_jacobian.to(coords)
    _, group = torch.unique(source, return_inverse=True)
    n = int(group.max()) + 1 if group.numel() else 0
    shape = (n,) + coords.shape[1:3]
    num = coords.new_zeros(shape).index_add(0, group, weight * (jac * (target - coords)).sum(-1))
    den = coords.new_zeros(shape).index_add(0, group, weight * (jac * jac).sum(-1))
    step = torch.maximum((num / (den + damping))[group], -geometry.disps.to(coords))
    return coords + jac * step[..., None]


def _min3x3(x: Tensor) -> Tensor:
    """3x3 minimum filter of [E, h, w] maps (cells outside the map ignored): separable,
    15x faster on CPU than ``-max_pool2d(-x)``, with the same result."""
    p = F.pad(x, (1, 1, 1, 1), value=float("inf"))
    rows = torch.minimum(torch.minimum(p[:, :-2], p[:, 1:-1]), p[:, 2:])
    return torch.minimum(torch.minimum(rows[:, :, :-2], rows[:, :, 1:-1]), rows[:, :, 2:])


def _med3(a: Tensor, b: Tensor, c: Tensor) -> Tensor:
    return torch.maximum(torch.minimum(a, b), torch.minimum(torch.maximum(a, b), c))


def _median3x3(x: Tensor) -> Tensor:
    """3x3 median filter of [E, h, w] maps (edge pixels replicated).

    Each column of three is sorted once (low, middle, high) and shared by the three windows
    that contain it; the median of a window is then the median of (the largest low, the
    median middle, the smallest high), an exact identity. ~4x faster on CPU than a
    19-step min/max network over the nine shifted maps, and ~40x faster than ``median``
    over unfolded patches."""
    w = x.shape[2]
    p = F.pad(x[:, None], (1, 1, 1, 1), mode="replicate")[:, 0]
    a, b, c = p[:, :-2], p[:, 1:-1], p[:, 2:]  # the rows above, at and below: [E, h, w + 2]
    lo, hi = torch.minimum(a, b), torch.maximum(a, b)
    lo, mid = torch.minimum(lo, c), torch.maximum(lo, c)
    mid, hi = torch.minimum(mid, hi), torch.maximum(mid, hi)
    cols = [slice(k, k + w) for k in range(3)]
    lo_max = torch.maximum(torch.maximum(lo[..., cols[0]], lo[..., cols[1]]), lo[..., cols[2]])
    hi_min = torch.minimum(torch.minimum(hi[..., cols[0]], hi[..., cols[1]]), hi[..., cols[2]])
    return _med3(lo_max, _med3(*(mid[..., s] for s in cols)), hi_min)


def _masked_median(x: Tensor, mask: Tensor) -> Tensor:
    """Per-edge median of x [E, h, w] over mask; 0 for an edge with nothing in its mask."""
    flat = torch.where(mask, x, torch.full_like(x, float("nan"))).flatten(1)
    med = torch.nanmedian(flat, dim=1).values
    return torch.nan_to_num(med, nan=0.0)
