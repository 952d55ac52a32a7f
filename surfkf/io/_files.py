"""Shared plumbing of the readers: existence checks and turning parser failures into FormatError."""

from __future__ import annotations

import contextlib
import os
import struct
import zipfile
import zlib
from pathlib import Path
from typing import Iterator

from ..errors import FormatError, InputError, MissingInputError, SurfkfError

__all__ = ["input_file", "parse_guard", "suffix"]

# Exceptions a parser of untrusted bytes may legitimately hit on corrupt input.  Programming errors
# (TypeError, IndexError, KeyError, AttributeError...) are deliberately NOT listed: the fuzz test
# must see them.
_PARSE_ERRORS = (
    ValueError,
    struct.error,
    EOFError,
    zlib.error,
    zipfile.BadZipFile,
    UnicodeError,
    OverflowError,
    MemoryError,
    OSError,
    SyntaxError,  # numpy's .npy header parser and Pillow's plugins raise it on garbage
    NotImplementedError,  # zipfile on a corrupt "version needed" / compression field
)


def input_file(path, what: str = "input file") -> Path:
    """``path`` as a ``Path`` to an existing regular file, else a typed error naming it."""
    if not isinstance(path, (str, os.PathLike)):
        raise InputError(f"{what}: expected a path, got {type(path).__name__}")
    p = Path(path)
    if not p.exists():
        raise MissingInputError(f"{p}: {what} not found")
    if p.is_dir():
        raise InputError(f"{p}: is a folder, expected a file")
    return p


def suffix(p: Path) -> str:
    return p.suffix.lower()


@contextlib.contextmanager
def parse_guard(path: Path, fmt: str) -> Iterator[None]:
    """Re-raise low-level parse failures as one ``FormatError`` that names the file.

    Errors surfkf raises on purpose pass through untouched; a vanished file becomes
    ``MissingInputError``.
    """
    try:
        yield
    except SurfkfError:
        raise
    except FileNotFoundError:
        raise MissingInputError(f"{path}: file not found") from None
    except PermissionError as exc:
        raise FormatError(f"{path}: cannot read ({exc.strerror})") from None
    except MemoryError:
        raise FormatError(f"{path}: not enough memory to read this {fmt} file") from None
    except _PARSE_ERRORS as exc:
        raise FormatError(f"{path}: malformed {fmt} file ({type(exc).__name__}: {exc})") from None
