"""Posterior variance ``diag(A^-1)`` of a quadratic posterior (Appendix C).

For the posterior energy (38) the Gibbs distribution (21) is Gaussian with covariance ``A^-1``
(``A = K + H^T R^-1 H``, or a Kalman filter's information matrix ``S``).  ``A`` is sparse but
``A^-1`` is dense, so only its diagonal -- the variance of every nodal estimate -- is computed.

Methods of :func:`posterior_variance` (measured in ``scripts/bench_variance.py``, see
``docs/uncertainty.md``):

``'exact'``
    Selected inversion (the Takahashi equations on a sparse ``L D L^T`` factor) through the
    optional package ``selinv`` (SelInv, Lin et al. 2011), which computes ``diag(A^-1)`` to
    machine precision in a fraction of a second for 65k unknowns.  Small systems
    (``n <= DENSE_MAX``) use a dense Cholesky inverse; without ``selinv`` mid-size systems
    (``n <= COLUMNS_EXACT_MAX``) fall back to exact column solves with a sparse factor.
``'columns'``
    The paper's column solves ``A r_i = e_i``, keeping ``r_ii``, for a subset of vertices.
``'samples'``
    Monte-Carlo with a *block Rao-Blackwellized* estimator (Siden et al. 2018): posterior
    samples ``x_s`` (perturbation-optimization: one multigrid solve each) and, for a partition
    of the vertices into small connected patches ``p``, the law of total variance

        Var(x_i) = [A_pp^-1]_ii + Var(E[x_i | x_rest]),   E[x_p | x_rest] = x_p - A_pp^-1 (A x)_p,

    where the first (usually dominant) term is computed exactly from small dense patch
    factorizations and only the second, smaller, term is estimated from the samples.  Every
    vertex takes the estimate from the partition (of several, randomly seeded) in which its
    exact conditional part is largest.  The stated per-vertex standard error is the sample
    standard error of the Monte-Carlo term.
``'probe'``
    Diagonal probing with the colour classes of a distance-k colouring of ``A``'s graph (one
    solve per colour); needs no square root of ``A``, but is biased by ``A^-1``'s off-diagonal
    entries within a colour, which decay slowly for membranes with sparse data.  Its stated
    error is measured on a few randomly chosen vertices computed exactly by column solves.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp

from .errors import InputError, SurfkfError
from .sampling import _as_sym_csr, _default_solver, sqrt_factor
from .threads import single_blas_thread
from .validate import as_rng

__all__ = [
    "VarianceResult",
    "MissingDependencyError",
    "posterior_variance",
    "selinv_available",
    "DENSE_MAX",
    "COLUMNS_EXACT_MAX",
    "AUTO_EXACT_MAX",
]

#: ``'exact'`` uses a dense Cholesky inverse up to this many unknowns.
DENSE_MAX = 3000
#: Without ``selinv``, ``'exact'`` falls back to exact sparse column solves up to this size.
COLUMNS_EXACT_MAX = 20000
#: ``'auto'`` uses ``'exact'`` (selected inversion) up to this size when ``selinv`` is installed.
AUTO_EXACT_MAX = 500_000


class MissingDependencyError(SurfkfError, ImportError):
    """An optional package needed for the requested method is not installed."""


@dataclass
class VarianceResult:
    """Posterior variance and what it cost.

    Attributes
    ----------
    variance : (k,) float64
        ``diag(A^-1)`` at ``indices`` (all ``n`` vertices when ``indices`` is None).
    method : str
        Method used: ``'exact'``, ``'columns'``, ``'samples'`` or ``'probe'``.
    backend : str
        How: ``'dense'``, ``'selinv'``, ``'direct'`` (sparse factor), ``'multigrid'``.
    relative_error : float
        Stated mean relative error ``mean(|est - true| / true)`` (an estimate; 0 for exact
        methods up to rounding).  For ``'samples'``: ``sqrt(2/pi) * mean(std_error / variance)``
        (the mean absolute value of a Gaussian error); for ``'probe'``: measured on check vertices.
    std_error : (k,) float64
        Stated per-vertex standard error (1 sigma) of ``variance``; zeros for exact methods,
        NaN where no per-vertex statement is available (``'probe'``).
    seconds : float
        Wall-clock time of the call.
    n_solves : int
        Right-hand sides solved with ``A`` (0 for factorization methods).
    indices : (k,) int64 or None
    details : dict
        Method-specific facts (patch sizes, colours, sample count...).
    """

    variance: np.ndarray
    method: str
    backend: str
    relative_error: float
    std_error: np.ndarray
    seconds: float
    n_solves: int = 0
    indices: np.ndarray | None = None
    details: dict = field(default_factory=dict)


def selinv_available() -> bool:
    """Whether the optional selected-inversion package ``selinv`` imports."""
    try:
        import selinv  # noqa: F401
    except ImportError:
        return False
    return True


def exact_is_auto(n: int) -> bool:
    """Whether :func:`posterior_variance` with ``method='auto'`` computes ``n`` variances exactly
    (deterministically: no random numbers drawn)."""
    return n <= DENSE_MAX or (selinv_available() and n <= AUTO_EXACT_MAX)


# ----------------------------------------------------------------------------- exact


def _exact_dense(A: sp.csr_matrix) -> np.ndarray:
    with single_blas_thread():
        try:
            c = sla.cholesky(A.toarray(), lower=True)
        except np.linalg.LinAlgError:
            raise InputError("A: not positive definite (dense Cholesky failed)") from None
        piv = np.diag(c) ** 2
        if piv.min() <= 1e-12 * piv.max():  # rounding let a singular matrix through
            raise InputError(f"A: numerically singular, not positive definite (pivot ratio {piv.min() / piv.max():.2g})")
        Li = sla.lapack.dtrtri(c, lower=1)[0]
    return np.einsum("ij,ij->j", Li, Li)  # diag(L^-T L^-1)


def _exact_selinv(A: sp.csr_matrix) -> np.ndarray:
    import selinv

    v = np.asarray(selinv.selinv(sp.tril(A).tocsc()), dtype=np.float64)
    if v.shape != (A.shape[0],) or not np.isfinite(v).all() or (v <= 0).any():
        raise InputError("A: selected inversion failed (A must be symmetric positive definite)")
    return v


def _columns(A, idx, solver, rtol, block=32):
    """``(A^-1)_ii`` for ``i in idx`` by solving ``A r_i = e_i`` (batched right-hand sides)."""
    n = A.shape[0]
    out = np.empty(idx.size)
    worst = 0.0
    for s in range(0, idx.size, block):
        cols = idx[s : s + block]
        E = np.zeros((n, cols.size))
        E[cols, np.arange(cols.size)] = 1.0
        R, info = solver.solve(E, rtol=rtol)
        out[s : s + block] = R[cols, np.arange(cols.size)]
        worst = max(worst, float(getattr(info, "final_residual", 0.0)))
    return out, worst


# ----------------------------------------------------------------------------- block RBMC


def _pattern_graph(A: sp.csr_matrix) -> sp.csr_matrix:
    """Adjacency of A's graph (no self loops), with index arrays of its own."""
    G = sp.csr_matrix((np.ones(A.nnz), A.indices.copy(), A.indptr.copy()), shape=A.shape)
    G.setdiag(0.0)
    G.eliminate_zeros()
    G = ((G + G.T) > 0).astype(np.float64).tocsr()
    G.sort_indices()
    return G


