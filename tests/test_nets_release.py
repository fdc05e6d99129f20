"""The networks against the public WildPose release: its key list (kept as data) loads
strictly from files in each wrapper layout; the flow adapter, the correlation and the mask
head match references written here with plain functional ops from the release's facts
(anchors.md, "WildPose release network"), not by calling our modules; one file with the
backbone inside (``feature_extractor.*``) serves the learned frontend; files in this
project's earlier layout are converted with a notice; the precision policy per part."""

from __future__ import annotations

import logging

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from wildpose.errors import MissingInputError
from wildpose.frontend import learned
from wildpose.frontend.learned import LearnedFrontendConfig, autocast_dtype, build_learned_frontend
from wildpose.nets import (
    CheckpointMismatchError,
    MASt3RBackbone,
    WildPoseConfig,
    WildPoseNet,
    load_wildpose_checkpoint,
    load_wildpose_net,
    save_checkpoint,
)
from wildpose.nets.checkpoint import expected_keys
from wildpose.nets.corr import build_corr_pyramid, lookup_corr_features, lookup_corr_pyramid, pool_features

DPT = "motion_mask_detector.dpt."
ALIASES = [(f"{DPT}scratch.layer{k + 1}_rn.weight", f"{DPT}scratch.layer_rn.{k}.weight")
           for k in range(4)]


def _tiny_net(seed=0):
    torch.manual_seed(seed)
    cfg = WildPoseConfig.tiny()
    return MASt3RBackbone(cfg.backbone).eval(), WildPoseNet(cfg).eval()


# ----------------------------------------------------------------------------- references
def _ref_adapter(sd, p, x, instance_norm):
    """The release's adapter: conv1, norm, ReLU, two residual blocks, transposed conv (k4, s2,
    p1), norm, ReLU, 1x1 conv (norms: instance norm without affine, or none)."""
    def norm(t):
        return F.instance_norm(t) if instance_norm else t

    x = F.relu(norm(F.conv2d(x, sd[p + "conv1.weight"], sd[p + "conv1.bias"])))
    for b in range(2):
        q = f"{p}layer1.{b}."
        y = F.relu(norm(F.conv2d(x, sd[q + "conv1.weight"], sd[q + "conv1.bias"], padding=1)))
        y = F.relu(norm(F.conv2d(y, sd[q + "conv2.weight"], sd[q + "conv2.bias"], padding=1)))
        x = F.relu(x + y)
    x = F.conv_transpose2d(x, sd[p + "up.weight"], sd[p + "up.bias"], stride=2, padding=1)
    x = F.relu(norm(x))
    return F.conv2d(x, sd[p + "conv2.weight"], sd[p + "conv2.bias"])


def _ref_rcu(sd, p, x):
    y = F.conv2d(F.relu(x), sd[p + "conv1.weight"], sd[p + "conv1.bias"], padding=1)
    return x + F.conv2d(F.relu(y), sd[p + "conv2.weight"], sd[p + "conv2.bias"], padding=1)


