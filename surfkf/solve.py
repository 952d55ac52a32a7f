"""MAP estimation: sparse SPD solves with multigrid (pyamg), precompute-then-solve.

The MAP surface of a quadratic prior and Gaussian springs solves eq. (12),

    (K + H^T R^-1 H) u = H^T R^-1 d   (+ K u_rest when the prior has a rest shape),

i.e. ``A u = b`` (eq. 13).  :class:`MapSolver` holds a multigrid hierarchy for ``A`` and reuses it:
when only the data term changes (a new scan, re-attached springs) :meth:`MapSolver.update` keeps
the hierarchy's interpolation operators and recomputes only the Galerkin coarse operators,
the smoothers and the coarse factorization, which is several times cheaper than a rebuild and
converges nearly as fast as a fresh hierarchy.

Choice of multigrid (measured, see ``scripts/bench_solver.py`` and ``docs/solver.md``), always as
a CG preconditioner with one symmetric Gauss-Seidel sweep before and after each coarse correction:

* membrane (order 1) systems: smoothed aggregation with the constants as near-null space.  It
  takes 6-10 CG iterations where classical Ruge-Stuben AMG (``method='rs'``) takes 5-8, but its
  operator complexity is 1.1 instead of 2.0, so a per-scan update + solve is 1.5-2.7x faster and
  the hierarchy half as large;
* thin-plate (order 2) systems: smoothed aggregation with the near-null space ``B = {1, x, y}``
  (meshes ``{1, x, y, z}``) and energy-minimizing prolongation smoothing; pyamg's default
  smoothed aggregation (``B = 1``, Jacobi prolongation smoothing) needs several times more
  iterations or stalls on strongly smoothed thin plates, and classical AMG stalls too.

Small systems (and the tests' references) use a sparse direct solve.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .errors import ConvergenceError, InputError

__all__ = [
    "SolveInfo",
    "MapSolver",
    "VCycle",
    "DiagonalGalerkin",
    "ProductGalerkin",
    "grid_prolongation",
    "pcg",
    "DirectSolver",
    "map_system",
    "map_estimate",
    "spd_solve",
]

#: Coarsest-level solver.  Sparse LU, not pyamg's default dense pseudo-inverse: aggregation can
#: stop with a few thousand coarse unknowns (strongly data-dominated systems), where an SVD per
#: refactorization costs seconds (measured: 11 s per frame at 1912 coarse unknowns).
COARSE_SOLVER = "splu"

#: Systems with at most this many unknowns are solved directly by ``method="auto"`` (the
#: crossover of one-off solves; see ``direct_threshold`` of :class:`MapSolver`).
DIRECT_THRESHOLD = 4000

#: Smoothed aggregation coarsens until at most this many aggregates remain (each carries one
#: unknown per near-null vector): with 500 a 10k-vertex thin plate kept 1912 coarse unknowns whose
#: sparse LU dominated every V-cycle (2.3x slower per scan than with 100, and 2.6x the memory).
SA_MAX_COARSE = 100

#: Prolongation smoothing of ``method='sa'``: energy minimization (pyamg's CG on the
#: prolongator's sparsity pattern), the near-null space kept exactly; Jacobi smoothing needs
#: 46-55 CG iterations on a thin plate where this needs 10-13.  The pattern drops entries below
#: 0.05 of their row's largest before smoothing (``prefilter``): a sparser P, coarse operators
#: and hierarchy (thin plate on a 40k icosphere 1011 -> 766 bytes per unknown, 512^2 grid
#: 790 -> 670), per-scan time equal or lower (512^2 strong 1.04 -> 0.88 s).  Always its 4
#: iterations (``tol`` the smallest float, not pyamg's 1e-8): pyamg stops the smoothing when
#: ``<R, D^-1 R>`` falls below ``tol``, an absolute threshold, so the hierarchy of ``c A`` was
#: not that of ``A`` (a 40k-vertex filter's matrix at unit density stopped after 2 iterations on
#: its third level); without it the setup depends on ratios of entries only
#: (:meth:`MapSolver.scaled`), and matrices of ordinary scale get the same hierarchy as before.
SA_SMOOTH = ("energy", {"prefilter": {"theta": 0.05}, "tol": float(np.finfo(np.float64).tiny)})
#: ``SA_SMOOTH``'s prefilter threshold, the default of ``MapSolver(prefilter=...)``.
SA_PREFILTER = 0.05

#: Strength of connection of ``method='sa'``, per level (the last entry repeats): on the finest
#: level every matrix neighbour counts (theta 0: the stencil is the model's), on the coarser ones
#: couplings below 0.05 sqrt(|a_ii a_jj|) do not.  Galerkin coarse matrices are dense (60-70
#: entries per row on a 40k-vertex thin plate), and with theta 0 their aggregates swallow 40
#: aggregates of the level above, too coarse for the biharmonic's smooth modes:
#: ``scripts/bench_solver.py``, strongly smoothed thin plate, 45 -> 20 CG iterations per scan
#: (icosphere 40k) and 33 -> 21 (grid 512^2); moderate smoothing and membranes unchanged (10 and
#: 6-10); theta 0.2 on the coarse levels breaks it (140 iterations).  With ``SA_SMOOTH``'s
#: prefilter on top: 24-25 (icosphere, strong), 19 (grid, strong), 13 (icosphere, moderate),
#: each at equal or lower time per scan.
SA_STRENGTH = (("symmetric", {"theta": 0.0}), ("symmetric", {"theta": 0.05}))

#: ``method='geometric'`` coarsens until at most this many nodes remain.
GEOMETRIC_MAX_COARSE = 1000

#: Coarsest levels up to this size are factored densely (Cholesky) by :class:`VCycle`.
DENSE_COARSE = 1500

#: :class:`DiagonalGalerkin` is used when its map has at most this many entries per unknown
#: (12 bytes each) and at most ``GALERKIN_MAX_ENTRIES`` in all: membranes (7-12 per unknown) and
#: thin plates on meshes (43 with 3 near-null vectors: 0.5 against 2.1 ms per 10k-vertex depth
#: frame, 29 ms once to build).  A grid thin plate's map (96 per unknown on a 512^2 grid, 1.2 KB)
#: or one with 4 near-null vectors (170) is computed on every update instead
#: (:class:`ProductGalerkin`: no map to build or keep).
GALERKIN_MAX_PER_UNKNOWN = 64
GALERKIN_MAX_ENTRIES = 20_000_000

#: :func:`_drop_empty_coarse_unknowns` removes interpolation columns whose entries are all at
#: most this fraction of the interpolation's largest.
EMPTY_COLUMN = 1e-4


#: :func:`pcg` recomputes the residual from ``A`` every this many iterations.
PCG_RECOMPUTE = 8

#: :meth:`MapSolver.solve` at ``rtol`` of at least this judges convergence by CG's recurrence
#: residual; tighter, by ``b - A x`` recomputed (one more product).
RECURRENCE_RTOL = 1e-6

#: ``relative_to='initial'``: the target ``rtol |b - A x0|`` is never below this fraction of
#: ``|b|``, where rounding stops CG (a warm start within 1e-12 of the solution would otherwise
#: run to ``maxiter`` and report no convergence; found by review).
INITIAL_FLOOR = 1e-13


@dataclass
class SolveInfo:
    """What a solve did.

    Attributes
    ----------
    iterations : int
        Krylov iterations (summed over right-hand-side columns); 0 for a direct solve.
    residuals : list of float
        Relative residual norms ``|b - A x| / |b|`` per iteration (last column solved).
    converged : bool
        Whether every column reached ``rtol``.
    method : str
        ``'rs'``, ``'sa'`` or ``'direct'``.
    final_residual : float
        Largest relative residual over the columns at exit (at ``rtol >= RECURRENCE_RTOL``
        CG's recurrence residual, which equals ``|b - A x| / |b|`` to rounding).
    """

    iterations: int = 0
    residuals: list = field(default_factory=list)
    converged: bool = True
    method: str = "direct"
    final_residual: float = 0.0


def _as_square_csr(A, name="A") -> sp.csr_matrix:
    if not sp.issparse(A):
        raise InputError(f"{name}: expected a scipy.sparse matrix, got {type(A).__name__}")
    if A.shape[0] != A.shape[1]:
        raise InputError(f"{name}: expected a square matrix, got shape {A.shape}")
    known_sorted = isinstance(A, sp.csr_matrix) and A.has_sorted_indices  # scipy caches it once known
    A = sp.csr_matrix(A, dtype=np.float64)
    if known_sorted:
        A.has_sorted_indices = True  # else a scan again when the hierarchy asks
    if A.nnz and not np.isfinite(A.data).all():
        raise InputError(f"{name}: contains NaN or inf entries")
    return A


def _rhs(b, n) -> np.ndarray:
    b = np.asarray(b, dtype=np.float64)
    if b.shape[0] != n or b.ndim > 2:
        raise InputError(f"b: expected shape ({n},) or ({n}, k), got {b.shape}")
    if not np.isfinite(b).all():
        raise InputError("b: contains NaN or inf")
    return b


class DirectSolver:
    """Sparse direct solver with the same interface as :class:`MapSolver` (a reference).

    Parameters
    ----------
    A : (n, n) sparse SPD matrix
    """

    method = "direct"

    def __init__(self, A):
        self.A = _as_square_csr(A)
        self._lu = spla.splu(self.A.tocsc())

    def update(self, A) -> None:
        """Refactor for a new matrix ``A``."""
        self.__init__(A)

    def solve(self, b, x0=None, rtol=None):
        """Solve ``A x = b``; ``b : (n,) or (n, k)``.  Returns ``(x, SolveInfo)``."""
        b = _rhs(b, self.A.shape[0])
        x = self._lu.solve(b)
        res = _relres(self.A, x, b)
        return x, SolveInfo(0, [res], True, "direct", res)


def _as_scale(c) -> float:
    """A positive finite scale factor as ``float``."""
    if isinstance(c, bool) or not isinstance(c, (int, float, np.integer, np.floating)):
        raise InputError(f"c: expected a positive number, got {type(c).__name__}")
    c = float(c)
    if not (np.isfinite(c) and c > 0.0):
        raise InputError(f"c: expected a positive finite number, got {c}")
    return c


def _on_pattern(pattern: sp.csr_matrix, data: np.ndarray) -> sp.csr_matrix:
    """``data`` on a sorted csr ``pattern``, sharing its index arrays as read-only views.

    An edit in place (e.g. dropping explicit zeros) would corrupt every later matrix on the
    pattern, so it raises instead; the sorted flag is set (scipy would scan for it).
    """
    indices, indptr = pattern.indices.view(), pattern.indptr.view()
    indices.flags.writeable = indptr.flags.writeable = False
    M = sp.csr_matrix((data, indices, indptr), shape=pattern.shape)
    M.has_sorted_indices = True
    return M


def _same_pattern(A, indptr, indices, *, compare: bool = True) -> bool:
    """Whether csr ``A`` has the pattern ``(indptr, indices)``: the same read-only memory (cheap), or equal arrays.

    The memory shortcut only for read-only views (matrices on a fixed pattern, :func:`_on_pattern`):
    a writable array could have been edited in place.  ``compare=False``: the shortcut alone.
    """
    if A.shape[0] != indptr.shape[0] - 1 or A.nnz != indices.shape[0]:
        return False
    for a, b in ((A.indptr, indptr), (A.indices, indices)):
        same = (not a.flags.writeable and a.__array_interface__["data"][0] == b.__array_interface__["data"][0]
                and a.dtype == b.dtype and a.shape == b.shape and a.strides == b.strides)
        if not (same or (compare and np.array_equal(a, b))):
            return False
    return True


def _sorted_csr(M) -> sp.csr_matrix:
    if not (isinstance(M, sp.csr_matrix) and M.has_sorted_indices):  # keep identity when possible
        M = sp.csr_matrix(M).sorted_indices()  # a copy: arrays shared with a caller's stay as they are
    return M


def _relres(A, x, b) -> float:
    bn = np.linalg.norm(b, axis=0)
    rn = np.linalg.norm(b - A @ x, axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        r = np.where(bn > 0, rn / np.where(bn > 0, bn, 1.0), rn)
    return float(np.max(r))


def grid_prolongation(shape) -> sp.csr_matrix:
    """Multilinear interpolation from the every-other-node coarse grid of a regular grid.

    Along each axis of ``n`` nodes the coarse grid keeps the even ones (``(n + 1) // 2``); an odd
    fine node takes the mean of its two coarse neighbours (the last one, when ``n`` is even, its
    left neighbour).  Axes of fewer than 3 nodes are not coarsened.  The product over the axes is
    the tensor (Kronecker) product, in C (row-major) node order like ``numpy.indices``.

    Parameters
    ----------
    shape : tuple of int
        Nodes per axis.

    Returns
    -------
    P : (prod(shape), prod(coarse shape)) csr
    coarse_shape : tuple of int
    """
    mats, coarse = [], []
    for n in (int(v) for v in shape):
        if n < 3:
            mats.append(sp.identity(n, format="csr"))
            coarse.append(n)
            continue
        nc = (n + 1) // 2
        i = np.arange(n)
        left = i // 2
        right = np.minimum(left + (i % 2), nc - 1)
        w = np.where((i % 2 == 1) & (right != left), 0.5, 1.0)
        rows = np.concatenate([i, i[right != left]])
        cols = np.concatenate([left, right[right != left]])
        vals = np.concatenate([w, w[right != left]])
        mats.append(sp.csr_matrix((vals, (rows, cols)), shape=(n, nc)))
        coarse.append(nc)
    P = mats[0]
    for M in mats[1:]:
        P = sp.kron(P, M, format="csr")
    return P.tocsr(), tuple(coarse)


class DiagonalGalerkin:
    """First coarse operator of ``A = C + diag(x)`` as a linear function of ``x``.

    ``P^T (C + diag(x)) P = P^T C P + sum_i x_i p_i p_i^T`` (``p_i`` the i-th row of ``P``):
    with ``P^T C P`` and the map ``T : x -> data of sum_i x_i p_i p_i^T`` precomputed, a new
    coarse operator costs one sparse mat-vec instead of two sparse matrix products (measured
    13 ms -> 1.7 ms for a 10k-vertex thin plate with 4 near-null vectors).

    Parameters
    ----------
    C : (n, n) sparse
        The part that never changes (e.g. a prior stiffness).
    P : (n, n_c) csr
        Interpolation (``R = P^T``).
    """

    def __init__(self, C, P):
        P = sp.csr_matrix(P, copy=True)
        P.eliminate_zeros()  # a stored zero would index a pattern entry that P^T P does not have
        P.sort_indices()
        n = P.shape[0]
        PtCP = _sorted_csr((P.T @ _as_square_csr(C, "C") @ P).tocsr())
        # pattern: union of P^T C P and P^T P (entries fed by the diagonal alone)
        Z = _sorted_csr((abs(PtCP) + abs(P.T) @ abs(P)).tocsr())
        Z.data[:] = 0.0
        self.pattern = Z
        from .galerkin_kernel import pair_positions, pattern_positions

        # C's coarse data placed in Z's pattern (PtCP is canonical: no duplicates; a stored
        # zero the sum above dropped has no position and nothing to place)
        at = pattern_positions(PtCP.indptr, PtCP.indices, Z.indptr, Z.indices)
        if np.any(PtCP.data[at < 0]):
            raise RuntimeError("DiagonalGalerkin: P^T C P has entries outside its own pattern")
        self.c_data = np.zeros(Z.nnz)
        self.c_data[at[at >= 0]] = PtCP.data[at >= 0]
        # T^T: row i holds, for every pair (a, b) of fine row i's nonzeros, p_ia p_ib at the
        # position of (a, b) in Z (one compiled pass, surfkf.galerkin_kernel)
        size = self.size(P)
        if Z.nnz >= 2**31 or size >= 2**31:  # int32 indices
            raise InputError(f"DiagonalGalerkin: the map would hold {size} entries; use ProductGalerkin")
        indptr, pos, val = pair_positions(P.indptr, P.indices, P.data, Z.indptr, Z.indices)
        indptr = indptr.astype(np.int32)
        if pos.size and pos.min() < 0:  # P holds no stored zeros: every pair is in P^T P
            raise RuntimeError("DiagonalGalerkin: a pair of P's nonzeros is missing from P^T P")
        self._Tt = sp.csr_matrix((val, pos, indptr), shape=(n, Z.nnz))

    def scaled(self, c: float) -> "DiagonalGalerkin":
        """The map of ``c C`` for a positive ``c`` (``c x`` then gives ``c`` times the operator); ``T`` is shared."""
        out = copy.copy(self)
        out.c_data = self.c_data * _as_scale(c)
        return out

    @staticmethod
    def size(P) -> int:
        """Entries of ``T`` for interpolation ``P`` (sum over fine rows of nnz squared)."""
        cnt = np.diff(sp.csr_matrix(P).indptr).astype(np.int64)
        return int(np.sum(cnt * cnt))

    def __call__(self, x) -> sp.csr_matrix:
        """``P^T (C + diag(x)) P`` as a sorted csr matrix."""
        return _on_pattern(self.pattern, self.c_data + self._Tt.T @ np.asarray(x, dtype=np.float64))


class ProductGalerkin:
    """``P^T (C + diag(x)) P`` from a precomputed ``P^T C P`` and one product ``P^T (x P)``.

    The same operator as :class:`DiagonalGalerkin` for problems whose map would be too large to
    keep: ``P^T diag(x) P`` takes one sparse product of ``P``'s pattern with itself, a third of
    the triple product ``R A P`` with the fine matrix (measured 0.07 against 0.17 s on a 512^2
    thin plate), at the memory of one coarse matrix.

    Parameters
    ----------
    C : (n, n) sparse
        The part of every later matrix that never changes (e.g. a prior stiffness).
    P : (n, n_c) csr
        Interpolation from the first coarse level.
    R : (n_c, n) csr, optional
        ``P^T`` where the caller holds it already (not copied).
    """

    def __init__(self, C, P, R=None):
        self._P = _sorted_csr(sp.csr_matrix(P))
        self._R = _sorted_csr(self._P.T.tocsr() if R is None else sp.csr_matrix(R))
        if self._R.shape != self._P.shape[::-1]:
            raise InputError(f"R: expected shape {self._P.shape[::-1]}, got {self._R.shape}")
        self._PtCP = _sorted_csr((self._R @ _as_square_csr(C, "C") @ self._P).tocsr())

    def scaled(self, c: float) -> "ProductGalerkin":
        """The same for ``c C``, ``c`` positive; ``P`` and ``R`` are shared."""
        out = copy.copy(self)
        out._PtCP = _sorted_csr((self._PtCP * _as_scale(c)).tocsr())
        return out

    def __call__(self, x) -> sp.csr_matrix:
        """``P^T (C + diag(x)) P`` for ``x : (n,) float64``, as a sorted ``(n_c, n_c)`` csr matrix."""
        x = np.asarray(x, dtype=np.float64)
        P = self._P
        if x.shape != (P.shape[0],):
            raise InputError(f"x: expected shape ({P.shape[0]},), got {x.shape}")
        xP = sp.csr_matrix((P.data * np.repeat(x, np.diff(P.indptr)), P.indices, P.indptr), shape=P.shape)
        return _sorted_csr((self._PtCP + self._R @ xP).tocsr())


class GalerkinProduct:
    """``R A P`` for matrices ``A`` on one sparsity pattern: the patterns found once, values per call.

    A sparse product finds its pattern every time (scipy's takes a symbolic pass, and a numeric
    pass that drops the entries that cancel); for a hierarchy updated every frame with the
    same patterns only the values change.  The patterns here are structural (every product of
    stored entries, cancelled or not), so they hold every later matrix's.  2.0 against 8.1 ms
    on a 40k-vertex filter's second coarse level, the same values to 7e-16
    (:func:`surfkf.galerkin_kernel.triple_product`).

    Parameters
    ----------
    A : (n, n) csr, sorted
        A matrix on the pattern (its values are not used).
    R : (n_c, n) csr
    P : (n, n_c) csr
    """

    def __init__(self, A, R, P):
        from .jit import unsigned

        def ones(M):  # positive values: no product cancels
            M = _sorted_csr(sp.csr_matrix(M))
            return M, sp.csr_matrix((np.ones(M.nnz), M.indices, M.indptr), shape=M.shape)

        self._P_in = P
        (A, A1), (self._P, P1), (self._R, R1) = ones(A), ones(P), ones(R)
        if self._P.shape != (A.shape[0], self._R.shape[0]) or self._R.shape[1] != A.shape[0]:
            raise InputError(f"GalerkinProduct: shapes {self._R.shape}, {A.shape}, {self._P.shape} do not chain")
        B = _sorted_csr((A1 @ P1).tocsr())
        C = _sorted_csr((R1 @ B).tocsr())
        self._indptr, self._indices = A.indptr, A.indices  # kept: the memory a matching A shares
        self._C = sp.csr_matrix((np.zeros(C.nnz), C.indices, C.indptr), shape=C.shape)
        u = unsigned
        self._arrays = (u(self._P.indptr), u(self._P.indices), self._P.data, u(self._R.indptr), u(self._R.indices),
                        self._R.data, u(B.indptr), u(B.indices), u(C.indptr), u(C.indices), int(C.shape[0]))

    @property
    def pattern(self) -> sp.csr_matrix:
        """The pattern of ``R A P`` (zeros; the index arrays every result shares, read-only)."""
        return _on_pattern(self._C, self._C.data)

    def P_is(self, P) -> bool:
        """Whether the product was built for interpolation ``P`` (the same object)."""
        return P is self._P_in

    def matches(self, A) -> bool:
        """Whether ``A`` (csr) has the pattern (:func:`_same_pattern`)."""
        return _same_pattern(A, self._indptr, self._indices)

    def __call__(self, A) -> sp.csr_matrix:
        """``R A P`` as a sorted csr matrix on the product's pattern, for ``A`` that :meth:`matches`."""
        from .galerkin_kernel import triple_product
        from .jit import unsigned

        if not (sp.isspmatrix_csr(A) and self.matches(A)):
            raise InputError("GalerkinProduct: A does not have the pattern the product was built for")
        pp, pi, px, rp, ri, rx, bp, bi, cp, ci, nc = self._arrays
        data = triple_product(unsigned(A.indptr), unsigned(A.indices), np.ascontiguousarray(A.data, dtype=np.float64),
                              pp, pi, px, rp, ri, rx, bp, bi, cp, ci, nc)
        return _on_pattern(self._C, data)


class VCycle:
    """One multigrid V-cycle as a fixed SPD preconditioner ``z = M r``, without per-call overhead.

    The same cycle as pyamg's ``MultilevelSolver.aspreconditioner(cycle='V')`` with the
    symmetric Gauss-Seidel smoothers of :class:`MapSolver` (one forward and one backward sweep
    before and after each coarse correction), each level's work two compiled loops
    (:mod:`surfkf.cycle_kernel`: 0.62-0.67x the time of pyamg's relaxation and scipy's products
    at 10k-40k unknowns; pyamg's Python-level cycle, a residual norm and checks per application,
    cost 1.4x the work itself on a 10k-unknown thin plate).  The coarsest level is factored
    once (dense Cholesky up to ``DENSE_COARSE`` unknowns, else sparse LU).

    Parameters
    ----------
    levels : list of pyamg levels
        ``A`` on every level, ``P`` on all but the last (csr, or converted to it; the
        restriction is ``P^T``).
    dtype : {float32, float64}
        Precision of the sweeps and transfers (the coarsest solve is float64).  A V-cycle is a
        preconditioner, correct to a few digits: in float32 it moves 2/3 of the bytes per
        matrix entry (4-byte values beside the 4-byte indices) and the CG it preconditions
        needs the same iterations (measured to rtol 1e-8 on thin plates and membranes,
        ``docs/solver.md``); the float32 copies share the index arrays (viewed unsigned).  The operators are
        scaled by the power of two nearest ``1 / max|A_0|`` (``1 / max diag A_0``: SPD) and the input to unit
        max-norm, so a matrix of any magnitude stays inside float32's range; a cycle that
        still produces non-finite values (a near-singular coarse level) falls back to float64
        for good.
    previous : VCycle, optional
        The cycle this one replaces after :meth:`MapSolver.update`: its float32 copies of the
        interpolations ``P`` (unchanged by an update) are reused instead of converted again.
    """

    def __init__(self, levels, dtype=np.float32, *, previous: "VCycle | None" = None):
        self.dtype = np.dtype(dtype)
        if self.dtype not in (np.dtype(np.float32), np.dtype(np.float64)):
            raise InputError(f"dtype: expected float32 or float64, got {self.dtype}")
        self._levels_in = levels
        self._build(previous)

    def _build(self, previous) -> None:
        import scipy.linalg as sla

        from .cycle_kernel import prepare  # numba loads on first use only
        from .jit import unsigned

        levels = self._levels_in
        # Each level's diagonal positions, kept per pattern: an update changes the values on
        # the same (read-only, shared) pattern, whose search need not be repeated.
        previous_patterns = previous._patterns if previous is not None else []
        known = []
        for k, lv in enumerate(levels[:-1]):
            pp = previous_patterns[k] if k < len(previous_patterns) else None
            same = pp is not None and pp[2] is not None and _same_pattern(lv.A, pp[0], pp[1], compare=False)
            known.append(pp[2] if same else None)
        # a power of two: exact, and the cycle of c A is (1/c) times the cycle of A
        self._c = 1.0
        if self.dtype == np.float32:
            # max |a_ij| is max a_ii for an SPD matrix: over the diagonal where its positions
            # are known (40k: 0.05 against 0.14 ms), else over all entries (no search)
            data = levels[0].A.data
            if known and known[0] is not None:
                diagonal = data[known[0][2]]
                d = max(float(diagonal.max()), -float(diagonal.min())) if diagonal.size else 0.0
            else:
                d = max(float(data.max()), -float(data.min())) if data.size else 0.0
            if np.isfinite(d) and d > 0.0:
                self._c = float(2.0 ** -np.round(np.log2(d)))
        # transfers unchanged since `previous` (an update changes only the A's) keep their copies
        old = {}
        if previous is not None and previous.dtype == self.dtype:
            old = {id(src): (src, cp) for src, cp in previous._sources}
        self._sources = []
        self._levels = []
        self._patterns = []
        for lv, kn in zip(levels[:-1], known):
            A = _sorted_csr(lv.A)
            ptr, idx = unsigned(A.indptr), unsigned(A.indices)
            val, dinv, diag, split, dpos = prepare(ptr, idx, A.data, self._c, self.dtype,
                                                   known=None if kn is None else kn[:2])
            if kn is None:  # usable next time if no diagonal is stored twice
                kn = (split, dpos, dpos[dpos >= 0]) if not (dpos < -1).any() else None
            self._patterns.append((A.indptr, A.indices, kn))
            src, cp = old.get(id(lv.P), (None, None))
            if src is not lv.P:
                P = _sorted_csr(lv.P)
                cp = (unsigned(P.indptr), unsigned(P.indices), np.ascontiguousarray(P.data, dtype=self.dtype),
                      int(P.shape[1]))
            self._sources.append((lv.P, cp))
            self._levels.append((ptr, idx, val, dinv, diag, split) + cp)
        Ac = levels[-1].A  # scaled by c as a dense array where it is factored densely (no sparse copy)
        self._dense = None
        if Ac.shape[0] <= DENSE_COARSE:
            try:
                self._dense = sla.cho_factor(Ac.toarray() * self._c)
            except np.linalg.LinAlgError:  # numerically semidefinite (no data yet): pivot instead
                self._dense = None
        if self._dense is None:
            self._lu = spla.splu(sp.csc_matrix(Ac * self._c))

    def _coarse(self, b):
        import scipy.linalg as sla

        b = np.asarray(b, dtype=np.float64)
        x = sla.cho_solve(self._dense, b) if self._dense is not None else self._lu.solve(b)
        return x.astype(self.dtype, copy=False)

    def __call__(self, b) -> np.ndarray:
        """``M b`` for ``b : (n,)`` (float64 in, float64 out)."""
        b = np.asarray(b, dtype=np.float64)
        scale = float(np.max(np.abs(b))) if b.size else 0.0
        if not scale > 0.0:  # zero, or NaN passed on for the caller to see
            return b * 0.0
        # the compiled sweeps read raw memory: a contiguous copy in the cycle's precision
        with np.errstate(over="ignore", invalid="ignore"):
            x = self._cycle(np.ascontiguousarray(b / scale, dtype=self.dtype))
        if self.dtype == np.float32 and not np.isfinite(x).all():
            self.dtype = np.dtype(np.float64)  # float32 range exceeded: this cycle in float64
            self._build(None)
            x = self._cycle(np.ascontiguousarray(b / scale))
        return x.astype(np.float64) * (scale * self._c)

    def _cycle(self, b) -> np.ndarray:
        from .cycle_kernel import correct_smooth, smooth_restrict

        # down: smooth from zero, restrict the residual; up: correct and smooth again
        xs, bs = [], [b]
        for ptr, idx, val, dinv, diag, split, pptr, pidx, pval, nc in self._levels:
            x = np.empty(ptr.shape[0] - 1, dtype=self.dtype)
            bc = np.empty(nc, dtype=self.dtype)
            smooth_restrict(ptr, idx, val, dinv, diag, split, x, bs[-1], pptr, pidx, pval, bc)
            xs.append(x)
            bs.append(bc)
        xc = self._coarse(bs[-1])
        for k in range(len(self._levels) - 1, -1, -1):
            ptr, idx, val, dinv, _, _, pptr, pidx, pval, _ = self._levels[k]
            correct_smooth(pptr, pidx, pval, xc, ptr, idx, val, dinv, xs[k], bs[k])
            xc = xs[k]
        return xc


def pcg(A, b, M, *, x0=None, rtol: float = 1e-8, maxiter: int = 500, relative_to: str = "rhs"):
    """Preconditioned conjugate gradients for SPD ``A x = b``.

    Stops when ``|b - A x| <= rtol |b|`` (``relative_to='rhs'``) or ``<= rtol |b - A x0|``
    (``'initial'``), the recurrence residual, recomputed from ``A`` every ``PCG_RECOMPUTE``
    iterations so that rounding cannot fake convergence at tight ``rtol``.

    Parameters
    ----------
    A : (n, n) sparse SPD
    b : (n,) float64
    M : callable
        SPD preconditioner, ``M(r) -> (n,)``; it may be SPD only to rounding (a float32
        :class:`VCycle`): the Polak-Ribiere ``beta`` keeps CG converging then.  It may return
        ``r`` itself (no preconditioning).
    x0 : (n,) float64, optional
        Initial guess.
    rtol : float
    maxiter : int
    relative_to : {'rhs', 'initial'}
        What ``rtol`` is relative to.  ``'initial'``: a loose tolerance on a warm start still
        asks for progress from it (with ``'rhs'`` a guess within ``rtol |b|`` takes no step);
        the target is at least ``INITIAL_FLOOR |b|``.

    Returns
    -------
    x : (n,) float64
    residuals : list of float
        ``|r_k|`` per iteration, the initial one first.
    """

    def precondition(r):
        z = M(r)
        return z.copy() if np.shares_memory(z, r) else z  # r is updated in place below

    if relative_to not in ("rhs", "initial"):
        raise InputError(f"relative_to: expected 'rhs' or 'initial', got {relative_to!r}")
    x = np.zeros_like(b) if x0 is None else np.array(x0, dtype=np.float64)
    # a zero guess (the filter's warm start when the state is the prediction) needs no product
    r = b.copy() if x0 is None or not x.any() else b - A @ x
    res = [float(np.linalg.norm(r))]
    bn = float(np.linalg.norm(b))
    tol = rtol * (bn or 1.0) if relative_to == "rhs" else max(rtol * res[0], INITIAL_FLOOR * bn)
    if res[0] <= tol:
        return x, res
    z = precondition(r)
    p = z.copy()
    rz = float(r @ z)
    for it in range(1, maxiter + 1):
        Ap = A @ p
        pAp = float(p @ Ap)
        if not pAp > 0.0:  # breakdown (A not positive definite, NaN, or converged to rounding)
            break
        alpha = rz / pAp
        x += alpha * p
        if it % PCG_RECOMPUTE:
            r -= alpha * Ap
        else:
            r = b - A @ x
        res.append(float(np.linalg.norm(r)))
        if res[-1] <= tol:
            break
        z_old, z = z, precondition(r)
        rz_new = float(r @ z)
        # Polak-Ribiere beta (flexible CG): equal to rz_new / rz for an exact SPD M, and robust
        # to the rounding of a float32 V-cycle, which is SPD only to ~1e-7
        p *= (rz_new - float(r @ z_old)) / rz
        p += z
        rz = rz_new
    return x, res


def _drop_empty_coarse_unknowns(ml) -> None:
    """Remove interpolation columns without entries, level by level (in place).

    The prolongator's sparsity prefilter can empty a column, or leave it with entries below
    ``EMPTY_COLUMN`` times P's largest: a coarse unknown that no fine unknown interpolates from,
    with a (numerically) zero row and column in the coarse operator, which is then singular or
    nearly so (seen with a membrane given the affine near-null space).  Removing those columns
    leaves the coarse operator on the other unknowns as it was (up to the dropped tiny entries);
    a level left without unknowns ends the hierarchy.
    """
    levels = ml.levels
    i = 0
    while i < len(levels) - 1:
        P = sp.csr_matrix(levels[i].P)
        used = np.zeros(P.shape[1], dtype=bool)
        big = np.abs(P.data) > EMPTY_COLUMN * (np.abs(P.data).max() if P.nnz else 0.0)
        used[P.indices[big]] = True
        if used.all():
            i += 1
            continue
        if not used.any():  # nothing to interpolate from: level i is the coarsest
            del levels[i + 1:]
            for attr in ("P", "R"):
                if hasattr(levels[i], attr):
                    delattr(levels[i], attr)
            break
        keep = np.flatnonzero(used)
        P = P[:, keep].tocsr()
        levels[i].P, levels[i].R = P, P.T.tocsr()
        levels[i + 1].A = (levels[i].R @ sp.csr_matrix(levels[i].A) @ P).tocsr()
        if i + 1 < len(levels) - 1:  # the removed unknowns' rows of the next interpolation
            levels[i + 1].P = sp.csr_matrix(levels[i + 1].P)[keep, :].tocsr()
            levels[i + 1].R = levels[i + 1].P.T.tocsr()
        if hasattr(levels[i + 1], "B"):
            levels[i + 1].B = np.asarray(levels[i + 1].B)[keep]
        i += 1


class MapSolver:
    """Multigrid-preconditioned CG for SPD systems ``A x = b`` with hierarchy reuse.

    Parameters
    ----------
    A : (n, n) sparse SPD matrix
        System matrix, e.g. ``K + H^T R^-1 H`` (eq. 12).
    method : {'auto', 'rs', 'sa', 'direct', 'geometric'}
        ``'rs'``: classical (Ruge-Stuben) AMG.  ``'sa'``: smoothed aggregation with near-null
        space and energy prolongation smoothing (needed for thin plate, order 2).  ``'geometric'``:
        regular-grid multigrid (needs ``grid_shape``; for membrane-type grid systems).
        ``'auto'``: ``'direct'`` for ``n <= direct_threshold``, else ``'sa'``; for ``order == 1``
        with the constants as near-null space (``coordinates`` unused, unless
        ``near_null_space`` is given), for higher orders with ``B = [1, coordinates]``.
    order : int
        Highest derivative order in the prior (1 membrane, 2 thin plate); used by ``'auto'``.
    coordinates : (n, p) float64, optional
        Node coordinates; for ``'sa'`` the near-null space is ``B = [1, coordinates]`` (the fields
        a thin plate does not penalize), columns scaled to unit RMS.
    near_null_space : (n, k) float64, optional
        Explicit near-null space for ``'sa'`` (overrides ``coordinates``).
    rtol : float
        Default relative residual tolerance.
    relative_to : {'rhs', 'initial'}
        Default reference of ``rtol``: ``|b|``, or the warm start's residual ``|b - A x0|``
        (see :func:`pcg`).
    maxiter : int
        Maximum CG iterations per right-hand side.
    strict : bool
        Raise :class:`~surfkf.errors.ConvergenceError` when ``rtol`` is not reached.
    prefilter : float
        ``'sa'``: entries of the tentative interpolation below this fraction of their row's
        largest are dropped before energy smoothing (:data:`SA_SMOOTH`); larger gives sparser
        interpolation and coarse operators, cheaper cycles and updates, and weaker cycles.
    direct_threshold : int
        Largest ``n`` that ``'auto'`` solves directly.  A direct solver refactorizes on every
        :meth:`update` while multigrid keeps its interpolation, so a solver that is updated
        many times (a filter, once per frame) pays off from far fewer unknowns than
        :data:`DIRECT_THRESHOLD`, the crossover of one-off solves.
    grid_shape : tuple of int, optional
        Node counts of the regular grid the unknowns live on (C order), for
        ``method='geometric'``: multilinear interpolation between every-other-node grids
        (:func:`grid_prolongation`) and Galerkin coarse operators, nearly free to set up.
    fixed : (n, n) sparse, optional
        The part ``C`` of every later matrix that never changes (e.g. a prior stiffness): then
        ``update(A, lumped=x)`` takes the first coarse operator from ``C + diag(x)`` through
        :class:`DiagonalGalerkin`, one sparse mat-vec instead of a triple product (through
        :class:`ProductGalerkin` where that map would be large, ``GALERKIN_MAX_PER_UNKNOWN``).

    Notes
    -----
    ``update(A_new)`` requires the same sparsity pattern *class* (same unknowns); it keeps the
    interpolation operators P (and R = P^T), and recomputes ``A_{l+1} = R A_l P``, the smoothers
    and the coarse-grid factorization.
    """

    def __init__(
        self,
        A,
        *,
        method: str = "auto",
        order: int = 1,
        coordinates=None,
        near_null_space=None,
        rtol: float = 1e-8,
        relative_to: str = "rhs",
        maxiter: int = 500,
        strict: bool = False,
        fixed=None,
        grid_shape=None,
        direct_threshold: int = DIRECT_THRESHOLD,
        prefilter: float = SA_PREFILTER,
    ):
        self.A = _sorted_csr(_as_square_csr(A))  # the hierarchy's finest level, sorted for its sweeps
        n = self.A.shape[0]
        if method not in ("auto", "rs", "sa", "direct", "geometric"):
            raise InputError(f"method: expected 'auto', 'rs', 'sa', 'direct' or 'geometric', got {method!r}")
        self._grid_shape = None
        if method == "geometric":
            if grid_shape is None or int(np.prod(grid_shape)) != n:
                raise InputError(f"grid_shape: method='geometric' needs the grid's node counts (product {n}), "
                                 f"got {grid_shape!r}")
            self._grid_shape = tuple(int(v) for v in grid_shape)
        if method == "auto":
            if isinstance(direct_threshold, bool) or not isinstance(direct_threshold, (int, np.integer)) \
                    or direct_threshold < 0:
                raise InputError(f"direct_threshold: expected a non-negative integer, got {direct_threshold!r}")
            method = "direct" if n <= direct_threshold else "sa"
            if order <= 1:
                # A membrane penalizes x and y: only the constants are near-null, and every extra
                # candidate would add a coarse unknown per aggregate (measured 4x slower per scan).
                coordinates = None
        self.method = method
        try:
            self.prefilter = float(prefilter)
        except (TypeError, ValueError):
            raise InputError(f"prefilter: expected a fraction in [0, 1), got {prefilter!r}") from None
        if not 0.0 <= self.prefilter < 1.0:
            raise InputError(f"prefilter: expected a fraction in [0, 1), got {prefilter!r}")
        self.rtol = float(rtol)
        if relative_to not in ("rhs", "initial"):
            raise InputError(f"relative_to: expected 'rhs' or 'initial', got {relative_to!r}")
        self.relative_to = relative_to
        self.maxiter = int(maxiter)
        self.strict = bool(strict)
        self._B = None
        if method == "sa":
            self._B = self._near_null(n, coordinates, near_null_space)
        self._build()
        self._galerkin = None
        self._products: dict = {}  # level -> GalerkinProduct, or (P, A) for a pattern seen once
        if fixed is not None and self.ml is not None and len(self.ml.levels) > 1:
            fixed = _as_square_csr(fixed, "fixed")
            if fixed.shape != self.A.shape:
                raise InputError(f"fixed: expected shape {self.A.shape}, got {fixed.shape}")
            P0 = self.ml.levels[0].P
            size = DiagonalGalerkin.size(P0)
            if size <= min(GALERKIN_MAX_PER_UNKNOWN * n, GALERKIN_MAX_ENTRIES):
                self._galerkin = DiagonalGalerkin(fixed, P0)
                # the coarser levels of every lumped update are on patterns known now: their
                # products are set up here, not in the first updates
                pattern = self._galerkin.pattern
                for i in range(1, len(self.ml.levels) - 1):
                    lv = self.ml.levels[i]
                    prod = self._products[i] = GalerkinProduct(pattern, lv.R, lv.P)
                    pattern = prod.pattern
            else:
                self._galerkin = ProductGalerkin(fixed, P0, self.ml.levels[0].R)

    @staticmethod
    def _near_null(n, coordinates, near_null_space):
        if near_null_space is not None:
            B = np.asarray(near_null_space, dtype=np.float64)
            if B.ndim == 1:
                B = B[:, None]
            if B.shape[0] != n:
                raise InputError(f"near_null_space: expected {n} rows, got shape {B.shape}")
            if not np.isfinite(B).all():
                raise InputError("near_null_space: expected finite values")
            # Its span, rank-revealed: dependent columns would give the tentative prolongator
            # zero columns and the hierarchy a singular coarse level.
            U, sv, _ = np.linalg.svd(B, full_matrices=False)
            keep = sv > 1e-8 * max(float(sv[0]) if sv.size else 0.0, 1e-300)
            if not keep.any():
                raise InputError("near_null_space: all columns are zero")
            return np.ascontiguousarray(U[:, keep] * np.sqrt(n))
        cols = [np.ones(n)]
        if coordinates is not None:
            X = np.asarray(coordinates, dtype=np.float64)
            if X.ndim == 1:
                X = X[:, None]
            if X.shape[0] != n:
                raise InputError(f"coordinates: expected {n} rows, got shape {X.shape}")
            # The affine fields' span, rank-revealed: a planar mesh in 3-D (a tilted plane
            # template) has three coordinates but only two independent directions, and a
            # dependent column would leave the tentative prolongator with zero columns (a
            # singular coarse level).  Principal directions, each at unit RMS.
            Xc = X - X.mean(axis=0)
            if Xc.shape[1]:
                U, sv, _ = np.linalg.svd(Xc, full_matrices=False)
                keep = sv > 1e-8 * max(float(sv[0]), 1e-300)
                cols.extend(U[:, k] * np.sqrt(n) for k in np.flatnonzero(keep))
        return np.ascontiguousarray(np.column_stack(cols))

    def _build(self):
        import pyamg

        if self.method == "direct":
            self._direct = DirectSolver(self.A)
            self.ml = None
            return
        if self.method == "geometric":
            self.ml = self._geometric_hierarchy()
        elif self.method == "rs":
            self.ml = pyamg.ruge_stuben_solver(self.A, max_coarse=500, keep=False, coarse_solver=COARSE_SOLVER)
        else:
            from .block_pinv import pyamg_block_pinv
            from .energy_smoothing import pyamg_energy_smoothing

            # the energy smoothing's block inverses and CG iterations compiled (a quarter of
            # the setup, and a fifth of the rest)
            with pyamg_block_pinv(), pyamg_energy_smoothing():
                self.ml = pyamg.smoothed_aggregation_solver(
                    self.A,
                    B=self._B,
                    # copies: pyamg extends the strength list (and may edit the dicts) in place
                    smooth=(SA_SMOOTH[0], {**copy.deepcopy(SA_SMOOTH[1]), "prefilter": {"theta": self.prefilter}}),
                    strength=copy.deepcopy(list(SA_STRENGTH)),
                    max_coarse=SA_MAX_COARSE,
                    coarse_solver=COARSE_SOLVER,
                )
            _drop_empty_coarse_unknowns(self.ml)
        self._finish_hierarchy()

    def _geometric_hierarchy(self):
        """Galerkin hierarchy of multilinear interpolations on the regular grid ``grid_shape``."""
        from pyamg.multilevel import MultilevelSolver

        levels = [MultilevelSolver.Level()]
        levels[0].A = self.A
        shape = self._grid_shape
        while int(np.prod(shape)) > GEOMETRIC_MAX_COARSE and max(shape) >= 3:
            P, shape = grid_prolongation(shape)
            lvl = levels[-1]
            lvl.P, lvl.R = P, P.T.tocsr()
            nxt = MultilevelSolver.Level()
            nxt.A = (lvl.R @ lvl.A @ P).tocsr()
            levels.append(nxt)
        return MultilevelSolver(levels, coarse_solver=COARSE_SOLVER)

    def _finish_hierarchy(self, smoothers: bool = True):
        """All operators in CSR, point Gauss-Seidel smoothers: the same cycle fresh and after update.

        pyamg keeps smoothed-aggregation coarse levels (and P, R) as BSR matrices with one block
        column per near-null vector, smoothed by block Gauss-Seidel.  In CSR with point
        Gauss-Seidel the V-cycle needs the same number of CG iterations and a cold solve takes
        5-30 % less time (measured: ``scripts/bench_solver.py``, ``docs/solver.md``).
        """
        from pyamg.multilevel import coarse_grid_solver
        from pyamg.relaxation.smoothing import change_smoothers

        for lvl in self.ml.levels:
            lvl.A = _sorted_csr(lvl.A)
            if hasattr(lvl, "P"):
                lvl.P = _sorted_csr(lvl.P)
                lvl.R = _sorted_csr(lvl.R if hasattr(lvl, "R") else lvl.P.T)
            for attr in ("Acsr", "Acsc", "Absr"):  # cached formats of older matrices would be stale
                if hasattr(lvl, attr):
                    delattr(lvl, attr)
        if smoothers:  # pyamg's Gauss-Seidel smoothers take A when called: set once, valid after updates
            sm = ("gauss_seidel", {"sweep": "symmetric"})
            change_smoothers(self.ml, sm, sm)
        self.ml.coarse_solver = coarse_grid_solver(COARSE_SOLVER)
        previous = getattr(self, "_cycle", None)
        # a cycle that fell back to float64 (float32 range exceeded) stays in float64 for good
        self._cycle = VCycle(self.ml.levels, dtype=np.float32 if previous is None else previous.dtype,
                             previous=previous)

    def update(self, A, *, lumped=None) -> None:
        """Replace the matrix, reusing the hierarchy's interpolation.

        Use when only the data term changed (same unknowns, prior unchanged or nearly so).

        Parameters
        ----------
        A : (n, n) sparse SPD
            The new matrix (used exactly on the finest level).
        lumped : (n,) float64, optional
            With ``fixed=C`` given at construction: a non-negative diagonal with ``A - C``
            ~ ``diag(lumped)`` on smooth fields (e.g. row sums of ``|A - C|``).  The coarse
            operators are then built from ``C + diag(lumped)``: the same CG iterations on the
            filter's systems (measured) at a fraction of the cost.
        """
        A = _as_square_csr(A)
        if A.shape != self.A.shape:
            raise InputError(f"update: expected shape {self.A.shape}, got {A.shape}")
        x = None
        if lumped is not None:  # validated before anything changes
            x = np.asarray(lumped, dtype=np.float64)
            if x.shape != (A.shape[0],) or not np.isfinite(x).all() or (x < 0).any():
                raise InputError(f"lumped: expected ({A.shape[0]},) finite non-negative values, got shape {x.shape}")
        self.A = A
        if self.method == "direct":
            self._direct = DirectSolver(A)
            return
        levels = self.ml.levels
        levels[0].A = A
        first = 0
        if x is not None and self._galerkin is not None:
            levels[1].A = self._galerkin(x)
            first = 1
        for i in range(first, len(levels) - 1):
            levels[i + 1].A = self._coarse_operator(i)
        self._finish_hierarchy(smoothers=False)

    def _coarse_operator(self, i: int) -> sp.csr_matrix:
        """``R A P`` of level ``i``: on patterns found once while level ``i``'s pattern repeats.

        The first update on a new pattern takes scipy's product and remembers the pattern; the
        next one on the same pattern builds a :class:`GalerkinProduct` for it.  Not for the
        finest level: its structural ``A P`` would be kept at about the fine matrix's size times
        the interpolation's row length, for a product that the filter's updates (``lumped``)
        never form.
        """
        lv = self.ml.levels[i]
        A = _sorted_csr(lv.A)
        if i == 0:
            return (lv.R @ A @ lv.P).tocsr()
        products = self._products
        prod = products.get(i)
        if isinstance(prod, GalerkinProduct) and prod.P_is(lv.P) and prod.matches(A):
            return prod(A)
        if isinstance(prod, tuple) and prod[0] is lv.P and _same_pattern(A, prod[1].indptr, prod[1].indices):
            products[i] = GalerkinProduct(A, lv.R, lv.P)
            return products[i](A)
        products[i] = (lv.P, A)  # seen once
        return (lv.R @ A @ lv.P).tocsr()

    def solve(self, b, x0=None, rtol=None, relative_to=None):
        """Solve ``A x = b`` with preconditioned CG (or directly).

        Parameters
        ----------
        b : (n,) or (n, k) float64
            Right-hand side(s); columns are solved one after another with the same hierarchy.
        x0 : same shape as ``b``, optional
            Warm start (e.g. the previous solution).
        rtol : float, optional
            Relative residual tolerance (default: the solver's).
        relative_to : {'rhs', 'initial'}, optional
            What ``rtol`` is relative to (default: the solver's; see :func:`pcg`).

        Returns
        -------
        x : same shape as ``b``
        info : SolveInfo
        """
        n = self.A.shape[0]
        b = _rhs(b, n)
        if self.method == "direct":
            return self._direct.solve(b)
        tol = self.rtol if rtol is None else float(rtol)
        ref = self.relative_to if relative_to is None else relative_to
        if ref not in ("rhs", "initial"):
            raise InputError(f"relative_to: expected 'rhs' or 'initial', got {ref!r}")
        B2 = b.reshape(n, -1)
        X0 = None
        if x0 is not None:
            X0 = np.asarray(x0, dtype=np.float64).reshape(n, -1)
            if X0.shape != B2.shape:
                raise InputError(f"x0: expected shape {b.shape}, got {np.shape(x0)}")
        X = np.empty_like(B2)
        total_it = 0
        worst = 0.0
        converged = True
        residuals: list = []
        for k in range(B2.shape[1]):
            bk = B2[:, k]
            bn = np.linalg.norm(bk)
            if bn == 0.0:
                X[:, k] = 0.0
                continue
            xk, res = pcg(self.A, bk, self._cycle, x0=None if X0 is None else X0[:, k], rtol=tol,
                          maxiter=self.maxiter, relative_to=ref)
            X[:, k] = xk
            residuals = [r / bn for r in res]
            total_it += max(len(res) - 1, 0)
            # the recurrence residual drifts from b - A x by rounding (~1e-16 cond |x|): at loose
            # tolerances it decides convergence as well, without another product
            rk = res[-1] / bn if tol >= RECURRENCE_RTOL else float(np.linalg.norm(bk - self.A @ xk) / bn)
            worst = rk if np.isnan(rk) else max(worst, rk)
            goal = max(tol * res[0] / bn, INITIAL_FLOOR) if ref == "initial" else tol
            if not rk <= 10 * goal:  # NaN is not convergence
                converged = False
        if not converged and self.strict:
            raise ConvergenceError(
                f"{self.method} multigrid CG reached relative residual {worst:.3g} > rtol {tol:.3g} "
                f"in {self.maxiter} iterations"
            )
        return X.reshape(b.shape), SolveInfo(total_it, residuals, converged, self.method, worst)

    def scaled(self, c) -> "MapSolver":
        """A solver for ``c A`` (and ``c C`` as its fixed part), sharing this one's interpolation.

        Smoothed aggregation is invariant to a positive scale of the matrix (strength of
        connection, aggregation and the energy-minimized prolongator depend on ratios of
        entries only), so the hierarchy of ``c A`` is this one's with every operator times
        ``c``: no setup (``SA_SMOOTH`` has no absolute tolerance for this).  To rounding, which
        can flip a tie of the strength or pattern filters, frequent on regular grids (either
        hierarchy is then as good); at a power-of-two ``c`` nothing rounds.  A model whose
        matrices are one matrix times a data-dependent number (a prior weight set from the
        first frame's density) builds its hierarchy once, before the data.  This solver is
        left unchanged.

        Parameters
        ----------
        c : float
            Positive finite scale.

        Returns
        -------
        MapSolver
        """
        c = _as_scale(c)
        out = copy.copy(self)
        out.A = _sorted_csr((self.A * c).tocsr())
        if self.method == "direct":
            out._direct = DirectSolver(out.A)
            return out
        out.ml = copy.copy(self.ml)
        out.ml.levels = [copy.copy(lvl) for lvl in self.ml.levels]
        for lvl in out.ml.levels[1:]:
            lvl.A = _sorted_csr((lvl.A * c).tocsr())
        out.ml.levels[0].A = out.A
        if self._galerkin is not None:
            out._galerkin = self._galerkin.scaled(c)
        out._products = dict(self._products)  # patterns and interpolation shared, the cache not
        out._finish_hierarchy(smoothers=False)  # the cycle's float32 transfers are shared
        return out

    def aspreconditioner(self):
        """The hierarchy as a ``scipy.sparse.linalg.LinearOperator`` (one V-cycle)."""
        if self.ml is None:
            return spla.LinearOperator(self.A.shape, matvec=lambda v: self._direct.solve(v)[0])
        return spla.LinearOperator(self.A.shape, matvec=lambda v: self._cycle(np.ravel(v)))


def map_system(K, H, Rinv, d, *, rest=None):
    """Assemble the MAP normal equations (eq. 12).

    Parameters
    ----------
    K : (n, n) sparse
        Prior stiffness (eq. 8).
    H : (m, n) sparse
        Measurement (interpolation) matrix.
    Rinv : (m,) float64 or (m, m) sparse
        Inverse measurement covariance (spring stiffnesses 1/sigma^2).
    d : (m,) or (m, k) float64
        Data.
    rest : (n,) or (n, k) float64, optional
        Rest shape of the prior: ``E_p = 1/2 (u - rest)^T K (u - rest)``.

    Returns
    -------
    A : (n, n) csr
        ``K + H^T R^-1 H``.
    b : (n,) or (n, k)
        ``H^T R^-1 d + K rest``.
    """
    K = _as_square_csr(K, "K")
    n = K.shape[0]
    if not sp.issparse(H) or H.shape[1] != n:
        raise InputError(f"H: expected a sparse (m, {n}) matrix, got {getattr(H, 'shape', type(H))}")
    m = H.shape[0]
    if sp.issparse(Rinv):
        if Rinv.shape != (m, m):
            raise InputError(f"Rinv: expected ({m}, {m}), got {Rinv.shape}")
        Ri = sp.csr_matrix(Rinv)
    else:
        r = np.asarray(Rinv, dtype=np.float64)
        if r.ndim == 0:
            r = np.full(m, float(r))
        if r.shape != (m,) or (r < 0).any() or not np.isfinite(r).all():
            raise InputError(f"Rinv: expected ({m},) finite non-negative weights, got shape {r.shape}")
        Ri = sp.diags(r)
    d = np.asarray(d, dtype=np.float64)
    if d.shape[0] != m or not np.isfinite(d).all():
        raise InputError(f"d: expected {m} finite rows, got shape {d.shape}")
    HtRi = (H.T @ Ri).tocsr()
    A = (K + HtRi @ H).tocsr()
    b = HtRi @ d
    if rest is not None:
        rest = np.asarray(rest, dtype=np.float64)
        if rest.shape[0] != n:
            raise InputError(f"rest: expected {n} rows, got shape {rest.shape}")
        b = b + K @ rest
    return A, b


def map_estimate(K, H, Rinv, d, *, rest=None, x0=None, **solver_options):
    """One-shot MAP estimate (eq. 12): returns ``(u, SolveInfo)``.

    ``solver_options`` go to :class:`MapSolver` (``method``, ``order``, ``coordinates``,
    ``rtol``...).  For repeated solves with the same unknowns, build a :class:`MapSolver` once
    and call :meth:`MapSolver.update`.
    """
    A, b = map_system(K, H, Rinv, d, rest=rest)
    solver = MapSolver(A, **solver_options)
    return solver.solve(b, x0=x0)


def spd_solve(A, b) -> np.ndarray:
    """Direct sparse solve of ``A x = b`` (reference for tests and small systems)."""
    return DirectSolver(A).solve(b)[0]
