"""Consistent video depth: gradients, accuracy against ground truth, windows, bad input."""

import cv2
import numpy as np
import pytest
import torch
from _videodepth_data import hololens_clip
from scipy import ndimage

from eval.metrics import depth_metrics
from videodepth.cvd import CVDConfig, align_prior_scale, optimize_depth
from videodepth.cvd_terms import PairTerms, Priors
from videodepth.flow import DISFlow, FlowConfig, StepFlows, compute_step_flows, fb_valid, geometric_flow, patch_zncc
from videodepth.metrics import simulate_ba_init, simulate_mono_depth, temporal_consistency
from wildpose.errors import InputError


def _numeric_check(fn, x, analytic, picks, eps=1e-6):
    for idx in picks:
        xp, xm = x.clone(), x.clone()
        xp[idx] += eps
        xm[idx] -= eps
        num = (fn(xp) - fn(xm)) / (2 * eps)
        assert num == pytest.approx(float(analytic[idx]), rel=1e-4, abs=1e-9)


def test_closed_form_gradients_match_finite_differences():
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    n, h, w = 3, 12, 16
    cfg = CVDConfig(w_normal=5.0)  # every prior term
    K = torch.tensor([20.0, 20.0, 8.0, 6.0])
    y0 = torch.randn(n, h, w) * 0.1
    pr = Priors(y0, torch.rand(n, h, w), K, cfg)
    for k in ("y0", "alpha", "au", "av"):
        setattr(pr, k, getattr(pr, k).double())
    pr.n0 = [t.double() for t in pr.n0]
    y = (y0 + torch.randn(n, h, w) * 0.05).double()
    pr.refresh(y.float())  # relief weights of the gradient term, fixed between refreshes
    assert 0.05 < float(torch.cat([b.flatten() for b in pr.beta]).mean()) < 0.95
    pr.beta = [b.double() for b in pr.beta]
    _, g, _ = pr.grads(y)
    picks = [tuple(int(rng.integers(s)) for s in (n, h, w)) for _ in range(6)]
    _numeric_check(lambda t: pr.grads(t)[0], y, g, picks)

    c2w = torch.eye(4, dtype=torch.float64).repeat(n, 1, 1)
    c2w[:, 0, 3] = torch.arange(n) * 0.1
    c2w[:, 2, 3] = torch.arange(n) * 0.05
    flow = rng.normal(-1, 0.5, (n - 1, h, w, 2)).astype(np.float32)
    valid = np.ones((n - 1, h, w), bool)
    valid[:, :, -2:] = valid[:, -1] = False
    pt = PairTerms([StepFlows(1, flow, flow, valid, valid)], c2w, K, torch.ones(n, h, w),
                    torch.full((n, h, w), 0.5), 1, CVDConfig(gate_px=1e9))
    for k in ("fu", "fv", "Au", "Bu", "Av", "Bv", "az", "tz", "weight"):
        setattr(pt, k, getattr(pt, k).double())
    y = (torch.randn(n, h, w) * 0.1 + 0.5).double()
    u = (torch.rand(n, h, w) * 0.5 + 0.3).double()
    pt.refresh(y)
    gy, gu, _ = pt.grads(y, u, cfg)
    picks = [(int(rng.integers(n)), int(rng.integers(h - 1)), int(rng.integers(w - 2))) for _ in range(6)]
    _numeric_check(lambda t: pt.grads(t, u, cfg)[2]["pairs"], y, gy, picks)
    _numeric_check(lambda t: pt.grads(y, t, cfg)[2]["pairs"], u, gu, picks)


def test_fb_valid_rejects_inconsistent_flow():
    fwd = np.zeros((20, 30, 2), np.float32)
    fwd[..., 0] = 2.0
    bwd = -fwd
    bwd[:, 15:] = 0  # the backward flow disagrees on the right half of frame j
    ok = fb_valid(fwd, bwd, 1.0)
    assert ok[:, :10].all()  # targets u + 2 < 13 sample the consistent half
    assert not ok[:, 15:].any()
    assert not ok[:, -2:].any()  # targets outside frame j


