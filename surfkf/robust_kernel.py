"""Compiled EM iterations of :func:`surfkf.robust.estimate_parameters` (eq. 35).

The same iteration as the numpy form it replaced, one pass over the residuals per E- and
M-step instead of ~15 whole-array operations: on the fuser's 2,048 residuals a call took
0.47 ms in numpy, most of it per-operation overhead, paid on every frame.  Sums run in
order (numpy sums pairwise), so the estimates agree with the numpy form to rounding
(``tests/test_robust.py`` checks them against it).
"""

from __future__ import annotations

import math

import numpy as np

from .jit import compiled


@compiled
def _log_likelihood(q, r2, log_base, scale, s2, eps, dim, w):
    """``sum_i log p(r_i)`` at ``(scale, s2, eps)``; the inlier posteriors into ``w``.

    With ``a = log (1 - eps) phi(r; scale base)`` and ``b = log eps phi(r; s2)`` (eq. 35),
    ``log p = logaddexp(a, b)`` and ``w = 1 / (1 + exp(b - a))`` share one exponential.
    ``q = r^2 / base^2``.
    """
    half = 0.5 * dim * math.log(2.0 * math.pi)
    c_in = math.log1p(-eps) - dim * math.log(scale) - half
    c_out = (np.log(eps) if eps > 0.0 else -np.inf) - dim * math.log(s2) - half
    inv1 = 0.5 / (scale * scale)
    inv2 = 0.5 / (s2 * s2)
    total = 0.0
    for i in range(q.size):
        a = c_in - dim * log_base[i] - inv1 * q[i]
        b = c_out - inv2 * r2[i]
        d = b - a
        if d <= 0.0:  # exp of the smaller term only: no overflow
            e = math.exp(d)
            w[i] = 1.0 / (1.0 + e)
            total += a + math.log1p(e)
        elif d > 0.0:
            e = math.exp(-d)
            w[i] = e / (1.0 + e)
            total += b + math.log1p(e)
        else:  # a = b = -inf (no inlier, no outlier density): numpy's nan, logaddexp's -inf
            w[i] = np.nan
            total += a
    return total


@compiled
def em_iterations(r2, base, scale, eps, s2, dim, fit_scale, fit_epsilon, fit_s2, slo, shi, elo, ehi,
                  s2_min_factor, base_median, base_max, upper, max_iterations, tol):
    """EM on the contaminated Gaussian from its initial ``(scale, eps, s2)``.

    Parameters
    ----------
    r2 : (m,) float64
        Squared residual lengths.
    base : (m,) float64
        Per-point noise shape (``sigma1 = scale * base``).
    scale, eps, s2 : float
        Initial values (``s2`` fixed unless ``fit_s2``).
    dim : int
    fit_scale, fit_epsilon, fit_s2 : bool
    slo, shi, elo, ehi : float
        Bounds of ``scale`` and ``eps``.
    s2_min_factor, base_median, base_max, upper : float
        ``s2``'s bounds ``[max(s2_min_factor scale base_median, 2 scale base_max), max(that, upper)]``.
    max_iterations : int
    tol : float
        Stop when the log-likelihood gain falls below ``tol m``.

    Returns
    -------
    scale, eps, s2 : float
    ll : (iterations + 1,) float64
        The log-likelihood before the first and after every iteration.
    iterations : int
    converged : bool
    """
    m = r2.size
    q = np.empty(m)
    log_base = np.empty(m)
    for i in range(m):
        q[i] = r2[i] / (base[i] * base[i])
        log_base[i] = math.log(base[i])
    w = np.empty(m)
    ll = np.empty(max_iterations + 1)
    ll[0] = _log_likelihood(q, r2, log_base, scale, s2, eps, dim, w)
    it = 0
    converged = False
    for it in range(1, max_iterations + 1):
        # M-step from the responsibilities w of the current parameters (the E-step)
        sw = 0.0
        swq = 0.0  # sum w r^2 / base^2
        sor = 0.0  # sum (1 - w) r^2
        for i in range(m):
            sw += w[i]
            swq += w[i] * q[i]
            sor += (1.0 - w[i]) * r2[i]
        # the closed-form bounded maximizers
        if fit_scale and sw > 0:
            scale = min(max(math.sqrt(swq / (dim * sw)), slo), shi)
        if fit_epsilon:
            eps = min(max(1.0 - sw / m, elo), ehi)
        if fit_s2 and m - sw > 0:
            lo = max(s2_min_factor * scale * base_median, 2.0 * scale * base_max)
            s2 = min(max(math.sqrt(sor / (dim * (m - sw))), lo), max(lo, upper))
        ll[it] = _log_likelihood(q, r2, log_base, scale, s2, eps, dim, w)
        if ll[it] - ll[it - 1] < tol * m:
            converged = True
            break
    return scale, eps, s2, ll[: it + 1].copy(), it, converged
