"""Information-form Kalman filter (eqs. 25-29): exactness against the textbook filter and the batch MAP,
the paper's rest/sticky behaviours (Figs. 2f, 3b), and the diagonal approximation's sanity."""

import numpy as np
import pytest
import scipy.sparse as sp

from kalman_reference import (
    KalmanFilter,
    batch_map,
    compare_diagonal,
    grid_bilinear,
    grid_nodes,
    grid_stiffness2,
    snake_interpolation,
    snake_stiffness,
)
from surfkf.dynamics import LagrangianDynamics, relaxation_damping
from surfkf.errors import InputError
from surfkf.kalman import InformationKalmanFilter, UpdateInfo, memory_model
from surfkf.solve import map_system, spd_solve


def _relerr(a, b):
    return np.abs(np.asarray(a) - np.asarray(b)).max() / np.abs(np.asarray(b)).max()


def _random_frame(rng, n, k, m_max=6):
    m = int(rng.integers(0, m_max + 1))
    H = snake_interpolation(n, rng.random(m))
    rinv = 1.0 / (0.1 + rng.random(m))
    d = rng.standard_normal((m, k)) if k else rng.standard_normal(m)
    return H, rinv, d


# ---------------------------------------------------------------------------------------------
# (a) exact modes against the covariance-form reference
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("mass", [None, "random"])
def test_dense_mode_equals_textbook_filter_with_dynamics_and_noise(mass):
    rng = np.random.default_rng(10)
    n, k = 12, 2
    K = snake_stiffness(n, membrane=1.0, thin_plate=0.01)
    dyn = LagrangianDynamics(
        K,
        damping=1.0 + rng.random(n),
        mass=None if mass is None else 0.5 + rng.random(n),
        rest=rng.standard_normal((n, k)),
        process_noise=0.1 * rng.random(n),
    )
    kf = InformationKalmanFilter(0.3 * K, dyn, rng.standard_normal((n, k)), 0.5 + rng.random(n), information="dense")
    N = dyn.state_size
    ref = KalmanFilter(kf.state, np.linalg.inv(kf.information_matrix().toarray()))
    xr = dyn.rest_state(k)
    for _ in range(10):
        dt = float(10 ** rng.uniform(-1.5, 0.3))
        Phi = dyn.transition(dt).todense()
        kf.predict(dt)
        ref.predict(Phi, dyn.discrete_noise(dt).toarray(), b=xr - Phi @ xr)
        H, rinv, d = _random_frame(rng, n, k)
        kf.update(H, rinv, d)
        Hx = np.zeros((H.shape[0], N))
        Hx[:, N - n :] = H.toarray()
        ref.update(d, Hx, np.diag(1.0 / rinv))
        P = np.linalg.inv(kf.information_matrix().toarray())
        assert _relerr(kf.state, ref.x) < 1e-8
        assert _relerr(P, ref.P) < 1e-8


@pytest.mark.parametrize("information", ["sparse", "dense"])
def test_static_filter_without_noise_equals_textbook_filter(information):
    rng = np.random.default_rng(11)
    n = 15
    K = snake_stiffness(n, membrane=1.0, thin_plate=0.02)
    S0 = sp.diags(0.2 + rng.random(n)) + 0.05 * snake_stiffness(n)  # a sparse, non-diagonal S0
    u0 = rng.standard_normal(n)
    kf = InformationKalmanFilter(K, None, u0, S0, information=information)
    ref = KalmanFilter(u0, np.linalg.inv((K + S0).toarray()))
    for _ in range(10):
        kf.predict(1.0)  # static: Phi = I, Q = 0
        H, rinv, d = _random_frame(rng, n, None)
        kf.update(H, rinv, d)
        ref.update(d, H.toarray(), np.diag(1.0 / rinv))
        assert _relerr(kf.mean, ref.x) < 1e-8
        assert _relerr(np.linalg.inv(kf.information_matrix().toarray()), ref.P) < 1e-8


# ---------------------------------------------------------------------------------------------
# (b) sequential fusion of static scans = batch MAP
# ---------------------------------------------------------------------------------------------


