"""Dataset loaders: each on a tiny fixture in its exact on-disk format, and on shared/data."""

from pathlib import Path

import cv2
import numpy as np
import pytest
from eval_fixtures import smooth_trajectory, write_image, write_tum_sequence

from eval import datasets
from eval.datasets import bonn, sintel, tum
from wildpose.errors import InputError, MissingInputError


def test_tum_layout_association_depth_and_names(tmp_path):
    folder = tmp_path / "rgbd_dataset_freiburg1_desk"
    depth = np.full((6, 24, 32), 1.5)
    depth[2, :4] = 0.0
    t, gt = write_tum_sequence(folder, 6, depth=depth)
    # Drop the ground truth of frame 4 so that it falls outside the 0.02 s gap.
    lines = (folder / "groundtruth.txt").read_text().splitlines()
    (folder / "groundtruth.txt").write_text("\n".join(lines[:6] + lines[7:]) + "\n")
    seq = datasets.load("tum", tmp_path, "fr1/desk")
    assert seq.name == "rgbd_dataset_freiburg1_desk" and len(seq) == 6
    np.testing.assert_allclose(seq.intrinsics, [517.3, 516.5, 318.6, 255.3])
    np.testing.assert_allclose(seq.distortion, [0.2624, -0.9531, -0.0054, 0.0026, 1.1633])
    np.testing.assert_array_equal(seq.gt_valid, [1, 1, 1, 1, 0, 1])
    np.testing.assert_allclose(seq.gt_c2w[seq.gt_valid], gt[seq.gt_valid], atol=1e-8)
    np.testing.assert_allclose(seq.timestamps, t)
    d = seq.depth(2)
    assert d.dtype == np.float32 and d.shape == (24, 32)
    assert np.all(d[:4] == 0) and np.allclose(d[4:], 1.5)
    rgb = next(seq.frames([1]))
    assert rgb.shape == (24, 32, 3) and rgb.dtype == np.uint8 and rgb[0, 0, 2] == 10  # BGR -> RGB
    sub = seq.subset([1, 3, 5]).subset([1, 2])  # indices stay those of the full sequence
    assert list(sub.meta["source_indices"]) == [3, 5]
    np.testing.assert_allclose(sub.timestamps, t[[3, 5]])
    assert tum.canonical_name("f3/whs") == "rgbd_dataset_freiburg3_walking_halfsphere"
    assert datasets.list_sequences("tum", tmp_path) == ["rgbd_dataset_freiburg1_desk"]
    fr3 = tmp_path / "rgbd_dataset_freiburg3_walking_xyz"
    write_tum_sequence(fr3, 3)
    s3 = datasets.load("tum", tmp_path, "f3/wx")
    assert s3.distortion is None and s3.intrinsics[0] == 535.4
    # a generated folder's own calibration (wp-synth writes intrinsics.txt) wins
    (fr3 / "intrinsics.txt").write_text("# fx fy cx cy (pixels)\n40 41 15.5 11.5\n")
    s3 = datasets.load("tum", tmp_path, "f3/wx")
    np.testing.assert_allclose(s3.intrinsics, [40, 41, 15.5, 11.5])
    assert s3.distortion is None


def test_tum_bad_inputs_name_the_file(tmp_path):
    folder = tmp_path / "rgbd_dataset_freiburg2_xyz"
    write_tum_sequence(folder, 3)
    (folder / "rgb.txt").unlink()
    with pytest.raises(MissingInputError, match="rgb.txt"):
        datasets.load("tum", tmp_path, "fr2/xyz")
    write_tum_sequence(folder, 3, gt_offset=5.0)
    with pytest.raises(InputError, match="groundtruth.txt.*no ground-truth pose within 0.02 s"):
        datasets.load("tum", tmp_path, "fr2/xyz")
    (folder / "groundtruth.txt").write_text("1.0 0 0 0 0 0 1\n")
    with pytest.raises(InputError, match=r"groundtruth.txt:1: expected 8 numbers"):
        datasets.load("tum", tmp_path, "fr2/xyz")
    with pytest.raises(InputError, match="not understood"):
        datasets.load("tum", tmp_path, "desk")
    with pytest.raises(InputError, match="unknown dataset"):
        datasets.load("nope", tmp_path, "x")


