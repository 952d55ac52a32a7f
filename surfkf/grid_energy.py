r"""Finite-difference stiffness matrices of deformable models on regular grids (Appendix A).

A grid of ``shape = (n_1, ..., n_p)`` nodes discretizes a parametric domain of dimension ``p``
(``p = 1``: curves/snakes, ``p = 2``: surfaces, ``p = 3``: volumes).  Nodes are numbered in C order,
like ``numpy.ravel``: node ``(i_1, ..., i_p)`` has index ``numpy.ravel_multi_index(i, shape)``.

The order-``m`` term of the generalized deformable model, eq. (32),

.. math::  E_m(u) = \sum_{|j|=m} \frac{m!}{j_1! \cdots j_p!} \int_\Omega w_j(x)
           \left| \frac{\partial^m u}{\partial x_1^{j_1} \cdots \partial x_p^{j_p}} \right|^2 dx,

is discretized as ``E_m(u) ~ u^T K u``, so that with the conventional factor of eq. (8) the
discrete energy ``1/2 u^T K u`` approximates ``1/2 E_m(u)``.  Every mixed derivative is the
Kronecker product of 1-D forward differences of order ``j_k`` divided by ``h_k ** j_k``; each
stencil contributes ``weight * cell volume prod(h) * (difference)^2`` (midpoint rule on the
staggered grid where that derivative lives).

Boundaries.  On an open axis only stencils that fit entirely inside the grid are used, which gives
the natural (free) boundary conditions of the continuum energy.  A periodic axis wraps around
(a closed snake is ``p = 1`` with ``periodic=True``).  With open axes the quadrature of a term
misses (or, along axes it does not differentiate, adds) boundary strips about half a stencil wide,
so energies converge like ``O(h)``; on periodic grids, and where the stencils tile the domain
exactly (the ``p = 1`` membrane), they converge like ``O(h^2)``.

Weights and anchors.  ``w_j`` is sampled at nodes.  Each stencil reads the weight at its *anchor*
node: per axis, the node at ``floor`` of the stencil centre.  A first difference between ``i`` and
``i + 1`` reads ``w[i]``; a centred second difference over ``i - 1, i, i + 1`` reads ``w[i]``; a
mixed ``xy`` difference over the cell ``(i, j) .. (i + 1, j + 1)`` reads ``w[i, j]``; a third
difference over ``i - 1 .. i + 2`` reads ``w[i]``.  Along axis ``k`` a stencil of order ``j_k``
anchored at ``a`` covers the nodes ``a - j_k // 2, ..., a - j_k // 2 + j_k``.

Which weights cut which continuity (``p = 1``, snake of eq. (2) with ``w1`` and ``w2``):

* ``w1[i] = 0`` removes the membrane (tension) link between nodes ``i`` and ``i + 1``;
* ``w2[i] = 0`` removes the bending term centred at node ``i``: a tangent discontinuity (crease)
  may form at node ``i``;
* a position discontinuity (tear) between ``i`` and ``i + 1`` needs ``w1[i] = 0``, ``w2[i] = 0``
  and ``w2[i + 1] = 0`` (every stencil that contains both nodes).

In ``p >= 2`` dimensions one node weight per order also switches off the derivatives *along* a
cut (e.g. ``u_yy`` on the column next to a tear in ``x``), because all multi-indices share it.
Eq. (32) has one weight function per multi-index ``j``, and so does this module: ``weights`` may
be a mapping ``{j: w_j}``.  :func:`tear_weights` and :func:`crease_weights` build such mappings that
remove exactly the stencils that straddle a tear or a crease, and nothing else, so users need not
know the anchoring rule.  After a tear the stiffness matrix is exactly the direct sum of the two
sides' own stiffness matrices.

The sparsity pattern of the returned matrices depends only on ``shape``, the orders and
``periodic`` -- never on the weights (zero weights leave explicit zeros) -- so a multigrid
hierarchy or symbolic factorization can be reused when weights change.

References
----------
R. Szeliski and D. Terzopoulos, "Physically-based and probabilistic models for computer vision",
eqs. (1)-(4), (8) and Appendix A, eqs. (32)-(34).
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence
from math import comb, factorial, prod
from numbers import Integral, Real

import numpy as np
import scipy.sparse as sp

from .errors import InputError
from .validate import as_points, as_positive

__all__ = [
    "multi_indices",
    "grid_stiffness",
    "membrane_energy_grid",
    "thin_plate_energy_grid",
    "deformable_energy_grid",
    "tear_weights",
    "crease_weights",
    "grid_coordinates",
    "grid_interpolation",
]

# Points this many cell widths outside an open axis are clamped onto it (round-off of x = o + i h).
_DOMAIN_TOL = 1e-9
# Rows per block when the offset table is transposed into CSR rows (bounds the temporaries).
_CHUNK_ROWS = 1 << 16


# --------------------------------------------------------------------------------------------
# Validation of grid descriptions
# --------------------------------------------------------------------------------------------


def _is_int(x) -> bool:
    return isinstance(x, Integral) and not isinstance(x, (bool, np.bool_))


def _as_shape(shape) -> tuple[int, ...]:
    if _is_int(shape):
        shape = (shape,)
    if not isinstance(shape, (Sequence, np.ndarray)) or isinstance(shape, str):
        raise InputError(f"shape: expected a tuple of positive ints, got {type(shape).__name__}")
    out = tuple(shape)
    if len(out) == 0 or not all(_is_int(n) for n in out):
        raise InputError(f"shape: expected a non-empty tuple of ints, got {out!r}")
    out = tuple(int(n) for n in out)
    if min(out) < 1:
        raise InputError(f"shape: every axis needs at least 1 node, got {out}")
    return out


def _as_order(order, name: str = "order") -> int:
    if not _is_int(order) or order < 1:
        raise InputError(f"{name}: expected an int >= 1, got {order!r}")
    return int(order)


def _per_axis_bool(x, p: int, name: str) -> tuple[bool, ...]:
    if isinstance(x, (bool, np.bool_)):
        return (bool(x),) * p
    if isinstance(x, (Sequence, np.ndarray)) and not isinstance(x, str):
        vals = tuple(x)
        if len(vals) == p and all(isinstance(v, (bool, np.bool_)) for v in vals):
            return tuple(bool(v) for v in vals)
        raise InputError(f"{name}: expected {p} bools (one per axis), got {vals!r}")
    raise InputError(f"{name}: expected a bool or a sequence of {p} bools, got {type(x).__name__}")


def _per_axis_float(x, p: int, name: str, *, positive: bool) -> np.ndarray:
    if isinstance(x, (Real, np.floating, np.integer)) and not isinstance(x, (bool, np.bool_)):
        vals = [x] * p
    elif isinstance(x, (Sequence, np.ndarray)) and not isinstance(x, str):
        vals = list(np.asarray(x).ravel()) if isinstance(x, np.ndarray) else list(x)
        if len(vals) != p:
            raise InputError(f"{name}: expected a scalar or {p} values (one per axis), got {len(vals)}")
    else:
        raise InputError(f"{name}: expected a scalar or {p} numbers, got {type(x).__name__}")
    if positive:
        return np.array([as_positive(v, f"{name}[{k}]") for k, v in enumerate(vals)])
    try:
        a = np.array(vals, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{name}: expected numbers, got {vals!r}") from None
    if not np.isfinite(a).all():
        raise InputError(f"{name}: expected finite numbers, got {a.tolist()}")
    return a


def _require_extent(shape, periodic, need: int, why: str) -> None:
    for k, (n, per) in enumerate(zip(shape, periodic)):
        if n < need:
            kind = "periodic" if per else "open"
            raise InputError(
                f"shape: axis {k} ({kind}) has {n} nodes, but {why} needs at least {need} nodes "
                f"per axis (shape {tuple(shape)})"
            )


def _grid(shape, spacing, periodic):
    shape = _as_shape(shape)
    p = len(shape)
    return shape, _per_axis_float(spacing, p, "spacing", positive=True), _per_axis_bool(periodic, p, "periodic")


# --------------------------------------------------------------------------------------------
# Weights
# --------------------------------------------------------------------------------------------


def multi_indices(p: int, order: int) -> list[tuple[int, ...]]:
    """All multi-indices ``j`` of ``p`` non-negative ints with ``|j| = order``.

    Parameters
    ----------
    p : int
        Parametric dimension.
    order : int
        Derivative order ``m``.

    Returns
    -------
    list of tuple of int
        In descending lexicographic order, e.g. ``p = 2, order = 2`` gives
        ``[(2, 0), (1, 1), (0, 2)]``.  These are the keys of per-multi-index weight mappings.
    """
    if not _is_int(p) or p < 1:
        raise InputError(f"p: expected an int >= 1, got {p!r}")
    order = _as_order(order)
    return sorted((j for j in itertools.product(range(order + 1), repeat=int(p)) if sum(j) == order), reverse=True)


def _node_weight(w, shape, name: str):
    """A validated weight: ``float`` for a scalar, else a new float64 array of ``shape``."""
    if w is None:
        return 1.0
    try:
        a = np.array(w, dtype=np.float64, copy=True)
    except (TypeError, ValueError):
        raise InputError(
            f"{name}: expected a non-negative scalar or an array of shape {shape}, got {type(w).__name__}"
        ) from None
    if a.ndim == 0:
        v = float(a)
        if not np.isfinite(v) or v < 0:
            raise InputError(f"{name}: expected a finite non-negative weight, got {v!r}")
        return v
    n = prod(shape)
    if a.shape != tuple(shape) and a.shape != (n,):
        raise InputError(f"{name}: expected a scalar or an array of shape {tuple(shape)} (or ({n},)), got shape {a.shape}")
    a = a.reshape(shape)
    if not np.isfinite(a).all():
        raise InputError(f"{name}: contains {int((~np.isfinite(a)).sum())} NaN or inf values")
    if (a < 0).any():
        raise InputError(f"{name}: weights must be >= 0, got minimum {a.min()!r}")
    return a


def _weights_by_index(weights, shape, order: int, name: str) -> dict[tuple[int, ...], object]:
    """Resolve a weight spec of one order into ``{j: float | (shape) array}`` for every ``|j| = order``."""
    keys = multi_indices(len(shape), order)
    if not isinstance(weights, Mapping):
        w = _node_weight(weights, shape, name)
        return {j: w for j in keys}
    norm = {}
    for j, v in weights.items():
        if not (isinstance(j, tuple) and len(j) == len(shape) and all(_is_int(c) and c >= 0 for c in j) and sum(j) == order):
            raise InputError(
                f"{name}: keys must be multi-indices of {len(shape)} non-negative ints summing to {order} "
                f"(e.g. {keys[0]}), got {j!r}"
            )
        norm[tuple(int(c) for c in j)] = v
    missing = [j for j in keys if j not in norm]
    if missing:
        raise InputError(f"{name}: weight mapping for order {order} lacks multi-indices {missing} (needs all of {keys})")
    return {j: _node_weight(norm[j], shape, f"{name}[{j}]") for j in keys}


def _as_weights_by_order(weights_by_order, name: str = "weights_by_order") -> dict[int, object]:
    if isinstance(weights_by_order, Mapping):
        items = dict(weights_by_order)
    elif isinstance(weights_by_order, (Sequence, np.ndarray)) and not isinstance(weights_by_order, str):
        items = {m: 1.0 for m in weights_by_order}
    else:
        raise InputError(
            f"{name}: expected a mapping {{order: weight}} or a sequence of orders, got {type(weights_by_order).__name__}"
        )
    if not items:
        raise InputError(f"{name}: expected at least one order, got none")
    for m in items:
        _as_order(m, f"{name} key")
    return {int(m): items[m] for m in sorted(items)}


# --------------------------------------------------------------------------------------------
# Assembly
# --------------------------------------------------------------------------------------------


def _axis_stencil(jk: int, h: float):
    """Offsets (relative to the anchor) and coefficients of the 1-D forward difference of order jk / h^jk."""
    lo = -(jk // 2)
    offsets = np.arange(lo, lo + jk + 1)
    coeffs = np.array([(-1) ** (jk - t) * comb(jk, t) for t in range(jk + 1)], dtype=np.float64) / h**jk
    return offsets, coeffs


def _anchor_slices(j, shape, periodic):
    """Per-axis slice of the anchors whose stencil fits (all nodes on periodic axes)."""
    out = []
    for jk, n, per in zip(j, shape, periodic):
        out.append(slice(None) if per else slice(jk // 2, n - (jk - jk // 2)))
    return tuple(out)


def _shift_into(out: np.ndarray, A: np.ndarray, offset, periodic) -> np.ndarray:
    """``out[i + offset] = A[i]``: wrap on periodic axes, zero fill on open ones; returns ``out``.

    Only zeros fall off open axes, because anchors whose stencil would leave the grid carry zero.
    Writing into a reused buffer matters at 2048^2: a fresh 32 MB temporary per stencil point is
    a fresh mmap, and its page faults cost more than the arithmetic.
    """
    pieces = []
    for o, n, per in zip(offset, A.shape, periodic):
        o = int(o)
        if per:
            o %= n
            pieces.append([(slice(0, n - o), slice(o, n))] + ([(slice(n - o, n), slice(0, o))] if o else []))
        elif o >= 0:
            pieces.append([(slice(0, n - o), slice(o, n))])
        else:
            pieces.append([(slice(-o, n), slice(0, n + o))])
    if any(int(o) and not per for o, per in zip(offset, periodic)):
        out.fill(0.0)
    for combo in itertools.product(*pieces):
        out[tuple(d for _, d in combo)] = A[tuple(s for s, _ in combo)]
    return out


def _assemble(shape, spacing, periodic, terms) -> sp.csr_matrix:
    """Sum over ``terms = [(j, coef, weight)]`` of ``coef * vol * D_j^T W_j D_j`` as one CSR matrix.

    K is accumulated by *offset*: ``diag[c][i]`` holds ``K[i, i + delta_c]`` for node ``i``.  A
    stencil with points ``o_s, o_t`` (relative to its anchor ``a``) adds ``c_s c_t w[a]`` to
    ``K[a + o_s, a + o_t]``, i.e. a shifted copy of the anchor weights lands in ``diag[o_t - o_s]``.
    Rows are then read off the transposed ``(N, n_offsets)`` table: no scatter, and a sort only
    where periodic axes wrap.
    """
    p = len(shape)
    n_nodes = prod(shape)
    strides = [prod(shape[k + 1 :]) for k in range(p)]
    vol = float(np.prod(spacing))
    stencils = []
    for j, coef, w in terms:
        axis = [_axis_stencil(jk, h) for jk, h in zip(j, spacing)]
        offsets = np.array(list(itertools.product(*[a[0] for a in axis])), dtype=np.int64).reshape(-1, p)
        coeffs = np.array([prod(c) for c in itertools.product(*[a[1] for a in axis])])
        stencils.append((j, coef, w, offsets, coeffs))
    # Every offset any term produces, by increasing linear offset (sorted columns on open axes).
    all_deltas = {tuple(int(x) for x in t - s) for *_, offs, _ in stencils for s in offs for t in offs}
    deltas = sorted(all_deltas, key=lambda d: sum(dk * sk for dk, sk in zip(d, strides)))
    slot = {d: c for c, d in enumerate(deltas)}
    n_off = len(deltas)

    diag = np.zeros((n_off,) + tuple(shape))
    A, shifted, scaled = np.empty(shape), np.empty(shape), np.empty(shape)
    for j, coef, w, offsets, coeffs in stencils:
        A.fill(0.0)
        sl = _anchor_slices(j, shape, periodic)
        A[sl] = coef * vol * (w[sl] if isinstance(w, np.ndarray) else w)
        for o_s, c_s in zip(offsets, coeffs):
            _shift_into(shifted, A, o_s, periodic)
            for o_t, c_t in zip(offsets, coeffs):
                np.multiply(shifted, c_s * c_t, out=scaled)
                diag[slot[tuple(int(x) for x in o_t - o_s)]] += scaled

    # Per axis k: target index (n_k, n_off) of every offset and whether it stays in the grid.
    D = np.array(deltas, dtype=np.int64).reshape(n_off, p)
    target = [np.arange(n)[:, None] + D[None, :, k] for k, n in enumerate(shape)]
    inside = [np.ones_like(t, dtype=bool) if per else (t >= 0) & (t < n) for t, n, per in zip(target, shape, periodic)]
    nnz = int(sum(prod(int(ok[:, c].sum()) for ok in inside) for c in range(n_off)))
    idx_dtype = np.int32 if max(nnz, n_nodes) < np.iinfo(np.int32).max else np.int64
    vals = np.empty(nnz)
    indices = np.empty(nnz, dtype=idx_dtype)
    indptr = np.zeros(n_nodes + 1, dtype=idx_dtype)
    # Transpose diag into CSR rows a block of axis-0 slabs at a time: the (rows, n_off) temporaries
    # stay small and are reused instead of being fresh multi-hundred-MB arrays.
    slabs = max(1, _CHUNK_ROWS // strides[0])
    at = 0
    for s0 in range(0, shape[0], slabs):
        s1 = min(shape[0], s0 + slabs)
        sub = (s1 - s0,) + tuple(shape[1:])
        rows = prod(sub)
        table = diag[:, s0:s1].reshape(n_off, rows).T
        cols = np.zeros(sub + (n_off,), dtype=idx_dtype)
        valid = np.ones(sub + (n_off,), dtype=bool)
        for k, n in enumerate(shape):
            view = [1] * p + [n_off]
            view[k] = sub[k]
            part = slice(s0, s1) if k == 0 else slice(None)
            cols += ((target[k][part] % n) * strides[k]).astype(idx_dtype).reshape(view)
            valid &= inside[k][part].reshape(view)
        valid = valid.reshape(rows, n_off)
        cnt = valid.sum(axis=1)
        r0 = s0 * strides[0]
        np.cumsum(cnt, out=indptr[r0 + 1 : r0 + rows + 1])
        indptr[r0 + 1 : r0 + rows + 1] += at
        m = int(cnt.sum())
        vals[at : at + m] = table[valid]
        indices[at : at + m] = cols.reshape(rows, n_off)[valid]
        at += m
    del diag
    K = sp.csr_matrix((vals, indices, indptr), shape=(n_nodes, n_nodes))
    if any(periodic):
        # Wrapped columns are out of order, and on short periodic axes two offsets can reach the
        # same column; sum_duplicates sorts and merges them (explicit zeros are kept).
        K.has_canonical_format = False
        K.sum_duplicates()
    return K


def _terms(shape, order: int, weights, name: str):
    coef_num = factorial(order)
    by_j = _weights_by_index(weights, shape, order, name)
    return [(j, coef_num / prod(factorial(jk) for jk in j), w) for j, w in by_j.items()]


def grid_stiffness(shape, order: int, *, spacing=1.0, periodic=False, weights=None) -> sp.csr_matrix:
    """Stiffness matrix of the order-``m`` term of the generalized deformable model, eq. (32).

    ``u^T K u`` approximates ``sum_{|j|=m} m!/(j_1!...j_p!) * integral w_j |d^m u / dx^j|^2 dx``,
    so ``1/2 u^T K u`` is the discrete energy of eq. (8) for this term.  Each mixed derivative is a
    Kronecker product of 1-D forward differences of order ``j_k`` divided by ``h_k ** j_k``,
    integrated with cell volume ``prod(h)`` at the node where the stencil is anchored (see the
    module docstring for the anchoring rule and for which weights cut which continuity).

    Parameters
    ----------
    shape : int or tuple of int, (p,)
        Nodes per axis, ``N = prod(shape)``.  Every axis needs at least ``order + 1`` nodes.
    order : int
        Derivative order ``m >= 1`` (1: membrane, 2: thin plate, 3: ...).
    spacing : float or (p,) float
        Node spacing ``h_k > 0`` per axis.
    periodic : bool or (p,) bool
        Which axes wrap around (closed curve, cylinder, torus...).  Open axes have natural
        (free) boundary conditions: only stencils entirely inside the grid are used.
    weights : None, float, (shape) or (N,) float64 array, or mapping
        ``w_j`` of eq. (32), sampled at nodes and read at each stencil's anchor.  ``None`` means 1.
        A scalar or node array is shared by every multi-index of this order.  A mapping
        ``{j: scalar | node array}`` gives each multi-index ``j`` (tuple of ``p`` ints, ``|j| =
        order``, see :func:`multi_indices`) its own weight; it must list every ``j``.  Weights
        must be finite and ``>= 0``.

    Returns
    -------
    K : (N, N) scipy.sparse.csr_matrix of float64
        Exactly symmetric, positive semi-definite.  With uniform positive weights its null space
        is the polynomials of total degree ``< order`` in the open coordinates (constant along
        periodic axes); e.g. affine fields for the open thin plate, constants only on a torus.
        The sparsity pattern depends only on ``shape``, ``order`` and ``periodic``.

    Raises
    ------
    InputError
        Invalid shape, order, spacing, periodic or weights, or an axis shorter than ``order + 1``.

    References
    ----------
    Szeliski & Terzopoulos, eq. (32) with the factor 1/2 of eq. (8); eq. (2) for ``p = 1``.
    """
    shape, h, per = _grid(shape, spacing, periodic)
    order = _as_order(order)
    _require_extent(shape, per, order + 1, f"an order-{order} stencil")
    return _assemble(shape, h, per, _terms(shape, order, weights, "weights"))


def membrane_energy_grid(shape, *, spacing=1.0, periodic=False, weight=None) -> sp.csr_matrix:
    """Membrane (tension) stiffness: ``u^T K u ~ integral w |grad u|^2``, :func:`grid_stiffness` of order 1.

    For ``p = 1`` with unit spacing and weight this is the path-graph Laplacian (cycle-graph
    Laplacian when periodic).  ``weight`` accepts everything ``weights`` of
    :func:`grid_stiffness` does.  See :func:`grid_stiffness` for parameters and returns.

    References
    ----------
    Szeliski & Terzopoulos, eq. (2) (``w_1`` term) and eq. (32) with ``m = 1``.
    """
    return grid_stiffness(shape, 1, spacing=spacing, periodic=periodic, weights=weight)


def thin_plate_energy_grid(shape, *, spacing=1.0, periodic=False, weight=None) -> sp.csr_matrix:
    """Thin-plate (rigidity) stiffness, :func:`grid_stiffness` of order 2.

    ``u^T K u ~ integral w (u_xx^2 + 2 u_xy^2 + u_yy^2)`` in 2-D (``u_ss^2`` for a snake, all
    second derivatives with their multinomial weights in 3-D).  Interior rows of the ``p = 1``
    matrix with ``h = 1`` are ``(1, -4, 6, -4, 1)``.  See :func:`grid_stiffness` for parameters.

    References
    ----------
    Szeliski & Terzopoulos, eq. (2) (``w_2`` term) and eq. (32) with ``m = 2``.
    """
    return grid_stiffness(shape, 2, spacing=spacing, periodic=periodic, weights=weight)


def deformable_energy_grid(shape, weights_by_order, *, spacing=1.0, periodic=False) -> sp.csr_matrix:
    """Stiffness of the general order-``q`` deformable model: the sum over orders of eq. (32).

    Parameters
    ----------
    shape : int or tuple of int, (p,)
        Nodes per axis; every axis needs at least ``max(order) + 1`` nodes.
    weights_by_order : mapping {int: weight} or sequence of int
        For each order ``m`` the weights as accepted by :func:`grid_stiffness` (scalar, node array
        or ``{j: w_j}`` mapping).  ``{1: w1, 2: w2}`` is the snake of eq. (2) for ``p = 1`` and the
        membrane plus thin-plate surface for ``p = 2``.  A sequence of orders means unit weights.
        The output of :func:`tear_weights` / :func:`crease_weights` can be passed directly.
    spacing, periodic
        As in :func:`grid_stiffness`.

    Returns
    -------
    K : (N, N) scipy.sparse.csr_matrix of float64
        ``sum_m grid_stiffness(shape, m, weights=weights_by_order[m])``, assembled in one pass so
        the sparsity pattern is independent of the weights.

    References
    ----------
    Szeliski & Terzopoulos, eq. (32) (the deformation part, ``m = 1 .. q``) and eq. (2).
    """
    shape, h, per = _grid(shape, spacing, periodic)
    wbo = _as_weights_by_order(weights_by_order)
    _require_extent(shape, per, max(wbo) + 1, f"an order-{max(wbo)} stencil")
    terms = []
    for m, w in wbo.items():
        terms += _terms(shape, m, w, f"weights_by_order[{m}]")
    return _assemble(shape, h, per, terms)


# --------------------------------------------------------------------------------------------
# Discontinuities
# --------------------------------------------------------------------------------------------


def _cut_weights(shape, axis, weights_by_order, periodic, lo: int, hi: int):
    """Zero every stencil whose support along ``axis`` contains both nodes ``lo`` and ``hi``."""
    p = len(shape)
    n = shape[axis]
    out = {}
    for m, w in _as_weights_by_order(weights_by_order).items():
        by_j = _weights_by_index(w, shape, m, f"weights_by_order[{m}]")
        out[m] = {}
        for j, wj in by_j.items():
            arr = np.broadcast_to(wj, shape).copy() if not isinstance(wj, np.ndarray) else wj.copy()
            jk = j[axis]
            # Support of the stencil anchored at a: a - jk//2 .. a - jk//2 + jk.  It contains lo and
            # hi iff its start s satisfies hi - jk <= s <= lo.
            starts = np.arange(hi - jk, lo + 1)
            anchors = starts + jk // 2
            if periodic:
                anchors = np.unique(anchors % n) if anchors.size else anchors
            else:
                anchors = anchors[(anchors >= 0) & (anchors < n)]
            index = [slice(None)] * p
            index[axis] = anchors
            arr[tuple(index)] = 0.0
            out[m][j] = arr
    return out


def _axis_and_periodic(shape, axis, periodic):
    p = len(shape)
    if not _is_int(axis) or not 0 <= axis < p:
        raise InputError(f"axis: expected an int in [0, {p}) for shape {shape}, got {axis!r}")
    return int(axis), _per_axis_bool(periodic, p, "periodic")[int(axis)]


def tear_weights(shape, axis: int, index: int, weights_by_order=(1, 2), *, periodic=False):
    """Weights that tear the model apart between node slabs ``index`` and ``index + 1`` of ``axis``.

    Every stencil whose support contains nodes on both sides of the cut gets weight 0, for every
    order and multi-index; every other stencil keeps its weight.  The resulting stiffness matrix
    is exactly the direct sum of the stiffness matrices of the two sides (a position
    discontinuity, eq. (2): ``w_1 = w_2 = 0`` there).  For ``p = 1`` this sets ``w1[index] = 0``,
    ``w2[index] = w2[index + 1] = 0``.

    Parameters
    ----------
    shape : tuple of int, (p,)
        Grid shape.
    axis : int
        Axis across which the model tears.
    index : int
        The tear lies between slabs ``index`` and ``index + 1`` along ``axis``
        (``0 <= index <= n - 2``; on a periodic axis ``index = n - 1`` tears between ``n - 1`` and 0).
    weights_by_order : sequence of int or mapping {int: weight}
        The model to tear: orders with unit weights, or weights as accepted by
        :func:`deformable_energy_grid` -- including the output of a previous :func:`tear_weights`
        or :func:`crease_weights` call, so discontinuities compose.
    periodic : bool or (p,) bool
        Must match the ``periodic`` later passed to the energy (it decides whether the cut wraps).

    Returns
    -------
    dict {int: dict {tuple of int: (shape) float64 array}}
        Per order, per multi-index node weights; pass to :func:`deformable_energy_grid`, or the
        entry of one order as ``weights`` of :func:`grid_stiffness`.

    References
    ----------
    Szeliski & Terzopoulos, Sec. 2.1 (discontinuities via ``w_1, w_2``) and Appendix A.
    """
    shape = _as_shape(shape)
    axis, per = _axis_and_periodic(shape, axis, periodic)
    n = shape[axis]
    top = n - 1 if per else n - 2
    if not _is_int(index) or not 0 <= index <= top:
        raise InputError(
            f"index: a tear between slabs index and index+1 of {'periodic' if per else 'open'} axis {axis} "
            f"with {n} nodes needs 0 <= index <= {top}, got {index!r}"
        )
    return _cut_weights(shape, axis, weights_by_order, per, int(index), int(index) + 1)


def crease_weights(shape, axis: int, index: int, weights_by_order=(1, 2), *, periodic=False):
    """Weights that allow a tangent discontinuity (crease) across slab ``index`` of ``axis``.

    Every stencil whose support along ``axis`` contains both neighbours ``index - 1`` and
    ``index + 1`` gets weight 0 (these are the differences of order ``>= 2`` along ``axis`` that
    see the kink); all others, in particular every first-order (membrane) stencil, keep their
    weights.  A function that is linear on each side of the slab and continuous across it then
    has zero thin-plate energy.  For ``p = 1`` this sets ``w2[index] = 0`` (and ``w3[index - 1] =
    w3[index] = 0`` for order 3).

    Parameters
    ----------
    shape : tuple of int, (p,)
        Grid shape.
    axis : int
        Axis across which the derivative may jump.
    index : int
        Slab of the crease, ``1 <= index <= n - 2`` on an open axis (``0 .. n - 1`` periodic).
    weights_by_order, periodic
        As in :func:`tear_weights`.

    Returns
    -------
    dict {int: dict {tuple of int: (shape) float64 array}}
        As in :func:`tear_weights`.

    References
    ----------
    Szeliski & Terzopoulos, Sec. 2.1 (``w_2 = 0`` permits a tangent discontinuity) and Appendix A.
    """
    shape = _as_shape(shape)
    axis, per = _axis_and_periodic(shape, axis, periodic)
    n = shape[axis]
    lo, top = (0, n - 1) if per else (1, n - 2)
    if not _is_int(index) or not lo <= index <= top:
        raise InputError(
            f"index: a crease at slab index of {'periodic' if per else 'open'} axis {axis} with {n} nodes "
            f"needs {lo} <= index <= {top}, got {index!r}"
        )
    return _cut_weights(shape, axis, weights_by_order, per, int(index) - 1, int(index) + 1)


# --------------------------------------------------------------------------------------------
# Coordinates and interpolation (measurement matrix H of eq. (10))
# --------------------------------------------------------------------------------------------


def grid_coordinates(shape, spacing=1.0, origin=0.0) -> np.ndarray:
    """Parametric coordinates of the grid nodes, in node order.

    Parameters
    ----------
    shape : int or tuple of int, (p,)
        Grid shape.
    spacing : float or (p,) float
        Node spacing per axis.
    origin : float or (p,) float
        Coordinates of node ``(0, ..., 0)``.

    Returns
    -------
    X : (N, p) float64
        ``X[i] = origin + multi_index(i) * spacing`` with C-order numbering.
    """
    shape = _as_shape(shape)
    p = len(shape)
    h = _per_axis_float(spacing, p, "spacing", positive=True)
    o = _per_axis_float(origin, p, "origin", positive=False)
    axes = [o[k] + h[k] * np.arange(shape[k], dtype=np.float64) for k in range(p)]
    return np.stack([g.ravel() for g in np.meshgrid(*axes, indexing="ij")], axis=1)


def grid_interpolation(shape, points, *, spacing=1.0, origin=0.0, periodic=False) -> sp.csr_matrix:
    """Multilinear interpolation matrix ``H`` from grid nodes to parametric points.

    ``(H @ u)[r]`` is the multilinear interpolant of the node values ``u`` at ``points[r]``; with
    ``d``-vector node values ``U : (N, d)``, ``H @ U`` gives the attached model points.  This is
    the measurement matrix of spring data, eqs. (4) and (10).

    Parameters
    ----------
    shape : int or tuple of int, (p,)
        Grid shape; every axis needs at least 2 nodes.
    points : (m, p) float64
        Parametric coordinates (``(m,)`` is accepted for ``p = 1``).  On an open axis they must lie
        in ``[origin, origin + (n - 1) h]`` (up to 1e-9 cell widths, clamped); on a periodic axis
        any value is wrapped with period ``n h``.
    spacing, origin : float or (p,) float
        As in :func:`grid_coordinates`.
    periodic : bool or (p,) bool
        Axes that wrap; the last cell then joins node ``n - 1`` to node 0.

    Returns
    -------
    H : (m, N) scipy.sparse.csr_matrix of float64
        ``2**p`` non-negative entries per row (zeros kept, so the pattern depends only on the
        cells hit), each row summing to 1.  Linear functions are reproduced exactly.

    Raises
    ------
    InputError
        Bad shape/spacing/origin/periodic, non-finite points, or points outside an open axis.

    References
    ----------
    Szeliski & Terzopoulos, eqs. (4), (10)-(12).
    """
    shape = _as_shape(shape)
    p = len(shape)
    h = _per_axis_float(spacing, p, "spacing", positive=True)
    o = _per_axis_float(origin, p, "origin", positive=False)
    per = _per_axis_bool(periodic, p, "periodic")
    _require_extent(shape, per, 2, "multilinear interpolation")
    if p == 1:
        try:
            if np.ndim(points) == 1:
                points = np.reshape(points, (-1, 1))
        except ValueError:
            pass  # ragged input: as_points reports it
    P = as_points(points, "points", dim=p)
    m = P.shape[0]
    t = (P - o) / h
    cell = np.empty((m, p), dtype=np.int64)
    frac = np.empty((m, p))
    for k in range(p):
        n = shape[k]
        tk = t[:, k]
        if per[k]:
            tk = np.mod(tk, n)
            ik = np.minimum(np.floor(tk).astype(np.int64), n - 1)
        else:
            bad = (tk < -_DOMAIN_TOL) | (tk > n - 1 + _DOMAIN_TOL)
            if bad.any():
                r = int(np.flatnonzero(bad)[0])
                raise InputError(
                    f"points: {int(bad.sum())} of {m} points lie outside open axis {k}'s domain "
                    f"[{o[k]!r}, {o[k] + (n - 1) * h[k]!r}] (first: row {r}, coordinate {P[r, k]!r})"
                )
            tk = np.clip(tk, 0.0, n - 1)
            ik = np.minimum(np.floor(tk).astype(np.int64), n - 2)
        cell[:, k] = ik
        frac[:, k] = tk - ik
    strides = [prod(shape[k + 1 :]) for k in range(p)]
    # The 2^p corners in itertools.product order (first axis slowest), built as outer sums of
    # the per-axis column pairs and outer products of the per-axis weight pairs; corner-major
    # (2^p, m) so every operation runs along the points (point-major was 3x slower).
    cols = np.zeros((1, m), dtype=np.int64)
    vals = np.ones((1, m))
    for k in range(p):
        idx = np.stack([cell[:, k], cell[:, k] + 1])
        if per[k]:
            idx %= shape[k]
        fk = frac[:, k]
        cols = (cols[:, None, :] + (idx * strides[k])[None, :, :]).reshape(2 ** (k + 1), m)
        vals = (vals[:, None, :] * np.stack([1.0 - fk, fk])[None, :, :]).reshape(2 ** (k + 1), m)
    indptr = np.arange(0, (m + 1) * cols.shape[0], cols.shape[0], dtype=np.int64)
    H = sp.csr_matrix((vals.T.ravel(), cols.T.ravel(), indptr), shape=(m, prod(shape)))
    if any(per):  # a wrapped axis puts node 0 after node n - 1
        H.has_canonical_format = False
        H.sum_duplicates()
    else:  # increasing, distinct columns in every row (n >= 2 on every open axis)
        H.has_canonical_format = True
    return H
