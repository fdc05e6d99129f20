"""wp-view in a real browser (headless Chromium), its data on wp-pose's output alone and with
a ground truth, and report.html."""

import base64
import re
import shutil
import subprocess
import sys
import time
from html.parser import HTMLParser
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from _example_run import example_run
from scipy.spatial import cKDTree

from videodepth.viewer.data import load_view, read_ply_points
from wildpose.errors import MissingPackageError

REPORT_SECTIONS = ["Run summary", "Camera path", "Motion blur", "Frames: keyframes and moving pixels", "Timings"]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """wp-depth's output on the example scene, and wp-pose's alone on the same scene."""
    from wildpose.cli.pose import main as wp_pose

    folder = tmp_path_factory.mktemp("example")
    seq, scene, out = example_run(folder, "--no-preview")
    pose_only = folder / "pose_only"
    assert wp_pose([str(scene), "--intrinsics", *map(str, seq.intrinsics), "--out", str(pose_only), "--quiet"]) == 0
    return seq, scene, out, pose_only


class _Tags(HTMLParser):
    """Collects the tags, checks that every opened element is closed, and keeps h2 texts."""

    VOID = {"img", "meta", "br", "hr", "link", "input", "line", "rect"}

    def __init__(self):
        super().__init__()
        self.stack, self.tags, self.h2, self.images, self._in_h2 = [], [], [], [], False

    def handle_starttag(self, tag, attrs):
        self.tags.append(tag)
        if tag == "img":
            self.images.append(dict(attrs)["src"])
        if tag not in self.VOID:
            self.stack.append(tag)
        self._in_h2 = tag == "h2"

    def handle_startendtag(self, tag, attrs):
        self.tags.append(tag)

    def handle_endtag(self, tag):
        if tag in self.VOID:
            return
        assert self.stack and self.stack[-1] == tag, f"</{tag}> closes <{self.stack[-1:]}>"
        self.stack.pop()
        self._in_h2 = False

    def handle_data(self, data):
        if self._in_h2:
            self.h2.append(data.strip())


def _parse_report(path):
    text = path.read_text()
    p = _Tags()
    p.feed(text)
    p.close()
    assert p.stack == []
    # Self-contained: no script, no stylesheet link, no external reference of any kind.
    assert "script" not in p.tags and "link" not in p.tags
    bare = re.sub(r"data:image/png;base64,[A-Za-z0-9+/=]+", "", text)
    assert not re.search(r"https?:|//|url\(|\bhref=|\bsrc=\"(?!\")", bare, re.I)
    for src in p.images:
        assert src.startswith("data:image/png;base64,")
        img = cv2.imdecode(np.frombuffer(base64.b64decode(src.split(",", 1)[1]), np.uint8), cv2.IMREAD_COLOR)
        assert img is not None and img.size > 0
    return text, p


def test_report_of_the_pose_stage_and_of_the_depth_stage(runs):
    seq, _, out, pose_only = runs
    text, p = _parse_report(pose_only / "report.html")
    assert p.h2 == REPORT_SECTIONS and len(p.images) == 1  # the camera path
    assert len(re.findall(r"<title>frame \d+: [\d.]+% moving</title>", text)) == len(seq.rgb)
    with np.load(pose_only / "poses.npz") as z:
        assert text.count('stroke="#e80"') == len(z["keyframe_indices"])  # one tick per keyframe
    text, p = _parse_report(out / "report.html")
    assert p.h2 == REPORT_SECTIONS[:4] + ["Depth"] + REPORT_SECTIONS[4:]
    assert len(p.images) >= 1 + min(8, len(seq.rgb)) + 1  # path, thumbnails, legend
    for part in ("fused points", "cvd", "fusion_export", "tracking speed"):
        assert part in text