def _ref_mask_head(sd, tokens, gh, gw):
    """The release's motion-mask DPT head, from the facts in anchors.md."""
    maps = []
    for k, t in enumerate(tokens):
        a = f"{DPT}act_postprocess.{k}."
        x = F.conv2d(t.transpose(1, 2).reshape(t.shape[0], -1, gh, gw), sd[a + "0.weight"],
                     sd[a + "0.bias"])
        if k in (0, 1):
            x = F.conv_transpose2d(x, sd[a + "1.weight"], sd[a + "1.bias"], stride=4 if k == 0 else 2)
        elif k == 3:
            x = F.conv2d(x, sd[a + "1.weight"], sd[a + "1.bias"], stride=2, padding=1)
        maps.append(F.conv2d(x, sd[f"{DPT}scratch.layer{k + 1}_rn.weight"], padding=1))

    def up(x):
        return F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=True)

    def out_conv(p, x):
        return F.conv2d(x, sd[p + "out_conv.weight"], sd[p + "out_conv.bias"])

    r4, r3 = f"{DPT}scratch.refinenet4.", f"{DPT}scratch.refinenet3."
    path = out_conv(r4, up(_ref_rcu(sd, r4 + "resConfUnit2.", maps[3])))[:, :, :gh, :gw]
    path = out_conv(r3, up(_ref_rcu(sd, r3 + "resConfUnit2.",
                                    path + _ref_rcu(sd, r3 + "resConfUnit1.", maps[2]))))
    f2, f1 = f"{DPT}head_fusion2.", f"{DPT}head_fusion1."
    path = _ref_rcu(sd, f2 + "resConfUnit2.", path + _ref_rcu(sd, f2 + "resConfUnit1.", maps[1]))
    l0 = F.relu(F.conv2d(maps[0], sd[f"{DPT}downsample_l0.0.weight"],
                         sd[f"{DPT}downsample_l0.0.bias"], stride=2, padding=1))
    path = _ref_rcu(sd, f1 + "resConfUnit2.", path + _ref_rcu(sd, f1 + "resConfUnit1.", l0))
    x = F.relu(F.conv2d(path, sd[f"{DPT}head.0.weight"], sd[f"{DPT}head.0.bias"], padding=1))
    return F.conv2d(x, sd[f"{DPT}head.2.weight"], sd[f"{DPT}head.2.bias"])


def test_adapters_match_the_release_computation():
    _, net = _tiny_net(1)
    sd = net.state_dict()
    tok = torch.randn(2, 32, 3, 5)
    with torch.no_grad():
        torch.testing.assert_close(net.fnet(tok), _ref_adapter(sd, "fnet.", tok, True))
        torch.testing.assert_close(net.cnet(tok), _ref_adapter(sd, "cnet.", tok, False))
        # Without the norm after the transposed convolution it would compute something else.
        no_out_norm = F.conv2d(F.relu(F.conv_transpose2d(
            net.fnet.layer1(F.relu(F.instance_norm(net.fnet.conv1(tok)))), sd["fnet.up.weight"],
            sd["fnet.up.bias"], stride=2, padding=1)), sd["fnet.conv2.weight"], sd["fnet.conv2.bias"])
        assert (no_out_norm - net.fnet(tok)).abs().max() > 0.1


def test_flow_adapter_normalises_after_the_transposed_conv_before_the_relu():
    _, net = _tiny_net(2)
    tok = torch.randn(2, 32, 3, 5)
    seen = {}
    net.fnet.normout.register_forward_hook(lambda m, i, o: seen.update(x=o))
    with torch.no_grad():
        out = net.fnet(tok)
        x = seen["x"]  # what enters the last ReLU: zero mean, unit variance per map
        torch.testing.assert_close(x.mean((2, 3)), torch.zeros(2, 16), atol=1e-5, rtol=0)
        torch.testing.assert_close(x.var((2, 3), unbiased=False), torch.ones(2, 16), atol=1e-3, rtol=0)
        # An affine change of the transposed conv's output is cancelled by the norm ...
        net.fnet.up.weight.mul_(3.0)
        net.fnet.up.bias.mul_(3.0).add_(torch.randn(16))
        torch.testing.assert_close(net.fnet(tok), out, atol=1e-4, rtol=1e-4)
        # ... and not in the context adapter, which has no norm.
        before = net.cnet(tok)
        net.cnet.up.bias.add_(1.0)
        assert (net.cnet(tok) - before).abs().max() > 1e-2


def test_correlation_divides_each_feature_map_by_4_whatever_the_channels():
    g = torch.Generator().manual_seed(0)
    for c in (16, 128):
        f1, f2 = torch.randn(2, 2, c, 4, 6, generator=g).unbind(0)
        vol = build_corr_pyramid(f1, f2, 1)[0]
        expected = torch.einsum("ecp,ecq->epq", f1.flatten(2) / 4, f2.flatten(2) / 4)
        torch.testing.assert_close(vol.flatten(2), expected)
        # Lookups at integer coordinates (radius 0) read the same products, either mode.
        coords = torch.stack(torch.meshgrid(torch.arange(6.0), torch.arange(4.0), indexing="xy"), -1)
        coords = coords[None].repeat(2, 1, 1, 1)  # [E, h, w, (u, v)]
        diag = torch.diagonal(expected, dim1=1, dim2=2).reshape(2, 1, 4, 6)
        torch.testing.assert_close(lookup_corr_pyramid([vol.reshape(2, 24, 4, 6)], coords, 0), diag)
        torch.testing.assert_close(lookup_corr_features(f1, pool_features(f2, 1), coords, 0), diag)


