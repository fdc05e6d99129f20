"""MPI Sintel (Butler et al. 2012), as distributed (complete + depth training sets):
``training/final/<seq>/frame_0001.png`` (or ``clean``), ``training/camdata_left/<seq>/frame_0001.cam``
and ``training/depth/<seq>/frame_0001.dpt``.

``.cam``: float32 tag 202021.25, then the 3x3 intrinsic matrix and the 3x4 world-to-camera
extrinsic matrix, both float64 row-major. ``.dpt``: float32 tag, int32 width, int32 height,
then ``H*W`` float32 depths (metres-like scene units, row-major).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from eval.datasets.base import MissingSequenceError, Sequence, image_size_of
from wildpose.errors import InputError, MissingInputError

TAG = 202021.25
FPS = 24.0


def _open_tagged(path: Path) -> bytes:
    path = Path(path)
    if not path.is_file():
        raise MissingInputError(f"file not found: {path}")
    data = path.read_bytes()
    if len(data) < 4 or not np.isclose(np.frombuffer(data[:4], "<f4")[0], TAG):
        raise InputError(f"{path}: not a Sintel file (bad tag; expected float32 {TAG})")
    return data


def read_cam(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """A Sintel ``.cam`` file -> ``K [3, 3]``, ``w2c [4, 4]`` float64."""
    data = _open_tagged(path)
    if len(data) < 4 + 8 * 21:
        raise InputError(f"{path}: truncated camera file ({len(data)} bytes, need {4 + 8 * 21})")
    k = np.frombuffer(data, "<f8", 9, 4).reshape(3, 3).copy()
    w2c = np.eye(4)
    w2c[:3] = np.frombuffer(data, "<f8", 12, 4 + 72).reshape(3, 4)
    return k, w2c


def read_dpt(path: Path) -> np.ndarray:
    """A Sintel ``.dpt`` depth file -> ``[H, W]`` float32."""
    data = _open_tagged(path)
    w, h = (int(v) for v in np.frombuffer(data, "<i4", 2, 4))
    if w <= 0 or h <= 0 or len(data) != 12 + 4 * w * h:
        raise InputError(f"{path}: bad size header ({w}x{h}) for {len(data)} bytes")
    return np.frombuffer(data, "<f4", w * h, 12).reshape(h, w).copy()


def _training_dir(root: Path) -> Path:
    root = Path(root)
    for cand in (root / "training", root):
        if (cand / "camdata_left").is_dir():
            return cand
    raise MissingInputError(f"Sintel: no camdata_left/ folder in {root} or {root / 'training'}")


def load(root: Path, sequence: str, *, render_pass: str = "final") -> Sequence:
    """Load one Sintel sequence with per-frame cameras; ``render_pass`` is ``final`` or ``clean``."""
    tr = _training_dir(root)
    cam_dir, img_dir, depth_dir = tr / "camdata_left" / sequence, tr / render_pass / sequence, tr / "depth" / sequence
    if not cam_dir.is_dir():
        raise MissingSequenceError(f"Sintel: sequence {sequence!r} not found ({cam_dir} is missing)")
    cams = sorted(cam_dir.glob("frame_*.cam"))
    if not cams:
        raise MissingInputError(f"Sintel: no frame_*.cam files in {cam_dir}")
    frames = [img_dir / f"{c.stem}.png" for c in cams]
    missing = [f for f in frames if not f.is_file()]
    if missing:
        raise MissingInputError(f"Sintel: {len(missing)} images missing, e.g. {missing[0]}")
    ks, w2c = zip(*(read_cam(c) for c in cams))
    intr = np.array([[k[0, 0], k[1, 1], k[0, 2], k[1, 2]] for k in ks])
    depth_paths = [depth_dir / f"{c.stem}.dpt" for c in cams] if depth_dir.is_dir() else None
    return Sequence(
        name=sequence, dataset="sintel", frame_paths=frames,
        timestamps=np.arange(len(cams)) / FPS, intrinsics=intr[0],
        image_size=image_size_of(frames[0]), gt_c2w=np.linalg.inv(np.stack(w2c)),
        depth_paths=depth_paths, depth_reader=read_dpt if depth_paths else None,
        meta={"per_frame_intrinsics": intr, "render_pass": render_pass, "fps": FPS},
    )


def list_sequences(root: Path) -> list[str]:
    tr = _training_dir(root)
    return sorted(p.name for p in (tr / "camdata_left").iterdir() if p.is_dir())
