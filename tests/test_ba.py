"""Dense BA: convergence to exact ground truth, robustness, agreement with scipy, gradients."""

import math

import numpy as np
import pytest
import scipy.optimize
import torch

from wildpose.ba import BAConfig, bundle_adjust
from wildpose.ba.problems import make_problem, pose_errors
from wildpose.errors import InputError
from wildpose.geometry import projective_transform, se3_exp, se3_mul

D = torch.float64
EXACT = BAConfig(iterations=1, lm=1e-8, ep=1e-8)


def run(problem, poses, disps, targets, weights, iters, cfg=EXACT, t0=2, **kw):
    eta = torch.full_like(problem.disps, 1e-8)
    for _ in range(iters):
        poses, disps = bundle_adjust(poses, disps, problem.intrinsics, targets, weights, eta,
                                     problem.ii, problem.jj, t0=t0, config=cfg, **kw)
    return poses, disps


def check_exact(problem, poses, disps, rot_tol=1e-3, trans_rel=1e-4, observed=None):
    """Poses at ground truth; disparities too, where some inlier observes them."""
    rot, centre = pose_errors(poses, problem.poses)
    assert float(rot.max()) < rot_tol, f"rotation error {float(rot.max())} deg"
    assert float(centre.max()) < trans_rel * problem.scene_scale, f"translation error {float(centre.max())}"
    rel = ((disps - problem.disps) / problem.disps).abs()
    if observed is not None:
        rel = rel[observed]
    assert float(rel.max()) < 1e-3, f"disparity error {float(rel.max())}"


@pytest.mark.parametrize("frames,edges,seed", [(6, 20, 0), (9, 36, 1), (12, 60, 2)])
def test_converges_to_ground_truth(frames, edges, seed):
    pb = make_problem(frames, edges, seed=seed)
    p0, d0 = pb.perturbed(seed=seed + 10)
    rot0, _ = pose_errors(p0, pb.poses)
    assert float(rot0.max()) > 2.9  # the start really is 3 degrees off
    p, d = run(pb, p0, d0, pb.targets, torch.ones_like(pb.targets), 10)
    check_exact(pb, p, d)


def _with_outliers(pb, frac=0.3, seed=0):
    g = torch.Generator().manual_seed(seed)
    bad = torch.rand(pb.targets.shape[:-1], generator=g, dtype=D) < frac
    junk = pb.targets + (torch.rand(pb.targets.shape, generator=g, dtype=D) - 0.5) * 40
    return torch.where(bad[..., None], junk, pb.targets), bad


def test_outliers_with_zero_weight_are_ignored():
    pb = make_problem(8, 30, seed=3)
    targets, bad = _with_outliers(pb)
    weights = (~bad).to(D)[..., None].expand(-1, -1, -1, 2).contiguous()
    p0, d0 = pb.perturbed(seed=4)
    p, d = run(pb, p0, d0, targets, weights, 10)
    observed = torch.zeros_like(pb.disps, dtype=torch.bool)
    observed.index_put_((pb.ii,), ~bad & pb.valid, accumulate=True)
    check_exact(pb, p, d, observed=observed)


ANNEALED = [2.0, 1.0, 0.5, 0.25, 0.1, 0.05] + [0.02] * 10  # kernel scale per GN step (px)


def test_robust_kernel_with_outliers_at_full_weight():
    """Cauchy IRLS, scale annealed over the steps, ignores 30 % gross outliers; the convex
    Huber kernel only reduces their pull (it cannot reject outliers this dense)."""
    pb = make_problem(8, 36, h=48, w=64, seed=5)
    targets, _ = _with_outliers(pb, seed=1)
    p0, d0 = pb.perturbed(seed=6)
    ones = torch.ones_like(targets)
    plain, _ = run(pb, p0, d0, targets, ones, len(ANNEALED))
    errors = {}
    for kernel in ("huber", "cauchy"):
        p, d = p0, d0
        for scale in ANNEALED:
            cfg = BAConfig(iterations=1, lm=1e-4, ep=1e-6, robust=kernel, robust_scale=scale)
            p, d = run(pb, p, d, targets, ones, 1, cfg=cfg)
        errors[kernel] = float(pose_errors(p, pb.poses)[0].max())
    plain_err = float(pose_errors(plain, pb.poses)[0].max())
    assert plain_err > 1.0
    assert errors["cauchy"] < 1e-2
    assert errors["huber"] < 0.1 * plain_err


def _cost(pb, poses, disps, targets, weights, cfg, prior=None):
    proj = projective_transform(poses, disps, pb.intrinsics, pb.ii, pb.jj)
    r = (targets - proj.coords) ** 2 * weights * cfg.weight_scale
    c = r.sum()
    if prior is not None:
        c = c + cfg.prior_weight * ((disps - prior) ** 2).sum()
    return float(c)


