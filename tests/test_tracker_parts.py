"""The sparse placement of a new keyframe, against exact synthetic geometry."""

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from scipy.spatial.transform import Rotation

from wildpose.synth import SceneConfig, generate
from wildpose.tracker.keyframes import KeyframeStore
from wildpose.tracker.two_view import KeyframeLocator


def _gt_disparity(seq, k):
    return F.avg_pool2d(torch.from_numpy(1 / seq.depth[k])[None, None].float(), 8)[0, 0].numpy()


@pytest.mark.parametrize("motion", ["handheld", "rotation"])
def test_keyframe_locator_recovers_large_motions(motion):
    seq = generate(SceneConfig(height=240, width=320, frames=12, motion=motion, dynamic=0,
                               speed_px=12, seed=4))
    loc = KeyframeLocator(seq.intrinsics)
    first = loc.describe(seq.rgb[0])
    for k in (3, 11):
        R, t = loc.locate(first, _gt_disparity(seq, 0), loc.describe(seq.rgb[k]))
        G = np.linalg.inv(seq.c2w[k]) @ seq.c2w[0]
        angle = np.degrees(np.linalg.norm(Rotation.from_matrix(G[:3, :3]).as_rotvec()))
        err = np.degrees(np.linalg.norm(Rotation.from_matrix(R.T @ G[:3, :3]).as_rotvec()))
        assert angle > 2.5 and err < 0.05 * angle + 0.1, (k, angle, err)
        # Metric translation from the disparity (pure rotation: close to zero).
        assert np.linalg.norm(t - G[:3, 3]) < 0.05 * max(np.linalg.norm(G[:3, 3]), 0.2)


@pytest.mark.parametrize("seed,k", [(1, 6), (4, 11)])
def test_keyframe_locator_given_the_masks_ignores_a_large_object(seed, k):
    # An object walking ahead of the camera covers 40 % of the view: its corners pull the
    # placement off; given the static cells, it comes from the background alone.
    seq = generate(SceneConfig(height=240, width=320, frames=12, motion="handheld", dynamic=0,
                               following=1, coverage=0.4, speed_px=12, seed=seed))
    loc = KeyframeLocator(seq.intrinsics)
    first, view = loc.describe(seq.rgb[0]), loc.describe(seq.rgb[k])
    static = 1 - F.max_pool2d(torch.from_numpy(seq.dynamic_mask[0]).float()[None, None], 8)[0, 0].numpy()
    G = np.linalg.inv(seq.c2w[k]) @ seq.c2w[0]
    errors = []
    for cells in (None, static):
        R, t = loc.locate(first, _gt_disparity(seq, 0), view, cells)
        rot = np.degrees(np.linalg.norm(Rotation.from_matrix(R.T @ G[:3, :3]).as_rotvec()))
        errors.append((rot, np.linalg.norm(t - G[:3, 3]) / max(np.linalg.norm(G[:3, 3]), 0.2)))
    (rot_all, t_all), (rot_static, t_static) = errors
    assert rot_all > 0.4 and t_all > 0.15, errors  # the object's corners do pull
    assert rot_static < 0.5 and t_static < 0.1, errors


def test_record_masks_keeps_the_mean_mask_of_each_source_keyframe():
    store = KeyframeStore(2, 3, torch.tensor([1.0, 1.0, 1.0, 1.0]))
    for f in range(3):
        store.append(f, float(f), {})
    masks = torch.stack([torch.zeros(2, 3), torch.ones(2, 3), torch.full((2, 3), 0.5)])
    store.record_masks(torch.tensor([0, 0, 2]), masks)
    assert torch.allclose(store.static[0], torch.full((2, 3), 0.5))
    assert torch.equal(store.static[1], torch.ones(2, 3))  # no edge: unchanged
    assert torch.allclose(store.static[2], torch.full((2, 3), 0.5))
    store.remove(0)
    assert torch.allclose(store.static[1], torch.full((2, 3), 0.5))


