"""Tests of surfkf.grid_energy: exact stencils, null spaces, convergence rates, weights, interpolation."""

from __future__ import annotations

import itertools
from math import comb, factorial, prod

import numpy as np
import pytest
import scipy.sparse as sp

from surfkf.errors import InputError
from surfkf.grid_energy import (
    crease_weights,
    deformable_energy_grid,
    grid_coordinates,
    grid_interpolation,
    grid_stiffness,
    membrane_energy_grid,
    multi_indices,
    tear_weights,
    thin_plate_energy_grid,
)

# --------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------


def path_laplacian(n):
    L = np.diag(np.r_[1.0, 2.0 * np.ones(n - 2), 1.0]) - np.eye(n, k=1) - np.eye(n, k=-1)
    return L


def cycle_laplacian(n):
    L = 2.0 * np.eye(n)
    for i in range(n):
        L[i, (i + 1) % n] -= 1.0
        L[i, (i - 1) % n] -= 1.0
    return L


def diff_matrix(n, order):
    """Open 1-D forward difference of the given order, (n - order, n)."""
    D = np.eye(n)
    for _ in range(order):
        D = D[1:] - D[:-1]
    return D


def slow_stiffness(shape, order, spacing, periodic, weights_by_j):
    """Dense reference: loop over multi-indices and anchors, add w * vol * c_j * r r^T per stencil."""
    p = len(shape)
    N = prod(shape)
    h = np.broadcast_to(np.asarray(spacing, float), (p,))
    per = np.broadcast_to(np.asarray(periodic), (p,))
    vol = prod(h)
    K = np.zeros((N, N))
    for j in multi_indices(p, order):
        cj = factorial(order) / prod(factorial(x) for x in j)
        for a in itertools.product(*[range(n) for n in shape]):
            support = []
            for k in range(p):
                idx = [a[k] - j[k] // 2 + t for t in range(j[k] + 1)]
                if not per[k] and (idx[0] < 0 or idx[-1] >= shape[k]):
                    break
                support.append([i % shape[k] for i in idx])
            else:
                r = np.zeros(N)
                for ts in itertools.product(*[range(jk + 1) for jk in j]):
                    coef = prod((-1) ** (j[k] - ts[k]) * comb(j[k], ts[k]) / h[k] ** j[k] for k in range(p))
                    r[np.ravel_multi_index(tuple(support[k][ts[k]] for k in range(p)), shape)] += coef
                K += cj * vol * weights_by_j[j][a] * np.outer(r, r)
    return K


def energy(K, u):
    return float(u @ (K @ u))


def loglog_slope(hs, errs):
    return float(np.polyfit(np.log(hs), np.log(errs), 1)[0])


def n_zero_eigs(K, rel=1e-9):
    e = np.linalg.eigvalsh(K.toarray() if sp.issparse(K) else K)
    return int((np.abs(e) < rel * np.abs(e).max()).sum())


def monomials(X, max_degree):
    """All monomials of total degree <= max_degree evaluated at X (N, p)."""
    p = X.shape[1]
    out = []
    for a in itertools.product(range(max_degree + 1), repeat=p):
        if sum(a) <= max_degree:
            out.append((a, np.prod(X ** np.array(a), axis=1)))
    return out


# --------------------------------------------------------------------------------------------
# (a) exact small stencils
# --------------------------------------------------------------------------------------------


def test_membrane_1d_is_path_graph_laplacian():
    K = membrane_energy_grid(4)
    assert isinstance(K, sp.csr_matrix) and K.shape == (4, 4) and K.dtype == np.float64
    np.testing.assert_array_equal(K.toarray(), path_laplacian(4))
    # h scales as vol / h^2 = 1 / h
    np.testing.assert_allclose(membrane_energy_grid(4, spacing=0.25).toarray(), path_laplacian(4) / 0.25)


def test_thin_plate_1d_rows():
    K = thin_plate_energy_grid(8).toarray()
    for i in range(2, 6):
        np.testing.assert_array_equal(K[i, i - 2 : i + 3], [1, -4, 6, -4, 1])
        assert np.count_nonzero(K[i]) == 5
    np.testing.assert_array_equal(K[0, :3], [1, -2, 1])
    np.testing.assert_array_equal(K[1, :4], [-2, 5, -4, 1])
    np.testing.assert_array_equal(K, K[::-1, ::-1])
    h = 0.5
    np.testing.assert_allclose(thin_plate_energy_grid(8, spacing=h).toarray(), K / h**3)


def test_periodic_1d_is_circulant():
    n = 7
    np.testing.assert_array_equal(membrane_energy_grid(n, periodic=True).toarray(), cycle_laplacian(n))
    K = thin_plate_energy_grid(n, periodic=True).toarray()
    first = np.zeros(n)
    first[[0, 1, 2, n - 2, n - 1]] = [6, -4, 1, 1, -4]
    np.testing.assert_array_equal(K, np.array([np.roll(first, i) for i in range(n)]))
    np.testing.assert_allclose(K, cycle_laplacian(n) @ cycle_laplacian(n))


def test_2d_uniform_weights_match_kronecker_formulas():
    nx, ny, hx, hy = 5, 6, 0.5, 2.0
    Ix, Iy = np.eye(nx), np.eye(ny)
    Lx, Ly = path_laplacian(nx), path_laplacian(ny)
    Bx, By = diff_matrix(nx, 2).T @ diff_matrix(nx, 2), diff_matrix(ny, 2).T @ diff_matrix(ny, 2)
    mem = hy / hx * np.kron(Lx, Iy) + hx / hy * np.kron(Ix, Ly)
    tp = hy / hx**3 * np.kron(Bx, Iy) + 2.0 / (hx * hy) * np.kron(Lx, Ly) + hx / hy**3 * np.kron(Ix, By)
    np.testing.assert_allclose(membrane_energy_grid((nx, ny), spacing=(hx, hy)).toarray(), mem, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(thin_plate_energy_grid((nx, ny), spacing=(hx, hy)).toarray(), tp, rtol=1e-13, atol=1e-12)


CASES = [
    ((7,), 1, 1.0, False),
    ((7,), 2, 0.5, True),
    ((7,), 3, 2.0, False),
    ((4,), 3, 1.0, True),
    ((3,), 2, 1.0, True),  # short periodic axis: offsets +-2 reach the same nodes as -+1
    ((5, 6), 1, (0.5, 2.0), (True, False)),
    ((5, 6), 2, (0.5, 2.0), False),
    ((4, 5), 3, (1.5, 0.7), (False, True)),
    ((4, 3, 5), 2, (1.0, 0.5, 2.0), (False, True, False)),
    ((4, 4, 4), 3, 0.8, False),
]


@pytest.mark.parametrize("shape,order,spacing,periodic", CASES)
def test_matches_slow_reference_with_per_multi_index_weights(shape, order, spacing, periodic):
    rng = np.random.default_rng(sum(shape) * 10 + order)
    wj = {j: rng.uniform(0.0, 2.0, shape) for j in multi_indices(len(shape), order)}
    wj[multi_indices(len(shape), order)[0]][(0,) * len(shape)] = 0.0
    K = grid_stiffness(shape, order, spacing=spacing, periodic=periodic, weights=wj)
    np.testing.assert_allclose(K.toarray(), slow_stiffness(shape, order, spacing, periodic, wj), rtol=1e-12, atol=1e-10)
    # a shared node array and a scalar too
    w = rng.uniform(0.5, 1.5, shape)
    K = grid_stiffness(shape, order, spacing=spacing, periodic=periodic, weights=w)
    ref = slow_stiffness(shape, order, spacing, periodic, {j: w for j in wj})
    np.testing.assert_allclose(K.toarray(), ref, rtol=1e-12, atol=1e-10)
    K3 = grid_stiffness(shape, order, spacing=spacing, periodic=periodic, weights=3.0)
    ones = np.ones(shape)
    ref = slow_stiffness(shape, order, spacing, periodic, {j: 3.0 * ones for j in wj})
    np.testing.assert_allclose(K3.toarray(), ref, rtol=1e-12, atol=1e-10)
    # flattened node weights are accepted
    K = grid_stiffness(shape, order, spacing=spacing, periodic=periodic, weights=w.ravel())
    np.testing.assert_allclose(K.toarray(), grid_stiffness(shape, order, spacing=spacing, periodic=periodic, weights=w).toarray())


@pytest.mark.parametrize("shape,order,spacing,periodic", [c for c in CASES if prod(c[0]) > 6])
def test_blocked_assembly_matches_reference(monkeypatch, shape, order, spacing, periodic):
    # assembly transposes blocks of axis-0 slabs into CSR rows; force many small blocks
    import surfkf.grid_energy as ge

    rng = np.random.default_rng(11)
    w = rng.uniform(0.0, 2.0, shape)
    ref = slow_stiffness(shape, order, spacing, periodic, {j: w for j in multi_indices(len(shape), order)})
    monkeypatch.setattr(ge, "_CHUNK_ROWS", 1)
    np.testing.assert_allclose(grid_stiffness(shape, order, spacing=spacing, periodic=periodic, weights=w).toarray(), ref, rtol=1e-12, atol=1e-10)
    monkeypatch.setattr(ge, "_CHUNK_ROWS", 2 * prod(shape[1:]) + 1)
    np.testing.assert_allclose(grid_stiffness(shape, order, spacing=spacing, periodic=periodic, weights=w).toarray(), ref, rtol=1e-12, atol=1e-10)


def sparse_difference(n, jk, h, periodic):
    """1-D difference of order jk / h^jk whose row r is anchored at node r + jk // 2 (open) or r."""
    coeffs = [(-1) ** (jk - t) * comb(jk, t) / h**jk for t in range(jk + 1)]
    if not periodic:
        return sp.diags(coeffs, list(range(jk + 1)), shape=(n - jk, n), format="csr")
    rows = np.repeat(np.arange(n), jk + 1)
    cols = (rows + np.tile(np.arange(jk + 1) - jk // 2, n)) % n
    return sp.csr_matrix((np.tile(coeffs, n), (rows, cols)), shape=(n, n))


@pytest.mark.parametrize("shape,order,periodic", [((300, 301), 2, (False, True)), ((70000,), 2, False), ((40, 30, 50), 1, (True, False, False))])
def test_large_grid_matches_sparse_kronecker_reference(shape, order, periodic):
    # big enough for several assembly blocks; reference: sum_j c_j vol D_j^T diag(w) D_j
    p = len(shape)
    h = np.linspace(0.5, 1.5, p)
    per = np.broadcast_to(periodic, (p,))
    rng = np.random.default_rng(5)
    w = rng.uniform(0.5, 1.5, shape)
    ref = sp.csr_matrix((prod(shape), prod(shape)))
    for j in multi_indices(p, order):
        D = sparse_difference(shape[0], j[0], h[0], per[0])
        for k in range(1, p):
            D = sp.kron(D, sparse_difference(shape[k], j[k], h[k], per[k]), format="csr")
        sl = tuple(slice(None) if per[k] else slice(j[k] // 2, shape[k] - (j[k] - j[k] // 2)) for k in range(p))
        cj = factorial(order) / prod(factorial(x) for x in j)
        ref = ref + cj * prod(h) * (D.T @ sp.diags(w[sl].ravel()) @ D)
    K = grid_stiffness(shape, order, spacing=h, periodic=periodic, weights=w)
    assert abs(K - ref).max() <= 1e-12 * abs(ref).max()
    assert K.has_canonical_format


def test_deformable_energy_is_the_sum_of_orders_and_pattern_ignores_weights():
    shape, spacing, periodic = (6, 5), (0.5, 0.25), (False, True)
    rng = np.random.default_rng(3)
    w = {1: rng.uniform(0, 1, shape), 2: 0.3, 3: rng.uniform(0, 1, shape)}
    K = deformable_energy_grid(shape, w, spacing=spacing, periodic=periodic)
    ref = sum(grid_stiffness(shape, m, spacing=spacing, periodic=periodic, weights=w[m]) for m in w)
    np.testing.assert_allclose(K.toarray(), ref.toarray(), rtol=1e-12, atol=1e-10)
    w0 = {1: np.zeros(shape), 2: 0.0, 3: 0.0}
    K0 = deformable_energy_grid(shape, w0, spacing=spacing, periodic=periodic)
    assert K0.nnz == K.nnz and abs(K0).max() == 0.0
    np.testing.assert_array_equal(K0.indices, K.indices)
    np.testing.assert_array_equal(K0.indptr, K.indptr)
    assert K.has_sorted_indices
    Ks = deformable_energy_grid(shape, [1, 3], spacing=spacing, periodic=periodic)
    ref = grid_stiffness(shape, 1, spacing=spacing, periodic=periodic) + grid_stiffness(shape, 3, spacing=spacing, periodic=periodic)
    np.testing.assert_allclose(Ks.toarray(), ref.toarray(), rtol=1e-12, atol=1e-10)


# --------------------------------------------------------------------------------------------
# (b) symmetry, PSD, null spaces
# --------------------------------------------------------------------------------------------

NULL_CASES = [
    ((12,), (0.3,)),
    ((6, 7), (0.5, 1.5)),
    ((5, 5, 6), (1.0, 0.7, 0.4)),
]


@pytest.mark.parametrize("shape,spacing", NULL_CASES)
@pytest.mark.parametrize("order", [1, 2, 3])
def test_open_null_space_is_polynomials_of_degree_below_order(shape, spacing, order):
    p = len(shape)
    K = grid_stiffness(shape, order, spacing=spacing)
    A = K.toarray()
    assert np.abs(A - A.T).max() == 0.0  # exactly: (i, j) and (j, i) sum the same products in the same order
    e = np.linalg.eigvalsh(A)
    assert e.min() >= -1e-10 * np.abs(e).max()
    # polynomials of degree < order are killed, and they span the whole null space
    assert n_zero_eigs(A) == comb(order - 1 + p, p)
    X = grid_coordinates(shape, spacing, origin=0.3)
    for a, u in monomials(X, order):
        r = np.abs(A @ u).max() / (np.abs(A).max() * np.abs(u).max())
        if sum(a) < order:
            assert r < 1e-10, (a, r)
    # a degree-`order` monomial is not: its order-th derivative is a non-zero constant
    u = X[:, 0] ** order
    assert energy(K, u) > 1e-3


@pytest.mark.parametrize("shape,periodic,expect", [
    ((9,), True, lambda m: 1),
    ((6, 7), True, lambda m: 1),
    ((4, 5, 4), True, lambda m: 1),
    ((6, 7), (True, False), lambda m: m),  # polynomials of degree < m in the open coordinate only
])
@pytest.mark.parametrize("order", [1, 2, 3])
def test_periodic_null_space(shape, periodic, expect, order):
    K = grid_stiffness(shape, order, spacing=0.5, periodic=periodic)
    A = K.toarray()
    assert np.abs(A - A.T).max() == 0.0  # exactly: (i, j) and (j, i) sum the same products in the same order
    assert np.linalg.eigvalsh(A).min() >= -1e-10 * np.abs(A).max()
    assert n_zero_eigs(A) == expect(order)
    assert np.abs(A @ np.ones(A.shape[0])).max() < 1e-10 * np.abs(A).max()


# --------------------------------------------------------------------------------------------
# (c) convergence to the continuum energy
# --------------------------------------------------------------------------------------------


def periodic_sinusoid_energy(order, L):
    a, b = 2 * np.pi / L[0], 2 * np.pi / L[1]
    return (a * a + b * b) ** order * L[0] * L[1] / 4.0


@pytest.mark.parametrize("order", [1, 2, 3])
def test_periodic_sinusoid_converges_at_second_order(order):
    L = (1.0, 2.0)  # anisotropic spacing: same node count, different lengths
    exact = periodic_sinusoid_energy(order, L)
    hs, errs = [], []
    for n in (16, 32, 64, 128):
        h = (L[0] / n, L[1] / n)
        X = grid_coordinates((n, n), h)
        u = np.sin(2 * np.pi * X[:, 0] / L[0]) * np.cos(2 * np.pi * X[:, 1] / L[1])
        K = grid_stiffness((n, n), order, spacing=h, periodic=True)
        hs.append(h[0])
        errs.append(abs(energy(K, u) - exact) / exact)
    slope = loglog_slope(hs, errs)
    assert 1.9 < slope < 2.1, (slope, errs)
    assert errs[-1] < 1e-2


def test_periodic_3d_membrane_converges_at_second_order():
    hs, errs = [], []
    exact = 3 * (2 * np.pi) ** 2 / 8.0  # u = sin sin sin: three terms of (2 pi)^2 / 8
    for n in (8, 16, 32):
        X = grid_coordinates((n, n, n), 1.0 / n)
        u = np.prod(np.sin(2 * np.pi * X), axis=1)
        K = membrane_energy_grid((n, n, n), spacing=1.0 / n, periodic=True)
        hs.append(1.0 / n)
        errs.append(abs(energy(K, u) - exact) / exact)
    assert 1.9 < loglog_slope(hs, errs) < 2.1


@pytest.mark.parametrize("order", [1, 2])
def test_open_rectangle_sinusoid_converges_at_first_order(order):
    # u = sin(2 pi x) cos(pi y) on [0, 1] x [0, 2], spacing anisotropic (n nodes on both axes);
    # boundary strips of the quadrature give the O(h) term
    a, b = 2 * np.pi, np.pi
    exact = (a * a + b * b) ** order * 2.0 / 4.0
    hs, errs = [], []
    for n in (33, 65, 129, 257):
        h = (1.0 / (n - 1), 2.0 / (n - 1))
        X = grid_coordinates((n, n), h)
        u = np.sin(a * X[:, 0]) * np.cos(b * X[:, 1])
        K = grid_stiffness((n, n), order, spacing=h)
        hs.append(h[0])
        errs.append(abs(energy(K, u) - exact) / exact)
    # O(h) with an O(h^2) term of opposite sign: the fitted slope approaches 1 from below
    slope, finest = loglog_slope(hs, errs), loglog_slope(hs[-2:], errs[-2:])
    assert 0.85 < slope < 1.15 and 0.9 < finest < 1.1, (slope, finest, errs)
    assert errs[-1] < 0.01


def test_open_1d_membrane_of_a_cubic_converges_at_second_order():
    # the staggered first difference covers [0, 1] exactly: midpoint rule, O(h^2)
    hs, errs = [], []
    for n in (11, 21, 41, 81):
        x = np.linspace(0.0, 1.0, n)
        K = membrane_energy_grid(n, spacing=1.0 / (n - 1))
        hs.append(1.0 / (n - 1))
        errs.append(abs(energy(K, x**3) - 9.0 / 5.0))
    assert 1.9 < loglog_slope(hs, errs) < 2.1


def test_open_thin_plate_of_a_polynomial_converges_at_first_order():
    # u = x^2 y + y^3 on [0,1]^2: u_xx = 2y, u_xy = 2x, u_yy = 6y: integral 4/3 + 8/3 + 12 = 16
    hs, errs = [], []
    for n in (11, 21, 41, 81):
        h = 1.0 / (n - 1)
        X = grid_coordinates((n, n), h)
        u = X[:, 0] ** 2 * X[:, 1] + X[:, 1] ** 3
        hs.append(h)
        errs.append(abs(energy(thin_plate_energy_grid((n, n), spacing=h), u) - 16.0))
    assert 0.9 < loglog_slope(hs, errs) < 1.2


# --------------------------------------------------------------------------------------------
# (f) order-3 multinomial weights
# --------------------------------------------------------------------------------------------


def test_order3_energy_of_x2y_is_three_times_uxxy_squared():
    # u = x^2 y: u_xxy = 2, every other 3rd derivative is 0: continuum E_3 = 3 * 4 * area = 12.
    # Differences are exact on cubics; the (2,1) stencils tile (n - 2) h x (n - 1) h of the square.
    hs, errs = [], []
    for n in (6, 11, 21, 41):
        h = 1.0 / (n - 1)
        X = grid_coordinates((n, n), h, origin=-0.5)  # centred: less cancellation in u^T K u
        e = energy(grid_stiffness((n, n), 3, spacing=h), X[:, 0] ** 2 * X[:, 1])
        # (u^T K u with |K| ~ h^-4 loses digits like 1e-16 / h^4)
        np.testing.assert_allclose(e, 12.0 * (n - 2) * h * (n - 1) * h, rtol=1e-6)
        hs.append(h)
        errs.append(abs(e - 12.0))
    assert 0.95 < loglog_slope(hs, errs) < 1.05


def test_order3_weights_of_every_multi_index_on_a_general_cubic():
    (nx, ny), (hx, hy) = (7, 9), (0.3, 0.2)
    X = grid_coordinates((nx, ny), (hx, hy), origin=(-1.0, 0.5))
    x, y = X[:, 0], X[:, 1]
    a, b, c, d = 0.7, -1.3, 2.1, 0.4
    u = a * x**3 + b * x**2 * y + c * x * y**2 + d * y**3
    # (multinomial weight, derivative value, number of stencils along x and y)
    terms = [(1, 6 * a, nx - 3, ny), (3, 2 * b, nx - 2, ny - 1), (3, 2 * c, nx - 1, ny - 2), (1, 6 * d, nx, ny - 3)]
    expect = sum(wt * dv**2 * (sx * hx) * (sy * hy) for wt, dv, sx, sy in terms)
    K = grid_stiffness((nx, ny), 3, spacing=(hx, hy))
    np.testing.assert_allclose(energy(K, u), expect, rtol=1e-9)


# --------------------------------------------------------------------------------------------
# (d) weights: anchors, tears, creases
# --------------------------------------------------------------------------------------------


def test_1d_anchor_rules_for_node_weights():
    n, i = 8, 3
    w1 = np.ones(n)
    w1[i] = 0.0
    L = path_laplacian(n)
    L[i, i] -= 1
    L[i + 1, i + 1] -= 1
    L[i, i + 1] = L[i + 1, i] = 0
    np.testing.assert_array_equal(membrane_energy_grid(n, weight=w1).toarray(), L)
    # w2[i] = 0: a V with its kink at node i has zero bending energy; a kink elsewhere does not
    x = np.arange(n, dtype=float)
    w2 = np.ones(n)
    w2[i] = 0.0
    assert energy(thin_plate_energy_grid(n, weight=w2), np.abs(x - i)) == 0.0
    assert energy(thin_plate_energy_grid(n, weight=w2), np.abs(x - i - 1)) > 1.0
    # the tear needs w1[i] = w2[i] = w2[i + 1] = 0, which is what tear_weights gives
    tw = tear_weights((n,), 0, i)
    np.testing.assert_array_equal(tw[1][(1,)], w1)
    w2t = np.ones(n)
    w2t[[i, i + 1]] = 0.0
    np.testing.assert_array_equal(tw[2][(2,)], w2t)
    K = deformable_energy_grid(n, {1: w1, 2: w2t})
    assert abs(K[: i + 1, i + 1 :]).max() == 0.0
    cw = crease_weights((n,), 0, i, (1, 2, 3))
    np.testing.assert_array_equal(cw[1][(1,)], np.ones(n))
    np.testing.assert_array_equal(cw[2][(2,)], w2)
    w3 = np.ones(n)
    w3[[i - 1, i]] = 0.0
    np.testing.assert_array_equal(cw[3][(3,)], w3)


@pytest.mark.parametrize("shape,axis,index,periodic", [
    ((6, 7), 0, 2, False),
    ((6, 7), 1, 3, (False, True)),
    ((5, 4, 6), 2, 2, False),
    ((7, 5), 0, 0, False),
    ((9, 4), 0, 3, (False, True)),
])
@pytest.mark.parametrize("orders", [{1: 1.0, 2: 0.5}, {2: 1.0}, {1: 2.0, 2: 1.0, 3: 0.25}])
def test_tear_decouples_into_the_two_sides(shape, axis, index, periodic, orders):
    p = len(shape)
    spacing = tuple(0.5 + 0.25 * k for k in range(p))
    per = periodic if isinstance(periodic, tuple) else (periodic,) * p
    w = tear_weights(shape, axis, index, orders, periodic=periodic)
    if per[axis]:
        # a closed axis needs a second tear (here across the wrap-around) to fall apart
        w = tear_weights(shape, axis, shape[axis] - 1, w, periodic=periodic)
    K = deformable_energy_grid(shape, w, spacing=spacing, periodic=periodic)
    coord = np.unravel_index(np.arange(prod(shape)), shape)[axis]
    a, b = np.flatnonzero(coord <= index), np.flatnonzero(coord > index)
    assert abs(K[a][:, b]).max() == 0.0 and abs(K[b][:, a]).max() == 0.0
    # each block is exactly the model on its own sub-grid, with natural boundaries at the tear
    sub_per = tuple(False if k == axis else per[k] for k in range(p))
    # null space of the lowest order: polynomials of degree < min(orders) in the open coordinates
    n_open = p - sum(sub_per)
    expect = comb(min(orders) - 1 + n_open, n_open)
    for side, n_side in ((a, index + 1), (b, shape[axis] - index - 1)):
        sub = list(shape)
        sub[axis] = n_side
        if n_side >= max(orders) + 1:
            ref = deformable_energy_grid(tuple(sub), orders, spacing=spacing, periodic=sub_per)
            np.testing.assert_allclose(K[side][:, side].toarray(), ref.toarray(), rtol=1e-12, atol=1e-12)
            # so each side keeps its own null space
            assert n_zero_eigs(K[side][:, side]) == expect
    if min(index + 1, shape[axis] - index - 1) >= max(orders) + 1:
        assert n_zero_eigs(K) == 2 * expect


def test_periodic_snake_torn_becomes_an_open_snake():
    n, i = 9, 5
    orders = {1: 1.0, 2: 0.3}
    K = deformable_energy_grid(n, tear_weights(n, 0, i, orders, periodic=True), periodic=True)
    perm = (np.arange(n) + i + 1) % n  # start right after the tear
    ref = deformable_energy_grid(n, orders)
    np.testing.assert_allclose(K.toarray()[np.ix_(perm, perm)], ref.toarray(), atol=1e-13)
    # tearing the wrap-around link (index n - 1) of a closed snake gives the open snake directly
    K = deformable_energy_grid(n, tear_weights(n, 0, n - 1, orders, periodic=True), periodic=True)
    np.testing.assert_allclose(K.toarray(), ref.toarray(), atol=1e-13)


def test_tears_compose_and_leave_other_weights_alone():
    shape = (8, 8)
    w = tear_weights(shape, 0, 3, {1: 2.0, 2: 1.0})
    w = tear_weights(shape, 1, 4, w)
    K = deformable_energy_grid(shape, w)
    i, j = np.unravel_index(np.arange(64), shape)
    quadrant = (i > 3).astype(int) * 2 + (j > 4)
    for q in range(4):
        for r in range(4):
            if q != r:
                assert abs(K[quadrant == q][:, quadrant == r]).max() == 0.0
    assert n_zero_eigs(K) == 4
    # stencils not crossing a tear keep the given weight
    assert w[1][(1, 0)][0, 0] == 2.0 and w[2][(0, 2)][3, 1] == 1.0 and w[2][(2, 0)][3, 1] == 0.0


@pytest.mark.parametrize("shape,axis,index", [((9,), 0, 4), ((9, 6), 0, 3), ((5, 9), 1, 5), ((4, 9, 5), 1, 2)])
def test_crease_allows_a_kink_but_not_a_tear(shape, axis, index):
    p = len(shape)
    spacing = tuple(0.5 + 0.3 * k for k in range(p))
    X = grid_coordinates(shape, spacing)
    s = X[:, axis]
    others = X.sum(axis=1) - s
    v = np.abs(s - index * spacing[axis]) + 0.3 * others + 1.0  # continuous, piecewise linear
    w = crease_weights(shape, axis, index, {1: 1.0, 2: 1.0})
    Ktp = grid_stiffness(shape, 2, spacing=spacing, weights=w[2])
    assert abs(energy(Ktp, v)) < 1e-14 * abs(Ktp).sum() * np.abs(v).max() ** 2
    assert energy(thin_plate_energy_grid(shape, spacing=spacing), v) > 1.0
    # the membrane part is untouched
    Kc = deformable_energy_grid(shape, w, spacing=spacing)
    Km = membrane_energy_grid(shape, spacing=spacing)
    np.testing.assert_allclose(energy(Kc, v), energy(Km, v), rtol=1e-12)
    # a step (position discontinuity) still costs energy with the crease weights
    step = (s > index * spacing[axis]).astype(float)
    assert energy(Kc, step) > 0.5 * energy(Km, step) > 0
    # and the crease model is still PSD with only the constants in its null space
    assert n_zero_eigs(Kc) == 1 and np.linalg.eigvalsh(Kc.toarray()).min() > -1e-10


# --------------------------------------------------------------------------------------------
# (e) coordinates and interpolation
# --------------------------------------------------------------------------------------------


def test_grid_coordinates_order_matches_ravel():
    shape, h, o = (3, 4, 2), (0.5, 2.0, 1.5), (1.0, -1.0, 0.0)
    X = grid_coordinates(shape, h, o)
    assert X.shape == (24, 3) and X.dtype == np.float64
    idx = np.stack(np.unravel_index(np.arange(24), shape), axis=1)
    np.testing.assert_allclose(X, np.array(o) + idx * np.array(h))
    np.testing.assert_allclose(grid_coordinates(5, 0.25)[:, 0], np.arange(5) * 0.25)


@pytest.mark.parametrize("shape,spacing,origin", [((9,), 0.3, -1.0), ((5, 7), (0.5, 0.2), (1.0, -2.0)), ((4, 3, 5), 1.0, 0.0)])
def test_interpolation_reproduces_linear_functions(shape, spacing, origin):
    p = len(shape)
    h = np.broadcast_to(spacing, (p,))
    o = np.broadcast_to(origin, (p,))
    rng = np.random.default_rng(7)
    ext = (np.array(shape) - 1) * h
    P = o + rng.uniform(0, 1, (50, p)) * ext
    P = np.vstack([P, o, o + ext])  # both corners of the domain
    H = grid_interpolation(shape, P, spacing=spacing, origin=origin)
    assert isinstance(H, sp.csr_matrix) and H.shape == (52, prod(shape))
    np.testing.assert_allclose(np.asarray(H.sum(axis=1)).ravel(), 1.0, rtol=1e-14)
    assert H.data.min() >= 0.0 and (H.getnnz(axis=1) == 2**p).all()
    X = grid_coordinates(shape, spacing, origin)
    g = rng.normal(size=p)
    np.testing.assert_allclose(H @ (X @ g + 0.7), P @ g + 0.7, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(H @ X, P, rtol=1e-12, atol=1e-12)
    # at the nodes H is the identity
    np.testing.assert_allclose(grid_interpolation(shape, X, spacing=spacing, origin=origin).toarray(), np.eye(prod(shape)), atol=1e-12)


def test_interpolation_is_multilinear_not_just_linear():
    # bilinear reproduces x*y exactly inside one cell; a quadratic is not reproduced
    X = grid_coordinates((3, 3), 1.0)
    P = np.array([[0.25, 0.5], [1.5, 1.75]])
    H = grid_interpolation((3, 3), P)
    np.testing.assert_allclose(H @ (X[:, 0] * X[:, 1]), P[:, 0] * P[:, 1])
    assert abs((H @ X[:, 0] ** 2)[0] - 0.25**2) > 0.1


def test_interpolation_matrix_is_canonical_and_takes_no_points():
    rng = np.random.default_rng(3)
    shape = (4, 5, 3)
    P = rng.uniform(0.0, 1.0, (50, 3)) * (np.array(shape) - 1)
    H = grid_interpolation(shape, P)
    # eight distinct, increasing columns per row, flagged canonical without a sort
    assert H.has_canonical_format and np.all(np.diff(H.indices.reshape(50, 8), axis=1) > 0)
    ref = H.copy()
    ref.has_canonical_format = False
    ref.sum_duplicates()
    assert np.array_equal(ref.indices, H.indices) and np.array_equal(ref.data, H.data)
    E = grid_interpolation(shape, np.zeros((0, 3)))
    assert E.shape == (0, 60) and E.nnz == 0


def test_periodic_interpolation_wraps():
    n, h = 6, 0.5
    H = grid_interpolation(n, np.array([2.75, 2.75 + 3.0, 2.75 - 6.0, 0.5]), spacing=h, periodic=True)
    A = H.toarray()
    np.testing.assert_allclose(A[0], [0.5, 0, 0, 0, 0, 0.5])  # last cell joins node 5 to node 0
    np.testing.assert_allclose(A[1], A[0])
    np.testing.assert_allclose(A[2], A[0])
    np.testing.assert_allclose(A[3], [0, 1, 0, 0, 0, 0])
    assert H.has_sorted_indices
    # mixed: periodic in x, open in y
    H = grid_interpolation((4, 3), np.array([[-0.5, 1.0]]), periodic=(True, False))
    u = np.arange(12.0)
    # x = -0.5 wraps to 3.5: halfway between rows 3 and 0 at column 1
    np.testing.assert_allclose(H @ u, [0.5 * (3 * 3 + 1) + 0.5 * 1])
    with pytest.raises(InputError, match="outside open axis 1"):
        grid_interpolation((4, 3), np.array([[0.0, 2.5]]), periodic=(True, False))


def test_interpolation_rejects_points_outside_and_bad_points():
    with pytest.raises(InputError, match=r"1 of 2 points lie outside open axis 0.*row 1"):
        grid_interpolation(5, np.array([[0.5], [4.2]]))
    with pytest.raises(InputError, match="outside"):
        grid_interpolation((5, 5), np.array([[1.0, -0.1]]))
    grid_interpolation(5, np.array([4.0 + 1e-12, -1e-12]))  # round-off at the ends is clamped
    with pytest.raises(InputError, match=r"expected shape \(n, 2\)"):
        grid_interpolation((5, 5), np.zeros((3, 3)))
    with pytest.raises(InputError, match="NaN"):
        grid_interpolation((5, 5), np.array([[np.nan, 1.0]]))
    with pytest.raises(InputError, match="at least 2 nodes"):
        grid_interpolation((1, 5), np.zeros((1, 2)))


# --------------------------------------------------------------------------------------------
# validation
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kwargs,match", [
    (dict(shape=(0, 4), order=1), r"at least 1 node.*got \(0, 4\)"),
    (dict(shape=(4.0, 4), order=1), r"tuple of ints, got \(4.0, 4\)"),
    (dict(shape="44", order=1), "tuple of positive ints"),
    (dict(shape=(), order=1), "non-empty"),
    (dict(shape=(5, 5), order=0), r"order: expected an int >= 1, got 0"),
    (dict(shape=(5, 5), order=2.0), "order"),
    (dict(shape=(5, 5), order=True), "order"),
    (dict(shape=(2, 5), order=2), r"axis 0 \(open\) has 2 nodes, but an order-2 stencil needs at least 3"),
    (dict(shape=(5, 3), order=3, periodic=True), r"axis 1 \(periodic\) has 3 nodes"),
    (dict(shape=(5, 5), order=1, spacing=0.0), r"spacing\[0\]: expected a finite positive number, got 0.0"),
    (dict(shape=(5, 5), order=1, spacing=(1.0, -1.0)), r"spacing\[1\]"),
    (dict(shape=(5, 5), order=1, spacing=(1.0, np.nan)), r"spacing\[1\]"),
    (dict(shape=(5, 5), order=1, spacing=(1.0, 1.0, 1.0)), "2 values"),
    (dict(shape=(5, 5), order=1, periodic=(True,)), "2 bools"),
    (dict(shape=(5, 5), order=1, periodic=1), "bool"),
    (dict(shape=(5, 5), order=1, weights=np.ones((5, 4))), r"shape \(5, 5\).*got shape \(5, 4\)"),
    (dict(shape=(5, 5), order=1, weights=-1.0), "non-negative weight, got -1.0"),
    (dict(shape=(5, 5), order=1, weights=np.full((5, 5), np.nan)), "NaN"),
    (dict(shape=(5, 5), order=1, weights=-np.ones((5, 5))), ">= 0"),
    (dict(shape=(5, 5), order=1, weights="heavy"), "weights"),
    (dict(shape=(5, 5), order=2, weights={(2, 0): 1.0, (0, 2): 1.0}), r"lacks multi-indices \[\(1, 1\)\]"),
    (dict(shape=(5, 5), order=2, weights={(2, 0): 1.0, (1, 1): 1.0, (0, 2): 1.0, (1, 0): 1.0}), r"summing to 2.*got \(1, 0\)"),
    (dict(shape=(5, 5), order=1, weights={(1, 0): 1.0, (0, 1): -2.0}), r"weights\[\(0, 1\)\]"),
])
def test_grid_stiffness_rejects_bad_input(kwargs, match):
    shape, order = kwargs.pop("shape"), kwargs.pop("order")
    with pytest.raises(InputError, match=match):
        grid_stiffness(shape, order, **kwargs)


def test_inputs_are_not_mutated_and_other_validation():
    w = np.ones((5, 5))
    w_copy = w.copy()
    tear_weights((5, 5), 0, 2, {1: w, 2: w})
    grid_stiffness((5, 5), 2, weights=w)
    np.testing.assert_array_equal(w, w_copy)
    with pytest.raises(InputError, match=r"needs 0 <= index <= 3, got 4"):
        tear_weights((5, 5), 0, 4)
    tear_weights((5, 5), 0, 4, periodic=True)
    with pytest.raises(InputError, match=r"needs 1 <= index <= 3, got 0"):
        crease_weights((5, 5), 1, 0)
    with pytest.raises(InputError, match=r"axis: expected an int in \[0, 2\)"):
        tear_weights((5, 5), 2, 1)
    with pytest.raises(InputError, match="at least one order"):
        deformable_energy_grid((5, 5), {})
    with pytest.raises(InputError, match="key"):
        deformable_energy_grid((5, 5), {0: 1.0})
    with pytest.raises(InputError, match="order-3 stencil"):
        deformable_energy_grid((5, 3), {1: 1.0, 3: 1.0})
    with pytest.raises(InputError, match="origin"):
        grid_coordinates((3, 3), 1.0, (0.0, np.inf))
    with pytest.raises(InputError, match="p: expected"):
        multi_indices(0, 2)
    assert multi_indices(2, 2) == [(2, 0), (1, 1), (0, 2)]
    assert len(multi_indices(3, 3)) == 10
