"""Writers (and readers) of the pose stage's output folder (docs/formats.md).

Every file is written to a temporary name in its destination folder and renamed into place,
so a crash never leaves a truncated file; whole folders are built by
:mod:`wildpose.io.folders`.
"""

from __future__ import annotations

import io
import json
import math
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import InputError, MissingInputError
from .atomic import atomic_open
from .diskmaps import DiskMaps
from .intrinsics import Calibration, resize_intrinsics
from .preprocess import Preprocessor
from .report import write_report

__all__ = ["PoseResult", "write_pose_outputs", "read_pose_outputs",
           "pose_preprocessor", "write_tum", "read_tum", "save_npz", "save_png", "save_json", "plot_trajectory"]

# The tracker's maps are at 1/8 of the working resolution (docs/conventions.md).
LOWRES_FACTOR = 8


def save_npz(path: str | Path, **arrays) -> None:
    """Writes arrays to an uncompressed ``.npz`` at ``path`` (exactly that name), atomically,
    as ``np.savez`` does; a :class:`DiskMaps` is streamed a row at a time."""
    with atomic_open(path) as f, zipfile.ZipFile(f, "w", zipfile.ZIP_STORED, allowZip64=True) as z:
        for name, v in arrays.items():
            with z.open(name + ".npy", "w", force_zip64=True) as member:
                if isinstance(v, DiskMaps):
                    v.write_npy(member)
                else:
                    np.lib.format.write_array(member, _np(v), allow_pickle=False)


def save_png(path: str | Path, array) -> None:
    """Writes a PNG atomically: [H, W] uint8 or uint16 (e.g. 16-bit depth), or [H, W, 3]
    uint8 RGB."""
    a = _np(array)
    ok_shape = a.ndim == 2 or (a.ndim == 3 and a.shape[2] == 3 and a.dtype == np.uint8)
    if a.dtype not in (np.uint8, np.uint16) or not ok_shape:
        raise InputError(f"save_png {path}: expected [H, W] uint8/uint16 or [H, W, 3] uint8, "
                         f"got {a.dtype} {list(a.shape)}")
    if a.ndim == 3:
        a = cv2.cvtColor(a, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".png", a)
    if not ok:
        raise InputError(f"save_png {path}: PNG encoding failed")
    with atomic_open(path) as f:
        f.write(buf.tobytes())


def save_json(path: str | Path, obj: Any) -> None:
    """Writes strict JSON atomically; numpy values, paths and dataclasses are converted, and
    NaN / inf become null."""
    text = json.dumps(_jsonable(obj), indent=2, allow_nan=False)
    with atomic_open(path) as f:
        f.write((text + "\n").encode())


def write_tum(path: str | Path, timestamps, c2w) -> None:
    """Writes a TUM trajectory ``timestamp tx ty tz qx qy qz qw`` (camera-to-world, qw >= 0)
    atomically.

    timestamps: [N] seconds. c2w: [N, 4, 4] rigid camera-to-world poses.
    """
    t = _np(timestamps).astype(np.float64).reshape(-1)
    c2w = _check_poses(c2w, "write_tum c2w")
    if t.shape != (len(c2w),) or not np.isfinite(t).all():
        raise InputError(f"write_tum {path}: need {len(c2w)} finite timestamps, got "
                         f"{list(t.shape)}")
    lines = ["# timestamp tx ty tz qx qy qz qw (camera-to-world)"] + tum_lines(t, c2w)
    with atomic_open(path) as f:
        f.write(("\n".join(lines) + "\n").encode())


