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
``cos(theta)`` (:func:`incidence_exponent`, maximum likelihood).  Cosines are clipped at
:data:`COS_CLIP` (72.5 degrees): beyond it the crossing of a ray moves along the surface by
``tan(theta)`` times any offset, and the linearization with fixed barycentric attachments
(eq. 31) is no longer a small correction.
"""

from __future__ import annotations

import numpy as np

from .errors import InputError

__all__ = ["COS_CLIP", "EXPONENT_BOUNDS", "incidence_cosines", "incidence_exponent", "normal_noise_factor"]

#: Smallest ``|cos(theta)|`` used in the noise model (72.5 degrees from the normal).
COS_CLIP = 0.3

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


def incidence_exponent(residuals, sigma, cos, weights=None, bounds=EXPONENT_BOUNDS) -> float:
    """Maximum-likelihood ``p`` of the along-ray noise ``sigma_i a cos_i^-p``.

    The along-ray residuals ``e_i`` are modelled as ``N(0, (a sigma_i cos_i^-p)^2)`` with an
    unknown common scale ``a``; profiling ``a`` out leaves

        NLL(p) = W log( sum_i w_i (e_i / sigma_i)^2 cos_i^(2p) / W ) - 2 p sum_i w_i log cos_i

    (``W = sum w_i``), minimized over ``bounds``.

    Parameters
    ----------
    residuals : (m,) float64
        Along-ray residuals (signed or not).
    sigma : float or (m,) float64
        Stated along-ray noise of each return (positive).
    cos : (m,) float64
        Clipped incidence cosines (:func:`incidence_cosines`).
    weights : (m,) float64, optional
        Inlier probabilities (default 1): outliers say nothing about the noise.
    bounds : (float, float)

    Returns
    -------
    p : float
        ``bounds[0]`` when the cosines do not vary (nothing to learn).
    """
    from scipy.optimize import minimize_scalar

    e = np.asarray(residuals, dtype=np.float64).ravel()
    c = np.asarray(cos, dtype=np.float64).ravel()
    s = np.broadcast_to(np.asarray(sigma, dtype=np.float64), e.shape)
    w = np.ones_like(e) if weights is None else np.asarray(weights, dtype=np.float64).ravel()
    if c.shape != e.shape or w.shape != e.shape:
        raise InputError(f"residuals, cos, weights: expected equal shapes, got {e.shape}, {c.shape}, {w.shape}")
    lo, hi = (float(b) for b in bounds)
    if not lo < hi:
        raise InputError(f"bounds: expected (low, high) with low < high, got {bounds!r}")
    ok = np.isfinite(e) & np.isfinite(c) & (c > 0) & (c <= 1) & np.isfinite(s) & (s > 0) & (w > 0)
    e, c, s, w = e[ok], c[ok], s[ok], w[ok]
    logc = np.log(c)
    W = float(w.sum())
    if e.size < 2 or W <= 0 or np.ptp(logc) < 1e-6:
        return lo
    z2 = w * (e / s) ** 2
    if not (z2 > 0).any():
        return lo
    wlogc = float(w @ logc)

    def nll(p):
        return W * np.log(float(z2 @ np.exp(2.0 * p * logc)) / W) - 2.0 * p * wlogc

    return float(minimize_scalar(nll, bounds=(lo, hi), method="bounded", options=dict(xatol=1e-3)).x)


def normal_noise_factor(cos, p: float) -> np.ndarray:
    """``cos^(1 - p)``: a return's noise along the normal over its stated along-ray ``sigma``."""
    return np.asarray(cos, dtype=np.float64) ** (1.0 - float(p))
