"""Preprocessor: working size, intrinsics through resize + crop, undistortion, depth, and the
way back to the input resolution."""

import cv2
import numpy as np
import pytest

from wildpose.errors import InputError
from wildpose.io import Calibration, Preprocessor

TARGET = 384 * 512


def _calib(h, w, dist=None):
    return Calibration([0.9 * w, 0.9 * w + 3, w / 2 - 2.3, h / 2 + 1.7], dist)


@pytest.mark.parametrize("size", [(360, 540), (370, 1226), (1080, 1920), (480, 640),
                                  (100, 130), (384, 512)])
@pytest.mark.parametrize("multiple", [8, 16])
def test_working_size(size, multiple):
    pre = Preprocessor(_calib(*size), size, multiple=multiple)
    h, w = pre.working_size
    hr, wr = pre.resized_size
    assert h % multiple == 0 and w % multiple == 0
    assert abs(hr * wr / TARGET - 1) < 0.01  # area before the crop
    assert 0 <= hr - h < multiple and 0 <= wr - w < multiple
    assert abs((wr / hr) / (size[1] / size[0]) - 1) < 0.01  # aspect ratio kept
    assert pre(np.zeros((*size, 3), np.uint8)).shape == (h, w, 3)
    if size == (384, 512):
        assert pre.scale == (1.0, 1.0) and pre.crop == (0, 0)


def test_projection_through_resize_and_crop_matches_working_intrinsics():
    size = (370, 1226)
    pre = Preprocessor(_calib(*size), size)
    rng = np.random.default_rng(0)
    pts = rng.uniform([-3, -1, 2], [3, 1, 20], (200, 3))

    def project(intr):
        fx, fy, cx, cy = intr
        return np.stack([fx * pts[:, 0] / pts[:, 2] + cx, fy * pts[:, 1] / pts[:, 2] + cy], 1)

    uv_in = project(pre.intrinsics_input)
    sy, sx = pre.scale
    top, left = pre.crop
    uv_mapped = np.stack([(uv_in[:, 0] + 0.5) * sx - 0.5 - left,
                          (uv_in[:, 1] + 0.5) * sy - 0.5 - top], 1)
    np.testing.assert_allclose(uv_mapped, project(pre.intrinsics), atol=1e-6)


def _blobs(size, centres, sigma):
    """[H, W] float image of Gaussian blobs, each drawn in its own window (they never touch)."""
    img = np.zeros(size)
    r = int(4 * sigma) + 1
    off = np.arange(-r, r + 1)
    for u, v in centres:
        rows, cols = int(round(v)) + off, int(round(u)) + off
        rows, cols = rows[(rows >= 0) & (rows < size[0])], cols[(cols >= 0) & (cols < size[1])]
        g = np.exp(-((cols[None] - u) ** 2 + (rows[:, None] - v) ** 2) / (2 * sigma ** 2))
        img[np.ix_(rows, cols)] = np.maximum(img[np.ix_(rows, cols)], g)
    return img


def _centroids(image, threshold=0.2):
    """Intensity-weighted centroids (u, v) of the connected blobs of a float image."""
    n, labels = cv2.connectedComponents((image > threshold).astype(np.uint8))
    v, u = np.mgrid[0:image.shape[0], 0:image.shape[1]]
    w = np.where(labels > 0, image, 0).ravel()
    lab = labels.ravel()
    mass = np.bincount(lab, w, n)[1:]
    return np.stack([np.bincount(lab, w * u.ravel(), n)[1:] / mass,
                     np.bincount(lab, w * v.ravel(), n)[1:] / mass], 1)


def _match(found, expected):
    d = np.linalg.norm(found[:, None] - expected[None], axis=-1)
    return d.min(1)


