"""Depth priors read from files: depth maps a user computed (any mono-depth model) or an
RGB-D sensor's depth, and the empty prior.

File formats (metres = stored value / scale; 0 = missing):

- ``.npy``: an [H, W] float array (default scale 1: metres);
- ``.npz``: the array named ``depth``, else the first array (default scale 1);
- ``.png``: 16-bit [H, W] (default scale 1000: millimetres, the common RGB-D convention).
  The TUM RGB-D layout stores 5000 per metre: its PNGs are read with 5000 when
  the prior is a TUM folder (one holding ``depth.txt``) *or* that folder's ``depth/``
  subfolder (its parent holds a ``depth.txt`` listing the files in it). Pass ``scale`` to
  override the default for every file.

Matching files to input frames (see :class:`FileDepthPrior`): by the input images' file
stems (``rgb/00003.jpg`` <-> ``depth/00003.png``), else by the input frame index
(``000012.npy`` for frame 12), or, for a TUM folder or its ``depth/`` subfolder, through
``depth.txt`` timestamps (the nearest within 0.02 s of each frame's timestamp).

Every file matched to a selected frame is checked when the prior is built (readable, the
input frames' size, finite, non-negative), one file at a time, so a bad file fails the run
before any tracking; a folder that matches no selected frame is an error, and one that
matches only some of them logs a warning.

Depth maps are at the input resolution (the size of the input frames) and are brought to
the working resolution by :meth:`wildpose.io.preprocess.Preprocessor.depth`, the same
undistortion, resize and crop as the frames, without blending missing values.
"""

from __future__ import annotations

import logging
import math
import re
import zipfile
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch import Tensor

from ..contracts import DepthPrior
from ..errors import InputError, MissingInputError
from .frames import FrameSource, nearest_timestamps, read_tum_listing
from .preprocess import Preprocessor

__all__ = ["FileDepthPrior", "NoDepthPrior", "DEPTH_EXTENSIONS", "read_depth_file"]

log = logging.getLogger(__name__)

DEPTH_EXTENSIONS = (".npy", ".npz", ".png")
_DEFAULT_SCALE = {".npy": 1.0, ".npz": 1.0, ".png": 1000.0}
_TUM_PNG_SCALE = 5000.0
# Largest rgb-depth time difference accepted by the association (as TUM's associate.py).
_TUM_MAX_DT = 0.02


class NoDepthPrior(DepthPrior):
    """No metric depth: every keyframe starts from the tracker's default disparity."""

    def depth(self, frame_index: int, image: Tensor) -> Tensor | None:
        return None


