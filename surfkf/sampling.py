"""Random samples of the prior (eq. 18) and of the posterior (eqs. 21, 38-39).

The prior of a quadratic internal energy ``E_p(u) = 1/2 u^T K u`` is the Gibbs distribution
(eq. 18), a zero-mean Gaussian with covariance ``K^-1``; the posterior of eq. (21) with the
quadratic energy (38) is a Gaussian with mean ``u* = A^-1 b`` and covariance ``A^-1``,
``A = K + H^T R^-1 H``.

Two ways to draw posterior samples are implemented:

* ``'cholesky'`` -- Appendix C, eq. (39): factor ``P A P^T = L D L^T`` (sparse, fill-reducing
  permutation ``P``) and add white noise of variance ``D^-1`` in the factored coordinates
  ``v = L^T P u``: ``u = u* + P^T L^-T D^-1/2 z``.
* ``'perturb'`` -- perturbation-optimization, needing only (multigrid) solves with ``A``: if
  ``A = W^T W`` (``W`` stacks the prior factor ``G`` with ``K = G^T G`` and the data rows
  ``R^-1/2 H``), then ``u = u* + A^-1 W^T z``, ``z ~ N(0, I)``, has covariance exactly
  ``A^-1 W^T W A^-1 = A^-1``.  In words: perturb the prior and the data by noise of the right
  covariance and re-solve.

The prior ``K`` of a membrane or thin plate is singular (constants, and for a thin plate affine
fields, cost no energy), so the Gibbs distribution is improper along the null space.
:func:`sample_prior` draws exact samples of ``N(0, K^+)``: the part of ``u`` orthogonal to the
null space has density ``exp(-1/2 u^T K u)`` and the null-space part is zero (e.g. zero mean).
"""

from __future__ import annotations

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .errors import InputError
from .validate import as_rng

__all__ = [
    "LDLFactor",
    "sqrt_factor",
    "sample_posterior",
    "sample_prior",
]


# ----------------------------------------------------------------------------- validation


def _as_sym_csr(A, name: str = "A") -> sp.csr_matrix:
    """A new square float64 CSR copy of ``A`` with finite entries that is symmetric."""
    if not sp.issparse(A):
        raise InputError(f"{name}: expected a scipy.sparse matrix, got {type(A).__name__}")
    if A.shape[0] != A.shape[1] or A.shape[0] == 0:
        raise InputError(f"{name}: expected a non-empty square matrix, got shape {A.shape}")
    M = sp.csr_matrix(A, dtype=np.float64, copy=True)
    M.sum_duplicates()
    if M.nnz and not np.isfinite(M.data).all():
        raise InputError(f"{name}: contains NaN or inf entries")
    scale = abs(M).max() if M.nnz else 0.0
    asym = abs(M - M.T).max() if M.nnz else 0.0
    if asym > 1e-10 * max(scale, 1e-300):
        raise InputError(f"{name}: expected a symmetric matrix, |{name} - {name}^T|max = {asym:.3g}")
    return M


def _as_samples_count(n_samples) -> int:
    if isinstance(n_samples, bool) or not isinstance(n_samples, (int, np.integer)) or n_samples < 1:
        raise InputError(f"n_samples: expected a positive integer, got {n_samples!r}")
    return int(n_samples)


def _as_weights(Rinv, m: int) -> np.ndarray:
    """Diagonal inverse measurement covariance as an ``(m,)`` array of non-negative weights."""
    if Rinv is None:
        return np.ones(m)
    if sp.issparse(Rinv):
        R = sp.csr_matrix(Rinv)
        if R.shape != (m, m):
            raise InputError(f"Rinv: expected shape ({m}, {m}), got {R.shape}")
        off = R - sp.diags(R.diagonal())
        if off.nnz and abs(off).max() > 0:
            raise InputError("Rinv: only a diagonal inverse measurement covariance is supported here")
        r = R.diagonal().astype(np.float64)
    else:
        r = np.array(Rinv, dtype=np.float64, copy=True)
        if r.ndim == 0:
            r = np.full(m, float(r))
    if r.shape != (m,) or not np.isfinite(r).all() or (r < 0).any():
        raise InputError(f"Rinv: expected {m} finite non-negative weights, got shape {r.shape}")
    return r


