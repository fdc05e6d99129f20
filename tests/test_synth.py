"""Ground-truth properties of the synthetic dynamic-scene generator."""

import cv2
import numpy as np
import pytest

from wildpose.errors import InputError
from wildpose.synth import PhotometricConfig, SceneConfig, generate
from wildpose.synth.motion import CAMERA_MOTIONS

H, W = 192, 256



def _warp(image: np.ndarray, flow: np.ndarray) -> np.ndarray:
    """Samples ``image`` (frame j) at p + flow(p) bilinearly: frame j warped into frame i."""
    gy, gx = np.mgrid[0:flow.shape[0], 0:flow.shape[1]].astype(np.float32)
    return cv2.remap(image.astype(np.float32), gx + flow[..., 0], gy + flow[..., 1],
                     cv2.INTER_LINEAR)


def _induced_flow(depth, c2w_i, c2w_j, intr):
    """Flow induced by depth and poses alone (independent of the generator's code)."""
    fx, fy, cx, cy = intr
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    pts = np.stack([(u - cx) / fx * depth, (v - cy) / fy * depth, depth.astype(np.float64)], -1)
    rel = np.linalg.inv(c2w_j) @ c2w_i
    q = pts @ rel[:3, :3].T + rel[:3, 3]
    return np.stack([fx * q[..., 0] / q[..., 2] + cx - u, fy * q[..., 1] / q[..., 2] + cy - v], -1), q[..., 2]


@pytest.fixture(scope="module")
def dyn():
    cfg = SceneConfig(height=H, width=W, frames=16, motion="handheld", dynamic=2, transient=1,
                      pushed=True, static_objects=3, seed=11, speed_px=4.0, coverage=0.2)
    return generate(cfg)


@pytest.fixture(scope="module")
def static_seq():
    cfg = SceneConfig(height=H, width=W, frames=10, motion="orbital", dynamic=0, transient=0,
                      pushed=False, static_objects=4, seed=5)
    return generate(cfg)


def test_arrays_and_conventions(dyn):
    n = 16
    assert dyn.rgb.shape == (n, H, W, 3) and dyn.rgb.dtype == np.uint8
    assert dyn.depth.shape == (n, H, W) and dyn.depth.dtype == np.float32
    assert dyn.c2w.shape == (n, 4, 4) and dyn.c2w.dtype == np.float64
    assert dyn.object_ids.shape == (n, H, W) and dyn.dynamic_mask.dtype == bool
    assert np.allclose(dyn.intrinsics, [0.8 * W, 0.8 * W, (W - 1) / 2, (H - 1) / 2])
    assert (dyn.depth > 0).all()  # closed room: every pixel has depth
    rot = dyn.c2w[:, :3, :3]
    assert np.allclose(rot @ rot.transpose(0, 2, 1), np.eye(3), atol=1e-9)
    assert np.allclose(np.linalg.det(rot), 1.0)
    assert np.allclose(np.diff(dyn.timestamps), 1 / 30)
    # roles requested are all present, and moving pixels are exactly pixels of moving objects
    roles = [o.role for o in dyn.scene.objects]
    assert roles.count("dynamic") == 2 and roles.count("transient") == 1 and "pushed" in roles
    for k in range(n):
        moving = dyn.scene.moving_ids(dyn.timestamps[k])
        assert np.array_equal(dyn.dynamic_mask[k], np.isin(dyn.object_ids[k], moving))
    # the depth map is the z of the hit: a point straight ahead in camera frame
    assert 0.3 < np.median(dyn.depth) < 12.0


@pytest.mark.parametrize("pair", [(0, 1), (0, 4), (3, 12), (9, 2)])
def test_warp_with_gt_flow_reproduces_frame(dyn, pair):
    i, j = pair
    flow, occ, moved = dyn.flow(i, j)
    keep = ~occ & ~moved
    assert keep.mean() > 0.4
    err = np.abs(_warp(dyn.rgb[j], flow) - dyn.rgb[i]).mean(-1)
    assert err[keep].mean() < 2.0  # 2/255 of the range
    # the check is sensitive: ignoring the motion is much worse
    still = np.abs(dyn.rgb[j].astype(np.float32) - dyn.rgb[i]).mean(-1)
    assert still[keep].mean() > 3 * err[keep].mean()


def test_warp_holds_for_every_camera_motion():
    for motion in CAMERA_MOTIONS:
        seq = generate(SceneConfig(height=96, width=128, frames=4, motion=motion, dynamic=1,
                                   static_objects=2, seed=3, texture_size=128))
        flow, occ, moved = seq.flow(0, 3)
        keep = ~occ & ~moved
        err = np.abs(_warp(seq.rgb[3], flow) - seq.rgb[0]).mean(-1)
        assert err[keep].mean() < 2.0, motion


