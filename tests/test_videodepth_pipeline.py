"""run_depth on a pose folder synthesised in the pose stage's format from hololens-000
ground truth, and its bad-input behaviour."""

import errno
import json
from dataclasses import replace

import cv2
import numpy as np
import pytest

import videodepth.pipeline as vp
from eval.datasets import load
from eval.metrics import depth_metrics
from videodepth.cvd import CVDConfig
from videodepth.export import read_depth_png
from videodepth.metrics import simulate_ba_init
from videodepth.pipeline import DepthStageConfig, run_depth
from wildpose.errors import InputError, MissingInputError, OutputExistsError
from wildpose.io.folders import OutputFolder
from wildpose.io.intrinsics import Calibration
from wildpose.io.outputs import PoseResult, write_pose_outputs
from wildpose.io.preprocess import Preprocessor

STRIDE, N = 4, 10
FAST = DepthStageConfig(cvd=CVDConfig(stage1_iters=60, stage2_iters=40), mesh_formats=("ply", "glb"))


def _make_pose_folder(shared_data, out):
    seq = load("deepvideomvs", shared_data, "hololens-000")
    idx = np.arange(0, STRIDE * N, STRIDE)
    pre = Preprocessor(Calibration(seq.intrinsics), seq.image_size, target_area=180 * 270)
    gt = np.stack([pre.depth(seq.depth(int(i))) for i in idx])
    kf = np.arange(0, N, 2)
    disps = simulate_ba_init(gt[kf], factor=8, noise=0.15, scale_jitter=0.1, seed=3)
    h8, w8 = disps.shape[1:]
    static = np.ones((N, h8, w8), np.float32)
    pose = PoseResult(
        c2w=seq.gt_c2w[idx], frame_indices=idx, timestamps=idx / 30.0, keyframe_indices=kf,
        intrinsics=pre.intrinsics, intrinsics_input=pre.intrinsics_input,
        image_size=pre.working_size, input_size=pre.input_size, keyframe_disps=disps,
        static_prob=static, edge_ii=np.array([0]), edge_jj=np.array([1]),
        edge_masks=np.ones((1, h8, w8), np.float32),
        dynamic_masks_input_res=np.zeros((N, *pre.input_size), bool),
        run_info={"input": {"path": str(seq.frame_paths[0].parent), "kind": "images",
                            "selection": {"stride": STRIDE, "start": 0, "end": STRIDE * N,
                                          "max_frames": None}},
                  "preprocessing": pre.describe()})
    with OutputFolder(out) as tmp:
        write_pose_outputs(tmp, pose)
    return gt, disps, seq, idx


@pytest.fixture(scope="module")
def done(shared_data, tmp_path_factory):
    folder = tmp_path_factory.mktemp("run") / "poses"
    gt, disps, seq, idx = _make_pose_folder(shared_data, folder)
    summary = run_depth(folder, config=FAST, progress=False)
    return folder, gt, disps, summary


