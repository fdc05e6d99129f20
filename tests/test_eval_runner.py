"""Runners, reports and wp-eval: --pred folders, an injected pipeline, and bad input."""

import csv

import cv2
import numpy as np
import pytest
from eval_fixtures import write_tum_sequence

from eval import datasets
from eval.cli import main
from eval.io import write_tum
from eval.metrics import ate
from eval.protocols import load_protocol
from eval.runner import run_depth_benchmark, run_pose_benchmark
from wildpose.errors import InputError, MissingInputError, OutputExistsError


def _noisy(gt, rng, sigma, scale=0.5):
    out = gt.copy()
    out[:, :3, 3] = scale * gt[:, :3, 3] + [3.0, -1.0, 0.5] + sigma * rng.standard_normal((len(gt), 3))
    return out


def _write_pred(folder, c2w, timestamps, keyframes=None, depth=None):
    folder.mkdir(parents=True)
    n = len(c2w)
    np.savez(folder / "poses.npz", c2w=c2w, frame_indices=np.arange(n), timestamps=timestamps,
             keyframe_indices=np.arange(0, n, 5) if keyframes is None else keyframes,
             intrinsics=np.ones(4), intrinsics_input=np.ones(4))
    write_tum(folder / "trajectory.tum", timestamps, c2w)
    if depth is not None:
        np.savez(folder / "depth.npz", depth=depth.astype(np.float32), frame_indices=np.arange(len(depth)),
                 intrinsics=np.ones(4))


def _rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_pred_dir_on_real_hololens_via_cli(shared_data, tmp_path):
    seq = datasets.load("hololens", shared_data, "hololens-000")
    pred = _noisy(seq.gt_c2w, np.random.default_rng(0), 0.02)
    _write_pred(tmp_path / "pred" / "hololens-000", pred, seq.timestamps)
    out = tmp_path / "report"
    assert main(["pose", "--dataset", "hololens", "--root", str(shared_data), "--pred", str(tmp_path / "pred"),
                 "--out", str(out)]) == 0
    row = _rows(out / "per_sequence.csv")[0]
    expected = ate(pred, seq.gt_c2w).rmse
    assert float(row["ate_rmse_m"]) == pytest.approx(expected, rel=1e-9)
    # 3-D noise of sqrt(3) * 2 cm, magnified by 1 / 0.5 when mapped back to the GT scale
    assert expected == pytest.approx(np.sqrt(3) * 0.02 / 0.5, rel=0.1)
    assert float(row["align_scale"]) == pytest.approx(2.0, rel=0.01)
    assert int(row["matched"]) == 373 and int(row["keyframes"]) == 75
    assert float(row["ate_keyframes_rmse_m"]) > 0
    table = (out / "table.md").read_text()
    assert "Ours (this run)" in table and f"{expected:.4f}" in table
    png = cv2.imread(str(out / "plots" / "hololens-000.png"))
    assert png is not None and png.shape[0] > 200 and png.std() > 10
    # An existing report is refused unless --overwrite.
    assert main(["pose", "--dataset", "hololens", "--root", str(shared_data), "--pred", str(tmp_path / "pred"),
                 "--out", str(out)]) == 2
    assert main(["pose", "--dataset", "hololens", "--root", str(shared_data), "--pred", str(tmp_path / "pred"),
                 "--out", str(out), "--alignment", "se3", "--overwrite"]) == 0
    assert float(_rows(out / "per_sequence.csv")[0]["ate_rmse_m"]) > 5 * expected  # scale 0.5 uncorrected


def test_a_clockless_dataset_pairs_frames_by_index(shared_data, tmp_path):
    # wp-pose on hololens-000/rgb reads the stems 00003... as seconds; the dataset's clock
    # is index / 30. The frames must still pair one to one.
    seq = datasets.load("hololens", shared_data, "hololens-000")
    pred = _noisy(seq.gt_c2w, np.random.default_rng(0), 0.02)
    _write_pred(tmp_path / "pred" / "hololens-000", pred, 3.0 + np.arange(len(pred)))
    out = tmp_path / "report"
    assert main(["pose", "--dataset", "hololens", "--root", str(shared_data), "--pred",
                 str(tmp_path / "pred"), "--out", str(out)]) == 0
    row = _rows(out / "per_sequence.csv")[0]
    assert int(row["matched"]) == 373
    assert float(row["ate_rmse_m"]) == pytest.approx(ate(pred, seq.gt_c2w).rmse, rel=1e-9)