def test_view_data_of_wp_pose_alone_and_the_aligned_ground_truth(runs):
    seq, scene, out, pose_only = runs
    data = load_view(pose_only, gt=scene / "groundtruth.txt")
    assert data.depth is None and "keyframes" in data.points_kind and len(data.points) > 1000
    assert data.frames is not None and data.frames.shape[0] == len(seq.rgb)  # read from the input
    est, gt = data.c2w[:, :3, 3], data.gt_c2w[:, :3, 3]
    path = np.linalg.norm(np.diff(est, axis=0), axis=1).sum()
    assert np.sqrt(np.mean(np.sum((est - gt) ** 2, 1))) < 0.2 * path  # the same path, in the run's frame
    full = load_view(out)
    assert full.depth is not None and "fused" in full.points_kind
    assert len(full.points) == len(read_ply_points(out / "points.ply")[0])


def test_help_is_light_and_a_missing_viser_names_the_extra(monkeypatch, capsys):
    code = ("import sys; from videodepth.viewer.cli import build_parser; build_parser().format_help(); "
            "print(sorted(m for m in ('viser', 'torch', 'cv2', 'eval', 'videodepth.pipeline') if m in sys.modules))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert res.stdout.strip() == "[]"
    from videodepth.viewer import cli

    monkeypatch.setitem(sys.modules, "viser", None)
    with pytest.raises(MissingPackageError, match=r"wildpose\[view\]"):
        cli.viser_module()
    assert cli.main(["somewhere"]) == 2
    assert "wildpose[view]" in capsys.readouterr().err


def test_wp_view_prints_its_url_and_serves_the_page(runs, tmp_path):
    pytest.importorskip("viser")
    import urllib.request

    _, _, out, _ = runs
    cmd = [sys.executable, "-m", "videodepth.viewer.cli", str(out), "--port", "0", "--max-points", "5000"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        url = None
        deadline = time.time() + 120
        while url is None and time.time() < deadline:
            line = proc.stdout.readline()
            m = re.search(r"open (http://\S+)", line)
            url = m and m.group(1)
            assert line or proc.poll() is None, "wp-view exited"
        assert url, "wp-view printed no URL"
        assert b"<html" in urllib.request.urlopen(url, timeout=30).read().lower()
    finally:
        proc.terminate()
        proc.wait(30)


# ----------------------------------------------------------------------------- the browser
def _browser():
    webdriver = pytest.importorskip("selenium.webdriver")
    from selenium.webdriver.chrome.options import Options
    from selenium.webdriver.chrome.service import Service

    chromium, driver = shutil.which("chromium") or shutil.which("chromium-browser"), shutil.which("chromedriver")
    if not (chromium and driver):
        pytest.skip("no headless Chromium: run scripts/setup_browser.sh")
    opts = Options()
    opts.binary_location = chromium
    for a in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--window-size=1200,800",
              "--enable-unsafe-swiftshader", "--use-angle=swiftshader", "--ignore-gpu-blocklist"):
        opts.add_argument(a)
    return webdriver.Chrome(service=Service(driver), options=opts)


def _wait(cond, timeout, what):
    deadline = time.time() + timeout
    while time.time() < deadline:
        value = cond()
        if value:
            return value
        time.sleep(0.5)
    raise AssertionError(f"timed out waiting for {what}")


def _png(data: bytes) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)[..., ::-1].astype(np.int16)


