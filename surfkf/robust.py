"""Contaminated-Gaussian sensors (Appendix B, eq. 35): robust springs by majorize-minimize (EM).

A range sensor that mostly measures with a small standard deviation ``sigma1`` but now and then
returns a gross error is modelled by the contaminated Gaussian of eq. (35),

    p(r) = (1 - eps) phi(r; sigma1) + eps phi(r; sigma2),     sigma2 >> sigma1,

with ``r = |d_i - v(x_i)|`` the residual length of a data point at its attachment.

Density convention
------------------
``phi(r; s) = (2 pi s^2)^(-dim/2) exp(-r^2 / (2 s^2))`` with ``dim = 1`` by default: the paper's
normalization ``1 / (sqrt(2 pi) s)``, and the right one for the residuals the fit uses.  A point
attached at its *closest* surface point (or a point-to-plane residual) has one degree of freedom
left, the normal distance -- the tangential part of the noise is absorbed by where the point
attaches -- so its residual is 1-D.  ``dim = 3`` is the isotropic 3-D density, appropriate only
for fixed attachments with 3-D noise.  ``dim`` matters for the responsibilities: they depend on
``(sigma2 / sigma1) ** dim``.  The slippery spring of :mod:`surfkf.slippery` integrates a 3-D
Gaussian over the surface, which on a plane gives exactly the ``dim = 1`` density, so the two
modules agree.

Energy and EM weights
---------------------
The constraint energy is ``E(r) = -log p(r)`` (the "weak spring" of the paper).  As a function of
``s = r^2`` it is concave (minus a log-sum-exp of functions linear in ``s``), so it lies below its
tangent at any ``s0 = r0^2``:

    E(r) <= E(r0) + 1/2 k(r0) (r^2 - r0^2),   k = w / sigma1^2 + (1 - w) / sigma2^2,

where ``w = P(inlier | r0)`` is the inlier responsibility.  This is exactly the EM bound, and it is
a quadratic spring of stiffness ``k``.  Solving the spring problem with these stiffnesses (and the
closest-point attachments, which only lower ``r``) therefore cannot increase the true energy:
each IRLS step of the fit is a majorize-minimize step.

Per-point noise
---------------
``sigma1`` may be a scalar or one value per point (scans of different quality, noise growing with
range or incidence angle): see :func:`range_sigma` and :func:`incidence_sigma`.

References
----------
Szeliski & Terzopoulos, Appendix B, eq. (35); eqs. (10-12) for the springs the weights feed.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import InputError
from .measurements import Measurement, point_to_plane_terms, spring_terms
from .surface import Attachment, TriMesh
from .validate import as_points, as_positive, as_sigma

__all__ = [
    "ContaminatedGaussian",
    "ParameterEstimate",
    "RobustStats",
    "estimate_parameters",
    "robust_terms",
    "robust_energy",
    "range_sigma",
    "incidence_sigma",
    "SIGMA2_FACTOR",
]

#: Default ``sigma2 / max(sigma1)`` when no data are available to size the outlier component.
SIGMA2_FACTOR = 100.0
#: Lower bound of ``sigma2`` in units of ``sigma1`` when it is estimated from data.
SIGMA2_MIN_FACTOR = 10.0

_LOG2PI = float(np.log(2.0 * np.pi))


def _as_array_or_scalar(x, name: str) -> np.ndarray:
    try:
        a = np.array(x, dtype=np.float64, copy=True)
    except (TypeError, ValueError):
        raise InputError(f"{name}: expected a positive number or an array of them, got {type(x).__name__}") from None
    if a.ndim > 1:
        raise InputError(f"{name}: expected a scalar or a 1-D array, got shape {a.shape}")
    if a.size == 0 or not np.isfinite(a).all() or (a <= 0).any():
        raise InputError(f"{name}: every value must be finite and > 0")
    a.setflags(write=False)
    return a


def _log_phi(r2: np.ndarray, s: np.ndarray, dim: int) -> np.ndarray:
    """``log phi(r; s)`` from ``r2 = r^2``."""
    return -0.5 * r2 / (s * s) - dim * np.log(s) - 0.5 * dim * _LOG2PI


def _log_components(r2: np.ndarray, s1, s2, eps: float, dim: int):
    """``(log (1 - eps) phi(r; s1), log eps phi(r; s2))``, the inlier and outlier terms of eq. (35)."""
    with np.errstate(divide="ignore"):
        return _log_phi(r2, s1, dim) + np.log1p(-eps), _log_phi(r2, s2, dim) + np.log(eps)


def _inlier_posterior(a, b) -> np.ndarray:
    """``1 / (1 + exp(b - a))`` from the log components ``a`` (inlier), ``b`` (outlier).

    One exponential: where ``exp`` overflows the posterior is 0 (its limit), and ``b - a = -inf``
    (no outliers, ``epsilon = 0``) gives 1.
    """
    with np.errstate(over="ignore", invalid="ignore"):
        return 1.0 / (1.0 + np.exp(b - a))


@dataclass(frozen=True, eq=False)
class ContaminatedGaussian:
    """The contaminated-Gaussian sensor model of eq. (35).

    Parameters
    ----------
    sigma1 : float or (m,) float64
        Inlier standard deviation (metres), scalar or one per point.
    sigma2 : float or (m,) float64, optional
        Outlier standard deviation; must exceed ``sigma1`` everywhere.  Default
        ``SIGMA2_FACTOR * max(sigma1)`` (use :func:`estimate_parameters` to size it from data).
    epsilon : float
        Outlier probability, in ``[0, 1)`` (``0`` is the plain Gaussian spring).
    dim : int
        Degrees of freedom of the residual (1, 2 or 3); see the module notes.  Default 1.

    Notes
    -----
    Every method takes residual lengths ``r : (m,)`` (signed normal residuals are fine: only
    ``r^2`` enters) with ``m`` matching per-point sigmas, and returns ``(m,)`` float64.
    """

    sigma1: np.ndarray
    sigma2: np.ndarray | None = None
    epsilon: float = 0.05
    dim: int = 1

    def __post_init__(self):
        s1 = _as_array_or_scalar(self.sigma1, "sigma1")
        s2 = SIGMA2_FACTOR * np.max(s1) if self.sigma2 is None else self.sigma2
        s2 = _as_array_or_scalar(s2, "sigma2")
        if s1.ndim and s2.ndim and s1.shape != s2.shape:
            raise InputError(f"sigma2: expected a scalar or shape {s1.shape}, got shape {s2.shape}")
        if not np.all(s2 > s1):
            raise InputError("sigma2: the outlier standard deviation must exceed sigma1 everywhere")
        eps = as_positive(self.epsilon, "epsilon", allow_zero=True)
        if eps >= 1.0:
            raise InputError(f"epsilon: expected a probability in [0, 1), got {eps}")
        if isinstance(self.dim, bool) or self.dim not in (1, 2, 3):
            raise InputError(f"dim: expected 1, 2 or 3, got {self.dim!r}")
        object.__setattr__(self, "sigma1", s1)
        object.__setattr__(self, "sigma2", s2)
        object.__setattr__(self, "epsilon", eps)
        object.__setattr__(self, "dim", int(self.dim))

    # -- evaluation --------------------------------------------------------------------------
    def _r2(self, r) -> np.ndarray:
        r = np.asarray(r, dtype=np.float64)
        if r.ndim != 1:
            raise InputError(f"residuals: expected shape (m,), got shape {r.shape}")
        for s in (self.sigma1, self.sigma2):
            if s.ndim and s.shape != r.shape:
                raise InputError(f"residuals: expected shape {s.shape} (one per sigma), got shape {r.shape}")
        if not np.isfinite(r).all():
            raise InputError("residuals: contain NaN or inf")
        return r * r

    def _log_components(self, r2):
        return _log_components(r2, self.sigma1, self.sigma2, self.epsilon, self.dim)

    def log_density(self, r) -> np.ndarray:
        """``log p(r)`` of eq. (35) (density of the ``dim``-dimensional residual)."""
        a, b = self._log_components(self._r2(r))
        return np.logaddexp(a, b)

    def energy(self, r) -> np.ndarray:
        """Per-point constraint energy ``-log p(r)``."""
        return -self.log_density(r)

    def responsibilities(self, r) -> np.ndarray:
        """Inlier posterior ``w = P(inlier | r)`` (the E-step)."""
        r2 = self._r2(r)
        s1, s2 = self.sigma1, self.sigma2
        # the outlier log-odds b - a in one pass (one logarithm of sigma2 / sigma1, not two)
        with np.errstate(divide="ignore"):
            odds = (-0.5 * r2 * (1.0 / (s2 * s2) - 1.0 / (s1 * s1)) - self.dim * np.log(s2 / s1)
                    + (np.log(self.epsilon) - np.log1p(-self.epsilon)))
        return _inlier_posterior(0.0, odds)

    def stiffness(self, r, responsibilities=None) -> np.ndarray:
        """EM / IRLS spring stiffness ``w / sigma1^2 + (1 - w) / sigma2^2``.

        ``responsibilities``: ``w`` if already computed for these ``r``.
        """
        w = self.responsibilities(r) if responsibilities is None else responsibilities
        return w / self.sigma1**2 + (1.0 - w) / self.sigma2**2

    def majorizer(self, r0) -> tuple[np.ndarray, np.ndarray]:
        """Quadratic upper bound touching the energy at ``r0``.

        Returns ``(k, c)`` with ``energy(r) <= 1/2 k r^2 + c`` for every ``r`` and equality at
        ``r = r0`` (see the module notes).
        """
        r0 = np.asarray(r0, dtype=np.float64)
        k = self.stiffness(r0)
        return k, self.energy(r0) - 0.5 * k * r0 * r0

    def with_sigma1(self, sigma1) -> "ContaminatedGaussian":
        """The same model with another inlier sigma (e.g. a rescaled one)."""
        return ContaminatedGaussian(sigma1, self.sigma2, self.epsilon, self.dim)

    @classmethod
    def auto(cls, residuals, sigma=None, *, extent=None, dim: int = 1) -> "ContaminatedGaussian":
        """A model fitted to residuals with the defaults of :func:`estimate_parameters`.

        Needs no tuning: ``sigma1`` from ``sigma`` (or the MAD of the residuals) times an EM
        scale, ``epsilon`` from 0.05 by EM, ``sigma2`` by EM within ``[10 sigma1, extent]``.
        """
        return estimate_parameters(residuals, sigma, dim=dim, extent=extent).model


# --------------------------------------------------------------------------------------------
# parameter estimation


@dataclass
class ParameterEstimate:
    """Result of :func:`estimate_parameters`.

    Attributes
    ----------
    model : ContaminatedGaussian
        The fitted model (``sigma1 = scale * sigma``).
    scale : float
        Factor on the given per-point sigmas (or the robust scale when none were given).
    log_likelihood : list of float
        ``sum_i log p(r_i)`` after every EM iteration (non-decreasing).
    iterations : int
    converged : bool
    """

    model: ContaminatedGaussian
    scale: float
    log_likelihood: list = field(default_factory=list)
    iterations: int = 0
    converged: bool = False


#: Medians of the chi distribution with 1, 2, 3 degrees of freedom, ``sqrt(2 gammaincinv(dim / 2,
#: 1 / 2))`` (tested against scipy): a table, because importing ``scipy.special`` costs 0.1 s,
#: which a lazy import would charge to a filter's first frame.
CHI_MEDIAN = {1: 0.6744897501960817, 2: 1.1774100225154747, 3: 1.5381722544550522}


def _bounds(b, name):
    try:
        lo, hi = (float(v) for v in b)
    except (TypeError, ValueError):
        raise InputError(f"{name}: expected a (low, high) pair, got {b!r}") from None
    if not (0 <= lo <= hi) or not np.isfinite(hi):
        raise InputError(f"{name}: expected 0 <= low <= high < inf, got {b!r}")
    return lo, hi


def estimate_parameters(
    residuals,
    sigma=None,
    *,
    dim: int = 1,
    epsilon: float = 0.05,
    sigma2=None,
    extent: float | None = None,
    fit_scale: bool = True,
    fit_epsilon: bool = True,
    scale_bounds=None,
    epsilon_bounds=(1e-3, 0.5),
    max_iterations: int = 200,
    tol: float = 1e-10,
) -> ParameterEstimate:
    """EM estimate of the contaminated-Gaussian parameters from residuals.

    The model is ``sigma1_i = scale * sigma_i`` (the given per-point shape of the noise, one
    unknown factor), outlier probability ``epsilon`` and outlier spread ``sigma2``; each EM
    iteration computes the responsibilities ``w_i`` and then the closed-form (bounded)
    maximizers ``scale^2 = sum w r^2/sigma^2 / (dim sum w)``, ``epsilon = mean(1 - w)``,
    ``sigma2^2 = sum (1-w) r^2 / (dim sum (1-w))``.  Every update is the exact maximizer of a
    unimodal function over its interval, so the log-likelihood never decreases.

    Parameters
    ----------
    residuals : (m,) float64
        Residual lengths (e.g. closest-point distances at the current surface).
    sigma : float or (m,) float64, optional
        Nominal per-point noise.  Default: one robust scale from the data,
        ``median(r) / median(chi_dim)`` (the MAD rule; 1.4826 * median |r| for ``dim = 1``).
    dim : int
        Residual degrees of freedom (see :class:`ContaminatedGaussian`).
    epsilon : float
        Initial outlier probability.
    sigma2 : float, optional
        Fix the outlier spread; by default it is estimated by EM within
        ``[max(10 median(sigma1), 2 max(sigma1)), extent]``.
    extent : float, optional
        Upper bound of ``sigma2`` (e.g. the data's bounding-box diagonal); default the largest
        residual.
    fit_scale, fit_epsilon : bool
        Whether EM updates the factor on ``sigma`` and ``epsilon`` (otherwise they stay at their
        initial values: 1 (or the MAD scale) and ``epsilon``).
    scale_bounds : (2,) float, optional
        Bounds of ``scale``.  Default ``(1, 20)`` with ``sigma`` given -- the stated noise is a
        floor: a narrower inlier core than the sensor's would reject genuine inliers -- and
        ``(0.1, 10)`` around the MAD scale without.  The upper bound lets the first iterations
        of a fit treat the misfit as noise; a fit anneals the lower bound (graduated
        non-convexity, see ``docs/measurements.md``) and freezes the estimate once the surface
        has reached the data.
    epsilon_bounds : (2,) float
        Bounds of ``epsilon``.
    max_iterations : int
    tol : float
        Stop when the log-likelihood gain per point falls below ``tol``.

    Returns
    -------
    ParameterEstimate

    Notes
    -----
    Re-estimating parameters changes the energy, so a fit that asserts monotone energy decrease
    must estimate only during its warm-up iterations and keep the model fixed afterwards.
    """
    r = np.asarray(residuals, dtype=np.float64)
    if r.ndim != 1 or r.size < 2:
        raise InputError(f"residuals: expected shape (m,) with m >= 2, got shape {r.shape}")
    if not np.isfinite(r).all():
        raise InputError("residuals: contain NaN or inf")
    if isinstance(dim, bool) or dim not in (1, 2, 3):
        raise InputError(f"dim: expected 1, 2 or 3, got {dim!r}")
    # the compiled EM sizes its log-likelihood record by max_iterations: checked here, once
    if isinstance(max_iterations, bool) or not isinstance(max_iterations, (int, np.integer)) or max_iterations < 0:
        raise InputError(f"max_iterations: expected a non-negative integer, got {max_iterations!r}")
    tol = as_positive(tol, "tol", allow_zero=True)
    r = np.abs(r)
    m = r.size
    if scale_bounds is None:
        scale_bounds = (1.0, 20.0) if sigma is not None else (0.1, 10.0)
    slo, shi = _bounds(scale_bounds, "scale_bounds")
    if slo <= 0:
        raise InputError(f"scale_bounds: the lower bound must be > 0, got {scale_bounds!r}")
    elo, ehi = _bounds(epsilon_bounds, "epsilon_bounds")
    if ehi >= 1:
        raise InputError(f"epsilon_bounds: upper bound must be < 1, got {ehi}")
    eps = float(np.clip(as_positive(epsilon, "epsilon", allow_zero=True), elo, ehi))
    cmed = CHI_MEDIAN[dim]
    if sigma is None:
        robust = float(np.median(r)) / cmed
        if not robust > 0:
            raise InputError("residuals: the median residual is zero; pass sigma explicitly")
        base = np.full(m, robust)
        scale = 1.0
    else:
        base = as_sigma(sigma, m)
        scale = float(np.clip(np.median(r / base) / cmed, slo, shi)) if fit_scale else 1.0
    if sigma2 is not None:
        s2_fixed = as_positive(sigma2, "sigma2")
    else:
        s2_fixed = None
    upper = float(r.max()) if extent is None else as_positive(extent, "extent")

    # s1 = scale * base with scale > 0: its median and maximum follow from base's
    base_median, base_max = float(np.median(base)), float(np.max(base))
    s1 = scale * base
    if s2_fixed is None:
        lo2 = max(SIGMA2_MIN_FACTOR * scale * base_median, 2.0 * scale * base_max)
        s2 = float(np.clip(np.sqrt(np.mean(r * r) / dim), lo2, max(lo2, upper)))
    else:
        s2 = s2_fixed
    model = ContaminatedGaussian(s1, s2, eps, dim)  # validates sigma2 > sigma1 once; EM keeps it

    from .robust_kernel import em_iterations  # numba loads on first use only

    # each iteration: responsibilities, then the bounded closed-form maximizers (docstring)
    scale, eps, s2, ll, it, converged = em_iterations(
        r * r, np.ascontiguousarray(base, dtype=np.float64), float(scale), float(eps), float(s2), int(dim),
        bool(fit_scale), bool(fit_epsilon), s2_fixed is None, slo, shi, elo, ehi, float(SIGMA2_MIN_FACTOR),
        base_median, base_max, upper, int(max_iterations), float(tol))
    ll = [float(v) for v in ll]
    if it:
        model = ContaminatedGaussian(scale * base, s2, eps, dim)
    return ParameterEstimate(model, scale, ll, it, converged)


# --------------------------------------------------------------------------------------------
# measurements on a mesh


@dataclass
class RobustStats:
    """Per-point statistics of :func:`robust_terms` at the linearization surface.

    Attributes
    ----------
    residuals : (m,) float64
        Residual lengths at the attachments.
    responsibilities : (m,) float64
        Inlier probabilities ``w_i``.
    stiffness : (m,) float64
        Spring stiffnesses ``w/sigma1^2 + (1-w)/sigma2^2`` (the Measurement's ``R^-1``).
    energies : (m,) float64
        True per-point energies ``-log p(r_i)``.
    energy : float
        Their sum: the true data energy at this surface.
    constant : float
        ``energy - measurement.energy()``: ``measurement.energy(delta) + constant`` is the
        majorizer of the true data energy (equal at ``delta = 0``).
    """

    residuals: np.ndarray
    responsibilities: np.ndarray
    stiffness: np.ndarray
    energies: np.ndarray
    energy: float
    constant: float


def robust_terms(
    mesh: TriMesh, points, model: ContaminatedGaussian, att: Attachment | None = None, N=None, *, kind: str = "spring"
) -> tuple[Measurement, RobustStats]:
    """Contaminated-Gaussian springs in the normal-offset parameterization (EM / IRLS step).

    Parameters
    ----------
    mesh : TriMesh
        Linearization surface.
    points : (m, 3) float64
        Data (float32 is converted).
    model : ContaminatedGaussian
        Sensor model (per-point sigmas must have length ``m``).
    att : Attachment, optional
        Attachments (default: closest surface points).
    N : (n, 3) float64, optional
        Offset directions (default: the mesh's vertex normals).
    kind : {'spring', 'point-to-plane'}
        ``'spring'``: 3 rows per point, fixed attachment (an upper bound of the closest-point
        distance: with it the iteration is majorize-minimize and the true energy decreases
        monotonically).  ``'point-to-plane'``: 1 row per point (no such guarantee).

    Returns
    -------
    Measurement
        Rows of :func:`surfkf.measurements.spring_terms` (or point-to-plane) with ``R^-1`` the
        EM stiffnesses.
    RobustStats
        Responsibilities and the true energy; ``stats.energy`` replaces ``measurement.energy()``
        in the fit's objective.
    """
    if not isinstance(model, ContaminatedGaussian):
        raise InputError(f"model: expected a ContaminatedGaussian, got {type(model).__name__}")
    if kind not in ("spring", "point-to-plane"):
        raise InputError(f"kind: expected 'spring' or 'point-to-plane', got {kind!r}")
    P = as_points(points, "points")
    if att is None:
        att = mesh.closest_points(P)
    elif len(att) != P.shape[0]:
        raise InputError(f"attachment: expected {P.shape[0]} rows, got {len(att)}")
    diff = P - att.points
    if kind == "spring":
        r = np.linalg.norm(diff, axis=1)
    else:
        r = np.abs(np.einsum("mj,mj->m", att.normals, diff))
    w = model.responsibilities(r)
    k = w / model.sigma1**2 + (1.0 - w) / model.sigma2**2
    make = spring_terms if kind == "spring" else point_to_plane_terms
    meas = make(mesh, P, 1.0 / np.sqrt(k), att, N)
    e = model.energy(r)
    E = float(e.sum())
    return meas, RobustStats(r, w, k, e, E, E - meas.energy())


def robust_energy(mesh: TriMesh, points, model: ContaminatedGaussian) -> float:
    """True data energy ``sum_i -log p(dist(d_i, surface))`` (eq. 35) at a surface.

    Uses the closest-point distances, i.e. the energy the MM iteration of :func:`robust_terms`
    with ``kind='spring'`` decreases monotonically.
    """
    if not isinstance(model, ContaminatedGaussian):
        raise InputError(f"model: expected a ContaminatedGaussian, got {type(model).__name__}")
    return float(model.energy(mesh.distances(points)).sum())


# --------------------------------------------------------------------------------------------
# per-point noise models


def range_sigma(points, origin, sigma0, ref_range: float = 1.0, power: float = 2.0) -> np.ndarray:
    """Noise growing with range: ``sigma_i = sigma0 * (|d_i - origin| / ref_range) ** power``.

    Parameters
    ----------
    points : (m, 3) float64
        Measured points.
    origin : (3,) or (m, 3) float64
        Sensor centre(s) (one per point for merged scans).
    sigma0 : float or (m,) float64
        Standard deviation at ``ref_range``.
    ref_range : float
        Range (metres) at which ``sigma = sigma0``.
    power : float
        2 for triangulation sensors (stereo, structured light, laser triangulation: depth error
        ``~ z^2 / (f * baseline)``), 1 for errors proportional to range, 0 for constant noise.

    Returns
    -------
    sigma : (m,) float64
    """
    P = as_points(points, "points")
    o = np.asarray(origin, dtype=np.float64)
    if o.shape not in ((3,), P.shape) or not np.isfinite(o).all():
        raise InputError(f"origin: expected shape (3,) or {P.shape} of finite values, got {o.shape}")
    s0 = as_sigma(sigma0, P.shape[0], "sigma0")
    ref = as_positive(ref_range, "ref_range")
    pw = float(power)
    if not np.isfinite(pw) or pw < 0:
        raise InputError(f"power: expected a finite non-negative number, got {power!r}")
    rng_m = np.linalg.norm(P - o, axis=1)
    if P.shape[0] and rng_m.min() <= 0:
        raise InputError("points: a point coincides with the sensor origin (range 0)")
    return s0 * (rng_m / ref) ** pw


def incidence_sigma(normals, view_dirs, sigma0, max_factor: float = 10.0) -> np.ndarray:
    """Noise growing at grazing incidence: ``sigma_i = sigma0 / max(|cos theta_i|, 1/max_factor)``.

    Parameters
    ----------
    normals : (m, 3) float64
        Surface normals at the points (any length; normalized here).
    view_dirs : (m, 3) float64
        Ray directions (sensor to point, or the reverse: only ``|cos|`` enters).
    sigma0 : float or (m,) float64
        Standard deviation at normal incidence (e.g. the output of :func:`range_sigma`).
    max_factor : float
        Largest amplification (``>= 1``), reached at ``theta >= arccos(1/max_factor)``; the same
        clip as ``min_cos = 1/max_factor`` in :func:`surfkf.simulate.scan_depth`.

    Returns
    -------
    sigma : (m,) float64
    """
    n = as_points(normals, "normals")
    v = as_points(view_dirs, "view_dirs")
    if v.shape != n.shape:
        raise InputError(f"view_dirs: expected shape {n.shape}, got {v.shape}")
    s0 = as_sigma(sigma0, n.shape[0], "sigma0")
    f = as_positive(max_factor, "max_factor")
    if f < 1:
        raise InputError(f"max_factor: expected >= 1, got {f}")
    ln, lv = np.linalg.norm(n, axis=1), np.linalg.norm(v, axis=1)
    if n.shape[0] and (ln.min() == 0 or lv.min() == 0):
        raise InputError("normals/view_dirs: zero-length vectors")
    cos = np.abs(np.einsum("ij,ij->i", n, v)) / (ln * lv)
    return s0 / np.maximum(cos, 1.0 / f)