def test_keyframe_locator_refuses_unrelated_views():
    a = generate(SceneConfig(height=240, width=320, frames=2, motion="linear", dynamic=0, seed=1))
    b = generate(SceneConfig(height=240, width=320, frames=2, motion="linear", dynamic=0, seed=2))
    loc = KeyframeLocator(a.intrinsics)
    assert loc.locate(loc.describe(a.rgb[0]), _gt_disparity(a, 0), loc.describe(b.rgb[1])) is None


def test_relocate_recognises_a_revisit_that_tracking_cannot_follow(shared_data):
    # hololens-000 returns to the view of frame 248 at frame 356 (0.5 m and 14 degrees
    # away); frames 300 and 200 see different parts of the room.
    import cv2

    root = shared_data / "hololens-000"
    files = sorted((root / "rgb").iterdir())
    gt = np.loadtxt(root / "poses.txt").reshape(-1, 4, 4)
    K = np.loadtxt(root / "K.txt")
    loc = KeyframeLocator((K[0, 0], K[1, 1], K[0, 2], K[1, 2]))

    def view(k):
        return loc.describe(cv2.cvtColor(cv2.imread(str(files[k]))[:, :536], cv2.COLOR_BGR2RGB))

    def disparity(k):
        depth = cv2.imread(str(root / "depth" / (files[k].stem + ".png")), -1)[:, :536] / 1000.0
        inv = torch.from_numpy(np.where(depth > 0, 1 / np.maximum(depth, 1e-3), 0)).float()[None, None]
        return (F.avg_pool2d(inv, 8) / F.avg_pool2d((inv > 0).float(), 8).clamp(min=1e-6))[0, 0].numpy()

    a, b = view(248), view(356)
    assert loc.locate(a, disparity(248), b) is None
    R, t = loc.relocate(a.keypoints, disparity(248), b.keypoints)
    G = np.linalg.inv(gt[356]) @ gt[248]
    err = np.degrees(np.linalg.norm(Rotation.from_matrix(R.T @ G[:3, :3]).as_rotvec()))
    assert err < 1.5
    assert np.linalg.norm(t - G[:3, 3]) < 0.15 * np.linalg.norm(G[:3, 3])
    assert loc.relocate(view(200).keypoints, disparity(200), view(300).keypoints) is None


def test_motion_mask_keeps_the_moving_region_and_ba_drops_its_border():
    from wildpose.contracts import EdgeUpdate
    from wildpose.frontend.classical import ResidualMotionMasker
    from wildpose.geometry.projective import pixel_grid

    h, w = 30, 40
    gen = torch.Generator().manual_seed(0)
    coords = pixel_grid(h, w)[None]
    target = coords + 0.05 * torch.randn(1, h, w, 2, generator=gen)
    moving = torch.zeros(1, h, w, dtype=torch.bool)
    moving[0, 10:20, 12:24] = True
    target[moving] += torch.tensor([2.0, -1.0])
    upd = EdgeUpdate(target=target, weight=torch.ones(1, h, w, 2), damping=torch.zeros(1, h, w))
    masker = ResidualMotionMasker()
    m = masker.mask({}, {}, {}, upd, coords, torch.ones(1, h, w, dtype=torch.bool))
    flagged = m < 0.5
    iou = (flagged & moving).sum() / (flagged | moving).sum()
    assert iou > 0.95, float(iou)  # at most the region's corners are lost, nothing spreads
    # BA weights also drop the cells bordering the region (their flow mixes both motions).
    dropped = masker.ba_weight(m) < 0.5
    ring = F.max_pool2d(moving[:, None].float(), 3, 1, 1)[:, 0].bool() & ~moving
    assert dropped[ring].float().mean() > 0.9 and not dropped[~F.max_pool2d(
        moving[:, None].float(), 5, 1, 2)[:, 0].bool()].any()


def _chain(loc, images):
    chain = loc.chain(loc.describe(images[0]))
    for image in images[1:]:
        loc.extend(chain, loc.describe(image))
    return chain


