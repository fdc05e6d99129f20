"""Training: the losses against hand-computed values, clips against the generator's exact
flow and masks, a tiny network learning to track a clip through the differentiable BA,
exact resume after an interruption, the stage's frozen modules, folders, and wp-train."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from wildpose.cli.train import main as wp_train
from wildpose.errors import InputError, MissingInputError, OutputExistsError
from wildpose.geometry import projective_transform, se3_exp, se3_identity, se3_mul
from wildpose.geometry.projective import pixel_grid
from wildpose.nets import MASt3RBackbone, WildPoseConfig, WildPoseNet, save_checkpoint
from wildpose.nets.checkpoint import expected_keys, load_wildpose_net
from wildpose.synth import SceneConfig, generate, write_tum
from wildpose.train import (
    ClipConfig,
    ClipFeed,
    FolderClips,
    RawClip,
    SynthClips,
    TrainConfig,
    clip_graph,
    flow_loss,
    iteration_weights,
    mask_loss,
    pose_loss,
    prepare_clip,
    residual_loss,
    sample_frames,
    train,
)
from wildpose.train.clips import disparity8

SIZE = (64, 96)


def _seq(dynamic=0, seed=1, frames=12, speed=12.0):
    return generate(SceneConfig(height=SIZE[0], width=SIZE[1], frames=frames, seed=seed,
                                speed_px=speed, dynamic=dynamic, coverage=0.3, texture_size=32))


def _raw(seq, walk) -> RawClip:
    t = len(walk)
    dyn = np.zeros((t, t) + seq.depth.shape[1:], dtype=bool)
    for a, i in enumerate(walk):
        for b, j in enumerate(walk):
            if a != b:
                dyn[a, b] = seq.flow(i, j)[2]  # the generator's own per-edge masks
    return RawClip(seq.rgb[walk], seq.depth[walk], seq.c2w[walk], seq.intrinsics, dyn, True)


def test_iteration_weights_grow_to_one_at_the_last_iteration():
    w = iteration_weights(15, 0.9)
    assert len(w) == 15 and w[-1] == 1.0
    assert w[0] == pytest.approx(0.9 ** 14)
    assert all(b / a == pytest.approx(1 / 0.9) for a, b in zip(w, w[1:]))


def test_pose_loss_is_half_the_summed_geodesic_errors():
    gt = se3_identity(3)
    gt[1, 0], gt[2, 2] = 0.3, 0.5
    ii, jj = torch.tensor([0, 1, 0]), torch.tensor([1, 2, 2])
    loss, _ = pose_loss(gt, gt, ii, jj)
    assert float(loss) < 1e-5
    # Rotating every estimate about the world origin (a gauge change) keeps the relative
    # poses: the loss ignores it.
    g = se3_exp(torch.tensor([0.1, -0.2, 0.3, 0.2, 0.1, -0.3]))
    loss, _ = pose_loss(se3_mul(gt, g[None].expand(3, 7)), gt, ii, jj)
    assert float(loss) < 1e-5
    # Frame 2 turned by 2 degrees about its own z and moved 5 cm along x: the edges into
    # and out of it carry (tau, phi) of those sizes, the edge 0 -> 1 none.
    turn = se3_exp(torch.tensor([0.05, 0.0, 0.0, 0.0, 0.0, math.radians(2)]))
    est = gt.clone()
    est[2] = se3_mul(turn, gt[2])
    loss, metrics = pose_loss(est, gt, ii, jj)
    edges = torch.stack([ii, jj], 1).tolist()
    touched = sum(2 in e for e in edges)
    rot = math.radians(2)
    assert metrics["rot_deg"] == pytest.approx(2 * touched / len(edges), rel=1e-3)
    tau = metrics["trans"] * len(edges) / touched
    assert float(loss) == pytest.approx(0.5 * touched / len(edges) * (tau + rot), rel=1e-4)
    assert 0.04 < tau < 0.06
    # Finite gradient at the ground truth (a plain norm's is undefined there).
    est = gt.clone().requires_grad_(True)
    pose_loss(est, gt, ii, jj)[0].backward()
    assert torch.isfinite(est.grad).all()


def test_flow_loss_measures_the_induced_flow_error():
    h, w = 8, 12
    k8 = torch.tensor([10.0, 10.0, 5.5, 3.5])
    gt = se3_identity(2)
    gt[1, 0] = -0.2  # camera 1 moved 0.2 along x
    disps = torch.full((2, h, w), 0.5)  # a plane at 2 m: the flow is 10 * 0.2 / 2 = 1 px
    ii, jj = torch.tensor([0, 1]), torch.tensor([1, 0])
    loss, m = flow_loss(gt, disps, gt, disps, k8, ii, jj)
    assert float(loss) < 1e-6 and m["flow_1px"] == 1.0
    # The estimate sees the plane at 4 m: its flow is half the truth's, 0.5 px off.
    loss, m = flow_loss(gt, disps / 2, gt, disps, k8, ii, jj)
    assert float(loss) == pytest.approx(0.5, rel=1e-4) and m["flow_1px"] == 1.0
    # Pixels without ground-truth depth do not count.
    holes = disps.clone()
    holes[:, :, :6] = 0
    est = disps.clone()
    est[:, :, :6] = 3.0
    loss, _ = flow_loss(gt, est, gt, holes, k8, ii, jj)
    assert float(loss) < 1e-6


def test_residual_and_mask_losses():
    target = torch.zeros(2, 3, 4, 2)
    coords = torch.zeros_like(target)
    coords[0, ..., 0] = 1.0  # edge 0: 1 px off in u
    coords[1] = 5.0
    valid = torch.ones(2, 3, 4, dtype=torch.bool)
    valid[1] = False
    assert float(residual_loss(target, coords, valid)) == pytest.approx(0.5)
    p = torch.tensor([[0.9, 0.2]])
    y = torch.tensor([[1.0, 0.0]])
    expect = -(math.log(0.9) + math.log(0.8)) / 2
    assert float(mask_loss(p, y)) == pytest.approx(expect, rel=1e-5)


def test_sampled_frames_are_the_flow_range_apart():
    seq = _seq(frames=24, speed=20.0)
    rng = np.random.default_rng(0)
    walk = sample_frames(seq.c2w, disparity8(seq.depth), seq.intrinsics, 7, (6.0, 14.0), 6, rng)
    assert walk is not None and len(walk) == 7
    steps = np.diff(walk)
    assert (steps >= 1).all() and (steps <= 6).all()
    for i, j in zip(walk, walk[1:]):
        flow, occluded, _ = seq.flow(i, j)  # exact, independent of the sampler's estimate
        back, occ_back, _ = seq.flow(j, i)
        mean = 0.5 * (np.linalg.norm(flow[~occluded], axis=-1).mean()
                      + np.linalg.norm(back[~occ_back], axis=-1).mean())
        assert 6.0 * 0.8 <= mean <= 14.0 * 1.2, (i, j, mean)
    assert sample_frames(seq.c2w, disparity8(seq.depth), seq.intrinsics, 7, (500.0, 600.0), 6,
                         rng) is None


def test_prepared_clip_geometry_matches_the_exact_flow_after_zoom_and_crop():
    """The clip's 1/8-res poses, disparities and intrinsics induce the generator's exact flow
    after the random zoom and crop (so the intrinsics follow the images), and its per-edge
    static maps are the generator's masks pooled to 1/8."""
    seq = _seq(dynamic=2, seed=3)
    walk = [0, 2, 4]
    raw = _raw(seq, walk)
    cfg = ClipConfig(size=(48, 80), max_zoom=0.25, augment=True)
    clip = prepare_clip(raw, cfg, np.random.default_rng(5))
    assert clip.images.shape == (3, 3, 48, 80) and clip.disps.shape == (3, 6, 10)
    assert 0 <= float(clip.images.min()) and float(clip.images.max()) <= 1
    # Where training pixels come from: scale s, crop offset (recovered from the intrinsics).
    s = float(clip.intrinsics[0]) * 8 / seq.intrinsics[0]
    ox = (seq.intrinsics[2] + 0.5) * s - 0.5 - ((float(clip.intrinsics[2]) + 0.5) * 8 - 0.5)
    oy = (seq.intrinsics[3] + 0.5) * s - 0.5 - ((float(clip.intrinsics[3]) + 0.5) * 8 - 0.5)
    assert s >= max(48 / SIZE[0], 80 / SIZE[1]) and ox >= -1e-6 and oy >= -1e-6
    flow, occluded, moved = seq.flow(walk[0], walk[1])
    ii, jj = torch.tensor([0]), torch.tensor([1])
    induced = projective_transform(clip.poses, clip.disps, clip.intrinsics, ii, jj).coords[0] \
        - pixel_grid(6, 10)
    # The 1/8 cell centres in source pixels, and the exact flow there, in 1/8-res pixels.
    g = pixel_grid(6, 10)
    src = ((8 * g + 3.5 + torch.tensor([ox, oy]) + 0.5) / s - 0.5).float()
    norm = torch.stack([2 * src[..., 0] / (SIZE[1] - 1) - 1, 2 * src[..., 1] / (SIZE[0] - 1) - 1], -1)
    exact = F.grid_sample(torch.from_numpy(flow).permute(2, 0, 1)[None], norm[None],
                          align_corners=True)[0].permute(1, 2, 0) * s / 8
    keep = F.grid_sample(torch.from_numpy((~occluded & ~moved).astype(np.float32))[None, None],
                         norm[None], align_corners=True)[0, 0] > 0.99
    err = (induced - exact).norm(dim=-1)[keep]
    assert keep.sum() > 20 and float(err.median()) < 0.05
    # Static maps: the exact masks of edge (0, 1), resampled the same way.
    ref = F.grid_sample(torch.from_numpy((~moved).astype(np.float32))[None, None], norm[None],
                        align_corners=True)[0, 0]
    assert float((clip.static[0, 1] - ref).abs().median()) < 0.01
    assert float(clip.static[0, 1].min()) < 0.5  # moving objects are in view
    assert float(clip.static[1, 0].min()) < 0.5