def _scans(rng, n, count, k=None, m=8):
    scans = []
    for _ in range(count):
        H = snake_interpolation(n, rng.random(m))
        d = rng.standard_normal((m, k)) if k else rng.standard_normal(m)
        scans.append((H, 1.0 / (0.05 + rng.random(m)), d))
    return scans


@pytest.mark.parametrize("information", ["sparse", "dense"])
def test_sequential_fusion_equals_batch_map(information):
    rng = np.random.default_rng(12)
    n, k = 30, 3
    K = snake_stiffness(n, membrane=1.0, thin_plate=0.01)
    S0 = 1e-3
    u0 = rng.standard_normal((n, k))
    scans = _scans(rng, n, 6, k)
    kf = InformationKalmanFilter(K, None, u0, S0, information=information)
    for H, rinv, d in scans:
        kf.step(1.0, H, rinv, d)
    u_batch, S_batch = batch_map(K + S0 * sp.identity(n), u0, scans)
    assert _relerr(kf.mean, u_batch) < 1e-8
    assert _relerr(kf.information_matrix().toarray(), S_batch) < 1e-12
    # the same batch MAP through surfkf.solve.map_system (eq. 12 with the prior's rest = u0)
    H_all = sp.vstack([s[0] for s in scans])
    A, b = map_system(K + S0 * sp.identity(n), H_all, np.concatenate([s[1] for s in scans]),
                      np.concatenate([s[2] for s in scans]), rest=u0)
    assert _relerr(kf.mean, spd_solve(A, b)) < 1e-8


def test_sequential_fusion_with_multigrid_and_hierarchy_reuse():
    """30 x 30 grid membrane, Ruge-Stuben AMG built on frame 1 and reused: still the batch MAP."""
    rng = np.random.default_rng(13)
    shape = (30, 30)
    h = 1.0 / 29
    K = grid_stiffness2(shape, 1, spacing=h)
    n = K.shape[0]
    u0 = np.zeros(n)
    scans = []
    for f in range(5):
        P = rng.random((200, 2))
        z = np.sin(3 * P[:, 0] + f) * P[:, 1] + 0.01 * rng.standard_normal(200)
        scans.append((grid_bilinear(shape, P, spacing=h), np.full(200, 1e2), z))
    kf = InformationKalmanFilter(K, None, u0, 1e-2, information="sparse", method="rs", rtol=1e-12)
    infos = [kf.update(*s) for s in scans]
    assert all(i.method == "rs" and i.converged and i.iterations > 0 for i in infos)
    A, b = map_system(K + 1e-2 * sp.identity(n), sp.vstack([s[0] for s in scans]),
                      np.concatenate([s[1] for s in scans]), np.concatenate([s[2] for s in scans]))
    assert _relerr(kf.mean, spd_solve(A, b)) < 1e-8
    # a warm start at the answer needs (almost) no iterations
    kf2 = InformationKalmanFilter(K, None, u0, 1e-2, information="sparse", method="rs", rtol=1e-10)
    A1, b1 = map_system(K + 1e-2 * sp.identity(n), *scans[0])
    cold = kf2.update(*scans[0]).iterations
    kf3 = InformationKalmanFilter(K, None, u0, 1e-2, information="sparse", method="rs", rtol=1e-10)
    warm = kf3.update(*scans[0], x0=spd_solve(A1, b1)).iterations
    assert warm <= 1 < cold