def test_gt_flow_equals_depth_and_pose_induced_flow_on_static_pixels(dyn):
    for i, j in [(0, 5), (7, 15), (12, 3)]:
        flow, occ, moved = dyn.flow(i, j)
        induced, _ = _induced_flow(dyn.depth[i], dyn.c2w[i], dyn.c2w[j], dyn.intrinsics)
        static = ~moved
        assert np.abs(flow[static] - induced[static]).max() < 1e-3
        # on moved pixels the object's own motion is in the flow
        assert moved.any()
        assert np.linalg.norm(flow[moved] - induced[moved], axis=-1).mean() > 0.5


def test_occlusion_mask_matches_depth_test(dyn):
    i, j = 2, 10
    flow, occ, moved = dyn.flow(i, j)
    _, z = _induced_flow(dyn.depth[i], dyn.c2w[i], dyn.c2w[j], dyn.intrinsics)
    target = np.stack(np.mgrid[0:H, 0:W][::-1], -1) + flow
    col, row = np.rint(target[..., 0]).astype(int), np.rint(target[..., 1]).astype(int)
    inside = (col >= 0) & (col < W) & (row >= 0) & (row < H)
    assert occ[~inside & ~moved].all()  # points leaving the image are occluded
    sel = inside & ~moved
    seen = dyn.depth[j][row[sel], col[sel]]
    hidden = seen < z[sel] * 0.97
    visible = np.abs(seen - z[sel]) < z[sel] * 0.03
    # nearest-pixel depth agrees with the exact sub-pixel visibility away from edges
    assert occ[sel][hidden].mean() > 0.95
    assert (~occ[sel][visible]).mean() > 0.95
    assert hidden.sum() > 50  # the pair has real occlusions to check


def test_moved_mask_empty_for_static_scene(static_seq):
    assert not static_seq.dynamic_mask.any()
    for i, j in [(0, 1), (0, 9), (6, 2)]:
        flow, occ, moved = static_seq.flow(i, j)
        assert not moved.any()
        assert (~occ).mean() > 0.3


