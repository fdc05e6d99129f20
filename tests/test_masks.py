"""The weight-free motion masks' evidence (depth refit, texture, rigid photometric test) and
the composite bench's motion kinds (crossing, following, stop-and-start)."""

import numpy as np
import torch

from wildpose.contracts import EdgeUpdate, RigidGeometry
from wildpose.frontend.classical import MaskConfig, ResidualMotionMasker, cell_texture, refit_disparity
from wildpose.frontend.oracle import GroundTruthMasker
from wildpose.geometry.projective import pixel_grid, projective_transform
from wildpose.synth import SceneConfig, generate
from wildpose.synth.motion import CrossingMotion, StopStartMotion
from wildpose.tracker.factors import rigid_geometry


def _two_views(h=24, w=32):
    """Poses [3, 7] (world-to-camera, t then quaternion xyzw) with sideways and forward
    baselines, intrinsics at 1/8 resolution, and true disparities [3, h, w]."""
    poses = torch.tensor([[0.0, 0, 0, 0, 0, 0, 1], [0.15, 0.02, 0.05, 0, 0.02, 0, 1],
                          [-0.1, 0.03, 0.2, 0.01, 0, 0, 1]])
    poses[:, 3:] = poses[:, 3:] / poses[:, 3:].norm(dim=1, keepdim=True)
    k8 = torch.tensor([30.0, 30.0, w / 2, h / 2])
    gen = torch.Generator().manual_seed(1)
    disps = 0.3 + 0.5 * torch.rand(3, h, w, generator=gen)
    return poses, k8, disps


def test_refit_disparity_explains_static_pixels_whose_disparity_is_stale():
    poses, k8, true = _two_views()
    ii, jj = torch.tensor([0, 0]), torch.tensor([1, 2])
    target = projective_transform(poses, true, k8, ii, jj).coords
    stale = true * (1 + 0.3 * torch.randn(true.shape, generator=torch.Generator().manual_seed(2))).clamp(min=0.3)
    coords = projective_transform(poses, stale, k8, ii, jj).coords
    geo = rigid_geometry(poses, stale, k8, ii, jj)
    refit = refit_disparity(coords, target, torch.ones(coords.shape[:3]), geo, torch.tensor([7, 7]), 1e-2)
    before = (target - coords).norm(dim=-1).mean()
    after = (target - refit).norm(dim=-1).mean()
    assert before > 0.3 and after < 0.05 * before, (float(before), float(after))


def test_refit_keeps_disparity_non_negative_so_motion_against_parallax_stays():
    poses, k8, true = _two_views()
    ii, jj = torch.tensor([0]), torch.tensor([1])
    coords = projective_transform(poses, true, k8, ii, jj).coords
    geo = rigid_geometry(poses, true, k8, ii, jj)
    # a flow that only a negative depth explains: against the parallax, twice as far
    target = coords - 3 * geo.disp_jacobian * true[:1, ..., None]
    refit = refit_disparity(coords, target, torch.ones(coords.shape[:3]), geo, torch.tensor([0]), 1e-2)
    left = (target - refit).norm(dim=-1) / (target - coords).norm(dim=-1)
    assert float(left.min()) > 0.6  # at most disparity 0 was reached: most of it remains