def test_guided_dis_recovers_large_motion():
    # A textured plane seen by a camera that moves 90 px sideways: DIS alone fails, DIS
    # started from a 10 % wrong geometric guess recovers the motion.
    rng = np.random.default_rng(0)
    tex = ndimage.gaussian_filter(rng.uniform(0, 255, (160, 420)), 1.5)
    tex = np.clip((tex - tex.mean()) * 4 + 128, 0, 255).astype(np.uint8)
    a, b = tex[:, 120:360], tex[:, 30:270]  # p_b = p_a + (90, 0)
    frames = np.stack([np.repeat(x[..., None], 3, -1) for x in (a, b)])
    K = np.array([100.0, 100.0, 120.0, 80.0])
    c2w = np.tile(np.eye(4), (2, 1, 1))
    c2w[1, 0, 3] = -0.9  # depth 1: 0.9 units right-to-left = +90 px of flow
    guess = np.full((2, 160, 240), 1 / 1.1, np.float32)  # disparity 10 % too small

    def correct(guide):
        sf = compute_step_flows(frames, DISFlow(), FlowConfig(steps=(1,)), guide=guide)[0]
        err = np.abs(sf.fwd[0, 20:-20, 20:140, 0] - 90.0)
        return (sf.fwd_valid[0, 20:-20, 20:140] & (err < 1.0)).mean()

    assert correct(None) < 0.2
    assert correct((guess, c2w, K)) > 0.8


def test_guided_dis_flow_matches_generator_ground_truth():
    # Exact flow of a generated dynamic scene at the optimiser's resolution: DIS guided by
    # the flow of the true poses and a 15 % noisy disparity is accurate where it passes the
    # forward-backward check, and that check keeps most visible pixels.
    from wildpose.synth import SceneConfig, generate

    seq = generate(SceneConfig(height=120, width=160, frames=16, seed=0, dynamic=2))
    disp = simulate_ba_init(seq.depth, factor=1, noise=0.15, scale_jitter=0.0, seed=0)
    w2c = np.linalg.inv(seq.c2w)
    provider = DISFlow()
    err, valid_frac = [], []
    for i, j in ((0, 4), (5, 9), (10, 14), (0, 15)):
        gt, occluded, _ = seq.flow(i, j)
        fwd = provider(seq.rgb[i], seq.rgb[j], geometric_flow(disp[i], w2c[j] @ seq.c2w[i], seq.intrinsics))
        bwd = provider(seq.rgb[j], seq.rgb[i], geometric_flow(disp[j], w2c[i] @ seq.c2w[j], seq.intrinsics))
        ok = fb_valid(fwd, bwd) & ~occluded
        err.append(np.linalg.norm(fwd - gt, axis=-1)[ok])
        valid_frac.append(ok.sum() / (~occluded).sum())
    err = np.concatenate(err)
    assert min(valid_frac) > 0.75  # 0.81 at step 15, 0.94-0.98 at step 4
    assert np.median(err) < 0.2  # 0.12 px
    assert np.mean(err) < 0.5  # 0.32 px


def test_patch_zncc_scores_true_and_false_correspondences():
    rng = np.random.default_rng(0)
    img = ndimage.gaussian_filter(rng.uniform(0, 1, (40, 60)), 1.0).astype(np.float32)
    shifted = np.roll(img, 3, axis=1)  # p_j = p_i + (3, 0)
    flow = np.zeros((40, 60, 2), np.float32)
    flow[..., 0] = 3.0
    inner = (slice(5, -5), slice(5, -8))
    assert patch_zncc(img, shifted, flow)[inner].min() > 0.99
    assert np.median(patch_zncc(img, shifted, -flow)[inner]) < 0.5  # 6 px off
    assert patch_zncc(img, 1 - shifted, flow)[inner].max() < -0.99  # inverted contrast
    flat = np.full_like(img, 0.5)
    assert (patch_zncc(flat, flat, flow) == -1).all()


