"""The learned networks: RoPE, attention layout, decoder wiring, correlation, update heads,
and checkpoint key layouts (full size on the meta device, strict save / load)."""

from __future__ import annotations

import argparse
import math

import pytest
import torch
import torch.nn.functional as F

from wildpose.errors import InputError
from wildpose.nets import (
    MAST3R_KEY_MAP,
    CheckpointMismatchError,
    MASt3RBackbone,
    MASt3RConfig,
    WildPoseConfig,
    WildPoseNet,
    convex_upsample,
    load_weights,
    load_wildpose_net,
    read_checkpoint,
    save_checkpoint,
)
from wildpose.nets.checkpoint import check_state_dict, expected_keys
from wildpose.nets.corr import build_corr_pyramid, lookup_corr_features, lookup_corr_pyramid, pool_features
from wildpose.nets.mast3r import RoPE2D, SelfAttention, patch_positions
from wildpose.nets.update import GraphAgg, UpdateConfig, UpdateModule


# ----------------------------------------------------------------------------- RoPE
def test_rope_rotates_y_and_x_halves_by_position():
    rope = RoPE2D(base=100.0)
    pos = torch.tensor([[3, 5]])  # y = 3, x = 5
    x = torch.tensor([1.0, 0.0, 1.0, 0.0]).reshape(1, 1, 1, 4)  # head dim 4: d = 2 per axis
    out = RoPE2D.apply(x, rope.tables(pos, 4))[0, 0, 0]
    # With d = 2 the single frequency is base^0 = 1: the pair rotates by the position.
    expected = torch.tensor([math.cos(3), math.sin(3), math.cos(5), math.sin(5)])
    torch.testing.assert_close(out, expected)


def test_rope_dot_products_depend_only_on_relative_position():
    torch.manual_seed(0)
    rope = RoPE2D(100.0)
    q, k = torch.randn(2, 1, 1, 1, 32).unbind(0)
    pa, pb = torch.tensor([[2, 7]]), torch.tensor([[5, 1]])
    shift = torch.tensor([[4, -3]])

    def dot(p1, p2):
        return (RoPE2D.apply(q, rope.tables(p1, 32)) * RoPE2D.apply(k, rope.tables(p2, 32))).sum()

    torch.testing.assert_close(dot(pa, pb), dot(pa + shift, pb + shift))
    assert not torch.allclose(dot(pa, pb), dot(pa, pb + shift))


def test_patch_positions_row_major_y_then_x():
    assert patch_positions(2, 3).tolist() == [[0, 0], [0, 1], [0, 2], [1, 0], [1, 1], [1, 2]]


