"""Compiled setup of :class:`surfkf.solve.DiagonalGalerkin`: where each product lands in the coarse pattern.

``P^T diag(x) P = sum_i x_i p_i p_i^T`` puts, for every fine row ``i`` and every pair ``(a, b)``
of its nonzeros, ``p_ia p_ib x_i`` at entry ``(a, b)`` of the coarse pattern ``Z``.  Finding
those positions by sparse fancy indexing made the setup take 88-99 ms for a 40k-vertex thin
plate (1.7M pairs); binary searches in ``Z``'s sorted rows, in one compiled pass, take 10-18 ms
of the 48-56 ms it takes now (the rest is the sparse products for ``P^T C P``).
"""

from __future__ import annotations

import numpy as np

from .jit import compiled

__all__ = ["pair_positions", "pattern_positions"]


@compiled
def _lower_bound(Zi, lo, hi, b):
    """First position in ``Zi[lo:hi]`` (sorted) holding a value ``>= b`` (``hi`` if none)."""
    while lo < hi:
        mid = (lo + hi) // 2
        if Zi[mid] < b:
            lo = mid + 1
        else:
            hi = mid
    return lo


@compiled
def pair_positions(Pp, Pi, Px, Zp, Zi):
    """``T^T`` of :class:`surfkf.solve.DiagonalGalerkin` in csr: ``(indptr, positions, values)``.

    Row ``i`` holds, for each pair ``(a, b)`` of row ``i``'s nonzeros in ``P`` (row-major over
    the pairs; ``P``'s rows sorted), the position of ``(a, b)`` in ``Z`` and ``p_ia p_ib``.  A pair missing from
    ``Z`` gets position -1 (the caller rejects it).  Positions are int32 (half the bytes of
    the map the per-frame mat-vec reads), so ``Z`` must have fewer than 2^31 entries.
    """
    n = Pp.size - 1
    indptr = np.zeros(n + 1, np.int64)
    for i in range(n):
        c = Pp[i + 1] - Pp[i]
        indptr[i + 1] = indptr[i] + c * c
    pos = np.empty(indptr[n], np.int32)  # the caller keeps Z.nnz < 2^31
    val = np.empty(indptr[n])
    for i in range(n):
        out = indptr[i]
        for s in range(Pp[i], Pp[i + 1]):
            a = Pi[s]
            lo, end = Zp[a], Zp[a + 1]
            for t in range(Pp[i], Pp[i + 1]):
                # P's row is sorted: each b lies right of the previous one in Z's row a
                b = Pi[t]
                lo = _lower_bound(Zi, lo, end, b)
                pos[out] = lo if lo < end and Zi[lo] == b else -1
                val[out] = Px[s] * Px[t]
                out += 1
    return indptr, pos, val


@compiled
def pattern_positions(Ap, Ai, Zp, Zi):
    """Position in ``Z`` of every entry of the sorted csr pattern ``(Ap, Ai)`` (-1 where ``Z`` lacks it)."""
    pos = np.empty(Ai.size, np.int64)
    for a in range(Ap.size - 1):
        lo, end = Zp[a], Zp[a + 1]
        for s in range(Ap[a], Ap[a + 1]):  # sorted: each entry lies right of the previous one
            lo = _lower_bound(Zi, lo, end, Ai[s])
            pos[s] = lo if lo < end and Zi[lo] == Ai[s] else -1
    return pos