def test_run_depth_writes_every_output(done):
    folder, gt, disps, summary = done
    with np.load(folder / "depth.npz") as d:
        depth = d["depth"]
        assert d["intrinsics"][0] == pytest.approx(summary["intrinsics_depth"][0])
        assert list(d["frame_indices"]) == list(range(0, STRIDE * N, STRIDE))
        assert d["uncertainty"].shape == depth.shape
        assert "init_depth" not in d.files  # only with save_init
    assert depth.shape[1:] == (gt.shape[1] // 2, gt.shape[2] // 2)
    for name in ("points.ply", "mesh.ply", "mesh.glb", "transforms.json", "preview.mp4",
                 "sparse/0/images.txt", "images/000000.jpg", "depth/000004.png", "depth_run.json"):
        assert (folder / name).is_file(), name
    png = read_depth_png(folder / "depth" / "000004.png")
    assert np.abs(png - depth[1])[depth[1] < 13].max() <= 1 / 5000
    assert summary["points"] > 1000 and summary["mesh_triangles"] > 1000
    assert not list(folder.glob(".depth-partial-*"))
    # The optimised depth beats the (propagated, upsampled) BA initialisation.
    def up(x):
        return np.stack([cv2.resize(m, gt.shape[:0:-1], interpolation=cv2.INTER_LINEAR) for m in x])
    kf = np.arange(0, N, 2)
    m_cvd = depth_metrics(up(depth)[kf], gt[kf])
    m_init = depth_metrics(up(1 / disps), gt[kf])
    assert m_cvd.abs_rel < m_init.abs_rel and m_cvd.delta1 >= m_init.delta1


def test_existing_outputs_are_refused_and_kept(done):
    folder, *_ = done
    before = (folder / "depth.npz").read_bytes()
    with pytest.raises(OutputExistsError, match="depth.npz"):
        run_depth(folder, config=FAST, progress=False)
    assert (folder / "depth.npz").read_bytes() == before


def test_missing_or_mismatched_pose_folder(tmp_path, done):
    with pytest.raises(MissingInputError):
        run_depth(tmp_path / "nope", progress=False)
    (tmp_path / "half").mkdir()
    with pytest.raises(MissingInputError, match="poses.npz"):
        run_depth(tmp_path / "half", progress=False)
    folder, *_ = done
    frames = np.zeros((N - 1, 360, 540, 3), np.uint8)
    with pytest.raises(InputError, match="pose folder has"):
        run_depth(folder, frames, config=FAST, overwrite=True, progress=False)


def test_bad_depth_priors(done, tmp_path):
    folder, *_ = done
    before = (folder / "depth.npz").read_bytes()
    for name, arr in (("nan", np.full((360, 540), np.nan, np.float32)),
                      ("size", np.ones((100, 100), np.float32))):
        prior = tmp_path / name
        prior.mkdir()
        for f in range(0, STRIDE * N, STRIDE):
            np.save(prior / f"{f:06d}.npy", arr)
        with pytest.raises(InputError, match=f"{f:06d}.npy|000000.npy"):
            run_depth(folder, depth_prior=prior, config=FAST, overwrite=True, progress=False)
    assert (folder / "depth.npz").read_bytes() == before


def test_metric_prior_is_aligned_to_the_pose_scale(shared_data, tmp_path):
    folder = tmp_path / "poses"
    gt, disps, seq, idx = _make_pose_folder(shared_data, folder)
    prior = tmp_path / "prior"
    prior.mkdir()
    for i in idx:  # a "metric" prior off by a factor of 2
        np.save(prior / f"{int(i):06d}.npy", 2.0 * seq.depth(int(i)))
    cfg = DepthStageConfig(cvd=CVDConfig(stage1_iters=20, stage2_iters=10), mesh=False,
                           exports=(), preview=False)
    summary = run_depth(folder, depth_prior=prior, config=replace(cfg, save_init=True),
                        progress=False)
    assert summary["prior_scale_to_poses"] == pytest.approx(2.0, rel=0.1)
    # The optimiser started from the prior in the poses' scale (the true depth, here).
    with np.load(folder / "depth.npz") as d:
        init, depth = d["init_depth"], d["depth"]
    assert init.shape == depth.shape
    half = np.stack([cv2.resize(g, init.shape[:0:-1], interpolation=cv2.INTER_NEAREST) for g in gt])
    ok = (half > 0) & (init > 0)
    assert np.median(init[ok] / half[ok]) == pytest.approx(1.0, abs=0.05)
    # Depth for a subset: the scale still comes from all keyframes (2, 4, 8 are not in it).
    summary = run_depth(folder, depth_prior=prior, config=replace(cfg, every=3), overwrite=True,
                        progress=False)
    assert summary["frames"] == 4
    assert summary["prior_scale_to_poses"] == pytest.approx(2.0, rel=0.1)


def test_full_disk_leaves_the_folder_unchanged(shared_data, tmp_path, monkeypatch):
    folder = tmp_path / "poses"
    _make_pose_folder(shared_data, folder)
    before = sorted(p.name for p in folder.iterdir())

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(vp, "write_ply_points", full)
    cfg = DepthStageConfig(cvd=CVDConfig(stage1_iters=5, stage2_iters=5), mesh=False)
    with pytest.raises(OSError) as err:
        run_depth(folder, config=cfg, progress=False)
    assert err.value.errno == errno.ENOSPC
    assert sorted(p.name for p in folder.iterdir()) == before


def test_cli_runs_the_depth_stage_alone(done, tmp_path, capsys):
    from videodepth.cli import main

    folder, *_ = done
    assert main(["--pose-dir", str(folder), "--overwrite", "--cvd-iters", "5", "5", "--quiet",
                 "--mesh", "--mesh-formats", "obj", "--export", "colmap"]) == 0
    assert "frames" in capsys.readouterr().err
    assert (folder / "mesh.obj").is_file() and (folder / "sparse" / "0" / "cameras.txt").is_file()
    assert main(["--pose-dir", str(tmp_path / "missing"), "--quiet"]) == 2
    assert "pose folder not found" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_:  # argparse refuses it before any work
        main(["--pose-dir", str(folder), "--overwrite", "--depth-every", "0", "--quiet"])
    assert exit_.value.code == 2 and "--depth-every" in capsys.readouterr().err
    # --device reaches the optimiser, and one this machine lacks is refused up front.
    from videodepth.cli import build_parser, depth_config

    assert depth_config(build_parser().parse_args(["--device", "cpu"])).cvd.device == "cpu"
    before = (folder / "depth.npz").read_bytes()
    assert main(["--pose-dir", str(folder), "--overwrite", "--device", "tpu:7", "--quiet"]) == 2
    assert "unknown device 'tpu:7'" in capsys.readouterr().err
    assert (folder / "depth.npz").read_bytes() == before


def test_exr_export_holds_the_float_depth(done):
    pytest.importorskip("OpenEXR")
    from videodepth.cli import main
    from videodepth.export import read_depth_exr

    folder, *_ = done
    assert main(["--pose-dir", str(folder), "--overwrite", "--cvd-iters", "5", "5", "--quiet",
                 "--export", "exr", "--no-preview"]) == 0
    depth = np.load(folder / "depth.npz")["depth"]
    files = sorted((folder / "depth_exr").glob("*.exr"))
    assert len(files) == len(depth) and [f.stem for f in files] == sorted(
        p.stem for p in (folder / "depth").glob("*.png"))
    np.testing.assert_array_equal(read_depth_exr(files[1]), depth[1])


def test_exr_export_without_the_package_is_refused_before_any_work(monkeypatch):
    import builtins

    from wildpose.errors import MissingPackageError

    real_import = builtins.__import__

    def no_openexr(name, *a, **k):
        if name == "OpenEXR":
            raise ImportError("No module named 'OpenEXR'")
        return real_import(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", no_openexr)
    with pytest.raises(MissingPackageError, match="wildpose\\[exr\\]"):
        DepthStageConfig(exports=("exr",))


def test_depth_stage_never_works_above_the_input_resolution():
    # A 120x160 input is upscaled to 384x512 for the pose stage; the depth stage brings the
    # frames back to the input's size, with the input's intrinsics.
    rng = np.random.default_rng(0)
    K = np.array([150.0, 150.0, 79.5, 59.5])
    texture = cv2.GaussianBlur(rng.uniform(0, 255, (120, 160, 3)), (0, 0), 2.0)
    frame = np.clip((texture - 128) * 3 + 128, 0, 255).astype(np.uint8)
    pre = Preprocessor(Calibration(K), (120, 160))
    assert pre.working_size == (384, 512)
    frames, Kd = vp.depth_stage_frames(pre(frame)[None], pre.intrinsics, pre)
    assert frames.shape == (1, 120, 160, 3)
    np.testing.assert_allclose(Kd, K, atol=1e-9)
    assert np.abs(frames[0].astype(float) - frame).mean() < 2.0
    # A downscaled input keeps the working frames as they are.
    big = Preprocessor(Calibration(K * 4 + [1.5, 1.5, 1.5, 1.5]), (480, 640))
    same, Ks = vp.depth_stage_frames(np.zeros((2, *big.working_size, 3), np.uint8),
                                     big.intrinsics, big)
    assert same.shape == (2, *big.working_size, 3)
    np.testing.assert_allclose(Ks, big.intrinsics)


def test_depth_every_kth_frame_keeps_their_poses(shared_data, tmp_path):
    folder = tmp_path / "poses"
    gt, disps, seq, idx = _make_pose_folder(shared_data, folder)
    cfg = replace(FAST, every=3, mesh=False)
    summary = run_depth(folder, config=cfg, progress=False)
    sel = np.arange(0, N, 3)
    assert summary["frames"] == len(sel) and summary["every"] == 3 and summary["pose_frames"] == N
    with np.load(folder / "depth.npz") as d:
        assert list(d["frame_indices"]) == list(idx[sel])
        depth = d["depth"]
    frames = json.loads((folder / "transforms.json").read_text())["frames"]
    opengl = np.diag([1.0, -1.0, -1.0, 1.0])
    got = np.array([f["transform_matrix"] for f in frames])
    np.testing.assert_allclose(got, seq.gt_c2w[idx[sel]] @ opengl, atol=1e-6)
    # The subset's depth is as good as the same frames' depth from the full run.
    def up(x):
        return np.stack([cv2.resize(m, gt.shape[:0:-1], interpolation=cv2.INTER_LINEAR) for m in x])
    assert depth_metrics(up(depth), gt[sel]).abs_rel < 0.2
    with pytest.raises(InputError, match="at least 2"):
        run_depth(folder, config=replace(FAST, every=N), overwrite=True, progress=False)
    with pytest.raises(InputError, match="positive integer"):
        DepthStageConfig(every=0)


def test_propagated_disparity_of_chosen_frames_equals_the_full_run():
    rng = np.random.default_rng(0)
    n, h, w = 7, 12, 16
    c2w = np.tile(np.eye(4), (n, 1, 1))
    c2w[:, 0, 3] = np.linspace(0, 0.3, n)
    c2w[:, 2, 3] = np.linspace(0, 0.2, n)
    disps = rng.uniform(0.2, 1.0, (3, h, w)).astype(np.float32)
    K = np.array([14.0, 14.0, 8.0, 6.0])
    full = vp.propagate_keyframe_disparity(disps, np.array([0, 3, 6]), c2w, K)
    part = vp.propagate_keyframe_disparity(disps, np.array([0, 3, 6]), c2w, K, positions=[1, 4, 5])
    assert np.array_equal(part, full[[1, 4, 5]])
    assert np.array_equal(full[3], disps[1]) and not np.array_equal(full[1], disps[0])


def test_a_failed_rerun_keeps_the_earlier_results_and_a_rerun_leaves_no_stale_ones(tmp_path, capsys):
    from videodepth.cli import main
    from wildpose.synth import SceneConfig, generate, write_tum

    seq = generate(SceneConfig(height=96, width=128, frames=8, motion="lateral", dynamic=1, seed=4))
    scene = write_tum(seq, tmp_path / "scene", video=False)
    out = tmp_path / "result"
    base = [str(scene), "--intrinsics", *map(str, seq.intrinsics), "--out", str(out), "--quiet",
            "--cvd-iters", "5", "5", "--no-preview"]
    assert main(base + ["--mesh"]) == 0
    before = sorted(p.name for p in out.iterdir())
    depth = (out / "depth.npz").read_bytes()
    # Tracking succeeds, then the depth stage refuses (1 frame in 100 of 8 leaves 1): the
    # earlier folder is whole, nothing temporary is left.
    assert main(base + ["--overwrite", "--depth-every", "100"]) == 2
    assert "--depth-every" in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == before and "mesh.ply" in before
    assert (out / "depth.npz").read_bytes() == depth
    assert sorted(p.name for p in tmp_path.iterdir()) == ["result", "scene"]
    # The depth stage alone, again without --mesh: the earlier mesh goes with the old run.
    assert main(["--pose-dir", str(out), "--overwrite", "--quiet", "--cvd-iters", "5", "5",
                 "--no-preview"]) == 0
    assert not (out / "mesh.ply").exists() and (out / "depth.npz").is_file()
    assert main(["--pose-dir", str(out), "--out", str(tmp_path / "x"), "--quiet"]) == 2
    assert "no --out" in capsys.readouterr().err
