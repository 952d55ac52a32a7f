"""MAP solves (eqs. 12-13): multigrid against direct references, hierarchy reuse, eq. 11 regimes."""

import numpy as np
import pytest
import scipy.sparse as sp

from surfkf.errors import ConvergenceError, InputError
from surfkf.grid_energy import grid_coordinates, grid_interpolation, membrane_energy_grid, thin_plate_energy_grid
from surfkf.solve import DiagonalGalerkin, DirectSolver, MapSolver, VCycle, map_estimate, map_system, pcg, spd_solve


def _problem(n=96, order=1, lam=1e-3, frac=0.2, seed=0):
    rng = np.random.default_rng(seed)
    shape = (n, n)
    h = 1.0 / (n - 1)
    K = (membrane_energy_grid if order == 1 else thin_plate_energy_grid)(shape, spacing=h) * lam
    m = int(frac * n * n)
    pts = rng.random((m, 2))
    H = grid_interpolation(shape, pts, spacing=h)
    d = np.sin(3 * pts[:, 0]) * np.cos(2 * pts[:, 1]) + 0.01 * rng.standard_normal(m)
    return K, H, d, grid_coordinates(shape, h), rng


@pytest.mark.parametrize("order,method", [(1, "rs"), (2, "sa"), (1, "sa")])
def test_multigrid_matches_direct(order, method):
    K, H, d, X, _ = _problem(order=order)
    A, b = map_system(K, H, np.ones(H.shape[0]), d)
    ref = spd_solve(A, b)
    x, info = MapSolver(A, method=method, order=order, coordinates=X, rtol=1e-10).solve(b)
    assert info.converged and info.method == method
    assert np.linalg.norm(x - ref) <= 1e-7 * np.linalg.norm(ref)
    # CG on a good hierarchy: a few dozen iterations at most on this size.
    assert 0 < info.iterations < 60
    assert info.final_residual < 1e-9


def test_thin_plate_needs_near_null_space():
    """Smoothed aggregation with B = {1, x, y} beats the constant-only near-null space."""
    K, H, d, X, _ = _problem(n=96, order=2, lam=1e-2, frac=0.05)
    A, b = map_system(K, H, np.ones(H.shape[0]), d)
    good = MapSolver(A, method="sa", coordinates=X, rtol=1e-8).solve(b)[1]
    poor = MapSolver(A, method="sa", near_null_space=np.ones(A.shape[0]), rtol=1e-8).solve(b)[1]
    assert good.converged
    assert good.iterations < poor.iterations


def test_update_reuses_hierarchy_and_stays_exact():
    K, H, d, X, rng = _problem(order=2)
    m = H.shape[0]
    A1, b1 = map_system(K, H, np.ones(m), d)
    s = MapSolver(A1, method="sa", coordinates=X, rtol=1e-10)
    x1, _ = s.solve(b1)
    P_before = [lvl.P for lvl in s.ml.levels[:-1]]
    # New data term: different stiffnesses and data, same unknowns.
    w2 = rng.uniform(0.5, 4.0, m)
    A2, b2 = map_system(K, H, w2, d + 0.05)
    s.update(A2)
    assert all(a is b for a, b in zip(P_before, [lvl.P for lvl in s.ml.levels[:-1]]))
    x2, info2 = s.solve(b2, x0=x1)
    fresh = MapSolver(A2, method="sa", coordinates=X, rtol=1e-10).solve(b2)[1]
    assert np.linalg.norm(x2 - spd_solve(A2, b2)) <= 1e-7 * np.linalg.norm(x2)
    assert info2.iterations <= 2 * fresh.iterations + 2


def test_multiple_columns_and_warm_start():
    K, H, d, X, _ = _problem(order=1)
    D = np.column_stack([d, 2 * d, -d])
    A, B = map_system(K, H, np.ones(H.shape[0]), D)
    s = MapSolver(A, method="rs", rtol=1e-10)
    Xs, info = s.solve(B)
    assert Xs.shape == B.shape
    assert np.allclose(Xs[:, 1], 2 * Xs[:, 0], rtol=1e-6, atol=1e-9)
    _, warm = s.solve(B, x0=Xs)
    assert warm.iterations <= 3


def test_interpolation_with_few_data_least_squares_with_many():
    """Paper after eq. (11): the same equations interpolate sparse data and least-squares fit dense data."""
    n = 40
    h = 1.0 / (n - 1)
    K = membrane_energy_grid((n,), spacing=h) * 1e-6
    rng = np.random.default_rng(3)
    # Few data, at nodes: reproduced (interpolated) almost exactly.
    idx = np.array([3, 17, 30])
    H = sp.csr_matrix((np.ones(3), (np.arange(3), idx)), shape=(3, n))
    d = np.array([0.3, -1.0, 2.0])
    u, _ = map_estimate(K, H, np.full(3, 1e6), d, method="direct")
    assert np.allclose(H @ u, d, atol=1e-6)
    # In between, the membrane interpolates linearly.
    assert np.allclose(u[3:18], np.linspace(0.3, -1.0, 15), atol=1e-5)
    # Many data: the least-squares solution (H^T H)^-1 H^T d as the prior vanishes.
    m = 2000
    x = rng.random(m)
    H = grid_interpolation((n,), x[:, None], spacing=h)
    d = 1.0 + 2.0 * x + 0.1 * rng.standard_normal(m)
    u, _ = map_estimate(K * 1e-6, H, np.ones(m), d, method="direct")
    ls = np.linalg.lstsq(H.toarray(), d, rcond=None)[0]
    assert np.allclose(u, ls, atol=1e-6)


