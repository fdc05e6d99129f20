"""Fusion (point cloud, TSDF mesh) against ground-truth geometry, and export round trips."""

import json

import cv2
import numpy as np
import pytest
from _videodepth_data import hololens_clip
from scipy.spatial import cKDTree

from videodepth.export import (
    opencv_to_opengl,
    read_depth_png,
    write_colmap_text,
    write_depth_png,
    write_mesh,
    write_ply_points,
    write_preview_video,
    write_transforms_json,
)
from videodepth.fusion import (
    FusionConfig,
    PointCloud,
    chamfer_distance,
    consistent_mask,
    fuse_points,
    sample_mesh,
    tsdf_mesh,
)
from wildpose.errors import InputError

o3d = pytest.importorskip("open3d")


@pytest.fixture(scope="module")
def clip(shared_data):
    return hololens_clip(shared_data, start=0, stride=3, n=8, size=(90, 135))


def _gt_points(depth, c2w, K):
    v, u = np.mgrid[0:depth.shape[1], 0:depth.shape[2]]
    pts = []
    for d, T in zip(depth, c2w):
        m = d > 0
        x = np.stack([(u[m] - K[2]) / K[0], (v[m] - K[3]) / K[1], np.ones(m.sum())], -1) * d[m, None]
        pts.append(x @ T[:3, :3].T + T[:3, 3])
    return np.concatenate(pts)


def test_point_cloud_and_mesh_match_ground_truth(clip):
    frames, gt, c2w, K = clip
    ref = _gt_points(gt, c2w, K)
    rng = np.random.default_rng(0)
    noisy = gt * np.exp(rng.normal(0, 0.01, gt.shape)).astype(np.float32)
    cloud = fuse_points(noisy, frames, c2w, K)
    assert 1000 < len(cloud) < len(ref)
    assert chamfer_distance(cloud.points, ref) < 0.05  # metres
    mesh = tsdf_mesh(noisy, frames, c2w, K)
    assert len(mesh.triangles) > 1000 and mesh.has_vertex_colors()
    assert chamfer_distance(sample_mesh(mesh, 20000), ref) < 0.05
    # Colours come from the frames, not a constant.
    assert np.asarray(mesh.vertex_colors).std(0).min() > 0.02


def test_dynamic_and_inconsistent_pixels_are_excluded(clip):
    frames, gt, c2w, K = clip
    static = np.ones(gt.shape, bool)
    static[:, :, :40] = False
    corrupt = gt.copy()
    corrupt[3, 30:60, 60:100] *= 1.5  # one frame's patch disagrees with its neighbours
    keep = consistent_mask(corrupt, c2w, K, static=static)
    assert keep[3, 30:60, 60:100].mean() < 0.1 < keep[3, 30:60, 100:].mean()
    # Dynamic pixels never enter the cloud, even with the consistency test switched off.
    moving = np.ones(gt.shape, bool)
    moving[3, 30:60, 60:100] = False
    loose = FusionConfig(min_agree=0, outlier_std=100.0)
    patch = _gt_points(np.where(moving, 0, corrupt)[3:4], c2w[3:4], K)
    for mask, present in ((None, True), (moving, False)):
        cloud = fuse_points(corrupt, frames, c2w, K, static=mask, config=loose)
        dist, _ = cKDTree(cloud.points).query(patch)
        assert (np.median(dist) < 0.01) == present


def test_depth_png_and_ply_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    d = rng.uniform(0.3, 12.0, (30, 40)).astype(np.float32)
    d[0, 0], d[1, 1] = 0, 20.0  # missing, and beyond 65535 / 5000
    assert write_depth_png(tmp_path / "d.png", d) == 1
    back = read_depth_png(tmp_path / "d.png")
    assert back[0, 0] == 0 and back[1, 1] == 0
    ok = (d > 0) & (d < 13)
    assert np.abs(back[ok] - d[ok]).max() <= 1 / 5000
    cloud = PointCloud(rng.normal(size=(50, 3)).astype(np.float32), rng.integers(0, 256, (50, 3)).astype(np.uint8))
    write_ply_points(tmp_path / "p.ply", cloud)
    pc = o3d.io.read_point_cloud(str(tmp_path / "p.ply"))
    assert np.allclose(np.asarray(pc.points), cloud.points)
    assert np.allclose(np.asarray(pc.colors) * 255, cloud.colors)


