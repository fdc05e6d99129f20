"""The learned frontend behind the contracts: tiny networks with random weights running
operator + masker + differentiable BA on a short synthetic sequence, gradients to the
trainable parameters, checkpoint files, the encode cache, and the MoGe-2 provider."""

from __future__ import annotations

import textwrap

import pytest
import torch
import torch.nn.functional as F

from wildpose.ba import BAConfig, bundle_adjust
from wildpose.contracts import DepthPrior, MotionMasker, UpdateOperator
from wildpose.errors import InputError, MissingInputError
from wildpose.frontend.learned import (
    LearnedFrontendConfig,
    MissingPackageError,
    MoGe2DepthPrior,
    build_learned_frontend,
    learned_frontend,
)
from wildpose.geometry import projective_transform, se3_identity
from wildpose.nets import (
    CheckpointMismatchError,
    MASt3RBackbone,
    MASt3RConfig,
    WildPoseConfig,
    WildPoseNet,
    save_checkpoint,
)

H, W = 64, 96
FX = 80.0
DEPTH = 2.0
SHIFTS = (0.0, 0.1, 0.2)  # camera x positions (m): 4 px per 0.1 m at full resolution


def _sequence():
    """Frames of a textured fronto-parallel plane at 2 m seen by a camera moving along x,
    the w2c ground-truth poses, and the 1/8-resolution intrinsics."""
    g = torch.Generator().manual_seed(0)
    tex = F.avg_pool2d(torch.rand(1, 3, 2 * H, 2 * W, generator=g), 5, 1, 2)
    tex = (tex - tex.min()) / (tex.max() - tex.min())
    frames = []
    for tx in SHIFTS:
        shift = FX * tx / DEPTH  # pixels the scene moves left
        v, u = torch.meshgrid(torch.arange(H, dtype=torch.float32),
                              torch.arange(W, dtype=torch.float32), indexing="ij")
        x = (u + shift + W / 2) / (2 * W) * 2 - 1
        y = (v + H / 2) / (2 * H) * 2 - 1
        grid = torch.stack([x, y], -1)[None]
        frames.append(F.grid_sample(tex, grid, align_corners=False)[0].clamp(0, 1))
    gt = se3_identity(len(SHIFTS))
    gt[:, 0] = -torch.tensor(SHIFTS)
    s = 1 / 8
    # Principal point at the image centre ((W - 1) / 2), scaled by the conventions' rule.
    k8 = torch.tensor([FX * s, FX * s, W / 2 * s - 0.5, H / 2 * s - 0.5])
    return frames, gt, k8


def _tiny(seed=0, **kw):
    torch.manual_seed(seed)
    cfg = WildPoseConfig.tiny()
    return MASt3RBackbone(cfg.backbone), WildPoseNet(cfg), LearnedFrontendConfig(**kw)


def _gather(per_frame, idx):
    return {k: torch.stack([per_frame[i][k] for i in idx.tolist()]) for k in per_frame[0]}


def _run(op, mk, frames, k8, iters=3):
    """The tracker's inner loop on a fixed graph, straight on the contracts."""
    per_frame = [dict(op.encode(im), **mk.encode(im), image=im) for im in frames]
    n, h, w = len(frames), frames[0].shape[1] // 8, frames[0].shape[2] // 8
    fwd = torch.arange(n - 1)
    ii = torch.stack([fwd, fwd + 1], 1).flatten()  # (0,1), (1,0), (1,2), (2,1), ...
    jj = torch.stack([fwd + 1, fwd], 1).flatten()
    fi, fj = _gather(per_frame, ii), _gather(per_frame, jj)
    fi["index"] = ii
    state, mstate = op.init_edges(fi, fj), mk.init_edges(fi, fj)
    poses = se3_identity(n)
    disps = torch.full((n, h, w), 0.5)
    masks = []
    for _ in range(iters):
        proj = projective_transform(poses, disps, k8, ii, jj)
        upd, state = op.update(fi, fj, state, proj.coords, proj.valid)
        m = mk.mask(fi, fj, mstate, upd, proj.coords, proj.valid)
        masks.append(m)
        counts = torch.bincount(ii, minlength=n).clamp(min=1).to(disps.dtype)
        eta = torch.zeros(n, h, w).index_add(0, ii, upd.damping) / counts[:, None, None]
        poses, disps = bundle_adjust(poses, disps, k8, upd.target, upd.weight * m[..., None],
                                     eta, ii, jj, t0=1, config=BAConfig(iterations=2))
    return poses, disps, upd, masks


