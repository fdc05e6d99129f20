"""FileDepthPrior checks at construction: every selected frame's file is validated up front,
no / partial matches, the TUM depth/ subfolder's scale, user-facing errors, describe()."""

import logging

import cv2
import numpy as np
import pytest
import torch

from wildpose.errors import InputError
from wildpose.io import Calibration, FileDepthPrior, Preprocessor, open_source
from wildpose.synth import SceneConfig, generate, write_tum

H, W = 48, 64
LOGGER = "wildpose.io.depth_prior"


@pytest.fixture
def pre():
    return Preprocessor(Calibration([50.0, 50.0, 31.5, 23.5]), (H, W), target_area=H * W)


def _images(folder, n=6):
    folder.mkdir(parents=True)
    stems = [f"{k:05d}" for k in range(n)]
    for s in stems:
        cv2.imwrite(str(folder / f"{s}.png"), np.zeros((H, W, 3), np.uint8))
    return stems


def _depths(folder, names, value=2.0):
    folder.mkdir(parents=True, exist_ok=True)
    for name in names:
        np.save(folder / f"{name}.npy", np.full((H, W), value, np.float32))


def test_bad_file_of_a_non_keyframe_fails_at_construction(tmp_path, pre):
    stems = _images(tmp_path / "rgb")
    _depths(tmp_path / "depth", stems)
    bad = np.full((H, W), 2.0, np.float32)
    bad[3, 4] = np.nan
    np.save(tmp_path / "depth" / "00004.npy", bad)
    source = open_source(tmp_path / "rgb")
    with pytest.raises(InputError, match=r"00004\.npy holds 1 NaN/inf"):
        FileDepthPrior(tmp_path / "depth", pre, source=source)
    # Two bad files: the first is named, with the count.
    np.save(tmp_path / "depth" / "00001.npy", -np.ones((H, W), np.float32))
    with pytest.raises(InputError, match=r"00001\.npy holds negative.*2 of the 6 depth files"):
        FileDepthPrior(tmp_path / "depth", pre, source=source)
    np.save(tmp_path / "depth" / "00001.npy", np.ones((10, 10), np.float32))
    with pytest.raises(InputError, match=r"00001\.npy is 10x10 .* input frames are 48x64"):
        FileDepthPrior(tmp_path / "depth", pre, source=source)
    (tmp_path / "depth" / "00002.npy").write_bytes(b"garbage")
    with pytest.raises(InputError, match=r"00001\.npy .*3 of the 6"):
        FileDepthPrior(tmp_path / "depth", pre, source=source)
    # Bad files of frames outside the selection (1, 2, 4; stride 3 selects 0 and 3) are not
    # read, and only the selected frames are kept.
    prior = FileDepthPrior(tmp_path / "depth", pre, source=open_source(tmp_path / "rgb", stride=3))
    assert sorted(prior.files) == [0, 3]
    assert prior.depth(3, torch.zeros(3, H, W)).unique().tolist() == [2.0]
    # Explicit frames (e.g. a pose folder's) instead of the source's selection.
    with pytest.raises(InputError, match=r"00004\.npy"):
        FileDepthPrior(tmp_path / "depth", pre, source=source, frames=[0, 4])


def test_folder_matching_no_selected_frame(tmp_path, pre):
    stems = _images(tmp_path / "rgb")
    _depths(tmp_path / "other", ["a", "b"])
    with pytest.raises(InputError, match=r"no depth file matched any of the 6 selected frame.*"
                       r"by the input images' file stems or by frame index.*000000\.npy"):
        FileDepthPrior(tmp_path / "other", pre, source=open_source(tmp_path / "rgb"))
    # Frame-index names, none in the selection.
    _depths(tmp_path / "late", ["100", "101"])
    with pytest.raises(InputError, match=r"no depth file matched any of the 6 selected frame"):
        FileDepthPrior(tmp_path / "late", pre, source=open_source(tmp_path / "rgb"))
    # Image-stem names, but only for frames before the selection.
    _depths(tmp_path / "early", stems[:2])
    with pytest.raises(InputError, match=r"matched by the input images' file stems; e\.g\. "
                       r"00003\.npy is expected"):
        FileDepthPrior(tmp_path / "early", pre, source=open_source(tmp_path / "rgb", start=3))


