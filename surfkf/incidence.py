"""How a range sensor's noise reaches the surface: the incidence angle of its rays.

A range sensor errs along its rays.  A return whose ray meets the surface at incidence ``theta``
(angle between the ray and the surface normal) with along-ray error ``e`` is off the surface by
``e cos(theta)`` along the normal, the only direction in which a surface can be wrong (the
fit's unknowns are normal offsets, eqs. 30-31).  So the noise of a measurement *of the
surface* is

    sigma_n = sigma_ray(theta) cos(theta),       sigma_ray(theta) = sigma cos(theta)^-p,

where ``p`` says how the along-ray noise itself grows at grazing incidence: ``p = 0`` for a
sensor whose range noise does not depend on the angle (time of flight, the simulator's
``'constant'`` model), ``p = 1`` for one whose normal-direction noise is constant (the
simulator's ``'incidence'`` model, ``sigma / cos``), larger for spots smeared along the surface.
The spring stiffness of the measurement is ``1 / sigma_n^2`` (eq. 10: weights from the sensor's
statistics): with ``p = 0`` a grazing return locates the surface *better* than a head-on one.

``p`` is a property of the sensor that the data reveal: the along-ray residuals' spread against
``cos(theta)`` (:func:`incidence_exponent`, maximum likelihood), measured on the returns within
:data:`FIT_COS_MIN` of head-on (72.5 degrees; the estimate uses the surface being fitted, whose
normals are least certain where the rays graze it).  The weights clip cosines at
:data:`COS_CLIP` (78.5 degrees): beyond it the crossing of a ray moves along the surface by
``tan(theta)`` (> 4.9) times any offset, and the linearization with fixed barycentric
attachments (eq. 31) is no longer a small correction.  (Measured, chamfer of the default fit at
clips 0.3 / 0.2 / 0.1: a thin slab of 146k points 0.066 / 0.062 / 0.058 mm, a torus of 147k
0.0398 / 0.0390 / 0.0406, blob9 from 3 views 0.064 / 0.059 / 0.054, the torus with noise
growing at grazing incidence 0.0535 / 0.0534 / 0.0534: 0.2 is better than 0.3 everywhere; 0.1
would trade the torus for the slab and the few views.  Before the weights, at 16 points per
vertex, the slab was 0.061 mm.)
"""

from __future__ import annotations

import numpy as np

from .errors import InputError

__all__ = ["COS_CLIP", "FIT_COS_MIN", "EXPONENT_BOUNDS", "incidence_cosines", "incidence_exponent",
           "normal_noise_factor"]

#: Smallest ``|cos(theta)|`` used in the noise model (78.5 degrees from the normal).
COS_CLIP = 0.2

#: Returns at a smaller ``|cos(theta)|`` (72.5 degrees) do not enter the estimate of ``p``.
FIT_COS_MIN = 0.3

#: Range of the along-ray noise exponent ``p`` searched by :func:`incidence_exponent`.
EXPONENT_BOUNDS = (0.0, 2.0)


def incidence_cosines(normals, rays, clip: float = COS_CLIP) -> np.ndarray:
    """``max(|n_i . u_i|, clip)``: cosine of every return's incidence angle.

    Parameters
    ----------
    normals : (m, 3) float64
        Unit surface normals where the rays meet the surface (e.g. the attached triangles').
    rays : (m, 3) float64
        Unit ray directions (either sense).
    clip : float
        Lower bound in ``(0, 1]``.

    Returns
    -------
    cos : (m,) float64 in ``[clip, 1]``
    """
    n = np.asarray(normals, dtype=np.float64)
    u = np.asarray(rays, dtype=np.float64)
    if n.ndim != 2 or n.shape[1] != 3 or u.shape != n.shape:
        raise InputError(f"normals, rays: expected two (m, 3) arrays, got {n.shape} and {u.shape}")
    if not (0.0 < float(clip) <= 1.0):
        raise InputError(f"clip: expected a value in (0, 1], got {clip!r}")
    return np.clip(np.abs(np.einsum("ij,ij->i", n, u)), float(clip), 1.0)