def test_noisy_plane_error_falls_with_data():
    """RMS error of a fitted plane (height field) falls like 1/sqrt(m).

    The prior weight grows with m so the smoothing (effective degrees of freedom) stays fixed
    while the data information grows: the error then falls at the parametric rate.
    """
    n = 33
    h = 1.0 / (n - 1)
    K0 = thin_plate_energy_grid((n, n), spacing=h) * 1e-2
    rng = np.random.default_rng(7)
    truth = lambda p: 0.2 + 0.5 * p[:, 0] - 0.3 * p[:, 1]  # noqa: E731 - affine: no prior bias
    X = grid_coordinates((n, n), h)
    errs = []
    ms = [2000, 8000, 32000]
    for m in ms:
        e = []
        for rep in range(3):
            p = rng.random((m, 2))
            d = truth(p) + 0.05 * rng.standard_normal(m)
            u, _ = map_estimate(K0 * (m / 2000), grid_interpolation((n, n), p, spacing=h), np.full(m, 400.0), d, method="direct")
            e.append(np.sqrt(np.mean((u - truth(X)) ** 2)))
        errs.append(np.mean(e))
    slope = np.polyfit(np.log(ms), np.log(errs), 1)[0]
    assert -0.7 < slope < -0.35, (errs, slope)


def test_rest_shape_without_data_is_the_solution():
    n = 20
    K = membrane_energy_grid((n, n)) + sp.eye(n * n) * 1e-3
    rest = np.random.default_rng(0).random(n * n)
    H = sp.csr_matrix((0, n * n))
    A, b = map_system(K, H, np.zeros(0), np.zeros(0), rest=rest)
    assert np.allclose(spd_solve(A, b), rest)


def test_bad_inputs_raise_typed_errors():
    K = membrane_energy_grid((5, 5))
    H = sp.eye(25, format="csr")
    with pytest.raises(InputError, match="square"):
        MapSolver(sp.csr_matrix(np.ones((3, 4))))
    with pytest.raises(InputError, match="scipy.sparse"):
        MapSolver(np.eye(3))
    with pytest.raises(InputError, match="method"):
        MapSolver(K + H, method="magic")
    with pytest.raises(InputError, match="d"):
        map_system(K, H, np.ones(25), np.full(25, np.nan))
    with pytest.raises(InputError, match="Rinv"):
        map_system(K, H, -np.ones(25), np.ones(25))
    with pytest.raises(InputError, match="b"):
        DirectSolver(K + H).solve(np.ones(7))


def test_strict_raises_when_not_converged():
    K, H, d, X, _ = _problem(n=64, order=2, lam=1.0, frac=0.01)
    A, b = map_system(K, H, np.ones(H.shape[0]), d)
    with pytest.raises(ConvergenceError, match="rtol"):
        MapSolver(A, method="rs", rtol=1e-14, maxiter=2, strict=True).solve(b)


def test_diagonal_galerkin_is_the_exact_triple_product():
    K, H, d, X, rng = _problem(order=2)
    A = (K + sp.diags(rng.uniform(0.1, 2.0, K.shape[0]))).tocsr()
    s = MapSolver(A, method="sa", coordinates=X)
    P = s.ml.levels[0].P
    G = DiagonalGalerkin(K, P)
    for x in (np.zeros(K.shape[0]), rng.uniform(0.0, 5.0, K.shape[0])):
        ref = (P.T @ (K + sp.diags(x)) @ P).toarray()
        assert np.abs(G(x).toarray() - ref).max() <= 1e-12 * np.abs(ref).max()


def test_update_with_lumped_diagonal_solves_the_exact_system():
    """Coarse levels from C + diag(row sums): the fine system is still solved to rtol."""
    K, H, d, X, rng = _problem(order=2)
    m = H.shape[0]
    A1, b1 = map_system(K, H, np.ones(m), d)
    s = MapSolver(A1, method="sa", coordinates=X, rtol=1e-10, fixed=K)
    A2, b2 = map_system(K, H, rng.uniform(0.5, 4.0, m), d + 0.05)
    V = (A2 - K).tocsr()
    s.update(A2, lumped=np.asarray(abs(V).sum(axis=1)).ravel())
    x, info = s.solve(b2)
    ref = spd_solve(A2, b2)
    assert info.converged and np.linalg.norm(x - ref) <= 1e-7 * np.linalg.norm(ref)
    exact = MapSolver(A2, method="sa", coordinates=X, rtol=1e-10).solve(b2)[1]
    assert info.iterations <= exact.iterations + 3  # the lumped coarse levels are as good
    with pytest.raises(InputError, match="lumped"):
        s.update(A2, lumped=-np.ones(A2.shape[0]))


def test_vcycle_is_a_symmetric_positive_definite_preconditioner():
    K, H, d, X, rng = _problem(n=48, order=2)
    A, _ = map_system(K, H, np.ones(H.shape[0]), d)
    ms = MapSolver(A, method="sa", coordinates=X)
    M = VCycle(ms.ml.levels, dtype=np.float64)
    n = A.shape[0]
    Y = rng.standard_normal((n, 4))
    MY = np.column_stack([M(y) for y in Y.T])  # strided columns on purpose
    # the same cycle as pyamg's own (symmetric Gauss-Seidel, exact coarse solve)
    pm = ms.ml.aspreconditioner(cycle="V")
    assert np.abs(MY[:, 0] - pm @ np.ascontiguousarray(Y[:, 0])).max() <= 1e-10 * np.abs(MY[:, 0]).max()
    G = Y.T @ MY
    assert np.allclose(G, G.T, rtol=1e-10, atol=1e-12 * np.abs(G).max())
    assert np.linalg.eigvalsh(0.5 * (G + G.T)).min() > 0
    x, res = pcg(A, Y[:, 0], M, rtol=1e-10)
    assert res[-1] <= 1e-10 * np.linalg.norm(Y[:, 0]) and np.linalg.norm(A @ x - Y[:, 0]) <= 1e-9 * np.linalg.norm(Y[:, 0])