def test_partial_match_warns(tmp_path, pre, caplog):
    stems = _images(tmp_path / "rgb")
    _depths(tmp_path / "depth", stems[1:4])
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        prior = FileDepthPrior(tmp_path / "depth", pre, source=open_source(tmp_path / "rgb"))
    assert "depth prior: 3 of 6 frames have a depth file" in caplog.text
    assert prior.describe() == {"kind": "files", "path": str((tmp_path / "depth").resolve()),
                                "scale": 1.0, "frames_with_depth": 3, "frames": 6}
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        prior = FileDepthPrior(tmp_path / "depth", pre, scale=2.0,
                               source=open_source(tmp_path / "rgb", start=1, max_frames=3))
    assert "depth prior" not in caplog.text
    assert prior.describe()["frames_with_depth"] == 3 and prior.describe()["frames"] == 3
    assert prior.describe()["scale"] == 2.0


def _tum(tmp_path, video=False):
    seq = generate(SceneConfig(height=H, width=W, frames=4, seed=1, motion="lateral"))
    return seq, write_tum(seq, tmp_path / "tum", video=video)


def test_tum_depth_subfolder_reads_at_5000(tmp_path):
    seq, root = _tum(tmp_path)
    pre = Preprocessor(Calibration(seq.intrinsics), (H, W), target_area=H * W)
    for inp in (root, root / "rgb"):
        source = open_source(inp)
        for folder in (root, root / "depth"):
            prior = FileDepthPrior(folder, pre, source=source)
            d = prior.describe()
            assert (d["kind"], d["scale"], d["frames_with_depth"], d["frames"]) == ("tum", 5000.0,
                                                                                   4, 4)
            gt = seq.depth[2].astype(np.float32)
            out = prior.depth(2, torch.zeros(3, H, W)).numpy()
            ok = (gt > 0) & (gt < 13)
            np.testing.assert_allclose(out[ok], pre.depth(gt)[ok], atol=2e-4)
    # An explicit scale still wins.
    prior = FileDepthPrior(root / "depth", pre, source=open_source(root), scale=1000.0)
    assert prior.describe()["scale"] == 1000.0
    # A copy of the depth files elsewhere is a plain folder (default 1000 for PNG).
    (tmp_path / "copy").mkdir()
    for f in (root / "depth").iterdir():
        (tmp_path / "copy" / f.name).write_bytes(f.read_bytes())
    prior = FileDepthPrior(tmp_path / "copy", pre, source=open_source(root / "rgb"))
    assert prior.describe()["kind"] == "files" and prior.describe()["scale"] == 1000.0


def test_tum_prior_with_a_video_input(tmp_path):
    seq, root = _tum(tmp_path, video=True)
    pre = Preprocessor(Calibration(seq.intrinsics), (H, W), target_area=H * W)
    video = open_source(root / "rgb.mp4")
    for folder in (root, root / "depth"):
        with pytest.raises(InputError, match=r"matched to the frames by timestamps, which a "
                           r"video does not have; give the TUM folder \(or its rgb/ folder\)"):
            FileDepthPrior(folder, pre, source=video)
    # Frame-index files work with a video; only the selected frames are checked and counted.
    _depths(tmp_path / "byindex", ["0", "1", "2"])
    np.save(tmp_path / "byindex" / "3.npy", np.full((H, W), np.inf, np.float32))
    prior = FileDepthPrior(tmp_path / "byindex", pre, source=open_source(root / "rgb.mp4",
                                                                          max_frames=3))
    assert prior.describe()["frames_with_depth"] == 3 and prior.describe()["frames"] == 3
    with pytest.raises(InputError, match=r"3\.npy holds .* NaN/inf"):
        FileDepthPrior(tmp_path / "byindex", pre, source=video)
    # Files beyond the video's frames match nothing.
    _depths(tmp_path / "late", ["100", "101"])
    with pytest.raises(InputError, match=r"no depth file matched any of the 4 selected frame.*"
                       r"by frame index; e\.g\. 000000\.npy"):
        FileDepthPrior(tmp_path / "late", pre, source=video)


def test_tum_no_timestamp_match(tmp_path, pre):
    seq, root = _tum(tmp_path)
    pre = Preprocessor(Calibration(seq.intrinsics), (H, W), target_area=H * W)
    listing = root / "depth.txt"
    lines = [ln.split() for ln in listing.read_text().splitlines() if not ln.startswith("#")]
    listing.write_text("".join(f"{float(t) + 100:.6f} {p}\n" for t, p in lines))
    with pytest.raises(InputError, match=r"no depth file matched any of the 4 selected frame.*"
                       r"timestamps of .*depth\.txt.*would match frame 0"):
        FileDepthPrior(root / "depth", pre, source=open_source(root))
