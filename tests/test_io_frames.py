"""Frame sources: videos, image folders, TUM folders, arrays; selection; errors; real data."""

import cv2
import numpy as np
import pytest

from wildpose.errors import InputError, MissingInputError
from wildpose.io import frames_from_arrays, open_source


def _pattern(i: int, h: int = 48, w: int = 64) -> np.ndarray:
    """A distinct RGB frame per index: a colour ramp plus a bright square that moves."""
    rgb = np.zeros((h, w, 3), np.uint8)
    rgb[..., 0] = np.linspace(0, 200, w, dtype=np.uint8)[None]
    rgb[..., 2] = 40 + 10 * i
    x = 4 + 4 * i
    rgb[8:24, x:x + 16, 1] = 255
    return rgb


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    path = tmp_path_factory.mktemp("video") / "clip.mp4"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 10.0, (64, 48))
    assert writer.isOpened()
    frames = [_pattern(i) for i in range(12)]
    for f in frames:
        writer.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    writer.release()
    return path, frames


def _closest(rgb, originals):
    return int(np.argmin([np.abs(rgb.astype(float) - o).mean() for o in originals]))


def test_video_reads_count_size_content_and_time(video):
    path, originals = video
    src = open_source(path)
    assert src.kind == "video" and src.input_size == (48, 64) and len(src) == 12
    frames = list(src)
    assert [f.index for f in frames] == list(range(12))
    np.testing.assert_allclose([f.timestamp for f in frames], np.arange(12) / 10.0, atol=1e-6)
    for f in frames:
        assert f.rgb.dtype == np.uint8 and f.rgb.shape == (48, 64, 3)
        # Lossy codec: close to its own original (RGB order) and nearer to it than to others.
        assert np.abs(f.rgb.astype(float) - originals[f.index]).mean() < 6
        assert _closest(f.rgb, originals) == f.index
    # Re-iterable.
    assert [f.index for f in src] == list(range(12))


def test_video_selection(video):
    path, originals = video
    src = open_source(path, stride=3, start=1, end=11, max_frames=3)
    frames = list(src)
    assert len(src) == 3 and [f.index for f in frames] == [1, 4, 7]
    assert [_closest(f.rgb, originals) for f in frames] == [1, 4, 7]
    np.testing.assert_allclose([f.timestamp for f in frames], [0.1, 0.4, 0.7], atol=1e-6)
    assert src.describe()["selection"] == {"stride": 3, "start": 1, "end": 11, "max_frames": 3}


def test_video_errors(tmp_path, video):
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(b"not a video" * 100)
    with pytest.raises(InputError, match="bad.mp4"):
        open_source(bad)
    with pytest.raises(MissingInputError, match="nothere.mp4"):
        open_source(tmp_path / "nothere.mp4")
    with pytest.raises(InputError, match="yields 1 frame"):
        open_source(video[0], start=11)
    with pytest.raises(InputError, match="unsupported input"):
        (tmp_path / "notes.txt").write_text("x")
        open_source(tmp_path / "notes.txt")


def _write_images(folder, names, size=(30, 40)):
    folder.mkdir(parents=True, exist_ok=True)
    out = {}
    for k, name in enumerate(names):
        rgb = np.full((*size, 3), 0, np.uint8)
        rgb[..., 0], rgb[..., 1], rgb[..., 2] = 10 * k, 255 - 10 * k, 7
        (folder / name).parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(folder / name), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        out[name] = rgb
    return out


