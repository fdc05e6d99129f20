"""TUM RGB-D (Sturm et al. 2012), as distributed: ``rgbd_dataset_freiburgK_<name>/`` with
``rgb.txt``, ``depth.txt``, ``groundtruth.txt``, ``rgb/``, ``depth/`` (16-bit PNG, 5000 / m).

Intrinsics and distortion per camera (freiburg1/2/3) are the dataset's published
calibration; freiburg3 images are already undistorted. A folder that holds its own
``intrinsics.txt`` (``fx fy cx cy``, as ``wp-synth`` writes) is read with that instead, so a
generated sequence named like a TUM one can be evaluated at its own resolution.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from eval.datasets.base import MissingSequenceError, Sequence, load_tum_layout
from wildpose.errors import InputError, MissingInputError
from wildpose.io.intrinsics import parse_intrinsics

# (fx, fy, cx, cy), (k1, k2, p1, p2, k3) of the colour camera, from the TUM RGB-D website.
CAMERAS = {
    1: ((517.3, 516.5, 318.6, 255.3), (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)),
    2: ((520.9, 521.0, 325.1, 249.7), (0.2312, -0.7849, -0.0033, -0.0001, 0.9172)),
    3: ((535.4, 539.2, 320.1, 247.6), None),
}
DEPTH_SCALE = 5000.0
MAX_GAP = 0.02  # seconds; the TUM benchmark tools' default association gap

# Short names used in the paper's tables (f3/ws ...).
_SHORT = {"ws": "walking_static", "wx": "walking_xyz", "wr": "walking_rpy",
          "whs": "walking_halfsphere", "ss": "sitting_static", "sx": "sitting_xyz",
          "sr": "sitting_rpy", "shs": "sitting_halfsphere"}


def canonical_name(sequence: str) -> str:
    """``f3/ws``, ``fr3/walking_static``, ``freiburg3_walking_static`` ->
    ``rgbd_dataset_freiburg3_walking_static``."""
    s = sequence.strip().strip("/")
    if s.startswith("rgbd_dataset_"):
        return s
    m = re.fullmatch(r"(?:f|fr|freiburg)([123])[/_](.+)", s)
    if m is None:
        raise InputError(f"TUM sequence name {sequence!r} not understood; use e.g. "
                         "'rgbd_dataset_freiburg3_walking_xyz', 'fr3/walking_xyz' or 'f3/wx'")
    return f"rgbd_dataset_freiburg{m.group(1)}_{_SHORT.get(m.group(2), m.group(2))}"


def camera_of(name: str) -> int:
    m = re.search(r"freiburg([123])", name)
    if m is None:
        raise InputError(f"cannot tell the TUM camera (freiburg1/2/3) from the folder name {name!r}")
    return int(m.group(1))


def _is_tum_folder(p: Path) -> bool:
    return p.is_dir() and (p / "rgb.txt").is_file() and (p / "groundtruth.txt").is_file()


def find_folder(root: Path, name: str) -> Path:
    """``root/name``, or ``root`` itself when it is that sequence."""
    root = Path(root)
    if root.name == name and _is_tum_folder(root):
        return root
    if not root.is_dir():
        raise MissingInputError(f"dataset root not found: {root}")
    folder = root / name
    if not folder.is_dir():
        raise MissingSequenceError(f"sequence folder not found: {folder}")
    return folder


def load(root: Path, sequence: str, *, max_gap: float = MAX_GAP) -> Sequence:
    """Load one TUM RGB-D sequence (see module docstring)."""
    name = canonical_name(sequence)
    folder = find_folder(root, name)
    intr, dist = CAMERAS[camera_of(name)]
    if (folder / "intrinsics.txt").is_file():
        own = parse_intrinsics(file=folder / "intrinsics.txt")
        intr, dist = own.intrinsics, own.distortion
    return load_tum_layout(folder, dataset="tum", intrinsics=np.array(intr),
                           distortion=None if dist is None else np.array(dist),
                           depth_scale=DEPTH_SCALE, max_gap=max_gap)


def list_sequences(root: Path, prefix: str = "rgbd_dataset_freiburg") -> list[str]:
    """The TUM-layout sequence folders under ``root`` whose names start with ``prefix``."""
    root = Path(root)
    if not root.is_dir():
        raise MissingInputError(f"dataset root not found: {root}")
    return sorted(p.name for p in root.iterdir() if p.name.startswith(prefix) and _is_tum_folder(p))