def test_injected_pipeline_on_real_kitti_writes_runtime(shared_data, tmp_path):
    seq = datasets.load("kitti", shared_data, "kitti-06-first51")
    calls = []

    def fake_run_pose(frames, intrinsics, out_dir, *, timestamps=None, distortion=None, config=None,
                      overwrite=False):
        n = sum(1 for f in frames if f.shape == (370, 1226, 3))  # consumes the lazy iterator
        calls.append((n, intrinsics.copy(), config))
        _write_pred(out_dir, _noisy(seq.gt_c2w, np.random.default_rng(1), 0.1), timestamps)
        return out_dir

    out = run_pose_benchmark(load_protocol("kitti"), shared_data, tmp_path / "r", pipeline=fake_run_pose,
                             config={"k": 1})
    assert calls[0][0] == 51 and np.allclose(calls[0][1], seq.intrinsics) and calls[0][2] == {"k": 1}
    row = _rows(out / "per_sequence.csv")[0]
    assert float(row["fps"]) > 0 and row["memory_kind"]
    assert "Ours (this run)" in (out / "runtime.md").read_text()
    assert (out / "predictions" / "kitti-06-first51" / "poses.npz").is_file()


def test_bonn_report_shows_published_rows_beside_ours(tmp_path):
    root = tmp_path / "bonn"
    for name in ("rgbd_bonn_balloon", "rgbd_bonn_crowd"):
        write_tum_sequence(root / name, 30)
    preds = tmp_path / "pred"
    for name in ("rgbd_bonn_balloon", "rgbd_bonn_crowd"):
        seq = datasets.load("bonn", root, name)
        _write_pred(preds / name, _noisy(seq.gt_c2w, np.random.default_rng(2), 0.01), seq.timestamps)
    out = run_pose_benchmark(load_protocol("bonn"), root, tmp_path / "r",
                             sequences=["rgbd_bonn_balloon", "rgbd_bonn_crowd"], pred_dir=preds)
    table = (out / "table.md").read_text()
    for method in ("MASt3R-SLAM", "VGGT", "pi3", "DROID-SLAM", "WildGS-SLAM", "MegaSaM", "ViPE", "WildPose"):
        assert f"| {method} |" in table
    assert "| DROID-SLAM | 7.5 | 4.1 | 5.2 | 6.5 | 4.3 | 5.4 | 2.3 | 4.0 | 4.91 |" in table
    ours = next(r for r in _rows(out / "table.csv") if r["method"] == "Ours (this run)")
    assert ours["Balloon2"] == "" and float(ours["Balloon"]) > 0  # cm, not evaluated columns empty
    per = _rows(out / "per_sequence.csv")
    assert float(ours["Avg."]) == pytest.approx(np.mean([float(r["ate_rmse_cm"]) for r in per]))
    assert "average over the 2 of 8" in table


def test_a_partial_download_scores_the_sequences_that_are_there(tmp_path, caplog):
    root = tmp_path / "bonn"
    preds = tmp_path / "pred"
    for name in ("rgbd_bonn_balloon", "rgbd_bonn_crowd"):  # 2 of the protocol's 8
        write_tum_sequence(root / name, 30)
        seq = datasets.load("bonn", root, name)
        _write_pred(preds / name, _noisy(seq.gt_c2w, np.random.default_rng(2), 0.01), seq.timestamps)
    proto = load_protocol("bonn")
    with caplog.at_level("WARNING"):
        out = run_pose_benchmark(proto, root, tmp_path / "r", pred_dir=preds)
    assert sorted(r["sequence"] for r in _rows(out / "per_sequence.csv")) == \
        ["rgbd_bonn_balloon", "rgbd_bonn_crowd"]
    absent = [s for s in proto.sequences if s not in ("rgbd_bonn_balloon", "rgbd_bonn_crowd")]
    assert len(absent) == 6 and all(s in caplog.text for s in absent)
    table = (out / "table.md").read_text()
    assert "Not under the dataset root, so not evaluated: " + ", ".join(absent) in table
    # Named explicitly, an absent sequence is an error; a damaged one always is.
    with pytest.raises(MissingInputError, match="sequence folder not found"):
        run_pose_benchmark(proto, root, tmp_path / "r2", pred_dir=preds,
                           sequences=["rgbd_bonn_balloon", "rgbd_bonn_person_tracking"])
    (root / "rgbd_bonn_crowd" / "groundtruth.txt").unlink()  # damaged, not absent
    with pytest.raises(MissingInputError) as err:
        run_pose_benchmark(proto, root, tmp_path / "r3", pred_dir=preds)
    assert not isinstance(err.value, datasets.base.MissingSequenceError)
    (tmp_path / "empty").mkdir()
    with pytest.raises(MissingInputError, match="none of the 8"):
        run_pose_benchmark(proto, tmp_path / "empty", tmp_path / "r4", pred_dir=preds)


def test_depth_stride_report(tmp_path):
    root = tmp_path / "bonn"
    rng = np.random.default_rng(4)
    gt_depth = rng.uniform(0.5, 6.0, size=(25, 24, 32))
    write_tum_sequence(root / "rgbd_bonn_balloon", 25, depth=gt_depth)
    stored = np.round(gt_depth * 5000) / 5000
    picked = stored[::10]  # stride 10 -> frames 0, 10, 20
    pred = 0.5 * picked + 0.2
    pred[:, :12] = cv2.resize(pred[0], (32, 24))[None, :12]  # some error on half the image
    pred_small = np.stack([cv2.resize(p, (16, 12), interpolation=cv2.INTER_NEAREST) for p in pred])
    seq = datasets.load("bonn", root, "balloon").subset(np.arange(0, 25, 10))
    _write_pred(tmp_path / "pred" / "rgbd_bonn_balloon", seq.gt_c2w, seq.timestamps, depth=pred_small)
    out = tmp_path / "r"
    assert main(["depth", "--dataset", "bonn", "--root", str(root), "--stride", "10", "--sequences",
                 "rgbd_bonn_balloon", "--pred", str(tmp_path / "pred"), "--out", str(out)]) == 0
    row = _rows(out / "per_sequence.csv")[0]
    assert int(row["frames"]) == 3
    assert 0.01 < float(row["abs_rel"]) < 1.0 and 0 < float(row["delta1"]) < 1
    table = (out / "table.md").read_text()
    assert "| WildPose | 0.12 | 0.22 | 96.3 |" in table and "Ours (this run)" in table
    names = sorted(p.name for p in (out / "depth_errors").glob("*.png"))
    assert names == [f"rgbd_bonn_balloon_{i:06d}.png" for i in (0, 10, 20)]
    # A perfect affine prediction scores zero once aligned.
    exact = tmp_path / "exact"
    _write_pred(exact / "rgbd_bonn_balloon", seq.gt_c2w, seq.timestamps, depth=0.5 * picked + 0.2)
    out2 = run_depth_benchmark(load_protocol("bonn_depth"), root, tmp_path / "r2", sequences=["balloon"],
                               pred_dir=exact)
    assert float(_rows(out2 / "per_sequence.csv")[0]["abs_rel"]) < 1e-6


def test_bad_predictions_name_file_and_reason(tmp_path):
    root = tmp_path / "bonn"
    write_tum_sequence(root / "rgbd_bonn_balloon", 20)
    seq = datasets.load("bonn", root, "balloon")
    proto = load_protocol("bonn")
    kw = dict(sequences=["balloon"])
    # Too few poses for the ground truth.
    _write_pred(tmp_path / "short" / "rgbd_bonn_balloon", seq.gt_c2w[:5], seq.timestamps[:5])
    with pytest.raises(InputError, match=r"short/rgbd_bonn_balloon/poses.npz: 5 poses for 20 frames"):
        run_pose_benchmark(proto, root, tmp_path / "r1", pred_dir=tmp_path / "short", **kw)
    assert not (tmp_path / "r1").exists() and not list(tmp_path.glob(".r1.*"))
    # Timestamps in another clock.
    _write_pred(tmp_path / "clock" / "rgbd_bonn_balloon", seq.gt_c2w, seq.timestamps - 1e9)
    with pytest.raises(InputError, match="within 0.02 s of a ground-truth timestamp"):
        run_pose_benchmark(proto, root, tmp_path / "r2", pred_dir=tmp_path / "clock", **kw)
    # A static prediction cannot be Sim(3)-aligned.
    _write_pred(tmp_path / "static" / "rgbd_bonn_balloon", np.tile(np.eye(4), (20, 1, 1)), seq.timestamps)
    with pytest.raises(InputError, match="predicted trajectory is degenerate"):
        run_pose_benchmark(proto, root, tmp_path / "r3", pred_dir=tmp_path / "static", **kw)
    with pytest.raises(MissingInputError, match="no prediction folder for 'rgbd_bonn_balloon'"):
        run_pose_benchmark(proto, root, tmp_path / "r4", pred_dir=tmp_path / "none", **kw)
    with pytest.raises(InputError, match="pipeline 'no_such_module:run' is not available.*--pred"):
        run_pose_benchmark(proto, root, tmp_path / "r5", pipeline="no_such_module:run", **kw)
    (tmp_path / "r6").mkdir()
    with pytest.raises(OutputExistsError):
        run_pose_benchmark(proto, root, tmp_path / "r6", pred_dir=tmp_path / "static", **kw)
    # Depth: frame indices outside the strided selection.
    _write_pred(tmp_path / "deep" / "rgbd_bonn_balloon", seq.gt_c2w, seq.timestamps, depth=np.ones((5, 24, 32)))
    with pytest.raises(InputError, match=r"depth.npz: frame_indices 0..4 fall outside the 2 frames"):
        run_depth_benchmark(load_protocol("bonn_depth"), root, tmp_path / "r7", pred_dir=tmp_path / "deep", **kw)


def test_depth_benchmark_runs_the_default_pipeline(tmp_path, capsys):
    # wp-eval depth without --pred runs pose and depth stages (videodepth.pipeline:
    # run_video_depth) on the protocol's frames; --config maps onto their settings.
    from wildpose.synth import SceneConfig, generate
    from wildpose.synth import write_tum as write_scene

    seq = generate(SceneConfig(height=480, width=640, frames=16, motion="handheld", dynamic=1,
                               seed=1))
    write_scene(seq, tmp_path / "bonn" / "rgbd_bonn_balloon", video=False)
    fast = tmp_path / "fast.yaml"
    fast.write_text("pose: {tracker: {warmup: {keyframes: 4}}}\n"
                    "depth: {cvd: {stage1_iters: 10, stage2_iters: 5}, mesh: false, "
                    "preview: false, exports: []}\n")
    args = ["depth", "--dataset", "bonn", "--root", str(tmp_path / "bonn"), "--stride", "2",
            "--sequences", "rgbd_bonn_balloon", "--config", str(fast)]
    assert main(args + ["--out", str(tmp_path / "r")]) == 0
    row = _rows(tmp_path / "r" / "per_sequence.csv")[0]
    assert int(row["frames"]) == 8 and float(row["coverage"]) == 1.0
    assert 0 < float(row["abs_rel"]) < 1 and 0 < float(row["delta1"]) <= 1
    # All 16 frames tracked, depth for the same 8 (wp-depth --depth-every 2).
    assert main(args + ["--out", str(tmp_path / "r3"), "--track-all-frames"]) == 0
    row = _rows(tmp_path / "r3" / "per_sequence.csv")[0]
    assert int(row["frames"]) == 8 and float(row["coverage"]) == 1.0
    assert 0 < float(row["abs_rel"]) < 1
    assert "All frames tracked, depth for 1 frame in 2" in (tmp_path / "r3" / "table.md").read_text()
    assert main(args + ["--out", str(tmp_path / "r4"), "--track-all-frames", "--pred",
                        str(tmp_path)]) == 2
    assert "--track-all-frames" in capsys.readouterr().err
    fast.write_text("depth: {cvd: {stage_1_iters: 10}}\n")
    assert main(args + ["--out", str(tmp_path / "r2")]) == 2
    assert "unknown setting(s) stage_1_iters" in capsys.readouterr().err


def test_wildpose_depth_maps_are_brought_back_through_the_working_crop(tmp_path):
    # A wildpose folder's depth covers the pose stage's working crop (here 32x56 of the
    # 39x57 resized 48x70 input, top rows cropped), at half its resolution. Its true depth,
    # so mapped, must score as exact; stretching the map over the whole frame would not.
    import torch

    from eval.metrics import depth_metrics
    from wildpose.io import Calibration
    from wildpose.io.folders import OutputFolder
    from wildpose.io.outputs import PoseResult, write_pose_outputs
    from wildpose.io.preprocess import Preprocessor

    n, size = 3, (48, 70)
    pre = Preprocessor(Calibration([60.0, 60.0, 34.5, 23.5]), size, target_area=40 * 56)
    assert pre.crop.top > 0 and pre.working_size == (32, 56)
    v, u = np.mgrid[0:size[0], 0:size[1]].astype(np.float64)
    # A bump in the middle, flat towards the borders that the crop removes.
    bump = np.exp(-((u - 35) ** 2 / (2 * 8.0 ** 2) + (v - 24) ** 2 / (2 * 5.0 ** 2)))
    gt_depth = np.stack([2.0 + (1.5 + 0.02 * i) * bump for i in range(21)])
    root = tmp_path / "bonn"
    write_tum_sequence(root / "rgbd_bonn_balloon", 21, depth=gt_depth, h=size[0], w=size[1])
    seq = datasets.load("bonn", root, "balloon").subset(np.arange(0, 21, 10))  # stride 10
    h, w = pre.working_size
    k8 = (h // 8, w // 8)
    result = PoseResult(
        c2w=torch.from_numpy(seq.gt_c2w), frame_indices=np.arange(n), timestamps=seq.timestamps,
        keyframe_indices=[0, n - 1], intrinsics=pre.intrinsics, intrinsics_input=pre.intrinsics_input,
        image_size=(h, w), input_size=size, keyframe_disps=np.ones((2, *k8)),
        static_prob=np.ones((n, *k8)), edge_ii=[0], edge_jj=[1], edge_masks=np.ones((1, *k8)),
        dynamic_masks_input_res=np.zeros((n, *size), bool),
        run_info={"preprocessing": pre.describe()})
    folder = tmp_path / "pred" / "rgbd_bonn_balloon"
    with OutputFolder(folder) as tmp:
        write_pose_outputs(tmp, result)
    stored = np.stack([seq.depth(i) for i in range(n)])
    half = np.stack([cv2.resize(pre.depth(d), (w // 2, h // 2), interpolation=cv2.INTER_AREA)
                     for d in stored])
    np.savez(folder / "depth.npz", depth=half.astype(np.float32), frame_indices=np.arange(n))
    out = run_depth_benchmark(load_protocol("bonn_depth"), root, tmp_path / "r", sequences=["balloon"],
                              pred_dir=tmp_path / "pred")
    row = _rows(out / "per_sequence.csv")[0]
    assert float(row["abs_rel"]) < 0.005 and float(row["delta1"]) == 1.0
    stretched = np.stack([cv2.resize(d, size[::-1], interpolation=cv2.INTER_LINEAR) for d in half])
    assert depth_metrics(stretched, stored).abs_rel > 5 * float(row["abs_rel"])