def _tiny(seed=0):
    torch.manual_seed(seed)
    cfg = WildPoseConfig.tiny()
    return MASt3RBackbone(cfg.backbone), WildPoseNet(cfg)


class _Fixed:
    """A source that gives the same raw clip every time (and can be interrupted)."""

    def __init__(self, raw, interrupt_at=None):
        self.raw, self.calls, self.interrupt_at = raw, 0, interrupt_at

    def draw(self, rng):
        self.calls += 1
        if self.calls == self.interrupt_at:
            raise KeyboardInterrupt
        return self.raw


def _static_raw():
    seq = _seq(seed=1, frames=8)
    return _raw(seq, list(range(7)))


def test_training_teaches_a_tiny_operator_to_track_through_the_ba(tmp_path):
    bb, net = _tiny()
    cc = ClipConfig(size=SIZE, augment=False)
    cfg = TrainConfig(stage="static", steps=60, batch=1, iters=3, lr=3e-3, clip=cc,
                      val_clips=1, val_every=30)
    train(net, bb, _Fixed(_static_raw()), tmp_path / "run", cfg, progress=False)
    lines = [json.loads(x) for x in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    log = [r for r in lines if "loss" in r]
    val = [r for r in lines if "val_rot_deg" in r]
    assert len(log) == 60 and log[-1]["step"] == 60
    assert [r["step"] for r in val] == [0, 30, 60]
    assert val[-1]["val_rot_deg"] < 0.4 * val[0]["val_rot_deg"]
    first, last = log[0], np.mean([r["rot_deg"] for r in log[-5:]])
    # Random weights leave the poses where they started (frame 1's pose for all); trained,
    # the BA places them to a fraction of that error, and the induced flow follows.
    assert last < 0.4 * first["rot_deg"], (first["rot_deg"], last)
    assert np.mean([r["loss"] for r in log[-5:]]) < 0.4 * first["loss"]
    assert np.mean([r["flow_px"] for r in log[-5:]]) < 0.4 * first["flow_px"]
    assert log[-1]["lr"] == 0.0 and max(r["lr"] for r in log) == pytest.approx(3e-3)
    loaded = load_wildpose_net(tmp_path / "run" / "wildpose.pth")
    for a, b in zip(loaded.state_dict().values(), net.state_dict().values()):
        torch.testing.assert_close(a, b)


def test_an_interrupted_run_resumes_exactly(tmp_path):
    raw = _static_raw()
    cc = ClipConfig(size=SIZE, augment=True)
    cfg = TrainConfig(stage="static", steps=4, batch=1, iters=2, clip=cc, save_every=100)
    bb, straight = _tiny()
    train(straight, bb, _Fixed(raw), tmp_path / "straight", cfg, progress=False)

    _, net = _tiny()
    with pytest.raises(KeyboardInterrupt):
        train(net, bb, _Fixed(raw, interrupt_at=3), tmp_path / "resumed", cfg, progress=False)
    saved = torch.load(tmp_path / "resumed" / "state.pt", weights_only=True)
    assert saved["step"] == 2  # the two finished steps were kept
    with pytest.raises(OutputExistsError):
        train(net, bb, _Fixed(raw), tmp_path / "resumed", cfg, progress=False)
    with open(tmp_path / "resumed" / "log.jsonl", "a") as f:  # logged, killed before saving
        f.write(json.dumps({"step": 3, "loss": 1.0}) + "\n")
    _, net = _tiny(seed=9)  # other weights: resume must replace them (same frozen backbone)
    train(net, bb, _Fixed(raw), tmp_path / "resumed", cfg, resume=True, progress=False)
    for (k, a), b in zip(straight.state_dict().items(), net.state_dict().values()):
        assert torch.equal(a, b), k
    lines = (tmp_path / "resumed" / "log.jsonl").read_text().splitlines()
    assert [json.loads(x)["step"] for x in lines] == [1, 2, 3, 4]
    with pytest.raises(InputError, match="same stage and steps"):
        train(net, bb, _Fixed(raw), tmp_path / "resumed",
              TrainConfig(stage="static", steps=8, clip=cc), resume=True, progress=False)


def test_mask_stage_trains_the_detector_alone_on_annotated_masks(tmp_path):
    seq = _seq(dynamic=2, seed=3, frames=12)
    raw = _raw(seq, [0, 1, 2, 3])
    bb, net = _tiny()
    before = {k: v.clone() for k, v in net.state_dict().items()}
    cfg = TrainConfig(stage="mask", steps=2, batch=1, iters=2, clip=ClipConfig(size=SIZE, frames=4))
    metrics = train(net, bb, _Fixed(raw), tmp_path / "run", cfg, progress=False)
    assert metrics["mask_bce"] > 0 and "flow_px" not in metrics
    changed = {k.split(".")[0] for k, v in net.state_dict().items()
               if v.dtype.is_floating_point and not torch.equal(v, before[k])}
    assert changed == {"motion_mask_detector"}


def test_clip_graph_links_neighbours_both_ways():
    raw = _static_raw()
    clip = prepare_clip(raw, ClipConfig(size=SIZE, augment=False), np.random.default_rng(0))
    ii, jj = clip_graph(clip)
    pairs = set(zip(ii.tolist(), jj.tolist()))
    assert all((j, i) in pairs for i, j in pairs)
    assert all((i, i + 1) in pairs for i in range(6)) and all((i, i + 2) in pairs for i in range(5))
    assert len(pairs) <= 24


def test_folder_clips_read_what_wp_synth_writes(tmp_path):
    seq = _seq(dynamic=2, seed=3, frames=12, speed=20.0)
    write_tum(seq, tmp_path / "scene", video=False)
    cc = ClipConfig(size=SIZE, frames=4, flow_range=(4.0, 40.0), augment=False)
    source = FolderClips([tmp_path / "scene"], cc)
    raw = source.draw(np.random.default_rng(0))
    assert raw.rgb.shape == (4,) + SIZE + (3,) and raw.has_masks
    # The walk's frames: find them by their images, then compare poses and depth.
    idx = [int(np.argmin([np.abs(f.astype(int) - g.astype(int)).sum() for g in seq.rgb]))
           for f in raw.rgb]
    np.testing.assert_allclose(raw.c2w, seq.c2w[idx], atol=1e-5)
    np.testing.assert_allclose(raw.depth, seq.depth[idx], atol=2e-4)  # 16-bit PNG at 1/5000 m
    np.testing.assert_array_equal(raw.dynamic[0, 1], seq.dynamic_mask[idx[0]])
    (tmp_path / "scene" / "intrinsics.txt").unlink()
    with pytest.raises(MissingInputError, match="intrinsics.txt"):
        FolderClips([tmp_path / "scene"], cc)


def test_synth_clips_draw_static_or_dynamic_clips():
    cc = ClipConfig(size=SIZE, frames=4, flow_range=(4.0, 40.0))
    raw = SynthClips(cc, dynamic=(1, 2), sequence_frames=12).draw(np.random.default_rng(1))
    assert raw.rgb.shape[0] == 4 and raw.dynamic.shape == (4, 4) + SIZE
    assert raw.dynamic.any()
    raw = SynthClips(cc, dynamic=(0, 0), sequence_frames=12).draw(np.random.default_rng(2))
    assert raw.dynamic is None
    with pytest.raises(InputError):
        SynthClips(cc, sequence_frames=3)


def test_wp_train_command(tmp_path, capsys):
    torch.manual_seed(0)
    cfg = WildPoseConfig.tiny()
    save_checkpoint(MASt3RBackbone(cfg.backbone), tmp_path / "bb.pth")
    out = tmp_path / "run"
    args = ["--stage", "static", "--backbone", str(tmp_path / "bb.pth"), "--out", str(out),
            "--net-size", "tiny", "--size", "64", "96", "--steps", "1", "--batch", "1",
            "--iters", "2", "--frames", "4", "--val-clips", "1", "--quiet"]
    assert wp_train(args) == 0
    lines = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in lines if "val_rot_deg" in r] == [0, 1]
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["step"] == 1 and (out / "wildpose.pth").is_file()
    load_wildpose_net(out / "wildpose.pth")  # loads strictly
    # In the release's layout: its loader reads 'model_state_dict' and these names.
    saved = torch.load(out / "wildpose.pth", weights_only=True)
    assert set(saved["model_state_dict"]) == set(expected_keys("wildpose_v0"))
    assert wp_train(args) == 2
    assert "not empty" in capsys.readouterr().err
    assert wp_train(args[:-1] + ["--resume", "--quiet"]) == 0  # already at its last step
    bad = args.copy()
    bad[bad.index("96")] = "90"
    assert wp_train(bad[:bad.index("--out") + 1] + [str(tmp_path / "b")] + bad[bad.index("--out") + 2:]) == 2
    assert "multiples of 16" in capsys.readouterr().err
    assert wp_train(["--stage", "static", "--backbone", str(tmp_path / "missing.pth"),
                     "--out", str(tmp_path / "c"), "--quiet"]) == 2
    # Full-size networks on the tiny backbone: a named mismatch, not a crash, no folder.
    full = args.copy()
    full[full.index("tiny")] = "full"
    full[full.index(str(out))] = str(tmp_path / "d")
    assert wp_train(full) == 2
    assert "backbone" in capsys.readouterr().err and not (tmp_path / "d").exists()