def test_mask_head_matches_the_release_computation():
    _, net = _tiny_net(3)
    sd = net.state_dict()
    g = torch.Generator().manual_seed(1)
    for gh, gw in ((3, 5), (4, 6)):
        tokens = [torch.randn(2, gh * gw, c, generator=g) for c in (32, 24, 24, 24)]
        with torch.no_grad():
            torch.testing.assert_close(net.motion_mask_detector(tokens, (gh, gw)),
                                       _ref_mask_head(sd, tokens, gh, gw), atol=1e-5, rtol=1e-5)
    # refinenet4's first residual unit is in the state dict but unused, as in the release.
    with torch.no_grad():
        before = net.motion_mask_detector(tokens, (gh, gw))
        net.motion_mask_detector.dpt.scratch.refinenet4.resConfUnit1.conv1.weight.add_(1.0)
        torch.testing.assert_close(net.motion_mask_detector(tokens, (gh, gw)), before)


@pytest.mark.parametrize("grid", [(1, 1), (3, 5), (4, 6), (7, 2)])
def test_mask_head_outputs_one_logit_per_eighth_resolution_pixel(grid):
    _, net = _tiny_net(4)
    gh, gw = grid
    tokens = [torch.randn(3, gh * gw, c) for c in (32, 24, 24, 24)]
    with torch.no_grad():
        assert net.motion_mask_detector(tokens, grid).shape == (3, 1, 2 * gh, 2 * gw)


# ----------------------------------------------------------------------------- key list
@pytest.fixture(scope="module")
def release_state_dict():
    """Random weights under every name and shape of the kept key list (full size)."""
    g = torch.Generator().manual_seed(0)
    sd = {k: torch.randn(s, generator=g) * 0.02 for k, s in expected_keys("wildpose_v0").items()}
    for a, b in ALIASES:
        sd[a] = sd[b]  # the release's one module, two names
    return sd


def _prefixed(sd, style):
    if style == "module.":
        return {"module." + k: v for k, v in sd.items()}
    if style == "nested":  # DataParallel around a submodule
        return {k.replace(".", ".module.", 1): v for k, v in sd.items()}
    return sd


@pytest.mark.parametrize("wrapper, style", [(None, ""), ("model_state_dict", "module."),
                                            ("model", "nested"), ("state_dict", "")])
def test_release_layout_loads_strictly_from_each_wrapper(tmp_path, release_state_dict, wrapper, style):
    sd = _prefixed(release_state_dict, style)
    torch.save(sd if wrapper is None else {wrapper: sd}, tmp_path / "wildpose_v0.pth")
    ck = load_wildpose_checkpoint(tmp_path / "wildpose_v0.pth")
    assert ck.report.ok and not ck.report.dropped and ck.backbone is None and not ck.has_backbone
    got = ck.net.state_dict()
    assert got.keys() == release_state_dict.keys()
    assert all(torch.equal(got[k], v) for k, v in release_state_dict.items())


def test_unexpected_missing_and_conflicting_keys_are_named(tmp_path, release_state_dict):
    sd = dict(release_state_dict)
    del sd["update.agg.eta.0.bias"]
    sd["fnet.extra.weight"] = torch.zeros(3)
    sd[ALIASES[2][0]] = sd[ALIASES[2][1]] + 1.0  # the two names of one module disagree
    torch.save({"model_state_dict": sd}, tmp_path / "bad.pth")
    with pytest.raises(CheckpointMismatchError) as err:
        load_wildpose_net(tmp_path / "bad.pth")
    msg = str(err.value)
    assert "update.agg.eta.0.bias" in msg and "fnet.extra.weight" in msg
    assert f"{ALIASES[2][0]} / {ALIASES[2][1]}" in msg