def test_a_solver_built_beforehand_serves_the_updates_as_one_built_on_the_first_frame():
    """prepare_solver(solver=...): a hierarchy for the prior at unit weight, scaled (MapSolver.scaled)."""
    from surfkf.kalman import update_solver

    rng = np.random.default_rng(14)
    shape = (30, 30)
    K = grid_stiffness2(shape, 1, spacing=1.0 / 29)
    n = K.shape[0]
    P = rng.random((200, 2))
    scan = (grid_bilinear(shape, P, spacing=1.0 / 29), np.full(200, 1e2), np.sin(3 * P[:, 0]) * P[:, 1])
    w = 0.125  # a power of two: nothing rounds, the hierarchies must be equal
    options = dict(method="sa", direct_threshold=0, rtol=1e-10)
    kf = InformationKalmanFilter(w * K, None, np.zeros(n), 1e-2, **options)
    unit = update_solver((K + 1e-3 * sp.identity(n)).tocsr(), K, method="sa", direct_threshold=0, rtol=1e-10)
    kf.prepare_solver(solver=unit.scaled(w))
    assert kf._solver.ml.levels[0].P is unit.ml.levels[0].P
    ref = InformationKalmanFilter(w * K, None, np.zeros(n), 1e-2, **options)
    ref.prepare_solver((w * (K + 1e-3 * sp.identity(n))).tocsr())  # built on the scaled matrix itself
    info, info_ref = kf.update(*scan), ref.update(*scan)
    assert info.method == "sa" and info.converged and info.iterations == info_ref.iterations
    for lv, lr in zip(kf._solver.ml.levels, ref._solver.ml.levels):
        assert abs(lv.A - lr.A).max() <= 1e-12 * abs(lr.A).max()
    A, b = map_system(w * K + 1e-2 * sp.identity(n), *scan)
    assert _relerr(kf.mean, spd_solve(A, b)) < 1e-8
    for bad, msg in ((dict(), "neither"), (dict(A=K, solver=unit), "both"), (dict(solver=K), "MapSolver")):
        with pytest.raises(InputError, match=msg):
            kf.prepare_solver(**bad)
    small = update_solver(sp.identity(4, format="csr"), sp.identity(4, format="csr"))
    with pytest.raises(InputError, match="4"):
        kf.prepare_solver(solver=small)


@pytest.mark.parametrize("information", ["diagonal", "sparse", "dense"])
def test_a_scaled_filter_is_the_filter_of_the_scaled_prior(information):
    """scaled(c): K_s -> c K_s, S' -> c S' with the pattern shared; then the same frames as a filter built on c K_s."""
    rng = np.random.default_rng(15)
    n, c = 30, 2.0**-20  # a power of two: the scaled matrices are exact
    K = snake_stiffness(n, membrane=1.0, thin_plate=0.01)
    s0 = 0.1 + rng.random(n)
    u0 = rng.standard_normal(n)
    dyn = LagrangianDynamics(0.5 * K, damping=2.0, process_noise=1e-3)
    unit = InformationKalmanFilter(K, None, u0, s0, information=information, elements=np.array([[0, 1], [1, 2]]))
    if information == "diagonal":
        unit._positions_of_elements()  # the pattern and the positions, found on the unit filter
    before = unit.snapshot()
    kf = unit.scaled(c, dynamics=dyn)
    ref = InformationKalmanFilter(c * K, dyn, u0, c * s0, information=information)
    assert kf.dynamics is dyn and unit.dynamics is None
    if information == "diagonal":
        assert np.shares_memory(kf._prior_pattern().indices, unit._prior_pattern().indices)
        assert kf._element_pos[0] is kf._prior_pattern() and kf._element_pos[1] is unit._element_pos[1]
    for H, rinv, d in _scans(rng, n, 4):
        kf.step(1.0, H, c * rinv, d)
        ref.step(1.0, H, c * rinv, d)
    assert _relerr(kf.mean, ref.mean) < 1e-12
    assert _relerr(kf.information_matrix().toarray(), ref.information_matrix().toarray()) < 1e-12
    for key, value in unit.snapshot().items():  # the unit filter is unchanged
        np.testing.assert_array_equal(value, before[key])
    for bad, msg in ((dict(c=0.0), "positive"), (dict(c=float("nan")), "positive"), (dict(c="2"), "number"),
                     (dict(c=2.0, dynamics=K), "LagrangianDynamics"),
                     (dict(c=2.0, dynamics=LagrangianDynamics(snake_stiffness(n + 1, membrane=1.0), damping=1.0)), "nodes")):
        with pytest.raises(InputError, match=msg):
            unit.scaled(**bad)


def test_diagonal_mode_first_frame_is_the_exact_map():
    rng = np.random.default_rng(14)
    n = 25
    K = snake_stiffness(n, membrane=1.0, thin_plate=0.01)
    s0 = 0.1 + rng.random(n)
    u0 = rng.standard_normal(n)
    (H, rinv, d), = _scans(rng, n, 1)
    kf = InformationKalmanFilter(K, None, u0, s0, information="diagonal")
    kf.update(H, rinv, d)
    u_batch, _ = batch_map(K + sp.diags(s0), u0, [(H, rinv, d)])
    assert _relerr(kf.mean, u_batch) < 1e-10


