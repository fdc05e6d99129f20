"""Depth priors from files: formats, scales, matching to frames, errors, real sensor depth."""

import cv2
import numpy as np
import pytest
import torch

from wildpose.contracts import DepthPrior
from wildpose.errors import InputError, MissingInputError
from wildpose.io import Calibration, FileDepthPrior, NoDepthPrior, Preprocessor, open_source, read_depth_file

SIZE = (60, 80)


@pytest.fixture
def pre():
    # A small working image: 48 x 64 from 60 x 80 (a pure shrink, no crop).
    return Preprocessor(Calibration([70.0, 70.0, 39.5, 29.5]), SIZE, target_area=48 * 64)


def _depth(seed, missing=0.2):
    rng = np.random.default_rng(seed)
    d = rng.uniform(0.5, 6.0, SIZE).astype(np.float32)
    d[rng.random(SIZE) < missing] = 0
    return d


def _image():
    return torch.zeros(3, 48, 64)


def test_formats_and_scales(tmp_path, pre):
    d0, d1, d2, d3 = (_depth(k) for k in range(4))
    np.save(tmp_path / "000000.npy", d0)
    np.savez(tmp_path / "000001.npz", other=np.ones(3), depth=d1)
    np.savez(tmp_path / "2.npz", d2)
    mm = np.round(d3 * 1000).astype(np.uint16)
    cv2.imwrite(str(tmp_path / "000003.png"), mm)
    prior = FileDepthPrior(tmp_path, pre)
    assert isinstance(prior, DepthPrior) and len(prior) == 4
    for k, d in enumerate((d0, d1, d2, mm.astype(np.float32) / 1000)):
        out = prior.depth(k, _image())
        assert out.dtype == torch.float32 and out.shape == (48, 64)
        np.testing.assert_allclose(out.numpy(), pre.depth(d), rtol=1e-6)
    assert prior.depth(4, _image()) is None
    np.testing.assert_allclose(read_depth_file(tmp_path / "000003.png"), mm / 1000, rtol=1e-6)
    np.testing.assert_allclose(read_depth_file(tmp_path / "000003.png", scale=5000), mm / 5000,
                               rtol=1e-6)
    np.testing.assert_allclose(FileDepthPrior(tmp_path, pre, scale=2.0).depth(0, _image()),
                               pre.depth(d0 / 2), rtol=1e-6)


def test_shrinking_keeps_values_and_holes(tmp_path, pre):
    # 2 m everywhere but a hole: the working map is 2 m where the input had data, 0 inside.
    d = np.full(SIZE, 2.0, np.float32)
    d[20:40, 30:50] = 0
    np.save(tmp_path / "0.npy", d)
    out = FileDepthPrior(tmp_path, pre).depth(0, _image()).numpy()
    assert np.all((out == 0) | np.isclose(out, 2.0))
    assert (out == 0).sum() == pytest.approx(20 * 20 * 0.64, rel=0.25)


def test_bad_files(tmp_path, pre):
    d = _depth(0)
    d[5, 5] = np.nan
    np.save(tmp_path / "0.npy", d)
    np.save(tmp_path / "1.npy", np.ones((30, 40), np.float32))
    cv2.imwrite(str(tmp_path / "2.png"), np.ones(SIZE, np.uint8))
    np.save(tmp_path / "3.npy", -np.ones(SIZE, np.float32))
    (tmp_path / "4.npz").write_bytes(b"garbage")
    prior = FileDepthPrior(tmp_path, pre)
    with pytest.raises(InputError, match=r"0\.npy holds 1 NaN/inf"):
        prior.depth(0, _image())
    with pytest.raises(InputError, match=r"1\.npy is 30x40 .* input frames are 60x80"):
        prior.depth(1, _image())
    with pytest.raises(InputError, match=r"2\.png.*16-bit"):
        prior.depth(2, _image())
    with pytest.raises(InputError, match=r"3\.npy holds negative"):
        prior.depth(3, _image())
    with pytest.raises(InputError, match=r"cannot read depth file .*4\.npz"):
        prior.depth(4, _image())
    with pytest.raises(MissingInputError, match="nothere"):
        FileDepthPrior(tmp_path / "nothere", pre)
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no depth files"):
        FileDepthPrior(tmp_path / "empty", pre)
    np.save(tmp_path / "2.npy", _depth(2))
    with pytest.raises(InputError, match="2.npy and 2.png"):
        FileDepthPrior(tmp_path, pre)


