"""Choosing the smoothing length from the data: Stein's unbiased risk estimate (Mallows' C_p).

The prior weight ``lam = rho ell^(2q)`` (:func:`surfkf.prior.smoothness_weight`) balances the
prior against the data at the smoothing length ``ell``.  A length fixed by the point density
cannot be right everywhere: the statistically best length of a smoothing spline shrinks only as
about ``rho^(-1/(2q+2))`` (bias ``~ ell^(2q)`` against variance ``~ 1 / (rho ell^2)``), much more
slowly than the point spacing, and it depends on the object (thin rims want less smoothing than
a smooth blob).  So the fit measures it.

For the linearized problem at the current surface (eqs. 12, 31: ``A(lam) delta = b(lam)`` with
``A = lam A_p1 + A_d``, ``b = lam b_p1 + b_d``, ``A_d = H^T R^-1 H``, ``b_d = H^T R^-1 r``), the
MAP step ``delta(lam)`` is a linear smoother of the data, and

    SURE(lam) = RSS(delta(lam)) + 2 s^2 gamma(lam)          (relative to RSS(0))
    RSS(delta) - RSS(0) = -2 delta^T b_d + delta^T A_d delta
    gamma(lam) = tr(A(lam)^-1 A_d)

is an unbiased estimate of the expected squared error of the fitted data (plus a constant) when
the whitened noise has variance ``s^2`` (Stein 1981; Mallows' C_p).  ``gamma`` is the number of
parameters the data determine (Section 3, MacKay's ``gamma``); it is estimated by Hutchinson's
trace estimator with probes ``y = H^T R^-1/2 z`` (covariance ``A_d``), the same probes for every
length so that the differences are much more precise than each trace.  ``s^2`` is estimated from
the normal residuals (:func:`surfkf.calibration.noise_scale`): the sensor model's stated noise is
not the truth (the benchmark scans' whitened residuals have ``s^2`` of 0.3-0.5), and without it
the penalty is off by that factor (measured: it then chose too long a length on a thin slab).

The lengths form a geometric grid (ratio :data:`RATIO`) around the starting one, searched
downhill from it, at most :data:`MAX_STEPS` steps either way; each costs one sparse
factorization of ``A(lam)`` and the probe solves.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from .errors import InputError

__all__ = ["SmoothingChoice", "select_smoothing", "rademacher", "RATIO", "MAX_STEPS", "N_PROBES"]

#: Ratio of neighbouring candidate smoothing lengths.
RATIO = float(np.sqrt(2.0))
#: At most this many grid steps from the starting length, either way (factors 2^-1.5 .. 2^1.5).
MAX_STEPS = 3
#: Hutchinson probes for ``gamma`` (common to all lengths).
N_PROBES = 16


@dataclass
class SmoothingChoice:
    """Result of :func:`select_smoothing`.

    Attributes
    ----------
    factor : float
        Chosen smoothing length over the starting one (1.0: keep it).
    lam : float
        Prior weight at the chosen length (``lam0 factor^(2q)``).
    factors : (k,) float64
        Factors evaluated, ascending.
    risk : (k,) float64
        ``SURE`` at each, relative to the unmoved surface (whitened units).
    gamma : (k,) float64
        Estimated ``tr(A^-1 A_d)`` at each.
    noise_scale : float
        ``s``: estimated whitened noise level used in the penalty.
    """

    factor: float
    lam: float
    factors: np.ndarray
    risk: np.ndarray
    gamma: np.ndarray
    noise_scale: float


def _sure(fac, A_p1, b_p1, A_d, b_d, lam, Y):
    """``(dRSS, gamma)`` at weight ``lam`` from the factor of ``A(lam)``."""
    delta = fac.solve(lam * b_p1 + b_d)
    drss = -2.0 * float(delta @ b_d) + float(delta @ (A_d @ delta))
    gamma = float(np.mean(np.einsum("ij,ij->j", fac.solve(Y), Y)))
    return drss, gamma


def rademacher(shape, rng) -> np.ndarray:
    """``+-1`` entries, float64 (from random bytes: a third of the cost of integer draws)."""
    shape = tuple(int(k) for k in shape)
    count = int(np.prod(shape))
    bits = np.unpackbits(rng.integers(0, 256, size=(count + 7) // 8, dtype=np.uint8))[:count]
    return (bits.astype(np.float64) * 2.0 - 1.0).reshape(shape)


def select_smoothing(A_p1, b_p1, A_d, b_d, H, Rinv, lam0: float, order: int, residuals, sigma, *, floor=None,
                     rng=0, n_probes: int = N_PROBES, max_steps: int = MAX_STEPS) -> SmoothingChoice:
    """Smoothing length minimizing Stein's unbiased risk estimate (see module docs).

    Parameters
    ----------
    A_p1 : (n, n) sparse
        Prior Hessian at unit weight (:func:`surfkf.prior.offset_prior` with ``lam = 1``).
    b_p1 : (n,) float64
        Prior force at unit weight.
    A_d : (n, n) sparse
        Data Hessian ``H^T R^-1 H``; ``b_d : (n,)`` the data force ``H^T R^-1 r``
        (:meth:`surfkf.measurements.Measurement.normal_equations`).
    H : (k, n) sparse
        Measurement Jacobian (eq. 31) of the data term, ``Rinv : (k,)`` its stiffnesses (robust
        weights included): the probes.
    lam0 : float
        Prior weight at the starting length.
    order : int
        Prior order ``q`` (1 membrane, 2 thin plate): a length factor ``f`` scales ``lam`` by
        ``f^(2q)``.
    residuals, sigma : (m,) float64
        Normal residual of every point and its noise level in the data term, for the whitened
        noise scale ``s`` (:func:`surfkf.calibration.noise_scale`).
    floor : callable, optional
        Applied to every ``A(lam)`` before it is factored (the fit's diagonal floor).
    rng : int or numpy.random.Generator
        Seed or generator of the probes.
    n_probes, max_steps : int

    Returns
    -------
    SmoothingChoice
        ``factor = 1`` if the starting system could not be factored.

    Notes
    -----
    The lengths are evaluated two at a time on two threads (SuperLU releases the GIL): the start
    and one step up, then two more steps downhill, until the minimum is inside the evaluated
    range or the grid ends.
    """
    from concurrent.futures import ThreadPoolExecutor

    from .calibration import noise_scale
    from .sampling import LDLFactor

    if not (np.isfinite(lam0) and lam0 > 0):
        raise InputError(f"lam0: expected a positive prior weight, got {lam0}")
    if order not in (1, 2):
        raise InputError(f"order: expected 1 or 2, got {order}")
    A_p1, A_d, H = sp.csr_matrix(A_p1), sp.csr_matrix(A_d), sp.csr_matrix(H)
    n = A_p1.shape[0]
    Rinv = np.asarray(Rinv, dtype=np.float64)
    if A_p1.shape != (n, n) or A_d.shape != (n, n) or H.shape[1] != n or Rinv.shape != (H.shape[0],) \
            or np.shape(b_p1) != (n,) or np.shape(b_d) != (n,):
        raise InputError(f"select_smoothing: inconsistent shapes A_p1 {A_p1.shape}, b_p1 {np.shape(b_p1)}, "
                         f"A_d {A_d.shape}, b_d {np.shape(b_d)}, H {H.shape}, Rinv {Rinv.shape}")
    if not (np.all(np.isfinite(Rinv)) and np.all(Rinv >= 0)):
        raise InputError("Rinv: expected finite stiffnesses >= 0")
    if not (np.all(np.isfinite(b_p1)) and np.all(np.isfinite(b_d))):
        raise InputError("b_p1, b_d: expected finite forces")
    if np.ndim(sigma) != 0 and np.shape(sigma) != np.shape(residuals):
        raise InputError(f"sigma: expected a scalar or the shape of residuals {np.shape(residuals)}, "
                         f"got {np.shape(sigma)}")
    for name, value, least in (("n_probes", n_probes, 1), ("max_steps", max_steps, 0)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < least:
            raise InputError(f"{name}: expected an integer >= {least}, got {value!r}")
    rng = np.random.default_rng(rng)
    # Rademacher probes in the measurement space: y = H^T R^-1/2 z has covariance A_d.
    Y = np.asarray(H.T @ (np.sqrt(Rinv)[:, None] * rademacher((H.shape[0], n_probes), rng)))
    floor = floor if floor is not None else (lambda A: A)
    table = {}

    def evaluate(step: int):
        lam = lam0 * RATIO ** (2 * order * step)
        try:
            fac = LDLFactor(floor((lam * A_p1 + A_d).tocsr()))
        except InputError:
            return None
        return _sure(fac, A_p1, b_p1, A_d, b_d, lam, Y)

    def run(pool, steps):
        steps = [k for k in steps if abs(k) <= max_steps and k not in table]
        for k, v in zip(steps, pool.map(evaluate, steps)):
            table[k] = v

    with ThreadPoolExecutor(max_workers=2) as pool:
        run(pool, [0, 1] if max_steps >= 1 else [0])
        if table[0] is None:
            return SmoothingChoice(1.0, float(lam0), np.ones(1), np.zeros(1), np.zeros(1), float("nan"))
        s = noise_scale(residuals, sigma, min(table[0][1], 0.5 * np.size(residuals)))

        def risk(step):
            v = table.get(step)
            return np.inf if v is None else v[0] + 2.0 * s * s * v[1]

        direction = 1 if max_steps >= 1 and risk(1) < risk(0) else -1
        edge = 1 if direction == 1 else 0  # the last step evaluated in the downhill direction
        # still downhill at the edge (a length that could not be factored ends the search)
        while abs(edge) < max_steps and np.isfinite(risk(edge)) and risk(edge) <= risk(edge - direction):
            run(pool, [edge + direction, edge + 2 * direction])
            edge = direction * min(abs(edge) + 2, max_steps)
    steps = sorted(k for k, v in table.items() if v is not None)
    best = min(steps, key=risk)
    return SmoothingChoice(
        factor=float(RATIO**best), lam=float(lam0 * RATIO ** (2 * order * best)),
        factors=np.array([RATIO**k for k in steps]), risk=np.array([risk(k) for k in steps]),
        gamma=np.array([table[k][1] for k in steps]), noise_scale=float(s),
    )