# ----------------------------------------------------------------------------- factorizations


class LDLFactor:
    """Sparse ``P A P^T = L D L^T`` of an SPD matrix (SuperLU without pivoting, MMD ordering).

    SuperLU is run in symmetric mode with diagonal pivoting only, so for an SPD matrix its
    ``U`` equals ``D L^T`` and the row and column permutations coincide.

    Parameters
    ----------
    A : (n, n) sparse SPD matrix

    Attributes
    ----------
    L : (n, n) csc float64
        Unit lower-triangular factor (permuted ordering).
    d : (n,) float64
        Pivots ``D`` (all > 0 for an SPD matrix).
    perm : (n,) int64
        ``perm[i]`` is the position of original unknown ``i`` in the factored ordering.

    Raises
    ------
    InputError
        ``A`` is singular or not positive definite (a pivot ``<= 1e-11`` times its diagonal entry).
    """

    def __init__(self, A):
        A = _as_sym_csr(A)
        n = A.shape[0]
        try:
            lu = spla.splu(
                A.tocsc(),
                permc_spec="MMD_AT_PLUS_A",
                diag_pivot_thresh=0.0,
                options=dict(SymmetricMode=True),
            )
        except RuntimeError as exc:  # "Factor is exactly singular"
            raise InputError(f"A: sparse factorization failed ({exc}); A must be positive definite") from None
        d = lu.U.diagonal()
        # A pivot never exceeds its row's diagonal entry; rounding turns the zero pivot of a
        # singular PSD matrix into ~1e-15..1e-12 of it, genuine SPD systems stay far above 1e-11.
        diag = A.diagonal()[np.argsort(lu.perm_c)]  # A's diagonal in the factored order
        if (
            not np.array_equal(lu.perm_r, lu.perm_c)
            or not np.isfinite(d).all()
            or not (d > 1e-11 * np.abs(diag)).all()
        ):
            raise InputError(
                f"A: not positive definite (smallest LDL^T pivot {float(np.min(d)):.3g}, largest "
                f"{float(np.max(d)):.3g}); add data or a null-space constraint"
            )
        self.n = n
        self._lu = lu
        self.L = lu.L.tocsc()
        self.d = d
        self.perm = np.asarray(lu.perm_c, dtype=np.int64)

    def solve(self, b) -> np.ndarray:
        """``A^-1 b`` for ``b : (n,) or (n, k)``."""
        return self._lu.solve(np.asarray(b, dtype=np.float64))

    def sample_noise(self, z) -> np.ndarray:
        """``P^T L^-T D^-1/2 z``: zero-mean samples with covariance ``A^-1`` (eq. 39).

        ``z : (n,) or (n, k)`` standard normal.  Computed as ``A^-1 (P^T L D^1/2 z)``, which is
        the same vector (``A^-1 P^T L D^1/2 = P^T L^-T D^-1/2``) using SuperLU's solve.
        """
        z = np.asarray(z, dtype=np.float64)
        scaled = self.d.reshape((-1,) + (1,) * (z.ndim - 1)) ** 0.5 * z
        y_perm = self.L @ scaled  # in factored ordering
        y = y_perm[self.perm]  # back to the original ordering (P^T)
        return self._lu.solve(y)


