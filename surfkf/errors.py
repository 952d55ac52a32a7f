"""Typed errors raised at surfkf's public boundary.

Every error surfkf raises on purpose derives from :class:`SurfkfError`, so callers (and the CLI)
can catch one type.  The concrete classes also derive from the matching built-in, so code that
expects ``ValueError`` or ``FileNotFoundError`` keeps working.
"""

from __future__ import annotations

__all__ = [
    "Interrupted",
    "SurfkfError",
    "InputError",
    "FormatError",
    "MissingInputError",
    "ConvergenceError",
    "ResumeError",
]


class SurfkfError(Exception):
    """Base class of every error surfkf raises deliberately."""


class InputError(SurfkfError, ValueError):
    """An argument or a file's content is invalid (wrong shape, NaN, bad pose, bad sigma...)."""


class FormatError(InputError):
    """A file exists but cannot be parsed: corrupt, truncated, or not the claimed format."""


class MissingInputError(SurfkfError, FileNotFoundError):
    """A file or folder named as input does not exist."""


class ConvergenceError(SurfkfError, RuntimeError):
    """An iterative solver did not reach the requested tolerance."""


class ResumeError(SurfkfError):
    """A run cannot be resumed (no checkpoint, or inputs/settings differ from the checkpoint)."""


class Interrupted(BaseException):
    """SIGINT or SIGTERM arrived while the command line ran (raised by its own signal handlers).

    Not a ``KeyboardInterrupt``: CPython remembers a ``KeyboardInterrupt`` that passed through
    any ``exec``/``eval`` of a string (e.g. a dataclass being created when the signal landed) and
    then exits by re-raising SIGINT, even after the CLI caught it and chose exit code 130.
    A ``BaseException`` so that no ``except Exception`` on the way swallows it.
    """

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = int(signum)
