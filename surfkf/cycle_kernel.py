"""Compiled level operations of :class:`surfkf.solve.VCycle`: smoothing, residual, transfers.

One level of a V-cycle is a symmetric Gauss-Seidel sweep from zero, the residual restricted to
the next level, and, on the way up, the coarse correction followed by a second sweep: two
loops over the level's csr arrays (:func:`smooth_restrict`, :func:`correct_smooth`) where
pyamg's cycle makes four ``gauss_seidel`` calls and three scipy mat-vecs.  One V-cycle of a
40k-vertex filter takes 4.3 ms against 6.4 ms (1.04 against 1.67 ms at 10k), with the same CG
iterations, because

* the column indices are read as unsigned integers, so numba indexes without the wrap-around
  test a signed index needs (a forward and a backward sweep, float32, 40k-vertex thin plate:
  1.79 against 3.39 ms with signed indices; pyamg's 2.8 ms);
* each row's update is ``x_i += (b_i - A_i x) / a_ii`` with the inverse diagonal found once per
  matrix (:func:`prepare`), not a test for the diagonal on every entry (1.48 against 1.97 ms;
  pyamg's 2.1 ms);
* the sweep from zero reads only the entries left of the diagonal, and the residual after the
  backward sweep comes from that sweep's changes, again from the left entries only: two
  passes over the matrix where sweep, sweep and residual take three;
* ``P^T r`` is scattered from ``P``'s rows as each residual is formed: neither ``R`` nor the
  residual vector is stored.

The arithmetic is that of pyamg's sweeps to rounding (the same row order; float32
accumulation in a float32 cycle).  numba compiles the loops on first use and caches them
(:func:`surfkf.jit.compiled`).
"""

from __future__ import annotations

import numpy as np

from .jit import compiled

__all__ = ["prepare", "smooth_restrict", "correct_smooth"]


@compiled
def _prepare(ptr, idx, data, c, val, dinv, diag, split, dpos):
    for i in range(ptr.size - 1):
        d = 0.0
        first = ptr[i + 1]
        pos = -1
        for p in range(ptr[i], ptr[i + 1]):
            v = data[p] * c
            val[p] = v
            j = idx[p]
            if j == i:
                d += v  # duplicates are summed, as in a product
                pos = p if pos == -1 else -2  # -2: a diagonal stored twice has no one position
            if j >= i and first == ptr[i + 1]:
                first = p
        dinv[i] = 1.0 / d if d > 0.0 else 0.0
        diag[i] = d
        split[i] = first
        dpos[i] = pos


@compiled
def _prepare_on_pattern(data, c, dpos, val, dinv, diag):
    # the pattern's split and diagonal positions known: a streaming conversion, no search
    for p in range(data.shape[0]):
        val[p] = data[p] * c
    for i in range(dpos.shape[0]):
        q = dpos[i]
        d = data[q] * c if q >= 0 else 0.0
        dinv[i] = 1.0 / d if d > 0.0 else 0.0
        diag[i] = d


def prepare(ptr, idx, data, c: float, dtype, known=None):
    """``c A``'s values in ``dtype``, its diagonal and inverse diagonal, where each row's lower part ends.

    Parameters
    ----------
    ptr, idx : unsigned csr index arrays (:func:`surfkf.jit.unsigned`), sorted rows
    data : (nnz,) float64
    c : float
        Scale (a power of two: exact).
    dtype : {float32, float64}
    known : (split, dpos), optional
        What an earlier call returned for the same pattern (``ptr``, ``idx``), with no
        diagonal stored twice (``dpos >= -1``): then only the values are converted, without
        the search for each row's diagonal (1.19 against 0.15 ms on a 40k-vertex filter's
        795k entries), with the same results.

    Returns
    -------
    val : (nnz,) dtype
    dinv : (n,) dtype
        0 where ``a_ii <= 0``, so a sweep leaves that row alone (pyamg skips a zero diagonal;
        an SPD matrix has none).
    diag : (n,) dtype
    split : (n,) same type as ``ptr``
        Row ``i``'s entries left of the diagonal are ``ptr[i]:split[i]``.
    dpos : (n,) int64
        Position of row ``i``'s diagonal entry, -1 if none is stored, -2 if it is stored twice.
    """
    n = ptr.shape[0] - 1
    val = np.empty(data.shape[0], dtype=dtype)
    dinv, diag = np.empty(n, dtype=dtype), np.empty(n, dtype=dtype)
    data = np.ascontiguousarray(data, dtype=np.float64)
    if known is not None:
        split, dpos = known
        _prepare_on_pattern(data, float(c), dpos, val, dinv, diag)
        return val, dinv, diag, split, dpos
    split = np.empty(n, dtype=ptr.dtype)
    dpos = np.empty(n, dtype=np.int64)
    _prepare(ptr, idx, data, float(c), val, dinv, diag, split, dpos)
    return val, dinv, diag, split, dpos


@compiled
def smooth_restrict(ptr, idx, val, dinv, diag, split, x, b, pptr, pidx, pval, bc):
    """Symmetric Gauss-Seidel on ``A x = b`` from ``x = 0`` (``x`` overwritten), then ``bc = P^T (b - A x)``.

    Two passes over the matrix where a sweep from zero, a sweep back and the residual take
    three: the forward sweep from zero reads only the entries left of the diagonal (those on
    the right multiply zeros), and the residual after the backward sweep is
    ``r_i = (s_i - a_ii d_i) - sum_{j<i} a_ij d_j`` with ``d`` the backward sweep's changes
    and ``s_i`` row ``i``'s residual when it was swept (the row was then solved; only its left
    neighbours moved after it), again the left entries only.
    """
    n = ptr.size - 1
    for i in range(n):  # forward from zero
        s = b[i]
        for p in range(ptr[i], split[i]):
            s -= val[p] * x[idx[p]]
        x[i] = s * dinv[i]
    d = np.empty_like(x)
    e = np.empty_like(x)
    for k in range(n):  # backward
        i = n - 1 - k
        s = b[i]
        for p in range(ptr[i], ptr[i + 1]):
            s -= val[p] * x[idx[p]]
        di = s * dinv[i]
        x[i] += di
        d[i] = di
        e[i] = s - diag[i] * di  # what remains of row i once solved (rounding; s if left alone)
    bc[:] = 0.0
    for i in range(n):
        r = e[i]
        for p in range(ptr[i], split[i]):
            r -= val[p] * d[idx[p]]
        for q in range(pptr[i], pptr[i + 1]):
            bc[pidx[q]] += pval[q] * r


@compiled
def _sweeps(ptr, idx, val, dinv, x, b):
    n = ptr.size - 1
    for i in range(n):  # forward
        s = b[i]
        for p in range(ptr[i], ptr[i + 1]):
            s -= val[p] * x[idx[p]]
        x[i] += s * dinv[i]
    for k in range(n):  # backward
        i = n - 1 - k
        s = b[i]
        for p in range(ptr[i], ptr[i + 1]):
            s -= val[p] * x[idx[p]]
        x[i] += s * dinv[i]


@compiled
def correct_smooth(pptr, pidx, pval, xc, ptr, idx, val, dinv, x, b):
    """``x += P xc``, then symmetric Gauss-Seidel on ``A x = b`` (in place)."""
    for i in range(pptr.size - 1):
        s = x[i]
        for q in range(pptr[i], pptr[i + 1]):
            s += pval[q] * xc[pidx[q]]
        x[i] = s
    _sweeps(ptr, idx, val, dinv, x, b)
