"""Streaming frame sources: video files, image folders, TUM RGB-D folders and arrays.

A :class:`FrameSource` is re-iterable and lazy: each ``iter()`` reads the selected frames one
at a time from disk (a video is decoded sequentially, an image is read when its frame is
due), so memory does not grow with the length of the input.

Frame selection (``stride``, ``start``, ``end``, ``max_frames``) is in input indices: the
frames ``start, start + stride, ...`` below ``end`` (exclusive), at most ``max_frames`` of
them. ``Frame.index`` is always the index in the input, never the position in the selection.

Timestamps (seconds, float):

- video: the container's presentation time (``CAP_PROP_POS_MSEC``), or ``index / fps`` where
  the container gives none;
- image folder: ``position / fps`` when ``fps`` is given; otherwise the numeric file stems
  when every stem is a number (``1305031102.175.png``, ``00012.png``: then frame numbers
  read as seconds), otherwise the position in the sorted folder;
- TUM folder (``rgb.txt`` of ``timestamp path`` lines): the listed timestamps.
"""

from __future__ import annotations

import logging
import os
import re
import sys
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from itertools import islice
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..errors import InputError, MissingInputError

log = logging.getLogger(__name__)

__all__ = ["Frame", "FrameSelection", "FrameSource", "open_source", "frames_from_arrays",
           "read_image", "read_tum_listing", "VIDEO_EXTENSIONS", "IMAGE_EXTENSIONS"]

VIDEO_EXTENSIONS = (".mp4", ".mov", ".avi", ".mkv", ".m4v", ".webm")
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg")
_NUMBER = re.compile(r"^\d+(\.\d+)?$")


@dataclass(frozen=True)
class Frame:
    """One input frame.

    index: index of the frame in the input (video frame number, position in the sorted
        folder or in rgb.txt, position in the array list).
    timestamp: seconds (see the module docstring for where it comes from).
    rgb: [H, W, 3] uint8, RGB order.
    """

    index: int
    timestamp: float
    rgb: np.ndarray


@dataclass(frozen=True)
class FrameSelection:
    """Which input frames to use: ``range(start, end, stride)[:max_frames]``.

    stride: keep every stride-th frame (>= 1). start: first input index (>= 0).
    end: input index to stop before, or None for the end of the input.
    max_frames: most frames to keep, or None for no limit.
    """

    stride: int = 1
    start: int = 0
    end: int | None = None
    max_frames: int | None = None

    def __post_init__(self):
        if self.stride < 1:
            raise InputError(f"stride must be >= 1, got {self.stride}")
        if self.start < 0:
            raise InputError(f"start must be >= 0, got {self.start}")
        if self.end is not None and self.end <= self.start:
            raise InputError(f"end ({self.end}) must be greater than start ({self.start})")
        if self.max_frames is not None and self.max_frames < 1:
            raise InputError(f"max_frames must be >= 1, got {self.max_frames}")

    def indices(self, num_input: int | None) -> range:
        """Selected input indices for an input of ``num_input`` frames (None: unbounded)."""
        n = sys.maxsize if num_input is None else num_input
        stop = n if self.end is None else min(self.end, n)
        r = range(self.start, max(stop, self.start), self.stride)
        return r if self.max_frames is None else r[:self.max_frames]

    def describe(self) -> dict[str, Any]:
        return {"stride": self.stride, "start": self.start, "end": self.end,
                "max_frames": self.max_frames}


