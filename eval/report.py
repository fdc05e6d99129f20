"""Report folders: tables in the paper's layout (Markdown + CSV), plots and error images.

Pose report (``write_pose_report``)::

    table.md / table.csv        methods x sequences (+ Avg.), published rows and ours
    per_sequence.csv            every metric of our run, one row per sequence
    runtime.md / runtime.csv    (when the pipeline ran) ATE, fps, peak memory beside the paper's
    plots/<sequence>.png        trajectory (top view of the GT's main plane) coloured by ATE
    summary.json

Depth report (``write_depth_report``): ``table.md/csv`` (Abs.Rel., Log-RMSE, delta1.25 %),
``per_sequence.csv``, ``depth_errors/<sequence>_<frame>.png`` (GT | aligned prediction |
abs. rel. error), ``summary.json``.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Sequence as Seq
from pathlib import Path

import cv2
import numpy as np

from eval.io import atomic_write_bytes, atomic_write_text
from eval.metrics.depth import DepthEvalConfig, apply_depth_alignment, valid_mask
from eval.protocols import Protocol, PublishedTable, published_table
from wildpose.errors import InputError

__all__ = ["markdown_table", "plot_trajectory", "depth_error_image", "write_depth_report", "write_pose_report"]

OURS = "Ours (this run)"
_GROUP_TITLES = {"keyframe": "Keyframe Poses", "full": "Full Trajectory"}


def markdown_table(header: Seq[str], rows: Seq[Seq[str]]) -> str:
    """A GitHub-flavoured Markdown table (first column left-aligned, others right)."""
    lines = ["| " + " | ".join(header) + " |",
             "|" + "|".join([":---"] + ["---:"] * (len(header) - 1)) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def _csv_text(header: Seq[str], rows: Seq[Seq]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    w.writerows([["" if v is None else v for v in r] for r in rows])
    return buf.getvalue()


def _fmt(v: float | None, decimals: int) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{decimals}f}"


def _decimals(unit: str) -> tuple[int, int]:
    """(per-sequence, average) decimals of the paper's tables for a unit."""
    return (1, 2) if unit == "cm" else (3, 3)


def _published_avg(protocol: Protocol, table: PublishedTable, method: str) -> float | None:
    if "Avg." in table.columns:
        return table.row(method).value(table, "Avg.")
    if protocol.summary:
        summary = published_table(protocol.summary[0])
        try:
            return summary.row(method).value(summary, protocol.summary[1])
        except InputError:  # method absent from the summary table
            return None
    if protocol.table_column:
        return table.row(method).value(table, protocol.table_column)
    return None


def _pose_table(
    protocol: Protocol, results, alignment: str
) -> tuple[list[str], list[list], list[list[str]], list[str]]:
    """Header, CSV rows (raw numbers), Markdown rows and footnotes of the main pose table."""
    cols = list(protocol.columns)
    header = ["Method", *cols, "Avg."]
    scale = protocol.unit_scale
    per_dec, avg_dec = _decimals(protocol.unit)
    by_col = {r.column: r for r in results}
    notes = []

    def ours(kind: str):
        vals = []
        for c in cols:
            r = by_col.get(c)
            a = None if r is None else (r.ate if kind == "full" else r.ate_keyframes)
            vals.append(None if a is None else a.rmse * scale)
        got = [v for v in vals if v is not None]
        return vals, (float(np.mean(got)) if got else None), len(got)

    csv_rows, md_rows = [], []
    table = published_table(protocol.table) if protocol.table else None
    groups = ["keyframe", "full"]
    for g in groups:
        pub = [r for r in table.rows if r.group == g] if table else []
        vals, avg, n = ours(g)
        if not pub and n == 0:
            continue
        md_rows.append([f"*{_GROUP_TITLES[g]}*"] + [""] * (len(header) - 1))
        for r in pub:
            v = [r.value(table, c) if c in table.columns else None for c in cols]
            a = _published_avg(protocol, table, r.method)
            csv_rows.append([r.method, g, *v, a])
            md_rows.append([r.method, *(_fmt(x, per_dec) for x in v), _fmt(a, avg_dec)])
        if n:
            label = OURS if g == "full" else f"{OURS}, keyframes"
            mark = "" if n == len(cols) else "\u2020"
            csv_rows.append([label, g, *vals, avg])
            md_rows.append([f"**{label}**", *(_fmt(x, per_dec + 1) for x in vals), _fmt(avg, avg_dec + 1) + mark])
            note = f"\u2020 average over the {n} of {len(cols)} sequences evaluated in this run."
            if mark and note not in notes:  # full trajectory and keyframes share it
                notes.append(note)
    notes.insert(0, f"ATE RMSE [{protocol.unit}], {alignment} alignment"
                 + (", ground truth scale-normalised (first-to-last camera distance)"
                    if protocol.metric == "ate_scale_normalised" else "") + ".")
    if table is None:
        notes.append("The paper has no table for this benchmark; only this run is shown.")
    else:
        notes.append(f"Published rows: {table.title} ({table.label}) of the WildPose paper."
                     + (f" {table.notes}" if table.notes else ""))
    if protocol.assumed:
        notes.append(f"Protocol assumption: {protocol.assumed}.")
    return header, csv_rows, md_rows, notes