def test_float32_vcycle_is_the_float64_cycle_to_single_precision_and_converges_as_fast():
    K, H, d, X, rng = _problem(n=48, order=2)
    A, _ = map_system(K, H, np.ones(H.shape[0]), d)
    ms = MapSolver(A, method="sa", coordinates=X)
    M64, M32 = VCycle(ms.ml.levels, dtype=np.float64), VCycle(ms.ml.levels)
    assert M32.dtype == np.float32  # the default
    y = rng.standard_normal(A.shape[0])
    for scale in (1.0, 1e-40, 1e40):  # outside float32's range: scaled to unit max-norm first
        z64, z32 = M64(scale * y), M32(scale * y)
        assert z32.dtype == np.float64 and np.isfinite(z32).all()
        assert np.abs(z32 - z64).max() <= 1e-5 * np.abs(z64).max()
    assert not M32(np.zeros_like(y)).any()
    x64, r64 = pcg(A, y, M64, rtol=1e-10)
    x32, r32 = pcg(A, y, M32, rtol=1e-10)
    assert r32[-1] <= 1e-10 * np.linalg.norm(y) and np.linalg.norm(A @ x32 - y) <= 1e-9 * np.linalg.norm(y)
    assert len(r32) <= len(r64) + 1
    with pytest.raises(InputError, match="dtype"):
        VCycle(ms.ml.levels, dtype=np.int32)


def test_float32_cycle_solves_systems_of_any_magnitude():
    K, H, d, X, rng = _problem(n=48, order=2)
    A, b = map_system(K, H, np.ones(H.shape[0]), d)
    ref = spd_solve(A, b)
    for c in (1e-38, 1e39):  # entries outside float32's range either way
        Ac = (A * c).tocsr()
        x, info = MapSolver(Ac, method="sa", coordinates=X, rtol=1e-10).solve(b * c)
        assert info.converged and np.isfinite(x).all()
        assert np.linalg.norm(x - ref) <= 1e-7 * np.linalg.norm(ref)


def test_no_coarse_unknown_without_interpolation():
    # a membrane given the affine near-null space: the prolongator's prefilter empties columns,
    # whose coarse unknowns would have zero rows (a singular coarse level) if kept
    K, H, d, X, rng = _problem(order=1)
    A = (K + sp.diags(rng.uniform(0.1, 2.0, K.shape[0]))).tocsr()
    s = MapSolver(A, method="sa", coordinates=X, rtol=1e-10)
    for lvl in s.ml.levels:
        diag = lvl.A.diagonal()
        assert diag.min() > 1e-12 * diag.max()
        if hasattr(lvl, "P"):
            assert (abs(lvl.P).sum(axis=0) > 0).all() and lvl.R.shape == lvl.P.shape[::-1]
    b = rng.standard_normal(A.shape[0])
    x, info = s.solve(b)
    assert info.converged and np.linalg.norm(x - spd_solve(A, b)) <= 1e-7 * np.linalg.norm(x)


def test_pcg_with_the_identity_as_preconditioner_is_plain_cg():
    n = 400
    A = sp.diags([-np.ones(n - 1), 2.5 * np.ones(n), -np.ones(n - 1)], [-1, 0, 1]).tocsr()
    b = np.random.default_rng(2).standard_normal(n)
    x, res = pcg(A, b, lambda r: r, rtol=1e-10)  # M returns its argument: no aliasing damage
    assert res[-1] <= 1e-10 * np.linalg.norm(b) and len(res) - 1 <= 60
    assert np.linalg.norm(A @ x - b) <= 1e-9 * np.linalg.norm(b)


def test_rtol_relative_to_the_initial_residual_stops_at_rounding_on_a_start_at_the_solution():
    """A warm start within 1e-12 of the solution: ``rtol`` of its residual is below rounding.

    The target is floored at ``INITIAL_FLOOR |b|``, so CG stops instead of running to
    ``maxiter`` and reporting no convergence (found by review).
    """
    from surfkf.solve import INITIAL_FLOOR

    K, H, d, X, _ = _problem(n=48, order=2)
    A, b = map_system(K, H, np.ones(H.shape[0]), d)
    x_exact = spd_solve(A, b)
    x0 = x_exact + 1e-12 * np.abs(x_exact).max()
    s = MapSolver(A, method="sa", coordinates=X, rtol=1e-8, relative_to="initial", strict=True, maxiter=300)
    x, info = s.solve(b, x0=x0)
    assert info.converged and info.iterations < 20
    assert np.linalg.norm(b - A @ x) <= 10 * INITIAL_FLOOR * np.linalg.norm(b)
    _, res = pcg(A, b, s._cycle, x0=x0, rtol=1e-8, maxiter=300, relative_to="initial")
    assert len(res) - 1 < 20


