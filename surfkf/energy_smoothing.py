"""Energy-minimizing prolongation smoothing in one compiled loop, for pyamg's setup.

Smoothed aggregation with energy-minimizing prolongation smoothing (pyamg's
``energy_prolongation_smoother``, the hierarchy :class:`surfkf.solve.MapSolver` builds for thin
plates) smooths the tentative prolongator ``T`` by a few CG iterations on ``A T = 0``, with
``T``'s sparsity confined to a pattern and its action on the near-null space kept
(``U B = 0`` for every update ``U``, projected out row block by row block).  pyamg runs that CG
on scipy BSR matrices: every iteration allocates new ones for ``T + alpha P``, ``R - alpha AP``,
``Z + beta P`` and the Frobenius products.  On a 10k-vertex thin plate that loop took 28 ms
on the finest level and 5 ms on the next, 33 of the 54 ms of the whole setup.

:func:`cg_prolongation_smoothing` is the same iteration (pyamg 5's
``pyamg.aggregation.smooth.cg_prolongation_smoothing``, diagonal 'local' weighting, no root
nodes) on arrays of the pattern's blocks, in one compiled pass per iteration; other cases go to
pyamg's own.  :func:`pyamg_energy_smoothing` lends it to pyamg for one setup.  Measured on the
filter's thin plates (every level of one setup): 33 -> 28 ms at 10k vertices, 131 -> 106 ms
at 40k, the same prolongators to rounding, which rows where the near-null space is nearly
rank-deficient on the pattern amplify (3e-11 relative at 10k, 4e-9 at 40k, where a coarse
level's prefilter can then flip a tie).  Most of what is left is the
pattern-restricted product ``A X`` itself (5 per level), bound by its scattered reads as
pyamg's C++ is; precomputing its terms or accumulating densely was no faster.
"""

from __future__ import annotations

import contextlib

import numpy as np
import scipy.sparse as sp

from .galerkin_kernel import _lower_bound
from .jit import compiled
from .pyamg_lend import lend, original

__all__ = ["cg_prolongation_smoothing", "pyamg_energy_smoothing"]


@compiled
def _incomplete_product(a_indptr, a_indices, a_data, s_indptr, s_indices, x, out, pos):
    """``out = (A X)`` on the pattern ``S`` (blocks of ``A X`` outside it are not formed)."""
    br, bc = x.shape[1], x.shape[2]
    for p in range(out.shape[0]):
        for r in range(br):
            for c in range(bc):
                out[p, r, c] = 0.0
    for i in range(s_indptr.size - 1):
        for p in range(s_indptr[i], s_indptr[i + 1]):
            pos[s_indices[p]] = p
        for a in range(a_indptr[i], a_indptr[i + 1]):
            k = a_indices[a]
            for q in range(s_indptr[k], s_indptr[k + 1]):
                p = pos[s_indices[q]]
                if p < 0:
                    continue
                for r in range(br):
                    for c in range(bc):
                        s = 0.0
                        for m in range(br):
                            s += a_data[a, r, m] * x[q, m, c]
                        out[p, r, c] += s
        for p in range(s_indptr[i], s_indptr[i + 1]):
            pos[s_indices[p]] = -1


@compiled
def _satisfy_constraints(s_indptr, s_indices, u, Bb, BtBinv):
    """``U_i -= (U B)_i (B_i^T B_i)^+ B_i^T`` for every row block ``i``: then ``U B = 0``."""
    br, bc, k = u.shape[1], u.shape[2], Bb.shape[2]
    UB = np.zeros((br, k))
    G = np.zeros((br, k))
    for i in range(s_indptr.size - 1):
        for r in range(br):
            for m in range(k):
                UB[r, m] = 0.0
        for p in range(s_indptr[i], s_indptr[i + 1]):
            J = s_indices[p]
            for r in range(br):
                for c in range(bc):
                    v = u[p, r, c]
                    for m in range(k):
                        UB[r, m] += v * Bb[J, c, m]
        for r in range(br):
            for m in range(k):
                s = 0.0
                for l in range(k):
                    s += UB[r, l] * BtBinv[i, l, m]
                G[r, m] = s
        for p in range(s_indptr[i], s_indptr[i + 1]):
            J = s_indices[p]
            for r in range(br):
                for c in range(bc):
                    s = 0.0
                    for m in range(k):
                        s += G[r, m] * Bb[J, c, m]
                    u[p, r, c] -= s