class FrameSource(ABC):
    """A re-iterable, lazy sequence of :class:`Frame` (selected frames only, in order).

    Attributes:
        kind: "video", "images", "tum" or "arrays".
        path: the input path (None for arrays).
        input_size: (H, W) of every frame.
        selection: the :class:`FrameSelection` applied.
        input_names: file stems of every input frame, by input index (image folders and TUM
            folders; None otherwise). Used to match per-frame side files such as depth maps.
        input_timestamps: [num_input] timestamps of every input frame, by input index (None
            for videos, whose timestamps are only known while decoding).

    ``len()`` is the number of selected frames; it is exact except for videos, where it
    comes from the container's frame count (see :attr:`exact_length`).
    """

    kind: str
    path: Path | None
    input_size: tuple[int, int]
    selection: FrameSelection
    input_names: list[str] | None = None
    input_timestamps: np.ndarray | None = None
    fps_given: float | None = None  # the frame rate open_source was given (image folders)

    @abstractmethod
    def __iter__(self) -> Iterator[Frame]:
        """Reads the selected frames one by one."""

    @abstractmethod
    def __len__(self) -> int:
        """Number of selected frames (approximate for videos)."""

    @property
    def exact_length(self) -> bool:
        """Whether ``len()`` is exact (False for videos: container frame counts can be off)."""
        return True

    def check_min_frames(self, n: int = 2) -> None:
        """Raises InputError unless the selection yields at least ``n`` frames.

        Exact lengths are checked directly; otherwise the first frames are decoded.
        """
        count = len(self) if self.exact_length else sum(1 for _ in islice(iter(self), n))
        if count < n:
            raise InputError(f"{self._name()}: the frame selection "
                             f"{self.selection.describe()} yields {count} frame(s), at least "
                             f"{n} are needed")

    def describe(self) -> dict[str, Any]:
        """A JSON-ready description (for run.json)."""
        return {"path": None if self.path is None else os.path.abspath(self.path), "kind": self.kind,
                "fps": self.fps_given,
                "input_size": list(self.input_size), "num_frames": len(self),
                "selection": self.selection.describe()}

    def _name(self) -> str:
        return f"{self.kind} input" if self.path is None else f"{self.kind} {self.path}"


def open_source(path: str | Path, *, stride: int = 1, start: int = 0, end: int | None = None,
                max_frames: int | None = None, min_frames: int = 2,
                fps: float | None = None) -> FrameSource:
    """Opens a video file, an image folder or a TUM RGB-D folder as a :class:`FrameSource`.

    path: a video (mp4, mov, avi, mkv, m4v, webm), a folder of png/jpg/jpeg images (natural
        sort order: ``2.png`` before ``10.png``), or a folder holding ``rgb.txt``.
    stride, start, end, max_frames: frame selection (see :class:`FrameSelection`).
    min_frames: raise InputError unless the selection yields at least this many frames
        (checked now, before any heavy work; 0 disables the check).
    fps: frame rate of an image folder: its timestamps become ``position / fps`` (videos
        and TUM folders carry their own timestamps, and refuse it).

    One frame (the first selected image; a video's first frame) is read to learn the image
    size, so an unreadable input fails here with a message naming the file.
    """
    path = Path(path)
    selection = FrameSelection(stride, start, end, max_frames)
    if not path.exists():
        raise MissingInputError(f"input not found: {path}")
    is_folder = path.is_dir() and not (path / "rgb.txt").is_file()
    if fps is not None and not (is_folder and np.isfinite(fps) and fps > 0):
        raise InputError(f"a frame rate (fps {fps}) applies to an image folder, and must be "
                         "positive" if is_folder else
                         f"{path} carries its own timestamps; a frame rate (fps) applies only "
                         "to an image folder")
    if path.is_dir():
        source = _folder_source(path, selection, fps) if is_folder else _tum_source(path, selection)
    elif path.suffix.lower() in VIDEO_EXTENSIONS:
        source = _VideoSource(path, selection)
    else:
        raise InputError(f"unsupported input {path}: expected a video "
                         f"({', '.join(VIDEO_EXTENSIONS)}), an image folder or a TUM folder "
                         "with rgb.txt")
    source.fps_given = fps
    if min_frames:
        source.check_min_frames(min_frames)
    return source


def frames_from_arrays(rgb_list: Sequence[np.ndarray] | np.ndarray,
                       timestamps: Sequence[float] | None = None, *, stride: int = 1,
                       start: int = 0, end: int | None = None,
                       max_frames: int | None = None) -> FrameSource:
    """A :class:`FrameSource` over in-memory images (kept by reference, not copied).

    rgb_list: a list of [H, W, 3] uint8 RGB images of one size, or an [N, H, W, 3] array.
    timestamps: [N] seconds, or None for the indices.
    """
    n = len(rgb_list)
    if n == 0:
        raise InputError("frames_from_arrays: no images given")
    if timestamps is None:
        times = np.arange(n, dtype=np.float64)
    else:
        times = np.asarray(timestamps, dtype=np.float64).reshape(-1)
        if times.shape != (n,):
            raise InputError(f"frames_from_arrays: {times.size} timestamps for {n} images")
    first = _check_rgb(rgb_list[0], "frames_from_arrays image 0")
    return _ListSource("arrays", None, list(rgb_list), times, None,
                       FrameSelection(stride, start, end, max_frames),
                       load=lambda i, rgb: _check_rgb(rgb, f"frames_from_arrays image {i}"),
                       first=first)