def test_rtol_relative_to_the_initial_residual_makes_a_warm_start_progress():
    """``relative_to='initial'``: a loose rtol still reduces a good warm start's residual by rtol.

    Relative to ``|b|`` the same start is accepted as it is (no step): a relinearized frame
    warm-started from the last update would then not move.
    """
    K, H, d, X, rng = _problem(n=48, order=2)
    A, b = map_system(K, H, np.ones(H.shape[0]), d)
    x_exact = spd_solve(A, b)
    x0 = 0.9 * x_exact  # the update of a nearby linearization
    r0 = np.linalg.norm(b - A @ x0)
    assert r0 < 0.3 * np.linalg.norm(b)  # within the loose tolerance relative to |b|
    s = MapSolver(A, method="sa", coordinates=X, rtol=0.3)
    x, info = s.solve(b, x0=x0)
    assert info.iterations == 0 and np.array_equal(x, x0)
    for solver, kw in ((s, dict(relative_to="initial")), (MapSolver(A, method="sa", coordinates=X, rtol=0.3,
                                                                   relative_to="initial"), {})):
        x, info = solver.solve(b, x0=x0, **kw)
        assert info.iterations >= 1 and info.converged
        assert np.linalg.norm(b - A @ x) <= 0.3 * r0
        assert np.linalg.norm(x - x_exact) < np.linalg.norm(x0 - x_exact)
    x, res = pcg(A, b, s._cycle, x0=x0, rtol=1e-3, relative_to="initial")
    assert res[0] == pytest.approx(r0) and res[-1] <= 1e-3 * r0
    with pytest.raises(InputError, match="relative_to"):
        pcg(A, b, s._cycle, relative_to="b")
    with pytest.raises(InputError, match="relative_to"):
        s.solve(b, relative_to="x0")
    with pytest.raises(InputError, match="relative_to"):
        MapSolver(A, method="sa", coordinates=X, relative_to=None)


def test_a_broken_preconditioner_is_reported_not_converged():
    K, H, d, X, rng = _problem(n=48, order=2)
    A, b = map_system(K, H, np.ones(H.shape[0]), d)
    s = MapSolver(A, method="sa", coordinates=X, strict=False)
    s._cycle = lambda r: np.full_like(r, np.nan)  # e.g. a cycle whose arithmetic overflowed
    x, info = s.solve(b)
    assert not info.converged and np.isfinite(x).all()
    s.strict = True
    with pytest.raises(ConvergenceError):
        s.solve(b)


def test_vcycle_reuses_the_transfers_copies_after_an_update():
    K, H, d, X, rng = _problem(n=48, order=2)
    A, _ = map_system(K, H, np.ones(H.shape[0]), d)
    s = MapSolver(A, method="sa", coordinates=X, fixed=K)
    before = s._cycle
    A2, _ = map_system(K, H, rng.uniform(0.5, 2.0, H.shape[0]), d)
    s.update(A2)
    after = s._cycle
    assert after is not before
    assert len(before._levels) == len(after._levels) >= 1
    for lb, la in zip(before._levels, after._levels):
        # (ptr, idx, val, dinv, diag, split, P's ptr, idx, val, columns): unchanged transfers, the
        # same float32 copies
        assert all(x is y for x, y in zip(lb[6:9], la[6:9]))
    assert not np.array_equal(before._levels[0][2], after._levels[0][2])
    fresh = VCycle(s.ml.levels, dtype=np.float64, previous=after)  # another precision: new copies
    assert fresh._levels[0][8].dtype == np.float64 and fresh._levels[0][8] is not after._levels[0][8]
    # a cycle that fell back to float64 (what VCycle does when float32 overflows) stays there
    after.dtype = np.dtype(np.float64)
    after._build(None)
    s.update(A)
    assert s._cycle.dtype == np.float64 and s._cycle._levels[0][2].dtype == np.float64


def test_grid_prolongation_interpolates_linear_fields_exactly():
    from surfkf.solve import grid_prolongation

    for shape in [(9, 8, 5), (7,), (6, 2)]:
        P, cs = grid_prolongation(shape)
        assert P.shape == (int(np.prod(shape)), int(np.prod(cs)))
        fine = np.indices(shape).reshape(len(shape), -1).T.astype(float)
        coarse = np.indices(cs).reshape(len(cs), -1).T.astype(float)
        coarse = coarse * np.where(np.array(shape) >= 3, 2.0, 1.0)  # coarse node k sits at fine index 2k
        f = 1.0 + coarse @ np.arange(1, len(shape) + 1)
        expect = 1.0 + fine @ np.arange(1, len(shape) + 1)
        inner = np.all(fine <= (np.array(shape) - 1 - (np.array(shape) % 2 == 0)), axis=1)  # not the extrapolated end
        assert np.allclose((P @ f)[inner], expect[inner])
        assert np.allclose(P @ np.ones(P.shape[1]), 1.0)  # partition of unity


def test_geometric_multigrid_solves_a_screened_grid_membrane():
    from surfkf.grid_energy import membrane_energy_grid

    rng = np.random.default_rng(3)
    shape = (33, 30, 17)
    n = int(np.prod(shape))
    A = (membrane_energy_grid(shape) + sp.diags(rng.uniform(0.0, 0.5, n) * (rng.random(n) < 0.1) + 1e-3)).tocsr()
    b = rng.standard_normal(n)
    x, info = MapSolver(A, method="geometric", grid_shape=shape, rtol=1e-10).solve(b)
    assert info.converged and info.iterations < 40
    assert np.linalg.norm(x - spd_solve(A, b)) <= 1e-7 * np.linalg.norm(x)
    with pytest.raises(InputError, match="grid_shape"):
        MapSolver(A, method="geometric", grid_shape=(3, 3))