def _voronoi_patches(G: sp.csr_matrix, k: int, rng: np.random.Generator) -> np.ndarray:
    """Partition into connected patches: graph-Voronoi cells of a randomized distance-k
    maximal independent set (the seeds are >= k hops apart, so cells have radius ~ k/2..k)."""
    from pyamg import amg_core
    from scipy.sparse.csgraph import dijkstra

    n = G.shape[0]
    mis = np.empty(n, dtype=G.indptr.dtype)
    mis[:] = -1
    # pyamg's wrapper would draw the random priorities from numpy's global RNG; pass our own.
    amg_core.maximal_independent_set_k_parallel(n, G.indptr, G.indices, int(k), mis, rng.random(n), -1)
    seeds = np.flatnonzero(mis == 1)
    src = dijkstra(G, directed=False, indices=seeds, unweighted=True, min_only=True, return_predecessors=True)[2]
    if (src < 0).any():  # cannot happen for a maximal set, but never leave a node unassigned
        lone = np.flatnonzero(src < 0)
        src = src.copy()
        src[lone] = n + lone
    return np.unique(src, return_inverse=True)[1].astype(np.int64)


def _choose_patches(G, target: int, rng, max_k: int = 64):
    """Hop distance k whose Voronoi cells have mean size ~ target (cells grow ~ k^2 on surfaces)."""
    n = G.shape[0]
    k, labels = 4, _voronoi_patches(G, 4, rng)
    for _ in range(3):
        mean = n / (labels.max() + 1)
        if abs(mean / target - 1) < 0.3 or mean >= n / 2 or k >= max_k:
            break
        k_new = int(np.clip(round(k * np.sqrt(target / mean)), 2, max_k))
        if k_new == k:
            break
        k, labels = k_new, _voronoi_patches(G, k_new, rng)
    return k, labels


