"""The DeepVideoMVS sample layout (used by ``shared/data/hololens-000``): ``rgb/NNNNN.{jpg,png}``,
``depth/NNNNN.png`` (uint16 millimetres, 0 = missing), ``poses.txt`` (one row-major 4x4
camera-to-world matrix per line, in frame order) and ``K.txt`` (3x3 pinhole, no distortion).
Frame index = file order; timestamps are index / fps.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from eval.datasets.base import MissingSequenceError, Sequence, image_size_of, png_depth_reader
from eval.io import read_matrix_rows, read_numeric_rows
from wildpose.errors import InputError, MissingInputError

DEPTH_SCALE = 1000.0
FPS = 30.0


def _is_seq(p: Path) -> bool:
    return (p / "rgb").is_dir() and (p / "poses.txt").is_file() and (p / "K.txt").is_file()


def load(root: Path, sequence: str, *, fps: float = FPS) -> Sequence:
    root = Path(root)
    folder = root if root.name == sequence and _is_seq(root) else root / sequence
    if not folder.is_dir():
        raise MissingSequenceError(f"sequence folder not found: {folder}")
    frames = sorted(p for p in (folder / "rgb").iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png"))
    if not frames:
        raise MissingInputError(f"no images in {folder / 'rgb'}")
    gt = read_matrix_rows(folder / "poses.txt", 4)
    if len(gt) != len(frames):
        raise InputError(f"{folder / 'poses.txt'}: {len(gt)} poses for {len(frames)} images in "
                         f"{folder / 'rgb'}")
    k = read_numeric_rows(folder / "K.txt", 3)
    if k.shape != (3, 3):
        raise InputError(f"{folder / 'K.txt'}: expected a 3x3 matrix, got {k.shape}")
    depth_dir = folder / "depth"
    depth_paths = None
    if depth_dir.is_dir():
        depth_paths = [depth_dir / f"{f.stem}.png" for f in frames]
        depth_paths = [p if p.is_file() else None for p in depth_paths]
    return Sequence(
        name=folder.name, dataset="deepvideomvs", frame_paths=frames,
        timestamps=np.arange(len(frames)) / fps, intrinsics=np.array([k[0, 0], k[1, 1], k[0, 2], k[1, 2]]),
        image_size=image_size_of(frames[0]), gt_c2w=gt, depth_paths=depth_paths,
        depth_reader=png_depth_reader(DEPTH_SCALE) if depth_paths else None,
        depth_scale=DEPTH_SCALE if depth_paths else None, meta={"folder": str(folder), "fps": fps},
    )


def list_sequences(root: Path) -> list[str]:
    root = Path(root)
    if not root.is_dir():
        raise MissingInputError(f"dataset root not found: {root}")
    return sorted(p.name for p in root.iterdir() if _is_seq(p))
