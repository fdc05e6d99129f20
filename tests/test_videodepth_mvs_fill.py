"""The stereo's edge-aware fill (videodepth.mvs_fill) on maps with known disparity."""

from __future__ import annotations

import pytest
import torch

from videodepth.mvs_fill import PropagationConfig, propagate_disparity
from wildpose.errors import InputError


def _planes(h=60, w=90):
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32),
                          indexing="ij")
    left = u < w // 2
    # Two walls at an image edge: different planes, different grey.
    disp = torch.where(left, 0.5 + 0.004 * u + 0.002 * v, 1.4 - 0.006 * u + 0.001 * v)
    guide = torch.where(left, torch.full_like(u, 0.3), torch.full_like(u, 0.7))
    return disp[None], guide[None], left[None]


def test_planes_are_extended_from_sparse_samples_and_stop_at_edges():
    disp, guide, left = _planes()
    weight = torch.zeros_like(disp)
    weight[:, 3::12, 3::12] = 1.0  # 5 % of the pixels carry the truth
    fallback = torch.full_like(disp, float(disp.median()))
    cfg = PropagationConfig(fallback=1e-6, iterations=400)
    fill = propagate_disparity(guide, disp, weight, fallback, cfg)
    err = ((fill - disp).abs() / disp)[0]
    assert float(err.median()) < 0.01
    # Without the edge-aware links the two planes blend across the edge.
    blind = propagate_disparity(torch.zeros_like(guide), disp, weight, fallback, cfg)
    blind_err = ((blind - disp).abs() / disp)[0]
    border = (torch.arange(disp.shape[2]) - disp.shape[2] // 2).abs() < 6
    assert float(err[:, border].mean()) < 0.3 * float(blind_err[:, border].mean())
    # Far from every sample, the fallback decides.
    none = propagate_disparity(guide, disp, torch.zeros_like(disp), fallback, cfg)
    assert torch.allclose(none, fallback, rtol=1e-4)


def test_bad_input_is_named():
    disp, guide, _ = _planes()
    with pytest.raises(InputError, match="four"):
        propagate_disparity(guide, disp[0], disp, disp)
    with pytest.raises(InputError, match="fallback"):
        PropagationConfig(fallback=0.0)