def _edge_split(E: sp.csr_matrix, tol: float) -> sp.csr_matrix:
    """Rows ``W`` with ``W^T W = E`` for a symmetric diagonally dominant ``E`` (non-negative
    diagonal surplus): one row ``sqrt|e_ij| (e_i + sign(e_ij) e_j)`` per off-diagonal pair and
    ``sqrt(surplus_i) e_i`` per node.  Returns ``None`` when ``E`` is not diagonally dominant."""
    n = E.shape[0]
    U = sp.triu(E, k=1).tocoo()
    keep = U.data != 0
    i, j, v = U.row[keep], U.col[keep], U.data[keep]
    absrow = np.asarray(abs(E).sum(axis=1)).ravel() - np.abs(E.diagonal())
    surplus = E.diagonal() - absrow
    scale = max(float(np.abs(E.diagonal()).max()), 1e-300)
    if (surplus < -tol * scale).any():
        return None
    surplus = np.maximum(surplus, 0.0)
    k = i.size
    s = np.sqrt(np.abs(v))
    rows = np.concatenate([np.arange(k), np.arange(k)])
    cols = np.concatenate([i, j])
    vals = np.concatenate([s, s * np.sign(v)])
    We = sp.csr_matrix((vals, (rows, cols)), shape=(k, n))
    pos = np.flatnonzero(surplus > 0)
    Wd = sp.csr_matrix((np.sqrt(surplus[pos]), (np.arange(pos.size), pos)), shape=(pos.size, n))
    return sp.vstack([We, Wd]).tocsr()


def sqrt_factor(A, *, prior_factor=None, H=None, Rinv=None, tol: float = 1e-9) -> sp.csr_matrix:
    """A sparse ``W`` with ``W^T W = A`` for perturbation sampling.

    ``W`` stacks, in this order, the prior factor ``G`` (``K = G^T G``), the data rows
    ``R^-1/2 H`` and, for whatever of ``A`` these two do not explain (e.g. the extra
    information of a Kalman filter's ``S``), an exact splitting of the remainder into edge and
    diagonal terms, which exists when the remainder is diagonally dominant (every membrane-type
    M-matrix, every non-negative diagonal).  With neither ``prior_factor`` nor ``H`` the whole
    ``A`` is split this way.

    Parameters
    ----------
    A : (n, n) sparse SPD matrix
        ``K + H^T R^-1 H (+ remainder)``.
    prior_factor : (p, n) sparse, optional
        ``G`` with ``K = G^T G`` (stacked scaled difference operators of the prior).
    H : (m, n) sparse, optional
        Measurement matrix.
    Rinv : (m,) float64 or (m, m) diagonal sparse, optional
        Inverse measurement variances (default 1).
    tol : float
        Relative tolerance for "the remainder is zero" and for diagonal dominance.

    Returns
    -------
    W : (q, n) csr float64

    Raises
    ------
    InputError
        Shapes disagree, or the remainder ``A - G^T G - H^T R^-1 H`` is not diagonally
        dominant (then pass the full ``prior_factor``/``H``/``Rinv`` of ``A``).
    """
    A = _as_sym_csr(A)
    n = A.shape[0]
    blocks = []
    if prior_factor is not None:
        if not sp.issparse(prior_factor) or prior_factor.shape[1] != n:
            raise InputError(
                f"prior_factor: expected a sparse (p, {n}) matrix, got {getattr(prior_factor, 'shape', type(prior_factor))}"
            )
        blocks.append(sp.csr_matrix(prior_factor, dtype=np.float64))
    if H is not None:
        if not sp.issparse(H) or H.shape[1] != n:
            raise InputError(f"H: expected a sparse (m, {n}) matrix, got {getattr(H, 'shape', type(H))}")
        r = _as_weights(Rinv, H.shape[0])
        blocks.append((sp.diags(np.sqrt(r)) @ sp.csr_matrix(H, dtype=np.float64)).tocsr())
    elif Rinv is not None:
        raise InputError("Rinv: given without H")
    W0 = sp.vstack(blocks).tocsr() if blocks else sp.csr_matrix((0, n))
    E = (A - (W0.T @ W0)).tocsr()
    E.sum_duplicates()
    scale = float(abs(A).max())
    E.data[np.abs(E.data) <= tol * scale] = 0.0
    E.eliminate_zeros()
    if E.nnz == 0:
        return W0
    We = _edge_split(E, tol)
    if We is None:
        what = "A" if not blocks else "A - G^T G - H^T R^-1 H"
        raise InputError(
            f"{what} is not diagonally dominant, so no sparse square root is known for it; "
            "pass prior_factor (G with K = G^T G), H and Rinv such that A = G^T G + H^T R^-1 H"
        )
    return sp.vstack([W0, We]).tocsr()


