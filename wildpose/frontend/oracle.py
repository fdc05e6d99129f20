"""An update operator that knows the answer: the flow of ground-truth poses and depth.

With it the tracker's error is everything but the flow's: keyframe selection, the frame
graph, BA, loop edges and the filler. Persistent per-edge noise of a chosen size then
shows how good an operator's flow must be for a given trajectory error. It is a
diagnostic (``scripts/bench_pose.py --oracle-flow``) and a test fixture, not a frontend
for users: it needs the ground truth it would estimate.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from ..contracts import EdgeUpdate, Features, MotionMasker, RigidGeometry, UpdateOperator
from ..geometry.lie import se3_from_matrix, se3_inv
from ..geometry.projective import projective_transform
from .features import intrinsics_eighth, prior_disparity

__all__ = ["GroundTruthFlowOperator", "GroundTruthMasker"]


class GroundTruthFlowOperator(UpdateOperator):
    """Targets where the ground-truth geometry puts each 1/8-res cell of frame i in frame j.

    Args:
        c2w: {input frame index: [4, 4] camera-to-world} ground-truth poses (any scale).
        disparity: {input frame index: [h, w]} ground-truth 1/8-res disparity in the same
            scale (0 where unknown; e.g. :func:`wildpose.frontend.features.prior_disparity`
            of sensor depth).
        intrinsics: [4] (fx, fy, cx, cy) at 1/8 of the working resolution.
        noise_px: standard deviation of Gaussian noise added to each target coordinate, in
            1/8-res pixels. It is drawn once per (i, j) pair, as an operator's error persists
            from one refinement to the next rather than averaging out.
        seed: of that noise.
        damping: the constant disparity damping eta (DISConfig's default).

    Confidence is 1 where frame i's disparity is known and its point lands inside frame j
    in front of the camera, else 0.
    """

    def __init__(self, c2w: dict[int, np.ndarray], disparity: dict[int, Tensor], intrinsics: Tensor,
                 noise_px: float = 0.0, seed: int = 0, damping: float = 1e-3):
        if noise_px < 0:
            raise ValueError(f"noise_px must be non-negative, got {noise_px}")
        missing = sorted(set(c2w) ^ set(disparity))
        if missing:
            raise ValueError(f"frames with a pose but no disparity, or the reverse: {missing[:5]}")
        order = sorted(c2w)
        self.frames = {f: k for k, f in enumerate(order)}
        mats = torch.from_numpy(np.stack([np.asarray(c2w[f], dtype=np.float64) for f in order]))
        self.w2c = se3_inv(se3_from_matrix(mats)).float()  # [F, 7]
        self.disps = torch.stack([disparity[f].float() for f in order])  # [F, h, w]
        self.intrinsics = intrinsics.float()
        self.noise_px, self.seed, self.damping = float(noise_px), int(seed), float(damping)

    @classmethod
    def from_depth(cls, c2w: dict[int, np.ndarray], depth: dict[int, Tensor], intrinsics,
                   **kwargs) -> "GroundTruthFlowOperator":
        """From working-resolution depth maps [H, W] (metres, 0 = unknown) and working
        intrinsics (fx, fy, cx, cy), reduced to the tracker's 1/8-res disparity and
        intrinsics the way it reduces a depth prior."""
        disparity = {f: prior_disparity(d.float(), d.shape[0] // 8, d.shape[1] // 8)
                     for f, d in depth.items()}
        k8 = intrinsics_eighth(torch.as_tensor(intrinsics, dtype=torch.float32))
        return cls(c2w, disparity, k8, **kwargs)

    def _rows(self, frames: Features) -> Tensor:
        try:
            return torch.tensor([self.frames[int(f)] for f in frames["frame_index"].tolist()],
                                dtype=torch.long)
        except KeyError as err:
            raise KeyError(f"no ground truth for input frame {err.args[0]}") from None

    def encode(self, image: Tensor) -> Features:
        return {}

    def init_edges(self, frames_i: Features, frames_j: Features) -> Features:
        h, w = self.disps.shape[1:]
        noise = torch.zeros(len(frames_i["frame_index"]), h, w, 2)
        if self.noise_px > 0:
            pairs = zip(frames_i["frame_index"].tolist(), frames_j["frame_index"].tolist())
            for e, (fi, fj) in enumerate(pairs):
                gen = torch.Generator().manual_seed(hash((self.seed, fi, fj)) & 0x7FFFFFFF)
                noise[e] = self.noise_px * torch.randn(h, w, 2, generator=gen)
        return {"noise": noise}

    def update(self, frames_i: Features, frames_j: Features, state: Features, coords: Tensor,
               valid: Tensor) -> tuple[EdgeUpdate, Features]:
        ri, rj = self._rows(frames_i), self._rows(frames_j)
        proj = projective_transform(self.w2c, self.disps, self.intrinsics, ri, rj)
        h, w = self.disps.shape[1:]
        u, v = proj.coords.unbind(-1)
        seen = (proj.valid & (self.disps[ri] > 0) & (u > -0.5) & (u < w - 0.5)
                & (v > -0.5) & (v < h - 0.5))
        dev, dt = coords.device, coords.dtype
        target = proj.coords + state["noise"]
        weight = seen[..., None].expand(-1, -1, -1, 2).float()
        upd = EdgeUpdate(target=target.to(dev, dt), weight=weight.to(dev, dt),
                         damping=torch.full(coords.shape[:3], self.damping, device=dev, dtype=dt))
        return upd, state


class GroundTruthMasker(MotionMasker):
    """Motion masks that know where the moving objects are: a cell is static for the edge
    (i, j) unless any of its pixels moves in frame i, or its rigid position in frame j lands
    on a moving cell there (where the object hides it); times the ``base`` masker's mask,
    which also drops what the flow cannot follow in the static scene.

    With it the tracker's error under moving objects is everything but the masks' failure
    to find the objects: the keyframe placement, warm-up and BA. A diagnostic
    (``scripts/bench_masks.py --oracle-masks``), not a masker for users.

    Args:
        moving: {input frame index: [H, W] bool} the true moving pixels at the working
            resolution (H, W multiples of 8).
        base: the masker whose masks are multiplied in (None: the objects alone).
    """

    def __init__(self, moving: dict[int, np.ndarray], base: MotionMasker | None = None):
        if not moving:
            raise ValueError("GroundTruthMasker needs the moving pixels of at least one frame")
        cells = {}
        for f, m in moving.items():
            m = torch.as_tensor(np.asarray(m, dtype=bool))
            H, W = m.shape
            if H % 8 or W % 8:
                raise ValueError(f"frame {f}: mask size {(H, W)} is not a multiple of 8")
            cells[int(f)] = m.reshape(H // 8, 8, W // 8, 8).any(3).any(1).float()
        self.cells, self.base = cells, base
        self.uses_geometry = base is not None and base.uses_geometry

    def _moving(self, frames: Features) -> Tensor:
        try:
            return torch.stack([self.cells[int(f)] for f in frames["frame_index"].tolist()])
        except KeyError as err:
            raise KeyError(f"no true mask for input frame {err.args[0]}") from None

    def encode(self, image: Tensor) -> Features:
        return {} if self.base is None else self.base.encode(image)

    def init_edges(self, frames_i: Features, frames_j: Features) -> Features:
        return {} if self.base is None else self.base.init_edges(frames_i, frames_j)

    def mask(self, frames_i: Features, frames_j: Features, state: Features, update: EdgeUpdate,
             coords: Tensor, valid: Tensor, geometry: RigidGeometry | None = None) -> Tensor:
        mi, mj = self._moving(frames_i), self._moving(frames_j)
        h, w = mi.shape[1:]
        u = coords[..., 0].round().long().clamp(0, w - 1)
        v = coords[..., 1].round().long().clamp(0, h - 1)
        e = torch.arange(len(mj))[:, None, None]
        truth = ((1 - mi) * (1 - mj[e, v, u])).to(coords.dtype)
        if self.base is None:
            return truth
        return truth * self.base.mask(frames_i, frames_j, state, update, coords, valid, geometry)

    def ba_weight(self, masks: Tensor) -> Tensor:
        return masks if self.base is None else self.base.ba_weight(masks)
