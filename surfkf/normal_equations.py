"""The data information ``W = H^T R^-1 H`` (eq. 27) accumulated on a fixed sparsity pattern.

A frame's rows couple only the nodes of one element (a triangle's three corners), so ``W``'s
pattern lies inside that of the prior stiffness ``K_s`` (which couples each node with its
element neighbours, or more).  Accumulating ``W`` straight into ``K_s``'s pattern replaces
two sparse matrix products and a sparse sum per frame (transpose, ``H^T R^-1 H``, ``K + W``:
3.8-5 ms on a 10k-node frame of 25k rows) by one pass over the rows (1.5-1.9 ms with a
thin-plate prior), and the system matrix is ``K_s``'s pattern with new values.

:func:`information_on_elements` does the same for rows that name their element (a triangle),
through the element's ``k x k`` positions in the pattern found once (:func:`element_positions`):
no search per frame, 2.8 against 7.8 ms on a 40k-vertex depth frame (97k rows; 0.32 against
1.2 ms at 10k).

:func:`system_on_pattern` then forms ``K_s + S' + W`` and ``W``'s row sums (the lumped data
information) in one more pass over the pattern.

numba compiles the loops on first use and caches them (:func:`surfkf.jit.compiled`).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from .errors import InputError
from .galerkin_kernel import _lower_bound
from .jit import compiled

__all__ = ["element_positions", "information_on_elements", "information_on_pattern", "lumped_information",
           "positions_fit", "system_on_pattern"]

#: Longest row of ``H`` accumulated in place (a triangle's row has 3 entries).
MAX_ROW = 64


@compiled
def _accumulate(Hp, Hi, Hx, ri, Ap, Ai, nnz):
    """``W``'s values on the pattern ``(Ap, Ai)`` (sorted rows), or an empty array if it misses an entry.

    Consecutive rows on the same nodes (the samples of one triangle) are summed into one local
    block, which finds its positions and is added to ``W`` once: the searches and the scattered
    writes, not the products, are the cost.  A row of more than ``MAX_ROW`` entries is reported
    as a miss (the caller's sparse products handle it).
    """
    W = np.zeros(nnz)
    cap = MAX_ROW
    block = np.zeros(cap * cap)
    cols = np.full(cap, -1, np.int64)
    c_run = 0  # entries per row of the current run (0: no run yet)
    last = Hp.size - 1
    for i in range(Hp.size):
        # signed arithmetic: numba would take uint64 (int64 indices viewed unsigned) minus int64 as float
        p0 = np.int64(Hp[i]) if i < last else 0
        c = np.int64(Hp[i + 1]) - p0 if i < last else -1  # -1: past the last row, flush
        same = c == c_run
        if same:
            for p in range(c):
                if Hi[p0 + p] != cols[p]:
                    same = False
                    break
        if not same:
            for p in range(c_run):  # flush the run: its block's positions, found once
                lo, length = Ap[cols[p]], Ap[cols[p] + 1] - Ap[cols[p]]
                for q in range(c_run):
                    b = cols[q]
                    base, m = lo, length
                    while m > 1:  # branch-free lower bound: the row's length fixes the steps
                        half = m >> 1
                        base = base + half if Ai[base + half] <= b else base
                        m -= half
                    if m < 1 or Ai[base] != b:
                        return np.zeros(0)
                    W[base] += block[p * c_run + q]
                    block[p * c_run + q] = 0.0
            if i == last:
                break
            if c > cap:
                return np.zeros(0)
            for p in range(c):
                cols[p] = Hi[p0 + p]
            c_run = c
        for p in range(c):
            va = Hx[p0 + p] * ri[i]
            for q in range(c):
                block[p * c + q] += va * Hx[p0 + q]
    return W


def information_on_pattern(H: sp.csr_matrix, rinv: np.ndarray, pattern: sp.csr_matrix) -> np.ndarray | None:
    """``H^T diag(rinv) H`` as values on the pattern of ``pattern``.

    Parameters
    ----------
    H : (m, n) csr_matrix
        Measurement matrix (duplicate entries in a row are summed, as in a product).
    rinv : (m,) float64
        Row weights (the diagonal of ``R^-1``).
    pattern : (n, n) csr_matrix
        Sorted indices; its index arrays define the output's positions.

    Returns
    -------
    (pattern.nnz,) float64 or None
        ``W.data`` on ``pattern``'s positions (``csr_matrix((W, pattern.indices,
        pattern.indptr))`` is ``H^T diag(rinv) H``), or ``None`` when ``W`` has an entry outside
        the pattern (or a row of ``H`` has more than ``MAX_ROW`` entries).

    Raises
    ------
    InputError
        Not csr, mismatched shapes, malformed row pointers, column indices out of range, or
        unsorted ``pattern``.
    """
    if not (sp.issparse(H) and H.format == "csr") or not (sp.issparse(pattern) and pattern.format == "csr"):
        raise InputError(f"H and pattern: expected csr matrices, got {type(H).__name__} and {type(pattern).__name__}")
    m, n = H.shape
    if pattern.shape != (n, n):
        raise InputError(f"pattern: expected shape ({n}, {n}) for H of shape {H.shape}, got {pattern.shape}")
    rinv = np.ascontiguousarray(rinv, dtype=np.float64)
    if rinv.shape != (m,):
        raise InputError(f"rinv: expected shape ({m},) (one weight per row of H), got {rinv.shape}")
    # the loop reads without bounds checks: a well-formed H only
    ip = H.indptr
    if ip[0] != 0 or ip[-1] > H.indices.size or (m and np.diff(ip).min() < 0):
        raise InputError("H: malformed csr row pointers (not non-decreasing from 0 within the stored entries)")
    if H.nnz and (H.indices[: ip[-1]].min() < 0 or H.indices[: ip[-1]].max() >= n):
        raise InputError(f"H: column indices outside [0, {n})")
    if not pattern.has_sorted_indices:
        raise InputError("pattern: expected sorted column indices")
    if pattern.nnz == 0:
        return np.zeros(0) if H.nnz == 0 else None
    # index arrays viewed unsigned (validated non-negative above; csr pointers are): numba then
    # indexes without wrap-around tests, 7.6 against 10.3 ms on a 40k-vertex frame's 97k rows
    from .jit import unsigned

    W = _accumulate(unsigned(H.indptr), unsigned(H.indices), np.ascontiguousarray(H.data, dtype=np.float64), rinv,
                    unsigned(pattern.indptr), unsigned(pattern.indices), int(pattern.nnz))
    return W if W.size == pattern.nnz else None


@compiled
def _element_positions(E, Ap, Ai):
    t, k = E.shape
    pos = np.empty((t, k * k), np.int64)
    for e in range(t):
        for a in range(k):
            r = E[e, a]
            for b in range(k):
                c = E[e, b]
                p = _lower_bound(Ai, Ap[r], Ap[r + 1], c)
                pos[e, a * k + b] = p if p < Ap[r + 1] and Ai[p] == c else -1
    return pos


def element_positions(E, pattern: sp.csr_matrix) -> np.ndarray:
    """Where each element's couplings lie in a sorted csr pattern.

    Parameters
    ----------
    E : (t, k) int64
        Elements as node tuples (e.g. a mesh's triangles), nodes in ``[0, n)``.
    pattern : (n, n) csr_matrix
        Sorted indices.

    Returns
    -------
    (t, k * k) int64
        Position in ``pattern`` of entry ``(E[e, a], E[e, b])`` at column ``a k + b`` of row ``e``;
        -1 where the pattern has no such entry.
    """
    E = np.asarray(E)
    if not np.issubdtype(E.dtype, np.integer):
        raise InputError(f"E: expected integer node indices, got {E.dtype}")
    E = np.ascontiguousarray(E, dtype=np.int64)
    n = pattern.shape[0]
    if E.ndim != 2 or (E.size and (E.min() < 0 or E.max() >= n)):
        raise InputError(f"E: expected (t, k) node indices in [0, {n}), got shape {E.shape}")
    if not pattern.has_sorted_indices:
        raise InputError("pattern: expected sorted column indices")
    return _element_positions(E, pattern.indptr, pattern.indices)


@compiled
def _positions_fit(pos, E, Ap, Ai):
    t, k = E.shape
    for e in range(t):
        for a in range(k):
            r = E[e, a]
            lo, hi = Ap[r], Ap[r + 1]
            for b in range(k):
                p = pos[e, a * k + b]
                if p < lo or p >= hi or Ai[p] != E[e, b]:
                    return False
    return True


def positions_fit(positions, E, pattern: sp.csr_matrix) -> bool:
    """Whether ``positions`` are :func:`element_positions` of ``E`` on ``pattern`` (one pass, no search).

    Parameters
    ----------
    positions : (t, k * k) int64
    E : (t, k) int64
        Node indices in ``[0, n)`` (checked by the caller).
    pattern : (n, n) csr_matrix
    """
    positions = np.ascontiguousarray(positions, dtype=np.int64)
    E = np.ascontiguousarray(E, dtype=np.int64)
    if positions.shape != (E.shape[0], E.shape[1] ** 2):
        return False
    return bool(_positions_fit(positions, E, pattern.indptr, pattern.indices))


@compiled
def _accumulate_elements(element, Hp, Hi, Hx, ri, E, pos, nnz):
    W = np.zeros(nnz)
    m = element.size
    k = E.shape[1]
    block = np.zeros(k * k)
    cur = -1
    for i in range(m + 1):
        e = element[i] if i < m else -1
        if e != cur:  # flush the run of rows on element `cur`
            if cur >= 0:
                for q in range(k * k):
                    W[pos[cur, q]] += block[q]
                    block[q] = 0.0
            if i == m:
                break
            cur = e
        p0 = Hp[i]
        if Hp[i + 1] - p0 != k:
            return np.zeros(0)
        for a in range(k):
            if Hi[p0 + a] != E[e, a]:
                return np.zeros(0)
        w = ri[i]
        for a in range(k):
            va = Hx[p0 + a] * w
            for b in range(k):
                block[a * k + b] += va * Hx[p0 + b]
    return W


def information_on_elements(H: sp.csr_matrix, rinv: np.ndarray, element: np.ndarray, E: np.ndarray,
                            positions: np.ndarray, nnz: int) -> np.ndarray | None:
    """``H^T diag(rinv) H`` on a pattern, for rows on the nodes of one element each.

    Parameters
    ----------
    H : (m, n) csr_matrix
        Row ``i`` holds exactly the ``k`` entries of columns ``E[element[i]]``, in that order.
    rinv : (m,) float64
    element : (m,) int64
        Each row's element, in ``[0, t)``; the rows of one element best consecutive (each run
        is added to ``W`` once).
    E : (t, k) int64
        The elements (:func:`element_positions`).
    positions : (t, k * k) int64
        :func:`element_positions` of ``E`` on the pattern, without -1 (checked: the loop
        writes there).
    nnz : int
        Entries of the pattern.

    Returns
    -------
    (nnz,) float64 or None
        ``W``'s values on the pattern (zeros for no rows), or ``None`` when a row is not on its
        element's nodes (the caller then takes :func:`information_on_pattern`).
    """
    E = np.asarray(E)
    if E.ndim != 2 or not np.issubdtype(E.dtype, np.integer):
        raise InputError(f"E: expected (t, k) integer node indices, got {E.dtype} of shape {E.shape}")
    positions = np.asarray(positions)
    t, k = E.shape
    if positions.shape != (t, k * k) or not np.issubdtype(positions.dtype, np.integer):
        raise InputError(f"positions: expected ({t}, {k * k}) integers for E of shape {E.shape}, got "
                         f"{positions.dtype} of shape {positions.shape}")
    if positions.size and (positions.min() < 0 or positions.max() >= nnz):  # the loop writes there unchecked
        raise InputError(f"positions: expected positions in [0, {nnz}) (element_positions' -1: a missing coupling)")
    return _information_on_elements(H, rinv, element, np.ascontiguousarray(E, dtype=np.int64),
                                    np.ascontiguousarray(positions, dtype=np.int64), int(nnz))


def _information_on_elements(H, rinv, element, E, positions, nnz: int):
    """:func:`information_on_elements` for ``E`` and ``positions`` checked once by the caller (the filter)."""
    if not (sp.issparse(H) and H.format == "csr"):
        raise InputError(f"H: expected a csr matrix, got {type(H).__name__}")
    m = H.shape[0]
    rinv = np.ascontiguousarray(rinv, dtype=np.float64)
    element = np.ascontiguousarray(element, dtype=np.int64)
    if rinv.shape != (m,) or element.shape != (m,):
        raise InputError(f"rinv, element: expected shape ({m},) (one per row of H), got {rinv.shape}, {element.shape}")
    t, k = E.shape
    if m == 0:
        return np.zeros(nnz)
    if element.min() < 0 or element.max() >= t:
        raise InputError(f"element: expected indices in [0, {t})")
    # rows of k entries each, checked row by row in the loop, end at k m: then no read passes it
    if H.indptr[0] != 0 or H.indptr[-1] != k * m or H.indices.size < k * m:
        return None
    W = _accumulate_elements(element, H.indptr, H.indices, np.ascontiguousarray(H.data, dtype=np.float64), rinv,
                             E, positions, int(nnz))
    return W if W.size == nnz else None


@compiled
def _system(kd_data, indptr, diag_pos, diag, W, A, rowsum):
    for i in range(indptr.size - 1):
        acc = 0.0
        for p in range(indptr[i], indptr[i + 1]):
            w = W[p]
            A[p] = kd_data[p] + w
            acc += abs(w)
        rowsum[i] = acc
        d = diag_pos[i]
        A[d] = diag[i] + W[d]


def system_on_pattern(data, indptr, diag_pos, diag, W):
    """The update matrix's values ``C + W`` with the diagonal ``diag + W_ii``, and ``W``'s row sums of ``|W|``.

    One pass over the pattern instead of a copy, a scatter, a sum and a segmented reduction
    (the filter's ``K_s + S' + W`` and its lumped data information, eq. 27).

    Parameters
    ----------
    data : (nnz,) float64
        The fixed part's values on the pattern (its diagonal entries are replaced).
    indptr : (n + 1,) int
        The pattern's row pointers (every row holds its diagonal).
    diag_pos : (n,) int
        Position of each row's diagonal entry.
    diag : (n,) float64
        The new diagonal, before ``W``'s.
    W : (nnz,) float64
        ``W``'s values on the pattern (:func:`information_on_pattern`).

    Returns
    -------
    A : (nnz,) float64
    rowsum : (n,) float64
        ``sum_j |W_ij|``.
    """
    n = indptr.size - 1
    data, W, diag = (np.ascontiguousarray(a, dtype=np.float64) for a in (data, W, diag))
    if data.shape != W.shape or data.shape != (int(indptr[-1]),) or diag.shape != (n,) or np.shape(diag_pos) != (n,):
        raise InputError(f"system_on_pattern: expected data and W of {int(indptr[-1])} values and diag, diag_pos "
                         f"of {n}, got {data.shape}, {W.shape}, {diag.shape}, {np.shape(diag_pos)}")
    if n and (np.min(diag_pos) < 0 or np.max(diag_pos) >= data.size):  # the loop reads unchecked
        raise InputError(f"diag_pos: expected positions in [0, {data.size})")
    A = np.empty_like(data)
    rowsum = np.empty(n)
    _system(data, indptr, diag_pos, diag, W, A, rowsum)
    return A, rowsum



@compiled
def _row_lumps(Hp, Hi, Hx, ri, n, diagonal):
    out = np.zeros(n)
    for i in range(Hp.size - 1):
        p0, p1 = Hp[i], Hp[i + 1]
        if diagonal:
            for p in range(p0, p1):
                out[Hi[p]] += ri[i] * Hx[p] * Hx[p]
        else:
            s = 0.0
            for p in range(p0, p1):
                s += abs(Hx[p])
            s *= ri[i]
            for p in range(p0, p1):
                out[Hi[p]] += abs(Hx[p]) * s
    return out


def lumped_information(H: sp.csr_matrix, rinv: np.ndarray, rule: str = "rowsum") -> np.ndarray:
    """A diagonal lumping of ``W = H^T diag(rinv) H`` without forming it (one pass over the rows).

    Parameters
    ----------
    H : (m, n) csr_matrix
        No repeated column within a row (then the rules below are ``W``'s).
    rinv : (m,) float64
        Non-negative row weights.
    rule : {'rowsum', 'diagonal'}
        Row sums of ``|H|^T diag(rinv) |H|`` (equal to those of ``|W|`` when each row's entries
        share a sign, as barycentric rows along outward normals do), or ``W``'s diagonal.

    Returns
    -------
    (n,) float64
    """
    if not (sp.issparse(H) and H.format == "csr"):
        raise InputError(f"H: expected a csr matrix, got {type(H).__name__}")
    if rule not in ("rowsum", "diagonal"):
        raise InputError(f"rule: expected 'rowsum' or 'diagonal', got {rule!r}")
    m, n = H.shape
    rinv = np.ascontiguousarray(rinv, dtype=np.float64)
    if rinv.shape != (m,):
        raise InputError(f"rinv: expected shape ({m},) (one per row of H), got {rinv.shape}")
    if H.indptr.size != m + 1 or H.indptr[0] != 0 or np.any(np.diff(H.indptr) < 0) \
            or min(H.indices.size, H.data.size) < H.indptr[-1] or (H.nnz and (H.indices.min() < 0 or H.indices.max() >= n)):  # the loop reads unchecked
        raise InputError("H: malformed csr structure (row pointers or column indices out of range)")
    return _lumped_information(H, rinv, rule)


def _lumped_information(H, rinv, rule: str) -> np.ndarray:
    """:func:`lumped_information` for a well-formed ``H`` and ``(m,)`` float64 ``rinv`` (the fuser's own rows)."""
    from .jit import unsigned

    return _row_lumps(unsigned(H.indptr), unsigned(H.indices), np.ascontiguousarray(H.data, dtype=np.float64),
                      np.ascontiguousarray(rinv, dtype=np.float64), H.shape[1], rule == "diagonal")
