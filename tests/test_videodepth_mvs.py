"""Multi-view stereo of the depth stage (videodepth.mvs, videodepth.mvs_video) on generated
scenes with exact depth and poses."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from videodepth.cvd import optimize_depth
from videodepth.metrics import simulate_ba_init
from videodepth.mvs import MVSConfig, box_mean, plane_sweep, select_sources
from videodepth.mvs_video import MVSVideoConfig, video_mvs
from videodepth.pipeline import DepthStageConfig
from wildpose.errors import InputError
from wildpose.io.intrinsics import intrinsics_for_size
from wildpose.synth import SceneConfig, generate


@pytest.fixture(scope="module")
def static_scene():
    return generate(SceneConfig(height=144, width=192, frames=16, dynamic=0, seed=3))


@pytest.fixture(scope="module")
def dynamic_scene():
    return generate(SceneConfig(height=96, width=128, frames=12, dynamic=2, seed=1, coverage=0.2))


def _grey(rgb):
    return torch.from_numpy(rgb.mean(-1).astype(np.float32) / 255)


def _sweep(seq, i, static=None, cfg=None, images=None):
    cfg = cfg or MVSConfig()
    disp = 1.0 / seq.depth
    src = select_sources(seq.c2w, np.array([i]), disp[[i]], seq.intrinsics, None, cfg)[0]
    grey = _grey(seq.rgb if images is None else images)
    st = torch.ones(len(src), *seq.depth.shape[1:]) if static is None else torch.from_numpy(static[src])
    rel = torch.from_numpy(np.linalg.inv(seq.c2w[src]) @ seq.c2w[i])
    near, far = float(disp[i].max()) * 1.2, float(disp[i].min()) / 1.2
    return plane_sweep(grey[i], grey[src], st, rel, torch.tensor(seq.intrinsics), near, far, cfg), src


def test_box_mean_matches_a_loop():
    x = torch.rand(2, 9, 11, dtype=torch.float64)
    ref = torch.stack([torch.stack([x[:, max(0, i - 2):i + 3, max(0, j - 2):j + 3].mean((1, 2))
                                    for j in range(11)], -1) for i in range(9)], -2)
    assert torch.allclose(box_mean(x, 2), ref, atol=1e-12)


def test_sources_have_parallax_and_avoid_blur(static_scene):
    seq = static_scene
    cfg = MVSConfig(sources=4)
    blurred = np.zeros(len(seq.c2w), bool)
    blurred[[7, 9]] = True
    src = select_sources(seq.c2w, np.array([8]), 1.0 / seq.depth[[8]], seq.intrinsics, blurred, cfg)[0]
    assert len(src) == 4 and 8 not in src and not blurred[src].any()
    base = np.linalg.norm(seq.c2w[src, :3, 3] - seq.c2w[8, :3, 3], axis=1) / np.median(seq.depth[8])
    assert (base > 0).all() and np.all(np.diff(np.sort(src)) >= cfg.min_gap)


def test_plane_sweep_with_true_poses_recovers_depth(static_scene):
    seq = static_scene
    i = 8
    res, _ = _sweep(seq, i)
    ok = res.views.numpy() > 0
    err = np.abs(1.0 / res.disparity.numpy() - seq.depth[i]) / seq.depth[i]
    assert ok.mean() > 0.9
    assert np.median(err[ok]) < 0.02


def test_moving_pixels_stay_out_of_the_cost(dynamic_scene):
    """Whatever a source shows where its static probability says moving, the cost and the
    depth of the reference do not change."""
    seq = dynamic_scene
    static = 1.0 - seq.dynamic_mask.astype(np.float32)
    i = 6
    base, src = _sweep(seq, i, static)
    noisy = seq.rgb.copy()
    rng = np.random.default_rng(0)
    moving = seq.dynamic_mask
    noisy[moving] = rng.integers(0, 256, size=(int(moving.sum()), 3), dtype=np.uint8)
    noisy[i] = seq.rgb[i]
    other, _ = _sweep(seq, i, static, images=noisy)
    assert moving[src].any()  # the sources do see the moving objects
    assert torch.allclose(base.disparity, other.disparity) and torch.allclose(base.cost, other.cost)
    # Without the masks the noise would have entered the cost.
    unmasked, _ = _sweep(seq, i, None, images=noisy)
    clean, _ = _sweep(seq, i, None)
    assert not torch.allclose(unmasked.cost, clean.cost)


def _video(seq, static):
    n = len(seq.rgb)
    refs = np.arange(n)
    ba = np.stack([d[::8, ::8] for d in 1.0 / seq.depth]) * np.exp(
        np.random.default_rng(0).normal(0, 0.1, (n, 1, 1)))
    K8 = intrinsics_for_size(seq.intrinsics, seq.depth.shape[1:], ba.shape[1:])
    cfg = MVSVideoConfig()
    src = select_sources(seq.c2w, refs, ba, K8, None, cfg.sweep)
    return video_mvs(seq.rgb, refs, seq.c2w, refs, src, seq.intrinsics, ba.astype(np.float32),
                     static, cfg)


def test_confidence_ranks_errors_and_fill_is_dense(static_scene):
    seq = static_scene
    res = _video(seq, np.ones((len(seq.rgb), 1, 1), np.float32))
    err = np.abs(1.0 / res.raw - seq.depth) / seq.depth
    rng = np.random.default_rng(0)
    order = np.lexsort((rng.random(err.size), -res.confidence.ravel()))  # ties at random
    half = err.size // 2
    assert np.median(err.ravel()[order[:half]]) < 0.5 * np.median(err.ravel()[order[half:]])
    assert (res.disparity > 0).all() and np.isfinite(res.disparity).all()
    filled = np.abs(1.0 / res.disparity - seq.depth) / seq.depth
    assert np.median(filled) < 0.05
    assert res.stats["mvs_s_per_frame"] > 0 and res.stats["peak_rss_mb"] > 0


def test_refined_masks_drop_false_alarms_and_keep_moving_objects(dynamic_scene):
    seq = dynamic_scene
    dyn = seq.dynamic_mask
    n, h, w = dyn.shape
    # The pose stage's masks: the moving objects plus a false alarm on the static scene.
    static = 1.0 - dyn.astype(np.float32)
    rng = np.random.default_rng(1)
    for k in range(n):
        y, x = rng.integers(10, h - 30), rng.integers(10, w - 40)
        static[k, y:y + 24, x:x + 32] = 0.0
    res = _video(seq, static)
    before, after = static < 0.5, res.static_prob < 0.5
    fp_before, fp_after = (before & ~dyn).mean(), (after & ~dyn).mean()
    assert fp_after < 0.5 * fp_before
    assert (after & dyn).sum() >= 0.9 * dyn.sum()


def test_prior_weight_and_config_checks(static_scene):
    seq = static_scene
    with pytest.raises(InputError, match="init"):
        DepthStageConfig(init="mono")
    with pytest.raises(InputError, match="prior_weight"):
        optimize_depth(seq.rgb[:3], seq.c2w[:3], seq.intrinsics, 1.0 / seq.depth[:3],
                       prior_weight=-np.ones((3, 4, 4), np.float32))
    with pytest.raises(InputError, match="best_k"):
        MVSConfig(sources=2, best_k=3)


def test_fill_beats_the_ba_start_where_the_stereo_is_unsure(static_scene):
    """The edge-aware fill of the unconfident pixels (from the stereo's trusted neighbours)
    is closer to the truth there than the BA disparity it falls back to."""
    seq = static_scene
    n, h, w = seq.depth.shape
    ba = simulate_ba_init(seq.depth, factor=8, noise=0.15, scale_jitter=0.1, seed=0)
    K8 = intrinsics_for_size(seq.intrinsics, (h, w), ba.shape[1:])
    cfg = MVSVideoConfig()
    refs = np.arange(n)
    src = select_sources(seq.c2w, refs, ba, K8, None, cfg.sweep)
    res = video_mvs(seq.rgb, refs, seq.c2w, refs, src, seq.intrinsics, ba.astype(np.float32),
                    np.ones((n, 1, 1), np.float32), cfg)
    ba_up = torch.nn.functional.interpolate(torch.from_numpy(ba)[:, None], size=(h, w), mode="bilinear",
                                            align_corners=False)[:, 0].numpy()
    unsure = res.confidence <= 0.5
    assert unsure.mean() > 0.1

    def err(disp):  # relative depth error after one median scale per frame (BA's jitter out)
        depth = 1.0 / disp
        depth = depth * np.median(seq.depth / depth, axis=(1, 2), keepdims=True)
        return np.abs(depth - seq.depth) / seq.depth

    fill_err, ba_err = np.median(err(res.disparity)[unsure]), np.median(err(ba_up)[unsure])
    assert fill_err < 0.5 * ba_err