def test_product_galerkin_is_the_exact_triple_product_and_serves_thin_plates():
    from surfkf.solve import ProductGalerkin

    K, H, d, X, rng = _problem(order=2)
    A = (K + sp.diags(rng.uniform(0.1, 2.0, K.shape[0]))).tocsr()
    P = MapSolver(A, method="sa", coordinates=X).ml.levels[0].P
    G = ProductGalerkin(K, P)
    for x in (np.zeros(K.shape[0]), rng.uniform(0.0, 5.0, K.shape[0])):
        ref = (P.T @ (K + sp.diags(x)) @ P).toarray()
        got = G(x)
        assert got.has_sorted_indices and np.abs(got.toarray() - ref).max() <= 1e-12 * np.abs(ref).max()
    with pytest.raises(InputError, match="x"):
        G(np.ones(K.shape[0] + 1))
    # MapSolver(fixed=) keeps DiagonalGalerkin's map for a membrane (a few entries per unknown)
    # and computes the product for a thin plate, whose map would hold ~100 per unknown
    for order, kind in ((1, DiagonalGalerkin), (2, ProductGalerkin)):
        K, H, d, X, rng = _problem(order=order)
        A = (K + sp.diags(rng.uniform(0.1, 2.0, K.shape[0]))).tocsr()
        s = MapSolver(A, method="sa", coordinates=X, fixed=K)
        assert type(s._galerkin) is kind
        x = rng.uniform(0.0, 5.0, K.shape[0])
        A2 = (K + sp.diags(x)).tocsr()
        s.update(A2, lumped=x)
        b = rng.standard_normal(K.shape[0])
        u, info = s.solve(b)
        assert info.converged and np.linalg.norm(A2 @ u - b) <= 1e-7 * np.linalg.norm(b)


def test_diagonal_galerkin_ignores_stored_zeros_of_p():
    rng = np.random.default_rng(5)
    C = sp.random(30, 30, density=0.2, random_state=1)
    C = (C @ C.T + sp.identity(30)).tocsr()
    P = sp.random(30, 7, density=0.3, random_state=2).tocsr()
    P.data[::3] = 0.0  # explicit zeros in the stored pattern
    G = DiagonalGalerkin(C, P)
    assert G._Tt.indices.min() >= 0
    x = rng.uniform(0, 2, 30)
    ref = (P.T @ (C + sp.diags(x)) @ P).toarray()
    assert np.abs(G(x).toarray() - ref).max() <= 1e-12 * np.abs(ref).max()


def test_rejected_update_changes_nothing():
    K, H, d, X, rng = _problem(order=2)
    A1, _ = map_system(K, H, np.ones(H.shape[0]), d)
    s = MapSolver(A1, method="sa", coordinates=X, fixed=K)
    A2, _ = map_system(K, H, rng.uniform(0.5, 4.0, H.shape[0]), d)
    before = s.A
    with pytest.raises(InputError):
        s.update(A2, lumped=np.full(A2.shape[0], np.nan))
    assert s.A is before and s.ml.levels[0].A is before


def test_tilted_planar_mesh_coordinates_give_a_full_rank_near_null_space():
    """A planar mesh in 3-D has three coordinates but two directions: {1, x, y, z} is rank 3.

    The dependent column used to leave the tentative prolongator with zero columns, a singular
    coarse level and 'Factor is exactly singular' (a one-sided fit with a plane template).
    """
    from surfkf.mesh_energy import thin_plate_energy
    from surfkf.shapes import grid_patch

    V, F = grid_patch(61, 61, 0.3)
    R = np.linalg.qr(np.random.default_rng(0).standard_normal((3, 3)))[0]
    V = V @ R.T + 0.1  # tilted, shifted: x, y, z all vary, affinely dependent
    K = thin_plate_energy(V, F)
    rng = np.random.default_rng(1)
    d = (rng.random(V.shape[0]) < 0.5) * 1e3
    A = (K + sp.diags(d + 1e-9)).tocsr()
    b = rng.standard_normal(V.shape[0])
    B = MapSolver._near_null(V.shape[0], V, None)
    assert B.shape[1] == 3 and np.linalg.matrix_rank(B) == 3
    old = np.column_stack([np.ones(V.shape[0])] + [(c - c.mean()) / c.std() for c in V.T])
    assert np.linalg.matrix_rank(old) == 3 < old.shape[1]  # the basis the solver used to get
    ref = spd_solve(A, b)
    # from the coordinates, or given that dependent basis (its span is taken): both solve
    for kw in (dict(coordinates=V), dict(near_null_space=old)):
        x, info = MapSolver(A, order=2, rtol=1e-10, method="sa", **kw).solve(b)
        np.testing.assert_allclose(x, ref, rtol=1e-6, atol=1e-9 * np.abs(ref).max())
        assert info.converged and info.iterations < 60
    with pytest.raises(InputError, match="zero"):
        MapSolver(A, order=2, near_null_space=np.zeros((V.shape[0], 2)), method="sa")


def test_auto_solves_directly_up_to_its_threshold_and_the_filter_sets_a_lower_one():
    from surfkf.kalman import UPDATE_DIRECT_THRESHOLD, InformationKalmanFilter
    from surfkf.solve import DIRECT_THRESHOLD

    K = membrane_energy_grid((40, 40))  # 1600 unknowns: between the two thresholds
    A = (K + sp.identity(K.shape[0])).tocsr()
    assert UPDATE_DIRECT_THRESHOLD < A.shape[0] <= DIRECT_THRESHOLD
    assert MapSolver(A).method == "direct"
    assert MapSolver(A, direct_threshold=A.shape[0] - 1).method == "sa"
    assert MapSolver(A, direct_threshold=A.shape[0]).method == "direct"
    for bad in (-1, 2.5, True, "10"):
        with pytest.raises(InputError):
            MapSolver(A, direct_threshold=bad)
    b = np.random.default_rng(0).standard_normal(A.shape[0])
    H, d = sp.identity(A.shape[0], format="csr"), b
    for options, method in (({}, "sa"), ({"direct_threshold": DIRECT_THRESHOLD}, "direct")):
        kf = InformationKalmanFilter(K, None, np.zeros(A.shape[0]), 1.0, information="diagonal", **options)
        info = kf.update(H, 1.0, d)
        assert info.method == method


