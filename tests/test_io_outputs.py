"""Output writers: TUM, npz, png, json, plot, the atomic output folder, and the pose folder."""

import json

import cv2
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from wildpose.errors import InputError, OutputExistsError
from wildpose.io import (
    OutputFolder,
    PoseResult,
    plot_trajectory,
    read_pose_outputs,
    read_tum,
    save_json,
    save_npz,
    save_png,
    write_pose_outputs,
    write_tum,
)
from wildpose.io.intrinsics import resize_intrinsics


def _poses(n, seed=0, scale=50.0):
    rng = np.random.default_rng(seed)
    c2w = np.tile(np.eye(4), (n, 1, 1))
    c2w[:, :3, :3] = Rotation.random(n, random_state=seed).as_matrix()
    c2w[:, :3, 3] = rng.normal(0, scale, (n, 3))
    return c2w


def test_tum_round_trip(tmp_path):
    c2w = _poses(40)
    t = 1305031102.175304 + np.arange(40) / 30.0
    write_tum(tmp_path / "a.tum", t, c2w)
    t2, c2w2 = read_tum(tmp_path / "a.tum")
    np.testing.assert_allclose(t2, t, atol=1e-9, rtol=0)
    np.testing.assert_allclose(c2w2, c2w, atol=1e-9, rtol=0)
    body = [ln.split() for ln in (tmp_path / "a.tum").read_text().splitlines()[1:]]
    assert all(len(r) == 8 and float(r[7]) >= 0 for r in body)  # qw last, canonical sign
    # xyzw order: the file's quaternion is scipy's of the rotation.
    np.testing.assert_allclose([float(x) for x in body[0][4:]],
                               Rotation.from_matrix(c2w[0, :3, :3]).as_quat(canonical=True),
                               atol=1e-12)


def test_tum_read_by_evo(tmp_path):
    file_interface = pytest.importorskip("evo.tools.file_interface")
    c2w = _poses(10, seed=3)
    write_tum(tmp_path / "a.tum", np.arange(10) * 0.1, c2w)
    traj = file_interface.read_tum_trajectory_file(str(tmp_path / "a.tum"))
    np.testing.assert_allclose(np.stack(traj.poses_se3), c2w, atol=1e-9)


def test_tum_errors(tmp_path):
    (tmp_path / "bad.tum").write_text("0 1 2 3 0 0 0 1\n1 2 3 4 0 0 1\n")
    with pytest.raises(InputError, match="bad.tum:2: expected 8 numbers"):
        read_tum(tmp_path / "bad.tum")
    c2w = _poses(3)
    c2w[1, :3, :3] *= 1.1
    with pytest.raises(InputError, match="pose 1 is not rigid"):
        write_tum(tmp_path / "x.tum", np.arange(3), c2w)
    with pytest.raises(InputError, match="need 3 finite timestamps"):
        write_tum(tmp_path / "x.tum", np.arange(2), _poses(3))
    assert not (tmp_path / "x.tum").exists()


def test_npz_png_json_round_trips(tmp_path):
    a = np.random.default_rng(0).normal(size=(3, 4, 5)).astype(np.float32)
    save_npz(tmp_path / "a.npz", a=a, b=torch.arange(4))
    with np.load(tmp_path / "a.npz") as z:
        np.testing.assert_array_equal(z["a"], a)
        np.testing.assert_array_equal(z["b"], np.arange(4))
    d16 = np.random.default_rng(1).integers(0, 65535, (31, 47), dtype=np.uint16)
    save_png(tmp_path / "d.png", d16)
    back = cv2.imread(str(tmp_path / "d.png"), cv2.IMREAD_UNCHANGED)
    assert back.dtype == np.uint16
    np.testing.assert_array_equal(back, d16)
    rgb = np.zeros((5, 6, 3), np.uint8)
    rgb[..., 0] = 200
    save_png(tmp_path / "c.png", rgb)
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / "c.png"))[..., 2], 200)  # R of BGR
    with pytest.raises(InputError, match="float32"):
        save_png(tmp_path / "e.png", np.zeros((4, 4), np.float32))
    save_json(tmp_path / "r.json", {"a": np.float32(1.5), "b": np.arange(3), "c": float("nan"),
                                    "d": tmp_path, "e": (np.int64(2),)})
    assert json.loads((tmp_path / "r.json").read_text()) == {
        "a": 1.5, "b": [0, 1, 2], "c": None, "d": str(tmp_path), "e": [2]}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.npz", "c.png", "d.png", "r.json"]