@compiled
def _smooth(a_indptr, a_indices, a_data, s_indptr, s_indices, t, Bb, BtBinv, maxiter, tol):
    """pyamg's CG on ``A T = 0`` over the pattern's blocks; ``t`` (T on the pattern) updated in place."""
    nbr, br, bc = s_indptr.size - 1, t.shape[1], t.shape[2]
    nbc = Bb.shape[0]
    # 'local' weighting: the inverse Gershgorin bound of each scalar row, sum_j |a_rj|
    dinv = np.zeros(nbr * br)
    for i in range(nbr):
        for a in range(a_indptr[i], a_indptr[i + 1]):
            for r in range(br):
                for m in range(br):
                    dinv[i * br + r] += abs(a_data[a, r, m])
    for r in range(dinv.size):
        if dinv[r] != 0.0:
            dinv[r] = 1.0 / dinv[r]
    pos = np.full(nbc, -1, np.int32)
    shape = (t.shape[0], br, bc)
    R = np.empty(shape)
    _incomplete_product(a_indptr, a_indices, a_data, s_indptr, s_indices, t, R, pos)
    # flat views for the elementwise steps (single loops: the same work, far less to compile)
    tf, Rf = t.reshape(-1), R.reshape(-1)
    for e in range(Rf.size):
        Rf[e] = -Rf[e]
    _satisfy_constraints(s_indptr, s_indices, R, Bb, BtBinv)
    Z = np.empty(shape)
    P = np.zeros(shape)
    AP = np.empty(shape)
    Zf, Pf, APf = Z.reshape(-1), P.reshape(-1), AP.reshape(-1)
    oldsum = 0.0
    it = 0
    while it < maxiter:
        newsum = 0.0
        for i in range(nbr):
            for p in range(s_indptr[i], s_indptr[i + 1]):
                for r in range(br):
                    w = dinv[i * br + r]
                    for c in range(bc):
                        Z[p, r, c] = w * R[p, r, c]
                        newsum += R[p, r, c] * Z[p, r, c]
        if newsum < tol:
            break
        beta = 0.0 if it == 0 else newsum / oldsum
        for e in range(Pf.size):
            Pf[e] = Zf[e] + beta * Pf[e]
        oldsum = newsum
        _incomplete_product(a_indptr, a_indices, a_data, s_indptr, s_indices, P, AP, pos)
        _satisfy_constraints(s_indptr, s_indices, AP, Bb, BtBinv)
        pap = 0.0
        for e in range(Pf.size):
            pap += Pf[e] * APf[e]
        if pap == 0.0:  # A P = 0 on the pattern: no step (pyamg would divide by zero)
            break
        alpha = newsum / pap
        nonzero = False
        for e in range(Pf.size):
            tf[e] += alpha * Pf[e]
            Rf[e] -= alpha * APf[e]
            if Rf[e] != 0.0:
                nonzero = True
        it += 1
        if not nonzero:  # pyamg's residual is R's stored count, which drops zero blocks
            break
    return it


@compiled
def _embed(t_indptr, t_indices, t_data, s_indptr, s_indices, out):
    """``T``'s blocks at their places in the pattern ``S`` (``out`` zeroed); ``False`` if one has none."""
    for i in range(t_indptr.size - 1):
        lo, hi = s_indptr[i], s_indptr[i + 1]
        for q in range(t_indptr[i], t_indptr[i + 1]):
            J = t_indices[q]
            a = _lower_bound(s_indices, lo, hi, J)  # rows sorted
            if a == hi or s_indices[a] != J:
                return False
            for r in range(out.shape[1]):  # scalar loops: an array expression here compiles for seconds
                for c in range(out.shape[2]):
                    out[a, r, c] += t_data[q, r, c]
    return True