def test_clip_workers_make_the_same_clips_as_the_main_process():
    cc = ClipConfig(size=SIZE, frames=4)
    source = SynthClips(cc, dynamic=(1, 1), sequence_frames=12)
    with ClipFeed(source, cc, seed=3, batch=2) as inline, \
            ClipFeed(source, cc, seed=3, batch=2, workers=2) as pooled:
        for step in (0, 1):
            for a, b in zip(inline.clips(step), pooled.clips(step)):
                assert torch.equal(a.images, b.images) and torch.equal(a.static, b.static)
                assert torch.equal(a.poses, b.poses) and torch.equal(a.disps, b.disps)
    first = ClipFeed(source, cc, seed=3, batch=2).clips(0)
    assert not torch.equal(first[0].images, first[1].images)  # each clip its own draw


def test_recomputing_activations_gives_the_same_gradients():
    from wildpose.frontend.learned import LearnedFrontendConfig, learned_frontend
    from wildpose.train import clip_loss

    clip = prepare_clip(_static_raw(), ClipConfig(size=SIZE, augment=False), np.random.default_rng(0))
    grads = []
    for checkpoint in (False, True):
        bb, net = _tiny()
        op, mk = learned_frontend(bb, net, "cpu", LearnedFrontendConfig(checkpoint=checkpoint))
        loss, _ = clip_loss(op, mk, clip, TrainConfig(stage="static", iters=3))
        loss.backward()
        grads.append({n: p.grad for n, p in net.named_parameters() if p.grad is not None})
    assert grads[0].keys() == grads[1].keys() and len(grads[0]) > 20
    for n, g in grads[0].items():
        torch.testing.assert_close(grads[1][n], g, rtol=1e-4, atol=1e-7, msg=n)