def test_resized_image_content_lands_at_working_projection():
    """A sub-pixel blob drawn at the input projection of a 3-D point is found, in the
    working image, where the working intrinsics project the point."""
    size = (370, 1226)
    pre = Preprocessor(_calib(*size), size)
    rng = np.random.default_rng(1)
    gu, gv = np.meshgrid(np.linspace(60, size[1] - 60, 6), np.linspace(60, size[0] - 60, 2))
    uv_in = np.stack([gu.ravel(), gv.ravel()], 1) + rng.uniform(-20, 20, (12, 2))
    img = (255 * _blobs(size, uv_in, 5.0)).round().astype(np.uint8)
    out = pre(np.repeat(img[..., None], 3, axis=2))[..., 0].astype(np.float64) / 255
    fx, fy, cx, cy = pre.intrinsics_input
    rays = np.stack([(uv_in[:, 0] - cx) / fx, (uv_in[:, 1] - cy) / fy], 1)
    fxw, fyw, cxw, cyw = pre.intrinsics
    expected = np.stack([fxw * rays[:, 0] + cxw, fyw * rays[:, 1] + cyw], 1)
    err = _match(_centroids(out, threshold=0.03), expected)
    # Ignoring the half-pixel terms of the convention would be off by 0.5 (1 - s) = 0.17 px.
    assert len(err) == 12 and err.max() < 0.05


def test_undistortion_straightens_the_pattern():
    size = (480, 640)
    K = np.array([[420.0, 0, 322.0], [0, 418.0, 236.0], [0, 0, 1]])
    dist = np.array([-0.32, 0.12, 0.0008, -0.0006, -0.02])
    pre = Preprocessor(Calibration([420.0, 418.0, 322.0, 236.0], dist), size)
    # A 9 x 7 grid of dots on a fronto-parallel plane, seen by a slightly rotated camera.
    gx, gy = np.meshgrid(np.linspace(-1.0, 1.0, 9), np.linspace(-0.7, 0.7, 7))
    obj = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, 1.6)], 1)
    rvec, tvec = np.array([0.03, -0.05, 0.02]), np.zeros(3)
    distorted, _ = cv2.projectPoints(obj, rvec, tvec, K, dist)
    ideal, _ = cv2.projectPoints(obj, rvec, tvec, K, None)
    distorted, ideal = distorted.reshape(-1, 2), ideal.reshape(-1, 2)
    assert np.abs(distorted - ideal).max() > 20  # the distortion is strong
    img = (255 * _blobs(size, distorted, 3.0)).round().astype(np.uint8)
    out = pre(np.repeat(img[..., None], 3, axis=2))[..., 0].astype(np.float64) / 255
    sy, sx = pre.scale
    top, left = pre.crop
    expected = np.stack([(ideal[:, 0] + 0.5) * sx - 0.5 - left,
                         (ideal[:, 1] + 0.5) * sy - 0.5 - top], 1)
    found = _centroids(out)
    assert len(found) == len(obj)
    assert _match(found, expected).max() < 0.5
    # Straight lines: each grid row, fitted by a line, has small residuals.
    rows = expected[:, 1].reshape(7, 9).mean(1)
    for r in rows:
        pts = found[np.abs(found[:, 1] - r) < 15]
        assert len(pts) == 9
        coef = np.polyfit(pts[:, 0], pts[:, 1], 1)
        assert np.abs(np.polyval(coef, pts[:, 0]) - pts[:, 1]).max() < 0.5


def _ramp(u, v):
    return 0.37 * u - 0.21 * v + 5.0


