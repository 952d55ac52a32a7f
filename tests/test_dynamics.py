"""Lagrangian system model (eqs. 14-16, 23): implicit Euler transition, stability, noise, damping helpers."""

import numpy as np
import pytest
import scipy.linalg as sla
import scipy.sparse as sp

from kalman_reference import snake_stiffness
from surfkf.dynamics import (
    LagrangianDynamics,
    relaxation_damping,
    smoothest_mode_eigenvalue,
    wave_eigenvalue,
)
from surfkf.errors import InputError

DTS = np.logspace(-3, 6, 10)


def _cycle_eigenvalue(n, j, length=1.0):
    """Eigenvalue of the periodic membrane stiffness (path Laplacian / h) for Fourier mode j."""
    h = length / n
    return 2.0 / h * (1.0 - np.cos(2 * np.pi * j / n))


def _generalized_modes(K, c):
    """Eigenpairs of K v = lam C v (C = diag(c)), C-orthonormal."""
    return sla.eigh(K.toarray(), np.diag(c))


def test_membrane_mode_decays_by_implicit_euler_factor():
    n = 16
    K = snake_stiffness(n)
    s = np.arange(n) / n
    dyn = LagrangianDynamics(K, damping=2.5)
    for j in (1, 3, 8):
        lam = _cycle_eigenvalue(n, j)
        mode = np.cos(2 * np.pi * j * s)
        for dt in (1e-3, 0.7, 1e4):
            out = dyn.transition(dt) @ mode
            # Phi v = v / (1 + dt lam / c): the implicit Euler amplification factor
            np.testing.assert_allclose(out, mode / (1 + dt * lam / 2.5), rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("dt", DTS)
def test_massless_relaxation_bounded_and_monotone_for_any_dt(dt):
    rng = np.random.default_rng(1)
    n = 20
    K = snake_stiffness(n, membrane=1.0, thin_plate=0.05)
    c = 0.5 + rng.random(n)
    rest = rng.standard_normal((n, 2))
    dyn = LagrangianDynamics(K, damping=c, rest=rest)
    lam, V = _generalized_modes(K, c)
    x = rest + rng.standard_normal((n, 2))
    coef0 = V.T @ (c[:, None] * (x - rest))  # modal coordinates (C-orthonormal modes)
    energy = [dyn.mechanical_energy(x)]
    cnorm = [float(np.sum(c[:, None] * (x - rest) ** 2))]
    roundoff = 1e-14 * (1 + dt * lam.max()) * np.abs(coef0).max()  # solves with cond(C + dt K)
    for step in range(1, 6):
        x = dyn.predict_mean(x, dt)
        coef = V.T @ (c[:, None] * (x - rest))
        # every mode shrinks by (1 + dt lam)^-step, keeping its sign: monotone relaxation
        np.testing.assert_allclose(coef, coef0 / (1 + dt * lam[:, None]) ** step, rtol=1e-8, atol=roundoff)
        energy.append(dyn.mechanical_energy(x))
        cnorm.append(float(np.sum(c[:, None] * (x - rest) ** 2)))
    assert np.all(np.diff(energy) <= 1e-12 * energy[0])
    assert np.all(np.diff(cnorm) <= 1e-12 * cnorm[0])
    assert np.isfinite(x).all()


@pytest.mark.parametrize("dt", [1e-3, 1.0, 1e6])
def test_rest_shape_rigid_modes_and_centroid_are_kept(dt):
    rng = np.random.default_rng(2)
    n = 24
    K = snake_stiffness(n, membrane=1.0, thin_plate=0.1)
    c = 0.5 + rng.random(n)
    rest = rng.standard_normal(n)
    dyn = LagrangianDynamics(K, damping=c, rest=rest)
    roundoff = 1e-14 * (1 + dt * abs(K).sum(axis=1).max() / c.min())  # cond(C + dt K) bound
    np.testing.assert_allclose(dyn.predict_mean(rest, dt), rest, atol=1e-12)
    # constants are the null space of a closed snake's stiffness: a translated rest shape stays put
    np.testing.assert_allclose(dyn.predict_mean(rest + 3.0, dt), rest + 3.0, atol=3 * roundoff)
    x = rng.standard_normal(n)
    y = dyn.predict_mean(x, dt)
    # 1^T C u is conserved (K 1 = 0), so the relaxed shape is the rest shape moved to that centroid
    assert abs(c @ y - c @ x) <= 1e-12 + roundoff * np.abs(c).sum()
    if dt == 1e6:
        shift = (c @ (x - rest)) / c.sum()
        np.testing.assert_allclose(y, rest + shift, atol=1e-4)


def test_first_order_convergence_to_exact_flow():
    """Implicit Euler converges to expm(F t) with order 1: halving dt halves the error."""
    rng = np.random.default_rng(3)
    n = 12
    K = snake_stiffness(n, membrane=1.0) * 1e-2
    c = 0.5 + rng.random(n)
    dyn = LagrangianDynamics(K, damping=c)
    x0 = rng.standard_normal(n)
    F = -np.diag(1 / c) @ K.toarray()
    T = 1.0
    exact = sla.expm(F * T) @ x0
    errs = []
    for steps in (8, 16, 32, 64):
        x = x0
        for _ in range(steps):
            x = dyn.predict_mean(x, T / steps)
        errs.append(np.linalg.norm(x - exact))
    rates = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    np.testing.assert_allclose(rates, 1.0, atol=0.1)


@pytest.mark.parametrize("mass", [None, 0.3])
def test_inverse_transition_is_sparse_inverse(mass):
    rng = np.random.default_rng(4)
    n = 10
    K = snake_stiffness(n, membrane=1.0, thin_plate=0.02)
    dyn = LagrangianDynamics(K, damping=0.5 + rng.random(n), mass=mass)
    for dt in (1e-2, 3.0, 1e3):
        Phi = dyn.transition(dt)
        assert sp.issparse(Phi.inverse) and Phi.shape == (dyn.state_size,) * 2
        err = np.abs(Phi.inverse @ Phi.todense() - np.eye(dyn.state_size)).max()
        assert err < 1e-8
        x = rng.standard_normal(dyn.state_size)
        np.testing.assert_allclose(Phi.aslinearoperator() @ x, Phi @ x, rtol=1e-14)


@pytest.mark.parametrize("dt", DTS)
def test_second_order_energy_never_increases(dt):
    rng = np.random.default_rng(5)
    n = 16
    K = snake_stiffness(n, membrane=1.0, thin_plate=0.02)
    dyn = LagrangianDynamics(K, damping=0.1 * (0.5 + rng.random(n)), mass=1.0 + rng.random(n))
    x = rng.standard_normal(2 * n)
    e = [dyn.mechanical_energy(x)]
    for _ in range(8):
        x = dyn.predict_mean(x, dt)
        e.append(dyn.mechanical_energy(x))
    # backward Euler dissipates: E_{k+1} - E_k = -dt v^T C v - |dv|_M^2 / 2 - |du|_K^2 / 2 <= 0
    assert np.all(np.diff(e) <= 1e-10 * e[0])
    assert np.isfinite(x).all()


def test_massless_limit_of_second_order_form():
    rng = np.random.default_rng(6)
    n = 14
    K = snake_stiffness(n, membrane=1.0, thin_plate=0.05)
    c = 0.5 + rng.random(n)
    rest = rng.standard_normal(n)
    first = LagrangianDynamics(K, damping=c, rest=rest)
    u = rng.standard_normal(n)
    for dt in (1e-2, 1.0, 1e3):
        target = first.predict_mean(u, dt)
        errs = []
        for eps in (1e-4, 1e-5, 1e-10):
            second = LagrangianDynamics(K, damping=c, mass=eps, rest=rest)
            x = second.predict_mean(np.concatenate([np.zeros(n), u]), dt)
            errs.append(np.abs(x[n:] - target).max())
        # the u-update of the second-order scheme tends to the massless scheme linearly in M
        assert 5 < errs[0] / errs[1] < 20
        assert errs[2] < 1e-7 * (1 + np.abs(target).max())


def test_discrete_noise_is_the_free_particle_integral():
    n, dt = 3, 0.7
    q = np.array([0.5, 1.0, 2.0])
    K = snake_stiffness(n)
    Qm = LagrangianDynamics(K, damping=1.0, process_noise=q).discrete_noise(dt).toarray()
    np.testing.assert_allclose(Qm, np.diag(q * dt), rtol=1e-14)
    dyn = LagrangianDynamics(K, damping=1.0, mass=2.0, process_noise=q)
    Q = dyn.discrete_noise(dt).toarray()
    # integral_0^dt e^{F0 s} G q G^T e^{F0^T s} ds with F0 = [[0,0],[I,0]], G = [I; 0] (Simpson);
    # F0 is nilpotent, so e^{F0 s} = I + F0 s exactly
    F0 = np.block([[np.zeros((n, n)), np.zeros((n, n))], [np.eye(n), np.zeros((n, n))]])
    Qc = np.zeros((2 * n, 2 * n))
    Qc[:n, :n] = np.diag(q)
    s = np.linspace(0, dt, 201)
    E = np.eye(2 * n) + s[:, None, None] * F0
    vals = E @ Qc @ np.transpose(E, (0, 2, 1))
    w = np.ones(s.size)
    w[1:-1:2], w[2:-1:2] = 4, 2
    ref = np.tensordot(w, vals, 1) * (s[1] - s[0]) / 3
    np.testing.assert_allclose(Q, ref, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(dyn.position_noise(dt), np.diag(Q)[n:], rtol=1e-14)


def test_smoothest_mode_and_wave_eigenvalues_are_analytic():
    for n in (40, 600):  # dense path and shift-invert Lanczos path
        K = snake_stiffness(n)
        np.testing.assert_allclose(smoothest_mode_eigenvalue(K), _cycle_eigenvalue(n, 1), rtol=1e-8)
        np.testing.assert_allclose(smoothest_mode_eigenvalue(K, 4.0), _cycle_eigenvalue(n, 1) / 4, rtol=1e-8)
    n = 40
    K = snake_stiffness(n)
    s = np.arange(n) / n
    for j in (1, 2, 5):
        np.testing.assert_allclose(wave_eigenvalue(K, s, 1.0 / j), _cycle_eigenvalue(n, j), rtol=1e-10)


def test_relaxation_damping_gives_the_requested_time_constant():
    n = 32
    K = snake_stiffness(n, membrane=1.0, thin_plate=0.01)
    s = np.arange(n) / n
    lam1 = smoothest_mode_eigenvalue(K)
    tau = 10.0
    np.testing.assert_allclose(relaxation_damping(K, tau), lam1 * tau, rtol=1e-12)
    c = relaxation_damping(K, tau, dt=1.0)
    dyn = LagrangianDynamics(K, damping=c)
    mode = np.cos(2 * np.pi * s)  # the smoothest mode of a closed snake
    x = mode.copy()
    for _ in range(50):
        x = dyn.predict_mean(x, 1.0)
    # frames 1 s apart: after 50 empty frames exactly exp(-50 / tau) of the smoothest mode is left
    np.testing.assert_allclose(x, np.exp(-50 / tau) * mode, rtol=1e-8, atol=1e-12)
    # ... and of any deviation with zero mean at most that much (rougher modes relax faster)
    rng = np.random.default_rng(7)
    y0 = rng.standard_normal(n)
    y0 -= y0.mean()
    y = y0
    for _ in range(50):
        y = dyn.predict_mean(y, 1.0)
    assert np.linalg.norm(y) <= np.exp(-50 / tau) * np.linalg.norm(y0) * (1 + 1e-9)
    # a length scale instead of the smoothest mode
    c4 = relaxation_damping(K, tau, wavelength=0.25, coordinates=s)
    np.testing.assert_allclose(c4, wave_eigenvalue(K, s, 0.25) * tau, rtol=1e-12)


def test_columns_share_the_matrices_and_rest_broadcasts():
    rng = np.random.default_rng(8)
    n = 12
    K = snake_stiffness(n, membrane=1.0, thin_plate=0.05)
    rest = rng.standard_normal(n)
    dyn = LagrangianDynamics(K, damping=1.3, rest=rest)
    X = rng.standard_normal((n, 3))
    Y = dyn.predict_mean(X, 0.4)
    for j in range(3):
        np.testing.assert_allclose(Y[:, j], dyn.predict_mean(X[:, j], 0.4), rtol=1e-12)
    X_copy = X.copy()
    dyn.predict_mean(X, 0.4)
    np.testing.assert_array_equal(X, X_copy)  # inputs are not mutated


def test_zero_stiffness_is_a_random_walk():
    n = 5
    dyn = LagrangianDynamics(sp.csr_matrix((n, n)), damping=1.0, process_noise=0.2)
    x = np.arange(n, dtype=float)
    np.testing.assert_array_equal(dyn.predict_mean(x, 123.0), x)
    np.testing.assert_allclose(dyn.discrete_noise(2.0).diagonal(), 0.4)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(damping=0.0), "damping"),
        (dict(damping=-1.0), "damping"),
        (dict(damping=np.ones(3)), "damping"),
        (dict(damping=1.0, mass=0.0), "mass"),
        (dict(damping=1.0, process_noise=-1.0), "process_noise"),
        (dict(damping=1.0, rest=np.ones(4)), "rest"),
        (dict(damping=1.0, rest=np.full(6, np.nan)), "rest"),
    ],
)
def test_invalid_parameters_raise(kwargs, match):
    K = snake_stiffness(6)
    with pytest.raises(InputError, match=match):
        LagrangianDynamics(K, **kwargs)