def _fast_case(A, T, B, BtBinv, pattern, weighting, Cpt_params) -> bool:
    mats = (A, T, pattern)
    if weighting != "local" or (Cpt_params is not None and Cpt_params[0]):
        return False
    if not all(sp.issparse(M) and M.format == "bsr" and M.dtype == np.float64 for M in mats):
        return False
    br, bc = T.blocksize
    if A.blocksize != (br, br) or pattern.blocksize != (br, bc) or pattern.shape != T.shape:
        return False
    if A.shape != (T.shape[0], T.shape[0]) or pattern.nnz == 0:
        return False
    B, BtBinv = np.asarray(B), np.asarray(BtBinv)
    k = B.shape[1] if B.ndim == 2 else -1
    return (B.dtype == np.float64 and B.shape[0] == T.shape[1] and BtBinv.dtype == np.float64
            and BtBinv.shape == (T.shape[0] // br, k, k))


def cg_prolongation_smoothing(A, T, B, BtBinv, pattern, maxiter, tol, weighting="local", Cpt_params=None):
    """pyamg's ``cg_prolongation_smoothing`` (same arguments, same result to rounding), compiled.

    Parameters
    ----------
    A : (N, N) bsr, blocks (b, b)
        The level's matrix.
    T : (N, M) bsr, blocks (b, c)
        Tentative prolongator (``T B = B_fine``).
    B : (M, k) float64
        Coarse near-null space.
    BtBinv : (N / b, k, k) float64
        ``(B_i^T B_i)^+`` per row block (``B_i``: ``B`` on the row's pattern).
    pattern : (N, M) bsr, blocks (b, c)
        Where the smoothed prolongator may have entries.
    maxiter : int
        CG iterations.
    tol : float
        The iteration stops once ``<R, D^-1 R>`` is below it (absolute, as pyamg's).
    weighting, Cpt_params
        As pyamg's; anything but 'local' weighting without root nodes, or non-float64 data,
        goes to pyamg's own function.

    Returns
    -------
    T : bsr, T's class
        The smoothed prolongator on ``pattern`` (its zero blocks are the caller's to drop, as
        pyamg's ``energy_prolongation_smoother`` does).
    """
    import pyamg.aggregation.smooth as smooth

    pyamg_cg = original(smooth, "cg_prolongation_smoothing")
    if not _fast_case(A, T, B, BtBinv, pattern, weighting, Cpt_params):
        return pyamg_cg(A, T, B, BtBinv, pattern, maxiter, tol, weighting, Cpt_params)
    br, bc = T.blocksize
    S = pattern
    if not S.has_sorted_indices or not T.has_sorted_indices:
        S, T = S.sorted_indices(), T.sorted_indices()
    s_indptr, s_indices = S.indptr, S.indices  # int32 (scipy's choice below 2^31 entries): half the bytes
    t = np.zeros((S.indices.size, br, bc))
    if not _embed(T.indptr, T.indices, np.ascontiguousarray(T.data),
                  s_indptr, s_indices, t):
        return pyamg_cg(A, T, B, BtBinv, pattern, maxiter, tol, weighting, Cpt_params)  # T outside the pattern
    Ai = A.sorted_indices() if not A.has_sorted_indices else A
    Bb = np.ascontiguousarray(np.asarray(B).reshape(T.shape[1] // bc, bc, -1))
    _smooth(Ai.indptr, Ai.indices, np.ascontiguousarray(Ai.data),
            s_indptr, s_indices, t, Bb, np.ascontiguousarray(BtBinv), int(maxiter), float(tol))
    return type(T)((t, S.indices.copy(), S.indptr.copy()), shape=T.shape)


@contextlib.contextmanager
def pyamg_energy_smoothing():
    """Within the block, pyamg's energy smoothing runs :func:`cg_prolongation_smoothing`."""
    import pyamg.aggregation.smooth as smooth

    with lend(smooth, "cg_prolongation_smoothing", cg_prolongation_smoothing):
        yield