def test_diagonal_galerkin_takes_unsorted_rows_of_p():
    rng = np.random.default_rng(6)
    C = sp.random(40, 40, density=0.15, random_state=3)
    C = (C @ C.T + sp.identity(40)).tocsr()
    P = sp.random(40, 9, density=0.35, random_state=4).tocsr()
    P.sort_indices()
    # the same matrix with every row's entries reversed (unsorted csr)
    order = np.concatenate([np.arange(P.indptr[i], P.indptr[i + 1])[::-1] for i in range(40)])
    Pu = sp.csr_matrix((P.data[order], P.indices[order], P.indptr), shape=P.shape)
    assert not Pu.has_sorted_indices
    x = rng.uniform(0, 2, 40)
    ref = (P.T @ (C + sp.diags(x)) @ P).toarray()
    for G in (DiagonalGalerkin(C, Pu), DiagonalGalerkin(C.tocoo(), P)):
        assert np.abs(G(x).toarray() - ref).max() <= 1e-12 * np.abs(ref).max()


def test_a_scaled_solver_shares_the_interpolation_and_solves_the_scaled_system():
    K, H, d, X, rng = _problem(order=2)
    A, b = map_system(K, H, np.ones(H.shape[0]), d)
    s = MapSolver(A, method="sa", order=2, coordinates=X, fixed=K, rtol=1e-10)
    c = 37.25
    t = s.scaled(c)
    assert s.A is not t.A and abs(s.A * c - t.A).max() == 0.0 and abs(s.ml.levels[0].A - A).max() == 0.0
    assert t.ml.levels[0].A is t.A  # one finest matrix, not two
    for ls, lt in zip(s.ml.levels, t.ml.levels):
        assert abs(ls.A * c - lt.A).max() <= 1e-15 * abs(lt.A).max()
        if hasattr(ls, "P"):
            assert lt.P is ls.P and lt.R is ls.R
    x_s, _ = s.solve(b)
    x_t, info = t.solve(c * b)
    assert info.converged and np.linalg.norm(x_t - x_s) <= 1e-8 * np.linalg.norm(x_s)
    # smoothed aggregation on c A gives the same interpolation: the point of scaling.  (A scale
    # that rounds can flip a tie of the strength or pattern filters, many on a regular grid:
    # a power of two rounds nothing.  Fuser's test on an irregular mesh takes any scale.)
    for c_small in (2.0**-30, 2.0**-60):  # down, too: no absolute tolerance in the setup
        small = s.scaled(c_small)
        fresh = MapSolver(c_small * A, method="sa", order=2, coordinates=X, fixed=c_small * K, rtol=1e-10)
        assert len(fresh.ml.levels) == len(small.ml.levels)
        for lf, lt in zip(fresh.ml.levels[:-1], small.ml.levels[:-1]):
            assert np.abs((lf.P - lt.P).toarray()).max() <= 1e-12 * np.abs(lf.P.toarray()).max()
    c2 = 32.0
    t2 = s.scaled(c2)
    fresh = MapSolver(c2 * A, method="sa", order=2, coordinates=X, fixed=c2 * K, rtol=1e-10)
    for lf, lt in zip(fresh.ml.levels[:-1], t2.ml.levels[:-1]):
        assert np.abs((lf.P - lt.P).toarray()).max() <= 1e-12 * np.abs(lf.P.toarray()).max()
    # and the same coarse operators after an update with a lumped diagonal
    A2, b2 = map_system(K, H, rng.uniform(0.5, 4.0, H.shape[0]), d)
    lumped = np.asarray(abs(A2 - K).sum(axis=1)).ravel()
    t2.update(c2 * A2, lumped=c2 * lumped)
    fresh.update(c2 * A2, lumped=c2 * lumped)
    for lf, lt in zip(fresh.ml.levels, t2.ml.levels):
        assert np.abs((lf.A - lt.A).toarray()).max() <= 1e-12 * np.abs(lf.A.toarray()).max()
    t.update(c * A2, lumped=c * lumped)
    x2, info = t.solve(c * b2)
    assert info.converged and np.linalg.norm(x2 - spd_solve(A2, b2)) <= 1e-7 * np.linalg.norm(x2)
    assert abs(s.A - A).max() == 0.0  # the original is left alone


def test_scaled_validates_and_scales_a_direct_solver():
    K, H, d, X, _ = _problem(n=20, order=1)
    A, b = map_system(K, H, np.ones(H.shape[0]), d)
    s = MapSolver(A, method="direct")
    x, _ = s.scaled(4.0).solve(4.0 * b)
    assert np.allclose(x, spd_solve(A, b), rtol=1e-10, atol=1e-12)
    for bad in (0.0, -1.0, np.nan, np.inf, "2", True):
        with pytest.raises(InputError):
            s.scaled(bad)
        with pytest.raises(InputError):
            DiagonalGalerkin(K, sp.identity(K.shape[0], format="csr")).scaled(bad)