def test_invalid_matrices_and_steps_raise():
    K = snake_stiffness(6).tolil()
    K[0, 1] += 1.0  # not symmetric, on a symmetric pattern
    with pytest.raises(InputError, match="symmetric"):
        LagrangianDynamics(K.tocsr(), damping=1.0)
    K = snake_stiffness(6).tolil()
    K[0, 3] = 1e-3  # an entry on one side only
    with pytest.raises(InputError, match="symmetric"):
        LagrangianDynamics(K.tocsr(), damping=1.0)
    K = sp.csr_matrix(snake_stiffness(6))  # row 5 couples 0, 4, 5
    Z = sp.csr_matrix((np.r_[K.data, 0.0], np.r_[K.indices, 2], np.r_[K.indptr[:-1], K.nnz + 1]), shape=K.shape)
    assert Z.nnz == K.nnz + 1 and Z[5, 2] == 0.0
    LagrangianDynamics(Z, damping=1.0)  # a stored zero on one side only: symmetric all the same
    with pytest.raises(InputError, match="K_F"):
        LagrangianDynamics(np.eye(3), damping=1.0)
    dyn = LagrangianDynamics(snake_stiffness(6), damping=1.0)
    with pytest.raises(InputError, match="dt"):
        dyn.transition(-1.0)
    with pytest.raises(InputError, match="x"):
        dyn.predict_mean(np.ones(5), 1.0)
    with pytest.raises(InputError, match="zero"):
        smoothest_mode_eigenvalue(sp.csr_matrix((4, 4)))
    with pytest.raises(InputError, match="coordinates"):
        relaxation_damping(snake_stiffness(6), 1.0, wavelength=0.5)


def test_a_transition_that_does_not_move_returns_the_state_itself():
    """``K_F = 0`` (massless random walk) or ``dt = 0``: ``predict_mean`` is ``x``, bit for bit.

    Not ``x_rest + (x - x_rest)``, which rounds where the rest state is not zero.
    """
    n = 12
    rng = np.random.default_rng(4)
    rest = rng.standard_normal(n) * 1e3
    x = 0.1 + rng.standard_normal(n) * 1e-3  # far from the rest state: x - x_rest rounds
    assert not np.array_equal(rest + (x - rest), x)  # the rounding the shortcut avoids
    for K, dt in ((sp.csr_matrix((n, n)), 1.0), (snake_stiffness(n), 0.0)):
        dyn = LagrangianDynamics(K, damping=1.0, rest=rest)
        y = dyn.predict_mean(x, dt)
        assert np.array_equal(y, x) and not np.shares_memory(y, x)
    moving = LagrangianDynamics(snake_stiffness(n), damping=1.0, rest=rest).predict_mean(x, 1.0)
    assert not np.array_equal(moving, x)
