"""Lagrangian system model of a physically-based surface: eqs. (14)-(16) as the Kalman model (23).

A deformable model with stiffness ``K_F``, damping ``C`` and (optionally) mass ``M`` obeys

    M u'' + C u' + K_F (u - u_rest) = g                    (eq. 14, with a rest shape)

or, massless (``M = 0``), the first-order system

    u' = -C^-1 K_F (u - u_rest) + C^-1 g                   (eq. 16),

i.e. the Kalman system model ``u' = F u + q`` (eq. 23) with ``F = -C^-1 K_F``.  With a mass the
state is ``x = [v; u]`` (velocities first, as in eq. 15) and ``F`` is the block matrix of eq. (15).

Discretization: implicit (backward) Euler, for both forms.  Why not the exact exponential?

* ``exp(F dt)`` of a sparse ``F`` is dense; its action (``expm_multiply``) costs many sparse
  products per frame, while implicit Euler costs one SPD solve with ``C + dt K_F`` -- the same
  sparsity as the prior, so the multigrid of :mod:`surfkf.solve` applies unchanged.
* Implicit Euler is L-stable and, in the massless form, *monotone*: a mode of generalized
  eigenvalue ``lam`` (``K_F v = lam C v``) is multiplied by ``1 / (1 + dt lam)``, which lies in
  ``(0, 1]`` for every ``dt >= 0``.  Deviations from the rest shape shrink, never change sign and
  never grow, for ``dt`` from ``1e-3`` to ``1e6`` (Crank-Nicolson, the other cheap A-stable
  choice, multiplies stiff modes by ``~ -1`` at large ``dt``: they ring instead of relaxing).
* It keeps what the exact flow keeps: the rest shape is a fixed point, null-space modes of
  ``K_F`` (rigid motions) are untouched, and the ``C``-weighted centroid is conserved.
* The inverse transition is sparse (``Phi^-1 = I + dt C^-1 K_F``), which the information-form
  filter needs (``S -> Phi^-T S Phi^-1``).

Its error against the exact flow is first order in ``dt``: stiff (rough) modes decay more slowly
than ``exp(-dt lam)`` but still to zero.  :func:`relaxation_damping` can pick ``C`` so that the
chosen mode decays at exactly the continuous rate per frame.

Process noise: ``q`` is a white-noise intensity (variance per unit time) per node.  In the massless
form it drives ``u'``; with a mass it drives ``v'`` (random accelerations).  The discrete noise
``Q_d`` is the exact noise integral of the *free* system (``K_F = 0``, ``C = 0``): ``dt q`` for the
massless form, and per node ``[[q dt, q dt^2/2], [q dt^2/2, q dt^3/3]]`` (the "white noise
acceleration" model) with a mass.  It is exact for the null-space (rigid) modes, which the noise
chiefly exists to let move, and over-estimates the noise of stiff modes (which the elastic forces
would damp), i.e. it errs on the side of trusting new data.  It is diagonal per node, so the
diagonal information filter of :mod:`surfkf.kalman` can apply it exactly.

References
----------
Szeliski & Terzopoulos, eqs. (5)-(7), (14)-(16), (23).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .errors import InputError
from .solve import MapSolver
from .validate import as_positive

__all__ = [
    "LagrangianDynamics",
    "Transition",
    "smoothest_mode_eigenvalue",
    "wave_eigenvalue",
    "relaxation_damping",
]


# ---------------------------------------------------------------------------------------------
# validation helpers (shared with surfkf.kalman)
# ---------------------------------------------------------------------------------------------


def _as_stiffness(K, name: str, n: int | None = None) -> sp.csr_matrix:
    """A finite, symmetric, square sparse matrix as a new float64 csr (PSD is the caller's duty)."""
    if not sp.issparse(K):
        raise InputError(f"{name}: expected a scipy.sparse matrix, got {type(K).__name__}")
    if K.shape[0] != K.shape[1] or (n is not None and K.shape[0] != n):
        want = f"({n}, {n})" if n is not None else "a square shape"
        raise InputError(f"{name}: expected {want}, got shape {K.shape}")
    K = sp.csr_matrix(K, dtype=np.float64, copy=True)
    K.sum_duplicates()
    if K.nnz and not np.isfinite(K.data).all():
        raise InputError(f"{name}: contains NaN or inf entries")
    if K.nnz:
        scale = np.abs(K.data).max()
        K.sort_indices()
        T = K.tocsc()  # K^T's csr arrays, sorted
        if np.array_equal(T.indptr, K.indptr) and np.array_equal(T.indices, K.indices):
            # the usual case, one pattern: compare the values (6 against 9 ms at 795k entries)
            worst = float(np.abs(K.data - T.data).max())
        else:  # entries stored on one side only
            asym = abs(K - K.T)
            worst = float(asym.data.max()) if asym.nnz else 0.0
        if worst > 1e-10 * scale:
            raise InputError(f"{name}: expected a symmetric matrix (max |K - K^T| = {worst:.3g})")
    return K


def _per_node(x, n: int, name: str, *, allow_zero: bool) -> np.ndarray:
    """A scalar or ``(n,)`` array of finite positive (or non-negative) values as a new ``(n,)`` array."""
    try:
        a = np.array(x, dtype=np.float64, copy=True)
    except (TypeError, ValueError):
        raise InputError(f"{name}: expected a number or an array of {n} numbers, got {type(x).__name__}") from None
    if a.ndim == 0:
        a = np.full(n, float(a))
    if a.shape != (n,):
        raise InputError(f"{name}: expected a scalar or shape ({n},), got shape {a.shape}")
    if not np.isfinite(a).all() or (a < 0).any() or (not allow_zero and (a == 0).any()):
        want = "non-negative" if allow_zero else "positive"
        raise InputError(f"{name}: every entry must be finite and {want} (min {a.min() if a.size else 'n/a'})")
    return a


def _as_state(x, rows: int, name: str) -> np.ndarray:
    """``(rows,)`` or ``(rows, k)`` finite float64 copy."""
    try:
        a = np.array(x, dtype=np.float64, copy=True)
    except (TypeError, ValueError):
        raise InputError(f"{name}: expected a numeric array, got {type(x).__name__}") from None
    if a.ndim not in (1, 2) or a.shape[0] != rows:
        raise InputError(f"{name}: expected shape ({rows},) or ({rows}, k), got {a.shape}")
    if not np.isfinite(a).all():
        raise InputError(f"{name}: contains NaN or inf")
    return a


def _cols(a: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Per-row scale ``c : (n,)`` broadcast over the columns of ``a : (n,) or (n, k)``."""
    return c * a if a.ndim == 1 else c[:, None] * a


# ---------------------------------------------------------------------------------------------
# the discrete transition
# ---------------------------------------------------------------------------------------------


class Transition:
    """The implicit-Euler transition ``Phi(dt)`` of a :class:`LagrangianDynamics` (homogeneous part).

    ``Phi`` acts on deviations from the rest state: ``x_{k+1} - x_rest = Phi (x_k - x_rest)``.  It is
    never formed; applying it is one sparse SPD solve, applying its inverse is a sparse product.

    Attributes
    ----------
    dt : float
        Time step.
    shape : (int, int)
        ``(N, N)`` with ``N = n`` (massless) or ``2 n`` (state ``[v; u]``).
    inverse : (N, N) scipy.sparse.csr_matrix
        ``Phi^-1``: ``I + dt C^-1 K_F`` (massless) or
        ``[[I + dt M^-1 C, dt M^-1 K_F], [-dt I, I]]`` (with mass).
    system : (n, n) scipy.sparse.csr_matrix
        The SPD matrix solved per application: ``C + dt K_F`` or ``M + dt C + dt^2 K_F``.
    """

    def __init__(self, dyn: "LagrangianDynamics", dt: float):
        self.dt = float(dt)
        n = dyn.n
        self._dyn = dyn
        self.shape = (dyn.state_size, dyn.state_size)
        K, c = dyn.K_F, dyn.damping
        I = sp.identity(n, format="csr")
        # a zero K_F (the sticky memory model, 0 * K keeps explicit zeros) makes Phi = I massless
        self._identity = self.dt == 0.0 or (dyn.mass is None and (K.nnz == 0 or not K.data.any()))
        if dyn.mass is None:
            # (C + dt K_F) u_{k+1} = C u_k  (implicit Euler of eq. 16)
            self.system = (sp.diags(c) + self.dt * K).tocsr()
            # Phi^-1 = C^-1 (C + dt K_F)
            self.inverse = (I + self.dt * sp.diags(1.0 / c) @ K).tocsr()
        else:
            mass = dyn.mass
            # (M + dt C + dt^2 K_F) v_{k+1} = M v_k - dt K_F u_k,  u_{k+1} = u_k + dt v_{k+1}  (eq. 15)
            self.system = (sp.diags(mass + self.dt * c) + self.dt**2 * K).tocsr()
            Minv = sp.diags(1.0 / mass)
            self.inverse = sp.bmat(
                [[I + self.dt * sp.diags(c / mass), self.dt * Minv @ K], [-self.dt * I, I]], format="csr"
            )
        self._solver = None if self._identity else MapSolver(self.system, **dyn.solver_options)

    def __matmul__(self, x):
        return self.matmul(x)

    def matmul(self, x) -> np.ndarray:
        """``Phi @ x`` for ``x : (N,) or (N, k)`` (deviations from the rest state)."""
        x = np.asarray(x, dtype=np.float64)
        if x.shape[0] != self.shape[0] or x.ndim not in (1, 2):
            raise InputError(f"x: expected shape ({self.shape[0]},) or ({self.shape[0]}, k), got {x.shape}")
        if self._identity:
            return x.copy()
        dyn = self._dyn
        if dyn.mass is None:
            # u_{k+1} = (C + dt K_F)^-1 C u_k
            return self._solver.solve(_cols(x, dyn.damping))[0]
        n = dyn.n
        v, u = x[:n], x[n:]
        # v_{k+1} = (M + dt C + dt^2 K_F)^-1 (M v_k - dt K_F u_k)
        v1 = self._solver.solve(_cols(v, dyn.mass) - self.dt * (dyn.K_F @ u))[0]
        # u_{k+1} = u_k + dt v_{k+1}
        u1 = u + self.dt * v1
        return np.concatenate([v1, u1], axis=0)

    def aslinearoperator(self) -> spla.LinearOperator:
        """``Phi`` as a ``scipy.sparse.linalg.LinearOperator`` (each product is one SPD solve)."""
        return spla.LinearOperator(self.shape, matvec=self.matmul, matmat=self.matmul, dtype=np.float64)

    def todense(self) -> np.ndarray:
        """``Phi`` as a dense ``(N, N)`` array (small problems and tests only)."""
        return self.matmul(np.eye(self.shape[0]))


# ---------------------------------------------------------------------------------------------
# the system model
# ---------------------------------------------------------------------------------------------


class LagrangianDynamics:
    """Damped (optionally massive) elastic dynamics of a discretized deformable model, eqs. (14)-(16).

    Parameters
    ----------
    K_F : (n, n) scipy.sparse matrix, symmetric PSD
        Stiffness of the elastic forces ``-K_F (u - u_rest)`` (the "smoothness in the dynamics",
        sec. 4).  A zero matrix gives a pure random walk (``Phi = I`` when massless).
    damping : float or (n,) float64, > 0
        Diagonal damping ``C`` (keyword-only).  A mode with ``K_F v = lam v`` relaxes with time
        constant ``C / lam`` (see :func:`relaxation_damping`).
    mass : None, float or (n,) float64, > 0
        ``None``: massless first-order form (eq. 16), state ``u``.  Otherwise the diagonal mass
        matrix of eq. (14) and the state is ``x = [v; u]`` of length ``2 n`` (eq. 15).
    rest : (n,) or (n, k) float64, optional
        Rest shape ``u_rest`` the elastic forces pull toward (default 0).  A ``(n,)`` rest shape is
        shared by all ``k`` columns of the state.
    process_noise : float or (n,) float64, >= 0
        White-noise intensity ``q`` (variance per unit time) driving ``u'`` (massless) or ``v'``.
    solver_options : dict, optional
        Options for the :class:`surfkf.solve.MapSolver` that applies ``Phi`` (``method``, ``order``,
        ``coordinates``, ``rtol``...); default ``{'rtol': 1e-10}``.

    Notes
    -----
    Discretization is implicit Euler (module docstring: why); ``transition(dt)`` is cached for the
    last ``dt`` used, since frames usually arrive at a fixed rate.

    References
    ----------
    Szeliski & Terzopoulos, eqs. (14), (15), (16), (23).
    """

    def __init__(self, K_F, *, damping, mass=None, rest=None, process_noise=0.0, solver_options=None):
        self.K_F = _as_stiffness(K_F, "K_F")
        n = self.K_F.shape[0]
        self.n = n
        self.damping = _per_node(damping, n, "damping", allow_zero=False)
        self.mass = None if mass is None else _per_node(mass, n, "mass", allow_zero=False)
        self.rest = None if rest is None else _as_state(rest, n, "rest")
        self.process_noise = _per_node(process_noise, n, "process_noise", allow_zero=True)
        opts = {"rtol": 1e-10}
        opts.update(dict(solver_options or {}))
        self.solver_options = opts
        self._cache: Transition | None = None

    @property
    def order(self) -> int:
        """1 for the massless form (eq. 16), 2 with a mass (eq. 15)."""
        return 1 if self.mass is None else 2

    @property
    def state_size(self) -> int:
        """``N``: ``n`` (massless) or ``2 n`` (``[v; u]``)."""
        return self.n * self.order

    @property
    def position_slice(self) -> slice:
        """Rows of the state holding the positions ``u``."""
        return slice(self.state_size - self.n, self.state_size)

    def rest_state(self, k: int | None = None) -> np.ndarray:
        """Rest state ``[0; u_rest]`` (or ``u_rest``) shaped ``(N,)`` or ``(N, k)``."""
        shape = (self.state_size,) if k is None else (self.state_size, k)
        x = np.zeros(shape)
        if self.rest is not None:
            r = self.rest
            if k is not None and r.ndim == 1:
                r = np.repeat(r[:, None], k, axis=1)
            elif k is None and r.ndim == 2:
                raise InputError(f"rest: has {r.shape[1]} columns but the state has none")
            if k is not None and r.shape[1] != k:
                raise InputError(f"rest: has {r.shape[1]} columns, the state has {k}")
            x[self.position_slice] = r
        return x

    def transition(self, dt) -> Transition:
        """The discrete transition ``Phi(dt)`` (cached for the last ``dt``).

        Parameters
        ----------
        dt : float, >= 0

        Returns
        -------
        Transition
            Apply with ``Phi @ x``; ``Phi.inverse`` is the sparse ``Phi^-1``.
        """
        dt = as_positive(dt, "dt", allow_zero=True)
        if self._cache is None or self._cache.dt != dt:
            self._cache = Transition(self, dt)
        return self._cache

    def predict_mean(self, x, dt) -> np.ndarray:
        """Propagate a state over ``dt``: ``x_rest + Phi (x - x_rest)``.

        Parameters
        ----------
        x : (N,) or (N, k) float64
            State (``u``, or ``[v; u]`` with a mass).
        dt : float, >= 0

        Returns
        -------
        (N,) or (N, k) float64
            New array; ``x`` is not modified.
        """
        x = _as_state(x, self.state_size, "x")  # a copy
        Phi = self.transition(dt)
        if Phi._identity:  # no motion (dt = 0, or a massless random walk): the state, not x_rest + (x - x_rest)
            return x
        xr = self.rest_state(None if x.ndim == 1 else x.shape[1])
        # x_{k+1} = x_rest + Phi (x_k - x_rest)    (the scheme is linear in u - u_rest and v)
        return xr + Phi @ (x - xr)

    def discrete_noise(self, dt) -> sp.csr_matrix:
        """Discrete process-noise covariance ``Q_d(dt)`` (module docstring: which integral).

        Returns
        -------
        (N, N) scipy.sparse.csr_matrix
            ``dt diag(q)`` (massless) or ``[[q dt, q dt^2/2], [q dt^2/2, q dt^3/3]]`` per node.
        """
        dt = as_positive(dt, "dt", allow_zero=True)
        q = self.process_noise
        if self.mass is None:
            # Q_d = integral_0^dt q ds
            return sp.diags(q * dt).tocsr()
        D = sp.diags
        # Q_d = integral_0^dt e^{F0 s} Q e^{F0^T s} ds,  F0 = [[0, 0], [I, 0]] (free particle)
        return sp.bmat(
            [[D(q * dt), D(q * dt**2 / 2)], [D(q * dt**2 / 2), D(q * dt**3 / 3)]], format="csr"
        )

    def position_noise(self, dt) -> np.ndarray:
        """Diagonal of ``Q_d``'s position block, ``(n,)``: the variance the positions gain per step."""
        dt = as_positive(dt, "dt", allow_zero=True)
        q = self.process_noise
        return q * dt if self.mass is None else q * dt**3 / 3

    def mechanical_energy(self, x) -> float:
        """``1/2 (u - u_rest)^T K_F (u - u_rest) + 1/2 v^T M v`` summed over columns.

        Non-increasing along the discrete trajectory without forcing (implicit Euler is
        dissipative), which the stability tests check.
        """
        x = _as_state(x, self.state_size, "x")
        w = x - self.rest_state(None if x.ndim == 1 else x.shape[1])
        u = w[self.position_slice]
        e = 0.5 * float(np.sum(u * (self.K_F @ u)))
        if self.mass is not None:
            v = w[: self.n]
            e += 0.5 * float(np.sum(_cols(v * v, self.mass)))
        return e


# ---------------------------------------------------------------------------------------------
# choosing the damping from a relaxation time
# ---------------------------------------------------------------------------------------------


def smoothest_mode_eigenvalue(K, damping=1.0, *, null_tol=1e-9, k=8) -> float:
    """Smallest non-zero generalized eigenvalue ``lam`` of ``K v = lam C v``.

    The smoothest non-rigid mode of the model: with damping ``C`` it relaxes with time constant
    ``1 / lam`` (massless form), slower than every other mode.

    Parameters
    ----------
    K : (n, n) sparse symmetric PSD
        Stiffness.
    damping : float or (n,) float64
        Diagonal ``C`` (1 gives the eigenvalue of ``K`` itself).
    null_tol : float
        Eigenvalues below ``null_tol * lam_max`` count as null space (rigid modes).
    k : int
        Number of low eigenvalues examined (must exceed the null-space dimension).

    Returns
    -------
    float

    Raises
    ------
    InputError
        ``K`` is zero, or all of the ``k`` lowest eigenvalues are null.

    Notes
    -----
    Shift-invert Lanczos (``scipy.sparse.linalg.eigsh``) with a sparse factorization: fine for a
    few 1e5 unknowns in 2-D; call once at setup.
    """
    K = _as_stiffness(K, "K")
    n = K.shape[0]
    c = _per_node(damping, n, "damping", allow_zero=False)
    if K.nnz == 0 or abs(K).max() == 0:
        raise InputError("K: is zero; it has no non-trivial relaxation mode")
    Cih = sp.diags(1.0 / np.sqrt(c))
    B = (Cih @ K @ Cih).tocsc()
    # Gershgorin bound on lam_max (for the null threshold)
    lam_max = float(abs(B).sum(axis=1).max())
    if n <= 400:
        lam = np.linalg.eigvalsh(B.toarray())
    else:
        kk = min(k, n - 2)
        shift = -1e-6 * lam_max  # negative: B - shift I is SPD, so the factorization is safe
        lam = spla.eigsh(B, k=kk, sigma=shift, which="LM", return_eigenvectors=False)
    lam = np.sort(lam)
    nontrivial = lam[lam > null_tol * lam_max]
    if nontrivial.size == 0:
        raise InputError(f"K: the {lam.size} lowest eigenvalues are all null; increase k")
    return float(nontrivial[0])


def wave_eigenvalue(K, coordinates, wavelength, damping=1.0) -> float:
    """Stiffness eigenvalue of a plane wave of the given wavelength (Rayleigh quotient).

    ``lam = (w^T K w) / (w^T C w)`` averaged over cosine and sine waves along each coordinate
    axis.  Exact for the Fourier modes of periodic grids (wavelength dividing the period);
    a good estimate elsewhere, away from boundaries.

    Parameters
    ----------
    K : (n, n) sparse symmetric PSD
    coordinates : (n,) or (n, p) float64
        Node coordinates in the same length unit as ``wavelength`` (parametric or spatial).
    wavelength : float, > 0
        Length scale of the mode.
    damping : float or (n,) float64

    Returns
    -------
    float
    """
    K = _as_stiffness(K, "K")
    n = K.shape[0]
    c = _per_node(damping, n, "damping", allow_zero=False)
    X = np.asarray(coordinates, dtype=np.float64)
    if X.ndim == 1:
        X = X[:, None]
    if X.ndim != 2 or X.shape[0] != n or not np.isfinite(X).all():
        raise InputError(f"coordinates: expected finite shape ({n},) or ({n}, p), got {X.shape}")
    L = as_positive(wavelength, "wavelength")
    quotients = []
    for axis in range(X.shape[1]):
        if np.ptp(X[:, axis]) == 0:
            continue  # a flat axis carries no wave
        phase = 2 * np.pi * X[:, axis] / L
        for w in (np.cos(phase), np.sin(phase)):
            den = float(w @ (c * w))
            if den > 0:
                quotients.append(float(w @ (K @ w)) / den)
    if not quotients:
        raise InputError("coordinates: every axis is flat")
    return float(np.mean(quotients))


def relaxation_damping(K, tau, *, dt=None, wavelength=None, coordinates=None) -> float:
    """Uniform damping ``c`` that makes a chosen mode relax with time constant ``tau``.

    A massless mode with stiffness eigenvalue ``lam`` (``K v = lam v``) relaxes as
    ``exp(-t lam / c)``, so ``c = lam tau``.  With ``dt`` given, ``c`` instead makes the implicit
    Euler step reproduce that decay *exactly per frame*: ``1 / (1 + dt lam / c) = exp(-dt / tau)``,
    i.e. ``c = dt lam / expm1(dt / tau)``.  Every rougher mode relaxes faster.

    Parameters
    ----------
    K : (n, n) sparse symmetric PSD
        The dynamics stiffness ``K_F``.
    tau : float, > 0
        Desired relaxation time (same unit as ``dt``, e.g. seconds).
    dt : float, optional
        Frame interval; match the discrete decay per frame.
    wavelength : float, optional
        Use the plane wave of this length scale (needs ``coordinates``) instead of the smoothest
        non-rigid mode.
    coordinates : (n,) or (n, p) float64, optional

    Returns
    -------
    float
        ``c`` for ``LagrangianDynamics(K, damping=c)``.

    Examples
    --------
    Frames 1 s apart; a rest-mode surface must visibly relax within 50 empty frames: with
    ``tau = 10`` the smoothest mode keeps ``exp(-5) < 1 %`` of its deviation after 50 frames::

        c = relaxation_damping(K_F, tau=10.0, dt=1.0)
    """
    tau = as_positive(tau, "tau")
    if wavelength is None:
        lam = smoothest_mode_eigenvalue(K)
    else:
        if coordinates is None:
            raise InputError("coordinates: needed with wavelength")
        lam = wave_eigenvalue(K, coordinates, wavelength)
    if dt is None:
        # tau = c / lam
        return lam * tau
    dt = as_positive(dt, "dt")
    # 1 / (1 + dt lam / c) = exp(-dt / tau)
    return dt * lam / np.expm1(dt / tau)
