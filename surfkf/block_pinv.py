"""Pseudo-inverses of many small square blocks, for pyamg's smoothed-aggregation setup.

Energy-minimizing prolongation smoothing (pyamg's ``energy_prolongation_smoother``, the
smoothed aggregation :class:`surfkf.solve.MapSolver` builds for thin plates) needs
``(B_i^T B_i)^+`` for every fine node ``i`` (``B_i``: the near-null space restricted to the
node's sparsity pattern).  pyamg inverts those ``k x k`` blocks in a Python loop of LAPACK
calls, one per node: 31 of the 134 ms of a 10k-vertex filter's first frame, 119 of 482 ms at
40k (profiled).

:func:`block_pinv` gives the same pseudo-inverses in one compiled pass: a Cholesky inverse for
every symmetric block whose condition number is certainly below ``1 / tol`` (``trace(A)
|A^-1|_F`` bounds it), and an SVD with the same cutoff for the rest (rank-deficient or nearly
so, e.g. zero blocks; unsymmetric ones).  :func:`pyamg_block_pinv` lends it to pyamg during a setup.
"""

from __future__ import annotations

import contextlib

import numpy as np

from .errors import InputError
from .jit import compiled
from .pyamg_lend import lend, original

__all__ = ["block_pinv", "pyamg_block_pinv"]


@compiled
def _cholesky_inverses(a, tol):
    """Invert the blocks of ``a : (n, k, k)`` in place where symmetric and certainly well conditioned; flag the rest."""
    n, k = a.shape[0], a.shape[1]
    L = np.zeros((k, k))
    inv = np.zeros((k, k))
    y = np.zeros(k)
    rest = np.zeros(n, np.bool_)
    for b in range(n):
        A = a[b]
        trace = 0.0
        for i in range(k):
            trace += A[i, i]
        ok = trace > 0.0 and np.isfinite(trace)
        for i in range(k):
            for j in range(i + 1, k):
                if A[i, j] != A[j, i]:
                    ok = False
        # A = L L^T
        for j in range(k):
            if not ok:
                break
            s = A[j, j]
            for p in range(j):
                s -= L[j, p] * L[j, p]
            if not s > 0.0:
                ok = False
                break
            L[j, j] = np.sqrt(s)
            for i in range(j + 1, k):
                s = A[i, j]
                for p in range(j):
                    s -= L[i, p] * L[j, p]
                L[i, j] = s / L[j, j]
        if ok:
            # A^-1 = L^-T L^-1, column by column: solve L y = e_c, then L^T x = y
            for c in range(k):
                for i in range(k):
                    s = 1.0 if i == c else 0.0
                    for p in range(i):
                        s -= L[i, p] * y[p]
                    y[i] = s / L[i, i]
                for i in range(k - 1, -1, -1):
                    s = y[i]
                    for p in range(i + 1, k):
                        s -= L[p, i] * inv[p, c]
                    inv[i, c] = s / L[i, i]
            fro = 0.0
            for i in range(k):
                for j in range(k):
                    fro += inv[i, j] * inv[i, j]
            # lambda_max <= trace, 1 / lambda_min <= |A^-1|_F: cond < 1 / tol keeps every eigenvalue
            ok = trace * np.sqrt(fro) * tol < 1.0
        if ok:
            for i in range(k):
                for j in range(k):
                    A[i, j] = 0.5 * (inv[i, j] + inv[j, i])
        else:
            rest[b] = True
    return rest


def block_pinv(a, tol: float) -> None:
    """Replace each square block ``a[i]`` by its Moore-Penrose pseudo-inverse, in place.

    Singular values at most ``tol`` times the block's largest count as zero, as LAPACK's
    ``gelss`` with ``cond=tol`` (pyamg's ``pinv_array``) and :func:`numpy.linalg.pinv` with
    ``rcond=tol`` treat them.  Fast for symmetric positive definite blocks (a compiled
    Cholesky inverse); the others take an SVD.

    Parameters
    ----------
    a : (n, k, k) float64, C-contiguous
        The blocks (overwritten).
    tol : float
        Relative cutoff, ``0 < tol < 1``.
    """
    if not isinstance(a, np.ndarray) or a.ndim != 3 or a.shape[1] != a.shape[2]:
        raise InputError(f"a: expected an (n, k, k) array, got {getattr(a, 'shape', type(a).__name__)}")
    if a.dtype != np.float64 or not a.flags.c_contiguous or not a.flags.writeable:
        raise InputError(f"a: expected a writeable C-contiguous float64 array, got {a.dtype}")
    tol = float(tol)
    if not 0.0 < tol < 1.0:
        raise InputError(f"tol: expected 0 < tol < 1, got {tol}")
    if a.size == 0:
        return
    rest = np.flatnonzero(_cholesky_inverses(a, tol))
    if rest.size:
        a[rest] = np.linalg.pinv(a[rest], rcond=tol)


@contextlib.contextmanager
def pyamg_block_pinv():
    """Within the block, pyamg's ``pyamg.util.linalg.pinv_array`` is :func:`block_pinv`.

    pyamg offers no hook for the block inverses of its energy smoothing, so the function is
    lent to it for one setup (:func:`surfkf.pyamg_lend.lend`).  Blocks pyamg passes that are not
    real float64 go to its own routine.
    """
    import pyamg.util.linalg as pyamg_linalg

    def pinv_array(a, tol=None):  # pyamg's contract: a (n, k, k) inverted in place, returns None
        if not (isinstance(a, np.ndarray) and a.dtype == np.float64 and a.ndim == 3 and a.shape[1] == a.shape[2]
                and a.shape[1] > 1 and a.flags.c_contiguous and a.flags.writeable):  # 1 x 1: pyamg's is vectorized
            return original(pyamg_linalg, "pinv_array")(a, tol)
        block_pinv(a, pyamg_linalg.set_tol(a.dtype) if tol is None else tol)
        return None

    with lend(pyamg_linalg, "pinv_array", pinv_array):
        yield
