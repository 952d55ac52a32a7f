"""Slow, dense references for the Kalman tests, tiny problem builders, and the approximation table.

* :class:`KalmanFilter` -- the textbook discrete Kalman filter in covariance form (x, P, F, Q, H, R;
  ``predict()``/``update(z)``, Joseph-form covariance update), dense, for small problems.
* :func:`batch_map` -- the MAP estimate of all frames at once (eq. 12 with the prior ``S_0``).
* Builders for closed snakes (periodic ``p = 1`` grids) and small height-field grids; they use
  :mod:`surfkf.grid_energy` when it is importable and fall back to the few lines below otherwise.
* :func:`approximation_table` -- how close ``information='diagonal'`` is to the exact filter
  (``python tests/kalman_reference.py`` prints the table of ``docs/kalman.md``).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

# ---------------------------------------------------------------------------------------------
# textbook covariance-form Kalman filter
# ---------------------------------------------------------------------------------------------


class KalmanFilter:
    """Dense discrete Kalman filter in covariance form (filterpy-style names).

    Parameters
    ----------
    x : (N,) or (N, k) float64
        Initial mean; ``k`` columns share ``P`` (independent coordinates, same matrices).
    P : (N, N) float64
        Initial covariance.
    """

    def __init__(self, x, P):
        self.x = np.array(x, dtype=np.float64, copy=True)
        self.P = np.array(P, dtype=np.float64, copy=True)
        N = self.P.shape[0]
        self.F = np.eye(N)
        self.Q = np.zeros((N, N))
        self.H = np.zeros((0, N))
        self.R = np.zeros((0, 0))

    def predict(self, F=None, Q=None, b=None):
        """``x = F x + b``, ``P = F P F^T + Q``."""
        F = self.F if F is None else np.asarray(F, dtype=np.float64)
        Q = self.Q if Q is None else np.asarray(Q, dtype=np.float64)
        # x = F x (+ b)
        self.x = F @ self.x
        if b is not None:
            self.x = self.x + b
        # P = F P F^T + Q
        self.P = F @ self.P @ F.T + Q
        self.P = 0.5 * (self.P + self.P.T)

    def update(self, z, H=None, R=None):
        """Measurement update with ``z = H x + r``, ``r ~ N(0, R)``; Joseph form for ``P``."""
        H = self.H if H is None else np.asarray(H, dtype=np.float64)
        R = self.R if R is None else np.asarray(R, dtype=np.float64)
        if H.shape[0] == 0:
            return
        # y = z - H x
        y = np.asarray(z, dtype=np.float64) - H @ self.x
        # S = H P H^T + R
        S = H @ self.P @ H.T + R
        # K = P H^T S^-1
        K = np.linalg.solve(S, H @ self.P).T
        # x = x + K y
        self.x = self.x + K @ y
        # P = (I - K H) P (I - K H)^T + K R K^T
        IKH = np.eye(self.P.shape[0]) - K @ H
        self.P = IKH @ self.P @ IKH.T + K @ R @ K.T
        self.P = 0.5 * (self.P + self.P.T)


def batch_map(S_prior, u0, frames):
    """MAP of all frames at once: ``(S_0 + sum H^T R^-1 H) u = S_0 u0 + sum H^T R^-1 d`` (eq. 12).

    ``frames`` is a sequence of ``(H, rinv, d)`` with ``rinv : (m,)``.  Returns ``(u, S)`` dense.
    """
    S = np.array(S_prior.toarray() if sp.issparse(S_prior) else S_prior, dtype=np.float64)
    b = S @ np.asarray(u0, dtype=np.float64)
    for H, rinv, d in frames:
        H = H.toarray() if sp.issparse(H) else np.asarray(H)
        S = S + H.T @ (rinv[:, None] * H)
        b = b + H.T @ (rinv[:, None] * d if np.ndim(d) == 2 else rinv * d)
    return np.linalg.solve(S, b), S


# ---------------------------------------------------------------------------------------------
# tiny problem builders (grid_energy when present)
# ---------------------------------------------------------------------------------------------


def _diff_periodic(n, h):
    D = sp.diags([-np.ones(n), np.ones(n - 1)], [0, 1], shape=(n, n), format="lil")
    D[n - 1, 0] = 1.0
    return sp.csr_matrix(D) / h


def snake_stiffness(n, *, membrane=1.0, thin_plate=0.0, length=1.0):
    """Closed-snake stiffness (eq. 2 on a periodic ``p = 1`` grid of ``n`` nodes, spacing ``length/n``).

    ``u^T K u ~ integral w1 u_s^2 + w2 u_ss^2 ds``.
    """
    h = length / n
    try:
        from surfkf.grid_energy import membrane_energy_grid, thin_plate_energy_grid

        K1 = membrane_energy_grid((n,), spacing=h, periodic=True)
        K2 = thin_plate_energy_grid((n,), spacing=h, periodic=True)
    except (ImportError, AttributeError):
        D = _diff_periodic(n, h)
        L = D.T @ D  # minus the second difference, / h^2
        K1 = L * h
        K2 = (L.T @ L) * h
    return (membrane * K1 + thin_plate * K2).tocsr()


def snake_interpolation(n, t):
    """Linear interpolation on a closed snake: row ``j`` samples the parameter ``t_j in [0, 1)``."""
    t = np.mod(np.asarray(t, dtype=np.float64), 1.0)
    try:
        from surfkf.grid_energy import grid_interpolation

        return grid_interpolation((n,), t[:, None], spacing=1.0 / n, periodic=True)
    except (ImportError, AttributeError):
        s = t * n
        i = np.minimum(np.floor(s).astype(int), n - 1)
        f = s - i
        m = t.size
        rows = np.repeat(np.arange(m), 2)
        cols = np.column_stack([i, (i + 1) % n]).ravel()
        vals = np.column_stack([1 - f, f]).ravel()
        return sp.csr_matrix((vals, (rows, cols)), shape=(m, n))


def grid_stiffness2(shape, order, spacing=1.0):
    """Open 2-D grid membrane (order 1) or thin-plate (order 2) stiffness."""
    try:
        from surfkf.grid_energy import membrane_energy_grid, thin_plate_energy_grid

        f = membrane_energy_grid if order == 1 else thin_plate_energy_grid
        return f(shape, spacing=spacing)
    except (ImportError, AttributeError):
        nx, ny = shape
        h = spacing

        def d1(m):
            return sp.diags([-np.ones(m - 1), np.ones(m - 1)], [0, 1], shape=(m - 1, m)) / h

        def d2(m):
            return sp.diags([np.ones(m - 2), -2 * np.ones(m - 2), np.ones(m - 2)], [0, 1, 2], shape=(m - 2, m)) / h**2

        Ix, Iy = sp.identity(nx), sp.identity(ny)
        if order == 1:
            Dx, Dy = sp.kron(d1(nx), Iy), sp.kron(Ix, d1(ny))
            return ((Dx.T @ Dx + Dy.T @ Dy) * h * h).tocsr()
        Dxx, Dyy = sp.kron(d2(nx), Iy), sp.kron(Ix, d2(ny))
        Dxy = sp.kron(d1(nx), d1(ny))
        return ((Dxx.T @ Dxx + 2 * Dxy.T @ Dxy + Dyy.T @ Dyy) * h * h).tocsr()


def grid_bilinear(shape, points, spacing=1.0):
    """Bilinear interpolation matrix from an open 2-D grid to parametric points ``(m, 2)``."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    try:
        from surfkf.grid_energy import grid_interpolation

        return grid_interpolation(shape, points, spacing=spacing)
    except (ImportError, AttributeError):
        nx, ny = shape
        t = points / spacing
        i = np.clip(np.floor(t[:, 0]).astype(int), 0, nx - 2)
        j = np.clip(np.floor(t[:, 1]).astype(int), 0, ny - 2)
        fx, fy = t[:, 0] - i, t[:, 1] - j
        m = points.shape[0]
        rows = np.repeat(np.arange(m), 4)
        cols = np.column_stack([i * ny + j, i * ny + j + 1, (i + 1) * ny + j, (i + 1) * ny + j + 1]).ravel()
        vals = np.column_stack([(1 - fx) * (1 - fy), (1 - fx) * fy, fx * (1 - fy), fx * fy]).ravel()
        return sp.csr_matrix((vals, (rows, cols)), shape=(m, nx * ny))