def plot_trajectory(path: Path, gt_xyz: np.ndarray, est_xyz: np.ndarray, errors: np.ndarray,
                    title: str, unit_scale: float = 1.0, unit: str = "m") -> None:
    """Top view of an aligned trajectory coloured by per-pose ATE (the paper's Fig. 5 style).

    Both ``[N, 3]`` position sets are projected on the two principal axes of the ground truth;
    ``errors`` ``[N]`` are in metres and multiplied by ``unit_scale`` for the colour bar.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    centre = gt_xyz.mean(0)
    _, _, vt = np.linalg.svd(gt_xyz - centre, full_matrices=False)
    axes = vt[:2].T
    g2, e2 = (gt_xyz - centre) @ axes, (est_xyz - centre) @ axes
    err = errors * unit_scale
    fig, ax = plt.subplots(figsize=(6, 5), dpi=110)
    ax.plot(g2[:, 0], g2[:, 1], "--", color="0.3", lw=1.2, label="ground truth")
    segs = np.stack([e2[:-1], e2[1:]], axis=1)
    lc = LineCollection(segs, cmap="jet", linewidths=2.0)
    lc.set_array(0.5 * (err[:-1] + err[1:]))
    lc.set_clim(0.0, max(float(err.max()), 1e-12))
    ax.add_collection(lc)
    ax.scatter(e2[:1, 0], e2[:1, 1], c="k", s=15, zorder=3, label="start")
    fig.colorbar(lc, ax=ax, label=f"ATE [{unit}]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.autoscale_view()
    ax.set_title(title)
    ax.legend(loc="best", fontsize=8)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", bbox_inches="tight")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def write_pose_report(folder: Path, protocol: Protocol, results, *, alignment: str,
                      notes: list[str] | tuple[str, ...] = ()) -> None:
    """Write the pose report files (see module docstring) into ``folder``; ``notes`` are
    added to the table's notes (e.g. the sequences that were not evaluated)."""
    folder = Path(folder)
    header, csv_rows, md_rows, table_notes = _pose_table(protocol, results, alignment)
    notes = table_notes + list(notes)
    title = f"# {protocol.name}: camera tracking\n\n"
    atomic_write_text(folder / "table.md", title + markdown_table(header, md_rows) + "\n" +
                      "\n".join(f"- {n}" for n in notes) + "\n")
    atomic_write_text(folder / "table.csv", _csv_text(["method", "group", *header[1:]], csv_rows))

    s = protocol.unit_scale
    cols = ["sequence", "column", "frames", "matched", f"ate_rmse_{protocol.unit}", f"ate_mean_{protocol.unit}",
            f"ate_median_{protocol.unit}", f"ate_max_{protocol.unit}", "align_scale",
            f"rpe_trans_rmse_{protocol.unit}", "rpe_rot_rmse_deg", "keyframes",
            f"ate_keyframes_rmse_{protocol.unit}", "mask_iou", "mask_f_score", "seconds", "fps",
            "peak_memory_gib", "memory_kind"]
    rows = []
    for r in results:
        t = r.timing
        rows.append([r.sequence, r.column, r.n_frames, r.n_matched, r.ate.rmse * s, r.ate.mean * s,
                     r.ate.median * s, r.ate.max * s, r.ate.scale,
                     None if r.rpe is None else r.rpe.trans_rmse * s,
                     None if r.rpe is None else r.rpe.rot_rmse_deg, r.n_keyframes,
                     None if r.ate_keyframes is None else r.ate_keyframes.rmse * s,
                     None if r.masks is None else r.masks.iou, None if r.masks is None else r.masks.f_score,
                     None if t is None else t.seconds, None if t is None else t.frames / t.seconds,
                     None if t is None else t.peak_memory_gib, None if t is None else t.memory_kind])
        plot_trajectory(folder / "plots" / f"{r.sequence.replace('/', '_')}.png", r.gt_positions,
                        r.ate.aligned_c2w[:, :3, 3], r.ate.errors, f"{protocol.name} / {r.column}",
                        s, protocol.unit)
    atomic_write_text(folder / "per_sequence.csv", _csv_text(cols, rows))
    timed = [r for r in results if r.timing is not None]
    if timed:
        _write_runtime(folder, protocol, results, timed)
    summary = {"protocol": protocol.name, "dataset": protocol.dataset, "unit": protocol.unit,
               "alignment": alignment, "sequences": [dict(zip(cols, row)) for row in rows],
               "average_ate_rmse": float(np.mean([r.ate.rmse * s for r in results])) if results else None}
    atomic_write_text(folder / "summary.json", json.dumps(summary, indent=2) + "\n")