def tum_lines(timestamps, c2w) -> list[str]:
    """TUM lines ``timestamp tx ty tz qx qy qz qw`` (qw >= 0) of [N] timestamps and
    [N, 4, 4] camera-to-world poses, at full float64 precision."""
    c2w = np.asarray(c2w, dtype=np.float64)
    q = Rotation.from_matrix(c2w[:, :3, :3]).as_quat(canonical=True)
    rows = np.concatenate([c2w[:, :3, 3], q], axis=1) + 0.0  # + 0.0: no "-0" in the file
    return [f"{ti:.9f} " + " ".join(f"{x:.17g}" for x in row) for ti, row in zip(timestamps, rows)]


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Reads a TUM trajectory (``timestamp tx ty tz qx qy qz qw`` lines; ``#`` comments,
    blank lines and comma separators allowed): timestamps [N] float64 and camera-to-world
    poses [N, 4, 4], in file order."""
    path = Path(path)
    if not path.is_file():
        raise MissingInputError(f"trajectory file not found: {path}")
    rows = []
    for k, line in enumerate(path.read_text().splitlines(), 1):
        line = line.split("#", 1)[0].replace(",", " ").strip()
        if not line:
            continue
        try:
            row = [float(x) for x in line.split()]
        except ValueError:
            row = []
        if len(row) != 8 or not np.isfinite(row).all():
            raise InputError(f"{path}:{k}: expected 8 numbers 'timestamp tx ty tz qx qy qz "
                             f"qw', got {line!r}")
        if not any(row[4:]):
            raise InputError(f"{path}:{k}: the quaternion is zero")
        rows.append(row)
    data = np.array(rows, dtype=np.float64).reshape(-1, 8)
    c2w = np.tile(np.eye(4), (len(data), 1, 1))
    if len(data):
        c2w[:, :3, :3] = Rotation.from_quat(data[:, 4:]).as_matrix()
        c2w[:, :3, 3] = data[:, 1:4]
    return data[:, 0], c2w


def plot_trajectory(path: str | Path, c2w, keyframe_mask=None, gt_c2w=None, unit: str = "m") -> None:
    """Saves a PNG with a top-down (x-z) and a side (x-y, y down) view of the camera path.

    c2w: [N, 4, 4] camera-to-world. keyframe_mask: [N] bool, keyframes drawn as dots.
    gt_c2w: [M, 4, 4] ground truth in the same world frame (already aligned), dashed.
    unit: the axes' unit ("m" only where the scale is metric).
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    pos = _check_poses(c2w, "plot_trajectory c2w")[:, :3, 3]
    fig = Figure(figsize=(11, 5), dpi=100)
    FigureCanvasAgg(fig)
    views = (("top-down", 0, 2, f"x ({unit})", f"z ({unit}, forward)"),
             ("side", 0, 1, f"x ({unit})", f"y ({unit}, down)"))
    gt = None if gt_c2w is None else _check_poses(gt_c2w, "plot_trajectory gt_c2w")[:, :3, 3]
    kf = None if keyframe_mask is None else _np(keyframe_mask).astype(bool).reshape(-1)
    if kf is not None and kf.shape != (len(pos),):
        raise InputError(f"plot_trajectory: keyframe_mask has {kf.size} entries for "
                         f"{len(pos)} poses")
    for k, (title, a, b, xlabel, ylabel) in enumerate(views):
        ax = fig.add_subplot(1, 2, k + 1)
        if gt is not None:
            ax.plot(gt[:, a], gt[:, b], "--", color="0.5", lw=1, label="ground truth")
        ax.plot(pos[:, a], pos[:, b], "-", color="tab:blue", lw=1.2, label="estimate")
        if kf is not None and kf.any():
            ax.plot(pos[kf, a], pos[kf, b], ".", color="tab:orange", ms=4, label="keyframes")
        ax.plot(pos[:1, a], pos[:1, b], "o", color="tab:green", ms=6, label="start")
        ax.set(title=title, xlabel=xlabel, ylabel=ylabel)
        ax.set_aspect("equal", adjustable="datalim")
        if b == 1:
            ax.invert_yaxis()
        ax.grid(alpha=0.3)
    fig.axes[0].legend(loc="best", fontsize=8)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    with atomic_open(path) as f:
        f.write(buf.getvalue())


