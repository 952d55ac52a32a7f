"""numba's ``njit`` as surfkf's compiled loops use it: cached machine code where it can be.

``cache=True`` keeps the compiled code beside the module (``__pycache__``) or in numba's user
cache directory (``NUMBA_CACHE_DIR``, default under ``~/.cache``); where neither is writable
numba refuses to decorate at all, so the loops are then compiled in memory, once per process
(a few seconds), instead of failing the import.
"""

from __future__ import annotations

__all__ = ["compiled"]


def compiled(fn):
    """``numba.njit(cache=True, nogil=True)(fn)``, uncached where no cache directory is writable."""
    from numba import njit

    try:
        return njit(cache=True, nogil=True)(fn)
    except RuntimeError:  # "cannot cache function ...: no locator available"
        return njit(nogil=True)(fn)
