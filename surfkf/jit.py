"""numba's ``njit`` as surfkf's compiled loops use it: cached machine code where it can be.

``cache=True`` keeps the compiled code beside the module (``__pycache__``) or in numba's user
cache directory (``NUMBA_CACHE_DIR``, default under ``~/.cache``); where neither is writable
numba refuses to decorate at all, so the loops are then compiled in memory, once per process
(a few seconds), instead of failing the import.
"""

from __future__ import annotations

import numpy as np

__all__ = ["compiled", "unsigned"]


def compiled(fn):
    """``numba.njit(cache=True, nogil=True)(fn)``, uncached where no cache directory is writable."""
    from numba import njit

    try:
        return njit(cache=True, nogil=True)(fn)
    except RuntimeError:  # "cannot cache function ...: no locator available"
        return njit(nogil=True)(fn)


def unsigned(a: np.ndarray) -> np.ndarray:
    """A csr index array viewed as unsigned (no copy if contiguous): int32 -> uint32, int64 -> uint64.

    numba tests every signed index for wrap-around (``a[-1]``); an unsigned one it does not, which
    made the Gauss-Seidel sweep 1.9x and ``H^T R^-1 H`` 1.35x faster.  Valid for non-negative
    indices only, which a well-formed csr matrix has.
    """
    a = np.ascontiguousarray(a)
    if a.dtype == np.int32:
        return a.view(np.uint32)
    if a.dtype == np.int64:
        return a.view(np.uint64)
    if a.dtype in (np.uint32, np.uint64):
        return a
    raise TypeError(f"csr index array: expected int32 or int64, got {a.dtype}")
