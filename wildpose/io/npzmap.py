"""One array of an ``.npz`` without reading the whole file: the report and the viewer look at
a few frames of ``static_prob.npz`` or ``depth.npz``, which for a long video at the input
resolution can be larger than memory."""

from __future__ import annotations

import struct
import zipfile
from pathlib import Path

import numpy as np

from ..errors import InputError

__all__ = ["npz_array"]

_LOCAL_HEADER = 30  # bytes of a ZIP local file header before its name and extra field


def npz_array(path: str | Path, name: str) -> np.ndarray:
    """Array ``name`` of the ``.npz`` at ``path``, memory-mapped read-only where the member is
    stored uncompressed (``np.savez``, ``save_npz``), else read into memory."""
    path = Path(path)
    try:
        with zipfile.ZipFile(path) as z:
            info = z.getinfo(name + ".npy")
            if info.compress_type != zipfile.ZIP_STORED:
                with z.open(info) as f:
                    return np.lib.format.read_array(f, allow_pickle=False)
        with open(path, "rb") as f:
            f.seek(info.header_offset)
            head = f.read(_LOCAL_HEADER)
            if head[:4] != b"PK\x03\x04":
                raise InputError(f"{path}: damaged ZIP header of {name}")
            n_name, n_extra = struct.unpack("<HH", head[26:30])
            start = info.header_offset + _LOCAL_HEADER + n_name + n_extra
            f.seek(start)
            version = np.lib.format.read_magic(f)
            read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                           else np.lib.format.read_array_header_2_0)
            shape, fortran, dtype = read_header(f)
            offset = f.tell()
    except (KeyError, zipfile.BadZipFile, ValueError, OSError) as e:
        raise InputError(f"{path}: cannot read array {name!r} ({e})") from None
    if dtype.hasobject:
        raise InputError(f"{path}: array {name!r} holds Python objects")
    return np.memmap(path, dtype=dtype, mode="r", offset=offset, shape=shape, order="F" if fortran else "C")