class FileDepthPrior(DepthPrior):
    """Per-frame depth maps from a folder, matched to the input frames.

    Args:
        folder: a folder of depth files (see the module docstring for formats), a TUM
            RGB-D folder with ``depth.txt``, or the ``depth/`` subfolder of one.
        preprocessor: the frames' :class:`Preprocessor` (gives the input and working sizes).
        source: the frames' :class:`FrameSource`, used to match files to input frames:
            TUM ``depth.txt`` entries are associated with the source's rgb timestamps (the
            nearest within 0.02 s); otherwise files named like the input images' stems are
            used (``rgb/00003.jpg`` <-> ``depth/00003.png``) if any exists, else files whose
            stem is the input frame index as an integer (``12.npy``, ``000012.png``).
            Without a source only the frame-index naming is possible. Only the source's
            selected frames (stride, start, end, max_frames) are kept.
        scale: metres = stored value / scale for every file; None for the per-format
            defaults of the module docstring.
        frames: input indices that will be asked for, instead of the source's selection
            (e.g. a pose folder's frames); None for the source's selection, or, without a
            source, for every file (then nothing is checked up front).

    On construction every file of a selected frame is read once (one at a time, not kept)
    and a file with NaN/inf or negative values, of another size than the input frames, or
    unreadable, raises InputError naming it; so does a folder matching no selected frame.
    Frames without a file get None (no prior).
    """

    def __init__(self, folder: str | Path, preprocessor: Preprocessor, *,
                 source: FrameSource | None = None, scale: float | None = None,
                 frames: Iterable[int] | None = None):
        folder = Path(folder)
        if not folder.is_dir():
            raise MissingInputError(f"depth folder not found: {folder}")
        if scale is not None and not (scale > 0 and math.isfinite(scale)):
            raise InputError(f"depth scale must be a positive number, got {scale}")
        self.folder, self.preprocessor = folder, preprocessor
        selected = _selected_frames(source, frames)
        listing = _tum_listing(folder)
        if listing is not None:
            self.kind = "tum"
            files = _associate_tum(listing, folder, source)
            self.scale = _TUM_PNG_SCALE if scale is None else scale
            how = (f"through the timestamps of {listing} (the nearest depth within "
                   f"{_TUM_MAX_DT:g} s of each frame)")
            example = None  # built only for the error message (reads the listing again)
        else:
            self.kind = "files"
            files, how, example = _match_folder(folder, source, selected)
            self.scale = scale
        self.listing = listing
        if selected is not None:
            files = {i: p for i, p in files.items() if i in selected}
            if not files:
                if example is None:
                    example = _tum_example(listing, source, selected)
                raise InputError(f"depth prior {folder}: no depth file matched any of the "
                                 f"{len(selected)} selected frame(s). Files are matched {how}; "
                                 f"{example}")
        self.files = dict(sorted(files.items()))
        self.num_frames = None if selected is None else len(selected)
        if selected is not None:
            self._validate()
            if len(self.files) < len(selected):
                log.warning("depth prior: %d of %d frames have a depth file (%s); the others "
                            "start without a depth prior", len(self.files), len(selected),
                            folder)

    def __len__(self) -> int:
        """Number of (selected) input frames that have a depth file."""
        return len(self.files)

    def depth(self, frame_index: int, image: Tensor) -> Tensor | None:
        """Depth [h, w] float32 metres at the working resolution on ``image``'s device, or
        None when frame ``frame_index`` has no file."""
        depth = self.depth_map(frame_index)
        return None if depth is None else torch.from_numpy(depth).to(image.device)

    def depth_map(self, frame_index: int) -> np.ndarray | None:
        """Depth [h, w] float32 metres at the working resolution, or None when frame
        ``frame_index`` has no file: :meth:`depth` for callers without a working image."""
        path = self.files.get(int(frame_index))
        if path is None:
            return None
        return self.preprocessor.depth(self._read(path))

    def describe(self) -> dict[str, Any]:
        """A JSON-ready description (for run.json): kind ("files" or "tum"), path, the scale
        used (a number, or per-extension defaults when files of several formats are used),
        frames_with_depth (selected frames with a file) and frames (selected frames; None
        when unknown)."""
        if self.scale is not None:
            scale: Any = float(self.scale)
        else:
            exts = sorted({p.suffix.lower() for p in self.files.values()})
            scale = (_DEFAULT_SCALE[exts[0]] if len(exts) == 1
                     else {e: _DEFAULT_SCALE[e] for e in exts})
        out = {"kind": self.kind, "path": str(self.folder.resolve()), "scale": scale,
               "frames_with_depth": len(self.files), "frames": self.num_frames}
        if self.listing is not None:
            out["listing"] = str(self.listing.resolve())
        return out

    def _read(self, path: Path) -> np.ndarray:
        depth = read_depth_file(path, self.scale)
        if depth.shape != tuple(self.preprocessor.input_size):
            H, W = self.preprocessor.input_size
            raise InputError(f"depth file {path} is {depth.shape[0]}x{depth.shape[1]} (HxW) but "
                             f"the input frames are {H}x{W}")
        return depth

    def _validate(self) -> None:
        """Reads every matched file once (not kept); raises InputError for the first bad
        one, with the number of bad files."""
        first, bad, paths = None, 0, list(dict.fromkeys(self.files.values()))
        for path in paths:
            try:
                if not path.is_file():
                    raise InputError(f"depth file {path} not found"
                                     + (f" (listed in {self.listing})" if self.listing else ""))
                self._read(path)
            except InputError as exc:
                bad += 1
                first = first or str(exc)
        if first is not None:
            more = (f" ({bad} of the {len(paths)} depth files for the selected frames are bad)"
                    if bad > 1 else "")
            raise InputError(f"{first}{more}")


