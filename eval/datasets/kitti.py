"""KITTI odometry (Geiger et al. 2012), as distributed: ``sequences/<NN>/image_0/*.png``
(grayscale left; ``image_1`` right, ``image_2/3`` colour), ``sequences/<NN>/calib.txt``
(``P0: ...`` 3x4 projection matrices), optional ``times.txt``, and ``poses/<NN>.txt`` (3x4
camera-0-to-world per line). Also the flattened layout ``<seq>/image_l/``, ``<seq>/poses.txt``,
``<seq>/calib.txt`` with unlabelled P rows (as in ``shared/data/kitti-06-first51``).

Grayscale frames come out as 3-channel RGB. Ground truth is for camera 0; for another
camera it is shifted by that camera's rectified baseline.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from eval.datasets.base import MissingSequenceError, Sequence, image_size_of
from eval.io import read_matrix_rows
from wildpose.errors import InputError, MissingInputError

FPS = 10.0
_CAMERA_DIRS = (("image_0", 0), ("image_l", 0), ("image_2", 2), ("image_1", 1), ("image_r", 1), ("image_3", 3))


def read_calib(path: Path) -> list[np.ndarray]:
    """Projection matrices ``P0..P3`` (``[3, 4]`` each) of a KITTI ``calib.txt``."""
    if not Path(path).is_file():
        raise MissingInputError(f"file not found: {path}")
    mats = []
    for lineno, line in enumerate(Path(path).read_text().splitlines(), 1):
        key, sep, rest = line.partition(":")
        values = rest if sep else key
        if sep and not key.strip().startswith("P"):
            continue
        parts = values.split()
        if not parts:
            continue
        if len(parts) != 12:
            raise InputError(f"{path}:{lineno}: expected 12 numbers in a projection matrix, got {len(parts)}")
        mats.append(np.array([float(v) for v in parts]).reshape(3, 4))
    if not mats:
        raise InputError(f"{path}: no projection matrices")
    return mats


def _seq_dir(root: Path, sequence: str) -> Path:
    root = Path(root)
    for cand in (root / sequence, root / "sequences" / sequence, root):
        if (cand / "calib.txt").is_file():
            return cand
    raise MissingSequenceError(f"KITTI: no calib.txt for sequence {sequence!r} under {root}")


def load(root: Path, sequence: str, *, camera: int | None = None) -> Sequence:
    """Load a KITTI odometry sequence; ``camera`` picks image_<camera> (default: left grayscale)."""
    folder = _seq_dir(root, sequence)
    choice = [(d, c) for d, c in _CAMERA_DIRS if (folder / d).is_dir() and camera in (None, c)]
    if not choice:
        raise MissingInputError(f"KITTI: no image folder for camera {camera} in {folder}")
    img_dir, cam = choice[0]
    frames = sorted((folder / img_dir).glob("*.png"))
    if not frames:
        raise MissingInputError(f"KITTI: no .png images in {folder / img_dir}")
    p = read_calib(folder / "calib.txt")
    if cam >= len(p):
        raise InputError(f"{folder / 'calib.txt'}: no P{cam} for {img_dir}")
    k = p[cam][:, :3]
    # Camera `cam` sits at -K^-1 p4 in camera-0 coordinates (rectified rig, same rotation).
    offset = np.eye(4)
    offset[:3, 3] = -np.linalg.solve(k, p[cam][:, 3])
    pose_file = next((f for f in (folder / "poses.txt", folder.parent.parent / "poses" / f"{folder.name}.txt")
                      if f.is_file()), None)
    if pose_file is None:
        gt = np.full((len(frames), 4, 4), np.nan)
    else:
        gt = read_matrix_rows(pose_file, 3)
        if len(gt) < len(frames):
            raise InputError(f"{pose_file}: {len(gt)} poses for {len(frames)} images in {folder / img_dir}")
        gt = gt[: len(frames)] @ offset
    times = folder / "times.txt"
    t = np.loadtxt(times, ndmin=1)[: len(frames)] if times.is_file() else np.arange(len(frames)) / FPS
    if len(t) != len(frames):
        raise InputError(f"{times}: {len(t)} timestamps for {len(frames)} images")
    return Sequence(
        name=folder.name, dataset="kitti", frame_paths=frames, timestamps=t,
        intrinsics=np.array([k[0, 0], k[1, 1], k[0, 2], k[1, 2]]),
        image_size=image_size_of(frames[0]), gt_c2w=gt,
        meta={"folder": str(folder), "camera": cam, "pose_file": str(pose_file) if pose_file else None},
    )


def list_sequences(root: Path) -> list[str]:
    root = Path(root)
    if not root.is_dir():
        raise MissingInputError(f"dataset root not found: {root}")
    base = root / "sequences" if (root / "sequences").is_dir() else root
    return sorted(p.name for p in base.iterdir() if (p / "calib.txt").is_file()
                  and any((p / d).is_dir() for d, _ in _CAMERA_DIRS))
