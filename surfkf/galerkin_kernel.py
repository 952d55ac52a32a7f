"""Compiled setup of :class:`surfkf.solve.DiagonalGalerkin`: where each product lands in the coarse pattern.

``P^T diag(x) P = sum_i x_i p_i p_i^T`` puts, for every fine row ``i`` and every pair ``(a, b)``
of its nonzeros, ``p_ia p_ib x_i`` at entry ``(a, b)`` of the coarse pattern ``Z``.  Finding
those positions by sparse fancy indexing made the setup take 88-99 ms for a 40k-vertex thin
plate (1.7M pairs); binary searches in ``Z``'s sorted rows, in one compiled pass, take 10-18 ms
of the 48-56 ms it takes now (the rest is the sparse products for ``P^T C P``).

:func:`triple_product` forms the coarser levels' ``R A P`` of every update on patterns found
once (:class:`surfkf.solve.GalerkinProduct`): 2.0 against 8.1 ms for a 40k-vertex filter's
second coarse level (scipy's product finds the pattern again every time).
"""

from __future__ import annotations

import numpy as np

from .jit import compiled

__all__ = ["pair_positions", "pattern_positions", "triple_product"]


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


@compiled
def _product_on_pattern(Lp, Li, Lx, Mp, Mi, Mx, Op, Oi, acc):
    """``L M``'s values on its pattern ``(Op, Oi)``, row by row (``acc``: zeros, left zero)."""
    out = np.empty(Oi.size)
    for a in range(Lp.size - 1):
        for p in range(Lp[a], Lp[a + 1]):
            v = Lx[p]
            for q in range(Mp[Li[p]], Mp[Li[p] + 1]):
                acc[Mi[q]] += v * Mx[q]
        for t in range(Op[a], Op[a + 1]):
            out[t] = acc[Oi[t]]
            acc[Oi[t]] = 0.0
    return out


@compiled
def triple_product(Ap, Ai, Ax, Pp, Pi, Px, Rp, Ri, Rx, Bp, Bi, Cp, Ci, nc):
    """``R A P``'s values on its pattern ``(Cp, Ci)``, through ``B = A P`` on ``(Bp, Bi)``.

    The numeric half of a sparse product (Gustavson's, with a dense accumulator of the ``nc``
    coarse columns): the patterns, which hold every structural product, are the caller's.
    """
    acc = np.zeros(nc)
    Bx = _product_on_pattern(Ap, Ai, Ax, Pp, Pi, Px, Bp, Bi, acc)
    return _product_on_pattern(Rp, Ri, Rx, Bp, Bi, Bx, Cp, Ci, acc)
