"""Physically-based Kalman filter in information form (sec. 4, eqs. 25-29, Appendix D).

The information (inverse covariance) of the estimate is split as in eq. (28),

    S = K_s + S',

a time-invariant prior stiffness ``K_s`` (sparse) plus a time-varying part ``S'`` that the
Riccati equation (27) updates.  Each frame:

* ``predict(dt)`` moves the mean with the system model (:class:`surfkf.dynamics.LagrangianDynamics`,
  ``Phi = I`` for a static scene) and lets ``S'`` lose information to the process noise;
* ``update(H, Rinv, d)`` solves ``(K_s + S'_- + H^T R^-1 H) du = H^T R^-1 (d - H u_-)`` (eqs. 26,
  29, the gain is never formed) with multigrid, and adds the data information to ``S'``.

Three representations of ``S'`` (``information=``):

``'dense'``
    The exact discrete Kalman filter, ``S`` dense ``(N, N)``: predict is
    ``S <- (Phi S^-1 Phi^T + Q_d)^-1`` evaluated as ``A = Phi^-T S Phi^-1``,
    ``S <- (I + A Q_d)^-1 A``.  Small problems and reference runs only.
``'sparse'``
    ``S'`` a sparse matrix; the update adds ``H^T R^-1 H`` exactly.  Exact (equal to the batch MAP
    of all frames) for a static scene without process noise.  With dynamics the transport term of
    eq. (27) is dropped and process noise uses the congruence ``W S' W``,
    ``W = diag(1 / sqrt(1 + q_d s'_ii))``, which applies the diagonal rule below to the diagonal
    and keeps correlation coefficients and the sparsity pattern.
``'diagonal'``
    The paper's approximation: ``S'`` diagonal, off-diagonal terms ignored (after eq. 28).  The
    update adds the *row sums* of ``|H^T R^-1 H|`` (``data_information='rowsum'``, default) or its
    diagonal (``'diagonal'``); process noise uses ``s' <- s' / (1 + q_d s')``.

Design decisions (measured in ``docs/kalman.md``):

* **Process noise, diagonal rule.** ``s' / (1 + q_d s')`` is exactly ``(1/s' + q_d)^-1`` -- the
  information form of ``P + Q`` for a diagonal ``P`` -- and the exact solution over ``dt`` of the
  diagonal of eq. (27) ``ds'/dt = -q s'^2`` without the ``F`` term.
* **The transport term ``-S'F - F^T S'`` is dropped** in ``'sparse'``/``'diagonal'`` modes (the
  mean still moves with ``F``).  For ``F = -C^-1 K_F`` its diagonal ``2 s'_i (K_F)_ii / c_i`` is
  positive: the exact filter gains certainty in the *rough* modes that the elastic forces damp
  toward the rest shape, but gains nothing in the rigid (null-space) modes.  A diagonal cannot
  say "rough modes only": keeping the term inflates every node's information, making the filter
  overconfident about rigid motion, so the surface stops following translating data.  Dropping
  it loses only information the prior smoothness already supplies.
* **Lumped data information.** For barycentric (row-stochastic) ``H`` the row sums of
  ``H^T R^-1 H`` keep exactly the information about the mean and about every locally constant
  field (``1^T S' 1`` is exact), and dominate ``H^T R^-1 H`` in the Loewner order, whereas its
  diagonal keeps only ``sum_j w_j^2 / sum_j w_j`` (1/3 to 1/2 for a point inside a triangle) of
  the information and makes the filter under-weight old data in the smooth modes that matter.
* **The update solve uses the exact data term** ``H^T R^-1 H`` (sparse, cheap) with the
  approximate prior ``K_s + S'_-``: the approximation then lives only in what is carried between
  frames, and a single frame is the exact MAP estimate of eq. (12) for that prior.

With a mass (state ``[v; u]``), ``'sparse'`` and ``'diagonal'`` modes track only the positions'
information: the velocity is moved by the dynamics, not corrected by measurements (the
force-driven tracking of sec. 2.4).  Use ``'dense'`` for the exact second-order filter.

References
----------
Szeliski & Terzopoulos, eqs. (11), (12), (23)-(29), Appendix D (eqs. 40-41).
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass
from numbers import Real

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp

from .dynamics import LagrangianDynamics, _as_state, _as_stiffness, _per_node
from .errors import InputError
from .solve import MapSolver, _as_scale, _on_pattern
from .validate import as_positive

__all__ = ["UpdateInfo", "InformationKalmanFilter", "memory_model", "update_solver"]

#: ``information='dense'`` refuses states larger than this (an N x N float64 array each).
DENSE_LIMIT = 6000
#: ``direct_threshold`` of the update solver (:class:`surfkf.solve.MapSolver`, ``method='auto'``):
#: it is updated every frame, and a direct solver refactorizes each time while multigrid keeps its
#: hierarchy.  Measured on 640x480 depth frames (``scripts/bench_fuse_speed.py --quick``): a
#: 2,462-vertex frame 56 ms direct, 15 ms by multigrid, at the same chamfer.
UPDATE_DIRECT_THRESHOLD = 1000

_MODES = ("dense", "sparse", "diagonal")


@dataclass
class UpdateInfo:
    """What one :meth:`InformationKalmanFilter.update` did.

    Attributes
    ----------
    n_measurements : int
        ``m``, rows of ``H`` (0 for an empty frame).
    residual_rms_before, residual_rms_after : float
        RMS over measurements of ``|d_i - H_i u|`` (row norm over the ``k`` columns) with the
        predicted and the updated mean; ``nan`` when ``m = 0``.
    iterations : int
        Krylov iterations of the mean solve (0 for direct solves and empty frames).
    seconds : float
        Wall time of the update.
    converged : bool
        Whether the mean solve reached its tolerance.
    solve_residual : float
        Final relative residual of the mean solve.
    method : str
        ``'dense'``, ``'direct'``, ``'rs'``, ``'sa'`` or ``'none'`` (empty frame).
    """

    n_measurements: int
    residual_rms_before: float
    residual_rms_after: float
    iterations: int
    seconds: float
    converged: bool = True
    solve_residual: float = 0.0
    method: str = "none"


def memory_model(K, mode="rest", *, rest_fraction=0.01):
    """Split a smoothness stiffness between the prior and the dynamics (sec. 4, Figs. 2f, 3b).

    Returns ``(K_s, K_F) = (a K, (1 - a) K)`` with ``a = max(alpha, rest_fraction)``.

    Parameters
    ----------
    K : (n, n) scipy.sparse matrix, symmetric PSD
        The model's stiffness (membrane, thin plate, or a blend).
    mode : {'rest', 'sticky'} or float in [0, 1]
        ``'sticky'`` (``alpha = 1``): all smoothness in the prior ``K_s``; with ``K_F = 0`` the mean
        never moves without data and the surface keeps what it has seen.  ``'rest'``
        (``alpha = 0``): all smoothness in the dynamics; without data the surface relaxes to its
        rest shape.  A float blends: any ``alpha < 1`` relaxes fully, with time constants scaled by
        ``1 / (1 - alpha)``, and smooths each update's increment with ``alpha K``.
    rest_fraction : float in (0, 1)
        Minimum fraction of ``K`` kept in ``K_s``.

    Returns
    -------
    K_s, K_F : (n, n) scipy.sparse.csr_matrix

    Notes
    -----
    Why ``K_s`` never drops to zero: ``K_s`` is the only spatial coupling in the update
    ``(K_s + S' + H^T R^-1 H) du = H^T R^-1 (d - H u)``.  With ``K_s = 0`` and a diagonal ``S'`` the
    increment is confined to the nodes springs attach to (spikes, no interpolation) and the system
    is singular at nodes without information.  Any ``K_s = eps K`` restores interpolation: where
    ``S' = 0`` the increment is the ``K``-harmonic (membrane) or biharmonic (thin plate)
    interpolant whatever ``eps`` is, and ``eps`` only sets how much the increment is smoothed
    where information exists.  It does not make the surface sticky, because ``K_s`` never acts on
    the mean in ``predict``: relaxation to the rest shape is complete for every ``alpha < 1``.
    """
    return _memory_split(_as_stiffness(K, "K"), _prior_fraction(mode, rest_fraction))


def _prior_fraction(mode, rest_fraction=0.01) -> float:
    """:func:`memory_model`'s ``a = max(alpha, rest_fraction)``, its arguments validated."""
    eps = as_positive(rest_fraction, "rest_fraction")
    if eps >= 1:
        raise InputError(f"rest_fraction: expected a number in (0, 1), got {eps!r}")
    if isinstance(mode, str):
        if mode not in ("rest", "sticky"):
            raise InputError(f"mode: expected 'rest', 'sticky' or a float in [0, 1], got {mode!r}")
        alpha = 0.0 if mode == "rest" else 1.0
    elif isinstance(mode, Real) and not isinstance(mode, bool):
        alpha = float(mode)
        if not 0.0 <= alpha <= 1.0:
            raise InputError(f"mode: a float alpha must lie in [0, 1], got {alpha!r}")
    else:
        raise InputError(f"mode: expected 'rest', 'sticky' or a float in [0, 1], got {type(mode).__name__}")
    return max(alpha, eps)


def _memory_split(K: sp.csr_matrix, a: float):
    """``(a K, (1 - a) K)`` of :func:`memory_model` for a validated float64 csr ``K``.

    For callers that built ``K`` themselves (the fuser, from its own prior): the symmetry check
    of :func:`memory_model` transposes ``K``, 8 ms of a 40k-vertex thin plate's first frame.
    """
    # sticky: K_F = 0 without K's pattern of explicit zeros (which the dynamics would check,
    # factor and multiply by on every prediction)
    K_F = ((1.0 - a) * K).tocsr() if a < 1.0 else sp.csr_matrix(K.shape)
    return (a * K).tocsr(), K_F


def update_solver(A, K_s, **solver_options) -> MapSolver:
    """The solver of the filter's update systems ``K_s + S' + H^T R^-1 H`` (eq. 29), built on ``A``.

    Parameters
    ----------
    A : (n, n) sparse SPD
        The matrix the hierarchy is built on (e.g. ``K_s`` plus a typical data diagonal).
    K_s : (n, n) sparse
        The prior stiffness, the part of every update matrix that never changes: the coarse
        operators are built from it plus a lumped diagonal (``MapSolver(fixed=K_s)``).
    **solver_options
        Passed to :class:`~surfkf.solve.MapSolver`; ``direct_threshold`` defaults to
        :data:`UPDATE_DIRECT_THRESHOLD` (multigrid from 1,000 unknowns).

    Returns
    -------
    MapSolver
    """
    return MapSolver(A, fixed=K_s, **{"direct_threshold": UPDATE_DIRECT_THRESHOLD, **solver_options})


def _as_measurement_matrix(H, n: int) -> sp.csr_matrix:
    if sp.issparse(H):
        H = sp.csr_matrix(H, dtype=np.float64)  # the filter never edits H: no copy needed
    else:
        try:
            a = np.array(H, dtype=np.float64)
        except (TypeError, ValueError):
            raise InputError(f"H: expected a sparse or dense (m, {n}) matrix, got {type(H).__name__}") from None
        if a.ndim == 1 and a.size == 0:
            a = a.reshape(0, n)
        if a.ndim != 2:
            raise InputError(f"H: expected a 2-D (m, {n}) matrix, got shape {a.shape}")
        H = sp.csr_matrix(a)
    if H.shape[1] != n:
        raise InputError(f"H: expected {n} columns (one per node), got shape {H.shape}")
    if H.nnz and not np.isfinite(H.data).all():
        raise InputError("H: contains NaN or inf")
    return H


def _as_weights(Rinv, m: int):
    """``R^-1``: ``(m,)`` weights from a scalar or a vector, or a sparse ``(m, m)`` matrix."""
    if sp.issparse(Rinv):
        Ri = _as_stiffness(Rinv, "Rinv", m)
        if Ri.nnz and Ri.diagonal().min() < 0:
            raise InputError("Rinv: has negative diagonal entries")
        if Ri.nnz == Ri.count_nonzero() == np.count_nonzero(Ri.diagonal()):  # diagonal: its weights
            return Ri.diagonal()
        return Ri
    return _per_node(Rinv, m, "Rinv", allow_zero=True)


def _as_data(d, m: int, k: int | None) -> np.ndarray:
    try:
        a = np.array(d, dtype=np.float64, copy=True)
    except (TypeError, ValueError):
        raise InputError(f"d: expected a numeric array, got {type(d).__name__}") from None
    want = (m,) if k is None else (m, k)
    if a.size == 0 and m == 0:
        return np.zeros(want)
    if a.shape != want:
        raise InputError(f"d: expected shape {want} (rows of H, columns of the mean), got {a.shape}")
    if not np.isfinite(a).all():
        raise InputError("d: contains NaN or inf")
    return a


def _rms(r: np.ndarray) -> float:
    if r.shape[0] == 0:
        return float("nan")
    sq = r * r if r.ndim == 1 else np.sum(r * r, axis=1)
    return float(np.sqrt(np.mean(sq)))


def prior_pattern(K_s) -> sp.csr_matrix:
    """``K_s + I`` as sorted csr: the pattern :class:`InformationKalmanFilter` puts every update
    matrix on (before rows outside it widen it); ``elements``' positions are taken on it."""
    return _with_diagonal(_as_stiffness(K_s, "K_s"))


def _with_diagonal(K: sp.csr_matrix) -> sp.csr_matrix:
    Kd = (K + sp.identity(K.shape[0], format="csr")).tocsr()
    Kd.sort_indices()
    return Kd


def _lump(W: sp.spmatrix, rule: str) -> np.ndarray:
    """Diagonal surrogate of an information matrix ``W``: row sums of ``|W|`` or the diagonal."""
    if rule == "diagonal":
        return W.diagonal().copy()
    # diag(|W| 1) - W is diagonally dominant, hence PSD: the lumped matrix dominates W, and for
    # entry-wise non-negative W it is exact on constant fields (1^T W 1 is kept).
    return np.asarray(abs(W).sum(axis=1)).ravel()


class InformationKalmanFilter:
    """Sequential estimator of a physically-based model in information form (eqs. 25-29).

    Parameters
    ----------
    K_s : (n, n) scipy.sparse matrix, symmetric PSD
        Prior ("sticky") stiffness, the time-invariant part of ``S`` (eq. 28).
    dynamics : LagrangianDynamics or None
        System model (eq. 23).  ``None``: static scene, ``Phi = I``, no process noise.
    u0 : (n,) or (n, k) float64
        Initial mean (e.g. the template or rest shape).  ``k`` columns share all matrices
        (x, y, z of isotropic springs; or one scalar offset per node with ``(n,)``).
    S0 : float, (n,) float64 or (n, n) sparse
        Initial ``S'`` of the positions: the information of ``u0`` beyond ``K_s`` (velocities use
        ``velocity_information``).  It must make ``K_s + S0``
        positive definite on the modes no data will ever see (e.g. ``S0 > 0`` with a membrane
        ``K_s``, whose constants are free).
    information : {'diagonal', 'sparse', 'dense'}
        Representation of ``S'`` (module docstring).
    data_information : {'rowsum', 'diagonal'}
        How ``'diagonal'`` mode turns ``H^T R^-1 H`` (and a sparse ``S0``) into a diagonal.
    v0 : (n,) or (n, k) float64, optional
        Initial velocity (second-order dynamics only; default 0).
    velocity_information : float or (n,) float64
        Information of ``v0`` (``'dense'`` mode with a mass only).
    elements : (t, k) int, optional
        Node tuples that a measurement row may couple (e.g. the mesh's triangles, ``k = 3``).
        An update whose rows name their element (``element=``) then accumulates
        ``H^T R^-1 H`` through each element's positions, found once
        (:func:`surfkf.normal_equations.information_on_elements`), instead of searching the
        pattern every frame; the result is the same.
    element_positions : (t, k * k) int, optional
        ``elements``' positions found beforehand
        (:func:`surfkf.normal_equations.element_positions` on :func:`prior_pattern` of a
        matrix with ``K_s``'s pattern, e.g. ``K_s`` at another scale); checked on first use,
        and found again if they do not fit.
    **solver_options
        Forwarded to :class:`surfkf.solve.MapSolver` for the update solve (``method``, ``order``,
        ``coordinates``, ``rtol``, ``maxiter``, ``strict``, ``direct_threshold``: default
        :data:`UPDATE_DIRECT_THRESHOLD`).  The hierarchy is built on the first non-empty frame
        (or beforehand: :meth:`prepare_solver`) and reused (:meth:`MapSolver.update`) on every
        later one.

    Attributes
    ----------
    K_s : (n, n) csr
    dynamics : LagrangianDynamics or None
    information : str
    n : int
        Nodes.
    k : int or None
        Columns of the mean (``None`` for an ``(n,)`` mean).

    Examples
    --------
    >>> kf = InformationKalmanFilter(K_s, dyn, V0, S0=1e-2, information='diagonal')  # doctest: +SKIP
    >>> for dt, (H, Rinv, d) in frames:                                               # doctest: +SKIP
    ...     kf.predict(dt)
    ...     info = kf.update(H, Rinv, d, x0=kf.mean)
    """

    def __init__(
        self,
        K_s,
        dynamics,
        u0,
        S0=0.0,
        *,
        information: str = "diagonal",
        data_information: str = "rowsum",
        v0=None,
        velocity_information=1.0,
        elements=None,
        element_positions=None,
        **solver_options,
    ):
        self.K_s = _as_stiffness(K_s, "K_s")
        n = self.K_s.shape[0]
        self.n = n
        self._elements = None
        if elements is not None:
            E = np.asarray(elements)
            if E.ndim != 2 or E.shape[1] < 1 or not np.issubdtype(E.dtype, np.integer):
                raise InputError(f"elements: expected (t, k) integer node indices, got {E.dtype} of shape {E.shape}")
            if E.size and (E.min() < 0 or E.max() >= n):
                raise InputError(f"elements: node indices must lie in [0, {n})")
            self._elements = np.ascontiguousarray(E, dtype=np.int64)
        self._element_pos = None  # (pattern, positions) once an update names its rows' elements
        self._given_pos = None
        if element_positions is not None:
            if self._elements is None:
                raise InputError("element_positions: given without elements")
            pos = np.asarray(element_positions)
            t, k = self._elements.shape
            if pos.shape != (t, k * k) or not np.issubdtype(pos.dtype, np.integer):
                raise InputError(f"element_positions: expected ({t}, {k * k}) integers, got {pos.dtype} of shape {pos.shape}")
            self._given_pos = np.ascontiguousarray(pos, dtype=np.int64)
        self._Kd = None  # K_s with explicit diagonal, built on the first sparse update
        self._Kd_fixed = False  # True once widening it was refused (see _widen_pattern)
        if dynamics is not None and not isinstance(dynamics, LagrangianDynamics):
            raise InputError(f"dynamics: expected LagrangianDynamics or None, got {type(dynamics).__name__}")
        if dynamics is not None and dynamics.n != n:
            raise InputError(f"dynamics: has {dynamics.n} nodes, K_s has {n}")
        self.dynamics = dynamics
        if information not in _MODES:
            raise InputError(f"information: expected one of {_MODES}, got {information!r}")
        if data_information not in ("rowsum", "diagonal"):
            raise InputError(f"data_information: expected 'rowsum' or 'diagonal', got {data_information!r}")
        self.information = information
        self.data_information = data_information
        u0 = _as_state(u0, n, "u0")
        self.k = None if u0.ndim == 1 else u0.shape[1]
        order = 1 if dynamics is None else dynamics.order
        N = n * order
        self._N = N
        self._pos = slice(N - n, N)
        if dynamics is not None:
            dynamics.rest_state(self.k)  # column count of the rest shape must match the mean
        x = np.zeros((N,) + u0.shape[1:])
        x[self._pos] = u0
        if v0 is not None:
            if order == 1:
                raise InputError("v0: only meaningful with a mass (second-order dynamics)")
            v0 = _as_state(v0, n, "v0")
            if v0.shape != u0.shape:
                raise InputError(f"v0: expected shape {u0.shape} like u0, got {v0.shape}")
            x[:n] = v0
        self._x = x

        S0m = _as_stiffness(S0, "S0", n) if sp.issparse(S0) else sp.diags(_per_node(S0, n, "S0", allow_zero=True))
        S0m = S0m.tocsr()
        if information == "diagonal":
            self._s = _lump(S0m, data_information) if sp.issparse(S0) else S0m.diagonal().copy()
        elif information == "sparse":
            self._Sp = S0m
        else:
            if N > DENSE_LIMIT:
                raise InputError(
                    f"information='dense': state of {N} > {DENSE_LIMIT} unknowns; use 'sparse' or 'diagonal'"
                )
            self._Ks_dense = np.zeros((N, N))
            self._Ks_dense[self._pos, self._pos] = self.K_s.toarray()
            self._Sd = np.zeros((N, N))
            self._Sd[self._pos, self._pos] = S0m.toarray()
            if order == 2:
                self._Sd[:n, :n] = np.diag(_per_node(velocity_information, n, "velocity_information", allow_zero=False))
        self._solver_options = solver_options
        self._solver: MapSolver | None = None

    # -- state ------------------------------------------------------------------------------

    @property
    def mean(self) -> np.ndarray:
        """Current position estimate ``u : (n,) or (n, k)`` (read-only view)."""
        v = self._x[self._pos]
        v.flags.writeable = False
        return v

    @property
    def velocity(self) -> np.ndarray | None:
        """Current velocity estimate (second-order dynamics), else ``None`` (read-only view)."""
        if self._N == self.n:
            return None
        v = self._x[: self.n]
        v.flags.writeable = False
        return v

    @property
    def state(self) -> np.ndarray:
        """The full state ``u`` or ``[v; u]`` (read-only view)."""
        v = self._x[...]
        v.flags.writeable = False
        return v

    def time_varying_information(self) -> sp.csr_matrix:
        """``S'`` of eq. (28) as a sparse matrix (``(N, N)`` in dense mode, else ``(n, n)``)."""
        if self.information == "diagonal":
            return sp.diags(self._s).tocsr()
        if self.information == "sparse":
            return self._Sp.copy()
        return sp.csr_matrix(self._Sd)

    def information_matrix(self) -> sp.csr_matrix:
        """``S = K_s + S'`` (eq. 28) as a sparse matrix.

        ``(N, N)`` for the full state in ``'dense'`` mode; ``(n, n)`` for the positions in
        ``'sparse'`` and ``'diagonal'`` modes (which do not track velocity information).
        """
        if self.information == "dense":
            return sp.csr_matrix(self._Ks_dense + self._Sd)
        return (self.K_s + self.time_varying_information()).tocsr()

    def prepare_solver(self, A=None, *, solver=None) -> None:
        """Build the update solver's multigrid hierarchy on ``A`` now (instead of on the first frame).

        Every later :meth:`update` reuses its interpolation (:meth:`MapSolver.update`).  Building it
        on a data-independent matrix (e.g. ``K_s`` plus a typical data diagonal) makes the solves a
        deterministic function of the filter state, so a run resumed from a checkpoint repeats an
        uninterrupted one bit for bit.

        Parameters
        ----------
        A : (n, n) sparse SPD, optional
            The matrix to build the hierarchy on.
        solver : MapSolver, optional
            Instead of ``A``: a solver built beforehand (:func:`update_solver`) for a matrix of
            this filter's form, with this filter's ``K_s`` as its fixed part (e.g.
            :meth:`MapSolver.scaled` of one built for the prior at unit weight before the data
            fixed the weight).  Its own settings (``rtol``, ``maxiter``, ...) are the ones used,
            and the filter takes it over: every update changes it in place, so give each
            filter its own.
        """
        if (A is None) == (solver is None):
            got = "neither" if A is None else "both"
            raise InputError(f"prepare_solver: expected exactly one of A and solver, got {got}")
        if solver is None:
            self._solver = update_solver(A, self.K_s, **self._solver_options)
            return
        if not isinstance(solver, MapSolver):
            raise InputError(f"solver: expected a MapSolver, got {type(solver).__name__}")
        if solver.A.shape != (self.n, self.n):
            raise InputError(f"solver: expected one for {self.n} unknowns, got shape {solver.A.shape}")
        self._solver = solver

    def scaled(self, c, *, dynamics=None) -> "InformationKalmanFilter":
        """This filter with its prior and its information multiplied by ``c``: ``K_s -> c K_s``, ``S' -> c S'``.

        The mean is kept.  For a prior whose weight is known only later -- the fuser's, set by
        its first frame's information density: what depends on ``K_s``'s pattern alone (the
        check that it is symmetric, the pattern with an explicit diagonal, the elements'
        positions in it, a prepared solver's hierarchy) is found once, on a filter at unit
        weight, and shared by its scaled copies.  Scaling ``K_s`` and ``S'`` together before any
        :meth:`predict` is the filter constructed from ``c K_s`` and ``c S0`` (and, for a dense
        second-order filter, ``c velocity_information``: all of ``S'`` is scaled); after one, the
        process noise (absolute) is not scaled with them.

        Parameters
        ----------
        c : float, > 0
        dynamics : LagrangianDynamics, optional
            The copy's system model, of this one's order and size (default: this one's).

        Returns
        -------
        InformationKalmanFilter
            A new filter sharing the index arrays; this one is unchanged.
        """
        c = _as_scale(c)
        order = 1 if self.dynamics is None else self.dynamics.order
        if dynamics is not None:
            if not isinstance(dynamics, LagrangianDynamics):
                raise InputError(f"dynamics: expected LagrangianDynamics, got {type(dynamics).__name__}")
            if dynamics.n != self.n or dynamics.order != order:
                raise InputError(f"dynamics: expected {self.n} nodes of order {order}, got {dynamics.n} of order "
                                 f"{dynamics.order}")
            dynamics.rest_state(self.k)  # column count of the rest shape must match the mean
        new = copy.copy(self)
        new.dynamics = self.dynamics if dynamics is None else dynamics
        new.K_s = _on_pattern(self.K_s, self.K_s.data * c)
        new._x = self._x.copy()
        if self.information == "diagonal":
            new._s = self._s * c
        elif self.information == "sparse":
            new._Sp = (self._Sp * c).tocsr()
        else:
            new._Ks_dense, new._Sd = self._Ks_dense * c, self._Sd * c
        if self._Kd is not None:
            new._Kd, new._Kd_diag = _on_pattern(self._Kd, self._Kd.data * c), self._Kd_diag * c
            if self._element_pos is not None:  # positions on the pattern, not on its values
                new._element_pos = (new._Kd if self._element_pos[0] is self._Kd else None, self._element_pos[1])
        new._solver = None if self._solver is None else self._solver.scaled(c)
        return new

    def snapshot(self) -> dict:
        """The filter's time-varying state as a dict of plain numpy arrays (copies).

        Enough, together with the constructor arguments, to continue exactly where the filter
        was: for checkpoints (``numpy.savez``-able) and to undo an :meth:`update` while iterating a
        linearization.  Keys: ``information`` (the mode), ``state`` (mean, ``(N,)`` or ``(N, k)``)
        and ``s`` (diagonal), ``S_data``/``S_indices``/``S_indptr`` (sparse) or ``S`` (dense).
        """
        out = {"information": np.array(self.information), "state": self._x.copy()}
        if self.information == "diagonal":
            out["s"] = self._s.copy()
        elif self.information == "sparse":
            S = self._Sp.tocsr()
            out.update(S_data=S.data.copy(), S_indices=S.indices.copy(), S_indptr=S.indptr.copy())
        else:
            out["S"] = self._Sd.copy()
        return out

    def restore(self, snapshot) -> None:
        """Return to a :meth:`snapshot` (possibly loaded back from an ``.npz`` file).

        The multigrid hierarchy is kept (same unknowns), so later solves agree with an
        uninterrupted run to the solver tolerance (exactly for direct solves).

        Raises
        ------
        InputError
            The snapshot is from a filter with another mode, size or column count.
        """
        try:
            mode = str(np.asarray(snapshot["information"]))
            x = np.array(snapshot["state"], dtype=np.float64)
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"snapshot: not a filter snapshot ({exc!r})") from None
        if mode != self.information:
            raise InputError(f"snapshot: taken in information={mode!r}, this filter is {self.information!r}")
        if x.shape != self._x.shape or not np.isfinite(x).all():
            raise InputError(f"snapshot: state has shape {x.shape}, expected {self._x.shape} (finite)")
        try:
            if mode == "diagonal":
                S = np.array(snapshot["s"], dtype=np.float64)
                ok = S.shape == (self.n,) and np.isfinite(S).all() and (S >= 0).all()
            elif mode == "sparse":
                S = sp.csr_matrix(
                    (np.array(snapshot["S_data"], dtype=np.float64), np.array(snapshot["S_indices"]),
                     np.array(snapshot["S_indptr"])),
                    shape=(self.n, self.n),
                )
                ok = bool(np.isfinite(S.data).all())
            else:
                S = np.array(snapshot["S"], dtype=np.float64)
                ok = S.shape == (self._N, self._N) and np.isfinite(S).all()
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"snapshot: information part missing or malformed ({exc!r})") from None
        if not ok:
            raise InputError("snapshot: information part has the wrong shape or non-finite/negative values")
        self._x = x
        if mode == "diagonal":
            self._s = S
        elif mode == "sparse":
            self._Sp = S
        else:
            self._Sd = S

    # -- the filter -------------------------------------------------------------------------

    def predict(self, dt) -> None:
        """Propagate the estimate over ``dt`` with the system model (eq. 23, Riccati eq. 27).

        Parameters
        ----------
        dt : float, >= 0
            Time since the last frame (ignored for a static filter).
        """
        dt = as_positive(dt, "dt", allow_zero=True)
        dyn = self.dynamics
        if dyn is None or dt == 0.0:
            return
        # u_- = u_rest + Phi (u_+ - u_rest)
        self._x = dyn.predict_mean(self._x, dt)
        if self.information == "dense":
            Finv = dyn.transition(dt).inverse
            S = self._Ks_dense + self._Sd
            # P <- Phi P Phi^T   <=>   S <- Phi^-T S Phi^-1
            B = np.asarray(Finv.T @ S)
            A = np.asarray(Finv.T @ B.T).T
            Q = dyn.discrete_noise(dt).toarray()
            if Q.any():
                # P <- P + Q   <=>   S <- (S^-1 + Q)^-1 = (I + S Q)^-1 S
                A = np.linalg.solve(np.eye(self._N) + A @ Q, A)
            A = 0.5 * (A + A.T)
            self._Sd = A - self._Ks_dense
            return
        q = dyn.position_noise(dt)
        if not q.any():
            return
        if self.information == "diagonal":
            # dS'/dt = -S' Q S' on a diagonal S' (eq. 27, F term dropped): s' <- s' / (1 + q dt s')
            self._s = self._s / (1.0 + q * self._s)
        else:
            # the same rule on the diagonal, as a congruence that keeps correlations and pattern
            w = 1.0 / np.sqrt(1.0 + q * self._Sp.diagonal())
            W = sp.diags(w)
            self._Sp = (W @ self._Sp @ W).tocsr()

    def update(self, H, Rinv, d, *, x0=None, rtol=None, element=None) -> UpdateInfo:
        """Fuse one frame of linear measurements ``d = H u + r``, ``r ~ N(0, R)`` (eq. 24).

        Parameters
        ----------
        H : (m, n) scipy.sparse (or dense) matrix
            Measurement (interpolation) matrix acting on the node positions; ``m = 0`` is an
            empty frame (occlusion): nothing changes.
        Rinv : float, (m,) float64 or (m, m) sparse
            Inverse measurement covariance (spring stiffnesses ``1 / sigma^2``).
        d : (m,) or (m, k) float64
            Measurements, one column per column of the mean.  For a measurement linearized at
            ``u_hat`` (eqs. 30-31) pass ``d = r + H u_hat`` with ``r = d_raw - h(u_hat)``.
        x0 : (n,) or (n, k) float64, optional
            Guess of the *updated* mean to warm-start an iterative solve (e.g. the result of
            :meth:`posterior_mean` in a re-attachment loop).  Ignored by direct solves.
        rtol : float, optional
            Relative residual tolerance of the solve (default: the solver's).
        element : (m,) int, optional
            With ``elements`` given at construction: the element whose nodes each row's columns
            are, in the element's order (rows of one element best consecutive).  A speed hint:
            if any row does not match, the frame is accumulated the general way.

        Returns
        -------
        UpdateInfo

        Notes
        -----
        Call once per frame: each call adds the frame's information.  To iterate a linearization
        (re-attach springs at the new surface), use :meth:`posterior_mean`, which changes nothing,
        and commit the final linearization with :meth:`update`.
        """
        x, W, info = self._posterior(H, Rinv, d, x0, rtol, element)
        if W is None:
            return info
        self._x = x
        if self.information == "dense":
            self._Sd[self._pos, self._pos] += W.toarray()
        elif self.information == "diagonal":
            # S'_+ = S'_- + lump(H^T R^-1 H)
            self._s = self._s + W[self.data_information]
        else:
            # S'_+ = S'_- + H^T R^-1 H
            self._Sp = (self._Sp + W).tocsr()
        return info

    def posterior_mean(self, H, Rinv, d, *, x0=None, rtol=None, element=None):
        """The mean :meth:`update` would produce, without changing the filter.

        Same parameters as :meth:`update`.  Returns ``(u, UpdateInfo)`` with ``u : (n,) or (n, k)``
        (a new array).  Use it to iterate the linearization of eqs. (30)-(31) around the
        updated surface, then call :meth:`update` once with the final ``H`` and ``d``.
        """
        x, _, info = self._posterior(H, Rinv, d, x0, rtol, element)
        return x[self._pos].copy(), info

    def _prior_pattern(self) -> sp.csr_matrix:
        """``K_s`` with an explicit diagonal, sorted (built once): the pattern of every update matrix."""
        if self._Kd is None:
            Kd = _with_diagonal(self.K_s)  # validated at construction
            row = np.repeat(np.arange(self.n), np.diff(Kd.indptr))
            self._Kd_pos = np.flatnonzero(Kd.indices == row)
            self._Kd, self._Kd_diag, self._Kd_nnz0 = Kd, self.K_s.diagonal().copy(), Kd.nnz
        return self._Kd

    def _prior_plus_diagonal(self, s) -> sp.csr_matrix:
        """``K_s + diag(s)`` on :meth:`_prior_pattern`."""
        Kd = self._prior_pattern()
        data = Kd.data.copy()
        data[self._Kd_pos] = self._Kd_diag + s
        return _on_pattern(Kd, data)  # read-only index views of the pattern

    def _system_on_pattern(self, s, W):
        """``(K_s + diag(s) + W, lumps of W)`` for ``W`` given by its values on :meth:`_prior_pattern`.

        One compiled pass (:func:`surfkf.normal_equations.system_on_pattern`) for the matrix and
        ``W``'s row sums; the lumps as :meth:`_lumps` gives them.
        """
        from .normal_equations import system_on_pattern

        Kd = self._prior_pattern()
        data, rowsum = system_on_pattern(Kd.data, Kd.indptr, self._Kd_pos, self._Kd_diag + s, W)
        return _on_pattern(Kd, data), {"rowsum": rowsum, "diagonal": W[self._Kd_pos]}

    def _data_information(self, H, Ri, element=None):
        """``W = H^T R^-1 H`` (eq. 27) and ``g``'s operator ``H^T R^-1``.

        Rows that name their elements (``element``) are accumulated through the elements'
        positions (:meth:`_positions_of_elements`), others by a search of the pattern.

        Returns ``(W, HtRi)``: in 'diagonal' mode with a diagonal ``R^-1`` and ``W`` inside
        ``K_s``'s pattern (rows coupling one element's nodes), ``W`` is its values on
        :meth:`_prior_pattern` (one compiled pass, :func:`surfkf.normal_equations.information_on_pattern`)
        and ``HtRi`` is ``None``; otherwise ``W`` is a csr matrix.
        """
        if isinstance(Ri, np.ndarray) and self.information == "diagonal":
            from .normal_equations import _information_on_elements, information_on_pattern

            if element is not None and self._elements is not None:
                pos = self._positions_of_elements()
                if pos is not None:
                    W = _information_on_elements(H, Ri, element, self._elements, pos, self._prior_pattern().nnz)
                    if W is not None:
                        return W, None
            W = information_on_pattern(H, Ri, self._prior_pattern())
            if W is not None:
                return W, None
        if isinstance(Ri, np.ndarray):  # diagonal R^-1: scale H's rows in place of a sparse product
            HtRi = sp.csr_matrix((H.data * np.repeat(Ri, np.diff(H.indptr)), H.indices, H.indptr), shape=H.shape).T.tocsr()
        else:
            HtRi = (H.T @ Ri).tocsr()
        W = (HtRi @ H).tocsr()
        if isinstance(Ri, np.ndarray) and self.information == "diagonal" and not self._Kd_fixed:
            from .normal_equations import MAX_ROW

            if H.nnz and np.diff(H.indptr).max() <= MAX_ROW:
                self._widen_pattern(H)  # the next frame's rows on the same nodes accumulate in place
        return W, HtRi

    def _positions_of_elements(self):
        """:func:`surfkf.normal_equations.element_positions` of ``elements`` on :meth:`_prior_pattern`.

        Found once per pattern (a widened pattern gets new ones); ``None`` if some element's
        couplings are not in the pattern and cannot be added.
        """
        from .normal_equations import element_positions, positions_fit

        Kd = self._prior_pattern()
        if self._element_pos is not None and self._element_pos[0] is Kd:
            return self._element_pos[1]
        pos, self._given_pos = self._given_pos, None
        if pos is None or not positions_fit(pos, self._elements, Kd):
            pos = element_positions(self._elements, Kd)
        if pos.size and pos.min() < 0 and not self._Kd_fixed:  # couplings K_s leaves out
            t, k = self._elements.shape
            E = sp.csr_matrix((np.ones(t * k), self._elements.ravel(), np.arange(0, t * k + 1, k)), shape=(t, self.n))
            # all elements at once may be too many for the pattern where one frame's are not:
            # a refusal here turns off the element path only, not the frames' own widening
            self._widen_pattern(E, for_good=False)
            if self._prior_pattern() is not Kd:
                Kd = self._prior_pattern()
                pos = element_positions(self._elements, Kd)
        self._element_pos = (Kd, None if pos.size and pos.min() < 0 else pos)
        return self._element_pos[1]

    def _widen_pattern(self, H, for_good: bool = True) -> None:
        """Add the couplings of ``H``'s rows to :meth:`_prior_pattern` as explicit zeros.

        ``K_s`` may leave out couplings that rows make: a membrane's zero cotangent weights on a
        regular grid, entries that cancel.  Widened once, later frames on those nodes take the
        compiled path again.  The couplings come from ``H``'s structure, not from ``H^T R^-1 H``'s
        values (a product drops exact zeros, e.g. barycentric weights clipped to 0).  A pattern
        that would more than double is not widened, for good (rows coupling far more than the
        prior: the sparse products stay cheaper).
        """
        S = sp.csr_matrix((np.ones(H.nnz), H.indices, H.indptr), shape=H.shape)
        S = (S.T @ S).tocoo()  # positive products: no entry cancels
        Kd = self._prior_pattern().tocoo()
        U = sp.csr_matrix((np.concatenate([Kd.data, np.zeros(S.nnz)]),
                           (np.concatenate([Kd.row, S.row]), np.concatenate([Kd.col, S.col]))), shape=Kd.shape)
        U.sum_duplicates()  # sorted, explicit zeros kept
        if U.nnz > 2 * self._Kd_nnz0:
            self._Kd_fixed = self._Kd_fixed or for_good
            return
        row = np.repeat(np.arange(self.n), np.diff(U.indptr))
        self._Kd, self._Kd_pos = U, np.flatnonzero(U.indices == row)

    def _lumps(self, W) -> dict:
        """Row sums of ``|W|`` and the diagonal of ``W`` (:func:`_lump`), for a csr ``W``."""
        return {rule: _lump(W, rule) for rule in ("rowsum", "diagonal")}

    def _posterior(self, H, Rinv, d, x0, rtol, element=None):
        """``(x_+, W or None for an empty frame, UpdateInfo)``; no state change.

        ``W`` is ``H^T R^-1 H`` as a csr matrix ('sparse', 'dense') or, in 'diagonal' mode, its
        lumped forms (:meth:`_lumps`), all the update needs.
        """
        t0 = time.perf_counter()
        n = self.n
        H = _as_measurement_matrix(H, n)
        m = H.shape[0]
        d = _as_data(d, m, self.k)
        Ri = _as_weights(Rinv, m)
        if m == 0:
            return self._x, None, UpdateInfo(0, float("nan"), float("nan"), 0, time.perf_counter() - t0)
        u = self._x[self._pos]
        # d - H u: the residual (spring extensions), eq. (25)
        r = d - H @ u
        before = _rms(r)
        # W = H^T R^-1 H, the data information (eq. 27)
        W, HtRi = self._data_information(H, Ri, element)
        # g = H^T R^-1 (d - H u), the spring forces (eq. 11)
        g = HtRi @ r if HtRi is not None else H.T @ (Ri.reshape((m,) + (1,) * (r.ndim - 1)) * r)
        if self.information == "dense":
            pp = self._pos
            S = self._Ks_dense + self._Sd
            S[pp, pp] += W.toarray()
            G = np.zeros((self._N,) + g.shape[1:])
            G[pp] = g
            # du = S_+^-1 H^T R^-1 (d - H u)   (eqs. 26, 29)
            try:
                dx = sla.solve(S, G, assume_a="pos")
            except np.linalg.LinAlgError:
                raise InputError(
                    "the information matrix K_s + S' is not positive definite; give S0 > 0 on the modes "
                    "the prior leaves free"
                ) from None
            x = self._x + dx
            iterations, converged, res, method = 0, True, 0.0, "dense"
        else:
            lumped = None
            if self.information == "diagonal":
                # (K_s + S'_- + H^T R^-1 H) du = H^T R^-1 (d - H u)   (eq. 29; exact data term)
                if isinstance(W, np.ndarray):
                    A, W = self._system_on_pattern(self._s, W)
                else:
                    A = (self._prior_plus_diagonal(self._s) + W).tocsr()
                    W = self._lumps(W)
                lumped = self._s + W["rowsum"]
            else:
                A = (self.K_s + self._Sp + W).tocsr()
            if self._solver is None:
                self._solver = update_solver(A, self.K_s, **self._solver_options)
            else:
                # same unknowns every frame: keep the hierarchy; its coarse levels see the
                # time-varying part lumped to a diagonal (S' is one already)
                self._solver.update(A, lumped=lumped)
            du0 = None
            if x0 is not None:
                du0 = _as_state(x0, n, "x0")
                if du0.shape != u.shape:
                    raise InputError(f"x0: expected shape {u.shape} like the mean, got {du0.shape}")
                du0 = du0 - u
            du, info = self._solver.solve(g, x0=du0, rtol=rtol)
            x = self._x.copy()
            x[self._pos] += du
            iterations, converged, res, method = info.iterations, info.converged, info.final_residual, info.method
        after = _rms(d - H @ x[self._pos])
        return x, W, UpdateInfo(m, before, after, iterations, time.perf_counter() - t0, converged, res, method)

    def step(self, dt, H, Rinv, d, **update_options) -> UpdateInfo:
        """``predict(dt)`` then ``update(H, Rinv, d, **update_options)``."""
        self.predict(dt)
        return self.update(H, Rinv, d, **update_options)
