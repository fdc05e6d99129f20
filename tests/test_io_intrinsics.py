"""Calibration parsing (values, txt, json, yaml, real files) and validation errors."""

import json

import numpy as np
import pytest
import yaml

from wildpose.errors import InputError, MissingInputError
from wildpose.io import Calibration, parse_intrinsics, validate
from wildpose.io.intrinsics import crop_intrinsics, resize_intrinsics

INTR = [500.0, 501.0, 320.0, 240.0]
DIST5 = [-0.2, 0.05, 0.001, -0.002, 0.01]


def test_values():
    c = parse_intrinsics(["500", "501", "320", "240"])
    np.testing.assert_array_equal(c.intrinsics, INTR)
    assert c.distortion is None and c.size is None
    np.testing.assert_array_equal(c.K, [[500, 0, 320], [0, 501, 240], [0, 0, 1]])
    c = parse_intrinsics(["500,501, 320,240"])
    np.testing.assert_array_equal(c.intrinsics, INTR)
    c = parse_intrinsics([str(v) for v in INTR + DIST5])
    np.testing.assert_array_equal(c.distortion, DIST5)
    c = parse_intrinsics([str(v) for v in INTR + [0, 0, 0, 0]])
    assert c.distortion is None  # all-zero distortion: no undistortion pass


@pytest.mark.parametrize("text,dist", [
    ("500 501 320 240\n", None),
    ("# fx fy cx cy k1 k2 p1 p2 k3\n500 501 320 240 " + " ".join(map(str, DIST5)), DIST5),
    ("500 0 320\n0 501 240\n0 0 1\n", None),
    ("5.000000e+02 0.0e+00 3.2e+02\n0.0 5.01e+02 2.4e+02\n0 0 1.0e+00\n", None),
    ("P0: 500 0 320 0 0 501 240 0 0 0 1 0\nP1: 500 0 320 -190 0 501 240 0 0 0 1 0\n", None),
    ("500 0 320 0 0 501 240 0 0 0 1 0\n500 0 320 -190 0 501 240 0 0 0 1 0", None),
])
def test_txt_files(tmp_path, text, dist):
    path = tmp_path / "K.txt"
    path.write_text(text)
    c = parse_intrinsics(file=path)
    np.testing.assert_allclose(c.intrinsics, INTR)
    if dist is None:
        assert c.distortion is None
    else:
        np.testing.assert_allclose(c.distortion, dist)


def test_txt_eight_distortion_coefficients(tmp_path):
    # 4 + 8 = 12 numbers on one line, not a projection matrix.
    dist8 = [-0.2, 0.05, 0.001, -0.002, 0.01, 0.002, 0.0, 0.001]
    (tmp_path / "k.txt").write_text(" ".join(map(str, INTR + dist8)))
    c = parse_intrinsics(file=tmp_path / "k.txt")
    np.testing.assert_allclose(c.intrinsics, INTR)
    np.testing.assert_allclose(c.distortion, dist8)


@pytest.mark.parametrize("suffix", [".json", ".yaml", ".yml"])
@pytest.mark.parametrize("key", ["distortion", "dist_coeffs"])
def test_mapping_files(tmp_path, suffix, key):
    data = dict(zip(("fx", "fy", "cx", "cy"), INTR), width=640, height=480, **{key: DIST5})
    path = tmp_path / f"calib{suffix}"
    path.write_text(json.dumps(data) if suffix == ".json" else yaml.safe_dump(data))
    c = parse_intrinsics(file=path)
    np.testing.assert_array_equal(c.intrinsics, INTR)
    np.testing.assert_array_equal(c.distortion, DIST5)
    assert c.size == (480, 640)


def test_real_calibration_files(shared_data):
    holo = shared_data / "hololens-000" / "K.txt"
    kitti = shared_data / "kitti-06-first51" / "calib.txt"
    if not (holo.is_file() and kitti.is_file()):
        pytest.skip("real calibration files not present")
    np.testing.assert_allclose(parse_intrinsics(file=holo).intrinsics,
                               [495.5677570093457689, 495.4819626168223863, 269.5028971962616424,
                                169.1941121495327138], rtol=1e-15)
    np.testing.assert_allclose(parse_intrinsics(file=kitti).intrinsics,
                               [707.0912, 707.0912, 601.8873, 183.1104])


@pytest.mark.parametrize("values,match", [
    (["500", "501", "320"], "got 3 numbers"),
    (["500", "501", "320", "240", "0.1", "0.2"], "got 6 numbers"),
    (["500", "501", "nan", "240"], "not finite"),
    (["500", "501", "x320", "240"], "not a number"),
])
def test_bad_values(values, match):
    with pytest.raises(InputError, match=match):
        parse_intrinsics(values)


