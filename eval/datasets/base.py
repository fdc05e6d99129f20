"""The sequence interface every benchmark loader returns, and readers shared by loaders.

A :class:`Sequence` holds paths and small arrays only; images and depth maps are read when
asked for (``frames()``, ``depth(i)``), so hour-long videos cost no memory up front.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from eval.io import read_tum_file
from eval.metrics.trajectory import associate
from wildpose.errors import InputError, MissingInputError

__all__ = ["Sequence", "MissingSequenceError", "attach_masks", "load_tum_layout",
           "png_depth_reader", "read_rgb", "read_tum_list"]

DepthReader = Callable[[Path], np.ndarray]


class MissingSequenceError(MissingInputError):
    """The sequence's own folder is not under the dataset root (a partial download), as
    opposed to a file missing inside a sequence that is there (a damaged one)."""


def read_rgb(path: Path) -> np.ndarray:
    """Read an image file as ``[H, W, 3]`` uint8 RGB (grayscale is replicated to 3 channels)."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        if not Path(path).is_file():
            raise MissingInputError(f"image not found: {path}")
        raise InputError(f"cannot decode image: {path}")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def png_depth_reader(scale: float, invalid: int | None = None) -> DepthReader:
    """A reader of 16-bit depth PNGs: ``value / scale`` metres, 0 (and ``invalid``) = missing."""

    def read(path: Path) -> np.ndarray:
        raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if raw is None:
            if not Path(path).is_file():
                raise MissingInputError(f"depth image not found: {path}")
            raise InputError(f"cannot decode depth image: {path}")
        if raw.ndim != 2 or raw.dtype != np.uint16:
            raise InputError(f"{path}: expected a single-channel 16-bit depth PNG, got "
                             f"{raw.dtype} {raw.shape}")
        depth = raw.astype(np.float32) / np.float32(scale)
        if invalid is not None:
            depth[raw == invalid] = 0.0
        return depth

    return read


