"""Uncertainty of the posterior surface: variance, samples, confidence envelopes, pictures,
calibration, and prior/noise parameters estimated from the data (Section 3, Appendix C).

This module is the façade of the uncertainty tools: :func:`posterior_variance`
(:mod:`surfkf.variance`), :func:`sample_posterior` and :func:`sample_prior`
(:mod:`surfkf.sampling`) are re-exported, and the functions defined here build on them:

* :func:`confidence_envelope` -- surfaces at ``+- k sigma`` along the normals (Figure 4);
* :func:`render_std_png` -- a PNG of a surface coloured by its standard deviation;
* :func:`coverage` -- fraction of true errors within ``k`` reported sigma (calibration);
* :func:`trace_inverse_product`, :func:`estimate_sigma`, :func:`estimate_smoothness` -- the
  second and third reasons of Section 3 for a probabilistic formulation: the prior weight
  ``lambda`` (``K = lambda K0``) and the noise ``sigma`` (``R = sigma^2 R0``) by type-II
  maximum likelihood (maximum of the marginal likelihood ``p(d | lambda, sigma)``).
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from .errors import InputError
from .sampling import LDLFactor, _as_sym_csr, _as_weights, _default_solver, sample_posterior, sample_prior
from .threads import single_blas_thread
from .validate import as_positive, as_rng, as_vertices, as_faces
from .variance import DENSE_MAX, VarianceResult, posterior_variance, selinv_available

__all__ = [
    "posterior_variance",
    "VarianceResult",
    "sample_posterior",
    "sample_prior",
    "confidence_envelope",
    "render_std_png",
    "coverage",
    "trace_inverse_product",
    "estimate_sigma",
    "estimate_smoothness",
    "SmoothnessEstimate",
]


# ----------------------------------------------------------------------------- envelopes, pictures


def _as_nonneg_vector(x, n: int, name: str) -> np.ndarray:
    a = np.array(x, dtype=np.float64, copy=True)
    if a.shape != (n,) or not np.isfinite(a).all() or (a < 0).any():
        raise InputError(f"{name}: expected {n} finite non-negative values, got shape {a.shape}")
    return a


def confidence_envelope(V, normals, variance, k: float = 2.0):
    """Surfaces displaced by ``-k sigma`` and ``+k sigma`` along the unit normals (Fig. 4).

    Parameters
    ----------
    V : (n, 3) float64
        Vertices of the estimated (MAP) surface.
    normals : (n, 3) float64
        Vertex normals (normalized here; zero normals are an error).
    variance : (n,) float64
        Posterior variance of each vertex's displacement along its normal.
    k : float
        Number of standard deviations.

    Returns
    -------
    V_minus, V_plus : (n, 3) float64

    References
    ----------
    Szeliski & Terzopoulos, Appendix C and Figure 4 (confidence envelope).
    """
    V = as_vertices(V)
    n = V.shape[0]
    N = as_vertices(normals, "normals")
    if N.shape != V.shape:
        raise InputError(f"normals: expected shape {V.shape}, got {N.shape}")
    length = np.linalg.norm(N, axis=1)
    if (length <= 0).any():
        raise InputError(f"normals: {int((length <= 0).sum())} zero-length normals")
    var = _as_nonneg_vector(variance, n, "variance")
    k = as_positive(k, "k", allow_zero=True)
    offset = (k * np.sqrt(var) / length)[:, None] * N
    return V - offset, V + offset


def render_std_png(
    path,
    V,
    F,
    std,
    *,
    title: str | None = None,
    cmap: str = "viridis",
    vmin: float | None = None,
    vmax: float | None = None,
    view: tuple = (35.0, -60.0),
    size: tuple = (8.0, 6.0),
    dpi: int = 100,
) -> str:
    """Write a PNG picture of the surface ``(V, F)`` coloured by its standard deviation.

    Uses matplotlib's Agg canvas directly (no pyplot state, works headless); faces are coloured
    by the mean standard deviation of their vertices, with a colorbar.  The file is written
    atomically: to a temporary file in the same folder, then ``os.replace``.

    Parameters
    ----------
    path : str or os.PathLike
        Output ``.png`` file (its folder must exist).
    V : (n, 3) float64
    F : (m, 3) int64
    std : (n,) float64
        Per-vertex posterior standard deviation.
    title, cmap, vmin, vmax, view, size, dpi
        Picture options (``view = (elevation, azimuth)`` in degrees; ``size`` in inches).

    Returns
    -------
    path : str
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    V = as_vertices(V)
    F = as_faces(F, V.shape[0])
    s = _as_nonneg_vector(std, V.shape[0], "std")
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise InputError(f"path: folder {folder!r} does not exist")

    face_std = s[F].mean(axis=1)
    lo = float(face_std.min()) if vmin is None else float(vmin)
    hi = float(face_std.max()) if vmax is None else float(vmax)
    if hi <= lo:
        hi = lo + 1e-12
    norm = Normalize(lo, hi)
    fig = Figure(figsize=size, dpi=dpi)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(111, projection="3d")
    mappable = ScalarMappable(norm=norm, cmap=cmap)
    poly = Poly3DCollection(V[F], facecolors=mappable.to_rgba(face_std), edgecolors="none", linewidths=0)
    ax.add_collection3d(poly)
    lo_xyz, hi_xyz = V.min(axis=0), V.max(axis=0)
    centre, half = (lo_xyz + hi_xyz) / 2, max(float((hi_xyz - lo_xyz).max()) / 2, 1e-12)
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_zlim(centre[2] - half, centre[2] + half)
    ax.view_init(elev=view[0], azim=view[1])
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_zlabel("z")
    fig.colorbar(mappable, ax=ax, shrink=0.7, label="posterior standard deviation")
    if title:
        ax.set_title(title)
    fd, tmp = tempfile.mkstemp(suffix=".png.tmp", dir=folder)
    try:
        with os.fdopen(fd, "wb") as fh:
            fig.savefig(fh, format="png")
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