# ---------------------------------------------------------------------------------------------
# (c) the paper's behaviours: rest shape vs sticky data (Figs. 2f, 3b)
# ---------------------------------------------------------------------------------------------


def _pentagon(t, centre, angle, radius=1.0):
    """Point at arclength fraction t along a regular pentagon (vertex 0 at ``angle``)."""
    t = np.mod(t, 1.0) * 5
    i = np.floor(t).astype(int)
    f = (t - i)[:, None]
    a0, a1 = angle + 2 * np.pi * i / 5, angle + 2 * np.pi * (i + 1) / 5
    p0 = np.column_stack([np.cos(a0), np.sin(a0)])
    p1 = np.column_stack([np.cos(a1), np.sin(a1)])
    return centre + radius * ((1 - f) * p0 + f * p1)


def _track_pentagon(mode, information="diagonal", n=64, frames=20, empty=50, sigma=0.02, seed=0):
    """A closed snake (n, 2) tracks a translating, rotating pentagon, then loses the data."""
    rng = np.random.default_rng(seed)
    K = snake_stiffness(n, membrane=1.0, thin_plate=1e-3) * 1e-2
    s = np.arange(n) / n
    circle = 0.6 * np.column_stack([np.cos(2 * np.pi * s), np.sin(2 * np.pi * s)])
    K_s, K_F = memory_model(K, mode)
    # tau = 10 frames for the smoothest mode of the full K (frames 1 s apart); K_F = (1 - a) K then
    # relaxes with tau / (1 - a)
    c = relaxation_damping(K, 10.0, dt=1.0)
    dyn = LagrangianDynamics(K_F, damping=c, rest=circle, process_noise=1e-2)
    kf = InformationKalmanFilter(K_s, dyn, circle, 1e-4, information=information)
    errors = []
    for f in range(frames):
        centre, angle = np.array([0.05 * f, 0.02 * f]), 0.03 * f
        t = (np.arange(n) + rng.random(n)) / n  # edge points, attached by their parameter
        d = _pentagon(t, centre, angle) + sigma * rng.standard_normal((n, 2))
        info = kf.step(1.0, snake_interpolation(n, t), np.full(n, sigma**-2), d)
        assert info.residual_rms_after < info.residual_rms_before
        truth = _pentagon(s, centre, angle)
        errors.append(np.sqrt(np.mean(np.sum((kf.mean - truth) ** 2, axis=1))))
    seen = np.sqrt(np.mean(np.sum((kf.mean - truth) ** 2, axis=1)))
    for _ in range(empty):
        kf.predict(1.0)
        info = kf.update(sp.csr_matrix((0, n)), np.zeros(0), np.zeros((0, 2)))  # occluded
        assert info.n_measurements == 0
    after = np.sqrt(np.mean(np.sum((kf.mean - truth) ** 2, axis=1)))
    centred = kf.mean - kf.mean.mean(axis=0)
    to_rest = np.sqrt(np.mean(np.sum((centred - circle) ** 2, axis=1)))
    return np.array(errors), seen, after, to_rest


@pytest.mark.parametrize("information", ["diagonal", "sparse"])
def test_snake_relaxes_in_rest_mode_and_keeps_shape_in_sticky_mode(information):
    err_r, seen_r, after_r, rest_r = _track_pentagon("rest", information)
    err_s, seen_s, after_s, rest_s = _track_pentagon("sticky", information)
    # both track the moving pentagon (radius 1, noise 0.02) while data arrive
    assert err_r[-10:].mean() < 0.12 and err_s[-10:].mean() < 0.12
    # 50 empty frames: rest mode drifts back to its circle, sticky keeps the pentagon
    assert after_r >= 2 * after_s
    assert after_s <= 1.2 * seen_s
    assert rest_r < 0.05 * after_r  # rest: the circle, moved to the snake's centroid
    assert rest_s > 0.3  # sticky: still far from the circle