def _patch_pieces(A: sp.csr_matrix, X: np.ndarray, AX: np.ndarray, labels: np.ndarray, budget: int = 4_000_000):
    """For one partition: exact conditional variance ``[A_pp^-1]_ii`` and the Monte-Carlo
    moments of ``E[x_i | x_rest] = x_i - (A_pp^-1 (A x)_p)_i`` for every vertex ``i``.

    Patches are renumbered by size, processed in batches of similar size (contiguous slices),
    padded with identity rows to a common size and factored with batched dense Cholesky."""
    n, ns = X.shape
    counts = np.bincount(labels)
    by_size = np.argsort(counts, kind="stable")
    rank = np.empty_like(by_size)
    rank[by_size] = np.arange(by_size.size)
    lab = rank[labels]  # patch ids in order of increasing size
    size = counts[by_size]
    node_order = np.argsort(lab, kind="stable")
    starts = np.concatenate([[0], np.cumsum(size)])
    pos = np.empty(n, dtype=np.int64)
    pos[node_order] = np.arange(n) - np.repeat(starts[:-1], size)
    C = A.tocoo()
    inside = lab[C.row] == lab[C.col]
    er, ec, ev = C.row[inside], C.col[inside], C.data[inside]
    eo = np.argsort(lab[er], kind="stable")
    er, ec, ev = er[eo], ec[eo], ev[eo]
    elab = lab[er]
    cv = np.empty(n)
    mc = np.empty(n)
    se = np.empty(n)
    s = 0
    n_patches = size.size
    while s < n_patches:
        # a batch of patches of similar size (padding <= ~25 %) within the memory budget
        e = s + 1
        while e < n_patches and size[e] <= 1.25 * size[s] + 1 and (e - s + 1) * int(size[e]) ** 2 <= budget:
            e += 1
        m, nb = int(size[e - 1]), e - s
        nodes = node_order[starts[s] : starts[e]]
        bn, pn = lab[nodes] - s, pos[nodes]
        e0, e1 = np.searchsorted(elab, [s, e])
        r, c = er[e0:e1], ec[e0:e1]
        Ab = np.zeros((nb, m, m))
        Ab[:, np.arange(m), np.arange(m)] = 1.0  # identity padding
        Ab[lab[r] - s, pos[r], pos[c]] = ev[e0:e1]
        try:
            L = np.linalg.cholesky(Ab)
        except np.linalg.LinAlgError:
            raise InputError("A: not positive definite (a principal submatrix failed Cholesky)") from None
        Li = np.empty_like(L)
        for b in range(nb):  # numpy's batched inv is LU-based and several times slower
            Li[b] = sla.lapack.dtrtri(L[b], lower=1)[0]
        cvb = np.einsum("bij,bij->bj", Li, Li)  # diag(A_pp^-1) = column norms of L^-1
        R = np.zeros((nb, m, ns))
        R[bn, pn] = AX[nodes]
        Y = np.matmul(np.swapaxes(Li, 1, 2), np.matmul(Li, R))
        q = (X[nodes] - Y[bn, pn]) ** 2
        cv[nodes] = cvb[bn, pn]
        mc[nodes] = q.mean(axis=1)
        se[nodes] = q.std(axis=1, ddof=1) / np.sqrt(ns) if ns > 1 else np.inf
        s = e
    return cv, mc, se