def _default_solver(A, rtol: float):
    """A multigrid solver for ``A``: classical AMG for M-matrices (membrane-type), smoothed
    aggregation otherwise (thin plate: positive off-diagonal couplings)."""
    from .solve import MapSolver

    off = A - sp.diags(A.diagonal())
    order = 1 if (off.nnz == 0 or off.data.max() <= 0) else 2
    return MapSolver(A, method="auto", order=order, rtol=rtol)


# ----------------------------------------------------------------------------- posterior


def sample_posterior(
    A,
    mean,
    n_samples: int,
    *,
    rng,
    method: str = "cholesky",
    prior_factor=None,
    H=None,
    Rinv=None,
    solver=None,
    rtol: float = 1e-10,
) -> np.ndarray:
    """Draw samples of the posterior ``N(mean, A^-1)`` (eqs. 21, 38, 39).

    Parameters
    ----------
    A : (n, n) sparse SPD matrix
        Posterior information matrix ``K + H^T R^-1 H`` (or a filter's ``S``).
    mean : (n,) or (n, c) float64
        Posterior mean (MAP estimate) ``u* = A^-1 b``; the ``c`` columns (e.g. x, y, z of a
        surface) get independent noise with the same covariance.
    n_samples : int
    rng : numpy.random.Generator | int | None
        Source of randomness (required keyword: pass ``None`` explicitly for OS entropy).
    method : {'cholesky', 'perturb'}
        ``'cholesky'``: eq. (39), white noise of variance ``D^-1`` in the coordinates of a
        sparse ``L D L^T`` factor.  ``'perturb'``: ``u = mean + A^-1 W^T z`` with ``A = W^T W``
        (see :func:`sqrt_factor`), needing only solves with ``A`` (multigrid).
    prior_factor, H, Rinv
        Square-root pieces of ``A`` for ``'perturb'`` (see :func:`sqrt_factor`).
    solver : object with ``.solve(b, rtol=...) -> (x, info)``, optional
        Solver for ``A`` for ``'perturb'`` (e.g. the :class:`~surfkf.solve.MapSolver` that
        computed the MAP estimate, to reuse its hierarchy).  Default: a new multigrid solver.
    rtol : float
        Relative residual of the ``'perturb'`` solves.

    Returns
    -------
    samples : (n_samples, n) or (n_samples, n, c) float64

    References
    ----------
    Szeliski & Terzopoulos, Appendix C, eqs. (38)-(39).
    """
    A = _as_sym_csr(A)
    n = A.shape[0]
    n_samples = _as_samples_count(n_samples)
    rng = as_rng(rng)
    mu = np.array(mean, dtype=np.float64, copy=True)
    if mu.shape[:1] != (n,) or mu.ndim > 2 or not np.isfinite(mu).all():
        raise InputError(f"mean: expected finite shape ({n},) or ({n}, c), got {mu.shape}")
    c = 1 if mu.ndim == 1 else mu.shape[1]
    if method == "cholesky":
        fac = LDLFactor(A)
        z = rng.standard_normal((n, n_samples * c))
        noise = fac.sample_noise(z)
    elif method == "perturb":
        W = sqrt_factor(A, prior_factor=prior_factor, H=H, Rinv=Rinv)
        if solver is None:
            solver = _default_solver(A, rtol)
        z = rng.standard_normal((W.shape[0], n_samples * c))
        noise, _ = solver.solve(np.asarray(W.T @ z), rtol=rtol)
    else:
        raise InputError(f"method: expected 'cholesky' or 'perturb', got {method!r}")
    noise = noise.reshape(n, n_samples, c).transpose(1, 0, 2)
    out = noise + mu.reshape(1, n, c)
    return out[..., 0] if mu.ndim == 1 else out


# ----------------------------------------------------------------------------- prior