def test_snake_blend_relaxes_more_slowly():
    *_, rest_full = _track_pentagon("rest", empty=8)
    *_, rest_half = _track_pentagon(0.5, empty=8)
    *_, rest_none = _track_pentagon("sticky", empty=8)
    assert rest_full < rest_half < rest_none


def _bump_surface(mode, frames=8, empty=50, shape=(20, 20), sigma=0.01, noise=1e-2, seed=1):
    rng = np.random.default_rng(seed)
    h = 1.0 / (shape[0] - 1)
    X = grid_nodes(shape, h)
    K = (grid_stiffness2(shape, 1, spacing=h) * 1e-2 + grid_stiffness2(shape, 2, spacing=h) * 1e-4) / sigma**2

    def bump(P):
        return 0.3 * np.exp(-np.sum((P - 0.5) ** 2, axis=1) / (2 * 0.15**2))

    K_s, K_F = memory_model(K, mode)
    # the bump's own length scale relaxes in tau = 10 frames (rougher detail faster)
    c = relaxation_damping(K_F, 10.0, dt=1.0, wavelength=0.6, coordinates=X) if abs(K_F).max() > 0 else 1.0
    dyn = LagrangianDynamics(K_F, damping=c, process_noise=noise * sigma**2)  # rest shape: flat z = 0
    n = K.shape[0]
    kf = InformationKalmanFilter(K_s, dyn, np.zeros(n), 1e-3 / sigma**2, information="diagonal")
    for _ in range(frames):
        P = rng.random((n, 2))
        z = bump(P) + sigma * rng.standard_normal(n)
        kf.step(1.0, grid_bilinear(shape, P, spacing=h), np.full(n, sigma**-2), z)
    truth = bump(X)
    seen = np.sqrt(np.mean((kf.mean - truth) ** 2))
    for _ in range(empty):
        kf.step(1.0, sp.csr_matrix((0, n)), np.zeros(0), np.zeros(0))
    after = np.sqrt(np.mean((kf.mean - truth) ** 2))
    # bump height above the mean level (massless dynamics conserve the mean: K 1 = 0)
    return seen, after, np.ptp(kf.mean) / np.ptp(truth)


def test_surface_bump_relaxes_in_rest_mode_and_persists_in_sticky_mode():
    seen_r, after_r, peak_r = _bump_surface("rest")
    seen_s, after_s, peak_s = _bump_surface("sticky")
    assert seen_r < 0.03 and seen_s < 0.03  # the bump (height 0.3) was recovered
    assert after_r >= 2 * after_s
    assert after_s <= 1.2 * seen_s
    assert peak_r < 0.3 and peak_s > 0.9  # rest: flattened; sticky: the bump is still there


# ---------------------------------------------------------------------------------------------
# (d) diagonal mode: close to exact (loose sanity bounds; the measured table is in docs/kalman.md)
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("prior", ["membrane", "thin-plate"])
def test_diagonal_mode_is_close_to_exact(prior):
    static = compare_diagonal(prior, 2.0, 0.0, False, frames=5, shape=(8, 8))
    assert static["mean_err"] < 0.15
    assert 0.2 < static["var_ratio"] < 1.0  # row-sum lumping over-states information: var too small
    tracking = compare_diagonal(prior, 2.0, 0.1, True, frames=5, shape=(8, 8))
    assert tracking["mean_err"] < 0.2
    assert 0.5 < tracking["var_ratio"] < 3.0
    # why row sums are the default: the plain diagonal under-weights old data in the smooth modes
    plain = compare_diagonal(prior, 2.0, 0.0, False, frames=5, shape=(8, 8), data_information="diagonal")
    assert static["mean_err"] < 0.6 * plain["mean_err"]
    default = InformationKalmanFilter(snake_stiffness(4), None, np.zeros(4))
    assert default.data_information == "rowsum" and default.information == "diagonal"