def read_image(path: Path) -> np.ndarray:
    """[H, W, 3] uint8 RGB image from a file (grayscale is replicated, alpha dropped, 16-bit
    scaled to 8-bit)."""
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise InputError(f"cannot read image {path}")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


class _ListSource(FrameSource):
    """Frames given by a list of items (files or arrays), one per input index."""

    def __init__(self, kind: str, path: Path | None, items: list, timestamps: np.ndarray,
                 names: list[str] | None, selection: FrameSelection,
                 load: Callable[[int, Any], np.ndarray], first: np.ndarray | None = None):
        self.kind, self.path, self.selection = kind, path, selection
        self.input_names, self.input_timestamps = names, timestamps
        self._items, self._load = items, load
        self._indices = selection.indices(len(items))
        i0 = self._indices[0] if len(self._indices) else 0
        rgb = first if (first is not None and i0 == 0) else load(i0, items[i0])
        self.input_size = rgb.shape[:2]

    def __len__(self) -> int:
        return len(self._indices)

    def __iter__(self) -> Iterator[Frame]:
        for i in self._indices:
            rgb = self._load(i, self._items[i])
            if rgb.shape[:2] != self.input_size:
                raise InputError(f"{self._describe_item(i)} is {rgb.shape[0]}x{rgb.shape[1]} "
                                 f"(HxW) but the first frame is "
                                 f"{self.input_size[0]}x{self.input_size[1]}")
            yield Frame(i, float(self.input_timestamps[i]), rgb)

    def _describe_item(self, i: int) -> str:
        item = self._items[i]
        return f"image {item}" if isinstance(item, Path) else f"{self.kind} image {i}"


def _file_source(kind: str, path: Path, files: list[Path], timestamps: np.ndarray,
                 selection: FrameSelection) -> _ListSource:
    return _ListSource(kind, path, files, timestamps, [f.stem for f in files], selection,
                       load=lambda i, f: read_image(f))


def _natural_key(name: str):
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def _folder_source(folder: Path, selection: FrameSelection, fps: float | None) -> _ListSource:
    files = [f for f in folder.iterdir()
             if f.is_file() and f.suffix.lower() in IMAGE_EXTENSIONS]
    if not files:
        hint = [d.name for d in sorted(folder.iterdir()) if d.is_dir()
                and any(f.suffix.lower() in IMAGE_EXTENSIONS for f in d.iterdir())]
        raise InputError(f"no images ({', '.join(IMAGE_EXTENSIONS)}) in folder {folder}"
                         + (f"; its subfolder(s) {', '.join(hint)} hold images" if hint else ""))
    if all(_NUMBER.match(f.stem) for f in files):
        files.sort(key=lambda f: (float(f.stem), f.name))
        times = np.array([float(f.stem) for f in files])
    else:
        files.sort(key=lambda f: _natural_key(f.name))
        times = np.arange(len(files), dtype=np.float64)
    if fps is not None:
        times = np.arange(len(files), dtype=np.float64) / fps
    return _file_source("images", folder, files, times, selection)


def _tum_source(folder: Path, selection: FrameSelection) -> _ListSource:
    times, files = read_tum_listing(folder / "rgb.txt")
    missing = [f for f in files if not f.is_file()]
    if missing:
        raise MissingInputError(f"{folder / 'rgb.txt'} lists {len(missing)} missing image(s), "
                                f"e.g. {missing[0]}")
    return _file_source("tum", folder, files, times, selection)