def _samples_rbmc(A, W, solver, n_samples, rng, rtol, patch_size, n_partitions):
    t0 = time.perf_counter()
    Z = rng.standard_normal((W.shape[0], n_samples))
    with single_blas_thread():  # vector BLAS inside CG gains nothing from threads on a busy machine
        X, info = solver.solve(np.asarray(W.T @ Z), rtol=rtol)  # x_s ~ N(0, A^-1): perturbation-optimization
    X = X.reshape(A.shape[0], n_samples)
    AX = np.asarray(A @ X)
    t1 = time.perf_counter()
    G = _pattern_graph(A)
    k, labels = _choose_patches(G, patch_size, rng)
    best = None
    sizes = []
    with single_blas_thread():
        for p in range(n_partitions):
            if p:
                labels = _voronoi_patches(G, k, rng)
            sizes.append(np.bincount(labels))
            pieces = _patch_pieces(A, X, AX, labels)
            if best is None:
                best = [a.copy() for a in pieces]
            else:
                better = pieces[0] > best[0]  # keep the partition where the exact part is largest
                for b, a in zip(best, pieces):
                    b[better] = a[better]
    cv, mc, se = best
    details = dict(
        n_samples=n_samples,
        hop_distance=k,
        n_partitions=n_partitions,
        mean_patch_size=float(np.mean([s.mean() for s in sizes])),
        max_patch_size=int(max(s.max() for s in sizes)),
        conditional_fraction=float(np.mean(cv / (cv + mc))),
        solve_iterations=int(getattr(info, "iterations", 0)),
        solve_residual=float(getattr(info, "final_residual", 0.0)),
        seconds_solves=t1 - t0,
        seconds_patches=time.perf_counter() - t1,
    )
    return cv + mc, se, details


# ----------------------------------------------------------------------------- probing


def _probe(A, solver, n_probes, rtol):
    """Distance-k colouring probing with the largest k whose colouring has <= n_probes colours."""
    from pyamg.graph import vertex_coloring

    G = _pattern_graph(A)
    P = G.copy()
    P.setdiag(1.0)
    Pk = P.copy()
    colours, k = np.zeros(A.shape[0], dtype=np.int64), 0
    while True:
        c = vertex_coloring(Pk, method="MIS")
        if c.max() + 1 > n_probes and k > 0:
            break
        colours, k = np.asarray(c, dtype=np.int64), k + 1
        if Pk.nnz >= 0.25 * float(A.shape[0]) ** 2:
            break
        Pk = (Pk @ P).tocsr()
        Pk.data[:] = 1.0
    nc = int(colours.max()) + 1
    V = np.zeros((A.shape[0], nc))
    V[np.arange(A.shape[0]), colours] = 1.0
    Z, info = solver.solve(V, rtol=rtol)
    est = Z[np.arange(A.shape[0]), colours]
    return est, dict(distance=k, n_colours=nc, solve_residual=float(getattr(info, "final_residual", 0.0)))


# ----------------------------------------------------------------------------- public