def test_self_attention_layout_matches_explicit_formula():
    # The fused qkv rows are (q | k | v), each (head, channel): what the checkpoint assumes.
    torch.manual_seed(0)
    dim, heads, n = 16, 2, 6
    attn = SelfAttention(dim, heads)
    x = torch.randn(1, n, dim)
    rope_tab = RoPE2D(100.0).tables(patch_positions(2, 3), dim // heads)
    out = attn(x, rope_tab)
    wq, wk, wv = attn.qkv.weight.split(dim)
    bq, bk, bv = attn.qkv.bias.split(dim)
    hd = dim // heads
    res = []
    for h in range(heads):
        sl = slice(h * hd, (h + 1) * hd)
        q = (x @ wq[sl].T + bq[sl])[:, None]
        k = (x @ wk[sl].T + bk[sl])[:, None]
        v = x @ wv[sl].T + bv[sl]
        q, k = RoPE2D.apply(q, rope_tab)[:, 0], RoPE2D.apply(k, rope_tab)[:, 0]
        a = torch.softmax(q @ k.transpose(1, 2) / math.sqrt(hd), dim=-1)
        res.append(a @ v)
    expected = attn.proj(torch.cat(res, dim=-1))
    torch.testing.assert_close(out, expected, atol=1e-5, rtol=1e-5)


# ----------------------------------------------------------------------------- backbone
@pytest.fixture(scope="module")
def tiny_backbone():
    torch.manual_seed(0)
    return MASt3RBackbone(MASt3RConfig.tiny()).eval()


def test_encoder_tokens_and_input_checks(tiny_backbone):
    x = torch.rand(2, 3, 32, 48)
    tok = tiny_backbone.encode(x)
    assert tok.shape == (2, 6, 32)
    # enc_norm output: zero mean, unit variance per token (LayerNorm at its init).
    torch.testing.assert_close(tok.mean(-1), torch.zeros(2, 6), atol=1e-5, rtol=0)
    with pytest.raises(InputError, match="multiple of the patch"):
        tiny_backbone.encode(torch.rand(1, 3, 30, 48))
    with pytest.raises(InputError, match=r"\[B, 3, H, W\]"):
        tiny_backbone.encode(torch.rand(3, 32, 48))


def test_decoder_levels_and_two_stream_wiring():
    torch.manual_seed(1)
    bb = MASt3RBackbone(MASt3RConfig.tiny()).eval()
    # With both streams sharing weights the pair is symmetric: view 2 of (a, b) is view 1
    # of (b, a), level by level. This pins which stream attends to which.
    bb.dec_blocks2.load_state_dict(bb.dec_blocks.state_dict())
    a, b = bb.encode(torch.rand(2, 3, 32, 48)).chunk(2)
    v1, v2 = bb.decode(a, b, (2, 3))
    w1, w2 = bb.decode(b, a, (2, 3))
    assert len(v1) == bb.num_levels == 4
    assert [t.shape[-1] for t in v1] == bb.level_dims() == [32, 24, 24, 24]
    torch.testing.assert_close(v1[0], a)
    for x, y in zip(v2, w1):
        torch.testing.assert_close(x, y)
    # Only the last level is normalised; subsets and early stop give the same values.
    torch.testing.assert_close(v1[-1].mean(-1), torch.zeros_like(v1[-1][..., 0]), atol=1e-5,
                               rtol=0)
    s1, _ = bb.decode(a, b, (2, 3), levels=(2, 0))
    torch.testing.assert_close(s1[0], v1[2])
    torch.testing.assert_close(s1[1], v1[0])
    # A different partner changes view 1 (cross-attention is live).
    c = torch.randn_like(b)
    assert not torch.allclose(bb.decode(a, c, (2, 3))[0][2], v1[2])
    with pytest.raises(InputError, match="levels"):
        bb.decode(a, b, (2, 3), levels=(4,))


# ----------------------------------------------------------------------------- correlation
def _fmaps(e=2, c=8, h=6, w=9, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(e, c, h, w, generator=g), torch.randn(e, c, h, w, generator=g)


def test_corr_window_values_at_integer_coordinates():
    f1, f2 = _fmaps()
    r = 2
    coords = torch.zeros(2, 6, 9, 2)
    coords[..., 0], coords[..., 1] = 4.0, 3.0  # every pixel looks at (x=4, y=3) in frame j
    out = lookup_corr_pyramid(build_corr_pyramid(f1, f2, 1), coords, radius=r)
    assert out.shape == (2, 25, 6, 9)
    p = (1, 2, 5)  # edge 1, pixel (y=2, x=5) of frame i
    for a in range(5):
        for b in range(5):
            x, y = 4 + a - r, 3 + b - r
            expected = (f1[p[0], :, p[1], p[2]] / 4 * f2[p[0], :, y, x] / 4).sum()
            torch.testing.assert_close(out[p[0], a * 5 + b, p[1], p[2]], expected)


def test_corr_volume_and_feature_lookups_agree_including_borders():
    f1, f2 = _fmaps(e=3, c=16, h=8, w=12, seed=3)
    g = torch.Generator().manual_seed(4)
    coords = torch.rand(3, 8, 12, 2, generator=g) * torch.tensor([16.0, 12.0]) - 2.0
    a = lookup_corr_pyramid(build_corr_pyramid(f1, f2, 4), coords, 3)
    b = lookup_corr_features(f1, pool_features(f2, 4), coords, 3, chunk=7)  # ragged chunks
    assert a.shape == b.shape == (3, 4 * 49, 8, 12)
    torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)
    # Half-precision volumes (kept on GPUs) are sampled with float32 coordinates.
    half = lookup_corr_pyramid([v.half() for v in build_corr_pyramid(f1, f2, 4)], coords, 3)
    assert half.dtype == torch.float32
    torch.testing.assert_close(half, a, atol=5e-3, rtol=0)
    # Far outside frame j every sample is zero.
    far = lookup_corr_pyramid(build_corr_pyramid(f1, f2, 4), coords + 1000.0, 3)
    assert far.abs().max() == 0


# ----------------------------------------------------------------------------- update heads
def test_update_module_outputs_and_per_frame_damping():
    torch.manual_seed(0)
    cfg = UpdateConfig.tiny()
    upd = UpdateModule(cfg)
    e, h, w = 4, 5, 7
    net = torch.tanh(torch.randn(e, cfg.hidden_dim, h, w))
    inp = torch.relu(torch.randn(e, cfg.context_dim, h, w))
    corr = torch.randn(e, cfg.corr_planes, h, w)
    motion = torch.randn(e, 4, h, w)
    groups = torch.tensor([0, 2, 0, 5])
    net2, delta, weight, eta, upmask = upd(net, inp, corr, motion, groups)
    assert net2.shape == net.shape and delta.shape == weight.shape == (e, h, w, 2)
    assert eta.shape == (e, h, w) and upmask.shape == (e, 9 * 64, h, w)
    assert weight.min() > 0 and weight.max() < 1 and eta.min() >= 0
    torch.testing.assert_close(eta[0], eta[2])
    torch.testing.assert_close(upmask[0], upmask[2])
    assert not torch.allclose(eta[0], eta[1])
    # The shared value is the head applied to the mean of the group's features.
    agg = upd.agg
    feats = F.relu(agg.conv1(net2[[0, 2]])).mean(0, keepdim=True)
    torch.testing.assert_close(eta[0], 0.01 * agg.eta(F.relu(agg.conv2(feats)))[0, 0])
    with pytest.raises(InputError, match="correlation has"):
        upd(net, inp, corr[:, :3], motion, groups)


def test_graph_agg_gradient_clip_guards_backward():
    agg = GraphAgg(8, 8)
    net = torch.randn(2, 8, 4, 4, requires_grad=True)
    eta, _ = agg(net, torch.tensor([0, 0]))
    (1e6 * eta.sum()).backward()
    assert torch.isfinite(net.grad).all()


def test_convex_upsample_constant_and_nearest():
    x = torch.rand(2, 3, 4)
    # Uniform logits -> mean of the zero-padded 3x3 neighbourhood; interior of a constant
    # map stays constant.
    const = torch.full((1, 3, 4), 2.5)
    up = convex_upsample(const, torch.zeros(1, 576, 3, 4))
    assert up.shape == (1, 24, 32)
    torch.testing.assert_close(up[0, 8:16, 8:24], torch.full((8, 16), 2.5))
    # Logits that pick the centre neighbour (k = 4) give nearest-neighbour upsampling.
    m = torch.full((2, 9, 64, 3, 4), -50.0)
    m[:, 4] = 50.0
    up = convex_upsample(x, m.reshape(2, 576, 3, 4))
    torch.testing.assert_close(up, x.repeat_interleave(8, 1).repeat_interleave(8, 2))


# ----------------------------------------------------------------------------- key layouts
def test_full_size_backbone_matches_published_key_list():
    with torch.device("meta"):
        bb = MASt3RBackbone()
    published = expected_keys("mast3r_vitl_base_decoder")
    assert len(published) == 873
    report = check_state_dict(bb, published)
    assert report.ok, str(report)
    assert published["enc_blocks.23.attn.qkv.weight"] == (3072, 1024)
    assert published["dec_blocks2.11.cross_attn.projk.weight"] == (768, 768)


def test_full_size_networks_match_the_release_key_list():
    with torch.device("meta"):
        net = WildPoseNet()
    kept = expected_keys("wildpose_v0")
    assert len(kept) == 130
    report = check_state_dict(net, kept)
    assert report.ok, str(report)
    # DROID's UpdateModule names and sizes (4 levels x 7 x 7 window = 196 planes).
    assert kept["update.corr_encoder.0.weight"] == (128, 196, 1, 1)
    assert kept["update.gru.convz.weight"] == (128, 128 + 128 + 128 + 64, 3, 3)
    assert kept["update.agg.upmask.0.weight"] == (576, 128, 1, 1)
    assert kept["fnet.conv1.weight"] == (256, 1024, 1, 1)
    assert kept["cnet.conv2.weight"] == (256, 256, 1, 1)
    assert kept["motion_mask_detector.dpt.act_postprocess.0.0.weight"] == (96, 1024, 1, 1)
    assert kept["motion_mask_detector.dpt.head.2.weight"] == (1, 128, 1, 1)


def _published_mast3r_state_dict() -> dict[str, torch.Tensor]:
    keys = expected_keys("mast3r_vitl_base_decoder")
    sd = {k: torch.empty(s, device="meta") for k, s in keys.items()}
    sd["downstream_head1.dpt.head.4.weight"] = torch.empty(4, 128, 1, 1, device="meta")
    sd["downstream_head2.head_local_features.fc1.bias"] = torch.empty(7168, device="meta")
    return sd


def test_published_mast3r_layout_loads_strictly_and_mismatches_are_named():
    with torch.device("meta"):
        bb = MASt3RBackbone()
    sd = _published_mast3r_state_dict()
    report = load_weights(bb, sd, MAST3R_KEY_MAP)
    assert report.ok and len(report.dropped) == 2

    broken = dict(sd)
    del broken["enc_blocks.7.mlp.fc2.bias"]
    broken["dec_blocks.3.norm_y.weight"] = torch.empty(769, device="meta")
    broken["extra_head.weight"] = torch.empty(3, device="meta")
    with pytest.raises(CheckpointMismatchError) as err:
        load_weights(bb, broken, MAST3R_KEY_MAP)
    msg = str(err.value)
    assert "enc_blocks.7.mlp.fc2.bias" in msg and "extra_head.weight" in msg
    assert "dec_blocks.3.norm_y.weight (module [768], checkpoint [769])" in msg
    report = load_weights(bb, broken, MAST3R_KEY_MAP, allow_partial=True)
    assert report.missing == ["enc_blocks.7.mlp.fc2.bias"]
    assert report.unexpected == ["extra_head.weight"]
    assert [k for k, _, _ in report.mismatched] == ["dec_blocks.3.norm_y.weight"]


def test_full_size_networks_save_and_load_strictly(tmp_path):
    torch.manual_seed(0)
    net = WildPoseNet()
    path = tmp_path / "wildpose_v0.pth"
    save_checkpoint(net, path)
    loaded = load_wildpose_net(path)
    sd0, sd1 = net.state_dict(), loaded.state_dict()
    assert sd0.keys() == sd1.keys()
    assert all(torch.equal(sd0[k], sd1[k]) for k in sd0)
    # A DataParallel-style file ('module.' prefix, no config) loads; a misshaped key is
    # refused by name.
    sd = {f"module.{k}": v for k, v in sd0.items()}
    torch.save(sd, tmp_path / "dp.pth")
    again = load_wildpose_net(tmp_path / "dp.pth")
    assert torch.equal(again.update.gru.convq.weight, net.update.gru.convq.weight)
    sd["module.update.delta.2.weight"] = torch.zeros(3, 128, 3, 3)
    torch.save(sd, tmp_path / "bad.pth")
    with pytest.raises(CheckpointMismatchError, match=r"update\.delta\.2\.weight"):
        load_wildpose_net(tmp_path / "bad.pth")


def test_read_checkpoint_accepts_mast3r_file_format(tmp_path):
    bb = MASt3RBackbone(MASt3RConfig.tiny())
    sd = bb.state_dict()
    args = argparse.Namespace(model="AsymmetricMASt3R(enc_depth=2, ...)")
    torch.save({"model": sd, "args": args}, tmp_path / "m.pth")
    got, meta = read_checkpoint(tmp_path / "m.pth")
    assert got.keys() == sd.keys() and meta["args"].model.startswith("AsymmetricMASt3R")
    other = MASt3RBackbone(MASt3RConfig.tiny())
    load_weights(other, got, MAST3R_KEY_MAP)
    assert torch.equal(other.enc_blocks[1].attn.qkv.weight, bb.enc_blocks[1].attn.qkv.weight)


def test_config_round_trip():
    cfg = WildPoseConfig.tiny()
    assert WildPoseConfig.from_dict(cfg.to_dict()) == cfg