def test_atomic_file_write_keeps_old_content(tmp_path, monkeypatch):
    save_npz(tmp_path / "a.npz", x=np.arange(3))

    def broken(fp, array, **kwargs):
        fp.write(b"partial")
        raise RuntimeError("disk full")
    monkeypatch.setattr(np.lib.format, "write_array", broken)
    with pytest.raises(RuntimeError):
        save_npz(tmp_path / "a.npz", x=np.arange(5))
    monkeypatch.undo()
    with np.load(tmp_path / "a.npz") as z:
        np.testing.assert_array_equal(z["x"], np.arange(3))
    assert [p.name for p in tmp_path.iterdir()] == ["a.npz"]


def test_output_folder_is_atomic(tmp_path):
    out = tmp_path / "run"
    with OutputFolder(out) as tmp:
        assert tmp != out and tmp.parent == tmp_path and not out.exists()
        (tmp / "a.txt").write_text("first")
    assert (out / "a.txt").read_text() == "first"
    with pytest.raises(OutputExistsError, match="run"):
        with OutputFolder(out):
            pass
    # A failure while overwriting leaves the previous folder intact and no partial folder.
    with pytest.raises(RuntimeError):
        with OutputFolder(out, overwrite=True) as tmp:
            (tmp / "b.txt").write_text("half")
            raise RuntimeError("crash")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]
    assert [p.name for p in out.iterdir()] == ["a.txt"]
    with OutputFolder(out, overwrite=True) as tmp:
        (tmp / "b.txt").write_text("second")
    assert [p.name for p in out.iterdir()] == ["b.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]
    # A failure on a fresh path leaves nothing.
    with pytest.raises(KeyboardInterrupt):
        with OutputFolder(tmp_path / "fresh") as tmp:
            (tmp / "x").write_text("x")
            raise KeyboardInterrupt
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]
    (tmp_path / "file").write_text("x")
    with pytest.raises(OutputExistsError, match="not a folder"):
        with OutputFolder(tmp_path / "file", overwrite=True):
            pass


def test_plot_trajectory(tmp_path):
    c2w = _poses(30, scale=1.0)
    kf = np.zeros(30, bool)
    kf[::5] = True
    plot_trajectory(tmp_path / "t.png", c2w, keyframe_mask=kf, gt_c2w=_poses(30, 1, 1.0))
    img = cv2.imread(str(tmp_path / "t.png"))
    assert img.shape == (500, 1100, 3) and img.std() > 10
    with pytest.raises(InputError, match="keyframe_mask has 3 entries for 30"):
        plot_trajectory(tmp_path / "u.png", c2w, keyframe_mask=[True, False, True])