def posterior_variance(
    A,
    *,
    method: str = "auto",
    indices=None,
    n_samples: int = 16,
    n_probes: int = 32,
    rng=None,
    solver=None,
    rtol: float | None = None,
    prior_factor=None,
    H=None,
    Rinv=None,
    patch_size: int = 96,
    n_partitions: int = 3,
    n_check: int = 16,
) -> VarianceResult:
    """Posterior variance ``diag(A^-1)`` of every (or of selected) nodal variables (App. C).

    Parameters
    ----------
    A : (n, n) sparse SPD matrix
        ``K + H^T R^-1 H`` (eq. 12) or a Kalman filter's information matrix ``S``.
    method : {'auto', 'exact', 'columns', 'samples', 'probe'}
        See the module docstring.  ``'auto'``: ``'exact'`` for ``n <= DENSE_MAX``, or when
        ``selinv`` is installed and ``n <= AUTO_EXACT_MAX``; otherwise ``'samples'`` when a
        square root of ``A`` is known (``prior_factor``/``H``/``Rinv`` given, or ``A``
        diagonally dominant); otherwise ``'exact'`` if ``selinv`` is installed, else ``'probe'``.
    indices : (k,) int, optional
        Vertices wanted (default all).  ``'columns'`` solves only these; other methods compute
        all and select.
    n_samples : int
        Posterior samples for ``'samples'`` (error ~ 1/sqrt(n_samples)).
    n_probes : int
        Maximum number of probing vectors (colours) for ``'probe'``.
    rng : numpy.random.Generator | int | None
        Randomness for ``'samples'`` and ``'probe'`` (check vertices).
    solver : object with ``.solve(b, rtol=...) -> (x, info)``, optional
        Solver for ``A`` (e.g. the :class:`~surfkf.solve.MapSolver` of the MAP solve, so its
        multigrid hierarchy is reused).  Default: a new multigrid (or, for small ``n``, direct)
        solver.
    rtol : float, optional
        Relative residual of the solves: default 1e-10 (``'columns'``), 1e-3 (``'samples'``,
        whose statistical error is far larger), 1e-6 (``'probe'``).
    prior_factor, H, Rinv
        Square-root pieces of ``A = G^T G + H^T R^-1 H`` for ``'samples'``
        (see :func:`surfkf.sampling.sqrt_factor`).
    patch_size : int
        Target mean patch size (vertices) of the ``'samples'`` estimator; cost grows like
        ``n * patch_size^2``, accuracy improves with it.
    n_partitions : int
        Randomly seeded patch partitions of the ``'samples'`` estimator.
    n_check : int
        Vertices computed exactly by column solves to state the ``'probe'`` error.

    Returns
    -------
    VarianceResult

    Raises
    ------
    InputError
        ``A`` not square/symmetric/finite or not positive definite, bad ``indices``,
        ``'samples'`` without a square root of ``A``.
    MissingDependencyError
        ``'exact'`` for ``n > COLUMNS_EXACT_MAX`` without the ``selinv`` package.

    References
    ----------
    Szeliski & Terzopoulos, Appendix C (eq. 38, ``A r_i = e_i``, Monte-Carlo variance).
    """
    t0 = time.perf_counter()
    A = _as_sym_csr(A)
    n = A.shape[0]
    if (A.diagonal() <= 0).any():
        raise InputError("A: every diagonal entry of an SPD matrix must be > 0")
    idx = None
    if indices is not None:
        idx = np.array(indices, copy=True)
        if idx.ndim != 1 or not np.issubdtype(idx.dtype, np.integer):
            raise InputError(f"indices: expected a 1-D integer array, got {idx.dtype} shape {idx.shape}")
        idx = idx.astype(np.int64)
        if idx.size and (idx.min() < 0 or idx.max() >= n):
            raise InputError(f"indices: values must lie in [0, {n}), got [{idx.min()}, {idx.max()}]")
    for name, v in (("n_samples", n_samples), ("n_probes", n_probes), ("patch_size", patch_size), ("n_partitions", n_partitions)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise InputError(f"{name}: expected a positive integer, got {v!r}")
    if method not in ("auto", "exact", "columns", "samples", "probe"):
        raise InputError(f"method: expected 'auto', 'exact', 'columns', 'samples' or 'probe', got {method!r}")

    have_selinv = selinv_available()
    W = None
    if method == "auto":
        if exact_is_auto(n):
            method = "exact"
        else:
            try:
                W = sqrt_factor(A, prior_factor=prior_factor, H=H, Rinv=Rinv)
                method = "samples"
            except InputError:
                method = "exact" if have_selinv else "probe"

    sel = slice(None) if idx is None else idx
    n_solves = 0
    details: dict = {}
    if method == "exact":
        if n <= DENSE_MAX and not (have_selinv and n > 500):
            var, backend = _exact_dense(A), "dense"
        elif have_selinv:
            var, backend = _exact_selinv(A), "selinv"
        elif n <= COLUMNS_EXACT_MAX:
            from .solve import DirectSolver

            want = np.arange(n) if idx is None else np.unique(idx)
            vals, _ = _columns(A, want, DirectSolver(A), None, block=256)
            var = np.full(n, np.nan)
            var[want] = vals
            backend = "direct"
        else:
            raise MissingDependencyError(
                f"method='exact' for n = {n} > {COLUMNS_EXACT_MAX} needs the 'selinv' package "
                "(pip install selinv; it builds with gfortran, cmake and liblapack-dev); "
                "or use method='samples' / 'probe'"
            )
        v = var[sel]
        return VarianceResult(v, "exact", backend, 0.0, np.zeros_like(v), time.perf_counter() - t0, 0, idx, details)

    if solver is None:
        solver = _default_solver(A, 1e-8)
    if method == "columns":
        want = np.arange(n) if idx is None else idx
        tol = 1e-10 if rtol is None else float(rtol)
        v, worst = _columns(A, want, solver, tol)
        backend = "direct" if getattr(solver, "method", "") == "direct" else "multigrid"
        # the error of r_ii is of the order of the relative residual of the solves
        return VarianceResult(v, "columns", backend, worst, np.abs(v) * worst, time.perf_counter() - t0, want.size, idx, dict(solve_residual=worst))

    rng = as_rng(rng)
    if method == "samples":
        if W is None:
            W = sqrt_factor(A, prior_factor=prior_factor, H=H, Rinv=Rinv)
        tol = 1e-3 if rtol is None else float(rtol)
        var, se, details = _samples_rbmc(A, W, solver, int(n_samples), rng, tol, int(patch_size), int(n_partitions))
        v, s = var[sel], se[sel]
        stated = float(np.sqrt(2.0 / np.pi) * np.mean(s / v))
        return VarianceResult(v, "samples", "multigrid", stated, s, time.perf_counter() - t0, int(n_samples), idx, details)

    # probe
    tol = 1e-6 if rtol is None else float(rtol)
    var, details = _probe(A, solver, int(n_probes), tol)
    n_solves = details["n_colours"]
    stated = float("nan")
    if n_check > 0:
        check = rng.choice(n, size=min(int(n_check), n), replace=False)
        exact_c, _ = _columns(A, check, solver, 1e-10)
        rel = np.abs(var[check] - exact_c) / exact_c
        stated = float(rel.mean())
        details.update(check_indices=check, check_max_relative_error=float(rel.max()))
        n_solves += check.size
        if stated > 0.25:
            warnings.warn(
                f"posterior_variance(method='probe'): measured mean relative error {stated:.0%} on "
                f"{check.size} check vertices; use method='exact' (selinv) or 'samples'",
                RuntimeWarning,
                stacklevel=2,
            )
    v = var[sel]
    return VarianceResult(v, "probe", "multigrid", stated, np.full_like(v, np.nan), time.perf_counter() - t0, n_solves, idx, details)