def test_folder_clips_on_real_posed_rgbd_warp_one_view_onto_another(shared_data):
    """hololens-000 (rgb/, depth/ in mm, poses.txt, K.txt): after the random zoom and crop,
    the clip's ground-truth poses, disparities and intrinsics carry frame 1's pixels onto
    frame 0's (the photometric error at the true correspondences is far below that of the
    unwarped images), so every convention on the way agrees on real data."""
    folder = shared_data / "hololens-000"
    if not folder.is_dir():
        pytest.skip("hololens-000 not in ../shared/data")
    cc = ClipConfig(size=(192, 256), frames=3, max_gap=4)
    raw = FolderClips([folder], cc).draw(np.random.default_rng(4))
    assert not raw.has_masks and raw.dynamic is None
    clip = prepare_clip(raw, replace(cc, augment=False, max_zoom=0.25), np.random.default_rng(1))
    h, w = clip.disps.shape[1:]
    small = F.avg_pool2d(clip.images, 8)  # [T, 3, h, w], the 1/8 cells' colours
    proj = projective_transform(clip.poses, clip.disps, clip.intrinsics, torch.tensor([0]),
                                torch.tensor([1]))
    xy = proj.coords[0]
    grid = torch.stack([2 * xy[..., 0] / (w - 1) - 1, 2 * xy[..., 1] / (h - 1) - 1], -1)
    warped = F.grid_sample(small[1:2], grid[None], align_corners=True)[0]
    inside = proj.valid[0] & (clip.disps[0] > 0) & (grid.abs() < 0.95).all(-1)
    assert inside.float().mean() > 0.3
    err_warp = (warped - small[0]).abs().mean(0)[inside].mean()
    err_none = (small[1] - small[0]).abs().mean(0)[inside].mean()
    assert float(err_warp) < 0.3 * float(err_none), (float(err_warp), float(err_none))


def test_a_clip_with_a_non_finite_loss_is_left_out(tmp_path, caplog, monkeypatch):
    import wildpose.train.trainer as trainer

    real = trainer.clip_loss

    def blown_up(*args):  # stands for a numerical blow-up somewhere in the unroll
        loss, metrics = real(*args)
        return loss * float("nan"), metrics

    monkeypatch.setattr(trainer, "clip_loss", blown_up)
    bb, net = _tiny()
    before = {k: v.clone() for k, v in net.state_dict().items()}
    cfg = TrainConfig(stage="static", steps=1, batch=1, iters=2, clip=ClipConfig(size=SIZE, augment=False))
    train(net, bb, _Fixed(_static_raw()), tmp_path / "run", cfg, progress=False)
    line = json.loads((tmp_path / "run" / "log.jsonl").read_text().splitlines()[-1])
    assert line["step"] == 1 and line["clips"] == 0
    assert "non-finite loss" in caplog.text
    assert all(torch.equal(v, before[k]) for k, v in net.state_dict().items())