def test_learned_frontend_runs_end_to_end_with_random_weights():
    frames, _, k8 = _sequence()
    bb, net, cfg = _tiny()
    op, mk = learned_frontend(bb, net, "cpu", cfg)
    assert isinstance(op, UpdateOperator) and isinstance(mk, MotionMasker)
    with torch.no_grad():
        poses, disps, upd, masks = _run(op, mk, frames, k8)
    h, w = H // 8, W // 8
    assert upd.target.shape == upd.weight.shape == (4, h, w, 2)
    assert upd.damping.shape == (4, h, w) and upd.upmask.shape == (4, 576, h, w)
    assert torch.isfinite(poses).all() and torch.isfinite(disps).all()
    torch.testing.assert_close(poses[0], se3_identity(1)[0])  # gauge held
    assert (poses[1:] - se3_identity(2)).abs().max() > 1e-6  # BA moved the free poses
    assert (disps >= 1e-3).all()
    for m in masks:
        assert m.shape == (4, h, w) and 0 <= m.min() and m.max() <= 1
    torch.testing.assert_close(masks[0], masks[-1])  # one mask per edge, made at init
    # Edges 1 and 2 leave keyframe 1: one damping map (DROID's per-frame aggregation).
    torch.testing.assert_close(upd.damping[1], upd.damping[2])
    assert torch.isfinite(upd.weight).all() and 0 < upd.weight.min() and upd.weight.max() < 1