def test_moved_mask_is_where_3d_points_moved(dyn):
    """Independent check: the 3-D point of pixel i, found again in frame j through the flow
    and frame j's depth, has moved exactly where the per-edge mask says so."""
    fx, fy, cx, cy = dyn.intrinsics
    for i, j in [(0, 6), (4, 15)]:
        flow, occ, moved = dyn.flow(i, j)
        v, u = np.mgrid[0:H, 0:W].astype(np.float64)
        def ray(uu, vv, d):
            return np.stack([(uu - cx) / fx * d, (vv - cy) / fy * d, d], -1)
        xi = ray(u, v, dyn.depth[i]) @ dyn.c2w[i][:3, :3].T + dyn.c2w[i][:3, 3]
        tu, tv = u + flow[..., 0], v + flow[..., 1]
        col, row = np.rint(tu).astype(int).clip(0, W - 1), np.rint(tv).astype(int).clip(0, H - 1)
        # only targets well inside one surface, where the nearest-pixel depth is reliable
        dj = dyn.depth[j]
        smooth = np.abs(cv2.dilate(dj, np.ones((3, 3))) - cv2.erode(dj, np.ones((3, 3)))) < 0.01 * dj
        ok = ~occ & smooth[row, col]
        # depth at the exact target: inverse depth is linear in the image on a plane
        inv = cv2.remap((1.0 / dj).astype(np.float32), tu.astype(np.float32),
                        tv.astype(np.float32), cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        xj = ray(tu, tv, 1.0 / inv) @ dyn.c2w[j][:3, :3].T + dyn.c2w[j][:3, 3]
        dist = np.linalg.norm(xj - xi, axis=-1)
        assert (ok & moved).sum() > 20 and (ok & ~moved).sum() > 1000
        assert np.mean(dist[ok & ~moved] < 0.01) > 0.98
        assert np.mean(dist[ok & moved] > 0.01) > 0.9


def test_transient_and_pushed_objects(dyn):
    ids = {o.role: k + 1 for k, o in enumerate(dyn.scene.objects)}
    trans = dyn.scene.objects[ids["transient"] - 1].motion
    t = dyn.timestamps
    before = np.nonzero(t <= trans.t0)[0]
    during = np.nonzero((t > trans.t0) & (t < trans.t1))[0]
    assert len(before) >= 2 and len(during) >= 1
    a, b = before[0], before[-1]
    _, _, moved = dyn.flow(a, b)
    assert not moved[dyn.object_ids[a] == ids["transient"]].any()
    assert not dyn.dynamic_mask[a][dyn.object_ids[a] == ids["transient"]].any()
    _, _, moved = dyn.flow(a, len(t) - 1)
    visible = dyn.object_ids[a] == ids["transient"]
    if visible.any():  # the move spans this pair
        assert moved[visible].all()
    # the pushed object keeps its place relative to the camera horizontally
    push = dyn.scene.objects[ids["pushed"] - 1].motion
    d_obj = push.pose(t[-1])[:3, 3] - push.pose(t[0])[:3, 3]
    d_cam = dyn.c2w[-1, :3, 3] - dyn.c2w[0, :3, 3]
    assert np.allclose(d_obj[[0, 2]], d_cam[[0, 2]]) and d_obj[1] == 0.0


def test_deterministic_and_streams_independent():
    cfg = SceneConfig(height=64, width=80, frames=5, dynamic=2, seed=7, motion="orbital")
    a, b = generate(cfg), generate(cfg)
    for name in ("rgb", "depth", "c2w", "object_ids", "dynamic_mask"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    c = generate(SceneConfig(height=64, width=80, frames=5, dynamic=2, seed=8, motion="orbital"))
    assert not np.array_equal(a.rgb, c.rgb)
    # a different object count keeps the room and the camera path
    d = generate(SceneConfig(height=64, width=80, frames=5, dynamic=1, seed=7, motion="orbital"))
    assert np.array_equal(a.c2w, d.c2w)


@pytest.mark.parametrize("motion", CAMERA_MOTIONS)
def test_camera_motions(motion):
    cfg = SceneConfig(height=48, width=64, frames=40, motion=motion, dynamic=0,
                      static_objects=0, seed=2)
    seq = generate(cfg)
    half = seq.scene.layout.size
    pos = seq.c2w[:, :3, 3]
    assert np.all(np.abs(pos) < half - 0.3)  # inside the room
    flow = np.mean([np.linalg.norm(seq.flow(k, k + 1)[0], axis=-1).mean() for k in range(0, 39, 6)])
    want = cfg.speed_px * cfg.width / 512 * (0.1 if motion == "static" else 1.0)
    assert 0.5 * want < flow < 2.0 * want
    step = np.linalg.norm(np.diff(pos, axis=0), axis=1)
    rot = seq.c2w[:, :3, :3]
    if motion in ("rotation", "rotation_multi"):
        assert step.max() == 0.0
    if motion == "linear":
        assert np.allclose(rot, rot[0])
    if motion in ("lateral", "vertical", "orbital", "spiral"):  # target-locked
        axes = rot[:, :, 2]
        # all optical axes pass through one point: least-squares point closest to all
        proj = np.eye(3) - axes[:, :, None] * axes[:, None, :]
        target = np.linalg.solve(proj.sum(0), np.einsum("nij,nj->i", proj, pos))
        off = np.linalg.norm(np.cross(target - pos, axes), axis=1)
        assert off.max() < 1e-6
        assert step.min() > 0  # and the camera translates


def test_coverage_control():
    fr = []
    for cov in (0.04, 0.4):
        seq = generate(SceneConfig(height=96, width=128, frames=12, dynamic=3, static_objects=1,
                                   coverage=cov, seed=4, motion="lateral"))
        fr.append(seq.info["dynamic_object_fraction"])
        assert 0.4 * cov < fr[-1] < 1.8 * cov
    assert fr[1] > 4 * fr[0]


def test_photometric_options():
    base = SceneConfig(height=64, width=80, frames=12, seed=1, dynamic=1)
    clean = generate(base)
    exp = generate(SceneConfig(**{**base.__dict__, "photometric": PhotometricConfig(exposure=1.0)}))
    assert np.array_equal(clean.depth, exp.depth)  # camera effects leave geometry alone
    ratio = exp.rgb.reshape(12, -1).mean(1) / clean.rgb.reshape(12, -1).mean(1)
    assert ratio.max() / ratio.min() > 1.5
    noisy = generate(SceneConfig(**{**base.__dict__, "photometric": PhotometricConfig(noise=4.0)}))
    diff = noisy.rgb.astype(float) - clean.rgb
    assert 3.0 < diff.std() < 5.0
    jpeg = generate(SceneConfig(**{**base.__dict__, "photometric": PhotometricConfig(jpeg_quality=30)}))
    assert 0.3 < np.abs(jpeg.rgb.astype(float) - clean.rgb).mean() < 8.0
    blur = generate(SceneConfig(**{**base.__dict__, "photometric": PhotometricConfig(motion_blur=0.8)}))
    # blur lowers the image's high-frequency energy
    def lap(x):
        return np.abs(cv2.Laplacian(x.astype(np.float32).mean(-1), cv2.CV_32F)).mean()
    assert lap(blur.rgb[6]) < lap(clean.rgb[6])


def test_street_layout_and_bad_config():
    seq = generate(SceneConfig(height=48, width=64, frames=3, layout="street", seed=0))
    assert seq.depth.max() > 8.0  # a long street
    with pytest.raises(InputError, match="motion"):
        generate(SceneConfig(motion="zoom"))
    with pytest.raises(InputError, match="coverage"):
        generate(SceneConfig(coverage=0.0))
    with pytest.raises(InputError, match="outside"):
        seq.flow(0, 3)
