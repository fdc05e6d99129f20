"""Microsoft 7-Scenes (Shotton et al. 2013), as distributed: ``<scene>/seq-NN/`` with
``frame-000000.color.png``, ``frame-000000.depth.png`` (uint16 millimetres, 65535 = invalid)
and ``frame-000000.pose.txt`` (4x4 camera-to-world). 640x480, 30 Hz.

The dataset publishes one pinhole model (fx = fy = 585, principal point at the centre) and
no distortion; its depth is from a separate sensor and not registered to the colour image.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from eval.datasets.base import MissingSequenceError, Sequence, image_size_of, png_depth_reader
from eval.io import read_numeric_rows
from wildpose.errors import InputError, MissingInputError

INTRINSICS = (585.0, 585.0, 320.0, 240.0)
DEPTH_SCALE = 1000.0
INVALID_DEPTH = 65535
FPS = 30.0


def _folder(root: Path, sequence: str) -> Path:
    """``chess`` -> ``chess/seq-01``; ``chess/seq-03`` as is; ``kitchen`` -> ``redkitchen``."""
    root = Path(root)
    if not root.is_dir():
        raise MissingInputError(f"dataset root not found: {root}")
    scene, _, seq = sequence.strip("/").partition("/")
    scene = "redkitchen" if scene == "kitchen" else scene
    folder = root / scene / (seq or "seq-01")
    if not folder.is_dir():
        raise MissingSequenceError(f"7-Scenes sequence folder not found: {folder}")
    return folder


def load(root: Path, sequence: str) -> Sequence:
    folder = _folder(root, sequence)
    frames = sorted(folder.glob("frame-*.color.png"))
    if not frames:
        raise MissingInputError(f"7-Scenes: no frame-*.color.png in {folder}")
    stems = [f.name[: -len(".color.png")] for f in frames]
    poses = []
    for s in stems:
        m = read_numeric_rows(folder / f"{s}.pose.txt", 4)
        if m.shape != (4, 4):
            raise InputError(f"{folder / f'{s}.pose.txt'}: expected a 4x4 matrix, got {m.shape}")
        poses.append(m)
    gt = np.stack(poses)
    gt[~np.isfinite(gt).all(axis=(1, 2))] = np.nan
    return Sequence(
        name=f"{folder.parent.name}/{folder.name}", dataset="7scenes", frame_paths=frames,
        timestamps=np.arange(len(frames)) / FPS, intrinsics=np.array(INTRINSICS),
        image_size=image_size_of(frames[0]), gt_c2w=gt,
        depth_paths=[folder / f"{s}.depth.png" for s in stems],
        depth_reader=png_depth_reader(DEPTH_SCALE, invalid=INVALID_DEPTH), depth_scale=DEPTH_SCALE,
        meta={"folder": str(folder), "fps": FPS},
    )


def list_sequences(root: Path) -> list[str]:
    root = Path(root)
    if not root.is_dir():
        raise MissingInputError(f"dataset root not found: {root}")
    return sorted(f"{s.parent.name}/{s.name}" for s in root.glob("*/seq-*")
                  if any(s.glob("frame-*.color.png")))