def grid_nodes(shape, spacing=1.0):
    nx, ny = shape
    X, Y = np.meshgrid(np.arange(nx) * spacing, np.arange(ny) * spacing, indexing="ij")
    return np.column_stack([X.ravel(), Y.ravel()])


# ---------------------------------------------------------------------------------------------
# the approximation table: 'diagonal' against the exact filter
# ---------------------------------------------------------------------------------------------


def _run(kf, frames):
    for dt, H, rinv, d in frames:
        kf.predict(dt)
        kf.update(H, rinv, d)
    return kf


def exact_filter(K_s, dyn, u0, S0, frames):
    """The covariance-form reference run on ``frames``; returns ``(mean, variance)``.

    (The exact *information* form overflows when contracting dynamics run without process noise:
    the information of rough modes grows like ``(1 + dt lam / c)^2`` per frame.)
    """
    n = K_s.shape[0]
    S = K_s.toarray() + S0 * np.eye(n)
    kf = KalmanFilter(u0, np.linalg.inv(S))
    for dt, H, rinv, d in frames:
        if dyn is not None:
            Phi = dyn.transition(dt).todense()
            xr = dyn.rest_state(None if np.ndim(u0) == 1 else np.shape(u0)[1])
            kf.predict(Phi, dyn.discrete_noise(dt).toarray(), b=xr - Phi @ xr)
        kf.update(d, H.toarray(), np.diag(1.0 / rinv))
    return kf.x, np.diag(kf.P)