def _null_basis(null_space, n: int) -> np.ndarray:
    if isinstance(null_space, str):
        if null_space != "zero-mean":
            raise InputError(f"null_space: expected 'zero-mean' or an (n, k) array, got {null_space!r}")
        return np.ones((n, 1))
    Q = np.array(null_space, dtype=np.float64, copy=True)
    if Q.ndim == 1:
        Q = Q[:, None]
    if Q.ndim != 2 or Q.shape[0] != n or not np.isfinite(Q).all():
        raise InputError(f"null_space: expected a finite ({n}, k) array, got shape {Q.shape}")
    return Q


def _circulant_symbol(K: sp.csr_matrix, grid_shape) -> np.ndarray:
    """Eigenvalues of a (block-)circulant ``K`` on a periodic grid, verified on a test field."""
    shape = tuple(int(s) for s in grid_shape)
    n = int(np.prod(shape))
    if n != K.shape[0]:
        raise InputError(f"grid_shape: {shape} has {n} nodes, K has {K.shape[0]} rows")
    e0 = np.zeros(n)
    e0[0] = 1.0
    kernel = np.asarray(K @ e0).reshape(shape)
    symbol = np.fft.fftn(kernel)
    # A fixed, deterministic test field (no randomness needed to verify the structure).
    t = np.cos(0.7 * np.arange(n) + 0.3 * np.arange(n) ** 1.5 % 7.0)
    Kt = np.real(np.fft.ifftn(symbol * np.fft.fftn(t.reshape(shape)))).ravel()
    ref = K @ t
    if np.abs(Kt - ref).max() > 1e-8 * max(np.abs(ref).max(), 1e-300) or np.abs(symbol.imag).max() > 1e-8 * np.abs(symbol).max():
        raise InputError(
            "method='fft': K is not the symmetric block-circulant matrix of a periodic grid of "
            f"shape {shape} (row-major); use method='cholesky' or 'perturb'"
        )
    return symbol.real