# ----------------------------------------------------------------------------- calibration


def coverage(errors, std, k: float = 2.0) -> float:
    """Fraction of errors within ``k`` reported standard deviations: ``mean(|e| <= k std)``.

    For a calibrated Gaussian posterior, ``k = 1, 2, 3`` give about 0.683, 0.954, 0.997.

    Parameters
    ----------
    errors : (n,) or (n, c) float64
        True minus estimated values.
    std : same shape as ``errors`` (or broadcastable), float64
        Reported standard deviations (> 0).
    k : float
    """
    e = np.asarray(errors, dtype=np.float64)
    s = np.asarray(std, dtype=np.float64)
    try:
        e, s = np.broadcast_arrays(e, s)
    except ValueError:
        raise InputError(f"coverage: errors {e.shape} and std {s.shape} do not broadcast") from None
    if e.size == 0:
        raise InputError("coverage: no errors given")
    if not (np.isfinite(e).all() and np.isfinite(s).all()) or (s <= 0).any():
        raise InputError("coverage: errors must be finite and std finite and > 0")
    k = as_positive(k, "k")
    return float(np.mean(np.abs(e) <= k * s))


# ----------------------------------------------------------------------------- traces


class _FactorSolver:
    """``.solve(b, rtol=...)`` interface over an :class:`~surfkf.sampling.LDLFactor`."""

    method = "direct"

    def __init__(self, factor):
        self.factor = factor

    def solve(self, b, x0=None, rtol=None):
        return self.factor.solve(b), None


def _solver_for(A, solver):
    return _default_solver(A, 1e-8) if solver is None else solver


def trace_inverse_product(A, M, *, method: str = "auto", n_probes: int = 64, rng=None, solver=None, probes=None):
    """``tr(A^-1 M)`` for sparse SPD ``A`` and sparse symmetric ``M`` (on ``A``'s pattern).

    Parameters
    ----------
    A : (n, n) sparse SPD
    M : (n, n) sparse symmetric
    method : {'auto', 'exact', 'hutchinson'}
        ``'exact'``: dense inverse (``n <= DENSE_MAX``) or selected inversion with ``selinv``
        (``A^-1`` is needed only on ``M``'s pattern, which the selected inverse contains).
        ``'hutchinson'``: ``mean(v^T A^-1 M v)`` over Rademacher vectors ``v``, one solve each.
        ``'auto'``: exact when possible, else Hutchinson.
    n_probes : int
    rng : numpy.random.Generator | int | None
    solver : object with ``.solve``, optional
    probes : (n, p) float64, optional
        Fixed probe vectors (overrides ``n_probes``/``rng``; reuse them across calls to make an
        iteration deterministic).

    Returns
    -------
    value : float
    std_error : float
        Standard error of a Hutchinson estimate (0 for exact).
    """
    A = _as_sym_csr(A)
    M = _as_sym_csr(M, "M")
    n = A.shape[0]
    if M.shape != A.shape:
        raise InputError(f"M: expected shape {A.shape}, got {M.shape}")
    if method == "auto":
        method = "exact" if (n <= DENSE_MAX or selinv_available()) else "hutchinson"
    if method == "exact":
        if n <= DENSE_MAX and not (n > 500 and selinv_available()):
            with single_blas_thread():
                Z = np.linalg.inv(A.toarray())
            return float(np.sum(Z * M.toarray())), 0.0
        if not selinv_available():
            from .variance import MissingDependencyError

            raise MissingDependencyError("trace_inverse_product(method='exact') for large n needs 'selinv'")
        return _trace_selinv(A, M), 0.0
    if method != "hutchinson":
        raise InputError(f"method: expected 'auto', 'exact' or 'hutchinson', got {method!r}")
    if probes is None:
        rng = as_rng(rng)
        probes = rng.choice([-1.0, 1.0], size=(n, int(n_probes)))
    V = np.asarray(probes, dtype=np.float64).reshape(n, -1)
    X, _ = _solver_for(A, solver).solve(np.asarray(M @ V))
    per = np.einsum("ij,ij->j", V, X.reshape(n, -1))
    se = float(per.std(ddof=1) / np.sqrt(per.size)) if per.size > 1 else float("inf")
    return float(per.mean()), se


