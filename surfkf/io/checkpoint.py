"""Checkpoints: named arrays plus JSON metadata in one atomic, pickle-free ``.npz``.

Layout: the caller's arrays under their own names, ``__meta__`` = the metadata as UTF-8 JSON
bytes in a uint8 array, ``__format__`` = ``[CHECKPOINT_VERSION]``.  Written uncompressed (state
vectors compress poorly and this keeps loads fast); zip CRCs catch flipped bytes.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Mapping

import numpy as np

from ..errors import FormatError, InputError, MissingInputError, ResumeError
from .atomic import atomic_write
from .npy import read_npz
from .writers import to_jsonable

__all__ = ["save_checkpoint", "load_checkpoint", "CHECKPOINT_VERSION"]

#: Bump when the layout changes; older files are then refused with a clear ResumeError.
CHECKPOINT_VERSION = 1
_META, _VERSION = "__meta__", "__format__"
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")


def save_checkpoint(path, arrays: Mapping[str, np.ndarray], meta: Mapping) -> Path:
    """Atomically save ``arrays`` and ``meta`` to ``path`` (any name; ``.npz`` is conventional).

    Parameters
    ----------
    path : str or os.PathLike
    arrays : dict of str -> ndarray
        Numeric or boolean arrays (no object dtype).  Names: letters, digits, ``_ . -``, not
        starting with ``_``.
    meta : dict
        JSON-serialisable (numpy values allowed; non-finite floats become null).

    Raises
    ------
    InputError
        A bad array name, an object array, or metadata that is not JSON-serialisable.
    """
    payload = {}
    for name, a in arrays.items():
        if not isinstance(name, str) or not _NAME.match(name):
            raise InputError(f"checkpoint array name {name!r}: use letters, digits, '_', '.', '-' (not leading '_')")
        arr = np.asarray(a)
        if arr.dtype.hasobject or arr.dtype.kind not in "biufc":
            raise InputError(f"checkpoint array {name!r}: dtype {arr.dtype} is not storable without pickle")
        payload[name] = arr
    if not isinstance(meta, Mapping):
        raise InputError(f"checkpoint meta: expected a dict, got {type(meta).__name__}")
    text = json.dumps(to_jsonable(dict(meta)), allow_nan=False, sort_keys=True)
    payload[_META] = np.frombuffer(text.encode("utf-8"), dtype=np.uint8)
    payload[_VERSION] = np.array([CHECKPOINT_VERSION], dtype=np.int64)
    with atomic_write(path, "wb") as f:
        np.savez(f, **payload)
    return Path(path)


def load_checkpoint(path) -> tuple[dict[str, np.ndarray], dict]:
    """Load a checkpoint written by :func:`save_checkpoint`.

    Returns
    -------
    arrays : dict of str -> ndarray
        Writable copies.
    meta : dict

    Raises
    ------
    ResumeError
        No file, not a surfkf checkpoint, another format version, or corrupt/truncated data;
        the message names the file.
    """
    p = Path(path)
    try:
        stored = read_npz(p)
    except MissingInputError:
        raise ResumeError(f"{p}: no checkpoint to resume from") from None
    except (FormatError, InputError) as exc:
        why = str(exc)
        why = why[len(str(p)) + 2:] if why.startswith(f"{p}: ") else why  # the path is said once
        raise ResumeError(f"{p}: corrupt checkpoint ({why})") from None
    if _META not in stored or _VERSION not in stored:
        raise ResumeError(f"{p}: not a surfkf checkpoint (no {_META}/{_VERSION} entries)")
    ver = stored.pop(_VERSION)
    if ver.shape != (1,) or ver.dtype.kind not in "iu" or int(ver[0]) != CHECKPOINT_VERSION:
        raise ResumeError(f"{p}: checkpoint format version {ver.tolist()} , this surfkf reads version {CHECKPOINT_VERSION}")
    raw = stored.pop(_META)
    try:
        if raw.dtype != np.uint8 or raw.ndim != 1:
            raise ValueError("metadata is not a byte string")
        meta = json.loads(raw.tobytes().decode("utf-8"))
        if not isinstance(meta, dict):
            raise ValueError("metadata is not a JSON object")
    except (ValueError, UnicodeDecodeError) as exc:
        raise ResumeError(f"{p}: corrupt checkpoint metadata ({exc})") from None
    return {k: np.array(v) for k, v in stored.items()}, meta