def test_browser_shows_the_cloud_and_the_slider_moves_the_frame(runs, tmp_path):
    pytest.importorskip("viser")
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By

    from videodepth.viewer.cli import build_parser, start

    _, _, out, _ = runs
    args = build_parser().parse_args([str(out), "--port", "0", "--max-points", "30000"])
    server, data, handles = start(args)
    browser = _browser()
    try:
        browser.get(f"http://localhost:{server.get_port()}")
        canvas = _wait(lambda: browser.find_elements(By.TAG_NAME, "canvas"), 60, "the 3-D canvas")[0]

        def panel():
            imgs = [i for i in browser.find_elements(By.TAG_NAME, "img") if i.get_attribute("src").startswith("blob:")]
            return imgs[-1] if imgs and imgs[-1].get_property("naturalWidth") > 0 else None

        _wait(panel, 60, "the frame panel")
        time.sleep(4)  # software WebGL: let the scene draw
        shot = tmp_path / "scene.png"
        browser.save_screenshot(str(shot))
        with_cloud = _png(canvas.screenshot_as_png)
        handles["cloud"].visible = False
        time.sleep(3)
        without = _png(canvas.screenshot_as_png)
        handles["cloud"].visible = True
        # The pixels the cloud covers, and that they have the cloud's colours.
        changed = np.abs(with_cloud - without).max(-1) > 30
        assert changed.mean() > 0.05, f"the cloud covers {changed.mean():.1%} of the canvas"
        dist, _ = cKDTree(data.colors.astype(float)).query(with_cloud[changed].astype(float))
        print(f"cloud pixels {changed.mean():.1%} of the canvas, {np.mean(dist < 20):.1%} of the cloud's colours")
        assert np.mean(dist < 20) > 0.6  # the rest: edges blended with the background

        # The time slider (the first slider: frame) changes the frame's picture.
        before = _png(panel().screenshot_as_png)
        thumb = browser.find_elements(By.CSS_SELECTOR, "[role=slider]")[0]
        track = browser.execute_script("return arguments[0].parentElement", thumb)
        ActionChains(browser).move_to_element_with_offset(track, int(track.size["width"] * 0.3), 0).click().perform()
        _wait(lambda: int(thumb.get_attribute("aria-valuenow")) > 0, 30, "the slider to move")
        assert int(handles["slider"].value) == int(thumb.get_attribute("aria-valuenow"))
        _wait(lambda: panel() is not None and np.abs(_png(panel().screenshot_as_png) - before).mean() > 3, 30,
              "the frame picture to change")
        browser.save_screenshot(str(tmp_path / "after_slider.png"))
    finally:
        browser.quit()
        server.stop()


def test_start_reports_a_missing_folder(tmp_path):
    from videodepth.viewer.cli import start
    from wildpose.errors import MissingInputError

    with pytest.raises(MissingInputError):
        start(SimpleNamespace(out_dir=str(tmp_path / "nothing"), gt=None, max_points=10, host="127.0.0.1", port=0))


def test_npz_array_maps_stored_members_and_reads_compressed_ones(tmp_path):
    from wildpose.errors import InputError
    from wildpose.io.npzmap import npz_array
    from wildpose.io.outputs import save_npz

    a = np.random.default_rng(0).random((5, 7, 3)).astype(np.float32)
    np.savez(tmp_path / "plain.npz", x=a, y=np.arange(4))
    np.savez_compressed(tmp_path / "packed.npz", x=a)
    save_npz(tmp_path / "zip64.npz", x=a)  # the pose stage's writer (ZIP64 headers)
    for name in ("plain", "zip64"):
        m = npz_array(tmp_path / f"{name}.npz", "x")
        assert isinstance(m, np.memmap) and np.array_equal(m, a)
    assert np.array_equal(npz_array(tmp_path / "packed.npz", "x"), a)
    assert np.array_equal(npz_array(tmp_path / "plain.npz", "y"), np.arange(4))
    with pytest.raises(InputError, match="'z'"):
        npz_array(tmp_path / "plain.npz", "z")


def test_preview_has_the_input_frame_rate_and_a_legend(tmp_path):
    from videodepth.export import preview_fps, write_preview_video

    t = np.arange(10) / 25.0
    assert preview_fps(t, {"input": {"kind": "video"}}) == pytest.approx(25.0)
    assert preview_fps(np.arange(10.0), {"input": {"kind": "arrays"}}) == 10.0  # frame counts, not seconds
    assert preview_fps(np.arange(10) / 12.0, {"input": {"kind": "images", "fps": 12.0}}) == pytest.approx(12.0)
    depth = np.tile(np.linspace(1, 3, 64, dtype=np.float32), (40, 1))[None].repeat(3, 0)
    write_preview_video(tmp_path / "p.mp4", np.zeros((3, 40, 64, 3), np.uint8), depth, fps=preview_fps(t))
    cap = cv2.VideoCapture(str(tmp_path / "p.mp4"))
    assert cap.get(cv2.CAP_PROP_FPS) == pytest.approx(25.0)
    ok, img = cap.read()
    cap.release()
    legend = img[40:, 64:128].astype(int)  # under the depth panel: the colour bar
    assert ok and img.shape[0] > 40 and legend[:3].std(axis=1).mean() > 20