# ----------------------------------------------------------------------------- one file
def _single_file(tmp_path, bb, net):
    """The release's full state dict (MASt3R with its prediction heads as
    ``feature_extractor.*``), wrapped and prefixed as its training script would leave it."""
    sd = dict(net.state_dict())
    sd.update({f"feature_extractor.{k}": v for k, v in bb.state_dict().items()})
    sd["feature_extractor.downstream_head1.dpt.head.4.weight"] = torch.zeros(4, 8, 1, 1)
    sd["feature_extractor.downstream_head2.dpt.head.4.bias"] = torch.zeros(4)
    path = tmp_path / "wildpose_v0.pth"
    torch.save({"model_state_dict": {"module." + k: v for k, v in sd.items()},
                "wildpose_config": net.config.to_dict()}, path)
    return path


def test_one_file_serves_and_a_given_backbone_is_named(tmp_path, caplog):
    bb, net = _tiny_net(5)
    path = _single_file(tmp_path, bb, net)
    ck = load_wildpose_checkpoint(path)
    assert ck.has_backbone and ck.report.ok
    assert all(torch.equal(a, b) for a, b in zip(ck.backbone.state_dict().values(),
                                                 bb.state_dict().values()))
    img = torch.rand(3, 64, 96)
    op, _ = build_learned_frontend(path)
    ref, _ = learned.learned_frontend(bb, net)
    torch.testing.assert_close(op.encode(img)["fmap"], ref.encode(img)["fmap"])
    other = MASt3RBackbone(net.config.backbone)
    save_checkpoint(other, tmp_path / "mast3r.pth")
    with caplog.at_level(logging.WARNING):
        op2, _ = build_learned_frontend(path, tmp_path / "mast3r.pth")
    assert "using the MASt3R backbone" in caplog.text and str(tmp_path / "mast3r.pth") in caplog.text
    assert torch.equal(op2.features.backbone.patch_embed.proj.weight, other.patch_embed.proj.weight)
    save_checkpoint(net, tmp_path / "net_only.pth")
    with pytest.raises(MissingInputError, match="--backbone"):
        build_learned_frontend(tmp_path / "net_only.pth")


def test_wp_pose_runs_the_learned_frontend_from_one_release_layout_file(tmp_path):
    from wildpose.cli.pose import main as wp_pose
    from wildpose.synth import SceneConfig, generate, write_tum

    bb, net = _tiny_net(6)
    path = _single_file(tmp_path, bb, net)
    seq = generate(SceneConfig(height=120, width=160, frames=10, motion="lateral", dynamic=1, seed=2))
    write_tum(seq, tmp_path / "scene", video=False)
    out = tmp_path / "out"
    assert wp_pose([str(tmp_path / "scene"), "--intrinsics", *map(str, seq.intrinsics), "--out", str(out),
                    "--frontend", "learned", "--weights", str(path), "--quiet"]) == 0
    poses = np.load(out / "poses.npz")
    assert poses["c2w"].shape == (10, 4, 4) and np.isfinite(poses["c2w"]).all()
    assert np.load(out / "edges.npz")["masks"].shape[0] > 0


