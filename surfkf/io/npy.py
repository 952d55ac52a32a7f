"""Safe ``.npy`` / ``.npz`` reading: never unpickles, never allocates more than the file holds.

``np.load`` (even with ``allow_pickle=False``) allocates the array the header declares before
reading it, so a tampered header can ask for terabytes.  Here the header is parsed with
``numpy.lib.format`` and its claimed byte count is compared with the bytes actually present
(the file size, or the member's uncompressed size inside an ``.npz``) first.  Object dtypes are
refused, which is what ``allow_pickle=False`` guarantees in ``np.load``.
"""

from __future__ import annotations

import math
import os
import zipfile
from pathlib import Path
from typing import IO

import numpy as np

from ..errors import FormatError
from ._files import input_file, parse_guard

__all__ = ["read_npy", "read_npz", "npz_keys", "read_npy_stream"]


def read_npy_stream(f: IO[bytes], available: int, where: str) -> np.ndarray:
    """Read one ``.npy`` stream whose total length is ``available`` bytes.

    Raises
    ------
    FormatError
        Bad magic/header, object dtype, or a header that claims more data than is present.
    """
    try:
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
        elif version == (2, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
        else:
            raise FormatError(f"{where}: unsupported .npy format version {version}")
    except FormatError:
        raise
    except Exception as exc:  # numpy's header parser raises many types on garbage (incl. TokenError)
        raise FormatError(f"{where}: not a valid .npy array ({type(exc).__name__}: {exc})") from None
    if dtype.hasobject:
        raise FormatError(f"{where}: holds Python objects (dtype {dtype}); surfkf never unpickles data")
    count = math.prod(shape)
    need = count * dtype.itemsize
    have = available - f.tell()
    if need > have:
        raise FormatError(
            f"{where}: header declares shape {shape} of {dtype} ({need} bytes) but only {have} bytes "
            f"follow (truncated file or lying header)"
        )
    data = f.read(need)
    if len(data) != need:
        raise FormatError(f"{where}: truncated array data ({len(data)} of {need} bytes)")
    arr = np.frombuffer(data, dtype=dtype, count=count)
    return arr.reshape(shape, order="F" if fortran else "C")


def read_npy(path) -> np.ndarray:
    """Array stored in the ``.npy`` file at ``path`` (read-only)."""
    p = input_file(path, ".npy file")
    with parse_guard(p, ".npy"):
        size = os.path.getsize(p)
        with open(p, "rb") as f:
            return read_npy_stream(f, size, str(p))


def npz_keys(zf: zipfile.ZipFile) -> list[str]:
    return [n[:-4] for n in zf.namelist() if n.endswith(".npy")]


def read_npz(path, keys: list[str] | None = None) -> dict[str, np.ndarray]:
    """Arrays of the ``.npz`` archive at ``path`` (all, or just ``keys``), as a dict.

    Zip CRCs are verified (each member is read to its end), so flipped bytes in a stored
    member are caught.
    """
    p = input_file(path, ".npz file")
    with parse_guard(p, ".npz"):
        return _read_npz(p, keys)


def _read_npz(p: Path, keys) -> dict[str, np.ndarray]:
    with zipfile.ZipFile(p) as zf:
        names = npz_keys(zf)
        take = names if keys is None else keys
        out = {}
        for k in take:
            if k not in names:
                raise FormatError(f"{p}: no array named {k!r} (has {names})")
            info = zf.getinfo(k + ".npy")
            with zf.open(info) as f:
                arr = read_npy_stream(f, info.file_size, f"{p}[{k}]")
                if f.read(1):
                    raise FormatError(f"{p}[{k}]: extra bytes after the array data")
            out[k] = arr
        return out