def test_warmup_geometry_from_corners_ignores_moving_objects():
    seq = generate(SceneConfig(height=240, width=320, frames=60, motion="handheld", dynamic=3,
                               coverage=0.3, seed=5))
    frames = [0, 12, 23, 35, 47, 54, 58]
    loc = KeyframeLocator(seq.intrinsics)
    geo = loc.initialize(_chain(loc, [seq.rgb[k] for k in frames]))
    assert geo is not None and len(geo.w2c) >= 5
    gt = np.linalg.inv(seq.c2w[frames]) @ seq.c2w[frames[0]]
    far = len(geo.w2c) - 1
    scale = np.linalg.norm(gt[far, :3, 3]) / np.linalg.norm(geo.w2c[far, :3, 3])
    for k in range(1, len(geo.w2c)):
        rot = np.degrees(np.linalg.norm(Rotation.from_matrix(
            geo.w2c[k, :3, :3].T @ gt[k, :3, :3]).as_rotvec()))
        assert rot < 1.0, (k, rot)
        assert np.linalg.norm(geo.w2c[k, :3, 3] * scale - gt[k, :3, 3]) < 0.15 * np.linalg.norm(gt[far, :3, 3])
    # Disparities: median inverse depth of the corners, in the geometry's scale.
    true_disp = np.median(1 / seq.depth[0][~seq.dynamic_mask[0]])
    assert 0.5 < geo.disparity[0] / (true_disp * scale) < 2.0


def test_warmup_geometry_is_refused_under_pure_rotation():
    seq = generate(SceneConfig(height=240, width=320, frames=12, motion="rotation", dynamic=0,
                               speed_px=6, seed=4))
    loc = KeyframeLocator(seq.intrinsics)
    assert loc.initialize(_chain(loc, [seq.rgb[k] for k in (0, 4, 8, 11)])) is None


def test_min3x3_is_the_exact_minimum_filter():
    from wildpose.frontend.classical import _min3x3

    x = torch.rand(4, 9, 13, generator=torch.Generator().manual_seed(3))
    ref = -F.max_pool2d(-x[:, None], 3, stride=1, padding=1)[:, 0]
    assert torch.equal(_min3x3(x), ref)


def test_median3x3_is_the_exact_median_filter():
    from scipy.ndimage import median_filter

    from wildpose.frontend.classical import _median3x3

    rng = np.random.default_rng(0)
    for x in (rng.random((4, 9, 13)), rng.integers(0, 3, (2, 7, 5)).astype(float), rng.random((1, 1, 1)),
              rng.random((3, 45, 67))):
        ref = median_filter(x, size=(1, 3, 3), mode="nearest")
        np.testing.assert_array_equal(_median3x3(torch.from_numpy(x)).numpy(), ref)


@pytest.mark.parametrize("stride", [1, 2, 4])
def test_frame_distance_is_the_mean_flow_in_eighth_res_pixels(stride):
    # A fronto-parallel plane at depth 2 and a sideways step of 0.1: every pixel moves by
    # fx * 0.1 / 2 (1/8-res px) under the full motion and under its translation alone.
    from wildpose.geometry import se3_identity
    from wildpose.tracker.edges import frame_distance

    K = torch.tensor([40.0, 40.0, 31.5, 23.5])
    poses = se3_identity(3)
    poses[1, 0] = -0.1  # world-to-camera: the camera moved by +0.1 in x
    poses[2, 2] = -0.5  # forward by 0.5: flow grows from the principal point outwards
    disps = torch.full((3, 48, 64), 0.5)
    d = frame_distance(poses, disps, K, torch.tensor([0]), torch.tensor([1]), stride=stride)
    assert float(d) == pytest.approx(40 * 0.1 / 2, rel=1e-5)
    # The forward step, against a dense per-pixel mean at full resolution.
    v, u = torch.meshgrid(torch.arange(48.0), torch.arange(64.0), indexing="ij")
    r = torch.hypot(u - 31.5, v - 23.5)
    # 0 -> 2: depth 2 becomes 1.5; 2 -> 0 (its own disparity says depth 2): 2 becomes 2.5.
    dense = 0.5 * (r * (2 / 1.5 - 1) + r * (1 - 2 / 2.5))
    d = frame_distance(poses, disps, K, torch.tensor([0]), torch.tensor([2]), stride=stride)
    assert float(d) == pytest.approx(float(dense.mean()), rel=0.03)


