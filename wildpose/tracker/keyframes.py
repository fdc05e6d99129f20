"""The keyframe store: poses, 1/8-res disparities, priors and per-frame features."""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import Tensor

from ..geometry.lie import se3_identity


class EdgeFeatures(Mapping):
    """Per-frame features gathered for a batch of edges, stacked on first access."""

    def __init__(self, store: "KeyframeStore", idx: Tensor):
        self._store, self._idx, self._cache = store, idx.tolist(), {}

    def __getitem__(self, name: str) -> Tensor:
        if name not in self._cache:
            self._cache[name] = torch.stack([self._store.features[name][k] for k in self._idx])
        return self._cache[name]

    def __iter__(self):
        return iter(self._store.features)

    def __len__(self) -> int:
        return len(self._store.features)


class KeyframeStore:
    """Keyframes in temporal order (position 0 = oldest).

    poses [n, 7] world-to-camera SE3, disps [n, h, w], prior [n, h, w] (prior disparity,
    0 = none), static [n, h, w] (the motion masks' latest word on each keyframe's cells,
    1 = static, see :meth:`record_masks`), frame_index [n] (index in the input),
    timestamp [n]; features: name -> list
    of per-frame tensors (the frontend's ``encode`` outputs plus ``"frame_index"`` and
    ``"thumb"``, see :func:`~wildpose.frontend.features.encode_frame`).
    """

    def __init__(self, h: int, w: int, intrinsics8: Tensor, dtype=torch.float32, device="cpu"):
        self.h, self.w = h, w
        self.intrinsics = intrinsics8.to(device, dtype)
        self.dtype, self.device = dtype, device
        self.poses = torch.zeros(0, 7, dtype=dtype, device=device)
        self.disps = torch.zeros(0, h, w, dtype=dtype, device=device)
        self.prior = torch.zeros(0, h, w, dtype=dtype, device=device)
        self.static = torch.zeros(0, h, w, dtype=dtype, device=device)
        self.frame_index: list[int] = []
        self.timestamp: list[float] = []
        self.features: dict[str, list[Tensor]] = {}

    def __len__(self) -> int:
        return len(self.frame_index)

    def append(self, frame_index: int, timestamp: float, features: dict[str, Tensor],
               pose: Tensor | None = None, disp: Tensor | None = None,
               prior: Tensor | None = None) -> int:
        """Add a keyframe; pose defaults to identity, disparity to 1. Returns its position."""
        pose = se3_identity(dtype=self.dtype, device=self.device) if pose is None else pose
        disp = torch.ones(self.h, self.w, dtype=self.dtype, device=self.device) if disp is None else disp
        prior = torch.zeros_like(disp) if prior is None else prior
        self.poses = torch.cat([self.poses, pose[None].to(self.dtype)])
        self.disps = torch.cat([self.disps, disp[None].to(self.dtype)])
        self.prior = torch.cat([self.prior, prior[None].to(self.dtype)])
        self.static = torch.cat([self.static, torch.ones_like(disp)[None].to(self.dtype)])
        self.frame_index.append(frame_index)
        self.timestamp.append(timestamp)
        for k, v in features.items():
            self.features.setdefault(k, []).append(v)
        return len(self) - 1

    def remove(self, k: int) -> None:
        """Delete the keyframe at position k; later positions shift down by one."""
        keep = torch.arange(len(self), device=self.device) != k
        self.poses, self.disps, self.prior = self.poses[keep], self.disps[keep], self.prior[keep]
        self.static = self.static[keep]
        del self.frame_index[k], self.timestamp[k]
        for v in self.features.values():
            del v[k]

    def record_masks(self, ii: Tensor, masks: Tensor | None) -> None:
        """Keep, for each source keyframe of the edges ii [E], the mean of its edges' motion
        masks [E, h, w] (1 = static): where the tracker's sparse placement must not trust
        the keyframe's pixels. Nothing when ``masks`` is None (no rounds ran)."""
        if masks is None:
            return
        src = ii.to(self.device)
        total = torch.zeros_like(self.static).index_add(0, src, masks.to(self.dtype))
        count = torch.zeros(len(self), dtype=self.dtype, device=self.device).index_add(
            0, src, torch.ones(len(src), dtype=self.dtype, device=self.device))
        seen = count > 0
        self.static[seen] = total[seen] / count[seen, None, None]

    def edge_features(self, idx: Tensor) -> EdgeFeatures:
        return EdgeFeatures(self, idx)