@dataclass
class Sequence:
    """One benchmark sequence.

    Attributes:
        name: sequence id as on disk (e.g. ``rgbd_bonn_balloon``).
        dataset: loader name (e.g. ``bonn``).
        frame_paths: ``N`` image files in temporal order.
        timestamps: ``[N]`` float64 seconds (index / fps where the dataset has none).
        intrinsics: ``[4]`` (fx, fy, cx, cy) of the images as stored.
        image_size: ``(H, W)`` of the images.
        gt_c2w: ``[N, 4, 4]`` float64 ground-truth camera-to-world poses (OpenCV axes);
            rows are NaN where a frame has no ground truth.
        distortion: OpenCV ``(k1, k2, p1, p2, k3)`` of the images, or None.
        depth_paths: ``N`` ground-truth depth files (None entries = no depth for that frame),
            or None when the dataset has no depth.
        depth_reader: reads one depth file to float32 metres.
        depth_scale: stored depth units per metre (e.g. 5000 for TUM PNGs), for reference.
        mask_paths: ``N`` ground-truth motion masks (nonzero = moving) or None.
        meta: dataset-specific facts (files read, frame rate, per-frame intrinsics, ...).
    """

    name: str
    dataset: str
    frame_paths: list[Path]
    timestamps: np.ndarray
    intrinsics: np.ndarray
    image_size: tuple[int, int]
    gt_c2w: np.ndarray
    distortion: np.ndarray | None = None
    depth_paths: list[Path | None] | None = None
    depth_reader: DepthReader | None = None
    depth_scale: float | None = None
    mask_paths: list[Path | None] | None = None
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        n = len(self.frame_paths)
        if n == 0:
            raise InputError(f"sequence {self.name!r} ({self.dataset}) has no frames")
        self.timestamps = np.asarray(self.timestamps, dtype=np.float64).reshape(-1)
        self.intrinsics = np.asarray(self.intrinsics, dtype=np.float64).reshape(4)
        self.gt_c2w = np.asarray(self.gt_c2w, dtype=np.float64)
        if self.distortion is not None:
            self.distortion = np.asarray(self.distortion, dtype=np.float64).reshape(5)
        for what, arr in (("timestamps", self.timestamps), ("gt_c2w", self.gt_c2w),
                          ("depth_paths", self.depth_paths), ("mask_paths", self.mask_paths)):
            if arr is not None and len(arr) != n:
                raise InputError(f"sequence {self.name!r}: {len(arr)} {what} for {n} frames")
        if self.gt_c2w.shape[1:] != (4, 4):
            raise InputError(f"sequence {self.name!r}: gt_c2w has shape {self.gt_c2w.shape}")

    def __len__(self) -> int:
        return len(self.frame_paths)

    @property
    def gt_valid(self) -> np.ndarray:
        """``[N]`` bool, frames with a ground-truth pose."""
        return np.isfinite(self.gt_c2w).all(axis=(1, 2))

    def frame(self, i: int) -> np.ndarray:
        """Frame ``i`` as ``[H, W, 3]`` uint8 RGB."""
        return read_rgb(self.frame_paths[i])

    def frames(self, indices: Iterable[int] | None = None) -> Iterator[np.ndarray]:
        """Lazily yield frames (``[H, W, 3]`` uint8 RGB), all or the given indices."""
        for i in range(len(self)) if indices is None else indices:
            yield self.frame(int(i))

    def depth(self, i: int) -> np.ndarray | None:
        """Ground-truth depth of frame ``i``: ``[H, W]`` float32 metres, 0 = missing.

        None when the dataset has no depth; all zeros when this frame has none (e.g. no depth
        image within the association gap).
        """
        if self.depth_paths is None or self.depth_reader is None:
            return None
        path = self.depth_paths[i]
        if path is None:
            return np.zeros(self.image_size, np.float32)
        return self.depth_reader(path)

    def masks(self, i: int) -> np.ndarray | None:
        """Ground-truth motion mask of frame ``i`` (``[H, W]`` bool, True = moving) or None."""
        if self.mask_paths is None or self.mask_paths[i] is None:
            return None
        m = cv2.imread(str(self.mask_paths[i]), cv2.IMREAD_GRAYSCALE)
        if m is None:
            raise MissingInputError(f"mask not found or unreadable: {self.mask_paths[i]}")
        return m > 0

    def subset(self, indices: np.ndarray) -> Sequence:
        """A new sequence made of the given frame indices (in that order)."""
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        if idx.size == 0:
            raise InputError(f"sequence {self.name!r}: empty frame selection")
        if idx.min() < 0 or idx.max() >= len(self):
            raise InputError(f"sequence {self.name!r}: frame index out of range 0..{len(self) - 1} "
                             f"(got {idx.min()}..{idx.max()})")
        pick = lambda xs: None if xs is None else [xs[i] for i in idx]  # noqa: E731
        source = self.meta.get("source_indices")  # a subset of a subset keeps the original indices
        return replace(self, frame_paths=pick(self.frame_paths), timestamps=self.timestamps[idx],
                       gt_c2w=self.gt_c2w[idx], depth_paths=pick(self.depth_paths),
                       mask_paths=pick(self.mask_paths),
                       meta={**self.meta, "source_indices": idx if source is None
                             else np.asarray(source)[idx]})