def sample_prior(
    K,
    n_samples: int,
    *,
    rng,
    prior_factor=None,
    null_space="zero-mean",
    method: str = "auto",
    grid_shape=None,
    solver=None,
    rtol: float = 1e-10,
) -> np.ndarray:
    """Samples of the Gibbs prior ``p(u) ~ exp(-1/2 u^T K u)`` (eq. 18).

    ``K`` of a membrane or thin plate is singular: the null-space component (constants, and for
    a thin plate affine fields) is free.  The samples are exact draws of ``N(0, K^+)``: the
    component orthogonal to the null space has the Gibbs density and the null-space component
    is zero (``'zero-mean'``: every sample has mean 0).  No regularization is involved: the
    null component is pinned at ``k`` well-chosen nodes (a constraint complementary to the null
    space, which leaves the orthogonal component's distribution unchanged), the reduced
    nonsingular system is sampled, and the null-space component is projected out.

    Parameters
    ----------
    K : (n, n) sparse symmetric PSD
        Prior stiffness (eq. 8).
    n_samples : int
    rng : numpy.random.Generator | int | None
    prior_factor : (p, n) sparse, optional
        ``G`` with ``K = G^T G`` (required for ``'perturb'``).
    null_space : 'zero-mean' or (n, k) float64
        Basis of K's null space: ``'zero-mean'`` means the constants (a membrane on a
        connected domain, or any periodic grid); for an open thin plate pass
        ``np.column_stack([ones, x, y])``.
    method : {'auto', 'fft', 'cholesky', 'perturb'}
        ``'fft'``: exact on a periodic grid (``grid_shape`` required; K is verified to be
        block-circulant), ``u = F^-1 (lambda^-1/2 F w)`` with the zero-frequency mode(s) set to 0.
        ``'cholesky'``: sparse ``L D L^T`` of the pinned system (eq. 39).  ``'perturb'``:
        multigrid solves of the pinned system with right-hand side ``G^T z``.
        ``'auto'``: ``'fft'`` if ``grid_shape`` is given, else ``'cholesky'``.
    grid_shape : tuple of int, optional
        Shape of the periodic grid (row-major node order) for ``'fft'``.
    solver : object with ``.solve``, optional
        Solver for the pinned matrix (only for ``'perturb'``; normally leave None).
    rtol : float
        Relative residual of the ``'perturb'`` solves.

    Returns
    -------
    samples : (n_samples, n) float64
        Each row is one sample; reshape to ``grid_shape`` for grids.

    Raises
    ------
    InputError
        ``null_space`` is not in K's null space, or K restricted to the complement of the
        pinned nodes is singular (the given null space is incomplete).

    Notes
    -----
    Membrane priors (``K ~ -Laplacian``) give Brownian, fractal-like surfaces with power
    spectrum ``~ 1/|k|^2``; thin-plate priors (``K ~ Laplacian^2``) smoother ones, ``~ 1/|k|^4``.

    References
    ----------
    Szeliski & Terzopoulos, eq. (18) and Section 3 (sampling the prior).
    """
    K = _as_sym_csr(K, "K")
    n = K.shape[0]
    n_samples = _as_samples_count(n_samples)
    rng = as_rng(rng)
    if method == "auto":
        method = "fft" if grid_shape is not None else "cholesky"
    if method == "fft":
        if grid_shape is None:
            raise InputError("method='fft' needs grid_shape")
        if not (isinstance(null_space, str) and null_space == "zero-mean"):
            raise InputError("method='fft': a periodic grid's null space is the constants; use null_space='zero-mean'")
        lam = _circulant_symbol(K, grid_shape)
        shape = tuple(int(s) for s in grid_shape)
        null = lam <= 1e-10 * lam.max()
        inv_sqrt = np.zeros_like(lam)
        inv_sqrt[~null] = lam[~null] ** -0.5
        w = rng.standard_normal((n_samples,) + shape)
        axes = tuple(range(1, len(shape) + 1))
        u = np.real(np.fft.ifftn(np.fft.fftn(w, axes=axes) * inv_sqrt, axes=axes))
        return u.reshape(n_samples, n)
    if method not in ("cholesky", "perturb"):
        raise InputError(f"method: expected 'auto', 'fft', 'cholesky' or 'perturb', got {method!r}")

    Q = _null_basis(null_space, n)
    Qo, _ = np.linalg.qr(Q)
    kscale = float(abs(K).max())
    if np.abs(K @ Qo).max() > 1e-8 * kscale * max(np.abs(Qo).max(), 1e-300) * 10:
        raise InputError("null_space: the given vectors are not in K's null space (K q != 0)")
    # Pin k nodes where the null-space basis is best conditioned (QR with column pivoting).
    _, _, piv = sla.qr(Qo.T, mode="economic", pivoting=True)
    pins = np.sort(piv[: Qo.shape[1]])
    free = np.setdiff1d(np.arange(n), pins)
    Kff = K[free][:, free]
    x = np.zeros((n, n_samples))
    if method == "cholesky":
        try:
            fac = LDLFactor(Kff)
        except InputError:
            raise InputError(
                "K with the null-space component pinned is still singular: null_space is incomplete "
                "(a thin plate also leaves affine fields free: pass np.column_stack([1, x, y]))"
            ) from None
        x[free] = fac.sample_noise(rng.standard_normal((free.size, n_samples)))
    else:
        if prior_factor is None:
            raise InputError("method='perturb' needs prior_factor (G with K = G^T G)")
        if not sp.issparse(prior_factor) or prior_factor.shape[1] != n:
            raise InputError(f"prior_factor: expected a sparse (p, {n}) matrix")
        Gf = sp.csr_matrix(prior_factor, dtype=np.float64)[:, free]
        if abs(Gf.T @ Gf - Kff).max() > 1e-9 * kscale:
            raise InputError("prior_factor: G^T G does not equal K")
        if solver is None:
            solver = _default_solver(Kff.tocsr(), rtol)
        z = rng.standard_normal((Gf.shape[0], n_samples))
        x[free], _ = solver.solve(np.asarray(Gf.T @ z), rtol=rtol)
    x -= Qo @ (Qo.T @ x)
    return np.ascontiguousarray(x.T)