def test_final_cost_matches_scipy_least_squares():
    pb = make_problem(4, 8, h=6, w=8, seed=7)
    g = torch.Generator().manual_seed(2)
    targets = pb.targets + 0.3 * torch.randn(pb.targets.shape, generator=g, dtype=D)
    weights = 0.5 + torch.rand(pb.targets.shape, generator=g, dtype=D)
    prior = pb.disps * (1 + 0.05 * torch.randn(pb.disps.shape, generator=g, dtype=D))
    cfg = BAConfig(iterations=1, lm=1e-10, ep=1e-10)
    p0, d0 = pb.perturbed(trans=0.02, rot_deg=1, seed=8, fixed=1)
    eta = torch.zeros_like(pb.disps)
    p, d = p0, d0
    # With one fixed pose the scale is held by the prior alone, a weak direction along which
    # Gauss-Newton on a non-zero-residual problem converges linearly: take enough steps.
    for _ in range(200):
        p, d = bundle_adjust(p, d, pb.intrinsics, targets, weights, eta, pb.ii, pb.jj, t0=1,
                             prior=prior, prior_mask=torch.ones_like(prior), config=cfg)
    ours = _cost(pb, p, d, targets, weights, cfg, prior)

    n = pb.poses.shape[0]
    sw = torch.sqrt(weights * cfg.weight_scale)

    def residuals_t(x):
        xi = torch.cat([torch.zeros(1, 6, dtype=D), x[:6 * (n - 1)].reshape(n - 1, 6)])
        poses = se3_mul(se3_exp(xi), p0)
        disps = x[6 * (n - 1):].reshape(pb.disps.shape)
        proj = projective_transform(poses, disps, pb.intrinsics, pb.ii, pb.jj)
        r1 = ((targets - proj.coords) * sw).reshape(-1)
        r2 = (math.sqrt(cfg.prior_weight) * (disps - prior)).reshape(-1)
        return torch.cat([r1, r2])

    def residuals(x):
        return residuals_t(torch.from_numpy(x)).numpy()

    def jacobian(x):
        return torch.autograd.functional.jacobian(residuals_t, torch.from_numpy(x), vectorize=True).numpy()

    x0 = np.concatenate([np.zeros(6 * (n - 1)), d0.reshape(-1).numpy()])
    sol = scipy.optimize.least_squares(residuals, x0, jac=jacobian, method="trf", xtol=1e-15, ftol=1e-15, gtol=1e-15)
    theirs = float((sol.fun ** 2).sum())
    assert abs(ours - theirs) / theirs < 1e-8


def test_degenerate_inputs_do_not_produce_nan():
    # pure rotation: translation-free camera, disparities unobservable
    pb = make_problem(6, 16, seed=9, pure_rotation=True)
    p0, d0 = pb.perturbed(trans=0.0, rot_deg=2, seed=1, fixed=1)
    p, d = run(pb, p0, d0, pb.targets, torch.ones_like(pb.targets), 5, cfg=BAConfig(iterations=1), t0=1)
    assert torch.isfinite(p).all() and torch.isfinite(d).all()
    rot, _ = pose_errors(p, pb.poses)
    assert float(rot.max()) < 1e-2  # rotation is still observable
    # zero-weight edges
    pb = make_problem(5, 10, seed=10)
    p0, d0 = pb.perturbed(seed=2)
    p, d = run(pb, p0, d0, pb.targets, torch.zeros_like(pb.targets), 3, cfg=BAConfig(iterations=1))
    assert torch.isfinite(p).all() and torch.isfinite(d).all()
    assert torch.equal(p[:2], p0[:2])
    # a single edge; fixed poses never move
    single = make_problem(3, 1, seed=11)
    p0, d0 = single.perturbed(seed=3, fixed=1)
    p, d = run(single, p0, d0, single.targets, torch.ones_like(single.targets), 3,
               cfg=BAConfig(iterations=1), t0=1)
    assert torch.isfinite(p).all() and torch.isfinite(d).all()
    assert torch.equal(p[0], p0[0])


def test_motion_only_keeps_disparities_and_recovers_poses():
    pb = make_problem(6, 20, seed=12)
    p0, _ = pb.perturbed(seed=5)
    p, d = run(pb, p0, pb.disps, pb.targets, torch.ones_like(pb.targets), 6, motion_only=True)
    assert torch.equal(d, pb.disps)
    check_exact(pb, p, d)


def test_prior_fixes_scale_with_a_single_fixed_pose():
    pb = make_problem(6, 20, seed=13)
    p0, d0 = pb.perturbed(seed=7, fixed=1)
    p, d = run(pb, p0, d0, pb.targets, torch.ones_like(pb.targets), 10, t0=1, prior=pb.disps)
    check_exact(pb, p, d)


def test_sparse_and_dense_solvers_agree():
    pb = make_problem(10, 40, seed=14)
    p0, d0 = pb.perturbed(seed=9)
    w = torch.ones_like(pb.targets)
    eta = torch.full_like(pb.disps, 1e-4)
    out = [bundle_adjust(p0, d0, pb.intrinsics, pb.targets, w, eta, pb.ii, pb.jj, t0=1,
                         config=BAConfig(solver=s)) for s in ("dense", "sparse")]
    assert (out[0][0] - out[1][0]).abs().max() < 1e-9
    assert (out[0][1] - out[1][1]).abs().max() < 1e-9