def attach_masks(seq: Sequence, folder: Path, suffix: str = ".png") -> Sequence:
    """Ground-truth motion masks from ``folder/<frame file stem><suffix>`` (missing ones = None)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise MissingInputError(f"mask folder not found: {folder}")
    paths = [folder / f"{p.stem}{suffix}" for p in seq.frame_paths]
    found = [p if p.is_file() else None for p in paths]
    if not any(found):
        raise InputError(f"{folder}: no mask matches any frame name (looked for e.g. {paths[0].name})")
    return replace(seq, mask_paths=found)


def read_tum_list(path: Path) -> tuple[np.ndarray, list[str]]:
    """A TUM ``rgb.txt`` / ``depth.txt``: ``timestamp filename`` lines, ``#`` comments."""
    path = Path(path)
    if not path.is_file():
        raise MissingInputError(f"file not found: {path}")
    ts, names = [], []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.split()
        if len(parts) < 2:
            raise InputError(f"{path}:{lineno}: expected 'timestamp filename', got {line!r}")
        try:
            ts.append(float(parts[0]))
        except ValueError:
            raise InputError(f"{path}:{lineno}: bad timestamp {parts[0]!r}") from None
        names.append(parts[1])
    if not ts:
        raise InputError(f"{path}: no entries")
    return np.asarray(ts), names


def read_tum_groundtruth(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """A TUM ``groundtruth.txt`` (``timestamp tx ty tz qx qy qz qw``), sorted by time."""
    t, c2w = read_tum_file(path)
    if not len(t):
        raise InputError(f"{path}: no data lines")
    order = np.argsort(t, kind="stable")
    return t[order], c2w[order]


def image_size_of(path: Path) -> tuple[int, int]:
    """``(H, W)`` of an image file (decodes it once)."""
    return read_rgb(path).shape[:2]


def load_tum_layout(folder: Path, *, dataset: str, intrinsics: np.ndarray,
                    distortion: np.ndarray | None, depth_scale: float, max_gap: float,
                    gt_correction: Callable[[np.ndarray], np.ndarray] | None = None) -> Sequence:
    """A sequence in the TUM RGB-D layout (also Bonn and Wild-SLAM MoCap).

    ``folder`` holds ``rgb.txt``, ``groundtruth.txt`` and optionally ``depth.txt``. Every
    ``rgb.txt`` entry is a frame; its pose / depth is the nearest ground-truth / depth
    timestamp within ``max_gap`` seconds (frames without one get NaN / zero depth).

    Raises:
        MissingInputError: a list file or the folder is missing.
        InputError: no frame has a ground-truth pose within ``max_gap``.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise MissingSequenceError(f"sequence folder not found: {folder}")
    t_rgb, rgb_names = read_tum_list(folder / "rgb.txt")
    gt_file = folder / "groundtruth.txt"
    t_gt, gt = read_tum_groundtruth(gt_file)
    if gt_correction is not None:
        gt = gt_correction(gt)
    iq, ir = associate(t_rgb, t_gt, max_gap)
    if len(iq) == 0:
        raise InputError(f"{gt_file}: no ground-truth pose within {max_gap} s of any frame in "
                         f"{folder / 'rgb.txt'} (frames span {t_rgb.min():.3f}..{t_rgb.max():.3f} s, "
                         f"ground truth {t_gt.min():.3f}..{t_gt.max():.3f} s)")
    gt_c2w = np.full((len(t_rgb), 4, 4), np.nan)
    gt_c2w[iq] = gt[ir]
    depth_paths = None
    depth_list = folder / "depth.txt"
    n_depth = 0
    if depth_list.is_file():
        t_d, d_names = read_tum_list(depth_list)
        jq, jr = associate(t_rgb, t_d, max_gap)
        depth_paths = [None] * len(t_rgb)
        for q, r in zip(jq, jr):
            depth_paths[q] = folder / d_names[r]
        n_depth = len(jq)
    frames = [folder / n for n in rgb_names]
    return Sequence(
        name=folder.name, dataset=dataset, frame_paths=frames, timestamps=t_rgb,
        intrinsics=intrinsics, image_size=image_size_of(frames[0]), gt_c2w=gt_c2w,
        distortion=distortion, depth_paths=depth_paths,
        depth_reader=png_depth_reader(depth_scale) if depth_paths is not None else None,
        depth_scale=depth_scale if depth_paths is not None else None,
        meta={"folder": str(folder), "max_gap": max_gap, "frames_with_gt": int(len(iq)),
              "frames_with_depth": n_depth},
    )