def test_learned_frontend_on_a_synth_sequence():
    from wildpose.synth.config import SceneConfig
    from wildpose.synth.sequence import generate

    seq = generate(SceneConfig(height=H, width=W, frames=4, texture_size=64))
    frames = [torch.from_numpy(f).permute(2, 0, 1).float() / 255 for f in seq.rgb]
    fx, fy, cx, cy = seq.intrinsics
    k8 = torch.tensor([fx / 8, fy / 8, (cx + 0.5) / 8 - 0.5, (cy + 0.5) / 8 - 0.5],
                      dtype=torch.float32)
    bb, net, cfg = _tiny(seed=6)
    op, mk = learned_frontend(bb, net, "cpu", cfg)
    with torch.no_grad():
        poses, disps, upd, masks = _run(op, mk, frames, k8, iters=2)
    assert upd.target.shape == (6, H // 8, W // 8, 2) and masks[-1].shape == (6, H // 8, W // 8)
    assert torch.isfinite(poses).all() and torch.isfinite(disps).all()
    assert (poses[1:] - se3_identity(3)).abs().max() > 1e-6


def test_gradients_reach_operator_and_detector_through_ba():
    frames, gt, k8 = _sequence()
    bb, net, cfg = _tiny(seed=1)
    op, mk = learned_frontend(bb, net, "cpu", cfg)
    poses, _, _, _ = _run(op, mk, frames, k8, iters=2)
    loss = (poses[1:, :3] - gt[1:, :3]).square().sum()
    loss.backward()

    def exempt(name):
        # The upsampling logits do not feed BA; refinenet4's first residual unit is unused
        # (as in the release); an instance norm cancels the biases of the convolutions
        # before it (their gradient is zero up to rounding).
        parts = name.split(".")
        return name.startswith(("update.agg.upmask.",
                                "motion_mask_detector.dpt.scratch.refinenet4.resConfUnit1.")) or (
            parts[0] == "fnet" and parts[1] in ("conv1", "layer1", "up") and parts[-1] == "bias")

    no_grad = [n for n, p in net.named_parameters() if not exempt(n) and (
        p.grad is None or not torch.isfinite(p.grad).all() or p.grad.abs().max() == 0)]
    assert not no_grad, no_grad
    assert all(torch.isfinite(p.grad).all() for p in net.parameters() if p.grad is not None)
    for prefix in ("fnet.", "cnet.", "update.gru.", "update.delta.", "update.weight.",
                   "update.agg.eta.", "motion_mask_detector.dpt.act_postprocess.",
                   "motion_mask_detector.dpt.downsample_l0.", "motion_mask_detector.dpt.head."):
        assert any(n.startswith(prefix) for n, _ in net.named_parameters())
        assert not any(n.startswith(prefix) for n in no_grad)
    assert all(p.grad is None for p in bb.parameters())  # frozen backbone


def test_feature_correlation_mode_matches_volume_mode():
    frames, _, k8 = _sequence()
    outs = []
    for corr in ("volume", "features"):
        bb, net, cfg = _tiny(seed=2, corr=corr)
        op, mk = learned_frontend(bb, net, "cpu", cfg)
        with torch.no_grad():
            outs.append(_run(op, mk, frames, k8, iters=2))
    torch.testing.assert_close(outs[0][0], outs[1][0], atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(outs[0][2].target, outs[1][2].target, atol=1e-4, rtol=1e-4)


def test_mixed_precision_path_keeps_float32_outputs(monkeypatch):
    # The CUDA bfloat16 policy, exercised with CPU autocast (same code, other device).
    from wildpose.frontend import learned

    frames, _, k8 = _sequence()
    real = learned.autocast_dtype
    outs = []
    for amp in (False, True):
        if amp:
            monkeypatch.setattr(learned, "autocast_dtype", lambda p, d, part: real(p, "cuda", part))
        bb, net, cfg = _tiny(seed=5, precision="bfloat16")
        op, mk = learned_frontend(bb, net, "cpu", cfg)
        with torch.no_grad():
            outs.append(_run(op, mk, frames, k8, iters=2))
    (_, _, upd32, m32), (poses16, _, upd16, m16) = outs
    assert upd16.target.dtype == upd16.weight.dtype == m16[0].dtype == torch.float32
    assert torch.isfinite(poses16).all()
    torch.testing.assert_close(upd16.target, upd32.target, atol=0.05, rtol=0)
    torch.testing.assert_close(m16[0], m32[0], atol=0.02, rtol=0)


def test_padding_crop_batching_and_encode_cache(monkeypatch):
    bb, net, cfg = _tiny(seed=3, edge_chunk=1)
    op, mk = learned_frontend(bb, net, "cpu", cfg)
    calls = []
    real = bb.encode
    monkeypatch.setattr(bb, "encode", lambda x: calls.append(x.shape) or real(x))
    imgs = [torch.rand(3, 56, 88) for _ in range(2)]  # not multiples of 16: padded, cropped
    per_frame = [dict(op.encode(im), **mk.encode(im), image=im) for im in imgs]
    assert calls == [(1, 3, 64, 96)] * 2  # one backbone run per image, padded to 16
    assert per_frame[0]["fmap"].shape == (16, 7, 11)
    assert per_frame[0]["mast3r_tokens"].shape == (32, 4, 6)
    ii, jj = torch.tensor([0, 1, 0]), torch.tensor([1, 0, 1])
    fi, fj = _gather(per_frame, ii), _gather(per_frame, jj)
    one_by_one = mk.init_edges(fi, fj)["mask"]
    mk.config.edge_chunk = 8
    batched = mk.init_edges(fi, fj)["mask"]
    assert one_by_one.shape == (3, 7, 11)
    torch.testing.assert_close(one_by_one, batched, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(batched[0], batched[2])
    with pytest.raises(InputError, match="multiple of 8"):
        op.encode(torch.rand(3, 60, 88))
    del fi["image_hw"]
    with pytest.raises(InputError, match="'image_hw'"):
        mk.init_edges(fi, fj)


def test_build_from_checkpoint_files_and_backbone_mismatch(tmp_path):
    bb, net, _ = _tiny(seed=4)
    save_checkpoint(bb, tmp_path / "mast3r.pth")
    save_checkpoint(net, tmp_path / "wildpose.pth")
    op, mk = build_learned_frontend(tmp_path / "wildpose.pth", tmp_path / "mast3r.pth")
    img = torch.rand(3, 64, 96)
    torch.testing.assert_close(op.encode(img)["fmap"],
                               learned_frontend(bb, net)[0].encode(img)["fmap"])
    other = MASt3RBackbone(MASt3RConfig(enc_dim=48, enc_depth=1, enc_heads=2, dec_dim=24,
                                        dec_depth=3, dec_heads=2))
    with pytest.raises(CheckpointMismatchError, match="backbone"):
        learned_frontend(other, net)
    with pytest.raises(MissingInputError, match="nothere.pth"):
        build_learned_frontend(tmp_path / "wildpose.pth", tmp_path / "nothere.pth")


# ----------------------------------------------------------------------------- MoGe-2
def test_moge_provider_names_what_is_missing(tmp_path, monkeypatch):
    import importlib.util

    real_find = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "moge" else real_find(name, *a))
    with pytest.raises(MissingPackageError, match=r"`moge` Python package.*checkpoint file"):
        MoGe2DepthPrior(tmp_path / "model.pt")


FAKE_MOGE = '''
import torch
CALLS = []
class MoGeModel:
    @classmethod
    def from_pretrained(cls, path):
        CALLS.append(("from_pretrained", path))
        return cls()
    def to(self, device):
        return self
    def eval(self):
        return self
    def infer(self, image, fov_x=None, resolution_level=9, use_fp16=True, **kw):
        CALLS.append(("infer", tuple(image.shape), fov_x, resolution_level, use_fp16))
        d = torch.full(image.shape[-2:], 3.0)
        d[0, 0] = float("inf")
        return {"depth": d, "points": torch.zeros(*image.shape[-2:], 3)}
'''


def test_moge_provider_calls_the_public_inference_api(tmp_path, monkeypatch):
    pkg = tmp_path / "site" / "moge"
    (pkg / "model").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "model" / "__init__.py").write_text("")
    (pkg / "model" / "v2.py").write_text(textwrap.dedent(FAKE_MOGE))
    monkeypatch.syspath_prepend(str(tmp_path / "site"))
    for name in ("moge", "moge.model", "moge.model.v2"):
        monkeypatch.delitem(__import__("sys").modules, name, raising=False)
    with pytest.raises(MissingInputError, match="model.pt"):
        MoGe2DepthPrior(tmp_path / "model.pt")
    ckpt = tmp_path / "model.pt"
    ckpt.write_bytes(b"x")
    prior = MoGe2DepthPrior(ckpt, intrinsics=(48.0, 48.0, 47.5, 31.5), resolution_level=5)
    assert isinstance(prior, DepthPrior)
    d = prior.depth(0, torch.rand(3, 64, 96))
    assert d.shape == (64, 96) and d.dtype == torch.float32
    assert d[0, 0] == 0 and d[1, 1] == 3.0  # non-finite -> unknown
    from moge.model.v2 import CALLS

    assert CALLS[0] == ("from_pretrained", str(ckpt))
    kind, shape, fov_x, level, fp16 = CALLS[1]
    assert (kind, shape, level, fp16) == ("infer", (3, 64, 96), 5, False)
    assert fov_x == pytest.approx(90.0)  # 2 atan(96 / (2 * 48))