def test_bonn_marker_to_camera_correction(tmp_path):
    folder = tmp_path / "rgbd_bonn_balloon"
    marker = smooth_trajectory(5)
    write_tum_sequence(folder, 5, gt_c2w=marker)
    seq = datasets.load("bonn", tmp_path, "balloon")
    np.testing.assert_allclose(seq.distortion, [0.039903, -0.099343, -0.00073, -0.000144, 0])
    assert seq.depth_scale == 5000 and np.isclose(seq.intrinsics[0], 542.822841)
    expected = bonn.T_ROS.T @ marker @ bonn.T_ROS @ bonn.T_M
    # Camera centres follow the published formula exactly; rotations are proper.
    np.testing.assert_allclose(seq.gt_c2w[:, :3, 3], expected[:, :3, 3], atol=1e-7)
    r = seq.gt_c2w[:, :3, :3]
    np.testing.assert_allclose(r @ r.transpose(0, 2, 1), np.tile(np.eye(3), (5, 1, 1)), atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(r), 1.0)
    # The rotation is the published one up to its uniform scale (about 1.059).
    s = np.cbrt(np.linalg.det(expected[:, :3, :3]))
    np.testing.assert_allclose(r, expected[:, :3, :3] / s[:, None, None], atol=1e-3)


def _write_sintel(root: Path, seq: str, n: int, c2w: np.ndarray, k: np.ndarray) -> None:
    tr = root / "training"
    for i in range(n):
        stem = f"frame_{i + 1:04d}"
        write_image(tr / "final" / seq / f"{stem}.png", 12, 16)
        w2c = np.linalg.inv(c2w[i])
        cam = tr / "camdata_left" / seq / f"{stem}.cam"
        cam.parent.mkdir(parents=True, exist_ok=True)
        cam.write_bytes(np.float32(sintel.TAG).tobytes() + k.astype("<f8").tobytes() + w2c[:3].astype("<f8").tobytes())
        dpt = tr / "depth" / seq / f"{stem}.dpt"
        dpt.parent.mkdir(parents=True, exist_ok=True)
        depth = np.arange(12 * 16, dtype="<f4").reshape(12, 16) + i
        dpt.write_bytes(np.float32(sintel.TAG).tobytes() + np.array([16, 12], "<i4").tobytes() + depth.tobytes())


def test_sintel_cam_and_dpt(tmp_path):
    c2w = smooth_trajectory(4)
    k = np.array([[1120.0, 0, 511.5], [0, 1120.0, 217.5], [0, 0, 1]])
    _write_sintel(tmp_path, "alley_2", 4, c2w, k)
    seq = datasets.load("sintel", tmp_path, "alley_2")
    assert len(seq) == 4 and datasets.list_sequences("sintel", tmp_path) == ["alley_2"]
    np.testing.assert_allclose(seq.gt_c2w, c2w, atol=1e-12)
    np.testing.assert_allclose(seq.intrinsics, [1120, 1120, 511.5, 217.5])
    d = seq.depth(2)
    assert d.shape == (12, 16) and d[0, 0] == 2.0 and d[11, 15] == 12 * 16 - 1 + 2
    bad = tmp_path / "training" / "depth" / "alley_2" / "frame_0001.dpt"
    bad.write_bytes(bad.read_bytes()[:-4])
    with pytest.raises(InputError, match="frame_0001.dpt: bad size header"):
        seq.depth(0)