def _frames(h8=24, w8=32, seed=0):
    """A working image [3, 8 h8, 8 w8] whose left third is flat grey and the rest textured,
    and a second view (static camera) in which a textured patch moved by 2 cells."""
    gen = np.random.default_rng(seed)
    tex = torch.from_numpy(gen.uniform(0.2, 0.8, (h8 * 2, w8 * 2))).float()
    tex = torch.nn.functional.interpolate(tex[None, None], scale_factor=4, mode="bilinear")[0, 0]
    img = torch.full((h8 * 8, w8 * 8), 0.5)
    img[:, w8 * 8 // 3:] = tex[:, w8 * 8 // 3:]
    patch = torch.from_numpy(gen.uniform(0.1, 0.9, (24, 24))).float()
    patch = torch.nn.functional.interpolate(patch[None, None], scale_factor=2, mode="bilinear")[0, 0]
    a = img.clone()
    a[64:112, 176:224] = patch
    b = img.clone()
    b[64:112, 192:240] = patch  # moved 16 px = 2 cells right
    moving = torch.zeros(h8, w8, dtype=torch.bool)
    moving[8:14, 22:28] = True
    return a.expand(3, -1, -1), b.expand(3, -1, -1), moving


def test_flat_regions_flagged_for_the_ba_are_not_called_moving():
    a, b, moving = _frames()
    h, w = moving.shape
    coords = pixel_grid(h, w)[None]
    gen = torch.Generator().manual_seed(3)
    target = coords + 0.05 * torch.randn(1, h, w, 2, generator=gen)
    flat = torch.zeros(h, w, dtype=torch.bool)
    flat[:, : w // 3] = True
    # DIS's guesses on the flat part: coherent over blocks of 4x4 cells
    guess = torch.nn.functional.interpolate(1.5 * torch.randn(1, 2, h // 4, w // 4, generator=gen),
                                            scale_factor=4, mode="nearest")[0].permute(1, 2, 0)
    target[0][flat] += guess[flat]
    target[0][moving] += torch.tensor([2.0, 0.0])
    weight = torch.ones(1, h, w, 2)
    upd = EdgeUpdate(target=target, weight=weight, damping=torch.zeros(1, h, w))
    fi, fj = {"texture": cell_texture(a)[None]}, {"texture": cell_texture(b)[None]}
    valid = torch.ones(1, h, w, dtype=torch.bool)
    masker = ResidualMotionMasker(MaskConfig(texture_scale=0.004, texture_window=1))
    bare = masker.mask(fi, fj, {}, upd, coords, valid)
    assert (bare[0] < 0.5)[flat].float().mean() > 0.3  # the residual flags the flat part
    assert (masker.ba_weight(bare)[0] < 0.5)[flat].float().mean() > 0.3  # the BA drops it
    flagged = masker.moving(fi, bare)[0] < 0.5  # the outputs do not call it moving
    assert bool(((ResidualMotionMasker().moving(fi, bare) < 0.5) == (bare < 0.5)).all())  # off by default
    assert flagged[flat].float().mean() < 0.03, float(flagged[flat].float().mean())
    iou = (flagged & moving).sum() / (flagged | moving).sum()
    assert iou > 0.6, float(iou)


def test_geometry_is_optional_for_the_masker():
    poses, k8, true = _two_views()
    ii, jj = torch.tensor([0]), torch.tensor([1])
    proj = projective_transform(poses, true, k8, ii, jj)
    upd = EdgeUpdate(target=proj.coords.clone(), weight=torch.ones(*proj.coords.shape),
                     damping=torch.zeros(proj.coords.shape[:3]))
    geo = RigidGeometry(true[ii], torch.zeros_like(proj.coords))
    for g in (None, geo):
        m = ResidualMotionMasker().mask({"frame_index": torch.tensor([0])}, {}, {}, upd, proj.coords, proj.valid, g)
        assert float(m.min()) > 0.9


def test_stop_start_motion_stands_still_for_its_fraction_of_the_time():
    inner = CrossingMotion(np.eye(4), np.array([1.0, 0.0, 0.0]))
    motion = StopStartMotion(inner, period=1.0, stopped=0.4, phase=0.3)
    ts = np.linspace(0, 5, 2001)
    moving = np.array([motion.moving(t) for t in ts])
    assert abs(moving.mean() - 0.6) < 0.02
    x = np.array([motion.pose(t)[0, 3] for t in ts])
    assert x[0] == 0 and np.all(np.diff(x) >= -1e-12)
    assert abs(x[-1] - 0.6 * 5) < 0.02  # the clock ran only while it moved
    assert np.allclose(np.diff(x)[~moving[:-1]], 0)


def test_crossing_and_following_objects_are_seen_and_marked_moving():
    cfg = SceneConfig(height=96, width=128, frames=30, motion="handheld", dynamic=0, crossing=1,
                      following=1, static_objects=0, seed=4)
    seq = generate(cfg)
    roles = [o.role for o in seq.scene.objects]
    assert sorted(roles) == ["crossing", "following"]
    follower = roles.index("following") + 1
    crosser = roles.index("crossing") + 1
    seen = lambda k: (seq.object_ids == k).mean((1, 2))  # noqa: E731
    assert (seen(follower) > 0.01).mean() > 0.9  # the camera keeps it in view
    assert (seen(crosser) > 0).mean() > 0.3
    assert seq.dynamic_mask[seq.object_ids == follower].all()
    assert seq.info["crossing"] == 1 and seq.info["following"] == 1


def test_ground_truth_masker_drops_moving_cells_and_what_they_hide():
    # Frame 5: a block of moving pixels; frame 6: another one. Edge 5 -> 6 with identity
    # coordinates: a cell is static only if it is static in frame 5 and lands on a static
    # cell of frame 6; the base masker's mask multiplies in.
    h, w = 4, 6
    m5 = np.zeros((8 * h, 8 * w), bool)
    m5[3:5, 10:12] = True  # touches cell (0, 1) only
    m6 = np.zeros_like(m5)
    m6[24:32, 40:48] = True  # cell (3, 5)
    base = ResidualMotionMasker()
    masker = GroundTruthMasker({5: m5, 6: m6}, base)
    yy, xx = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32),
                            indexing="ij")
    coords = torch.stack([xx, yy], -1)[None]
    fi, fj = {"frame_index": torch.tensor([5])}, {"frame_index": torch.tensor([6])}
    upd = EdgeUpdate(target=coords.clone(), weight=torch.ones(1, h, w, 2), damping=torch.ones(1, h, w))
    mask = masker.mask(fi, fj, {}, upd, coords, torch.ones(1, h, w, dtype=torch.bool))
    expected = torch.ones(1, h, w)
    expected[0, 0, 1] = expected[0, 3, 5] = 0
    own = base.mask(fi, fj, {}, upd, coords, torch.ones(1, h, w, dtype=torch.bool))
    assert torch.allclose(mask, expected * own)
    assert int((mask < 0.5).sum()) == 2