def _variance(kf):
    S = kf.information_matrix().toarray()
    return np.diag(np.linalg.inv(S))


def compare_diagonal(
    prior="membrane",
    per_node=0.5,
    noise=0.0,
    dynamics=False,
    frames=10,
    shape=(12, 12),
    smoothness=1.0,
    seed=0,
    data_information="rowsum",
    filter_class=None,
):
    """Relative errors of the 'diagonal' filter's final mean and variance against the exact filter.

    A height field on an open 2-D grid (unit square) watches a slowly moving smooth surface;
    each frame samples ``per_node * n`` random points (bilinear springs, noise ``sigma = 0.05``).
    All information is relative to one datum's ``r = 1 / sigma^2``: the prior is
    ``K = smoothness * r * K_unit`` (``K_unit`` with unit mean diagonal), ``S0 = 1e-3 r`` (a weak
    template), the process noise ``q = noise / r`` per frame.  With ``dynamics`` the smoothness is
    split half/half (``memory_model(K, 0.5)``) and the dynamics relax in ``tau = 5`` frames.

    Returns
    -------
    dict with ``mean_err = |u_diag - u_exact| / |u_exact - u0|`` (relative to the exact change),
    ``var_err = median |var_diag / var_exact - 1|``, ``var_max`` (max of the same) and
    ``var_ratio = median(var_diag / var_exact)``.
    """
    from surfkf.dynamics import LagrangianDynamics, relaxation_damping
    from surfkf.kalman import InformationKalmanFilter, memory_model

    rng = np.random.default_rng(seed)
    nx, ny = shape
    h = 1.0 / (nx - 1)
    sigma = 0.05
    r = sigma**-2
    K = grid_stiffness2(shape, 1 if prior == "membrane" else 2, spacing=h)
    K = (smoothness * r / K.diagonal().mean()) * K
    n = nx * ny
    q = noise / r
    if dynamics:
        K_s, K_F = memory_model(K, 0.5)
        c = relaxation_damping(K_F, tau=5.0, dt=1.0)
        dyn = LagrangianDynamics(K_F, damping=c, process_noise=q)
    else:
        K_s = K
        dyn = LagrangianDynamics(K * 0, damping=1.0, process_noise=q) if q > 0 else None
    m = max(1, int(round(per_node * n)))
    seq = []
    for f in range(frames):
        P = rng.random((m, 2))
        z = np.sin(2 * P[:, 0] + 0.1 * f) * np.cos(1.5 * P[:, 1]) + sigma * rng.standard_normal(m)
        seq.append((1.0, grid_bilinear(shape, P, spacing=h), np.full(m, r), z))
    u0 = np.zeros(n)
    S0 = 1e-3 * r
    cls = InformationKalmanFilter if filter_class is None else filter_class
    approx = _run(
        cls(K_s, dyn, u0, S0, information="diagonal", data_information=data_information, method="direct"),
        seq,
    )
    ue, ve = exact_filter(K_s, dyn, u0, S0, seq)
    ua, va = approx.mean, _variance(approx)
    ratio = va / ve
    return {
        "mean_err": float(np.linalg.norm(ua - ue) / np.linalg.norm(ue - u0)),
        "var_err": float(np.median(np.abs(ratio - 1))),
        "var_max": float(np.max(np.abs(ratio - 1))),
        "var_ratio": float(np.median(ratio)),
    }


def approximation_table(seed=0):
    """Rows of the table in ``docs/kalman.md``."""
    rows = []
    for prior in ("membrane", "thin-plate"):
        for per_node in (0.2, 4.0):
            for noise in (0.0, 0.1):
                for dyn in (False, True):
                    for rule in ("rowsum", "diagonal"):
                        r = compare_diagonal(prior, per_node, noise, dyn, seed=seed, data_information=rule)
                        rows.append((prior, per_node, noise, dyn, rule, r))
    return rows