def read_depth_file(path: str | Path, scale: float | None = None) -> np.ndarray:
    """Depth [H, W] float32 metres (0 = missing) from a .npy, .npz or 16-bit .png file.

    scale: metres = stored value / scale; None for the format's default (module docstring).
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in DEPTH_EXTENSIONS:
        raise InputError(f"depth file {path}: unsupported extension (use "
                         f"{', '.join(DEPTH_EXTENSIONS)})")
    if suffix == ".png":
        raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise InputError(f"cannot read depth file {path}")
        if raw.dtype != np.uint16 or raw.ndim != 2:
            raise InputError(f"depth file {path}: expected a 16-bit single-channel PNG, got "
                             f"{raw.dtype} {list(raw.shape)}")
    else:
        try:
            if suffix == ".npy":
                raw = np.load(path, allow_pickle=False)
            else:
                with np.load(path, allow_pickle=False) as npz:
                    names = npz.files
                    raw = npz["depth" if "depth" in names else names[0]] if names else None
        except (OSError, ValueError, zipfile.BadZipFile) as exc:
            raise InputError(f"cannot read depth file {path} ({exc})") from None
        if raw is None:
            raise InputError(f"depth file {path} holds no array")
    raw = np.squeeze(raw)
    if raw.ndim != 2 or raw.dtype.kind not in "uif":
        raise InputError(f"depth file {path}: expected an [H, W] numeric array, got "
                         f"{raw.dtype} {list(np.shape(raw))}")
    depth = raw.astype(np.float32) / np.float32(_DEFAULT_SCALE[suffix] if scale is None else scale)
    if not np.isfinite(depth).all():
        raise InputError(f"depth file {path} holds {int((~np.isfinite(depth)).sum())} NaN/inf "
                         "value(s); store missing depth as 0")
    if (depth < 0).any():
        raise InputError(f"depth file {path} holds negative depth (min {depth.min():g}); "
                         "store missing depth as 0")
    return depth


def _selected_frames(source: FrameSource | None, frames: Iterable[int] | None
                     ) -> _Selection | None:
    """The input indices that will be asked for, or None when unknown."""
    if frames is not None:
        ordered = sorted({int(f) for f in frames})
        return _Selection(set(ordered), len(ordered), ordered[0] if ordered else 0)
    if source is None:
        return None
    n = (len(source.input_timestamps) if source.input_timestamps is not None
         else len(source.input_names) if source.input_names is not None else None)
    # n is None for a video: its selection is bounded by the container's frame count (len()).
    rng = source.selection.indices(n)
    if n is None:
        rng = rng[:len(source)]
    return _Selection(rng, len(rng), source.selection.start)


class _Selection:
    """Selected input indices: membership (``in``), their number and the first one."""

    def __init__(self, members, length: int, first: int):
        self.members, self.length, self.first = members, length, first

    def __contains__(self, i) -> bool:
        return i in self.members

    def __len__(self) -> int:
        return self.length


def _match_folder(folder: Path, source: FrameSource | None, selected: _Selection | None
                  ) -> tuple[dict[int, Path], str, str]:
    """Files by input index, how they were matched and an example of an expected name."""
    files = sorted(f for f in folder.iterdir() if f.suffix.lower() in DEPTH_EXTENSIONS)
    if not files:
        raise InputError(f"no depth files ({', '.join(DEPTH_EXTENSIONS)}) in {folder}")
    by_stem: dict[str, Path] = {}
    for f in files:
        if f.stem in by_stem:
            raise InputError(f"depth folder {folder}: {by_stem[f.stem].name} and {f.name} are "
                             "for the same frame")
        by_stem[f.stem] = f
    ext = max(DEPTH_EXTENSIONS, key=lambda e: sum(f.suffix.lower() == e for f in files))
    first = selected.first if selected is not None else 0
    found = f"the folder holds e.g. {files[0].name}"
    names = source.input_names if source is not None else None
    if names is not None and any(n in by_stem for n in names):
        how = "by the input images' file stems"
        example = (f"e.g. {names[first]}{ext} is expected for input image {names[first]} "
                   f"(frame {first}); {found}" if first < len(names) else found)
        return {i: by_stem[n] for i, n in enumerate(names) if n in by_stem}, how, example
    how = ("by the input images' file stems or by frame index" if names
           else "by frame index")
    example = f"e.g. {first:06d}{ext} (or {first}{ext}) is expected for frame {first}"
    if names and first < len(names):
        example += f", or {names[first]}{ext} for its image {names[first]}"
    example += f"; {found}"
    by_index: dict[int, Path] = {}
    for stem, f in by_stem.items():
        if re.fullmatch(r"\d+", stem):
            if int(stem) in by_index:
                raise InputError(f"depth folder {folder}: {by_index[int(stem)].name} and "
                                 f"{f.name} are both for frame {int(stem)}")
            by_index[int(stem)] = f
    if not by_index:
        frames = f"any of the {len(selected)} selected frame(s)" if selected is not None else \
            "any frame"
        raise InputError(f"depth prior {folder}: no depth file matched {frames}. "
                         f"Files are matched {how}; {example}")
    return by_index, how, example


def _tum_listing(folder: Path) -> Path | None:
    """The ``depth.txt`` that lists ``folder``'s files: its own, or its parent's when
    ``folder`` is a TUM folder's ``depth/`` subfolder; None otherwise."""
    if (folder / "depth.txt").is_file():
        return folder / "depth.txt"
    listing = folder.parent / "depth.txt"
    if not listing.is_file():
        return None
    try:
        _, files = read_tum_listing(listing)
    except InputError:
        if folder.name == "depth":
            raise
        return None
    here = folder.resolve()
    return listing if any(f.parent.resolve() == here for f in files) else None