def _result(n=6, k=3, e=4, masks_as="array"):
    rng = np.random.default_rng(0)
    H, W, Hin, Win = 48, 64, 60, 80
    masks = rng.random((n, Hin, Win)) > 0.7
    frame_indices = np.arange(n) * 2 + 1
    dyn = masks if masks_as == "array" else ((int(i), m) for i, m in zip(frame_indices, masks))
    return PoseResult(
        c2w=torch.from_numpy(_poses(n, scale=1.0)), frame_indices=frame_indices,
        timestamps=frame_indices / 30.0, keyframe_indices=[0, 2, 5],
        intrinsics=[60.0, 60.0, 31.5, 23.5], intrinsics_input=[75.0, 75.0, 39.5, 29.5],
        image_size=(H, W), input_size=(Hin, Win),
        keyframe_disps=rng.random((k, H // 8, W // 8)), static_prob=rng.random((n, 6, 8)),
        edge_ii=[0, 1, 1, 2], edge_jj=[1, 0, 2, 1], edge_masks=rng.random((e, 6, 8)),
        dynamic_masks_input_res=dyn, run_info={"input": {"path": "x.mp4"}, "time_s": 1.5}), masks


@pytest.mark.parametrize("masks_as", ["array", "iterable"])
def test_pose_outputs_round_trip(tmp_path, masks_as):
    result, masks = _result(masks_as=masks_as)
    with OutputFolder(tmp_path / "out") as tmp:
        write_pose_outputs(tmp, result)
    out = tmp_path / "out"
    names = sorted(p.name for p in out.iterdir())
    assert names == ["edges.npz", "keyframes.npz", "masks", "poses.npz", "report.html", "run.json",
                     "static_prob.npz", "trajectory.png", "trajectory.tum"]
    assert sorted(p.name for p in (out / "masks").iterdir()) == [
        f"dynamic_{i:06d}.png" for i in result.frame_indices]
    png = cv2.imread(str(out / "masks" / "dynamic_000003.png"), cv2.IMREAD_UNCHANGED)
    assert png.dtype == np.uint8 and set(np.unique(png)) == {0, 255}
    np.testing.assert_array_equal(png == 255, masks[1])
    t, c2w = read_tum(out / "trajectory.tum")
    np.testing.assert_allclose(c2w, result.c2w, atol=1e-9)
    with np.load(out / "keyframes.npz") as kf, np.load(out / "edges.npz") as ed:
        assert kf["disps"].dtype == np.float32 and ed["masks"].dtype == np.float16
        np.testing.assert_allclose(kf["c2w"], result.c2w[[0, 2, 5]])
        np.testing.assert_allclose(kf["intrinsics"], resize_intrinsics(result.intrinsics, 1 / 8))
    back = read_pose_outputs(out)
    for name in ("c2w", "frame_indices", "timestamps", "keyframe_indices", "intrinsics",
                 "intrinsics_input", "edge_ii", "edge_jj"):
        np.testing.assert_allclose(getattr(back, name), getattr(result, name), err_msg=name)
    assert back.image_size == (48, 64) and back.input_size == (60, 80)
    np.testing.assert_allclose(back.static_prob, result.static_prob, rtol=1e-6)
    np.testing.assert_allclose(back.edge_masks, result.edge_masks, atol=1e-3)
    assert back.run_info == {"input": {"path": "x.mp4"}, "time_s": 1.5}
    for (i, m), expected in zip(back.dynamic_masks(), masks):
        np.testing.assert_array_equal(m, expected)


def test_pose_result_errors(tmp_path):
    result, masks = _result()
    with pytest.raises(InputError, match="static_prob: expected shape \\[6, 6, 8\\]"):
        PoseResult(**{**vars(result), "static_prob": np.zeros((5, 6, 8))})
    with pytest.raises(InputError, match="keyframe_indices must increase"):
        PoseResult(**{**vars(result), "keyframe_indices": [0, 0, 5]})
    with pytest.raises(InputError, match="edge_ii / edge_jj"):
        PoseResult(**{**vars(result), "edge_jj": [1, 0, 3, 1]})
    with pytest.raises(InputError, match="not a multiple of 8"):
        PoseResult(**{**vars(result), "image_size": (50, 64)})
    partial = PoseResult(**{**vars(result), "dynamic_masks_input_res":
                            [(int(i), m) for i, m in zip(result.frame_indices[:-1], masks)]})
    with pytest.raises(InputError, match="missing for 1 frame.*frame 11"):
        with OutputFolder(tmp_path / "out") as tmp:
            write_pose_outputs(tmp, partial)
    assert not any(tmp_path.iterdir())  # nothing half-written
    wrong = PoseResult(**{**vars(result), "dynamic_masks_input_res": masks.astype(np.uint8)})
    with pytest.raises(InputError, match="frame 1: expected \\[60, 80\\] bool"):
        with OutputFolder(tmp_path / "out") as tmp:
            write_pose_outputs(tmp, wrong)


def test_configs_from_mappings_nest_and_name_unknown_keys():
    from wildpose.errors import InputError
    from wildpose.io.config import config_from_mapping
    from wildpose.pipeline import PoseConfig

    cfg = config_from_mapping(PoseConfig, {"tracker": {"backend": {"final_iters": [3, 4]}, "two_view": {
        "min_inliers": 50}, "window": {"ba": {"iterations": 2}}}, "dis": {"preset": "fast"}})
    assert cfg.tracker.backend.final_iters == (3, 4) and cfg.tracker.two_view.min_inliers == 50
    assert cfg.tracker.window.ba.iterations == 2 and cfg.dis.preset == "fast"
    assert cfg.tracker.window.size == PoseConfig().tracker.window.size  # the rest keeps its defaults
    assert cfg.tracker.loop == PoseConfig().tracker.loop
    assert config_from_mapping(PoseConfig, {"tracker": {"two_view": None}}).tracker.two_view is None
    assert config_from_mapping(PoseConfig, cfg) is cfg
    with pytest.raises(InputError, match=r"config\.tracker: unknown setting\(s\) windw"):
        config_from_mapping(PoseConfig, {"tracker": {"windw": 3}})
    with pytest.raises(InputError, match="must be a mapping"):
        config_from_mapping(PoseConfig, [1, 2])


def test_disk_maps(tmp_path):
    from wildpose.io import DiskMaps

    rng = np.random.default_rng(3)
    data = rng.random((7, 6, 8)).astype(np.float32)
    maps = DiskMaps(7, 6, 8, fill=1.0, dir=tmp_path)
    assert maps.shape == (7, 6, 8) and len(maps) == 7 and np.shape(maps) == (7, 6, 8)
    np.testing.assert_array_equal(maps[3], np.ones((6, 8), np.float32))
    for k in range(7):
        maps[k] = data[k]
    np.testing.assert_array_equal(np.asarray(maps), data)
    np.testing.assert_array_equal(np.stack(list(maps)), data)
    order = np.array([6, 0, 5, 1, 4, 2, 3])
    view = maps.reordered(order)
    np.testing.assert_array_equal(np.asarray(view), data[order])
    assert maps.reordered(np.arange(7)) is maps
    with pytest.raises(ValueError):
        maps.reordered([0, 0, 1, 2, 3, 4, 5])
    with pytest.raises(IndexError):
        maps[7]
    # The npz member is byte for byte what np.savez writes for the same array.
    save_npz(tmp_path / "a.npz", static_prob=view, frame_indices=np.arange(7))
    np.savez(tmp_path / "b.npz", static_prob=data[order], frame_indices=np.arange(7))
    import zipfile
    with zipfile.ZipFile(tmp_path / "a.npz") as a, zipfile.ZipFile(tmp_path / "b.npz") as b:
        assert a.namelist() == b.namelist()
        assert all(a.read(n) == b.read(n) for n in a.namelist())
    # A PoseResult keeps it on disk and writes the same folder as with the array.
    result, _ = _result()
    disk = DiskMaps(*result.static_prob.shape)
    for k, m in enumerate(result.static_prob):
        disk[k] = m
    on_disk = PoseResult(**{**vars(result), "static_prob": disk,
                            "dynamic_masks_input_res": result.dynamic_masks_input_res})
    assert on_disk.static_prob is disk
    with OutputFolder(tmp_path / "out") as tmp:
        write_pose_outputs(tmp, on_disk)
    with np.load(tmp_path / "out" / "static_prob.npz") as s:
        np.testing.assert_array_equal(s["static_prob"], result.static_prob.astype(np.float32))