def test_seven_scenes(tmp_path):
    folder = tmp_path / "chess" / "seq-01"
    c2w = smooth_trajectory(3)
    for i in range(3):
        write_image(folder / f"frame-{i:06d}.color.png", 12, 16)
        d = np.full((12, 16), 1234, np.uint16)
        d[0, 0] = 65535
        cv2.imwrite(str(folder / f"frame-{i:06d}.depth.png"), d)
        np.savetxt(folder / f"frame-{i:06d}.pose.txt", c2w[i])
    seq = datasets.load("7scenes", tmp_path, "chess")
    assert seq.name == "chess/seq-01" and datasets.list_sequences("7-scenes", tmp_path) == ["chess/seq-01"]
    np.testing.assert_allclose(seq.gt_c2w, c2w)
    np.testing.assert_allclose(seq.intrinsics, [585, 585, 320, 240])
    d = seq.depth(1)
    assert d[0, 0] == 0 and np.isclose(d[1, 1], 1.234)


def test_scannet_export(tmp_path):
    folder = tmp_path / "scene0059_00"
    c2w = smooth_trajectory(3)
    for i in range(3):
        write_image(folder / "color" / f"{i}.jpg", 24, 32)
        (folder / "depth").mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(folder / "depth" / f"{i}.png"), np.full((12, 16), 2500, np.uint16))
        (folder / "pose").mkdir(exist_ok=True)
        pose = c2w[i] if i != 1 else np.full((4, 4), -np.inf)
        (folder / "pose" / f"{i}.txt").write_text("\n".join(" ".join(str(v) for v in r) for r in pose))
    (folder / "intrinsic").mkdir()
    np.savetxt(folder / "intrinsic" / "intrinsic_color.txt",
               np.array([[1170, 0, 647, 0], [0, 1170, 483, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]]))
    np.savetxt(folder / "intrinsic" / "intrinsic_depth.txt",
               np.array([[577, 0, 319, 0], [0, 577, 239, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]]))
    seq = datasets.load("scannet", tmp_path, "scene0059_00")
    np.testing.assert_array_equal(seq.gt_valid, [True, False, True])
    np.testing.assert_allclose(seq.gt_c2w[2], c2w[2])
    np.testing.assert_allclose(seq.intrinsics, [1170, 1170, 647, 483])
    np.testing.assert_allclose(seq.meta["depth_intrinsics"], [577, 577, 319, 239])
    assert seq.depth(0).shape == (12, 16) and np.allclose(seq.depth(0), 2.5)


def test_wildslam_mocap_release_layout(tmp_path):
    write_tum_sequence(tmp_path / "scene1" / "ball", 4)
    write_tum_sequence(tmp_path / "scene2" / "ANYmal1", 4)
    assert datasets.list_sequences("wildslam", tmp_path) == ["ANYmal1", "ball"]
    seq = datasets.load("wild_slam_mocap", tmp_path, "ANYmal1")
    np.testing.assert_allclose(seq.intrinsics[:2], [647.7445068359375, 646.9425659179688])
    assert seq.distortion is not None and seq.gt_valid.all()
    with pytest.raises(MissingInputError, match="umbrella"):
        datasets.load("wildslam", tmp_path, "umbrella")


def test_kitti_official_layout_and_camera_offset(tmp_path):
    seq_dir = tmp_path / "sequences" / "03"
    c2w = smooth_trajectory(4)
    for i in range(4):
        write_image(seq_dir / "image_0" / f"{i:06d}.png", 10, 20, gray=True)
        write_image(seq_dir / "image_2" / f"{i:06d}.png", 10, 20)
    p0 = np.array([[700.0, 0, 600, 0], [0, 700, 180, 0], [0, 0, 1, 0]])
    p2 = p0.copy()
    p2[:, 3] = [700 * 0.06, 0, 0]  # camera 2 sits 6 cm left (-x) of camera 0
    (seq_dir / "calib.txt").write_text("".join(f"P{k}: " + " ".join(map(str, p.ravel())) + "\n"
                                               for k, p in enumerate([p0, p0, p2, p2])))
    (seq_dir / "times.txt").write_text("".join(f"{0.1 * i:e}\n" for i in range(4)))
    (tmp_path / "poses").mkdir()
    np.savetxt(tmp_path / "poses" / "03.txt", c2w[:, :3].reshape(4, 12))
    seq = datasets.load("kitti", tmp_path, "03")
    assert seq.frame(0).shape == (10, 20, 3)
    np.testing.assert_allclose(seq.gt_c2w, c2w, atol=1e-12)
    cam2 = datasets.load("kitti", tmp_path, "03", camera=2)
    np.testing.assert_allclose(cam2.gt_c2w[:, :3, 3], c2w[:, :3, 3] - 0.06 * c2w[:, :3, 0], atol=1e-12)