def incidence_exponent(residuals, sigma, cos, weights=None, bounds=EXPONENT_BOUNDS, *, reach=None,
                       max_points: int = 10_000) -> float:
    """Maximum-likelihood ``p`` of the along-ray noise ``sigma_i a cos_i^-p``.

    The along-ray residuals ``e_i`` are modelled as ``N(0, tau_i^2)``, ``tau_i = a sigma_i
    cos_i^-p``, with an unknown common scale ``a``.  Without ``reach``, profiling ``a`` out leaves

        NLL(p) = W log( sum_i w_i (e_i / sigma_i)^2 cos_i^(2p) / W ) - 2 p sum_i w_i log cos_i

    (``W = sum w_i``), convex in ``p``.  With ``reach`` a residual is seen only if
    ``|e_i| <= reach`` (a ray that crosses the surface farther away is no crossing,
    :meth:`surfkf.surface.TriMesh.ray_points`): each density is divided by
    ``P(|e| <= reach) = erf(reach / (sqrt(2) tau_i))``, which matters where ``tau_i`` approaches
    ``reach`` -- the grazing returns, whose loss alone would make ``p`` come out low -- and
    ``(log a, p)`` are found together (L-BFGS-B, analytic gradient).

    Parameters
    ----------
    residuals : (m,) float64
        Along-ray residuals (signed or not).
    sigma : float or (m,) float64
        Stated along-ray noise of each return.
    cos : (m,) float64
        Incidence cosines in ``(0, 1]``.  Clipped cosines (:func:`incidence_cosines`) would
        describe grazing returns by the clip's noise: pass the unclipped ones.
    weights : (m,) float64, optional
        Inlier probabilities in ``[0, 1]`` (default 1): outliers say nothing about the noise.
    bounds : (float, float)
    reach : float, optional
        Largest ``|e|`` a residual can have (metres).
    max_points : int
        With ``reach``, at most this many residuals enter the joint fit (chosen by a hash of
        their values, so the estimate does not depend on their order); without, all do.

    Returns
    -------
    p : float
        ``nan`` when the data cannot tell (fewer than 16 usable residuals, one cosine for all,
        no residual above zero; with ``reach``, a spread not well inside it, or a search that
        did not converge): then nothing is known about the sensor's law.
    """
    from scipy.optimize import minimize, minimize_scalar

    if isinstance(max_points, bool) or not isinstance(max_points, (int, np.integer)) or max_points < 16:
        raise InputError(f"max_points: expected an integer >= 16, got {max_points!r}")
    e = np.asarray(residuals, dtype=np.float64).ravel()
    c = np.asarray(cos, dtype=np.float64).ravel()
    if np.ndim(sigma) not in (0, 1) or (np.ndim(sigma) == 1 and np.shape(sigma) != e.shape):
        raise InputError(f"sigma: expected a scalar or shape {e.shape}, got shape {np.shape(sigma)}")
    s = np.broadcast_to(np.asarray(sigma, dtype=np.float64), e.shape)
    w = np.ones_like(e) if weights is None else np.asarray(weights, dtype=np.float64).ravel()
    if c.shape != e.shape or w.shape != e.shape:
        raise InputError(f"residuals, cos, weights: expected equal shapes, got {e.shape}, {c.shape}, {w.shape}")
    if not (np.all(np.isfinite(w)) and np.all((w >= 0) & (w <= 1))):
        raise InputError("weights: expected probabilities in [0, 1]")
    lo, hi = (float(b) for b in bounds)
    if not lo < hi:
        raise InputError(f"bounds: expected (low, high) with low < high, got {bounds!r}")
    if reach is not None and not (np.isfinite(reach) and reach > 0):
        raise InputError(f"reach: expected a positive distance, got {reach!r}")
    # rows that carry information; others (non-finite, sigma <= 0, weight 0) are left out
    ok = np.isfinite(e) & np.isfinite(c) & (c > 0) & (c <= 1) & np.isfinite(s) & (s > 0) & (w > 0)
    if reach is not None:
        ok &= np.abs(e) <= reach
    idx = np.flatnonzero(ok)
    e, c, s, w = e[idx], c[idx], s[idx], w[idx]
    logc = np.log(c) if c.size else c
    W = float(w.sum())
    z2 = w * (e / s) ** 2
    if e.size < 16 or W <= 0 or np.ptp(logc) < 1e-6 or not (z2 > 0).any():
        return float("nan")
    wlogc = float(w @ logc)

    def profiled(p):
        return W * np.log(float(z2 @ np.exp(2.0 * p * logc)) / W) - 2.0 * p * wlogc

    p0 = float(minimize_scalar(profiled, bounds=(lo, hi), method="bounded", options=dict(xatol=1e-3)).x)
    if reach is None:
        return p0
    loga0 = 0.5 * np.log(float(z2 @ np.exp(2.0 * p0 * logc)) / W)
    if e.size > max_points:  # the estimate of two numbers: a subsample is enough
        keep = _value_order(e, logc)[: int(max_points)]
        e, s, w, logc = e[keep], s[keep], w[keep], logc[keep]
    data = (e, np.log(s), logc, w, float(reach))
    with np.errstate(under="ignore"):
        res = minimize(_truncated_nll, np.array([loga0, p0]), args=data, jac=True, method="L-BFGS-B",
                       bounds=[(loga0 - 10.0, loga0 + 10.0), (lo, hi)], options=dict(maxiter=100))
    loga, p = (float(v) for v in res.x)
    # Where the spread is not well inside the reach the truncated likelihood is flat in p (a
    # uniform smear over the reach fits any law): nothing can be told then.
    tau = np.exp(loga + data[1] - p * logc)
    if not res.success or float(np.median(reach / tau)) < 1.0:
        return float("nan")
    return p