# ----------------------------------------------------------------------------- old layout
def test_pre_release_files_are_converted_with_one_notice(tmp_path, caplog):
    _, net = _tiny_net(7)
    new_to_old = [("fnet.conv1.", "flow_adapter.proj."), ("fnet.layer1.0.", "flow_adapter.res1."),
                  ("fnet.layer1.1.", "flow_adapter.res2."), ("fnet.up.", "flow_adapter.up."),
                  ("fnet.conv2.", "flow_adapter.out."), ("cnet.conv1.", "context_adapter.proj."),
                  ("cnet.layer1.0.", "context_adapter.res1."), ("cnet.layer1.1.", "context_adapter.res2."),
                  ("cnet.up.", "context_adapter.up."), ("cnet.conv2.", "context_adapter.out.")]
    old = {}
    for k, v in net.state_dict().items():
        if k.startswith("motion_mask_detector."):
            continue
        for new, was in new_to_old:
            if k.startswith(new):
                k = was + k[len(new):]
        old[k] = v
    old["mask_head.fusion.0.out_conv.weight"] = torch.zeros(16, 16, 1, 1)
    old["mask_head.head.4.weight"] = torch.zeros(1, 4, 1, 1)
    torch.save({"model": old, "wildpose_config": net.config.to_dict()}, tmp_path / "old.pth")
    with caplog.at_level(logging.WARNING):
        ck = load_wildpose_checkpoint(tmp_path / "old.pth")
    notices = [r for r in caplog.records if "pre-release" in r.getMessage()]
    assert len(notices) == 1 and "\n" not in notices[0].getMessage()
    assert "mask head (2 tensors" in notices[0].getMessage()
    assert sorted(ck.report.dropped) == ["mask_head.fusion.0.out_conv.weight", "mask_head.head.4.weight"]
    got = ck.net.state_dict()
    for k, v in net.state_dict().items():
        if not k.startswith("motion_mask_detector."):
            assert torch.equal(got[k], v), k


# ----------------------------------------------------------------------------- precision
def test_precision_policy_per_part():
    f16, b16 = torch.float16, torch.bfloat16
    assert autocast_dtype("release", "cuda", "operator") == f16
    assert autocast_dtype("release", "cuda", "mask") is None
    assert autocast_dtype("bfloat16", "cuda", "operator") == autocast_dtype("bfloat16", "cuda", "mask") == b16
    assert autocast_dtype("float32", "cuda", "operator") is None
    assert all(autocast_dtype(p, "cpu", part) is None for p in ("release", "bfloat16", "float32")
               for part in ("operator", "mask"))
    assert LearnedFrontendConfig().precision == "release"
    with pytest.raises(Exception, match="precision must be"):
        autocast_dtype("float16", "cuda", "operator")


def test_release_precision_runs_each_part_in_its_format(monkeypatch):
    # The CUDA policy applied to CPU autocast (same code path, other device): each part's
    # layers see the number format the release uses.
    real = learned.autocast_dtype
    monkeypatch.setattr(learned, "autocast_dtype", lambda p, d, part: real(p, "cuda", part))
    bb, net = _tiny_net(8)
    op, mk = learned.learned_frontend(bb, net, "cpu", LearnedFrontendConfig(precision="release"))
    seen: dict[str, set] = {}

    def record(name):
        return lambda m, i, o: seen.setdefault(name, set()).add(
            (o[0] if isinstance(o, tuple) else o).dtype)

    bb.patch_embed.register_forward_hook(record("encoder"))
    bb.dec_blocks[0].register_forward_hook(record("decoder"))
    net.fnet.conv2.register_forward_hook(record("fnet"))
    net.update.gru.convz.register_forward_hook(record("update"))
    net.motion_mask_detector.dpt.head.register_forward_hook(record("mask_head"))
    imgs = [torch.rand(3, 64, 96) for _ in range(2)]
    per = [dict(op.encode(im), **mk.encode(im)) for im in imgs]
    fi = {k: torch.stack([per[0][k], per[1][k]]) for k in per[0]}
    fj = {k: torch.stack([per[1][k], per[0][k]]) for k in per[0]}
    state, mstate = op.init_edges(fi, fj), mk.init_edges(fi, fj)
    coords = torch.rand(2, 8, 12, 2) * 10
    with torch.no_grad():
        upd, _ = op.update(fi, fj, state, coords, None)
    assert seen["encoder"] == {torch.float16, torch.float32}  # one pass per part
    assert seen["fnet"] == seen["update"] == {torch.float16}
    assert seen["decoder"] == seen["mask_head"] == {torch.float32}
    assert state["corr0"].dtype == torch.float16  # volumes kept in half, as the release does
    assert upd.target.dtype == upd.weight.dtype == mstate["mask"].dtype == torch.float32
    assert torch.isfinite(upd.target).all() and torch.isfinite(mstate["mask"]).all()