def test_deepvideomvs_layout_is_lazy_and_checks_lengths(tmp_path):
    folder = tmp_path / "scene"
    c2w = smooth_trajectory(5)
    for i in range(5):
        write_image(folder / "rgb" / f"{i + 3:05d}.jpg", 12, 16)
        (folder / "depth").mkdir(exist_ok=True)
        cv2.imwrite(str(folder / "depth" / f"{i + 3:05d}.png"), np.full((12, 16), 1500, np.uint16))
    (folder / "rgb" / "00006.jpg").write_bytes(b"not a jpeg")  # corrupt frame 3
    np.savetxt(folder / "poses.txt", c2w.reshape(5, 16))
    np.savetxt(folder / "K.txt", np.array([[400.0, 0, 8], [0, 401, 6], [0, 0, 1]]))
    seq = datasets.load("hololens", tmp_path, "scene")  # loading reads no frame but the first
    it = seq.frames()
    assert [next(it).shape for _ in range(3)] == [(12, 16, 3)] * 3
    with pytest.raises(InputError, match="cannot decode image.*00006.jpg"):
        next(it)
    assert np.allclose(seq.depth(0), 1.5) and seq.intrinsics[1] == 401
    np.savetxt(folder / "poses.txt", c2w[:4].reshape(4, 16))
    with pytest.raises(InputError, match="poses.txt: 4 poses for 5 images"):
        datasets.load("deepvideomvs", tmp_path, "scene")


def test_real_hololens(shared_data):
    seq = datasets.load("hololens", shared_data, "hololens-000")
    assert len(seq) == 373 and seq.image_size == (360, 540)
    np.testing.assert_allclose(seq.intrinsics, [495.5677570, 495.4819626, 269.5028972, 169.1941121], atol=1e-6)
    assert seq.gt_valid.all()
    steps = np.linalg.norm(np.diff(seq.gt_c2w[:, :3, 3], axis=0), axis=1).sum()
    assert 20 < steps < 40  # "about 30 m of walking"
    d = seq.depth(0)
    assert 0.6 < (d > 0).mean() < 0.95 and 0.3 < np.median(d[d > 0]) < 10


def test_real_kitti(shared_data):
    assert datasets.list_sequences("kitti", shared_data) == ["kitti-06-first51"]
    seq = datasets.load("kitti", shared_data, "kitti-06-first51")
    assert len(seq) == 51 and seq.image_size == (370, 1226)
    np.testing.assert_allclose(seq.intrinsics, [707.0912, 707.0912, 601.8873, 183.1104])
    np.testing.assert_allclose(seq.gt_c2w[0], np.eye(4), atol=1e-6)
    rgb = seq.frame(10)
    assert rgb.shape == (370, 1226, 3) and np.array_equal(rgb[..., 0], rgb[..., 2])
    dist = np.linalg.norm(np.diff(seq.gt_c2w[:, :3, 3], axis=0), axis=1).sum()
    assert 50 < dist < 70  # "about 60 m of forward driving"
    assert seq.gt_c2w[-1, 2, 3] > 50  # driving along +z (OpenCV forward)
