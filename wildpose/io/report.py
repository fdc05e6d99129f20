"""``report.html``: one self-contained page that summarises a run, opened from disk.

Written by the pose stage (``write_pose_outputs``) and again, with the depth sections, by
the depth stage. Everything is inline (PNG images as base64, charts as SVG, no script, no
external reference), so the file can be mailed or opened from an archive. Sections: run
summary, camera path, motion blur, per-frame keyframes and moving-pixel share, depth
thumbnails with a colour legend (depth stage), timings.
"""

from __future__ import annotations

import base64
import html
import json
from pathlib import Path

import cv2
import numpy as np

from .atomic import atomic_write_text
from .colormap import colorize_depth, depth_legend, depth_range
from .npzmap import npz_array

__all__ = ["write_report", "REPORT_NAME", "ReportStyle"]

REPORT_NAME = "report.html"


class ReportStyle:
    """Sizes of the report's pictures (pixels) and how many depth thumbnails it shows."""

    chart_width = 900
    chart_height = 160
    thumbnails = 8
    thumbnail_width = 200
    static_threshold = 0.5  # a pixel is moving where its static probability is below this


_CSS = """body{font-family:sans-serif;margin:2em;max-width:1000px;color:#222}
h1{font-size:1.5em}h2{font-size:1.2em;border-bottom:1px solid #ccc;margin-top:1.6em}
table{border-collapse:collapse}td,th{padding:2px 10px;border-bottom:1px solid #eee;text-align:left}
td.n{text-align:right;font-variant-numeric:tabular-nums}figure{display:inline-block;margin:4px;text-align:center}
figcaption{font-size:.8em;color:#555}img{max-width:100%}.note{color:#666;font-size:.9em}"""


def _png(img: np.ndarray) -> str:
    """``<img>`` of an RGB or grey uint8 image, inline."""
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise OSError("PNG encoding failed for the report")
    return _img_tag(buf.tobytes())


def _img_tag(data: bytes, alt: str = "") -> str:
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{base64.b64encode(data).decode()}">'


