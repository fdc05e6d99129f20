"""Per-frame maps kept on disk, so that memory does not grow with the video length.

:class:`DiskMaps` holds ``[N, h, w]`` maps (the pose stage's static probabilities, one per
input frame) as a ``.npy`` in an anonymous temporary file, written and read one row at a
time with plain file I/O. A memory map would not do: the pages it touches count as the
process's resident memory until the kernel needs them back.
"""

from __future__ import annotations

import os
import shutil
import tempfile

import numpy as np
from numpy.lib import format as npy_format

__all__ = ["DiskMaps"]


class DiskMaps:
    """``[n, h, w]`` maps of ``dtype``, every row ``fill`` at first, in a temporary file
    (in ``dir``, default ``tempfile.gettempdir()``; deleted when the last reference goes).

    ``maps[k] = a`` writes row k; ``maps[k]`` reads it back ([h, w], a fresh array);
    iterating reads the rows one by one; ``np.asarray(maps)`` loads them all (small inputs
    and tests only); ``reordered(order)`` is the same maps in another row order, without
    copying them; ``write_npy(f)`` streams the ``.npy`` (as ``np.save`` would write it).
    """

    def __init__(self, n: int, h: int, w: int, fill: float = 1.0, dtype=np.float32,
                 dir: str | os.PathLike | None = None):
        self.shape = (int(n), int(h), int(w))
        self.dtype = np.dtype(dtype)
        self._file = tempfile.TemporaryFile(dir=dir)
        npy_format.write_array_header_1_0(self._file, self._header())
        self._file.flush()
        self._start = self._file.tell()
        self._row_bytes = int(h) * int(w) * self.dtype.itemsize
        row = np.full((h, w), fill, self.dtype).tobytes()
        for _ in range(self.shape[0]):
            self._file.write(row)
        self._file.flush()
        self._rows: np.ndarray | None = None  # file row of each row; None = the same

    def _header(self) -> dict:
        return {"descr": npy_format.dtype_to_descr(self.dtype), "fortran_order": False,
                "shape": self.shape}

    def __len__(self) -> int:
        return self.shape[0]

    @property
    def ndim(self) -> int:
        return 3

    def _offset(self, k) -> int:
        k = int(k)
        if not -len(self) <= k < len(self):
            raise IndexError(f"row {k} of {len(self)}")
        k %= len(self)
        return self._start + (k if self._rows is None else int(self._rows[k])) * self._row_bytes

    def __setitem__(self, k, value) -> None:
        row = np.ascontiguousarray(value, dtype=self.dtype)
        if row.shape != self.shape[1:]:
            raise ValueError(f"row of shape {row.shape}, expected {self.shape[1:]}")
        os.pwrite(self._file.fileno(), row.tobytes(), self._offset(k))

    def __getitem__(self, k):
        if isinstance(k, (int, np.integer)):
            buf = os.pread(self._file.fileno(), self._row_bytes, self._offset(k))
            return np.frombuffer(buf, self.dtype).reshape(self.shape[1:]).copy()
        return np.asarray(self)[k]  # slices and index arrays: numpy semantics (a copy)

    def __iter__(self):
        for k in range(len(self)):
            yield self[k]

    def __array__(self, dtype=None, copy=None):
        out = np.empty(self.shape, self.dtype)
        for k in range(len(self)):
            out[k] = self[k]
        return out if dtype is None else out.astype(dtype, copy=False)

    def reordered(self, order) -> DiskMaps:
        """These maps with row k being row ``order[k]`` (same file, nothing copied)."""
        order = np.asarray(order, dtype=np.int64).reshape(-1)
        if order.shape != (len(self),) or not np.array_equal(np.sort(order), np.arange(len(self))):
            raise ValueError("reordered: order must be a permutation of the rows")
        if self._rows is None and np.array_equal(order, np.arange(len(self))):
            return self
        view = object.__new__(DiskMaps)
        view.__dict__.update(self.__dict__)
        base = np.arange(len(self)) if self._rows is None else self._rows
        view._rows = base[order]
        return view

    def write_npy(self, fileobj) -> None:
        """Writes the maps as a ``.npy`` to ``fileobj`` (any writable binary file)."""
        if self._rows is None:
            self._file.seek(0)
            shutil.copyfileobj(self._file, fileobj, 1 << 20)
            return
        npy_format.write_array_header_1_0(fileobj, self._header())
        for k in range(len(self)):
            fileobj.write(self[k].tobytes())