def _trace_selinv(A, M) -> float:
    import scipy.sparse.linalg as spla
    import selinv

    # SelInv needs an explicit fill-reducing ordering to return the selected inverse.
    lu = spla.splu(A.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options=dict(SymmetricMode=True))
    _, Ainv, perm = selinv.selinvfull(sp.tril(A).tocsc(), np.argsort(lu.perm_c))
    Ainv = Ainv.tocsr()
    C = M.tocoo()
    pi, pj = perm[C.row], perm[C.col]
    vals = np.asarray(Ainv[np.maximum(pi, pj), np.minimum(pi, pj)]).ravel()
    return float(np.dot(vals, C.data))


# ----------------------------------------------------------------------------- parameters


def estimate_sigma(residuals, dof: float = 0.0, *, weights=None) -> float:
    """Noise standard deviation from residuals: ``sqrt(sum w r^2 / (m - dof))``.

    Parameters
    ----------
    residuals : (m,) float64
        ``d - H u`` at the estimate.
    dof : float
        Degrees of freedom used by the fit: for a MAP surface the effective number of
        parameters determined by the data, ``gamma = tr(A^-1 H^T R^-1 H) = n - tr(A^-1 K)``
        (with ``R = sigma^2 R0`` at the current sigma); this is the ML fixed point of
        :func:`estimate_smoothness`.  0 when the surface is known.
    weights : (m,) float64, optional
        Relative inverse variances ``R0^-1`` (default 1).

    Returns
    -------
    sigma : float
    """
    r = np.asarray(residuals, dtype=np.float64).ravel()
    m = r.size
    if m == 0 or not np.isfinite(r).all():
        raise InputError("residuals: expected a non-empty finite array")
    w = _as_weights(weights, m)
    dof = float(dof)
    if not np.isfinite(dof) or dof < 0 or dof >= m:
        raise InputError(f"dof: expected 0 <= dof < {m} (number of residuals), got {dof}")
    return float(np.sqrt(np.sum(w * r * r) / (m - dof)))


@dataclass
class SmoothnessEstimate:
    """Result of :func:`estimate_smoothness`.

    Attributes
    ----------
    lam : float
        Prior weight ``lambda`` (``K = lambda K0``).
    sigma : float
        Noise standard deviation (``R = sigma^2 R0``).
    gamma : float
        Effective number of parameters determined by the data, ``n - lambda tr(A^-1 K0)``.
    evaluations : int
        Posterior solves (and traces) used.
    converged : bool
    mean : (n,) float64
        MAP estimate at the estimated parameters.
    history : list of (lam, sigma)
        Parameters at every evaluation.
    """

    lam: float
    sigma: float
    gamma: float
    evaluations: int
    converged: bool
    mean: np.ndarray
    history: list = field(default_factory=list)