def _table(rows, head: tuple[str, ...] | None = None) -> str:
    out = ["<table>"]
    if head:
        out.append("<tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in head) + "</tr>")
    for row in rows:
        cells = []
        for v in row:
            if isinstance(v, float):
                cells.append(f'<td class="n">{v:.3g}</td>')
            elif isinstance(v, int):
                cells.append(f'<td class="n">{v}</td>')
            else:
                cells.append(f"<td>{html.escape(str(v))}</td>")
        out.append("<tr>" + "".join(cells) + "</tr>")
    return "\n".join(out + ["</table>"])


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return {}


def _frame_chart(moving: np.ndarray, keyframes: np.ndarray, blur: list[tuple[int, int]],
                 style: type[ReportStyle]) -> str:
    """SVG: moving-pixel share per frame (bars), keyframes (ticks), blurred stretches (bands)."""
    n = len(moving)
    w, h, pad = style.chart_width, style.chart_height, 30
    step = (w - 2 * pad) / max(n, 1)
    y0, top = h - pad, 10
    scale = y0 - top
    parts = [f'<svg width="{w}" height="{h}" '
             f'viewBox="0 0 {w} {h}" role="img">']
    for a, b in blur:
        parts.append(f'<rect x="{pad + a * step:.1f}" y="{top}" width="{(b - a + 1) * step:.1f}" '
                     f'height="{scale}" fill="#fdd"><title>motion blur, frames {a}-{b}</title></rect>')
    for i, m in enumerate(moving):
        bh = float(m) * scale
        parts.append(f'<rect x="{pad + i * step:.1f}" y="{y0 - bh:.1f}" width="{max(step - 0.5, 0.5):.1f}" '
                     f'height="{bh:.1f}" fill="#48c"><title>frame {i}: {100 * m:.1f}% moving</title></rect>')
    for k in keyframes:
        x = pad + (k + 0.5) * step
        parts.append(f'<line x1="{x:.1f}" y1="{y0}" x2="{x:.1f}" y2="{y0 + 8}" stroke="#e80" stroke-width="2"/>')
    parts.append(f'<line x1="{pad}" y1="{y0}" x2="{w - pad}" y2="{y0}" stroke="#888"/>')
    for frac in (0, 0.5, 1):
        y = y0 - frac * scale
        parts.append(f'<text x="{pad - 4}" y="{y + 4:.1f}" font-size="10" text-anchor="end">{int(frac * 100)}%</text>')
    for i in np.unique(np.linspace(0, n - 1, min(n, 10)).round().astype(int)):
        parts.append(f'<text x="{pad + (i + 0.5) * step:.1f}" y="{h - 6}" font-size="10" '
                     f'text-anchor="middle">{i}</text>')
    return "".join(parts) + "</svg>"


def _timing_rows(timings: dict, stage: str) -> list[tuple]:
    total = timings.get("total")
    rows = []
    for k, v in timings.items():
        if isinstance(v, (int, float)):
            share = f"{100 * v / total:.0f}%" if total and k != "total" else ""
            rows.append((stage, k, float(v), share))
    return rows


def _command(cmd) -> str:
    if not cmd:
        return "(Python call)"
    return cmd if isinstance(cmd, str) else " ".join(map(str, cmd))


def _summary(run: dict, depth_run: dict, n: int, n_kf: int) -> str:
    inp, pre, counts = run.get("input", {}), run.get("preprocessing", {}), run.get("counts", {})
    rows = [("input", inp.get("path") or inp.get("kind", "?")),
            ("command", _command(run.get("command_line"))),
            ("frames", n), ("keyframes", n_kf),
            ("input size (H x W)", "x".join(map(str, pre.get("input_size", inp.get("input_size", []))))),
            ("working size (H x W)", "x".join(map(str, pre.get("working_size", [])))),
            ("scale", "metric (depth prior)" if run.get("depth_prior") else "arbitrary (monocular)"),
            ("tracking speed (frames/s)", float(run.get("fps", 0.0)))]
    rows += [(f"count: {k}", v) for k, v in counts.items() if k not in ("frames", "keyframes")]
    if depth_run:
        rows += [("frames with depth", depth_run.get("frames")),
                 ("depth size (H x W)", "x".join(map(str, depth_run.get("output_depth_size",
                                                                        depth_run.get("depth_size", []))))),
                 ("depth initialisation", depth_run.get("init")), ("fused points", depth_run.get("points")),
                 ("mesh triangles", depth_run.get("mesh_triangles"))]
    versions = run.get("versions", {})
    if versions:
        rows.append(("versions", ", ".join(f"{k} {v}" for k, v in versions.items())))
    return _table(rows)


def _depth_section(depth_file: Path, style: type[ReportStyle]) -> str:
    frames, maps = npz_array(depth_file, "frame_indices"), npz_array(depth_file, "depth")
    picks = np.unique(np.linspace(0, len(frames) - 1, min(style.thumbnails, len(frames))).round().astype(int))
    lo, hi = depth_range(np.asarray(maps[picks]))
    thumbs = []
    for k in picks:
        d = np.asarray(maps[k])
        th = max(1, round(d.shape[0] * style.thumbnail_width / d.shape[1]))
        small = cv2.resize(d, (style.thumbnail_width, th), interpolation=cv2.INTER_NEAREST)
        thumbs.append(f"<figure>{_png(colorize_depth(small, lo, hi))}"
                      f"<figcaption>frame {int(frames[k])}</figcaption></figure>")
    legend = depth_legend(lo, hi, 4 * style.thumbnail_width, height=36)
    return ("<h2>Depth</h2>" + "".join(thumbs) + f"<div>{_png(legend)}</div>"
            f'<p class="note">Colour: inverse depth, {lo:.3g} (red, near) to {hi:.3g} (blue, far), '
            "in the poses' unit; black = no depth.</p>")


def write_report(folder: str | Path, depth_dir: str | Path | None = None,
                 style: type[ReportStyle] = ReportStyle) -> Path:
    """Write ``report.html`` from a pose-stage folder, and the depth stage's files when
    present (in ``depth_dir`` when given, else in ``folder``).

    Args:
        folder: the pose-stage folder (``poses.npz``, ``static_prob.npz``, ``run.json``,
            ``trajectory.png``).
        depth_dir: where the depth stage's ``depth.npz`` and ``depth_run.json`` are being
            written; the report goes there too (it is moved with them).
    Returns:
        the report's path.
    """
    folder = Path(folder)
    target = Path(depth_dir) if depth_dir is not None else folder

    def find(name: str) -> Path:
        return target / name if (target / name).exists() else folder / name

    run = _read_json(folder / "run.json")
    depth_run = _read_json(find("depth_run.json"))
    with np.load(folder / "poses.npz") as p:
        frame_indices, kf = p["frame_indices"], p["keyframe_indices"]
    static = npz_array(folder / "static_prob.npz", "static_prob")
    moving = np.array([(frame < style.static_threshold).mean() for frame in static])
    pos = {int(f): k for k, f in enumerate(frame_indices)}
    blur = []
    for a, b in run.get("blurred_frames", []):
        inside = [pos[f] for f in range(int(a), int(b) + 1) if f in pos]
        if inside:
            blur.append((min(inside), max(inside), int(a), int(b)))
    title = "wildpose run" + (" (poses and depth)" if depth_run else " (poses)")
    body = [f"<h1>{html.escape(title)}</h1>", "<h2>Run summary</h2>", _summary(run, depth_run, len(frame_indices),
                                                                           len(kf))]
    body.append("<h2>Camera path</h2>")
    traj = folder / "trajectory.png"
    body.append(_img_tag(traj.read_bytes(), "camera path") if traj.is_file() else "<p>(no trajectory.png)</p>")
    body.append("<h2>Motion blur</h2>")
    if blur:
        body.append(_table([(f"{a}-{b}", f"{fa}-{fb}", b - a + 1) for a, b, fa, fb in blur],
                           ("positions", "input frames", "frames")))
        body.append('<p class="note">Stretches whose sharpness falls well below the frames around them; '
                    "the poses are least reliable there.</p>")
    else:
        body.append("<p>No motion-blurred stretch was found.</p>")
    body.append("<h2>Frames: keyframes and moving pixels</h2>")
    body.append(_frame_chart(moving, kf, [(a, b) for a, b, _, _ in blur], style))
    body.append(f'<p class="note">Bars: share of each frame\'s pixels the motion mask marks as moving '
                f"(mean {100 * moving.mean():.1f}%); orange ticks: the {len(kf)} keyframes; red bands: "
                "motion blur. The axis is the frame's position in the run.</p>")
    if (find("depth.npz")).is_file():
        body.append(_depth_section(find("depth.npz"), style))
    body.append("<h2>Timings</h2>")
    rows = _timing_rows(run.get("timings_s", {}), "pose") + _timing_rows(depth_run.get("timings_s", {}), "depth")
    body.append(_table(rows, ("stage", "part", "seconds", "share")))
    doc = ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
           f"<title>{html.escape(title)}</title><style>{_CSS}</style></head><body>\n"
           + "\n".join(body) + "\n</body></html>\n")
    out = target / REPORT_NAME
    atomic_write_text(out, doc)
    return out