def _rgb_folder(folder, stems):
    folder.mkdir(parents=True)
    for s in stems:
        cv2.imwrite(str(folder / f"{s}.jpg"), np.zeros((*SIZE, 3), np.uint8))


def test_matching_by_image_stem(tmp_path, pre):
    # Stems 00003.. look like integers: they must match by name, not by frame index 3.
    stems = [f"{k:05d}" for k in range(3, 9)]
    _rgb_folder(tmp_path / "rgb", stems)
    (tmp_path / "depth").mkdir()
    depths = {s: _depth(k) for k, s in enumerate(stems)}
    for s, d in depths.items():
        np.save(tmp_path / "depth" / f"{s}.npy", d)
    source = open_source(tmp_path / "rgb")
    prior = FileDepthPrior(tmp_path / "depth", pre, source=source)
    assert prior.files[0].name == "00003.npy" and len(prior) == 6
    np.testing.assert_allclose(prior.depth(0, _image()), pre.depth(depths["00003"]))
    by_index = FileDepthPrior(tmp_path / "depth", pre)  # without a source: frame index naming
    assert by_index.files[3].name == "00003.npy" and 0 not in by_index.files


def test_tum_association(tmp_path, pre):
    rgb_t = 100.0 + 0.033 * np.arange(5)
    (tmp_path / "rgb").mkdir()
    (tmp_path / "depth").mkdir()
    lines = []
    for k, t in enumerate(rgb_t):
        cv2.imwrite(str(tmp_path / "rgb" / f"{t:.6f}.png"), np.zeros((*SIZE, 3), np.uint8))
        lines.append(f"{t:.6f} rgb/{t:.6f}.png")
    (tmp_path / "rgb.txt").write_text("# rgb\n" + "\n".join(lines) + "\n")
    # Depth 7 ms late, except for frame 3, whose nearest depth is 25 ms away (no match).
    depth_t = [t + 0.007 for k, t in enumerate(rgb_t) if k != 3] + [rgb_t[3] + 0.025]
    dl = []
    for k, t in enumerate(sorted(depth_t)):
        cv2.imwrite(str(tmp_path / "depth" / f"{t:.6f}.png"), np.full(SIZE, 5000 * (k + 1),
                                                                       np.uint16))
        dl.append(f"{t:.6f} depth/{t:.6f}.png")
    (tmp_path / "depth.txt").write_text("# depth\n" + "\n".join(dl[::-1]) + "\n")
    source = open_source(tmp_path)
    prior = FileDepthPrior(tmp_path, pre, source=source)
    assert sorted(prior.files) == [0, 1, 2, 4]
    # TUM's 5000 per metre by default: file k holds k + 1 metres.
    assert prior.depth(1, _image()).unique().tolist() == [2.0]
    assert prior.depth(4, _image()).unique().tolist() == [5.0]
    assert prior.depth(3, _image()) is None
    with pytest.raises(InputError, match="timestamps"):
        FileDepthPrior(tmp_path, pre)


def test_no_prior():
    assert NoDepthPrior().depth(0, _image()) is None


def test_real_hololens_sensor_depth(shared_data):
    root = shared_data / "hololens-000"
    if not (root / "depth").is_dir():
        pytest.skip("hololens-000 not present")
    source = open_source(root / "rgb")
    from wildpose.io import parse_intrinsics
    pre = Preprocessor(parse_intrinsics(file=root / "K.txt"), source.input_size)
    prior = FileDepthPrior(root / "depth", pre, source=source)
    assert len(prior) == 373
    raw = cv2.imread(str(root / "depth" / "00003.png"), cv2.IMREAD_UNCHANGED)
    out = prior.depth(0, torch.zeros(3, *pre.working_size)).numpy()
    assert out.shape == pre.working_size
    np.testing.assert_allclose(out, pre.depth(raw.astype(np.float32) / 1000), rtol=1e-6)
    valid = out > 0
    assert 0.6 < valid.mean() <= 1.0 and 0.2 < np.median(out[valid]) < 8.0
