"""File formats the benchmarks read and write.

- TUM trajectories: one line per pose, ``timestamp tx ty tz qx qy qz qw``, camera-to-world
  (OpenCV camera axes), ``#`` comments allowed.
- Prediction folders written by ``wildpose.pipeline.run_pose`` / ``videodepth.pipeline.run_depth``
  (``trajectory.tum``, ``poses.npz``, ``depth.npz``, ``masks/dynamic_{i:06d}.png``).
- Atomic writers: every file is written to a temporary sibling and renamed, so a crash never
  leaves a half-written report.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from wildpose.errors import InputError, MissingInputError
from wildpose.io.atomic import atomic_write_bytes, atomic_write_text
from wildpose.io.outputs import read_tum as read_tum_file
from wildpose.io.outputs import write_tum

__all__ = [
    "Prediction",
    "atomic_write_bytes",
    "atomic_write_text",
    "c2w_to_tum",
    "nearest_rotation",
    "read_matrix_rows",
    "read_numeric_rows",
    "read_prediction",
    "read_tum",
    "write_tum",
]


def nearest_rotation(m: np.ndarray) -> np.ndarray:
    """Closest rotation (Frobenius norm) to each 3x3 matrix, by SVD polar decomposition.

    Args:
        m: ``[..., 3, 3]`` matrices (e.g. a rotation times a scale).
    Returns:
        ``[..., 3, 3]`` proper rotations (det = +1).
    """
    u, _, vt = np.linalg.svd(m)
    d = np.sign(np.linalg.det(u @ vt))
    u = u.copy()
    u[..., :, 2] *= d[..., None]
    return u @ vt


def c2w_to_tum(c2w: np.ndarray) -> np.ndarray:
    """``[N, 4, 4]`` poses -> ``[N, 7]`` (tx, ty, tz, qx, qy, qz, qw), qw >= 0."""
    c2w = np.asarray(c2w, dtype=np.float64).reshape(-1, 4, 4)
    q = Rotation.from_matrix(nearest_rotation(c2w[:, :3, :3])).as_quat()
    q *= np.where(q[:, 3:4] < 0, -1.0, 1.0)
    return np.concatenate([c2w[:, :3, 3], q], axis=1)


def read_numeric_rows(path: Path, ncols: int | tuple[int, ...]) -> np.ndarray:
    """Whitespace/comma separated numbers, ``#`` comments and blank lines skipped."""
    path = Path(path)
    if not path.is_file():
        raise MissingInputError(f"file not found: {path}")
    allowed = (ncols,) if isinstance(ncols, int) else ncols
    rows = []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        line = line.split("#", 1)[0].replace(",", " ").strip()
        if not line:
            continue
        parts = line.split()
        if len(parts) not in allowed:
            raise InputError(f"{path}:{lineno}: expected {' or '.join(map(str, allowed))} "
                             f"numbers, got {len(parts)}")
        try:
            rows.append([float(p) for p in parts])
        except ValueError as e:
            raise InputError(f"{path}:{lineno}: not a number ({e})") from None
    if not rows:
        raise InputError(f"{path}: no data lines")
    return np.asarray(rows, dtype=np.float64)


def read_matrix_rows(path: Path, rows_per_pose: int) -> np.ndarray:
    """Pose files with one flattened row-major matrix per line (KITTI 3x4, DeepVideoMVS 4x4).

    Returns ``[N, 4, 4]`` float64; non-finite entries (ScanNet's ``-inf``) give NaN poses.
    """
    data = read_numeric_rows(path, 4 * rows_per_pose)
    out = np.tile(np.eye(4), (len(data), 1, 1))
    out[:, :rows_per_pose, :] = data.reshape(-1, rows_per_pose, 4)
    out[~np.isfinite(out).all(axis=(1, 2))] = np.nan
    return out