def _associate_tum(listing: Path, folder: Path, source: FrameSource | None) -> dict[int, Path]:
    if source is None or source.input_timestamps is None:
        what = "a video does not have" if source is not None else "are not known here"
        raise InputError(f"depth prior {folder}: a TUM depth.txt prior ({listing}) is matched "
                         f"to the frames by timestamps, which {what}; give the TUM folder (or "
                         "its rgb/ folder) as the input, or use per-frame depth files named by "
                         "frame index (000012.png for frame 12)")
    times, files = read_tum_listing(listing)
    if listing.parent != folder:  # the depth/ subfolder: only the files listed in it
        here = folder.resolve()
        keep = [k for k, f in enumerate(files) if f.parent.resolve() == here]
        times, files = times[keep], [files[k] for k in keep]
    order = np.argsort(times)
    times = times[order]
    nearest = nearest_timestamps(times, source.input_timestamps, _TUM_MAX_DT)
    return {int(i): files[order[nearest[i]]] for i in np.flatnonzero(nearest >= 0)}


def _tum_example(listing: Path, source: FrameSource | None, selected: _Selection | None) -> str:
    times, files = read_tum_listing(listing)
    text = f"{listing} spans {times.min():.3f} to {times.max():.3f} s"
    if source is not None and source.input_timestamps is not None and selected is not None \
            and len(selected):
        t = float(source.input_timestamps[selected.first])
        sub = files[0].parent.name
        text += (f", the selected frames start at {t:.3f} s (e.g. a line '{t:.6f} "
                 f"{sub}/{t:.6f}.png' would match frame {selected.first})")
    return text