def test_patch_correlation_rejects_flows_that_only_repeat_a_wrong_guide():
    # Guided DIS returns the guide where it finds no residual, and guides of one (wrong)
    # geometry in both directions agree, so the forward-backward check passes such flows.
    # On a generated scene: with the guide of the true poses the patch correlation keeps
    # nearly every accurate vector; with a guide rotated by 25 degrees every vector that
    # passes the forward-backward check is wrong, and the correlation rejects most of them.
    from wildpose.synth import SceneConfig, generate

    seq = generate(SceneConfig(height=120, width=160, frames=16, seed=0, dynamic=2))
    gray = [cv2.cvtColor(f, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255 for f in seq.rgb]
    w2c = np.linalg.inv(seq.c2w)
    yaw = np.eye(4)
    yaw[:3, :3] = cv2.Rodrigues(np.array([0.0, np.radians(25), 0.0]))[0]
    provider, thresh = DISFlow(), FlowConfig().min_zncc
    counts = {"good": 0, "good_kept": 0, "bad": 0, "bad_rejected": 0}
    for i, j in ((0, 4), (5, 9), (10, 14), (0, 15)):
        gt, occluded, _ = seq.flow(i, j)
        for wrong, T in ((False, w2c[j] @ seq.c2w[i]), (True, yaw @ w2c[j] @ seq.c2w[i])):
            fwd = provider(seq.rgb[i], seq.rgb[j], geometric_flow(1 / seq.depth[i], T, seq.intrinsics))
            bwd = provider(seq.rgb[j], seq.rgb[i],
                           geometric_flow(1 / seq.depth[j], np.linalg.inv(T), seq.intrinsics))
            ok = fb_valid(fwd, bwd) & ~occluded
            err = np.linalg.norm(fwd - gt, axis=-1)
            corr = patch_zncc(gray[i], gray[j], fwd) >= thresh
            if wrong:
                assert (err[ok] > 3).all()
                counts["bad"] += ok.sum()
                counts["bad_rejected"] += (ok & ~corr).sum()
            else:
                counts["good"] += (ok & (err < 1)).sum()
                counts["good_kept"] += (ok & (err < 1) & corr).sum()
    assert counts["bad"] > 500  # 1777: 2.3 % of the visible pixels pass the check
    assert counts["good_kept"] > 0.95 * counts["good"]  # 0.989
    assert counts["bad_rejected"] > 0.5 * counts["bad"]  # 0.69


def test_step_flow_validity_includes_the_patch_check():
    from wildpose.synth import SceneConfig, generate

    seq = generate(SceneConfig(height=60, width=80, frames=6, seed=1, dynamic=0))
    on = compute_step_flows(seq.rgb, DISFlow(), FlowConfig(steps=(2,)))[0]
    off = compute_step_flows(seq.rgb, DISFlow(), FlowConfig(steps=(2,), min_zncc=-1))[0]
    assert np.array_equal(on.fwd, off.fwd)
    assert not (on.fwd_valid & ~off.fwd_valid).any() and not (on.bwd_valid & ~off.bwd_valid).any()
    gray = [cv2.cvtColor(f, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255 for f in seq.rgb]
    expect = off.fwd_valid[1] & (patch_zncc(gray[1], gray[3], off.fwd[1]) >= FlowConfig().min_zncc)
    assert np.array_equal(on.fwd_valid[1], expect)
    with pytest.raises(InputError):
        FlowConfig(zncc_patch=4)


@pytest.fixture(scope="module")
def clip(shared_data):
    frames, gt, c2w, K = hololens_clip(shared_data, start=0, stride=4, n=12)
    init = simulate_ba_init(gt, factor=4, noise=0.15, scale_jitter=0.1, seed=1)
    return frames, gt, c2w, K, init


def _up(d, shape):
    return np.stack([cv2.resize(x, shape[::-1], interpolation=cv2.INTER_LINEAR) for x in d])


def test_cvd_beats_its_initialisation(clip):
    frames, gt, c2w, K, init = clip
    cfg = CVDConfig(stage2_iters=60)
    res = optimize_depth(frames, c2w, K, init, None, cfg)
    assert res.depth.shape == (12, 90, 135)
    assert res.intrinsics[0] == pytest.approx(K[0] / 2)
    pred, base = _up(res.depth, gt.shape[1:]), _up(1 / init, gt.shape[1:])
    m_cvd, m_init = depth_metrics(pred, gt), depth_metrics(base, gt)
    assert m_cvd.abs_rel < 0.7 * m_init.abs_rel  # 0.161 -> 0.101
    assert m_cvd.delta1 > m_init.delta1 + 0.1  # 0.755 -> 0.918
    valid = gt > 0
    tc_cvd = temporal_consistency(pred, c2w, K, valid)
    tc_init = temporal_consistency(base, c2w, K, valid)
    assert tc_cvd < 0.55 * tc_init  # 0.217 -> 0.093
    assert np.all((res.uncertainty >= 0) & (res.uncertainty < 1))


def test_windows_match_single_window(clip):
    frames, gt, c2w, K, init = clip
    cfg = dict(stage1_iters=40, stage2_iters=30)
    one = optimize_depth(frames, c2w, K, init, None, CVDConfig(**cfg))
    win = optimize_depth(frames, c2w, K, init, None, CVDConfig(window=6, overlap=2, **cfg))
    assert win.stats["windows"] == 3
    rel = np.abs(win.depth / one.depth - 1)
    assert np.median(rel) < 0.03
    m_win = depth_metrics(_up(win.depth, gt.shape[1:]), gt)
    m_init = depth_metrics(_up(1 / init, gt.shape[1:]), gt)
    assert m_win.abs_rel < m_init.abs_rel


def test_dynamic_pixels_are_downweighted(clip):
    frames, gt, c2w, K, init = clip
    # A corrupted region that is marked dynamic must not drag its frame's scale with it.
    bad = init.copy()
    bad[:, :, : bad.shape[2] // 3] *= 3.0
    static = np.ones_like(bad)
    static[:, :, : bad.shape[2] // 3] = 0.0
    cfg = CVDConfig(stage2_iters=30)
    res = optimize_depth(frames, c2w, K, bad, static, cfg)
    right = (slice(None), slice(None), slice(res.depth.shape[2] // 2, None))
    gt_half = gt[:, ::2, ::2][:, :90, :135]
    ok = gt_half[right] > 0
    ratio = np.median(res.depth[right][ok] / gt_half[right][ok])
    assert ratio == pytest.approx(1.0, abs=0.02)  # the static part keeps metric scale (1.04 unmasked)


def test_frame_without_flow_evidence_keeps_its_scale(clip):
    # Frame 5 is all dynamic, so no pair term reaches it: only the priors act on it. Its
    # scale must stay the initialisation's (a fully scale-invariant prior left it to Adam's
    # amplified round-off: one moved by 0.27 in log-scale on hololens stride 10).
    frames, gt, c2w, K, init = clip
    static = np.ones_like(init)
    static[5] = 0.0
    res = optimize_depth(frames, c2w, K, init, static, CVDConfig(stage2_iters=30))
    base = 1 / _up(init, res.depth.shape[1:])
    drift = np.abs(np.median(np.log(res.depth / base), axis=(1, 2)))
    assert drift[5] < 0.01
    assert np.median(drift) > 0.02  # the constrained frames do change scale


def test_simulated_mono_depth_has_the_stated_errors():
    # 15 % smooth log-depth warp, 10 % per-frame scale error, holes filled.
    n, H, W = 40, 60, 80
    v, u = np.mgrid[0:H, 0:W]
    gt = np.broadcast_to(1.0 + 0.02 * u + 0.03 * v, (n, H, W)).astype(np.float32).copy()
    gt[:, :5, :5] = 0.0
    sim = simulate_mono_depth(gt, seed=2)
    assert sim.shape == gt.shape and sim.dtype == np.float32 and (sim > 0).all()
    inner = (slice(None), slice(8, -8), slice(8, -8))
    err = np.log(sim[inner] / gt[inner])
    scale = np.median(err.reshape(n, -1), axis=1)
    assert 0.06 < scale.std() < 0.15
    warp = err - scale[:, None, None]
    assert 0.08 < warp.std() < 0.2
    # Smooth: neighbouring pixels share their error.
    assert np.abs(np.diff(warp, axis=2)).mean() < 0.1 * warp.std()


def test_align_prior_scale():
    rng = np.random.default_rng(0)
    ref = rng.uniform(0.2, 1.0, (2, 8, 8))
    assert align_prior_scale(ref / 3.0, ref) == pytest.approx(3.0)
    with pytest.raises(InputError):
        align_prior_scale(np.zeros((1, 2, 2)), np.ones((1, 2, 2)))


def test_bad_inputs_name_the_tensor():
    frames = np.zeros((4, 16, 16, 3), np.uint8)
    c2w = np.tile(np.eye(4), (4, 1, 1))
    K = [10, 10, 8, 8]
    with pytest.raises(InputError, match="init_disp"):
        optimize_depth(frames, c2w, K, np.full((4, 4, 4), np.nan), None)
    with pytest.raises(InputError, match="init_disp"):
        optimize_depth(frames, c2w, K, np.ones((3, 4, 4)), None)
    with pytest.raises(InputError, match="c2w"):
        optimize_depth(frames, c2w[:3], K, np.ones((4, 4, 4)), None)
    with pytest.raises(InputError, match="static_prob"):
        optimize_depth(frames, c2w, K, np.ones((4, 4, 4)), np.ones((2, 4, 4)))
    with pytest.raises(InputError, match="frames"):
        optimize_depth(frames[..., 0], c2w, K, np.ones((4, 4, 4)), None)