def test_anchored_flow_outlasts_a_refresh_from_drifted_geometry():
    # Frame j is frame i shifted 16 px right (2 cells at 1/8). Both edges start from the
    # true flow; then the geometry "drifts" far off, past the image's edge. The ordinary
    # edge follows it (its flow is recomputed from there and loses confidence); the
    # anchored one keeps the correspondences found from the good start.
    from wildpose.frontend.classical import DISFlowOperator
    from wildpose.geometry import pixel_grid

    g = torch.Generator().manual_seed(0)
    tex = F.interpolate(torch.rand(1, 3, 40, 56, generator=g), size=(160, 224), mode="bicubic",
                        align_corners=False).clamp(0, 1)[0]
    img_i, img_j = tex[:, :, 16:208], tex[:, :, 0:192]  # j sees i's content 16 px right
    op = DISFlowOperator()
    fi = {k: torch.stack([v, v]) for k, v in op.encode(img_i).items()}
    fj = {k: torch.stack([v, v]) for k, v in op.encode(img_j).items()}
    fi["frame_index"], fj["frame_index"] = torch.tensor([0, 2]), torch.tensor([1, 3])
    grid = pixel_grid(20, 24)
    good = (grid + torch.tensor([2.0, 0.0])).expand(2, -1, -1, -1)
    valid = torch.ones(2, 20, 24, dtype=torch.bool)
    upd, state = op.update(fi, fj, op.init_edges(fi, fj), good, valid)
    inside = slice(2, 18), slice(2, 20)
    err = (upd.target - good)[:, inside[0], inside[1]].norm(dim=-1).median()
    assert float(err) < 0.1 and float(upd.weight.mean()) > 0.3
    state = op.anchor(state, torch.tensor([False, True]))
    drifted = good + torch.tensor([30.0, 4.0])
    after, _ = op.update(fi, fj, state, drifted, valid)
    assert float(after.weight[0].mean()) < 0.5 * float(upd.weight[0].mean())
    assert torch.equal(after.target[1], upd.target[1])
    assert torch.equal(after.weight[1], upd.weight[1])


def test_photometric_error_prefers_the_true_pose_and_refuses_no_overlap():
    # The filler keeps a refined pose only if this error says it beats the interpolation.
    from wildpose.frontend.features import intrinsics_eighth, thumbnail
    from wildpose.geometry import se3_from_matrix
    from wildpose.geometry.projective import projective_transform
    from wildpose.tracker.filler import photometric_error

    seq = generate(SceneConfig(height=240, width=320, frames=6, dynamic=0, seed=4))
    K8 = intrinsics_eighth(torch.as_tensor(seq.intrinsics, dtype=torch.float32))
    thumbs = [thumbnail(torch.from_numpy(seq.rgb[k]).permute(2, 0, 1).float() / 255) for k in (0, 5)]
    assert thumbs[0].shape == (60, 80) and thumbs[0].dtype == torch.uint8
    disps = torch.from_numpy(np.stack([_gt_disparity(seq, 0)] * 2)).float()
    w2c = np.linalg.inv(seq.c2w[[0, 5]])

    def error(w2c_j):
        poses = se3_from_matrix(torch.from_numpy(np.stack([w2c[0], w2c_j]))).float()
        proj = projective_transform(poses, disps, K8, torch.tensor([0]), torch.tensor([1]))
        return float(photometric_error(thumbs[0][None], thumbs[1][None], proj.coords, proj.valid)[0])

    turn = np.eye(4)
    turn[:3, :3] = Rotation.from_euler("y", 3, degrees=True).as_matrix()
    away = np.eye(4)
    away[:3, :3] = Rotation.from_euler("y", 150, degrees=True).as_matrix()
    true, wrong = error(w2c[1]), error(turn @ w2c[1])
    assert true < 0.5 * wrong, (true, wrong)
    assert error(away @ w2c[1]) == float("inf")