def _reference_vcycle(levels, b):
    """The V-cycle of :class:`VCycle` in float64 with pyamg's Gauss-Seidel and scipy's products (slow)."""
    import scipy.linalg as sla
    from pyamg import amg_core

    def cycle(lvl, b):
        A = sp.csr_matrix(levels[lvl].A)
        if lvl == len(levels) - 1:
            return sla.solve(A.toarray(), b, assume_a="pos")
        P = sp.csr_matrix(levels[lvl].P)
        x = np.zeros_like(b)
        n = len(b)
        for _ in range(2):
            for start, stop, step in ((0, n, 1), (n - 1, -1, -1)):
                amg_core.gauss_seidel(A.indptr, A.indices, A.data, x, b, start, stop, step)
            if _ == 0:
                x += P @ cycle(lvl + 1, P.T @ (b - A @ x))
        return x

    return cycle(0, b)


@pytest.mark.parametrize("order", [1, 2])
def test_the_compiled_vcycle_is_the_reference_cycle(order):
    K, H, d, X, rng = _problem(n=48, order=order)
    A, _ = map_system(K, H, np.ones(H.shape[0]), d)
    s = MapSolver(A, method="sa", order=order, coordinates=X)
    levels = s.ml.levels
    assert len(levels) >= 3
    b = rng.standard_normal(A.shape[0])
    ref = _reference_vcycle(levels, b)
    got64 = VCycle(levels, dtype=np.float64)(b)
    np.testing.assert_allclose(got64, ref, rtol=1e-11, atol=1e-11 * np.abs(ref).max())
    got32 = VCycle(levels)(b)  # float32: to its rounding
    assert np.abs(got32 - ref).max() <= 1e-5 * np.abs(ref).max()
    # SPD to rounding, as CG needs it
    c = rng.standard_normal(A.shape[0])
    M = VCycle(levels, dtype=np.float64)
    assert abs(c @ M(b) - b @ M(c)) <= 1e-12 * np.linalg.norm(b) * np.linalg.norm(M(c))
    assert b @ M(b) > 0


