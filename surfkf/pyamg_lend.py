"""Lending surfkf's compiled routines to pyamg for the duration of a setup.

pyamg has no hooks for the inner routines of its smoothed-aggregation setup, so
:class:`surfkf.solve.MapSolver` swaps a module attribute for one setup and restores it after.
One re-entrant lock serializes the swaps: two threads' setups cannot restore each other's, and
a setup that lends several routines takes them in one thread.
"""

from __future__ import annotations

import contextlib
import threading

__all__ = ["lend", "original"]

_LOCK = threading.RLock()
_ORIGINALS: dict = {}


def original(module, name: str):
    """``module.name`` as pyamg defines it, also while :func:`lend` has replaced it.

    Parameters
    ----------
    module : module
        E.g. ``pyamg.aggregation.smooth``.
    name : str
        The attribute.
    """
    return _ORIGINALS.get((module.__name__, name), getattr(module, name))


@contextlib.contextmanager
def lend(module, name: str, replacement):
    """Within the block, ``module.name`` is ``replacement``; restored on exit or error.

    Parameters
    ----------
    module : module
        The module whose attribute is lent (looked up by pyamg at call time).
    name : str
        The attribute.
    replacement : object
        What it is while the block runs.
    """
    key = (module.__name__, name)
    with _LOCK:
        previous = getattr(module, name)
        first = key not in _ORIGINALS
        if first:
            _ORIGINALS[key] = previous
        setattr(module, name, replacement)
        try:
            yield
        finally:
            setattr(module, name, previous)
            if first:
                del _ORIGINALS[key]
