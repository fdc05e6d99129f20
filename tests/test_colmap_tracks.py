"""COLMAP export with real tracks (read back by pycolmap, bundle-adjusted), depth at the
asked-for resolution, and nerfstudio depth at the images' size."""

import json

import cv2
import numpy as np
import pytest
from _example_run import SIZE, example_run

from eval.metrics.trajectory import umeyama
from videodepth.colmap import MIN_TRACK_LENGTH, write_colmap
from videodepth.export import read_depth_png
from videodepth.fusion import fuse_points
from videodepth.upsample import DepthResampler
from wildpose.io.intrinsics import Calibration, intrinsics_for_size
from wildpose.io.preprocess import Preprocessor
from wildpose.synth import SceneConfig, generate

pycolmap = pytest.importorskip("pycolmap")


def _perturb(c2w, sigma_t, sigma_deg, seed):
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    out = c2w.copy()
    for k in range(1, len(c2w)):  # frame 0 stays: the gauge
        out[k, :3, :3] = Rotation.from_rotvec(np.deg2rad(sigma_deg) * rng.normal(size=3)).as_matrix() @ c2w[k, :3, :3]
        out[k, :3, 3] += sigma_t * rng.normal(size=3)
    return out


@pytest.fixture(scope="module")
def scene():
    """Half-resolution depth of a generated scene (1% noise), fused with tracks, with poses
    carrying 3 mm / 0.05 degree of noise, as the depth stage fuses with its own poses."""
    seq = generate(SceneConfig(height=96, width=128, frames=10, dynamic=1, seed=3))
    n, H, W = seq.depth.shape
    h, w = H // 2, W // 2
    rng = np.random.default_rng(0)
    depth = np.stack([cv2.resize(d, (w, h), interpolation=cv2.INTER_NEAREST) for d in seq.depth])
    depth *= np.exp(rng.normal(0, 0.01, depth.shape)).astype(np.float32)
    rgb = np.stack([cv2.resize(f, (w, h), interpolation=cv2.INTER_AREA) for f in seq.rgb])
    static = np.stack([cv2.resize(m.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST)
                       for m in seq.dynamic_mask]) == 0
    K = intrinsics_for_size(seq.intrinsics, (H, W), (h, w))
    c2w = _perturb(seq.c2w, 0.003, 0.05, 1)
    cloud = fuse_points(depth, rgb, c2w, K, static=static, tracks=True)
    return seq, c2w, cloud, (h, w)


def _model(tmp_path, scene, **kw):
    seq, c2w, cloud, dsize = scene
    names = [f"{i:06d}.jpg" for i in range(len(c2w))]
    m = write_colmap(tmp_path, c2w, seq.intrinsics, seq.depth.shape[1:], names, cloud, depth_size=dsize, **kw)
    return m


def test_tracks_read_back_from_binary_and_text_and_see_their_points(tmp_path, scene):
    seq, c2w, cloud, _ = scene
    m = _model(tmp_path, scene, max_points=4000)
    binary, text = pycolmap.Reconstruction(), pycolmap.Reconstruction()
    binary.read_binary(str(tmp_path))
    text.read_text(str(tmp_path))
    assert len(binary.points3D) == len(text.points3D) == len(m.xyz) == 4000
    assert len(binary.images) == len(text.images) == len(c2w)
    cam = binary.cameras[1]
    assert cam.model.name == "PINHOLE" and np.allclose(cam.params, seq.intrinsics + [0, 0, 0.5, 0.5])
    errors, depth_ratio, lengths = [], [], []
    for pid, p in binary.points3D.items():
        q = text.points3D[pid]
        assert np.allclose(p.xyz, q.xyz, rtol=1e-6, atol=1e-6)
        track = [(e.image_id, e.point2D_idx) for e in p.track.elements]
        assert track == [(e.image_id, e.point2D_idx) for e in q.track.elements]
        lengths.append(len(track))
        for image_id, idx in track:
            im = binary.images[image_id]
            xy = im.points2D[idx].xy
            assert im.points2D[idx].point3D_id == pid
            cam_pt = im.cam_from_world() * p.xyz
            errors.append(np.linalg.norm(cam.img_from_cam(cam_pt) - xy))
            # The observation's pixel sees this point: the true depth there matches.
            u, v = np.clip(np.floor(xy).astype(int), 0, [seq.depth.shape[2] - 1, seq.depth.shape[1] - 1])
            depth_ratio.append(seq.depth[image_id - 1, v, u] / cam_pt[2])
    errors, depth_ratio = np.array(errors), np.array(depth_ratio)
    assert min(lengths) >= MIN_TRACK_LENGTH and np.mean(lengths) > 3
    assert np.median(errors) < 1.0 and np.percentile(errors, 99) < 2.0
    assert np.mean(np.abs(depth_ratio - 1) < 0.05) > 0.9
    # The longest tracks are kept first.
    seen = np.bincount(cloud.tracks.point, minlength=len(cloud))
    assert np.mean(lengths) >= np.mean(seen[seen >= MIN_TRACK_LENGTH])