def read_tum_listing(listing: Path) -> tuple[np.ndarray, list[Path]]:
    """Timestamps [N] and paths (relative to the listing's folder) of a TUM ``rgb.txt`` /
    ``depth.txt`` (``timestamp path`` lines, ``#`` comments)."""
    times, files = [], []
    for k, line in enumerate(listing.read_text().splitlines(), 1):
        parts = line.split()
        if not parts or parts[0].startswith("#"):
            continue
        try:
            if len(parts) != 2:
                raise ValueError
            times.append(float(parts[0]))
        except ValueError:
            raise InputError(f"{listing} line {k}: expected 'timestamp path', "
                             f"got {line.strip()!r}") from None
        files.append(listing.parent / parts[1])
    if not files:
        raise InputError(f"{listing} lists no files")
    return np.array(times), files


def nearest_timestamps(times: np.ndarray, query: np.ndarray, max_dt: float) -> np.ndarray:
    """For each of ``query`` [M], the index of the nearest of the sorted ``times`` [N], or
    -1 where it is more than ``max_dt`` away (TUM's association of rgb, depth and poses)."""
    query = np.asarray(query, dtype=np.float64)
    if len(times) == 0:
        return np.full(query.shape, -1, dtype=np.int64)
    after = np.searchsorted(times, query)
    right, left = np.minimum(after, len(times) - 1), np.maximum(after - 1, 0)
    nearest = np.where(np.abs(times[left] - query) <= np.abs(times[right] - query), left, right)
    return np.where(np.abs(times[nearest] - query) <= max_dt, nearest, -1)


class _VideoSource(FrameSource):
    kind = "video"

    def __init__(self, path: Path, selection: FrameSelection):
        self.path, self.selection = path, selection
        self._warned_short = False
        cap = self._open()
        try:
            count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
            self.fps = float(cap.get(cv2.CAP_PROP_FPS))
            ok, bgr = cap.read()
        finally:
            cap.release()
        if not ok:
            raise InputError(f"video {path} has no readable frame (empty or corrupt file, or a "
                             "codec OpenCV cannot decode)")
        self.input_size = bgr.shape[:2]
        if count <= 0:
            # Some containers report no count; one pass of grab() (no colour conversion)
            # gives it.
            cap = self._open()
            count = 0
            while cap.grab():
                count += 1
            cap.release()
        self._num_input = count

    @property
    def exact_length(self) -> bool:
        return False

    def __len__(self) -> int:
        return len(self.selection.indices(self._num_input))

    def _ended_at(self, index: int) -> None:
        """The stream ended at ``index``: say so once if the container promised more."""
        if index < self._num_input and not self._warned_short:
            self._warned_short = True
            log.warning("video %s: decoding stopped at frame %d of the %d its container lists "
                        "(truncated or damaged file); the frames before it are used",
                        self.path, index, self._num_input)

    def _open(self) -> cv2.VideoCapture:
        cap = cv2.VideoCapture(str(self.path))
        if not cap.isOpened():
            raise InputError(f"cannot open video {self.path} (unreadable file or unsupported "
                             "format)")
        return cap

    def __iter__(self) -> Iterator[Frame]:
        # The count from the container may be wrong: decode until the stream ends.
        wanted = self.selection.indices(None)
        cap = self._open()
        try:
            index, last_t = 0, -1.0
            for target in wanted:
                while index < target:  # skip frames without converting them
                    if not cap.grab():
                        return self._ended_at(index)
                    index += 1
                ok, bgr = cap.read()
                if not ok:
                    return self._ended_at(index)
                if bgr.shape[:2] != self.input_size:
                    raise InputError(f"video {self.path}: frame {index} is "
                                     f"{bgr.shape[0]}x{bgr.shape[1]}, the first is "
                                     f"{self.input_size[0]}x{self.input_size[1]}")
                t = cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0
                if not (t > last_t and np.isfinite(t)):
                    t = index / self.fps if self.fps > 0 else float(index)
                last_t = t
                yield Frame(index, t, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
                index += 1
        finally:
            cap.release()


def _check_rgb(rgb, what: str) -> np.ndarray:
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise InputError(f"{what}: expected an [H, W, 3] uint8 RGB image, got "
                         f"{rgb.dtype} {list(rgb.shape)}")
    return rgb