def _write_runtime(folder: Path, protocol: Protocol, results, timed) -> None:
    ate_cm = float(np.mean([r.ate.rmse for r in results])) * 100.0
    fps = sum(r.timing.frames for r in timed) / sum(r.timing.seconds for r in timed)
    mem = max(r.timing.peak_memory_gib or 0.0 for r in timed)
    kind = timed[0].timing.memory_kind
    header = ["Method", "ATE [cm]", "Avg. fps", f"Peak memory [GiB] ({kind} for ours)"]
    rows_md, rows_csv = [], []
    if protocol.runtime_table:
        t = published_table(protocol.runtime_table)
        for r in t.rows:
            rows_md.append([r.method, *(_fmt(v, 2) for v in r.values)])
            rows_csv.append([r.method, *r.values])
    rows_md.append([f"**{OURS}**", _fmt(ate_cm, 2), _fmt(fps, 2), _fmt(mem, 2)])
    rows_csv.append([OURS, ate_cm, fps, mem])
    note = ("- fps = total frames / total pipeline time over the sequences run.\n"
            + (f"- Published rows: {t.title} ({t.label}); the paper's peak memory is GPU memory.\n"
               if protocol.runtime_table else ""))
    atomic_write_text(folder / "runtime.md", f"# {protocol.name}: runtime\n\n" + markdown_table(header, rows_md)
                      + "\n" + note)
    atomic_write_text(folder / "runtime.csv", _csv_text(["method", "ate_cm", "fps", "peak_memory_gib"], rows_csv))


def _colorize(x: np.ndarray, lo: float, hi: float, valid: np.ndarray) -> np.ndarray:
    u8 = (np.clip((x - lo) / max(hi - lo, 1e-12), 0, 1) * 255).astype(np.uint8)
    img = cv2.applyColorMap(u8, cv2.COLORMAP_TURBO)
    img[~valid] = 0
    return img


