"""The frame graph: edges between keyframes with their per-edge state."""

from __future__ import annotations

import torch
from torch import Tensor


class FrameGraph:
    """Directed edges (ii[e] -> jj[e]) between keyframe positions.

    Per edge: ``age`` (updates seen), ``state`` (the update operator's per-edge tensors),
    ``mask_state`` (the motion masker's), and the latest ``target`` / ``weight`` [E, h, w, 2]
    and ``mask`` [E, h, w] (1 = static) used by BA.
    """

    def __init__(self):
        self.ii = torch.zeros(0, dtype=torch.long)
        self.jj = torch.zeros(0, dtype=torch.long)
        self.age = torch.zeros(0, dtype=torch.long)
        self.state: dict[str, Tensor] = {}
        self.mask_state: dict[str, Tensor] = {}

    def __len__(self) -> int:
        return self.ii.numel()

    def has(self, i: int, j: int) -> bool:
        return bool(((self.ii == i) & (self.jj == j)).any())

    def add(self, ii: Tensor, jj: Tensor, state: dict[str, Tensor], mask_state: dict[str, Tensor]):
        self.ii = torch.cat([self.ii, ii])
        self.jj = torch.cat([self.jj, jj])
        self.age = torch.cat([self.age, torch.zeros_like(ii)])
        self.state = _cat(self.state, state, len(self) - ii.numel())
        self.mask_state = _cat(self.mask_state, mask_state, len(self) - ii.numel())

    def keep(self, keep: Tensor) -> None:
        """Retain only the edges where the bool mask ``keep`` [E] holds."""
        self.ii, self.jj, self.age = self.ii[keep], self.jj[keep], self.age[keep]
        self.state = {k: v[keep] for k, v in self.state.items()}
        self.mask_state = {k: v[keep] for k, v in self.mask_state.items()}

    def remove_keyframe(self, k: int) -> None:
        """Drop the edges touching keyframe k and shift later positions down by one."""
        self.keep((self.ii != k) & (self.jj != k))
        self.ii = self.ii - (self.ii > k).long()
        self.jj = self.jj - (self.jj > k).long()


def _cat(old: dict[str, Tensor], new: dict[str, Tensor], n_old: int) -> dict[str, Tensor]:
    if n_old == 0:
        return dict(new)
    if set(old) != set(new):
        raise ValueError(f"edge state keys differ: {sorted(old)} vs {sorted(new)}")
    return {k: torch.cat([old[k], new[k]]) for k in old}
