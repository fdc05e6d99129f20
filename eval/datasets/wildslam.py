"""Wild-SLAM MoCap (Zheng et al., WildGS-SLAM 2025), as released: ``Mocap/scene1/<seq>/`` and
``Mocap/scene2/<seq>/`` (ANYmal1/2), each in the TUM layout (``rgb.txt``, ``groundtruth.txt``,
optional ``depth.txt`` with 5000 / m PNGs), 1280x720 images.

The release ships no calibration file; the intrinsics below are the ones its authors'
configs use (fx, fy per sequence; cx, cy and distortion shared).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from eval.datasets.base import MissingSequenceError, Sequence, load_tum_layout
from wildpose.errors import InputError, MissingInputError

CX, CY = 643.1209716796875, 365.55963134765625
DISTORTION = (-0.0550149604678154, 0.06560786068439484, -0.0005061274860054255,
              0.0004771310486830771, -0.021717390045523643)
FOCALS = {
    "ANYmal1": (647.7445068359375, 646.9425659179688),
    "ANYmal2": (647.7445068359375, 646.9425659179688),
    "ball": (647.2167358398438, 646.4154663085938),
    "crowd": (647.2167358398438, 646.4154663085938),
    "person_tracking": (647.5684814453125, 646.766845703125),
    "racket": (647.3926391601562, 646.5911254882812),
    "stones": (647.7445068359375, 646.9425659179688),
    "table_tracking1": (647.9204711914062, 647.1183471679688),
    "table_tracking2": (647.5684814453125, 646.766845703125),
    "umbrella": (647.7445068359375, 646.9425659179688),
}
DEPTH_SCALE = 5000.0
MAX_GAP = 0.08  # seconds, the association gap of the dataset authors' loader


def _find(root: Path, name: str) -> Path:
    root = Path(root)
    if not root.is_dir():
        raise MissingInputError(f"dataset root not found: {root}")
    if root.name == name and (root / "rgb.txt").is_file():
        return root
    for cand in (root / name, root / "scene1" / name, root / "scene2" / name,
                 root / "Mocap" / "scene1" / name, root / "Mocap" / "scene2" / name):
        if cand.is_dir():
            return cand
    raise MissingSequenceError(f"Wild-SLAM sequence {name!r} not found under {root} "
                            "(looked in ., scene1/, scene2/, Mocap/scene{1,2}/)")


def load(root: Path, sequence: str, *, max_gap: float = MAX_GAP,
         intrinsics: np.ndarray | None = None) -> Sequence:
    """Load one Wild-SLAM MoCap sequence; ``intrinsics`` overrides the built-in calibration."""
    folder = _find(root, sequence)
    if intrinsics is None:
        if folder.name not in FOCALS:
            raise InputError(f"no built-in calibration for Wild-SLAM sequence {folder.name!r}; "
                             f"pass intrinsics= (known: {sorted(FOCALS)})")
        intrinsics = np.array([*FOCALS[folder.name], CX, CY])
    return load_tum_layout(folder, dataset="wildslam", intrinsics=intrinsics,
                           distortion=np.array(DISTORTION), depth_scale=DEPTH_SCALE, max_gap=max_gap)


def list_sequences(root: Path) -> list[str]:
    root = Path(root)
    if not root.is_dir():
        raise MissingInputError(f"dataset root not found: {root}")
    found = set()
    for base in (root, root / "scene1", root / "scene2", root / "Mocap" / "scene1", root / "Mocap" / "scene2"):
        if base.is_dir():
            found.update(p.name for p in base.iterdir()
                         if (p / "rgb.txt").is_file() and (p / "groundtruth.txt").is_file())
    return sorted(found)