def test_a_truncated_video_is_read_to_its_end_with_one_warning(tmp_path, caplog):
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (320, 240))
    noise = np.random.default_rng(0).integers(0, 255, (240, 320, 3), dtype=np.uint8)
    for i in range(30):  # noisy frames: JPEGs much larger than the header
        writer.write(np.roll(noise, 4 * i, axis=1))
    writer.release()
    data = path.read_bytes()
    path.write_bytes(data[:len(data) // 2])  # the header says 30 frames, half are there
    src = open_source(path)
    with caplog.at_level("WARNING"):
        n = [sum(1 for _ in src) for _ in range(2)]
    assert 5 <= n[0] < 30 and n[0] == n[1]
    warnings = [r.getMessage() for r in caplog.records if "decoding stopped" in r.getMessage()]
    assert len(warnings) == 1 and f"frame {n[0]} of the 30" in warnings[0]


def test_image_folder_natural_order_and_selection(tmp_path):
    names = [f"frame{i}.png" for i in (10, 2, 1, 33, 3, 21, 4)]
    images = _write_images(tmp_path / "imgs", names)
    (tmp_path / "imgs" / "notes.txt").write_text("ignored")
    src = open_source(tmp_path / "imgs")
    order = ["frame1.png", "frame2.png", "frame3.png", "frame4.png", "frame10.png",
             "frame21.png", "frame33.png"]
    frames = list(src)
    assert src.kind == "images" and len(src) == 7 and src.input_size == (30, 40)
    assert src.input_names == [n[:-4] for n in order]
    for k, f in enumerate(frames):
        assert f.index == k and f.timestamp == k
        np.testing.assert_array_equal(f.rgb, images[order[k]])  # png: lossless, RGB order
    sel = open_source(tmp_path / "imgs", stride=2, start=1, end=6, max_frames=2)
    assert len(sel) == 2 and [f.index for f in sel] == [1, 3]
    np.testing.assert_array_equal(list(sel)[1].rgb, images["frame4.png"])


def test_image_folder_numeric_stems_are_timestamps(tmp_path):
    _write_images(tmp_path, ["10.png", "0.5.jpg", "1.25.jpeg", "2.png"])
    src = open_source(tmp_path)
    assert [f.timestamp for f in src] == [0.5, 1.25, 2.0, 10.0]
    np.testing.assert_array_equal(src.input_timestamps, [0.5, 1.25, 2.0, 10.0])


def test_image_folder_frame_rate_sets_the_timestamps(tmp_path, video):
    _write_images(tmp_path, ["00003.png", "00004.png", "00005.png", "00006.png"])
    src = open_source(tmp_path, fps=10.0, start=1)
    assert [f.timestamp for f in src] == pytest.approx([0.1, 0.2, 0.3])
    with pytest.raises(InputError, match="own timestamps"):
        open_source(video[0], fps=10.0)
    with pytest.raises(InputError, match="positive"):
        open_source(tmp_path, fps=0.0)


def test_image_folder_reads_lazily(tmp_path):
    _write_images(tmp_path, ["a.png", "b.png", "c.png"])
    src = open_source(tmp_path)
    changed = np.full((30, 40, 3), 99, np.uint8)
    cv2.imwrite(str(tmp_path / "c.png"), changed)  # after opening, before iterating
    np.testing.assert_array_equal(list(src)[2].rgb, changed)


def test_image_folder_errors(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no images.*empty"):
        open_source(tmp_path / "empty")
    _write_images(tmp_path / "one", ["a.png"])
    with pytest.raises(InputError, match="yields 1 frame"):
        open_source(tmp_path / "one")
    assert len(open_source(tmp_path / "one", min_frames=1)) == 1
    _write_images(tmp_path / "broken", ["a.png", "b.png", "c.png"])
    (tmp_path / "broken" / "b.png").write_bytes(b"garbage")
    src = open_source(tmp_path / "broken")
    with pytest.raises(InputError, match="b.png"):
        list(src)
    _write_images(tmp_path / "sizes", ["a.png", "b.png"])
    _write_images(tmp_path / "sizes", ["c.png"], size=(31, 40))
    with pytest.raises(InputError, match="c.png is 31x40"):
        list(open_source(tmp_path / "sizes"))
    with pytest.raises(InputError, match="stride"):
        open_source(tmp_path / "sizes", stride=0)
    with pytest.raises(InputError, match="end"):
        open_source(tmp_path / "sizes", start=2, end=2)


def test_tum_folder(tmp_path):
    names = [f"rgb/{1305031102.175 + 0.033 * k:.6f}.png" for k in range(6)]
    images = _write_images(tmp_path, names)
    lines = ["# color images", "# timestamp filename"]
    lines += [f"{1305031102.175 + 0.033 * k:.6f} {n}" for k, n in enumerate(names)]
    (tmp_path / "rgb.txt").write_text("\n".join(lines) + "\n")
    src = open_source(tmp_path, stride=2, start=1)
    frames = list(src)
    assert src.kind == "tum" and len(src) == 3 and [f.index for f in frames] == [1, 3, 5]
    np.testing.assert_allclose([f.timestamp for f in frames],
                               [1305031102.175 + 0.033 * k for k in (1, 3, 5)], atol=1e-6)
    np.testing.assert_array_equal(frames[2].rgb, images[names[5]])
    (tmp_path / "rgb.txt").write_text(f"1.0 {names[0]}\n2.0 rgb/missing.png\n")
    with pytest.raises(MissingInputError, match="missing.png"):
        open_source(tmp_path)
    (tmp_path / "rgb.txt").write_text(f"1.0 {names[0]} extra\n")
    with pytest.raises(InputError, match="line 1"):
        open_source(tmp_path)


def test_frames_from_arrays():
    imgs = [_pattern(i) for i in range(5)]
    src = frames_from_arrays(imgs, timestamps=[0.0, 0.5, 1.0, 1.5, 2.0], stride=2)
    frames = list(src)
    assert src.kind == "arrays" and len(src) == 3 and src.input_size == (48, 64)
    assert [f.index for f in frames] == [0, 2, 4] and [f.timestamp for f in frames] == [0, 1, 2]
    assert frames[1].rgb is imgs[2]
    src.check_min_frames(3)
    with pytest.raises(InputError, match="at least 4"):
        src.check_min_frames(4)
    with pytest.raises(InputError, match="image 0.*uint8"):
        frames_from_arrays([np.zeros((4, 4, 3), np.float32)])
    with pytest.raises(InputError, match="3 timestamps for 5"):
        frames_from_arrays(imgs, timestamps=[0, 1, 2])
    stacked = frames_from_arrays(np.stack(imgs))
    np.testing.assert_array_equal(list(stacked)[3].rgb, imgs[3])


def test_real_hololens_folder(shared_data):
    folder = shared_data / "hololens-000" / "rgb"
    if not folder.is_dir():
        pytest.skip("hololens-000 not present")
    src = open_source(folder)
    assert len(src) == 373 and src.input_size == (360, 540)
    assert src.input_names[0] == "00003" and src.input_names[-1] == "00378"
    first = next(iter(src))
    expected = cv2.cvtColor(cv2.imread(str(folder / "00003.jpg")), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(first.rgb, expected)
    assert first.timestamp == 3.0  # numeric stems are the timestamps
    sel = open_source(folder, stride=10, max_frames=5)
    assert [f.index for f in sel] == [0, 10, 20, 30, 40]


def test_real_kitti_grayscale(shared_data):
    folder = shared_data / "kitti-06-first51" / "image_l"
    if not folder.is_dir():
        pytest.skip("kitti-06-first51 not present")
    src = open_source(folder, start=40)
    assert len(src) == 11 and src.input_size == (370, 1226)
    frame = list(src)[0]
    gray = cv2.imread(str(folder / "000040.png"), cv2.IMREAD_UNCHANGED)
    assert frame.index == 40 and frame.rgb.shape == (370, 1226, 3) and gray.ndim == 2
    for c in range(3):
        np.testing.assert_array_equal(frame.rgb[..., c], gray)
