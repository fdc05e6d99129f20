"""ScanNet (Dai et al. 2017), as exported by its ``SensReader``: ``<scene>/color/<i>.jpg``
(1296x968), ``<scene>/depth/<i>.png`` (uint16 mm, 640x480), ``<scene>/pose/<i>.txt`` (4x4
camera-to-world, ``-inf`` where tracking failed) and ``<scene>/intrinsic/intrinsic_color.txt``
(``intrinsic_depth.txt``) 4x4 matrices. 30 Hz.

``depth(i)`` is at the depth sensor's resolution; its intrinsics are ``meta['depth_intrinsics']``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from eval.datasets.base import MissingSequenceError, Sequence, image_size_of, png_depth_reader
from eval.io import read_numeric_rows
from wildpose.errors import InputError, MissingInputError

DEPTH_SCALE = 1000.0
FPS = 30.0


def _k4(path: Path) -> np.ndarray:
    m = read_numeric_rows(path, (3, 4))
    if m.shape not in ((3, 3), (4, 4), (3, 4)):
        raise InputError(f"{path}: expected a 3x3 or 4x4 intrinsic matrix, got {m.shape}")
    return np.array([m[0, 0], m[1, 1], m[0, 2], m[1, 2]])


def _numbered(folder: Path, ext: str) -> list[Path]:
    files = [p for p in folder.glob(f"*{ext}") if p.stem.isdigit()]
    return sorted(files, key=lambda p: int(p.stem))


def load(root: Path, sequence: str) -> Sequence:
    root = Path(root)
    folder = root if root.name == sequence else root / sequence
    if not folder.is_dir():
        raise MissingSequenceError(f"ScanNet scene folder not found: {folder}")
    frames = _numbered(folder / "color", ".jpg")
    if not frames:
        raise MissingInputError(f"ScanNet: no numbered .jpg files in {folder / 'color'}")
    poses = []
    for f in frames:
        m = read_numeric_rows(folder / "pose" / f"{f.stem}.txt", 4)
        poses.append(m if m.shape == (4, 4) and np.isfinite(m).all() else np.full((4, 4), np.nan))
    depth_dir = folder / "depth"
    meta = {"folder": str(folder), "fps": FPS}
    if (folder / "intrinsic" / "intrinsic_depth.txt").is_file():
        meta["depth_intrinsics"] = _k4(folder / "intrinsic" / "intrinsic_depth.txt")
    return Sequence(
        name=folder.name, dataset="scannet", frame_paths=frames,
        timestamps=np.array([int(f.stem) for f in frames]) / FPS,
        intrinsics=_k4(folder / "intrinsic" / "intrinsic_color.txt"),
        image_size=image_size_of(frames[0]), gt_c2w=np.stack(poses),
        depth_paths=[depth_dir / f"{f.stem}.png" for f in frames] if depth_dir.is_dir() else None,
        depth_reader=png_depth_reader(DEPTH_SCALE) if depth_dir.is_dir() else None,
        depth_scale=DEPTH_SCALE if depth_dir.is_dir() else None, meta=meta,
    )


def list_sequences(root: Path) -> list[str]:
    root = Path(root)
    if not root.is_dir():
        raise MissingInputError(f"dataset root not found: {root}")
    return sorted(p.name for p in root.iterdir() if (p / "color").is_dir() and (p / "pose").is_dir())