def test_rowsum_lumping_keeps_total_information_and_diagonal_keeps_diagonal():
    rng = np.random.default_rng(15)
    n = 20
    K = snake_stiffness(n)
    H, rinv, d = _scans(rng, n, 1)[0]
    W = (H.T @ sp.diags(rinv) @ H).toarray()
    for rule, expect in (("rowsum", W.sum(axis=1)), ("diagonal", np.diag(W))):
        kf = InformationKalmanFilter(K, None, np.zeros(n), 0.5, information="diagonal", data_information=rule)
        kf.update(H, rinv, d)
        np.testing.assert_allclose(kf.time_varying_information().diagonal(), 0.5 + expect, rtol=1e-12)
    # for barycentric H the row sums are H^T r: 1^T S' 1 gains exactly sum(r)
    np.testing.assert_allclose(W.sum(axis=1), H.T @ rinv, rtol=1e-12)


def test_diagonal_process_noise_rule_is_exact_information_form_of_p_plus_q():
    rng = np.random.default_rng(16)
    n = 10
    K = snake_stiffness(n)
    q = 0.1 + rng.random(n)
    s0 = 0.5 + 3 * rng.random(n)
    dyn = LagrangianDynamics(sp.csr_matrix((n, n)), damping=1.0, process_noise=q)
    kf = InformationKalmanFilter(K, dyn, np.zeros(n), s0, information="diagonal")
    kf.predict(0.7)
    # s' <- (1/s' + q dt)^-1 = s' / (1 + q dt s')
    np.testing.assert_allclose(kf.time_varying_information().diagonal(), 1 / (1 / s0 + 0.7 * q), rtol=1e-14)
    kf_sparse = InformationKalmanFilter(K, dyn, np.zeros(n), s0, information="sparse")
    kf_sparse.predict(0.7)
    np.testing.assert_allclose(kf_sparse.time_varying_information().diagonal(), 1 / (1 / s0 + 0.7 * q), rtol=1e-14)


# ---------------------------------------------------------------------------------------------
# interface: empty frames, columns, memory model, validation
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("information", ["diagonal", "sparse", "dense"])
def test_empty_measurement_changes_nothing(information):
    rng = np.random.default_rng(17)
    n = 12
    K = snake_stiffness(n)
    kf = InformationKalmanFilter(K, None, rng.standard_normal((n, 3)), 0.3, information=information)
    kf.update(*_scans(rng, n, 1, 3)[0])
    mean, S = kf.mean.copy(), kf.information_matrix().toarray()
    info = kf.update(sp.csr_matrix((0, n)), np.zeros(0), np.zeros((0, 3)))
    assert isinstance(info, UpdateInfo) and info.n_measurements == 0 and np.isnan(info.residual_rms_before)
    np.testing.assert_array_equal(kf.mean, mean)
    np.testing.assert_array_equal(kf.information_matrix().toarray(), S)


def test_columns_equal_independent_filters():
    rng = np.random.default_rng(18)
    n, k = 16, 3
    K = snake_stiffness(n, membrane=1.0, thin_plate=0.01)
    K_s, K_F = memory_model(K, 0.3)
    rest = rng.standard_normal((n, k))
    u0 = rng.standard_normal((n, k))
    dyn = LagrangianDynamics(K_F, damping=2.0, rest=rest, process_noise=0.05)
    joint = InformationKalmanFilter(K_s, dyn, u0, 0.2)
    singles = [
        InformationKalmanFilter(K_s, LagrangianDynamics(K_F, damping=2.0, rest=rest[:, j], process_noise=0.05),
                                u0[:, j], 0.2)
        for j in range(k)
    ]
    for H, rinv, d in _scans(rng, n, 4, k):
        joint.step(0.5, H, rinv, d)
        for j, kf in enumerate(singles):
            kf.step(0.5, H, rinv, d[:, j])
    np.testing.assert_allclose(joint.mean, np.column_stack([kf.mean for kf in singles]), rtol=1e-10)


def test_memory_model_splits_the_stiffness():
    K = snake_stiffness(10, membrane=1.0, thin_plate=0.1)
    Ks, Kf = memory_model(K, "sticky")
    assert abs(Ks - K).max() == 0 and abs(Kf).max() == 0
    Ks, Kf = memory_model(K, "rest")
    np.testing.assert_allclose(Ks.toarray(), 0.01 * K.toarray())
    np.testing.assert_allclose((Ks + Kf).toarray(), K.toarray(), rtol=1e-14)
    Ks, Kf = memory_model(K, 0.25, rest_fraction=0.05)
    np.testing.assert_allclose(Ks.toarray(), 0.25 * K.toarray())
    np.testing.assert_allclose(memory_model(K, 0.0, rest_fraction=0.05)[0].toarray(), 0.05 * K.toarray())
    for bad in ("stiff", 1.5, -0.1, None, True):
        with pytest.raises(InputError, match="mode"):
            memory_model(K, bad)
    with pytest.raises(InputError, match="rest_fraction"):
        memory_model(K, "rest", rest_fraction=1.0)