def test_bad_files(tmp_path):
    with pytest.raises(InputError, match="exactly one"):
        parse_intrinsics()
    with pytest.raises(InputError, match="exactly one"):
        parse_intrinsics(["1", "1", "1", "1"], tmp_path / "k.txt")
    with pytest.raises(MissingInputError, match="nope.txt"):
        parse_intrinsics(file=tmp_path / "nope.txt")
    (tmp_path / "k.ini").write_text("500 501 320 240")
    with pytest.raises(InputError, match="k.ini.*extension"):
        parse_intrinsics(file=tmp_path / "k.ini")
    (tmp_path / "skew.txt").write_text("500 2 320\n0 501 240\n0 0 1")
    with pytest.raises(InputError, match="skew"):
        parse_intrinsics(file=tmp_path / "skew.txt")
    (tmp_path / "short.json").write_text(json.dumps({"fx": 500, "fy": 500, "cx": 320}))
    with pytest.raises(InputError, match="short.json.*missing key.*cy"):
        parse_intrinsics(file=tmp_path / "short.json")
    (tmp_path / "broken.json").write_text("{fx: ")
    with pytest.raises(InputError, match="broken.json.*cannot parse"):
        parse_intrinsics(file=tmp_path / "broken.json")
    (tmp_path / "d.yaml").write_text(yaml.safe_dump({"fx": 1, "fy": 1, "cx": 1, "cy": 1,
                                                     "distortion": [0.1, 0.2, 0.3]}))
    with pytest.raises(InputError, match="d.yaml.*got 3"):
        parse_intrinsics(file=tmp_path / "d.yaml")
    (tmp_path / "w.yaml").write_text(yaml.safe_dump({"fx": 1, "fy": 1, "cx": 1, "cy": 1,
                                                     "width": 640}))
    with pytest.raises(InputError, match="w.yaml.*width and height"):
        parse_intrinsics(file=tmp_path / "w.yaml")
    (tmp_path / "s.yaml").write_text("fx: 500\nfy: abc\ncx: 1\ncy: 1\n")
    with pytest.raises(InputError, match="s.yaml.*not a number"):
        parse_intrinsics(file=tmp_path / "s.yaml")


def test_validate():
    c = validate(Calibration(INTR), (480, 640))
    assert c.size == (480, 640)
    with pytest.raises(InputError, match="focal lengths must be positive.*fx=-500"):
        validate(Calibration([-500, 500, 320, 240]), (480, 640))
    with pytest.raises(InputError, match="fy=0"):
        validate(Calibration([500, 0, 320, 240]), (480, 640))
    with pytest.raises(InputError, match="principal point.*outside.*480x640"):
        validate(Calibration([500, 500, 240, 700]), (480, 640))
    with pytest.raises(InputError, match="for 720x1280.*input is 480x640"):
        validate(Calibration(INTR, size=(720, 1280)), (480, 640))
    with pytest.raises(InputError, match="4 values"):
        Calibration([500, 500, 320])


def test_resize_and_crop_follow_pixel_centre_convention():
    # Resizing 2x: input pixel centre 0 covers output pixels 0 and 1, centred at 0.5.
    np.testing.assert_allclose(resize_intrinsics([100, 100, 0, 0], 2.0), [200, 200, 0.5, 0.5])
    np.testing.assert_allclose(resize_intrinsics([[8, 8, 3.5, 7.5]], 0.125, 0.25),
                               [[1, 2, 0.0, 1.5]])
    np.testing.assert_allclose(crop_intrinsics(INTR, 10, 4), [500, 501, 316, 230])


ROS_CAMERA_INFO = """image_width: 540
image_height: 360
camera_name: narrow_stereo
camera_matrix:
  rows: 3
  cols: 3
  data: [495.57, 0.0, 269.5, 0.0, 495.48, 169.19, 0.0, 0.0, 1.0]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.1, 0.01, 0.0, 0.0, 0.0]
"""


@pytest.mark.parametrize("layout", ["ros", "opencv"])
def test_camera_matrix_files(tmp_path, layout):
    import cv2

    K = np.array([[495.57, 0, 269.5], [0, 495.48, 169.19], [0, 0, 1]])
    dist = np.array([-0.1, 0.01, 0.0, 0.0, 0.0])
    path = tmp_path / "calib.yaml"
    if layout == "ros":
        path.write_text(ROS_CAMERA_INFO)
    else:  # what cv2.FileStorage writes (%YAML, !!opencv-matrix)
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
        fs.write("image_width", 540)
        fs.write("image_height", 360)
        fs.write("camera_matrix", K)
        fs.write("distortion_coefficients", dist[None])
        fs.write("avg_reprojection_error", 0.3)
        fs.release()
    calib = parse_intrinsics(file=path)
    np.testing.assert_allclose(calib.intrinsics, [495.57, 495.48, 269.5, 169.19])
    np.testing.assert_allclose(calib.distortion, dist)
    assert calib.size == (360, 540)
    path.write_text(ROS_CAMERA_INFO.replace("0.0, 0.0, 1.0]", "0.0]"))
    with pytest.raises(InputError, match="7 values"):
        parse_intrinsics(file=path)