def read_tum(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory whose timestamps must increase (a prediction).

    Returns:
        timestamps ``[N]`` float64 seconds, c2w ``[N, 4, 4]`` float64.
    """
    t, c2w = read_tum_file(path)
    if not len(t):
        raise InputError(f"{path}: no data lines")
    if np.any(np.diff(t) <= 0):
        bad = int(np.argmax(np.diff(t) <= 0))
        raise InputError(f"{path}: timestamps must increase (entry {bad + 2}: {t[bad + 1]!r} "
                         f"after {t[bad]!r})")
    return t, c2w


@dataclass
class Prediction:
    """A pipeline output folder, read back for evaluation.

    Attributes:
        folder: the folder.
        c2w: ``[N, 4, 4]`` float64 camera-to-world poses.
        timestamps: ``[N]`` float64 seconds.
        frame_indices: ``[N]`` int, index of each pose in the frame list given to the pipeline
            (None when only ``trajectory.tum`` exists).
        keyframe_indices: ``[K]`` int positions (in ``0..N-1``) of the keyframe poses, or None.
        depth: ``[M, H, W]`` float32 metres, or None when ``depth.npz`` is absent.
        depth_frame_indices: ``[M]`` int frame indices of the depth maps, or None.
    """

    folder: Path
    c2w: np.ndarray
    timestamps: np.ndarray
    frame_indices: np.ndarray | None = None
    keyframe_indices: np.ndarray | None = None
    depth: np.ndarray | None = None
    depth_frame_indices: np.ndarray | None = None

    def mask_path(self, frame_index: int) -> Path:
        """Path of the dynamic mask (255 = moving) of input frame ``frame_index``."""
        return self.folder / "masks" / f"dynamic_{frame_index:06d}.png"


def _npz_key(data, key: str, path: Path) -> np.ndarray:
    if key not in data.files:
        raise InputError(f"{path}: missing key {key!r} (has {sorted(data.files)})")
    return data[key]


def read_prediction(folder: Path, *, need_depth: bool = False) -> Prediction:
    """Read a prediction folder (``poses.npz`` preferred, else ``trajectory.tum``).

    Raises:
        MissingInputError: the folder, or every pose file (or ``depth.npz`` when
            ``need_depth``), is missing.
        InputError: array lengths disagree inside the folder.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise MissingInputError(f"prediction folder not found: {folder}")
    npz, tum = folder / "poses.npz", folder / "trajectory.tum"
    if npz.is_file():
        with np.load(npz) as d:
            c2w = _npz_key(d, "c2w", npz).astype(np.float64)
            ts = _npz_key(d, "timestamps", npz).astype(np.float64)
            fi = d["frame_indices"].astype(np.int64) if "frame_indices" in d.files else None
            kf = d["keyframe_indices"].astype(np.int64) if "keyframe_indices" in d.files else None
        if c2w.ndim != 3 or c2w.shape[1:] != (4, 4):
            raise InputError(f"{npz}: c2w has shape {c2w.shape}, expected [N, 4, 4]")
        if len(ts) != len(c2w) or (fi is not None and len(fi) != len(c2w)):
            raise InputError(f"{npz}: {len(c2w)} poses but {len(ts)} timestamps"
                             + ("" if fi is None else f" and {len(fi)} frame_indices"))
    elif tum.is_file():
        ts, c2w = read_tum(tum)
        fi = kf = None
    else:
        raise MissingInputError(f"{folder}: neither poses.npz nor trajectory.tum found")
    pred = Prediction(folder, c2w, ts, fi, kf)
    dpath = folder / "depth.npz"
    if dpath.is_file():
        with np.load(dpath) as d:
            pred.depth = _npz_key(d, "depth", dpath).astype(np.float32, copy=False)
            pred.depth_frame_indices = _npz_key(d, "frame_indices", dpath).astype(np.int64)
        if pred.depth.ndim != 3 or len(pred.depth) != len(pred.depth_frame_indices):
            raise InputError(f"{dpath}: depth {pred.depth.shape} and frame_indices "
                             f"{pred.depth_frame_indices.shape} disagree (expected [N,H,W], [N])")
    elif need_depth:
        raise MissingInputError(f"{folder}: depth.npz not found")
    return pred