def test_float32_converges():
    pb = make_problem(8, 30, seed=15, dtype=torch.float32)
    p0, d0 = pb.perturbed(seed=1)
    p, d = run(pb, p0, d0, pb.targets, torch.ones_like(pb.targets), 8, cfg=BAConfig(iterations=1, lm=1e-6, ep=1e-6))
    rot, centre = pose_errors(p, pb.poses)
    assert float(rot.max()) < 5e-3 and float(centre.max()) < 1e-3 * pb.scene_scale


def test_gradients_match_finite_differences():
    pb = make_problem(3, 3, h=3, w=4, seed=16)
    p0, d0 = pb.perturbed(trans=0.02, rot_deg=1, seed=2, fixed=1)
    g = torch.Generator().manual_seed(0)
    targets = (pb.targets + 0.1 * torch.randn(pb.targets.shape, generator=g, dtype=D)).requires_grad_()
    weights = (0.5 + torch.rand(pb.targets.shape, generator=g, dtype=D)).requires_grad_()
    eta = (0.01 + 0.01 * torch.rand(pb.disps.shape, generator=g, dtype=D)).requires_grad_()
    cfg = BAConfig(iterations=2, weight_scale=1.0, lm=1e-4, ep=1e-2)

    def f(t, w, e):
        p, d = bundle_adjust(p0, d0, pb.intrinsics, t, w, e, pb.ii, pb.jj, t0=1, config=cfg)
        return p, d

    assert torch.autograd.gradcheck(f, (targets, weights, eta), eps=1e-6, atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("mutate,name", [
    (lambda a: a.update(targets=a["targets"][:, :2]), "targets"),
    (lambda a: a.update(weights=a["weights"].float()), "weights"),
    (lambda a: a.update(eta=a["eta"][:2]), "eta"),
    (lambda a: a.update(disps=a["disps"][..., :3]), "targets"),
    (lambda a: a["targets"].__setitem__((0, 0, 0, 0), float("nan")), "targets"),
    (lambda a: a.update(ii=a["ii"].double()), "ii"),
    (lambda a: a.update(jj=a["jj"] + 100), "jj"),
    (lambda a: a.update(poses=a["poses"][:, :6]), "poses"),
])
def test_bad_input_names_the_tensor(mutate, name):
    pb = make_problem(4, 6, h=4, w=5, seed=17)
    args = dict(poses=pb.poses.clone(), disps=pb.disps.clone(), intrinsics=pb.intrinsics,
                targets=pb.targets.clone(), weights=torch.ones_like(pb.targets),
                eta=torch.ones_like(pb.disps), ii=pb.ii, jj=pb.jj)
    mutate(args)
    with pytest.raises(InputError, match=f"`{name}`"):
        bundle_adjust(**args)


def test_edges_linearised_in_chunks_give_the_same_step_and_gradients(monkeypatch):
    # A global BA linearises its edges a chunk at a time (bounded memory); the step and
    # its gradients must not depend on the chunking.
    import wildpose.ba.solver as solver

    pb = make_problem(8, 30, seed=17)
    p0, d0 = pb.perturbed(seed=3)
    weights = torch.ones_like(pb.targets).requires_grad_()
    eta = torch.full_like(pb.disps, 1e-4)

    def step():
        p, d = bundle_adjust(p0, d0, pb.intrinsics, pb.targets, weights, eta, pb.ii, pb.jj,
                             t0=1, config=BAConfig(iterations=2))
        (grad,) = torch.autograd.grad(p.sum() + d.sum(), weights)
        return p, d, grad

    whole = step()
    hw = pb.disps.shape[1] * pb.disps.shape[2]
    monkeypatch.setattr(solver, "_CHUNK_ELEMENTS", 2 * hw * 7)  # 7 edges a chunk
    assert len(solver._chunks(30, hw)) == 5
    for a, b in zip(whole, step()):
        assert torch.allclose(a, b, rtol=1e-12, atol=1e-12)


def test_damping_scale_scales_eta_and_speeds_up_weakly_observed_disparities():
    pb = make_problem(8, 24, seed=3)
    p0, d0 = pb.perturbed(seed=13)
    w = torch.ones_like(pb.targets)
    # Damping strong against the data term (weight_scale 1e-3), as for far points.
    eta = torch.full_like(pb.disps, 1e-2)

    def solve(cfg, eta, iters=3):
        p, d = p0, d0
        for _ in range(iters):
            p, d = bundle_adjust(p, d, pb.intrinsics, pb.targets, w, eta, pb.ii, pb.jj, t0=2, config=cfg)
        return p, d

    scaled = BAConfig(iterations=1, lm=1e-8, ep=1e-8, damping_scale=0.01)
    p_s, d_s = solve(scaled, eta)
    p_e, d_e = solve(EXACT, eta * 0.01)
    assert torch.equal(p_s, p_e) and torch.equal(d_s, d_e)
    _, d_damped = solve(EXACT, eta)
    err = lambda d: float(((d - pb.disps) / pb.disps).abs().median())  # noqa: E731
    assert err(d_s) < 0.2 * err(d_damped), f"{err(d_s)} vs {err(d_damped)}"
