"""The same code on a GPU: dense BA, the consistent-depth optimiser and a training step give the CPU's answer
on CUDA. Skipped without CUDA (CI has none); run by scripts/device_check.sh on a GPU."""

import numpy as np
import pytest
import torch

from videodepth.cvd import CVDConfig, optimize_depth
from videodepth.metrics import simulate_ba_init
from wildpose.ba import BAConfig, bundle_adjust
from wildpose.ba.problems import make_problem, pose_errors
from wildpose.synth import SceneConfig, generate

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")


def test_bundle_adjust_on_cuda_matches_cpu():
    pb = make_problem(9, 36, seed=1)
    p0, d0 = pb.perturbed(seed=11)
    cfg = BAConfig(iterations=1, lm=1e-8, ep=1e-8)
    out = {}
    for dev in ("cpu", "cuda"):
        poses, disps = p0.to(dev), d0.to(dev)
        args = [t.to(dev) for t in (pb.intrinsics, pb.targets, torch.ones_like(pb.targets))]
        eta = torch.full_like(disps, 1e-8)
        for _ in range(10):
            poses, disps = bundle_adjust(poses, disps, args[0], args[1], args[2], eta,
                                         pb.ii.to(dev), pb.jj.to(dev), t0=2, config=cfg)
        assert poses.device.type == dev and disps.device.type == dev
        out[dev] = (poses.cpu(), disps.cpu())
    rot, _ = pose_errors(out["cuda"][0], pb.poses)
    assert float(rot.max()) < 1e-3  # converged on the GPU too
    torch.testing.assert_close(out["cuda"][0], out["cpu"][0], atol=1e-6, rtol=1e-6)
    torch.testing.assert_close(out["cuda"][1], out["cpu"][1], atol=1e-6, rtol=1e-5)


def test_consistent_depth_on_cuda_matches_cpu():
    seq = generate(SceneConfig(height=120, width=160, frames=10, seed=0, dynamic=1))
    init = simulate_ba_init(seq.depth, factor=8, noise=0.15, scale_jitter=0.1, seed=0)
    static = 1.0 - seq.dynamic_mask[:, ::8, ::8].astype(np.float32)
    depth = {}
    for dev in ("cpu", "cuda"):
        cfg = CVDConfig(stage1_iters=30, stage2_iters=30, device=dev)
        depth[dev] = optimize_depth(seq.rgb, seq.c2w, seq.intrinsics, init, static, cfg).depth
    # Float32 reductions differ in order between devices; Adam carries that along a little.
    rel = np.abs(depth["cuda"] / depth["cpu"] - 1)
    assert np.median(rel) < 1e-3 and np.percentile(rel, 99) < 2e-2


def test_training_on_cuda_matches_cpu_and_runs(tmp_path):
    from wildpose.frontend.learned import LearnedFrontendConfig, learned_frontend
    from wildpose.nets import MASt3RBackbone, WildPoseConfig, WildPoseNet
    from wildpose.train import ClipConfig, SynthClips, TrainConfig, clip_loss, prepare_clip, train

    cc = ClipConfig(size=(64, 96), augment=False)
    rng = np.random.default_rng(0)
    clip = prepare_clip(SynthClips(cc).draw(rng), cc, rng)
    cfg = TrainConfig(stage="static", steps=2, batch=1, iters=3, clip=cc)
    torch.manual_seed(0)
    wcfg = WildPoseConfig.tiny()
    bb, net = MASt3RBackbone(wcfg.backbone), WildPoseNet(wcfg)
    losses = {}
    for dev in ("cpu", "cuda"):
        op, mk = learned_frontend(bb, net, dev, LearnedFrontendConfig(precision="float32", checkpoint=True))
        loss, _ = clip_loss(op, mk, clip.to(dev), cfg)
        losses[dev] = float(loss)
    assert losses["cuda"] == pytest.approx(losses["cpu"], rel=1e-3)
    # The trainer's own path (mixed precision on CUDA) runs and writes its files.
    metrics = train(net, bb, SynthClips(cc), tmp_path / "run", cfg, device="cuda", progress=False)
    assert np.isfinite(metrics["loss"]) and (tmp_path / "run" / "wildpose.pth").is_file()


def test_learned_frontend_release_precision_on_cuda():
    # The release's formats on a GPU: operator in float16 autocast, masks in float32; the
    # operator's outputs near the float32 run's, the masks equal to it up to float32 rounding.
    from wildpose.frontend.learned import LearnedFrontendConfig, learned_frontend
    from wildpose.nets import MASt3RBackbone, WildPoseConfig, WildPoseNet

    torch.manual_seed(0)
    wcfg = WildPoseConfig.tiny()
    bb, net = MASt3RBackbone(wcfg.backbone), WildPoseNet(wcfg)
    imgs = [torch.rand(3, 64, 96, device="cuda") for _ in range(2)]
    coords = torch.rand(2, 8, 12, 2, device="cuda") * 10
    out, seen = {}, {}
    for precision in ("float32", "release"):
        op, mk = learned_frontend(bb, net, "cuda", LearnedFrontendConfig(precision=precision))
        hook = net.update.gru.convz.register_forward_hook(
            lambda m, i, o, p=precision: seen.setdefault(p, o.dtype))
        per = [dict(op.encode(im), **mk.encode(im)) for im in imgs]
        fi = {k: torch.stack([per[0][k], per[1][k]]) for k in per[0]}
        fj = {k: torch.stack([per[1][k], per[0][k]]) for k in per[0]}
        with torch.no_grad():
            upd, _ = op.update(fi, fj, op.init_edges(fi, fj), coords, None)
        out[precision] = (upd, mk.init_edges(fi, fj)["mask"])
        hook.remove()
    assert seen == {"float32": torch.float32, "release": torch.float16}
    (u32, m32), (u16, m16) = out["float32"], out["release"]
    assert u16.target.dtype == torch.float32 and torch.isfinite(u16.target).all()
    torch.testing.assert_close(u16.target, u32.target, atol=0.05, rtol=0)
    torch.testing.assert_close(m16, m32, atol=1e-5, rtol=1e-5)