def test_mean_is_read_only_and_inputs_are_not_mutated():
    rng = np.random.default_rng(19)
    n = 8
    K = snake_stiffness(n)
    u0 = rng.standard_normal(n)
    u0_copy = u0.copy()
    kf = InformationKalmanFilter(K, None, u0, 1.0)
    H, rinv, d = _scans(rng, n, 1)[0]
    d_copy = d.copy()
    kf.update(H, rinv, d)
    with pytest.raises(ValueError):
        kf.mean[0] = 1.0
    np.testing.assert_array_equal(u0, u0_copy)
    np.testing.assert_array_equal(d, d_copy)


def test_second_order_filter_tracks_positions_and_velocities_in_dense_mode():
    """With a mass and dense information, measurements correct the velocity as well."""
    n = 10
    K = snake_stiffness(n) * 1e-3
    dyn = LagrangianDynamics(K, damping=0.1, mass=1.0, process_noise=1e-4)
    kf = InformationKalmanFilter(K * 0.1, dyn, np.zeros(n), 1e2, information="dense", velocity_information=1.0)
    H = sp.identity(n, format="csr")
    for f in range(1, 30):
        kf.step(1.0, H, np.full(n, 1e4), np.full(n, 0.1 * f))  # every node moves at 0.1 per frame
    np.testing.assert_allclose(kf.velocity, 0.1, rtol=0.05)
    assert kf.information_matrix().shape == (2 * n, 2 * n)


@pytest.mark.parametrize("information", ["diagonal", "sparse"])
def test_second_order_filter_without_cross_information_moves_velocity_by_dynamics_only(information):
    rng = np.random.default_rng(20)
    n = 10
    K = snake_stiffness(n) * 1e-2
    dyn = LagrangianDynamics(K, damping=0.2, mass=1.0, process_noise=1e-3)
    v0 = rng.standard_normal(n)
    kf = InformationKalmanFilter(K, dyn, np.zeros(n), 1.0, information=information, v0=v0)
    assert kf.information_matrix().shape == (n, n)  # positions only
    kf.predict(0.5)
    x_pred = kf.state.copy()
    np.testing.assert_allclose(x_pred, dyn.predict_mean(np.concatenate([v0, np.zeros(n)]), 0.5), rtol=1e-12)
    H, rinv, d = _scans(rng, n, 1)[0]
    kf.update(H, rinv, d)
    np.testing.assert_array_equal(kf.velocity, x_pred[:n])
    assert np.abs(kf.mean - x_pred[n:]).max() > 1e-3
    # position information decays by the white-acceleration noise q dt^3 / 3 per step
    s_before = kf.time_varying_information().diagonal()
    kf.predict(0.5)
    np.testing.assert_allclose(kf.time_varying_information().diagonal(),
                               s_before / (1 + 1e-3 * 0.5**3 / 3 * s_before), rtol=1e-12)


@pytest.mark.parametrize("information", ["diagonal", "sparse", "dense"])
def test_posterior_mean_previews_update_without_changing_the_filter(information):
    rng = np.random.default_rng(21)
    n = 14
    K = snake_stiffness(n, membrane=1.0, thin_plate=0.01)
    dyn = LagrangianDynamics(K * 0.5, damping=1.0, process_noise=0.01)
    kf = InformationKalmanFilter(K * 0.5, dyn, rng.standard_normal((n, 2)), 0.3, information=information)
    kf.predict(1.0)
    mean, S = kf.mean.copy(), kf.information_matrix().toarray()
    scan = _scans(rng, n, 1, 2)[0]
    u, info = kf.posterior_mean(*scan)
    np.testing.assert_array_equal(kf.mean, mean)
    np.testing.assert_array_equal(kf.information_matrix().toarray(), S)
    assert info.n_measurements == scan[0].shape[0]
    kf.update(*scan)
    np.testing.assert_allclose(kf.mean, u, rtol=1e-12)
    assert np.abs(kf.information_matrix().toarray() - S).max() > 0