def test_the_compiled_sweep_skips_rows_without_a_positive_diagonal():
    from pyamg import amg_core

    from surfkf.cycle_kernel import correct_smooth, prepare
    from surfkf.jit import unsigned

    rng = np.random.default_rng(3)
    A = sp.random(60, 60, density=0.1, random_state=4) + sp.diags(rng.uniform(2.0, 3.0, 60))
    A = sp.csr_matrix(A + A.T)
    A.sort_indices()
    A.data[A.indptr[7]:A.indptr[8]][A.indices[A.indptr[7]:A.indptr[8]] == 7] = 0.0  # a zero diagonal, stored
    b = rng.standard_normal(60)
    ref = np.zeros(60)
    amg_core.gauss_seidel(A.indptr, A.indices, A.data, ref, b, 0, 60, 1)
    amg_core.gauss_seidel(A.indptr, A.indices, A.data, ref, b, 59, -1, -1)
    ptr, idx = unsigned(A.indptr), unsigned(A.indices)
    val, dinv, diag, split, dpos = prepare(ptr, idx, A.data, 1.0, np.float64)
    x = np.zeros(60)
    empty = np.zeros(1, dtype=np.uint32)  # no correction: P with no entries
    correct_smooth(np.zeros(61, dtype=np.uint32), empty, np.zeros(1), np.zeros(1), ptr, idx, val, dinv, x, b)
    assert dinv[7] == 0.0 and x[7] == 0.0
    np.testing.assert_allclose(x, ref, rtol=1e-13, atol=1e-13)
    # the same sweeps from zero with the residual restricted, formed from the sweeps' changes
    from surfkf.cycle_kernel import smooth_restrict

    P = sp.random(60, 9, density=0.3, random_state=5, format="csr")
    P.sort_indices()
    x2, bc = np.full(60, np.nan), np.full(9, np.nan)  # overwritten, not read
    smooth_restrict(ptr, idx, val, dinv, diag, split, x2, b, unsigned(P.indptr), unsigned(P.indices), P.data, bc)
    np.testing.assert_allclose(x2, ref, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(bc, P.T @ (b - A @ ref), rtol=1e-12, atol=1e-12)
    assert abs((b - A @ ref)[7]) > 0.1  # the row left alone keeps its residual


def test_an_update_on_the_same_pattern_reuses_the_diagonal_search_with_the_same_cycle():
    """VCycle after MapSolver.update on a fixed (read-only) pattern: prepare(known=) converts the
    values only; the cycle equals one built from scratch bit for bit."""
    from surfkf.cycle_kernel import prepare
    from surfkf.jit import unsigned
    from surfkf.solve import _on_pattern, _sorted_csr

    K, H, d, X, rng = _problem(n=48, order=2)
    A, b = map_system(K, H, np.ones(H.shape[0]), d)
    pattern = _sorted_csr(A)
    s = MapSolver(_on_pattern(pattern, pattern.data.copy()), method="sa", coordinates=X, fixed=K)
    before = s._cycle
    A2, _ = map_system(K, H, rng.uniform(0.5, 2.0, H.shape[0]), d)
    A2 = _sorted_csr(A2)
    assert np.array_equal(A2.indices, pattern.indices)  # the same pattern, other values
    s.update(_on_pattern(pattern, A2.data.copy()))
    after = s._cycle
    assert after._patterns[0][2] is before._patterns[0][2]  # the finest level's search, reused
    fresh = VCycle(s.ml.levels)
    assert fresh._c == after._c
    np.testing.assert_array_equal(after(b), fresh(b))
    for got, want in zip(after._levels[0][:6], fresh._levels[0][:6]):
        np.testing.assert_array_equal(got, want)
    # prepare: the known path equals the search; a diagonal stored twice is marked -2
    M = sp.csr_matrix((np.array([2.0, 1.0, 1.0, 3.0, 0.5]), np.array([0, 1, 0, 1, 1]), np.array([0, 2, 5])),
                      shape=(2, 2))  # row 1 stores its diagonal twice
    ptr, idx = unsigned(M.indptr), unsigned(M.indices)
    val, dinv, diag, split, dpos = prepare(ptr, idx, M.data, 0.5, np.float64)
    np.testing.assert_array_equal(dpos, [0, -2])
    assert diag[1] == 0.5 * 3.5  # summed
    P = pattern
    full = prepare(unsigned(P.indptr), unsigned(P.indices), A2.data, 0.25, np.float32)
    fast = prepare(unsigned(P.indptr), unsigned(P.indices), A2.data, 0.25, np.float32, known=full[3:5])
    for got, want in zip(fast, full):
        np.testing.assert_array_equal(got, want)


def test_unsigned_views_share_memory_and_refuse_other_types():
    from surfkf.jit import unsigned

    a = np.arange(5, dtype=np.int32)
    u = unsigned(a)
    assert u.dtype == np.uint32 and np.shares_memory(u, a)
    assert unsigned(np.arange(3, dtype=np.int64)).dtype == np.uint64
    with pytest.raises(TypeError, match="int32 or int64"):
        unsigned(np.arange(3.0))


def test_galerkin_products_on_a_fixed_pattern_are_the_sparse_products():
    from surfkf.solve import GalerkinProduct

    K, H, d, X, rng = _problem(n=40, order=2)
    A, _ = map_system(K, H, np.ones(H.shape[0]), d)
    s = MapSolver(A, method="sa", order=2, coordinates=X)
    lv = s.ml.levels[0]
    prod = GalerkinProduct(lv.A, lv.R, lv.P)
    for seed in range(3):  # new values on the same pattern, some of them zero
        A2 = lv.A.copy()
        A2.data = np.random.default_rng(seed).normal(size=A2.nnz) * (np.arange(A2.nnz) % 5 > 0)
        got = prod(A2)
        ref = (lv.R @ A2 @ lv.P).tocsr()
        assert got.has_sorted_indices and got.shape == ref.shape
        np.testing.assert_allclose(got.toarray(), ref.toarray(), rtol=1e-13, atol=1e-13 * np.abs(ref.data).max())
    other = (lv.A + sp.eye(lv.A.shape[0], k=7)).tocsr()  # a wider pattern
    assert not prod.matches(other)
    with pytest.raises(InputError, match="pattern"):
        prod(other)


@pytest.mark.parametrize("order", [1, 2])
def test_updates_take_fixed_pattern_products_once_a_pattern_repeats(order, monkeypatch):
    # order 1: a membrane's DiagonalGalerkin fixes level 1's pattern, and the products of the
    # levels below are set up with it; order 2 on a grid: ProductGalerkin, found on the way
    from surfkf.solve import DiagonalGalerkin, GalerkinProduct

    K, H, d, X, rng = _problem(n=48, order=order)
    A, b = map_system(K, H, np.ones(H.shape[0]), d)
    s = MapSolver(A, method="sa", order=order, coordinates=X, fixed=K)
    ahead = isinstance(s._galerkin, DiagonalGalerkin)
    assert ahead == (order == 1)
    built = []
    real = GalerkinProduct.__init__
    monkeypatch.setattr(GalerkinProduct, "__init__", lambda self, *a: built.append(1) or real(self, *a))
    for k in range(3):
        Ak, bk = map_system(K, H, rng.uniform(0.5, 2.0, H.shape[0]), d)
        lumped = np.asarray(abs(Ak - K).sum(axis=1)).ravel()
        s.update(Ak, lumped=lumped)
        levels = s.ml.levels
        for i in range(1, len(levels) - 1):
            ref = (levels[i].R @ levels[i].A @ levels[i].P).toarray()
            np.testing.assert_allclose(levels[i + 1].A.toarray(), ref, rtol=1e-12, atol=1e-12 * np.abs(ref).max())
        kinds = {type(p).__name__ for p in s._products.values()}
        # known ahead, or scipy's product once and then the patterns' product
        assert kinds == ({"tuple"} if k == 0 and not ahead else {"GalerkinProduct"})
        x, info = s.solve(bk, rtol=1e-10)
        assert info.converged and np.linalg.norm(Ak @ x - bk) <= 1e-9 * np.linalg.norm(bk)
    assert len(built) == (0 if ahead else len(s.ml.levels) - 2)  # none set up again
    scaled = s.scaled(4.0)
    assert scaled._products is not s._products and all(isinstance(p, GalerkinProduct) for p in scaled._products.values())


def test_a_larger_prefilter_gives_a_sparser_hierarchy_that_still_solves():
    K, H, d, X, _ = _problem(n=64, order=2)
    A, b = map_system(K, H, np.ones(H.shape[0]), d)
    dense, sparse = (MapSolver(A, method="sa", coordinates=X, rtol=1e-10, prefilter=t) for t in (0.05, 0.3))
    assert dense.prefilter == 0.05 and sparse.prefilter == 0.3
    assert sparse.ml.levels[0].P.nnz < dense.ml.levels[0].P.nnz
    assert sparse.ml.levels[1].A.nnz < dense.ml.levels[1].A.nnz
    ref = spd_solve(A, b)
    for s in (dense, sparse):
        x, info = s.solve(b)
        assert info.converged and np.linalg.norm(x - ref) <= 1e-7 * np.linalg.norm(ref)
    assert sparse.scaled(2.0).prefilter == 0.3
    for bad in (-0.1, 1.0, float("nan"), "x"):
        with pytest.raises(InputError, match="prefilter"):
            MapSolver(A, method="sa", coordinates=X, prefilter=bad)