def _transport_diagonal_filter():
    """The alternative to dropping ``-S'F - F^T S'``: keep the diagonal of ``Phi^-T S' Phi^-1``."""
    from surfkf.kalman import InformationKalmanFilter

    class TransportDiagonal(InformationKalmanFilter):
        def predict(self, dt):
            if self.dynamics is not None and dt > 0:
                Finv = self.dynamics.transition(dt).inverse
                # s' <- diag(Phi^-T diag(s') Phi^-1) = sum_j (Phi^-1)_ji^2 s'_j
                self._s = np.asarray(Finv.multiply(Finv).T @ self._s).ravel()
            super().predict(dt)

    return TransportDiagonal


def snake_translation(transport="drop", frames=25, n=48, seed=0, speed=0.04):
    """A closed snake (rest mode, diagonal filter) following a translating circle.

    Returns the RMS node error over the last 10 frames, as a fraction of the distance travelled
    per frame (``speed``).  ``transport='keep'`` uses :func:`_transport_diagonal_filter`.
    """
    from surfkf.dynamics import LagrangianDynamics, relaxation_damping
    from surfkf.kalman import InformationKalmanFilter, memory_model

    rng = np.random.default_rng(seed)
    sigma = 0.02
    s = np.arange(n) / n
    circle = 0.5 * np.column_stack([np.cos(2 * np.pi * s), np.sin(2 * np.pi * s)])
    K = snake_stiffness(n, membrane=1.0, thin_plate=1e-3) * 1e-2
    K_s, K_F = memory_model(K, "rest")
    dyn = LagrangianDynamics(K_F, damping=relaxation_damping(K_F, 10.0, dt=1.0), rest=circle,
                             process_noise=1e-3)
    cls = InformationKalmanFilter if transport == "drop" else _transport_diagonal_filter()
    kf = cls(K_s, dyn, circle, 1e-4, information="diagonal")
    errs = []
    for f in range(frames):
        t = (np.arange(n) + rng.random(n)) / n
        centre = np.array([speed * f, 0.0])
        d = centre + 0.5 * np.column_stack([np.cos(2 * np.pi * t), np.sin(2 * np.pi * t)])
        d = d + sigma * rng.standard_normal(d.shape)
        kf.step(1.0, snake_interpolation(n, t), np.full(n, sigma**-2), d)
        errs.append(np.sqrt(np.mean(np.sum((kf.mean - centre - circle) ** 2, axis=1))))
    return float(np.mean(errs[-10:]) / speed)


def transport_ablation(seed=0):
    """Rows (case, drop, keep) comparing the two treatments of the transport term."""
    rows = []
    for prior in ("membrane", "thin-plate"):
        for per_node in (0.2, 4.0):
            res = {
                "drop": compare_diagonal(prior, per_node, 0.1, True, seed=seed),
                "keep": compare_diagonal(prior, per_node, 0.1, True, seed=seed,
                                         filter_class=_transport_diagonal_filter()),
            }
            rows.append((f"{prior}, {per_node:g} data/node, q r dt = 0.1, dynamics", res["drop"], res["keep"]))
    rows.append(("snake following a translating circle: lag / speed",
                 {"lag": snake_translation("drop", seed=seed)}, {"lag": snake_translation("keep", seed=seed)}))
    return rows


def _print_table():  # pragma: no cover - documentation helper
    print("| prior | data/node/frame | q r dt | dynamics | lumping | mean rel. err | var median rel. err "
          "| var max rel. err | median var ratio |")
    print("|---|---|---|---|---|---|---|---|---|")
    for prior, per_node, noise, dyn, rule, r in approximation_table():
        print(
            f"| {prior} | {per_node:g} | {noise:g} | {'yes' if dyn else 'no'} | {rule} | {r['mean_err']:.3g} | "
            f"{r['var_err']:.3g} | {r['var_max']:.3g} | {r['var_ratio']:.3g} |"
        )


def _print_ablation():  # pragma: no cover - documentation helper
    print("| case | drop: mean err / var ratio | keep diag: mean err / var ratio |")
    print("|---|---|---|")
    for case, drop, keep in transport_ablation():
        if "lag" in drop:
            print(f"| {case} | {drop['lag']:.3g} | {keep['lag']:.3g} |")
        else:
            print(f"| {case} | {drop['mean_err']:.3g} / {drop['var_ratio']:.3g} | "
                  f"{keep['mean_err']:.3g} / {keep['var_ratio']:.3g} |")


if __name__ == "__main__":  # pragma: no cover
    import sys

    _print_ablation() if "ablation" in sys.argv[1:] else _print_table()