@dataclass
class PoseResult:
    """Everything the pose stage writes (docs/formats.md). Arrays may be numpy or torch.

    N frames, K keyframes, E edges; h, w = working size / 8.

    c2w: [N, 4, 4] camera-to-world of every selected frame.
    frame_indices: [N] index of each frame in the input. timestamps: [N] seconds.
    keyframe_indices: [K] positions of the keyframes in 0..N-1, increasing.
    intrinsics: [4] at the working resolution. intrinsics_input: [4] at the input resolution.
    image_size: (H, W) working. input_size: (H_in, W_in) input.
    keyframe_disps: [K, h, w] disparity (1/m) of the keyframes.
    static_prob: [N, h, w] in [0, 1], 1 = static (an array, or a :class:`DiskMaps`, kept
        on disk and written a row at a time).
    edge_ii, edge_jj: [E] keyframe positions (0..K-1) of the final graph's edges.
    edge_masks: [E, h, w] in [0, 1], 1 = static.
    dynamic_masks_input_res: [N, H_in, W_in] bool, or an iterable of
        (frame_index, [H_in, W_in] bool) with one entry per frame (True = moving); an
        iterable is consumed once, while writing.
    run_info: JSON-ready dict for run.json (input, config, versions, timings, counts).
    intrinsics_std: estimated intrinsics only: [4] standard deviations of
        ``intrinsics_input`` (pixels; 0 for what was not estimated), else None.
    """

    c2w: Any
    frame_indices: Any
    timestamps: Any
    keyframe_indices: Any
    intrinsics: Any
    intrinsics_input: Any
    image_size: tuple[int, int]
    input_size: tuple[int, int]
    keyframe_disps: Any
    static_prob: Any
    edge_ii: Any
    edge_jj: Any
    edge_masks: Any
    dynamic_masks_input_res: Any = None
    run_info: dict = field(default_factory=dict)
    intrinsics_std: Any = None

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name not in ("dynamic_masks_input_res", "run_info", "intrinsics_std") and \
                    not isinstance(v, DiskMaps):  # a DiskMaps stays on disk
                setattr(self, f.name, _np(v))
        self.c2w = _check_poses(self.c2w, "PoseResult.c2w")
        n = len(self.c2w)
        self.frame_indices = _ints(self.frame_indices, "frame_indices", n)
        self.timestamps = self.timestamps.astype(np.float64)
        _expect(self.timestamps, (n,), "timestamps")
        self.keyframe_indices = _ints(self.keyframe_indices, "keyframe_indices")
        kf = self.keyframe_indices
        if len(kf) and (kf.min() < 0 or kf.max() >= n or (np.diff(kf) <= 0).any()):
            raise InputError(f"PoseResult.keyframe_indices must increase within 0..{n - 1}")
        self.image_size = tuple(int(s) for s in np.ravel(self.image_size))
        self.input_size = tuple(int(s) for s in np.ravel(self.input_size))
        _expect(self.image_size, (2,), "image_size")
        _expect(self.input_size, (2,), "input_size")
        H, W = self.image_size
        if H % LOWRES_FACTOR or W % LOWRES_FACTOR:
            raise InputError(f"PoseResult.image_size {H}x{W} is not a multiple of "
                             f"{LOWRES_FACTOR}")
        h, w = H // LOWRES_FACTOR, W // LOWRES_FACTOR
        for name in ("intrinsics", "intrinsics_input"):
            setattr(self, name, getattr(self, name).astype(np.float64).reshape(-1))
            _expect(getattr(self, name), (4,), name)
        k = len(kf)
        self.edge_ii = _ints(self.edge_ii, "edge_ii")
        self.edge_jj = _ints(self.edge_jj, "edge_jj", len(self.edge_ii))
        e = len(self.edge_ii)
        if e and (min(self.edge_ii.min(), self.edge_jj.min()) < 0
                  or max(self.edge_ii.max(), self.edge_jj.max()) >= k):
            raise InputError(f"PoseResult edge_ii / edge_jj must lie in 0..{k - 1} (keyframes)")
        _expect(self.keyframe_disps, (k, h, w), "keyframe_disps")
        _expect(self.static_prob, (n, h, w), "static_prob")
        _expect(self.edge_masks, (e, h, w), "edge_masks")

    def dynamic_masks(self) -> Iterator[tuple[int, np.ndarray]]:
        """(frame_index, [H_in, W_in] bool) for every frame, checked (True = moving)."""
        masks = self.dynamic_masks_input_res
        if masks is None:
            raise InputError("PoseResult.dynamic_masks_input_res is missing")
        if isinstance(masks, np.ndarray) or hasattr(masks, "detach"):
            masks = _np(masks)
            _expect(masks, (len(self.frame_indices), *self.input_size), "dynamic_masks_input_res")
            masks = zip(self.frame_indices.tolist(), masks)
        expected = set(self.frame_indices.tolist())
        seen = set()
        for index, mask in masks:
            mask = _np(mask)
            index = int(index)
            if mask.dtype != bool or mask.shape != self.input_size:
                raise InputError(f"dynamic mask of frame {index}: expected "
                                 f"{list(self.input_size)} bool, got {mask.dtype} "
                                 f"{list(mask.shape)}")
            if index not in expected or index in seen:
                raise InputError(f"dynamic mask of frame {index}: not a frame of the result, or "
                                 "given twice")
            seen.add(index)
            yield index, mask
        if seen != expected:
            raise InputError(f"dynamic masks missing for {len(expected - seen)} frame(s), e.g. "
                             f"frame {min(expected - seen)}")