def test_filler_interpolation_continues_the_motion_past_the_last_keyframe():
    # Frames after the last keyframe start from the last two keyframes' motion continued:
    # alpha = 2 is one more step of the same relative motion.
    from wildpose.geometry import se3_exp, se3_inv, se3_mul
    from wildpose.tracker.filler import interpolate_pose

    p0 = se3_exp(torch.tensor([[0.1, -0.2, 0.3, 0.05, 0.02, -0.1]], dtype=torch.float64))
    step = se3_exp(torch.tensor([[0.5, 0.1, -0.2, 0.1, -0.05, 0.2]], dtype=torch.float64))
    p1 = se3_mul(step, p0)
    two = interpolate_pose(p0, p1, torch.tensor([2.0], dtype=torch.float64))
    expected = se3_mul(step, p1)
    # Compare as motions (a quaternion and its negative are the same rotation).
    diff = se3_mul(two, se3_inv(expected))
    assert float(diff[0, :3].norm()) < 1e-9 and abs(abs(float(diff[0, 6])) - 1) < 1e-9


def test_flow_magnitude_is_exactly_the_norm():
    from wildpose.frontend.classical import flow_magnitude

    flow = np.random.default_rng(0).standard_normal((45, 67, 2)).astype(np.float32) * 20
    flow[3, 4] = np.nan
    assert np.array_equal(flow_magnitude(flow), np.linalg.norm(flow, axis=-1), equal_nan=True)


def test_removed_keyframes_leave_nothing_in_the_edge_cache():
    # Memory must grow with the keyframes, not with the frames: the per-pair flow cache
    # drops a removed keyframe's pairs, and each cached edge owns its own storage (a view
    # would keep the whole batch of edges it was cut from alive).
    from wildpose.frontend.classical import DISFlowOperator, ResidualMotionMasker
    from wildpose.io import Calibration, Preprocessor
    from wildpose.tracker.config import TrackerConfig
    from wildpose.tracker.tracker import Tracker

    seq = generate(SceneConfig(height=120, width=160, frames=30, motion="lateral", dynamic=0, seed=1))
    pre = Preprocessor(Calibration(np.asarray(seq.intrinsics, np.float64)), (120, 160),
                       target_area=120 * 160)
    # A low motion threshold makes nearly every frame a keyframe, so some are removed.
    tracker = Tracker(pre.intrinsics, pre.working_size, DISFlowOperator(), ResidualMotionMasker(),
                      config=TrackerConfig(motion_thresh=0.3))
    with torch.no_grad():
        for k, rgb in enumerate(seq.rgb):
            tracker.track(k, float(k), pre(rgb))
    assert tracker.stats.keyframes_removed > 0
    keyframes = set(tracker.store.frame_index)
    cached = {f for pair in tracker.factors.pair_state for f in pair}
    assert cached <= keyframes, f"cache holds removed keyframes {sorted(cached - keyframes)}"
    for op, mk in tracker.factors.pair_state.values():
        for t in (*op.values(), *mk.values()):
            assert t.untyped_storage().nbytes() == t.numel() * t.element_size()


def test_a_refinement_stays_only_if_no_keyframe_agrees_worse():
    from wildpose.tracker.filler import keeps_refinement

    inf = float("inf")
    # frame 0: better against one keyframe, worse against the other; frame 1: better and
    # equal; frame 2: no overlap either way; frame 3: loses the overlap it had.
    interpolated = torch.tensor([0.05, 0.02, 0.04, 0.03, inf, inf, 0.03])
    refined = torch.tensor([0.03, 0.025, 0.03, 0.03, inf, inf, inf])
    frame = torch.tensor([0, 0, 1, 1, 2, 2, 3])
    assert keeps_refinement(interpolated, refined, frame, 4).tolist() == [False, True, True, False]


