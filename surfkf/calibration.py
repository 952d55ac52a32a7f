"""Calibrated uncertainty of a fitted or fused mesh: what the reported normal variance includes.

The posterior of the linearized problem (eqs. 12, 21, 38) has information ``A = A_p + A_d``
(prior ``A_p = lam K o N N^T``, data ``A_d = H^T R^-1 H``) and covariance ``A^-1``.  Measured on
synthetic scans (``scripts/calibration.py``), ``diag(A^-1)`` is *not* the error of a fitted vertex:

1. **Noise level.**  The data ``sigma`` is the sensor's along-ray standard deviation, but only
   the component along the surface normal, ``sigma cos(theta)``, moves the surface; all-round
   scans see the surface at all angles (``E[cos^2] ~ 1/2`` per pixel), so ``R`` is about twice
   too large.  Fixed by the maximum-likelihood noise scale from the residuals (Section 3):
   ``s^2 = sum (r_i / sigma_i)^2 / (m - gamma)`` with ``gamma = tr(A^-1 A_d)`` the number of
   parameters determined by the data (MacKay's fixed point, see
   :func:`surfkf.uncertainty.estimate_smoothness`).  Because the fit and the filter set
   ``lam`` proportional to the data information density (:func:`surfkf.prior.smoothness_weight`),
   ``A`` scales exactly like ``1 / s^2``: the MAP is unchanged and every variance scales by ``s^2``.

2. **Smoothness.**  ``A^-1 = A^-1 A_d A^-1 + A^-1 A_p A^-1``: the variance the noise causes in
   the MAP estimate plus the *prior part* -- the error the prior's pull would cause on a surface
   as rough as a typical prior sample.  Real objects are far smoother than thin-plate samples at
   the mesh scale (the default ``lam`` lets the data determine only ``gamma ~ n / 7`` modes), so
   the prior part, 50-60 % of ``diag(A^-1)``, is absent from their errors and the posterior is
   conservative by ~1.4x in standard deviation.  The calibrated variance keeps the first term,
   the estimate's error covariance given the surface: ``s^2 diag(A^-1 A_d A^-1)`` (eq. 12's
   estimator with the noise of eq. 20).  It is computed as the exact ``diag(A^-1)`` times the
   fraction ``diag(A^-1 A_d A^-1) / diag(A^-1)``, estimated from exact samples
   ``x = A^-1 y``, ``y ~ N(0, A_d)`` and averaged over a few rings of neighbours (it varies on the
   scale of the smoothing length).

3. **Discretization.**  A piecewise-linear surface cannot follow a curved one: the best
   (least-squares) mesh has its vertices off the true surface by the mean of the linear
   interpolation error over the adjacent triangles (:func:`discretization_offset`),
   ``b_i ~ H_i <l^2>_i / 24`` (mean curvature ``H``, squared edge lengths), outward where convex;
   it is the deterministic error of a noise-free fit and the dominant error on coarse meshes.
   It enters as the squared bias ``b_i^2`` of the vertex's mean squared error.

4. **Prior pull.**  On shapes with features at the smoothing scale the prior flattens bumps; its
   bias ``-A^-1 A_p u`` is estimated at the estimate (plug-in): ``A^-1 f_p`` with ``f_p`` the
   prior force at the fitted surface.  The plug-in carries the estimate's own noise,
   ``m = -A^-1 A_p A^-1 H^T R^-1 eps``, which is *anti*-correlated with the error (measured
   -0.6 to -0.7 on smooth objects at 0.5 mm), so taken as it is it narrows the interval exactly
   where the error is large (2-sigma coverage 0.909, against 0.955 without it, where the true
   pull is negligible); on a bumpy object at a coarse mesh the true pull dominates instead (the
   noise-free error is anti-correlated with the discretization offset).  So the plug-in is
   shrunk toward 0 by its own noise variance ``var(m)`` (from the same exact samples),
   positive-part James-Stein per vertex: kept where it stands out of its noise, dropped where
   it is noise.

5. **No data.**  Where no point is attached to any of a vertex's triangles the estimate is the
   prior's extrapolation and its error is what the prior part describes: there the noise term
   is the whole posterior ``s^2 [A^-1]_ii``.

So the calibrated variance is the vertex's **mean squared error along the normal**,

    v_i = s^2 [A^-1 A_d A^-1]_ii + (b_i + shrunk [A^-1 f_p]_i)^2,

with all parts returned separately.  When the bias dominates (very coarse meshes, very low
noise) its symmetric 2-sigma interval covers more than 95 %; see docs/uncertainty.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from .errors import InputError
from .validate import as_faces, as_points, as_rng, as_sigma, as_vertices

__all__ = [
    "CalibratedVariance",
    "discretization_offset",
    "noise_scale",
    "local_noise_scale",
    "estimator_variance",
    "calibrated_normal_variance",
    "calibrated_fit_variance",
    "filter_estimator_variance",
    "calibrated_fuser_variance",
]


#: Failures of the calibrated variance that the command line answers with the posterior (and a
#: warning) instead of losing the run's output: bad systems (factorization), numerical trouble,
#: memory.
CALIBRATION_ERRORS = (InputError, ValueError, ArithmeticError, RuntimeError, MemoryError, np.linalg.LinAlgError)

#: The fusion's global noise level is estimated from at most this many residuals (an even
#: subsample of all frames' points).
NOISE_SAMPLE = 1_000_000

#: How the prior pull enters the calibrated bias (see :func:`calibrated_normal_variance`).
PRIOR_PULL = ("shrunk", "plugin", "off")

#: Rings of neighbours the discretization offset of a fitted mesh is averaged over.  Measured
#: (scripts/calibration.py, blob0, 1 mm, 15k vertices): the correlation of the predicted offset
#: with the error of a noise-free fit rises from 0.35 (no averaging) to 0.66 at 5 rings (fuse:
#: 0.65 -> 0.96); the offset itself varies on the object's scale.
DISCRETIZATION_RINGS = 5

#: Ridges (relative to the mean diagonal) tried in turn to factor a singular data information
#: ``A_d`` without pivoting (:func:`estimator_variance`).
DATA_RIDGES = (1e-10, 1e-7, 1e-4)


@dataclass
class CalibratedVariance:
    """Result of :func:`calibrated_normal_variance`.

    Attributes
    ----------
    variance : (n,) float64
        Calibrated mean squared error of each vertex along its normal, ``noise + bias^2``.
    noise : (n,) float64
        ``s^2 diag(A^-1 A_d A^-1)``: variance of the estimate caused by the sensor noise.
    bias : (n,) float64
        Predicted systematic error along the normal: ``discretization_offset + prior_pull``.
    discretization : (n,) float64
        ``b^2``: squared discretization offset (:func:`discretization_offset`).
    prior_pull : (n,) float64
        ``A^-1 f_p``: the offset the prior's force ``f_p`` at the estimate causes (plug-in bias),
        shrunk by its noise (zeros with ``prior_pull='off'``).
    posterior : (n,) float64
        ``diag(A^-1)`` as given (uncalibrated posterior variance at the nominal sigma).
    noise_scale : float
        ``s``: ML noise level relative to the nominal sigma.
    gamma : float
        Number of parameters determined by the data, ``tr(A^-1 A_d)`` (sample estimate).
    noise_fraction : (n,) float64
        Smoothed ``diag(A^-1 A_d A^-1) / diag(A^-1)``.
    """

    variance: np.ndarray
    noise: np.ndarray
    bias: np.ndarray
    discretization: np.ndarray
    prior_pull: np.ndarray
    posterior: np.ndarray
    noise_scale: float
    gamma: float
    noise_fraction: np.ndarray


# ----------------------------------------------------------------------------- discretization


def discretization_offset(V, F, *, rings: int = 0) -> np.ndarray:
    """Signed offset of each vertex of the best piecewise-linear fit from the smooth surface.

    For a smooth surface ``z = 1/2 x^T S x`` over a triangle with corners ``x_k``, linear
    interpolation of the corner heights errs by ``e(x) = 1/2 sum_k b_k (x_k - x)^T S (x_k - x)``
    (``b_k`` barycentric), whose mean over the triangle is ``tr(S M_T) / 2`` with
    ``M_T = mean_T sum_k b_k (x_k - x)(x_k - x)^T``; for the isotropic part
    (``tr M_T = sum_edges l^2 / 12``) this is ``H_T sum_edges l^2 / 24``, ``H`` the mean curvature
    (``h^2 H / 8`` for an equilateral triangle of side ``h``).  A least-squares fit shifts the
    linear surface by this mean (the projection of the interpolation error onto the linear
    elements, lumped: the area-weighted mean over the vertex's triangles), so its vertices sit
    at ``+b_i`` along the outward normal where the surface is convex.

    Parameters
    ----------
    V : (n, 3) float64
        Vertices of the fitted (or any) mesh: curvature and edge lengths are taken from it.
    F : (m, 3) int64
        Triangles, counter-clockwise seen from outside.
    rings : int
        Average the offset over this many rings of neighbours (area-weighted).  The curvature
        of a *fitted* mesh is rough at the vertex scale (its vertices carry the estimate's
        noise) while the offset of the smooth surface varies on the object's scale; see
        :data:`DISCRETIZATION_RINGS`.

    Returns
    -------
    b : (n,) float64
        Offset along the outward vertex normal (metres); ``b_i^2`` is the discretization
        variance term.

    Notes
    -----
    Mean curvature from the cotangent Laplacian, ``(M^-1 L X)_i . n_i / 2`` (Meyer et al. 2003;
    ``L`` as in :func:`surfkf.mesh_energy.cotan_laplacian`, ``M`` Voronoi areas).  The anisotropic
    part (``S`` and ``M_T`` not proportional to the identity) is neglected.  Boundary vertices of
    an open mesh get no offset (their curvature estimate is meaningless).

    References
    ----------
    Interpolation error of linear elements (e.g. Ciarlet, *The finite element method for
    elliptic problems*, sec. 3.1); the measurement model of eqs. (10-12).
    """
    from .mesh_energy import boundary_vertices, cotan_laplacian, mass_matrix, vertex_normals

    V = as_vertices(V)
    F = as_faces(F, V.shape[0])
    n = V.shape[0]
    L = cotan_laplacian(V, F)
    area = mass_matrix(V, F, "voronoi").diagonal()
    N = vertex_normals(V, F)
    with np.errstate(divide="ignore", invalid="ignore"):
        Hn = (L @ V) / (2.0 * area[:, None])  # H n = -Delta X / 2, and L = -(weak Laplace-Beltrami)
    H = np.where(area > 0, np.einsum("ij,ij->i", np.nan_to_num(Hn), N), 0.0)
    e = [V[F[:, (k + 1) % 3]] - V[F[:, k]] for k in range(3)]
    l2 = sum(np.einsum("ij,ij->i", x, x) for x in e)  # (m,) sum of squared edge lengths
    fa = 0.5 * np.linalg.norm(np.cross(e[0], -e[2]), axis=1)
    num = np.bincount(F.ravel(), weights=np.repeat(fa * l2, 3), minlength=n)
    den = np.bincount(F.ravel(), weights=np.repeat(fa, 3), minlength=n)
    mean_l2 = np.divide(num, den, out=np.zeros(n), where=den > 0)
    b = H * mean_l2 / 24.0
    inner = np.ones(n)
    inner[boundary_vertices(F)] = 0.0
    b *= inner
    if rings > 0:
        from .implicit import _adjacency

        G = _ring_graph(_adjacency(F, n)[0])
        w = area * inner  # area-weighted mean over the interior vertices of the neighbourhood
        num, den = b * w, w.copy()
        for _ in range(int(rings)):
            num, den = G @ num, G @ den
        b = np.divide(num, den, out=np.zeros(n), where=den > 0) * inner
    return b


def _ring_graph(pattern) -> sp.csr_matrix:
    """0/1 graph of ``pattern``'s structure plus the diagonal: one ring per product."""
    pattern = sp.csr_matrix(pattern)
    G = sp.csr_matrix((np.ones(pattern.nnz), pattern.indices, pattern.indptr), shape=pattern.shape)
    return ((G + G.T + sp.identity(G.shape[0])) > 0).astype(np.float64).tocsr()


# ----------------------------------------------------------------------------- noise level


def noise_scale(residuals, sigma, gamma: float = 0.0, *, clip: float = 5.0, iterations: int = 3) -> float:
    """Maximum-likelihood noise level relative to the nominal sigma, from the residuals.

    ``s^2 = sum (r_i / sigma_i)^2 / (m - gamma)`` (MacKay's fixed point ``sigma^2 = E_d / (m -
    gamma)`` with ``R = s^2 R_0``, Section 3), on the residuals within ``clip * s`` (gross
    outliers are not sensor noise; started from the median absolute residual, re-estimated
    ``iterations`` times, ``gamma`` scaled with the kept fraction, and the truncated Gaussian's
    second moment corrected).

    Parameters
    ----------
    residuals : (m,) float64
        Distance of each data point from the estimated surface, along the normal (metres).
    sigma : float or (m,) float64
        Nominal noise standard deviation of each point.
    gamma : float
        Effective number of parameters fitted to these residuals (``tr(A^-1 A_d)``).
    clip : float
        Residuals beyond ``clip`` estimated sigmas are left out.
    iterations : int

    Returns
    -------
    s : float
    """
    from scipy.special import erf

    r = np.asarray(residuals, dtype=np.float64).ravel()
    if r.size == 0 or not np.isfinite(r).all():
        raise InputError("residuals: expected a non-empty finite array")
    z = r / as_sigma(sigma, r.size)
    m = z.size
    gamma = float(gamma)
    if not (0 <= gamma < m):
        raise InputError(f"gamma: expected 0 <= gamma < {m}, got {gamma}")
    # Start from the median absolute residual (a Gaussian's 0.6745 sigma): robust to up to half
    # the points being gross outliers, where the plain mean square would keep them all inside
    # the clip (20 % ray outliers gave s = 40 instead of 0.7).
    s = float(np.median(np.abs(z)) / 0.6745) * np.sqrt(m / (m - gamma))
    if not s > 0:
        s = float(np.sqrt(np.sum(z * z) / (m - gamma)))
    c = float(clip)
    # second moment of a unit Gaussian truncated to |z| < c
    trunc = 1.0 - 2.0 * c * np.exp(-0.5 * c * c) / np.sqrt(2 * np.pi) / erf(c / np.sqrt(2))
    for _ in range(int(iterations)):
        keep = np.abs(z) <= c * s
        k = int(keep.sum())
        if k <= gamma * k / m + 1:
            break
        s = float(np.sqrt(np.sum(z[keep] ** 2) / (k - gamma * k / m) / trunc))
    return s


def local_noise_scale(residuals, sigma, faces, F, n_vertices: int, pattern, *, gamma: float = 0.0,
                      rings: int = 3, clip: float = 5.0) -> np.ndarray:
    """Per-vertex noise level ``s_i`` relative to the nominal sigma, from nearby residuals.

    The normal component of along-ray noise is ``sigma cos(theta)``, so the noise that moves a
    vertex depends on the angles it was seen at.  ``s_i^2`` is the mean of ``(r_j / sigma_j)^2``
    over the points attached to the triangles of the ``rings``-ring neighbourhood of vertex ``i``
    (points beyond ``clip`` global sigmas left out), times ``m / (m - gamma)`` (the
    degrees-of-freedom correction of :func:`noise_scale`); vertices without any such point take
    the global :func:`noise_scale`.

    Parameters
    ----------
    residuals : (m,) float64
    sigma : float or (m,) float64
    faces : (m,) int64
        Triangle each point is attached to (closest point).
    F : (t, 3) int64
    n_vertices : int
    pattern : (n, n) sparse
        Vertex adjacency (e.g. the posterior information ``A``).
    gamma : float
    rings : int
    clip : float

    Returns
    -------
    s : (n,) float64
    """
    r = np.asarray(residuals, dtype=np.float64).ravel()
    z2 = (r / as_sigma(sigma, r.size)) ** 2
    g = noise_scale(r, sigma, gamma, clip=clip)
    keep = z2 <= (clip * g) ** 2
    corners = np.asarray(F)[np.asarray(faces)[keep]].ravel()
    num = np.bincount(corners, weights=np.repeat(z2[keep], 3), minlength=n_vertices)
    cnt = np.bincount(corners, minlength=n_vertices).astype(np.float64)
    return _local_scale(num, cnt, g, r.size, gamma, pattern, rings)


def _local_scale(num, cnt, g: float, m: int, gamma: float, pattern, rings: int) -> np.ndarray:
    """:func:`local_noise_scale` from the per-vertex sums of ``z^2`` (``num``) and counts."""
    n_vertices = num.shape[0]
    G = _ring_graph(pattern)
    num, cnt = np.asarray(num, dtype=np.float64), np.asarray(cnt, dtype=np.float64)
    for _ in range(int(rings)):
        num, cnt = G @ num, G @ cnt
    local = np.divide(num, cnt, out=np.full(n_vertices, g * g * (m - gamma) / m), where=cnt > 0)
    return np.sqrt(local * m / (m - gamma))


# ----------------------------------------------------------------------------- noise part


def _ring_average(pattern: sp.csr_matrix, x: np.ndarray, rings: int) -> np.ndarray:
    """Mean of ``x`` over the ``rings``-ring neighbourhood of every vertex (graph of ``pattern``)."""
    G = _ring_graph(pattern)
    num, den = x.copy(), np.ones_like(x)
    for _ in range(int(rings)):
        num, den = G @ num, G @ den
    return num / den


def _ridged_factor(M, floor: float = 0.0):
    """``L D L^T`` of the singular PSD ``M + (floor + r mean(diag M)) I``, ``r`` the first of
    :data:`DATA_RIDGES` whose pivot-free factorization succeeds (see :func:`estimator_variance`)."""
    from .sampling import LDLFactor

    n = M.shape[0]
    scale = max(float(M.diagonal().mean()), 1e-300)
    for k, rel in enumerate(DATA_RIDGES):
        try:
            return LDLFactor((M + sp.diags(np.full(n, floor + rel * scale))).tocsr())
        except InputError:
            if k == len(DATA_RIDGES) - 1:
                raise


#: Largest system whose exact posterior variance and factorization run side by side.
PARALLEL_EXACT_MAX = 100_000


def _posterior_and_factor(A):
    """``L D L^T`` of ``A`` and, when it is exact (needs no random numbers), ``diag(A^-1)``.

    The exact ``diag(A^-1)`` runs on a second thread while ``A`` is factored on this one (both
    release the GIL; the SuperLU factor is made and used on this thread only).  Measured on the
    synthetic benchmark's 13k-vertex fit: 0.36 s for both against 0.52 s one after the other.
    Otherwise the posterior is left to :func:`estimator_variance` (``None``), which draws its
    random numbers in a fixed order.
    """
    from concurrent.futures import ThreadPoolExecutor

    from .sampling import LDLFactor
    from .threads import single_blas_thread
    from .variance import exact_is_auto, posterior_variance

    if not exact_is_auto(A.shape[0]):
        return None, LDLFactor(A)
    if A.shape[0] > PARALLEL_EXACT_MAX:  # both factors in memory at once: not where memory is short
        return posterior_variance(A, method="exact").variance, LDLFactor(A)
    with single_blas_thread(), ThreadPoolExecutor(max_workers=1) as pool:  # two threads, not 2 x BLAS's
        job = pool.submit(posterior_variance, A, method="exact")
        fac = LDLFactor(A)
        return job.result().variance, fac


def estimator_variance(A, A_data, *, n_samples: int = 32, rings: int = 3, rng=0, posterior=None, factor=None,
                       _samples: bool = False):
    """``diag(A^-1 A_d A^-1)``: variance of the MAP estimate caused by the data noise (eq. 12).

    Exact ``diag(A^-1)`` (:func:`surfkf.variance.posterior_variance`) times the fraction
    ``f_i = [A^-1 A_d A^-1]_ii / [A^-1]_ii``, estimated from ``n_samples`` exact samples
    ``x = A^-1 y``, ``y = P^T L_d D_d^1/2 z ~ N(0, A_d)`` (sparse ``L D L^T`` of ``A_d``, eq. 39)
    and averaged over ``rings`` rings of neighbours (numerator and denominator separately).

    Parameters
    ----------
    A : (n, n) sparse SPD
        Posterior information.
    A_data : (n, n) sparse PSD
        Its data part ``H^T R^-1 H`` (or a filter's accumulated data information).
    n_samples : int
    rings : int
        Neighbourhood of the average (the fraction varies on the smoothing length, a few edges).
    rng : numpy.random.Generator | int | None
    posterior : (n,) float64, optional
        ``diag(A^-1)`` if already computed.
    factor : surfkf.sampling.LDLFactor, optional
        Factorization of ``A`` if already computed.

    Returns
    -------
    variance : (n,) float64
        ``f * diag(A^-1)``.
    fraction : (n,) float64
        Smoothed ``f`` in ``[0, 1]``.
    gamma : float
        ``tr(A^-1 A_d) = E[y^T A^-1 y]``, from the same samples.
    posterior : (n,) float64
        ``diag(A^-1)``.
    """
    from .sampling import LDLFactor, _as_sym_csr
    from .variance import posterior_variance

    A = _as_sym_csr(A)
    Ad = _as_sym_csr(A_data, "A_data")
    n = A.shape[0]
    if Ad.shape != A.shape:
        raise InputError(f"A_data: expected shape {A.shape}, got {Ad.shape}")
    if isinstance(n_samples, bool) or not isinstance(n_samples, (int, np.integer)) or n_samples < 2:
        raise InputError(f"n_samples: expected an integer >= 2, got {n_samples!r}")
    rng = as_rng(rng)
    if posterior is None:
        posterior = posterior_variance(A, method="auto", rng=rng).variance
    posterior = np.asarray(posterior, dtype=np.float64)
    # A_d is singular where no data touch; a negligible ridge makes it factorizable.  (Drawing
    # y = H^T R^-1/2 z from a fit's rows instead was slower: ~24 rows per unknown x 32 samples,
    # 1.9 s against 0.74 s for this factorization on the bunny's 44k-vertex fit.)  Without
    # pivoting, rounding can still turn a pivot that should vanish negative (measured on fits of
    # 2-3 mm noise: -4e8 against a largest 2e6 at 1e-10); a larger ridge then, whose share of
    # the samples' covariance stays below 1e-4 of A_d's mean diagonal.
    Fd = _ridged_factor(Ad)
    Z = rng.standard_normal((n, int(n_samples)))
    Y = np.asarray(Fd.L @ (np.sqrt(Fd.d)[:, None] * Z))[Fd.perm]  # covariance A_d (+ ridge)
    X = (LDLFactor(A) if factor is None else factor).solve(Y)
    gamma = float(np.mean(np.einsum("ij,ij->j", X, Y)))
    mc = np.mean(X * X, axis=1)
    frac = np.clip(_ring_average(A, mc, rings) / np.maximum(_ring_average(A, posterior, rings), 1e-300), 0.0, 1.0)
    if _samples:
        return frac * posterior, frac, gamma, posterior, X
    return frac * posterior, frac, gamma, posterior


# ----------------------------------------------------------------------------- public


def calibrated_normal_variance(A, A_data, V, F, residuals, sigma, *, faces=None, prior_force=None, n_samples: int = 32,
                               rings: int = 3, rng=0, discretization: bool = True,
                               prior_pull: str = "shrunk") -> CalibratedVariance:
    """Calibrated mean squared error along the normal, ``s^2 [A^-1 A_d A^-1]_ii + bias_i^2``.

    ``bias = b + A^-1 f_p``: the discretization offset (:func:`discretization_offset`) plus the
    plug-in estimate of the prior's pull (the linear estimator's bias ``-A^-1 A_p u`` evaluated
    at the estimate: ``A^-1`` times the prior force ``f_p = -grad E_p`` at the fitted surface).

    Parameters
    ----------
    A : (n, n) sparse SPD
        Posterior information of the normal offsets at the estimate (eq. 12 / eq. 28).
    A_data : (n, n) sparse PSD
        Its data part.
    V : (n, 3) float64
    F : (t, 3) int64
        The estimated surface.
    residuals : (m,) float64
        Distance of each data point from the surface along the normal.
    sigma : float or (m,) float64
        Nominal noise of each point (the one ``A_data`` was built with).
    faces : (m,) int64, optional
        Triangle each point is attached to: the noise level is then estimated per vertex
        (:func:`local_noise_scale`); otherwise one global :func:`noise_scale`.
    prior_force : (n,) float64, optional
        ``-grad E_p`` along the offsets at the estimate (``b_p`` of
        :func:`surfkf.prior.offset_prior`); omitted: no prior-pull term.
    n_samples, rings, rng
        See :func:`estimator_variance`.
    discretization : bool
        Include the discretization offset.
    prior_pull : {'shrunk', 'plugin', 'off'}
        How the prior pull ``A^-1 f_p`` enters the bias (with ``prior_force``): shrunk toward 0
        by its own noise variance (:func:`_shrink`; the default), as the raw plug-in, or not at
        all.

    Returns
    -------
    CalibratedVariance
    """
    V = as_vertices(V)
    F = as_faces(F, V.shape[0])
    n = V.shape[0]
    if A.shape != (n, n):
        raise InputError(f"A: expected shape ({n}, {n}), got {A.shape}")
    if prior_pull not in PRIOR_PULL:
        raise InputError(f"prior_pull: expected one of {PRIOR_PULL}, got {prior_pull!r}")
    post, fac = _posterior_and_factor(A)
    var_noise, frac, gamma, post, X = estimator_variance(A, A_data, n_samples=n_samples, rings=rings, rng=rng,
                                                         posterior=post, factor=fac, _samples=True)
    r = np.asarray(residuals, dtype=np.float64).ravel()
    gam = min(gamma, 0.5 * r.size)
    s = noise_scale(r, sigma, gam)
    s_loc = s if faces is None else local_noise_scale(r, sigma, faces, F, n, A, gamma=gam, rings=rings)
    pull = None
    if prior_force is not None and prior_pull != "off":
        pull = fac.solve(_as_force(prior_force, n))
        if prior_pull == "shrunk":
            # the plug-in's own noise -A^-1 A_p x for the estimator-noise samples x (A_p = A - A_d)
            Ap = (A - A_data).tocsr()
            noise_var = s_loc * s_loc * np.mean(fac.solve(Ap @ X) ** 2, axis=1)
            pull = _shrink(pull, noise_var)
    return _assemble(s_loc * s_loc * var_noise, V, F, discretization, pull,
                     post, s, gamma, frac, None if faces is None else _unobserved(faces, F, n), s)


def _shrink(estimate, noise_var):
    """Positive-part James-Stein shrinkage of each entry toward 0: ``x max(0, 1 - var / x^2)``.

    Keeps a plug-in estimate where it stands well above its own noise and drops it where it is
    mostly noise (then its square would only add the noise's variance, anti-correlated with the
    error it is meant to describe).
    """
    x2 = estimate * estimate
    v = np.asarray(noise_var, dtype=np.float64)
    # (x^2 - v) / x^2 only where positive: never divides by a tiny x^2
    return estimate * np.divide(x2 - v, x2, out=np.zeros_like(x2), where=x2 > v)


def _as_force(f, n):
    f = np.array(f, dtype=np.float64, copy=True)
    if f.shape != (n,) or not np.isfinite(f).all():
        raise InputError(f"prior_force: expected {n} finite values, got shape {f.shape}")
    return f


def _unobserved(faces, F, n: int) -> np.ndarray:
    """Vertices none of whose triangles has a data point attached."""
    hit = np.zeros(n, bool)
    hit[np.asarray(F)[np.unique(faces)].ravel()] = True
    return ~hit


def _assemble(noise, V, F, discretization, pull, post, s, gamma, frac, unobserved=None, s_post=None) -> CalibratedVariance:
    n = V.shape[0]
    if unobserved is not None and unobserved.any():
        # No data: the estimate is the prior's extrapolation, whose error is what the prior part
        # of the posterior describes -- keep the whole Bayesian posterior there.
        noise = np.where(unobserved, s_post * s_post * post, noise)
    b = discretization_offset(V, F, rings=DISCRETIZATION_RINGS) if discretization else np.zeros(n)
    pull = np.zeros(n) if pull is None else pull
    bias = b + pull
    return CalibratedVariance(noise + bias * bias, noise, bias, b * b, pull, post, s, gamma, frac)


def _normal_residuals(P, mesh, attachment=None):
    """Distance of each point of ``P`` (validated, ``(m, 3)``) from ``mesh`` (a TriMesh) along
    the normal, and its triangle.

    Unsigned: the noise level uses only ``r^2``.  With the ``attachment`` the system was
    assembled with (:attr:`surfkf.fit.FitResult.attachment`), the distance from the attached
    triangle's plane: the part of the residual the normal offsets see (for a closest point the
    whole residual; along a sensor ray its normal component).  Otherwise the mesh's own
    closest-point query (float32 query, float64 location: round-off far below the noise) at
    half the cost of the exact :func:`surfkf.metrics.closest_points`, which re-checks every
    point near an edge.
    """
    if attachment is not None:  # the caller checked that it belongs to these points
        r = np.abs(np.einsum("ij,ij->i", attachment.normals, P - attachment.points))
        return r, attachment.face
    att = mesh.closest_points(P)
    return np.linalg.norm(P - att.points, axis=1), att.face


def calibrated_fit_variance(result, points, sigma=None, **options) -> CalibratedVariance:
    """:func:`calibrated_normal_variance` of a :class:`surfkf.fit.FitResult`.

    The data part is ``result.system`` minus the prior part rebuilt from the result
    (``lam K o N N^T`` with ``K`` the template's stiffness and ``lam = settings['prior_weight']``,
    exactly as :func:`surfkf.fit.fit_surface` assembles it), whose force at the fitted surface
    gives the (optional) prior-pull term; residuals are the distances of ``points`` from the
    fitted mesh along the normal, at the attachments the system was built with
    (``result.attachment``: closest points or sensor-ray crossings; closest points if absent).

    Parameters
    ----------
    result : FitResult
    points : (m, 3) float64
        The points that were fitted (world frame).
    sigma : float or (m,) float64, optional
        The noise level ``A_data`` was built with.  Default: ``result.data_sigma`` (the given
        sigma times the robust sensor's inlier scale, which exceeds 1 where the data are
        noisier than stated); the calibrated noise level is relative to it.
    **options
        Passed to :func:`calibrated_normal_variance`.
    """
    from .prior import offset_prior, prior_stiffness

    mesh = result.mesh
    K = prior_stiffness(result.template, result.settings["prior"])
    Ap, force, _ = offset_prior(K, mesh.V, mesh.vertex_normals, result.settings["prior_weight"])
    A = result.system.tocsr()
    Ad = (A - Ap).tocsr()
    Ad.data[np.abs(Ad.data) < 1e-13 * np.abs(A.data).max()] = 0.0
    Ad.eliminate_zeros()
    from .fit import points_digest

    P = as_points(points)
    same = result.attachment is not None and result.points_digest == points_digest(P)
    r, faces = _normal_residuals(P, mesh, result.attachment if same else None)
    if sigma is None:
        if result.data_sigma is None:
            raise InputError("sigma: the result has no data_sigma; pass the noise level its system was built with")
        sigma = result.data_sigma
    return calibrated_normal_variance(A, Ad, mesh.V, mesh.F, r, sigma, faces=faces, prior_force=force, **options)


def filter_estimator_variance(K_s, frame_information, *, lump: str = "rowsum", n_samples: int = 32,
                              rings: int = 3, rng=0, _samples: bool = False):
    """Variance of the filter's estimate caused by the data noise, by replaying its recursion.

    The information filter of :mod:`surfkf.kalman` in ``'diagonal'`` mode carries the previous
    frames' information as a lumped diagonal ``D`` (after eq. 28), so its estimate is *not* the
    batch MAP and its error is not ``A^-1 A_d A^-1``.  With the sticky prior and negligible
    process noise the update of frame ``k`` (eqs. 26-29) is
    ``u_k = u_{k-1} + M_k^-1 H_k^T R_k^-1 (d_k - H_k u_{k-1})``, ``M_k = K_s + D_{k-1} + W_k``
    (``K_s + D`` is the information carried about ``u``),
    ``D_k = D_{k-1} + lump(W_k)``, so the noise part of its error follows
    ``e_k = M_k^-1 ((K_s + D_{k-1}) e_{k-1} + y_k)`` with ``y_k ~ N(0, W_k)``; ``n_samples`` exact
    draws are propagated through it.

    Parameters
    ----------
    K_s : (n, n) sparse PSD
        The filter's prior stiffness.
    frame_information : iterable of (n, n) sparse PSD, or of ``(H_k, Rinv_k)`` pairs
        ``W_k = H_k^T R_k^-1 H_k`` of every frame, in order; given as the rows ``H_k`` (sparse
        ``(m_k, n)``) and ``Rinv_k`` (``(m_k,)``), the noise ``y_k = H_k^T R_k^-1/2 z`` is drawn
        from them directly (no factorization of ``W_k``).  Consumed one frame at a time (a
        generator keeps memory independent of the sequence's length).
    lump : {'rowsum', 'diagonal'}
        The filter's lumping rule (:attr:`InformationKalmanFilter.data_information`).
    n_samples, rings, rng
        As in :func:`estimator_variance`.

    Returns
    -------
    variance : (n,) float64
        Smoothed-fraction estimate of the per-vertex error variance (at the nominal sigma).
    fraction : (n,) float64
        Its ratio to ``diag((K_s + D_K)^-1)``.
    gamma : float
        ``tr((K_s + D_K)^-1 D_K)`` (degrees of freedom of the final information).
    posterior : (n,) float64
        ``diag((K_s + D_K)^-1)`` (exact).
    """
    from .kalman import _lump
    from .sampling import LDLFactor, _as_sym_csr
    from .variance import posterior_variance

    Ks = _as_sym_csr(K_s, "K_s")
    n = Ks.shape[0]
    rng = as_rng(rng)
    D = np.zeros(n)
    E = np.zeros((n, int(n_samples)))
    floor = None
    n_frames = 0
    for k, item in enumerate(frame_information):  # one frame at a time: memory O(n), any length
        W, rows = _frame_rows(item, n, k)
        n_frames += 1
        if floor is None:  # a negligible ridge where no frame has data yet
            floor = 1e-12 * max(float(W.diagonal().mean()), 1e-300)
        if rows is None:
            Fw = _ridged_factor(W, floor)
            Y = np.asarray(Fw.L @ (np.sqrt(Fw.d)[:, None] * rng.standard_normal((n, E.shape[1]))))[Fw.perm]
        else:
            H, rinv = rows
            Y = np.asarray(H.T @ (np.sqrt(rinv)[:, None] * rng.standard_normal((H.shape[0], E.shape[1]))))
        M = (Ks + sp.diags(D + floor) + W).tocsr()
        E = LDLFactor(M).solve(Ks @ E + D[:, None] * E + Y)
        D = D + _lump(W, "diagonal" if lump == "diagonal" else "rowsum")
    if not n_frames:
        raise InputError("frame_information: no frames")
    S = (Ks + sp.diags(D + floor)).tocsr()
    post = posterior_variance(S, method="auto", rng=rng).variance
    mc = np.mean(E * E, axis=1)
    frac = np.clip(_ring_average(S, mc, rings) / np.maximum(_ring_average(S, post, rings), 1e-300), 0.0, 4.0)
    X = LDLFactor(S).solve(np.sqrt(D)[:, None] * rng.standard_normal((n, 8)))
    gamma = float(np.mean(np.sum(X * (D[:, None] * X), axis=0) / 1.0))
    if _samples:
        return frac * post, frac, gamma, post, E
    return frac * post, frac, gamma, post


def _lumped_estimator_variance(kf, noise=None, *, n_samples: int = 32, rings: int = 3, rng=0):
    """``diag(S^-1 C S^-1)`` with ``S = K_s + D`` the filter's final information and ``C`` the
    lumped covariance of its data noise (``noise``; default ``D``, one return per row)."""
    from .sampling import LDLFactor
    from .variance import posterior_variance

    if isinstance(n_samples, bool) or not isinstance(n_samples, (int, np.integer)) or n_samples < 2:
        raise InputError(f"n_samples: expected an integer >= 2, got {n_samples!r}")
    rng = as_rng(rng)
    S = kf.information_matrix().tocsr()
    D = np.maximum((S - kf.K_s.tocsr()).diagonal(), 0.0) if noise is None else np.maximum(noise, 0.0)
    fac = LDLFactor(S)
    post = posterior_variance(S, method="auto", rng=rng).variance
    Y = np.sqrt(D)[:, None] * rng.standard_normal((S.shape[0], int(n_samples)))
    X = fac.solve(Y)
    gamma = float(np.mean(np.einsum("ij,ij->j", X, Y)))
    frac = np.clip(_ring_average(S, np.mean(X * X, axis=1), rings) / np.maximum(_ring_average(S, post, rings), 1e-300),
                   0.0, 4.0)
    return frac * post, frac, gamma, post, X, fac


def _frame_rows(item, n: int, k: int):
    """``(W, rows)`` of one frame: its information and, when given as ``(H, Rinv)``, its rows."""
    from .sampling import _as_sym_csr

    if isinstance(item, tuple) and len(item) == 2:
        H = sp.csr_matrix(item[0], dtype=np.float64)
        rinv = np.asarray(item[1], dtype=np.float64).ravel()
        if H.shape[1] != n or rinv.shape != (H.shape[0],) or not (np.isfinite(rinv).all() and (rinv >= 0).all()):
            raise InputError(f"frame_information[{k}]: expected (H (m, {n}), Rinv (m,) >= 0), got H {H.shape} "
                             f"and Rinv {rinv.shape}")
        W = (H.T.multiply(rinv[None, :])).tocsr() @ H
        return W.tocsr(), (H, rinv)
    W = _as_sym_csr(item, f"frame_information[{k}]")
    if W.shape != (n, n):
        raise InputError(f"frame_information[{k}]: expected shape ({n}, {n}), got {W.shape}")
    return W, None


def calibrated_fuser_variance(fuser, frames, **options) -> CalibratedVariance:
    """Calibrated mean squared error along the normal of a :class:`surfkf.fuse.Fuser`'s surface.

    The noise part is the estimator variance under the filter's own final information
    ``S = K_s + D`` (``noise_model='lumped'``, the default): ``diag(S^-1 C S^-1)``, ``D`` the
    lumped data information it carries and ``C`` the lumped covariance of its data noise; or (``'replay'``) the frames are replayed at the final
    surface (point-to-plane rows along the template normals, as the filter builds them) through
    :func:`filter_estimator_variance`, one sparse factorization per frame.  Measured
    (scripts/calibration.py objects, 15k vertices, 12 frames): 2-sigma coverage 0.942-0.956
    lumped against 0.935-0.950 replayed, 4x faster.  The noise scale comes from the residuals of
    all frames' points; the variance of the offset ``u`` is projected onto the current normal
    like :meth:`surfkf.fuse.Fuser.normal_variance`.

    The frames are read once, one at a time (twice with ``'replay'``), keeping 8 bytes per point
    (residual and triangle) besides ``O(vertices)``.  Where the filter's rows stood for several returns
    (subsampled frames, depth samples weighted by their pixels) the lumped model uses the
    filter's :attr:`~surfkf.fuse.Fuser.noise_information`; the replay attaches every point at
    unit weight (closest points, point-to-plane), so it models point frames below the filter's
    subsampling cap.

    Parameters
    ----------
    fuser : Fuser
        After its frames (sticky memory; the dynamics' relaxation is not replayed).
    frames : re-iterable of (points, sigma)
        The fused frames in order: world-frame ``(m_k, 3)`` points and their nominal sigma
        (a list, or any object whose ``__iter__`` starts over; not a one-shot iterator, which
        the replay could not read again).
    **options
        ``n_samples``, ``rings``, ``rng``, ``discretization``, ``prior_pull`` (see
        :func:`calibrated_normal_variance`), ``clip`` (residuals beyond ``clip`` noise levels
        are outliers the robust filter gave no weight: left out of the noise level and the
        replay; 5), ``noise_model`` (``'lumped'`` or ``'replay'``).

    Returns
    -------
    CalibratedVariance
    """
    from .measurements import point_to_plane_terms
    from .surface import Attachment

    if fuser.kf is None:
        raise InputError("fuser: no frame has been fused yet")
    if fuser.settings.memory != "sticky":
        raise InputError(f"fuser: the calibrated variance replays a sticky filter, got memory {fuser.settings.memory!r}")
    if iter(frames) is frames:
        raise InputError("frames: expected a re-iterable collection (noise_model='replay' reads it twice), "
                         "got a one-shot iterator")
    disc_on = options.pop("discretization", True)
    clip = float(options.pop("clip", 5.0))
    pull_mode = options.pop("prior_pull", "shrunk")
    if pull_mode not in PRIOR_PULL:
        raise InputError(f"prior_pull: expected one of {PRIOR_PULL}, got {pull_mode!r}")
    noise_model = options.pop("noise_model", "lumped")
    if noise_model not in ("lumped", "replay"):
        raise InputError(f"noise_model: expected 'lumped' or 'replay', got {noise_model!r}")
    replay = noise_model == "replay"
    rings = int(options.get("rings", 3))
    mesh = fuser.mesh()
    n = mesh.n_vertices

    def points_of(k, P, s):
        P = as_points(P, f"frames[{k}] points")
        return P, as_sigma(s, P.shape[0])

    # One pass: every point's normalized residual and triangle, kept per frame (4 + 4 bytes per point).
    zs, faces = [], []
    for k, (P, s) in enumerate(frames):
        P, s = points_of(k, P, s)
        if P.shape[0]:
            att = mesh.closest_points(P)
            zs.append((np.linalg.norm(P - att.points, axis=1) / s).astype(np.float32))
            faces.append(att.face.astype(np.int32))
    if not zs:
        raise InputError("frames: no points in any frame")
    m = int(sum(zk.size for zk in zs))
    # The global noise level from an even subsample of at most NOISE_SAMPLE residuals (its own
    # error ~1/sqrt(2 * NOISE_SAMPLE)): no float64 copy of every residual.
    step = max(1, -(-m // NOISE_SAMPLE))
    z_sub = np.concatenate([zk[::step] for zk in zs]).astype(np.float64)
    s0 = noise_scale(z_sub, 1.0, 0.0, clip=clip)
    # Outliers (the robust filter gave them no weight) are left out of the local noise level, the
    # observed vertices and the replay.
    num, cnt, hit = np.zeros(n), np.zeros(n), np.zeros(n, bool)
    for zk, fk in zip(zs, faces):
        ok = np.abs(zk) <= clip * s0
        corners = mesh.F[fk[ok]].ravel()
        num += np.bincount(corners, weights=np.repeat(zk[ok].astype(np.float64) ** 2, 3), minlength=n)
        cnt += np.bincount(corners, minlength=n)
        hit[corners] = True
    del zs, faces

    def rows():  # the replay's second pass: point-to-plane rows of the inliers
        for k, (P, s) in enumerate(frames):
            P, s = points_of(k, P, s)
            if P.shape[0] == 0:
                continue
            att = mesh.closest_points(P)
            keep = np.linalg.norm(P - att.points, axis=1) <= clip * s0 * s
            if keep.any():
                sub = Attachment(att.face[keep], att.bary[keep], att.points[keep], att.normals[keep])
                meas = point_to_plane_terms(mesh, P[keep], s[keep], sub, fuser.N)
                yield meas.H, meas.Rinv

    fac = None
    if replay:
        var_noise, frac, gamma, post, E = filter_estimator_variance(
            fuser.kf.K_s, rows(), lump=getattr(fuser.kf, "data_information", "rowsum"), _samples=True, **options)
    else:
        var_noise, frac, gamma, post, E, fac = _lumped_estimator_variance(
            fuser.kf, fuser.noise_information, **options)
    gam = min(gamma, 0.5 * m)
    scale = noise_scale(z_sub, 1.0, gam * z_sub.size / m, clip=clip)
    s_loc = _local_scale(num, cnt, scale, m, gam, fuser.kf.K_s, rings)
    cos2 = np.einsum("ij,ij->i", mesh.vertex_normals, fuser.N) ** 2
    pull = None
    if pull_mode != "off":  # the sticky prior's force -K_s u at the estimate, through the final information
        from .sampling import LDLFactor

        fac = fac or LDLFactor(fuser.kf.information_matrix().tocsr())
        pull = fac.solve(-(fuser.kf.K_s @ fuser.offsets))
        if pull_mode == "shrunk":  # its own noise: the same map applied to the replayed error samples
            pull = _shrink(pull, s_loc * s_loc * np.mean(fac.solve(fuser.kf.K_s @ E) ** 2, axis=1))
        pull = pull * np.sqrt(cos2)
    return _assemble(s_loc * s_loc * var_noise * cos2, mesh.V, mesh.F, disc_on, pull, post * cos2, scale, gamma, frac,
                     ~hit, scale)