def test_depth_exr_round_trip(tmp_path):
    pytest.importorskip("OpenEXR")
    from videodepth.export import read_depth_exr, write_depth_exr

    rng = np.random.default_rng(1)
    d = rng.uniform(0.3, 80.0, (30, 40)).astype(np.float32)
    d[0, 0], d[1, 1], d[2, 2] = 0, np.nan, -1.0  # missing, as in the PNG: 0
    write_depth_exr(tmp_path / "d.exr", d)
    back = read_depth_exr(tmp_path / "d.exr")
    assert back.dtype == np.float32 and back.shape == d.shape
    assert back[0, 0] == back[1, 1] == back[2, 2] == 0
    ok = d > 0
    np.testing.assert_array_equal(back[ok], d[ok])  # float32 exactly, beyond the PNG's range
    (tmp_path / "bad.exr").write_bytes(b"not an exr")
    with pytest.raises(InputError):
        read_depth_exr(tmp_path / "bad.exr")


def test_mesh_formats_read_back(tmp_path, capfd):
    mesh = o3d.geometry.TriangleMesh.create_sphere(radius=0.5)
    mesh.compute_vertex_normals()  # computes the triangle normals too, which OBJ cannot hold
    mesh.vertex_colors = o3d.utility.Vector3dVector(np.random.default_rng(0).random((len(mesh.vertices), 3)))
    for fmt in ("ply", "obj", "glb"):
        write_mesh(tmp_path / f"m.{fmt}", mesh)
        back = o3d.io.read_triangle_mesh(str(tmp_path / f"m.{fmt}"))
        assert len(back.triangles) == len(mesh.triangles), fmt
        assert np.allclose(back.get_axis_aligned_bounding_box().get_extent(), 1.0, atol=1e-3), fmt
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.glb", "m.obj", "m.ply"]
    out = capfd.readouterr()
    assert "can not include" not in out.out + out.err  # Open3D's OBJ complaint
    assert mesh.has_triangle_normals()  # the caller's mesh is left as it was


def test_colmap_model_reads_back_with_the_same_poses(tmp_path, clip):
    pycolmap = pytest.importorskip("pycolmap")
    _, _, c2w, K = clip
    cloud = PointCloud(np.random.default_rng(0).normal(size=(20, 3)).astype(np.float32),
                       np.full((20, 3), 128, np.uint8))
    names = [f"{i:06d}.jpg" for i in range(len(c2w))]
    write_colmap_text(tmp_path / "sparse" / "0", c2w, K, (90, 135), names, cloud)
    rec = pycolmap.Reconstruction(str(tmp_path / "sparse" / "0"))
    assert len(rec.images) == len(c2w) and len(rec.points3D) == 20
    cam = rec.cameras[1]
    assert cam.model.name == "PINHOLE" and (cam.width, cam.height) == (135, 90)
    assert np.allclose(cam.params, K + [0, 0, 0.5, 0.5])  # COLMAP: pixel centres at +0.5
    for image in rec.images.values():
        pose = image.cam_from_world()
        w2c = np.vstack([pose.matrix(), [0, 0, 0, 1]])
        # HoloLens rotations carry 6 digits, so they are orthonormal to ~1e-6 only.
        assert np.allclose(np.linalg.inv(w2c), c2w[names.index(image.name)], atol=1e-5)


def test_transforms_json_is_opengl_camera_to_world(tmp_path, clip):
    _, _, c2w, K = clip
    write_transforms_json(tmp_path / "transforms.json", c2w, K, (90, 135),
                          [f"images/{i}.jpg" for i in range(len(c2w))])
    doc = json.loads((tmp_path / "transforms.json").read_text())
    assert (doc["w"], doc["h"], doc["fl_x"]) == (135, 90, K[0])
    assert (doc["cx"], doc["cy"]) == (K[2] + 0.5, K[3] + 0.5)  # nerfstudio: pixel centres at +0.5
    m = np.array(doc["frames"][2]["transform_matrix"])
    assert np.allclose(m, opencv_to_opengl(c2w[2]))
    # OpenGL cameras look down -z: the OpenCV forward axis is minus the third column.
    assert np.allclose(-m[:3, 2], c2w[2, :3, 2]) and np.allclose(m[:3, 3], c2w[2, :3, 3])


def test_preview_video_reads_back(tmp_path):
    rng = np.random.default_rng(0)
    depth = rng.uniform(1, 3, (6, 40, 64)).astype(np.float32)
    write_preview_video(tmp_path / "p.mp4", rng.integers(0, 256, (6, 80, 128, 3)).astype(np.uint8),
                        depth, depth > 2)
    cap = cv2.VideoCapture(str(tmp_path / "p.mp4"))
    shapes = []
    while True:
        ok, img = cap.read()
        if not ok:
            break
        shapes.append(img.shape)
    cap.release()
    assert shapes == [(40 + 20, 192, 3)] * 6  # the panels over the depth legend