def _value_order(*columns) -> np.ndarray:
    """Indices sorted by :func:`surfkf.fit.value_hash` of each row's values: a subsample taken from
    the front depends on the values only, not on their order or input precision."""
    from .fit import value_hash

    return np.argsort(value_hash(np.column_stack(columns)), kind="stable")


def _truncated_nll(theta, e, log_sigma, logc, w, reach):
    """``(NLL, gradient)`` of ``(log a, p)`` for residuals seen only within ``reach``.

    ``sum_i w_i [log tau_i + z_i^2 / 2 + log erf(u_i / sqrt 2)]`` with ``tau_i = a sigma_i
    cos_i^-p``, ``z_i = e_i / tau_i``, ``u_i = reach / tau_i``; each term's derivative in
    ``log tau`` is ``1 - z^2 - u T'(u)``, ``T(u) = log erf(u / sqrt 2)``.
    """
    from scipy.special import erf

    loga, p = theta
    logt = loga + log_sigma - p * logc
    t = np.exp(logt)
    z = e / t
    u = reach / t
    ef = erf(u / np.sqrt(2.0))  # >= 8e-13 for the u >= 1e-12 that finite tau allows
    f = float(w @ (logt + 0.5 * z * z + np.log(ef)))
    g = w * (1.0 - z * z - u * np.sqrt(2.0 / np.pi) * np.exp(-0.5 * u * u) / ef)
    return f, np.array([float(g.sum()), -float(g @ logc)])


def normal_noise_factor(cos, p: float) -> np.ndarray:
    """``cos^(1 - p)``: a return's noise along the normal over its stated along-ray ``sigma``.

    Parameters
    ----------
    cos : (m,) float64
        Incidence cosines in ``(0, 1]`` (clipped, :func:`incidence_cosines`).
    p : float
        Along-ray noise exponent (:func:`incidence_exponent`).

    Returns
    -------
    (m,) float64
    """
    c = np.asarray(cos, dtype=np.float64)
    if not (np.all(np.isfinite(c)) and np.all((c > 0) & (c <= 1))):
        raise InputError("cos: expected cosines in (0, 1]")
    if not np.isfinite(p):
        raise InputError(f"p: expected a finite exponent, got {p!r}")
    return c ** (1.0 - float(p))