def test_bundle_adjustment_runs_and_keeps_the_cameras_within_their_noise(tmp_path, scene):
    seq, c2w, _, _ = scene
    _model(tmp_path, scene, max_points=3000, formats=("bin",))
    rec = pycolmap.Reconstruction(str(tmp_path))
    before = np.array([rec.images[k + 1].projection_center() for k in range(len(c2w))])
    err0 = rec.compute_mean_reprojection_error()
    opt = pycolmap.BundleAdjustmentOptions()
    opt.refine_focal_length = opt.refine_principal_point = opt.refine_extra_params = False
    pycolmap.bundle_adjustment(rec, opt)
    after = np.array([rec.images[k + 1].projection_center() for k in range(len(c2w))])
    assert all(np.isfinite(p.xyz).all() for p in rec.points3D.values())
    assert rec.compute_mean_reprojection_error() <= err0 + 1e-9
    r, t, s = umeyama(after, before)  # the gauge (scale, origin) is free in BA
    moved = np.linalg.norm(s * after @ r.T + t - before, axis=1)
    noise = np.linalg.norm(c2w[:, :3, 3] - seq.c2w[:, :3, 3], axis=1).max()
    assert moved.max() < noise and abs(s - 1) < 0.05


def test_point_cap_and_a_cloud_without_tracks(tmp_path, scene):
    seq, c2w, cloud, _ = scene
    m = _model(tmp_path, scene, max_points=100, formats=("txt",))
    assert len(m.xyz) == 100 and not (tmp_path / "points3D.bin").exists()
    plain = type(cloud)(cloud.points, cloud.colors)
    write_colmap(tmp_path / "plain", c2w, seq.intrinsics, seq.depth.shape[1:], [f"{i}.jpg" for i in range(len(c2w))],
                 plain, max_points=50)
    rec = pycolmap.Reconstruction(str(tmp_path / "plain"))
    assert len(rec.points3D) == 50


def test_depth_resampler_keeps_edges_and_maps_through_the_working_crop():
    pre = Preprocessor(Calibration(np.array([120.0, 120.0, 74.5, 49.5])), SIZE, target_area=362 * 543)
    assert tuple(pre.crop) != (0, 0)
    h, w = pre.working_size[0] // 2, pre.working_size[1] // 2
    K = intrinsics_for_size(pre.intrinsics, pre.working_size, (h, w))
    ramp = np.tile(np.linspace(1.0, 1.5, w, dtype=np.float32), (h, 1))
    step = np.where(np.arange(w) < w // 2, 1.0, 3.0).astype(np.float32)[None].repeat(h, 0)
    for res, size in (("working", pre.working_size), ("input", SIZE)):
        rs = DepthResampler(pre, (h, w), K, res)
        assert rs.size == tuple(size)
        up = rs.depth(ramp)
        assert up.shape == tuple(size) and np.isin(up, ramp).mean() < 0.5  # interpolated between samples
        edge = rs.depth(step)
        assert set(np.unique(edge)) == {1.0, 3.0}  # no flying pixels across the edge
    rs = DepthResampler(pre, (h, w), K, "input")
    assert np.allclose(rs.intrinsics, pre.intrinsics_input)
    # Away from edges it is the pose stage's own map back to the input (the working crop).
    assert np.allclose(rs.depth(ramp), pre.to_input_resolution(ramp), atol=1e-6)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    folder = tmp_path_factory.mktemp("example")
    seq, scene, out = example_run(folder, "--export", "colmap,nerfstudio", "--no-preview", "--colmap-points", "5000")
    return seq, out


def _png_sizes(out, paths):
    return {tuple(read_depth_png(out / p).shape) for p in paths}


def test_pipeline_exports_colmap_tracks_and_nerfstudio_depth_of_the_images_size(runs):
    seq, out = runs
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    assert 0 < len(rec.points3D) <= 5000 and len(rec.images) == len(seq.rgb)
    assert min(len(p.track.elements) for p in rec.points3D.values()) >= MIN_TRACK_LENGTH
    assert rec.compute_mean_reprojection_error() < 2.0
    doc = json.loads((out / "transforms.json").read_text())
    image = cv2.imread(str(out / doc["frames"][0]["file_path"]))
    assert image.shape[:2] == (doc["h"], doc["w"])
    assert _png_sizes(out, [f["depth_file_path"] for f in doc["frames"]]) == {(doc["h"], doc["w"])}


@pytest.mark.parametrize("res", ["working", "input"])
def test_depth_resolution_flag(runs, res):
    from videodepth.cli import main as wp_depth

    seq, out = runs
    assert wp_depth(["--pose-dir", str(out), "--overwrite", "--quiet", "--cvd-iters", "5", "5", "--no-preview",
                     "--export", "nerfstudio", "--depth-resolution", res]) == 0
    with np.load(out / "poses.npz") as p:
        size = tuple(p["image_size"]) if res == "working" else tuple(p["input_size"])
        K = p["intrinsics"] if res == "working" else p["intrinsics_input"]
    with np.load(out / "depth.npz") as d:
        assert d["depth"].shape[1:] == size and d["uncertainty"].shape == d["depth"].shape
        assert np.allclose(d["intrinsics"], K)
    assert _png_sizes(out, sorted(p.relative_to(out) for p in (out / "depth").glob("*.png"))) == {size}
    summary = json.loads((out / "depth_run.json").read_text())
    assert summary["depth_resolution"] == res and tuple(summary["output_depth_size"]) == size
    doc = json.loads((out / "transforms.json").read_text())
    assert _png_sizes(out, [f["depth_file_path"] for f in doc["frames"]]) == {(doc["h"], doc["w"])}
    assert (out / "nerfstudio_depth").exists() == (res == "input")