def test_warmup_ends_where_a_fast_turn_leaves_its_corners(shared_data):
    # From frame 180, hololens-000 turns by up to 15 degrees a frame: the first keyframe's
    # corners are gone by the fifth keyframe. A warm-up over all eight keyframes, four of
    # them starting from constant velocity, settled in a wrong basin (here 0.36 m against
    # 0.12 m; 1.08 against 0.12 m on frames 180-270).
    from eval.metrics.trajectory import ate
    from wildpose.io import open_source, parse_intrinsics
    from wildpose.pipeline import PoseConfig, estimate_poses

    root = shared_data / "hololens-000"
    gt = np.loadtxt(root / "poses.txt").reshape(-1, 4, 4)[180:225]
    calib = parse_intrinsics(file=str(root / "K.txt"))
    errors = {}
    for min_tracks in (60, 0):
        cfg = PoseConfig()
        cfg.tracker.warmup.min_tracks = min_tracks
        cfg.tracker.loop.enabled = False
        res, _ = estimate_poses(open_source(str(root / "rgb"), start=180, end=225), calib, cfg,
                                progress=False)
        errors[min_tracks] = ate(res.c2w, gt).rmse
        if min_tracks:
            assert res.counts["warmup_ended_by_corners"] == 4
        else:
            assert "warmup_ended_by_corners" not in res.counts
    assert errors[60] < 0.15 and errors[0] > 2.5 * errors[60], errors


def test_match_exposure_gives_the_second_image_the_first_ones_levels():
    # Frame j sees frame i's content 16 px (8 px at DIS's half resolution) to the right, at
    # 70 % of the exposure plus an offset. Through the true flow, the matched image has
    # frame i's grey levels to 0.4 of a grey level on average; the raw one is 25 off.
    from wildpose.frontend.classical import DISFlowOperator, match_exposure

    g = torch.Generator().manual_seed(1)
    tex = F.interpolate(torch.rand(1, 3, 40, 56, generator=g), size=(160, 224), mode="bicubic",
                        align_corners=False).clamp(0, 1)[0]
    img_i, img_j = tex[:, :, 16:208], 0.7 * tex[:, :, 0:192] + 0.05
    op = DISFlowOperator()
    src, dst = op.encode(img_i)["gray"].numpy(), op.encode(img_j)["gray"].numpy()
    flow = np.zeros(src.shape + (2,), np.float32)
    flow[..., 0] = 8.0
    matched = match_exposure(src, dst, flow)
    inner = (slice(4, -4), slice(4, -12))  # where x + 8 stays inside frame j
    def through_flow(img):
        return img[:, 8:].astype(np.float32)[inner[0], inner[1]]
    ref = src[:, :-8].astype(np.float32)[inner[0], inner[1]]
    assert np.abs(through_flow(dst) - ref).mean() > 20
    assert np.abs(through_flow(matched) - ref).mean() < 1.5
    # A start that maps almost nothing into frame j leaves it as it is.
    far = flow + np.float32(1e4)
    assert match_exposure(src, dst, far) is dst


def test_warmup_places_the_keyframes_past_its_geometry_by_corners(shared_data):
    # From frame 45, hololens-000 turns 9 degrees a frame and reverses its sideways motion
    # at the third keyframe: the corners' geometry places 3 of the 7 warm-up keyframes.
    # Started from constant velocity, the other four took the warm-up into a basin with the
    # translation 90 degrees off (0.34 m on 45-105). With the first of them still started
    # so, and the later three placed one by one by the corners of the keyframe before, the
    # segment stays at about 0.02 m.
    from eval.metrics.trajectory import ate
    from wildpose.io import open_source, parse_intrinsics
    from wildpose.pipeline import PoseConfig, estimate_poses

    root = shared_data / "hololens-000"
    gt = np.loadtxt(root / "poses.txt").reshape(-1, 4, 4)[45:75]
    cfg = PoseConfig()
    cfg.tracker.loop.enabled = False
    res, _ = estimate_poses(open_source(str(root / "rgb"), start=45, end=75),
                            parse_intrinsics(file=str(root / "K.txt")), cfg, progress=False)
    assert res.counts["warmup_from_corners"] == 3
    assert res.counts["warmup_placed_by_corners"] == 3
    assert ate(res.c2w, gt).rmse < 0.05