@pytest.mark.parametrize("information", ["diagonal", "sparse", "dense"])
def test_snapshot_restore_round_trips_through_npz(information, tmp_path):
    rng = np.random.default_rng(22)
    n = 14
    K = snake_stiffness(n, membrane=1.0, thin_plate=0.01)
    dyn = LagrangianDynamics(K * 0.5, damping=1.0, rest=np.zeros((n, 2)), process_noise=0.01)

    def make():
        return InformationKalmanFilter(K * 0.5, dyn, np.ones((n, 2)), 0.3, information=information)

    scans = _scans(rng, n, 4, 2)
    kf = make()
    for scan in scans[:2]:
        kf.step(1.0, *scan)
    np.savez(tmp_path / "kf.npz", **kf.snapshot())
    snap = kf.snapshot()
    kf.step(1.0, *scans[2])
    kf.restore(snap)  # undo
    resumed = make()
    with np.load(tmp_path / "kf.npz") as z:
        resumed.restore(dict(z))
    for f in (kf, resumed):
        for scan in scans[2:]:
            f.step(1.0, *scan)
    reference = make()
    for scan in scans:
        reference.step(1.0, *scan)
    for f in (kf, resumed):
        np.testing.assert_array_equal(f.mean, reference.mean)
        np.testing.assert_array_equal(f.information_matrix().toarray(), reference.information_matrix().toarray())
    other = "dense" if information != "dense" else "diagonal"
    with pytest.raises(InputError, match="information"):
        InformationKalmanFilter(K, dyn, np.ones((n, 2)), 0.3, information=other).restore(snap)
    wrong_columns = InformationKalmanFilter(K, None, np.ones((n, 3)), 0.3, information=information)
    with pytest.raises(InputError, match="state has shape"):
        wrong_columns.restore(snap)
    with pytest.raises(InputError, match="snapshot"):
        make().restore({"information": np.array(information)})


def test_invalid_inputs_raise():
    n = 6
    K = snake_stiffness(n)
    with pytest.raises(InputError, match="information"):
        InformationKalmanFilter(K, None, np.zeros(n), information="full")
    with pytest.raises(InputError, match="data_information"):
        InformationKalmanFilter(K, None, np.zeros(n), data_information="sum")
    with pytest.raises(InputError, match="u0"):
        InformationKalmanFilter(K, None, np.zeros(n + 1))
    with pytest.raises(InputError, match="S0"):
        InformationKalmanFilter(K, None, np.zeros(n), -1.0)
    with pytest.raises(InputError, match="dynamics"):
        InformationKalmanFilter(K, LagrangianDynamics(snake_stiffness(n + 1), damping=1.0), np.zeros(n))
    with pytest.raises(InputError, match="rest"):
        InformationKalmanFilter(K, LagrangianDynamics(K, damping=1.0, rest=np.zeros((n, 3))), np.zeros((n, 2)))
    kf = InformationKalmanFilter(K, None, np.zeros((n, 2)), 1.0)
    H = snake_interpolation(n, [0.1, 0.5])
    with pytest.raises(InputError, match="d"):
        kf.update(H, 1.0, np.zeros(2))  # the mean has 2 columns
    with pytest.raises(InputError, match="H"):
        kf.update(sp.csr_matrix((2, n + 1)), 1.0, np.zeros((2, 2)))
    with pytest.raises(InputError, match="Rinv"):
        kf.update(H, np.array([1.0, -1.0]), np.zeros((2, 2)))
    with pytest.raises(InputError, match="d"):
        kf.update(H, 1.0, np.full((2, 2), np.nan))
    with pytest.raises(InputError, match="dt"):
        kf.predict(-1.0)
    singular = InformationKalmanFilter(K, None, np.zeros(n), 0.0, information="dense")
    with pytest.raises(InputError, match="positive definite"):
        singular.update(sp.csr_matrix((1, n)), 1.0, np.zeros(1))  # a measurement that sees nothing