def write_pose_outputs(folder: str | Path, result: PoseResult) -> None:
    """Writes every pose-stage file of docs/formats.md into the existing ``folder`` (usually
    the temporary folder of an :class:`~wildpose.io.folders.OutputFolder`)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise MissingInputError(f"output folder {folder} does not exist")
    r = result
    kf = r.keyframe_indices
    write_tum(folder / "trajectory.tum", r.timestamps, r.c2w)
    save_npz(folder / "poses.npz", c2w=r.c2w, frame_indices=r.frame_indices,
             timestamps=r.timestamps, keyframe_indices=kf, intrinsics=r.intrinsics,
             intrinsics_input=r.intrinsics_input, image_size=np.array(r.image_size),
             input_size=np.array(r.input_size),
             **({} if r.intrinsics_std is None else {"intrinsics_input_std": np.asarray(r.intrinsics_std)}))
    save_npz(folder / "keyframes.npz", disps=r.keyframe_disps.astype(np.float32),
             keyframe_indices=kf, c2w=r.c2w[kf],
             intrinsics=resize_intrinsics(r.intrinsics, 1.0 / LOWRES_FACTOR))
    static = r.static_prob
    if not isinstance(static, DiskMaps):
        static = np.asarray(static, np.float32)  # no copy when float32 already
    save_npz(folder / "static_prob.npz", static_prob=static,
             frame_indices=r.frame_indices)
    save_npz(folder / "edges.npz", ii=r.edge_ii, jj=r.edge_jj,
             masks=r.edge_masks.astype(np.float16))
    (folder / "masks").mkdir(exist_ok=True)
    for index, mask in r.dynamic_masks():
        save_png(folder / "masks" / f"dynamic_{index:06d}.png", mask.astype(np.uint8) * 255)
    mask_kf = np.zeros(len(r.c2w), dtype=bool)
    mask_kf[kf] = True
    metric = (r.run_info or {}).get("depth_prior") is not None  # monocular: no true scale
    plot_trajectory(folder / "trajectory.png", r.c2w, keyframe_mask=mask_kf,
                    unit="m" if metric else "arbitrary scale")
    save_json(folder / "run.json", r.run_info)
    write_report(folder)


def read_pose_outputs(folder: str | Path) -> PoseResult:
    """Reads a pose-stage folder back; dynamic masks are read lazily from the PNGs."""
    folder = Path(folder)
    names = ("poses.npz", "keyframes.npz", "static_prob.npz", "edges.npz", "run.json")
    missing = [n for n in names if not (folder / n).is_file()]
    if missing:
        raise MissingInputError(f"pose folder {folder} lacks {', '.join(missing)}")
    try:
        with np.load(folder / "poses.npz") as p, np.load(folder / "keyframes.npz") as k, \
                np.load(folder / "static_prob.npz") as s, np.load(folder / "edges.npz") as e:
            poses = {n: p[n] for n in p.files}
            disps, static_prob = k["disps"], s["static_prob"]
            ii, jj, masks = e["ii"], e["jj"], e["masks"]
    except (ValueError, OSError, KeyError, EOFError, zipfile.BadZipFile) as exc:
        raise InputError(f"pose folder {folder}: a file is damaged or not a wp-pose output "
                         f"({type(exc).__name__}: {exc})") from None
    if not {"c2w", "frame_indices", "timestamps", "keyframe_indices"} <= poses.keys():
        raise InputError(f"pose folder {folder}: poses.npz lacks the arrays of docs/formats.md")
    try:
        run_info = json.loads((folder / "run.json").read_text())
    except json.JSONDecodeError as e:
        raise InputError(f"{folder / 'run.json'} is not valid JSON: {e}") from e

    def dynamic_masks():
        for index in poses["frame_indices"].tolist():
            path = folder / "masks" / f"dynamic_{index:06d}.png"
            png = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            if png is None:
                raise MissingInputError(f"cannot read dynamic mask {path}")
            yield index, png > 127

    return PoseResult(poses["c2w"], poses["frame_indices"], poses["timestamps"],
                      poses["keyframe_indices"], poses["intrinsics"], poses["intrinsics_input"],
                      tuple(poses["image_size"]), tuple(poses["input_size"]), disps,
                      static_prob, ii, jj, masks, dynamic_masks(), run_info)


def pose_preprocessor(pose: PoseResult) -> Preprocessor:
    """The pose stage's :class:`Preprocessor`, rebuilt from a folder read by
    :func:`read_pose_outputs` and checked against its working size and intrinsics; its
    ``to_input_resolution`` brings the folder's maps (and the depth stage's) onto the input
    frames' pixels.

    Raises:
        InputError: run.json's preprocessing does not reproduce the folder's intrinsics.
    """
    prep = pose.run_info.get("preprocessing", {})
    dist = prep.get("distortion")
    calib = Calibration(pose.intrinsics_input, None if dist is None else np.asarray(dist))
    resized = prep.get("resized_size")
    area = int(resized[0] * resized[1]) if resized else int(np.prod(pose.image_size))
    for multiple in (8, 16):
        pre = Preprocessor(calib, pose.input_size, target_area=area, multiple=multiple)
        if tuple(pre.working_size) == tuple(pose.image_size) and \
                np.allclose(pre.intrinsics, pose.intrinsics, rtol=1e-6, atol=1e-6):
            return pre
    raise InputError(f"cannot reproduce the pose stage's preprocessing (working size "
                     f"{pose.image_size}, intrinsics {pose.intrinsics.tolist()}) from run.json")


def _np(x) -> np.ndarray:
    if hasattr(x, "detach"):  # torch tensor, on any device
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def _expect(a, shape: tuple, name: str) -> None:
    if tuple(np.shape(a)) != tuple(shape):
        raise InputError(f"PoseResult.{name}: expected shape {list(shape)}, got "
                         f"{list(np.shape(a))}")


def _ints(a, name: str, n: int | None = None) -> np.ndarray:
    a = _np(a).reshape(-1)
    if a.size and a.dtype.kind not in "ui":
        if not np.array_equal(a, np.round(a)):
            raise InputError(f"PoseResult.{name}: expected integers")
    a = a.astype(np.int64)
    if n is not None:
        _expect(a, (n,), name)
    return a


def _check_poses(c2w, name: str) -> np.ndarray:
    c2w = _np(c2w).astype(np.float64)
    if c2w.ndim != 3 or c2w.shape[1:] != (4, 4):
        raise InputError(f"{name}: expected [N, 4, 4] poses, got {list(c2w.shape)}")
    if not np.isfinite(c2w).all():
        bad = int(np.flatnonzero(~np.isfinite(c2w).reshape(len(c2w), -1).all(1))[0])
        raise InputError(f"{name}: pose {bad} is not finite")
    R = c2w[:, :3, :3]
    err = np.abs(R.transpose(0, 2, 1) @ R - np.eye(3)).max(axis=(1, 2))
    err = np.maximum(err, np.abs(c2w[:, 3] - [0, 0, 0, 1]).max(axis=1))
    if len(c2w) and err.max() > 1e-5:
        raise InputError(f"{name}: pose {int(err.argmax())} is not rigid (rotation not "
                         "orthonormal or last row not 0 0 0 1)")
    if len(c2w) and (np.linalg.det(R) < 0).any():
        raise InputError(f"{name}: pose {int(np.argmax(np.linalg.det(R) < 0))} is a reflection")
    return c2w


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, set)):
        return [_jsonable(v) for v in obj]
    if hasattr(obj, "__dataclass_fields__"):
        return {f.name: _jsonable(getattr(obj, f.name)) for f in fields(obj)}
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, (np.ndarray, np.generic)) or hasattr(obj, "detach"):
        return _jsonable(_np(obj).tolist())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj
