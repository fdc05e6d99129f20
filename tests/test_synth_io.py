"""Synthetic generator on disk: TUM writer, wp-synth command, composite mode."""

import json

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from wildpose.cli.synth import main as wp_synth
from wildpose.errors import InputError, MissingInputError, OutputExistsError
from wildpose.synth import SceneConfig, composite, generate, load_posed_rgbd, write_tum


def _read_list(path):
    rows = [line.split() for line in path.read_text().splitlines() if not line.startswith("#")]
    return [r[0] for r in rows], [r[1:] for r in rows]


def test_write_tum_round_trip(tmp_path):
    seq = generate(SceneConfig(height=60, width=80, frames=6, dynamic=2, seed=3, motion="lateral"))
    out = write_tum(seq, tmp_path / "seq", config=SceneConfig())
    stamps, files = _read_list(out / "rgb.txt")
    assert np.allclose([float(s) for s in stamps], seq.timestamps, atol=1e-6)
    for k, (name,) in enumerate(files):
        rgb = cv2.imread(str(out / name), cv2.IMREAD_COLOR)[..., ::-1]
        assert np.array_equal(rgb, seq.rgb[k])
        mask = cv2.imread(str(out / name.replace("rgb/", "masks/")), cv2.IMREAD_UNCHANGED)
        assert np.array_equal(mask > 0, seq.dynamic_mask[k])
        ids = cv2.imread(str(out / name.replace("rgb/", "object_ids/")), cv2.IMREAD_UNCHANGED)
        assert np.array_equal(ids, seq.object_ids[k])
    _, dfiles = _read_list(out / "depth.txt")
    depth = cv2.imread(str(out / dfiles[2][0]), cv2.IMREAD_UNCHANGED)
    assert depth.dtype == np.uint16
    assert np.abs(depth / 5000.0 - seq.depth[2]).max() <= 0.5 / 5000 + 1e-6
    _, gt = _read_list(out / "groundtruth.txt")
    gt = np.array(gt, dtype=float)
    assert np.allclose(gt[:, :3], seq.c2w[:, :3, 3], atol=1e-8)
    assert np.allclose(Rotation.from_quat(gt[:, 3:]).as_matrix(), seq.c2w[:, :3, :3], atol=1e-8)
    intr = np.loadtxt(out / "intrinsics.txt")
    assert np.allclose(intr, seq.intrinsics, atol=1e-6)
    cap = cv2.VideoCapture(str(out / "rgb.mp4"))
    count = 0
    while cap.read()[0]:
        count += 1
    assert count == 6
    assert json.loads((out / "info.json").read_text())["config"]["motion"] == "handheld"
    with pytest.raises(OutputExistsError):
        write_tum(seq, out)
    write_tum(seq, out, overwrite=True, video=False)
    assert not (out / "rgb.mp4").exists()
    assert not list(tmp_path.glob(".seq.tmp-*"))


def test_wp_synth_command(tmp_path, capsys):
    out = tmp_path / "orbit"
    rc = wp_synth(["--motion", "orbital", "--dynamic", "3", "--frames", "8", "--seed", "7",
                   "--height", "48", "--width", "64", "--out", str(out), "--no-video"])
    assert rc == 0
    report = json.loads(capsys.readouterr().out)
    assert report["dynamic"] == 3 and report["frames"] == 8
    assert len(list((out / "rgb").glob("*.png"))) == 8
    # same seed, same output, through the command too
    again = generate(SceneConfig(height=48, width=64, frames=8, motion="orbital", dynamic=3, seed=7))
    first = cv2.imread(str(sorted((out / "rgb").glob("*.png"))[0]), cv2.IMREAD_COLOR)[..., ::-1]
    assert np.array_equal(first, again.rgb[0])
    assert wp_synth(["--motion", "orbital", "--frames", "2", "--out", str(out)]) == 2  # exists


def test_load_posed_rgbd_errors(tmp_path):
    with pytest.raises(MissingInputError, match="rgb"):
        load_posed_rgbd(tmp_path)


@pytest.fixture(scope="module")
def hololens(shared_data):
    return load_posed_rgbd(shared_data / "hololens-000", start=40, count=12)


def test_composite_keeps_background_and_poses(hololens):
    rgb, depth, c2w, intr = hololens
    assert rgb.shape == (12, 360, 540, 3) and np.allclose(intr[0], 495.57, atol=0.01)
    seq = composite(rgb, depth, c2w, intr, SceneConfig(dynamic=2, static_objects=0, seed=2,
                                                        coverage=0.15))
    bg = seq.object_ids == 0
    assert np.array_equal(seq.rgb[bg], rgb[bg])  # every background pixel is the source pixel
    assert np.array_equal(seq.depth[bg], depth[bg])
    assert np.array_equal(seq.c2w, c2w)
    assert 0.03 < (~bg).mean() < 0.4  # objects are there
    # an object pixel is drawn only where it is nearer than the real depth
    obj = ~bg & (depth > 0)
    assert (seq.depth[obj] <= depth[obj]).all()
    assert np.array_equal(seq.dynamic_mask, ~bg)  # all inserted objects move
    i = int(np.argmax((seq.object_ids > 0).sum((1, 2))))
    j = i + 2 if i + 2 < len(seq) else i - 2
    flow, occ, moved = seq.flow(i, j)
    assert np.array_equal(moved, seq.object_ids[i] > 0)
    # the inserted objects' flow is exact: warping them back reproduces them
    gy, gx = np.mgrid[0:360, 0:540].astype(np.float32)
    warped = cv2.remap(seq.rgb[j].astype(np.float32), gx + flow[..., 0], gy + flow[..., 1],
                       cv2.INTER_LINEAR)
    err = np.abs(warped - seq.rgb[i]).mean(-1)
    inner = cv2.erode((seq.object_ids[i] > 0).astype(np.uint8), np.ones((5, 5))) > 0
    keep = inner & ~occ
    assert keep.sum() > 500 and err[keep].mean() < 3.0


def test_composite_refuses_bad_input(hololens):
    rgb, depth, c2w, intr = hololens
    with pytest.raises(InputError, match="background_depth"):
        composite(rgb, depth[:3], c2w, intr)
    from wildpose.synth import PhotometricConfig
    with pytest.raises(InputError, match="noise"):
        composite(rgb, depth, c2w, intr, SceneConfig(photometric=PhotometricConfig(noise=2.0)))
