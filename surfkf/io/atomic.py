"""Atomic output: a file appears complete under its final name, or not at all.

Every surfkf writer goes through :func:`atomic_write`: the bytes go to a temporary file in the
destination's own folder (so :func:`os.replace` is a rename on one file system, which POSIX makes
atomic), are flushed and fsynced, and only then replace the destination.  If anything raises on
the way, the temporary file is removed and an existing destination is left byte-identical.
"""

from __future__ import annotations

import contextlib
import os
import secrets
from pathlib import Path
from typing import IO, Iterator

from ..errors import InputError, MissingInputError

__all__ = ["atomic_write", "TEMP_SUFFIX"]

#: Suffix of in-flight temporary files (``.<name>.<random>.tmp``); ``*.tmp`` is git-ignored.
TEMP_SUFFIX = ".tmp"


def _temp_path(dest: Path) -> Path:
    return dest.with_name(f".{dest.name}.{secrets.token_hex(6)}{TEMP_SUFFIX}")


@contextlib.contextmanager
def atomic_write(path, mode: str = "wb", *, encoding: str = "utf-8") -> Iterator[IO]:
    """Open ``path`` for writing so that it is replaced atomically when the block ends cleanly.

    Parameters
    ----------
    path : str or os.PathLike
        Destination file.  Its folder must exist.
    mode : {'wb', 'w'}
        Binary or text (``encoding``, ``newline=''``) writing.
    encoding : str
        Text encoding for ``mode='w'``.

    Yields
    ------
    file object
        Write to it; do not close it yourself.

    Raises
    ------
    MissingInputError
        The destination folder does not exist.
    InputError
        ``path`` is an existing folder, or ``mode`` is not ``'wb'``/``'w'``.

    Notes
    -----
    The temporary file is created with ``O_EXCL`` and mode 0o666 filtered by the process umask,
    so the result has the same permissions as a file made by plain ``open``.  The folder is
    fsynced after the rename (best effort) so the new name survives a power cut.
    """
    if mode not in ("wb", "w"):
        raise InputError(f"atomic_write: mode must be 'wb' or 'w', got {mode!r}")
    dest = Path(path)
    parent = dest.parent if str(dest.parent) else Path(".")
    if not parent.is_dir():
        raise MissingInputError(f"{dest}: output folder {parent} does not exist")
    if dest.is_dir():
        raise InputError(f"{dest}: is a folder, cannot write a file there")
    tmp = _temp_path(dest)
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0), 0o666)
    try:
        if mode == "wb":
            f = os.fdopen(fd, "wb")
        else:
            f = os.fdopen(fd, "w", encoding=encoding, newline="")
    except BaseException:
        os.close(fd)
        _unlink_quietly(tmp)
        raise
    try:
        with f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, dest)
    except BaseException:
        _unlink_quietly(tmp)
        raise
    _fsync_dir(parent)


def _unlink_quietly(p: Path) -> None:
    with contextlib.suppress(FileNotFoundError):
        os.unlink(p)


def _fsync_dir(folder: Path) -> None:
    # Persist the rename itself; not every platform/file system lets a folder be opened.
    try:
        dfd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(dfd)
    except OSError:
        pass
    finally:
        os.close(dfd)