@pytest.mark.parametrize("dist", [None, [-0.25, 0.07, 0.001, 0.0005, 0.0]])
@pytest.mark.parametrize("factor", [1, 8, 2.7])
def test_to_input_resolution_is_aligned(dist, factor):
    """A linear field sampled at the pixel centres of a map covering the working image (at
    1, 1/8, or a non-integer 1/2.7 of its resolution, as the depth stage's maps can be) comes
    back, at the input pixels, as the same field (bilinear interpolation is exact for linear
    fields)."""
    size = (360, 540)
    calib = _calib(*size, dist)
    pre = Preprocessor(calib, size)
    h, w = round(pre.working_size[0] / factor), round(pre.working_size[1] / factor)
    fy, fx = pre.working_size[0] / h, pre.working_size[1] / w
    sy, sx = pre.scale
    top, left = pre.crop
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    u_w, v_w = (u + 0.5) * fx - 0.5, (v + 0.5) * fy - 0.5
    # Working pixel -> undistorted input pixel.
    u_in, v_in = (u_w + left + 0.5) / sx - 0.5, (v_w + top + 0.5) / sy - 0.5
    back = pre.to_input_resolution(_ramp(u_in, v_in).astype(np.float32))
    assert back.shape == size and back.dtype == np.float32
    V, U = np.mgrid[0:size[0], 0:size[1]].astype(np.float64)
    if dist is not None:
        und = cv2.undistortPoints(np.stack([U, V], -1).reshape(-1, 1, 2), calib.K,
                                  np.array(dist), P=calib.K).reshape(*size, 2)
        U, V = und[..., 0], und[..., 1]
    expected = _ramp(U, V)
    # Inside the part of the input that the map covers (away from the crop border).
    inside = ((U > (left + fx) / sx) & (U < (left + w * fx - fx) / sx)
              & (V > (top + fy) / sy) & (V < (top + h * fy - fy) / sy))
    assert inside.mean() > (0.85 if dist is None else 0.6)
    np.testing.assert_allclose(back[inside], expected[inside], atol=2e-3)


def test_to_input_resolution_dtypes_and_errors():
    size = (360, 540)
    pre = Preprocessor(_calib(*size), size)
    h, w = pre.working_size
    mask = np.zeros((h // 8, w // 8), bool)
    mask[10:20, 30:40] = True
    back = pre.to_input_resolution(mask)
    assert back.dtype == bool and back.shape == size
    # The block's input footprint: 1/8 cells 10..19 -> working rows 80..159 -> input rows.
    rows = np.flatnonzero(back.any(1))
    assert abs(rows[0] - (80 + pre.crop.top) / pre.scale.y) <= 1
    assert abs(rows[-1] + 1 - (160 + pre.crop.top) / pre.scale.y) <= 1
    labels = np.arange(h // 8 * (w // 8), dtype=np.int64).reshape(h // 8, w // 8)
    out = pre.to_input_resolution(labels)
    assert out.dtype == np.int64 and set(np.unique(out)) <= set(labels.ravel())
    with pytest.raises(InputError, match="2-D map"):
        pre.to_input_resolution(np.zeros((2, h // 8, w // 8)))
    with pytest.raises(InputError, match="input image"):
        pre(np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(InputError, match="principal point"):
        Preprocessor(Calibration([500, 500, 900, 100]), size)


def test_depth_shrinks_without_blending_missing_values():
    size = (720, 960)
    pre = Preprocessor(_calib(*size), size)
    rng = np.random.default_rng(2)
    depth = np.full(size, 2.0, np.float32)
    depth[:, size[1] // 2:] = 5.0
    depth[rng.random(size) < 0.3] = 0.0
    depth[:100] = 0.0  # a band with nothing
    out = pre.depth(depth)
    assert out.shape == pre.working_size and out.dtype == np.float32
    valid = out > 0
    # Valid outputs are averages of valid inputs: 2, 5, or a mix only at the seam.
    seam = np.abs(np.arange(out.shape[1]) - (size[1] / 2 * pre.scale.x - pre.crop.left)) < 1.5
    vals = out[valid & ~seam[None]]
    assert np.all(np.isclose(vals, 2.0) | np.isclose(vals, 5.0))
    band = int((100 * pre.scale.y) - pre.crop.top)
    assert not valid[:band - 1].any()
    assert valid[band + 1:].mean() > 0.97  # each footprint holds ~3.5 inputs, 30% missing
    up = Preprocessor(_calib(60, 80), (60, 80)).depth(np.where(rng.random((60, 80)) < 0.5, 0, 3.0))
    assert set(np.unique(up)) == {0.0, 3.0}  # enlarging: nearest values only