def estimate_smoothness(
    K0,
    H,
    d,
    *,
    Rinv0=None,
    lam: float = 1.0,
    sigma: float | None = None,
    estimate_noise: bool = True,
    null_dim: int = 1,
    trace: str = "auto",
    n_probes: int = 64,
    rng=None,
    solver=None,
    tol: float = 1e-7,
    max_evaluations: int = 100,
) -> SmoothnessEstimate:
    """Type-II maximum likelihood of the prior weight and the noise level (Section 3).

    Model: ``u ~ exp(-lambda/2 u^T K0 u)`` (eq. 18, flat along K0's null space of dimension
    ``null_dim``), ``d = H u + r``, ``r ~ N(0, sigma^2 R0)`` (eqs. 19-20).  The log marginal
    likelihood (the normalizer ``p(d)`` of eq. 17) is

        L = (n - n0)/2 log lambda - m/2 log sigma^2 - 1/2 log det A - 1/2 (lambda E_p + E_d / sigma^2)

    with ``A = lambda K0 + H^T R0^-1 H / sigma^2``, ``E_p = mu^T K0 mu``, ``E_d = |d - H mu|^2``
    (``R0^-1``-weighted) at the MAP ``mu``.  Writing ``alpha = lambda sigma^2`` (the ratio that
    fixes ``mu``), the noise has the closed-form optimum ``sigma^2 = (alpha E_p + E_d)/(m - n0)``,
    and ``alpha`` solves the one-dimensional stationarity condition

        (n - n0)/alpha - (m - n0) E_p / (alpha E_p + E_d) - tr(B^-1 K0) = 0,   B = alpha K0 + H^T R0^-1 H,

    found by bracketing and Brent's method in ``log alpha``.  Each evaluation needs one solve
    and the effective number of parameters determined by the data
    ``gamma = tr(B^-1 H^T R0^-1 H) = n - alpha tr(B^-1 K0)``, so the condition reads
    ``gamma - n0 = (m - n0) alpha E_p / (alpha E_p + E_d)``.  ``gamma`` is exact (dense /
    selected inversion) or a Hutchinson estimate on the data side,
    ``mean(v^T R0^-1/2 H B^-1 H^T R0^-1/2 v)`` over fixed Rademacher ``v`` in R^m (the same
    at every evaluation, so the equation stays deterministic; the matrix has eigenvalues in
    [0, 1), so ``p`` probes give a relative error below ``sqrt(2 / (p gamma))``).
    At the solution MacKay's fixed point holds: ``lambda = (gamma - n0)/E_p`` and
    ``sigma^2 = E_d/(m - gamma)`` with ``gamma = n - lambda tr(A^-1 K0)``.

    Parameters
    ----------
    K0 : (n, n) sparse PSD
        Unit-weight prior stiffness.
    H : (m, n) sparse
    d : (m,) float64
    Rinv0 : (m,) float64, optional
        Relative inverse noise variances (default 1).
    lam : float
        Initial prior weight (start of the bracket search).
    sigma : float, optional
        Initial noise sigma (default: the standard deviation of ``d``); with
        ``estimate_noise=False`` the known, fixed sigma.
    estimate_noise : bool
    null_dim : int
        Dimension n0 of K0's null space: 1 for a membrane on a connected domain (constants),
        3 for an open thin plate (affine fields), 0 for a nonsingular K0.
    trace : {'auto', 'exact', 'hutchinson'}
        How ``gamma`` is computed; ``'auto'``: exact when ``n <= DENSE_MAX`` or ``selinv``
        is installed.
    n_probes : int
        Hutchinson probes.
    rng : numpy.random.Generator | int | None
    solver : MapSolver, optional
        For large ``n`` (> 20000): a multigrid solver whose hierarchy is updated per evaluation.
    tol : float
        Relative tolerance on ``alpha`` (or ``lambda``).
    max_evaluations : int

    Returns
    -------
    SmoothnessEstimate

    References
    ----------
    Szeliski & Terzopoulos, Section 3 (parameters of the prior estimated from statistics);
    MacKay, "Bayesian interpolation", Neural Computation 4 (1992).
    """
    from scipy.optimize import brentq

    K0 = _as_sym_csr(K0, "K0")
    n = K0.shape[0]
    if not sp.issparse(H) or H.shape[1] != n:
        raise InputError(f"H: expected a sparse (m, {n}) matrix, got {getattr(H, 'shape', type(H))}")
    H = sp.csr_matrix(H, dtype=np.float64)
    m = H.shape[0]
    d = np.array(d, dtype=np.float64, copy=True)
    if d.shape != (m,) or not np.isfinite(d).all():
        raise InputError(f"d: expected {m} finite values, got shape {d.shape}")
    w = _as_weights(Rinv0, m)
    lam = as_positive(lam, "lam")
    if sigma is None:
        sigma = float(np.std(d))
        if sigma <= 0:
            raise InputError("sigma: the data have zero spread; pass an initial sigma")
    sigma = as_positive(sigma, "sigma")
    if isinstance(null_dim, bool) or not isinstance(null_dim, (int, np.integer)) or not 0 <= null_dim < min(n, m):
        raise InputError(f"null_dim: expected an integer in [0, min(n, m)) = [0, {min(n, m)}), got {null_dim!r}")
    if trace not in ("auto", "exact", "hutchinson"):
        raise InputError(f"trace: expected 'auto', 'exact' or 'hutchinson', got {trace!r}")
    if trace == "auto":
        trace = "exact" if (n <= DENSE_MAX or selinv_available()) else "hutchinson"
    probes = as_rng(rng).choice([-1.0, 1.0], size=(m, int(n_probes))) if trace == "hutchinson" else None
    HtsqW = (H.T @ sp.diags(np.sqrt(w))).tocsr()
    HtW = (H.T @ sp.diags(w)).tocsr()
    HtWH = (HtW @ H).tocsr()
    HtWd = HtW @ d
    n0 = int(null_dim)
    state = dict(mu=np.zeros(n), solver=solver, count=0)
    history: list = []

    def posterior(lam_, beta_):
        """MAP and energies at (lam, beta): mu, E_p, E_d and gamma = beta tr(A^-1 H^T R0^-1 H)."""
        A = (lam_ * K0 + beta_ * HtWH).tocsr()
        b = beta_ * HtWd
        if n <= 20000:
            fac = LDLFactor(A)
            mu, slv = fac.solve(b), _FactorSolver(fac)
        else:
            slv = state["solver"]
            if slv is None:
                slv = state["solver"] = _default_solver(A, 1e-10)
            else:
                slv.update(A)
            mu, _ = slv.solve(b, x0=state["mu"], rtol=1e-10)
        if probes is None:
            gamma_, _ = trace_inverse_product(A, beta_ * HtWH, method="exact")
        else:
            # data-side Hutchinson: gamma = tr(M), M = beta R0^-1/2 H A^-1 H^T R0^-1/2 has its
            # eigenvalues in [0, 1), so the estimate's relative error is <= sqrt(2 / (p gamma)).
            Y, _ = slv.solve(np.asarray(HtsqW @ probes), rtol=1e-8)
            per = beta_ * np.einsum("ij,ij->j", probes, np.asarray(HtsqW.T @ Y.reshape(n, -1)))
            gamma_ = float(per.mean())
        r = d - H @ mu
        state["mu"] = mu
        state["count"] += 1
        return mu, float(mu @ (K0 @ mu)), float(np.sum(w * r * r)), gamma_

    if estimate_noise:

        def g(log_alpha):
            # alpha * dL/dalpha with sigma at its closed-form optimum (bounded: all terms O(m))
            alpha = float(np.exp(log_alpha))
            _, Ep, Ed, gamma_ = posterior(alpha, 1.0)
            beta = (m - n0) / (alpha * Ep + Ed)
            history.append((alpha * beta, 1.0 / np.sqrt(beta)))
            return gamma_ - n0 - (m - n0) * alpha * Ep / (alpha * Ep + Ed)

        x0 = float(np.log(lam * sigma**2))
    else:
        beta_fixed = 1.0 / sigma**2

        def g(log_lam):
            lam_ = float(np.exp(log_lam))
            _, Ep, _, gamma_ = posterior(lam_, beta_fixed)
            history.append((lam_, sigma))
            return gamma_ - n0 - lam_ * Ep

        x0 = float(np.log(lam))
    # bracket the root: g > 0 for small alpha (lambda), g < 0 for large
    lo = hi = x0
    g_lo = g_hi = g(x0)
    step = np.log(10.0)
    while g_lo <= 0 and state["count"] < max_evaluations:
        hi, g_hi = lo, g_lo
        lo -= step
        g_lo = g(lo)
    while g_hi >= 0 and state["count"] < max_evaluations:
        lo, g_lo = hi, g_hi
        hi += step
        g_hi = g(hi)
    converged = g_lo > 0 > g_hi
    x = lo
    if converged:
        remaining = max(max_evaluations - state["count"], 1)
        x, info = brentq(g, lo, hi, xtol=tol, rtol=4 * np.finfo(float).eps, maxiter=remaining, full_output=True, disp=False)
        converged = bool(info.converged)
    # final state at the root
    if estimate_noise:
        alpha = float(np.exp(x))
        mu, Ep, Ed, gamma = posterior(alpha, 1.0)
        beta = (m - n0) / (alpha * Ep + Ed)
        lam_hat, sigma_hat = alpha * beta, float(1.0 / np.sqrt(beta))
    else:
        lam_hat, sigma_hat = float(np.exp(x)), sigma
        mu, Ep, Ed, gamma = posterior(lam_hat, 1.0 / sigma**2)
    return SmoothnessEstimate(float(lam_hat), sigma_hat, float(gamma), state["count"], converged, mu, history)