def depth_error_image(path: Path, gt: np.ndarray, aligned: np.ndarray, config: DepthEvalConfig,
                      max_rel_error: float = 0.5) -> None:
    """PNG of ``[H, W]`` ground truth | aligned prediction | abs. rel. error (0..max_rel_error),
    invalid ground truth in black."""
    valid = valid_mask(gt, config)
    lo, hi = (np.percentile(gt[valid], [2, 98]) if valid.any() else (0.0, 1.0))
    rel = np.where(valid, np.abs(aligned - gt) / np.where(valid, gt, 1.0), 0.0)
    panels = [_colorize(gt, lo, hi, valid), _colorize(aligned, lo, hi, np.ones_like(valid)),
              _colorize(rel, 0.0, max_rel_error, valid)]
    ok, buf = cv2.imencode(".png", np.concatenate(panels, axis=1))
    if not ok:
        raise RuntimeError(f"PNG encoding failed for {path}")
    atomic_write_bytes(path, buf.tobytes())


def write_depth_report(folder: Path, protocol: Protocol, results, config: DepthEvalConfig,
                       extra_notes: tuple[str, ...] = ()) -> None:
    """Write the depth report files (see module docstring) into ``folder``; ``extra_notes``
    are added to the table's notes (e.g. how the frames were tracked)."""
    folder = Path(folder)
    header = ["Method", "Abs.Rel. \u2193", "Log-RMSE \u2193", "\u03b4<1.25 [%] \u2191"]
    md, rows_csv = [], []
    if protocol.table:
        t = published_table(protocol.table)
        for r in t.rows:
            md.append([r.method, _fmt(r.values[0], 2), _fmt(r.values[1], 2), _fmt(r.values[2], 1)])
            rows_csv.append([r.method, *r.values])
    if results:
        mean = lambda k: float(np.mean([getattr(r.metrics, k) for r in results]))  # noqa: E731
        ours = [mean("abs_rel"), mean("log_rmse"), 100.0 * mean("delta1")]
        n, total = len(results), len(protocol.sequences)
        mark = "" if n == total else "\u2020"
        md.append([f"**{OURS}**{mark}", _fmt(ours[0], 3), _fmt(ours[1], 3), _fmt(ours[2], 2)])
        rows_csv.append([OURS, *ours])
    notes = [f"Alignment {config.alignment}, valid {config.min_depth} < gt < {config.max_depth} m"
             + (f", predictions capped at {config.cap} m" if config.cap else "")
             + f", temporal stride {config.stride}; metrics pooled per sequence, averaged over sequences."]
    if results and len(results) != len(protocol.sequences):
        notes.append(f"\u2020 average over the {len(results)} of {len(protocol.sequences)} sequences evaluated.")
    if protocol.assumed:
        notes.append(f"Protocol assumption: {protocol.assumed}.")
    notes.extend(extra_notes)
    atomic_write_text(folder / "table.md", f"# {protocol.name}: video depth\n\n" + markdown_table(header, md)
                      + "\n" + "\n".join(f"- {n}" for n in notes) + "\n")
    atomic_write_text(folder / "table.csv", _csv_text(["method", "abs_rel", "log_rmse", "delta1_percent"], rows_csv))
    keys = ["abs_rel", "sq_rel", "rmse", "log_rmse", "delta1", "delta2", "delta3", "n_valid", "coverage",
            "scale", "shift"]
    rows = [[r.sequence, r.column, r.n_frames, *(getattr(r.metrics, k) for k in keys)] for r in results]
    atomic_write_text(folder / "per_sequence.csv", _csv_text(["sequence", "column", "frames", *keys], rows))
    for r in results:
        for frame, gt, pred in r.samples:
            aligned = apply_depth_alignment(np.where(pred > 0, pred, np.nan), config.alignment,
                                            r.metrics.scale, r.metrics.shift, config.cap)
            depth_error_image(folder / "depth_errors" / f"{r.sequence.replace('/', '_')}_{frame:06d}.png",
                              gt, np.nan_to_num(aligned), config)
    summary = {"protocol": protocol.name, "config": vars(config),
               "sequences": [dict(zip(["sequence", "column", "frames", *keys], row)) for row in rows]}
    atomic_write_text(folder / "summary.json", json.dumps(summary, indent=2) + "\n")
