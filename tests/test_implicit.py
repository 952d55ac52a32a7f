"""The implicit (level-set) template: its operators, its field and its mesh, against exact geometry."""

import numpy as np
import pytest
import scipy.sparse as sp

from surfkf.errors import InputError
from surfkf.grid_energy import membrane_energy_grid
from surfkf.implicit import (_surface_area, dense_samples, edge_differences, implicit_template, indicator_field, level_set_mesh, point_areas,
                             splat_normals, taubin_smooth)
from surfkf.metrics import is_closed
from surfkf.shapes import icosphere


def _sphere_samples(n, R, c, rng, noise=0.0):
    X = rng.normal(size=(n, 3))
    N = X / np.linalg.norm(X, axis=1, keepdims=True)
    P = c + R * N + noise * rng.normal(size=(n, 1)) * N
    return P, N


def test_edge_differences_is_the_membrane_square_root():
    shape, h = (4, 5, 6), 0.3
    G = edge_differences(shape)
    K = membrane_energy_grid(shape, spacing=h)
    assert abs(h * (G.T @ G) - K).max() < 1e-12
    assert np.allclose(G @ np.ones(G.shape[1]), 0.0)  # constants are free
    # a linear field has the same difference along every edge of an axis
    idx = np.indices(shape).reshape(3, -1).T
    d = G @ (idx @ np.array([1.0, 2.0, 3.0]))
    ne = [(shape[0] - 1) * shape[1] * shape[2], shape[0] * (shape[1] - 1) * shape[2]]
    assert np.allclose(d[:ne[0]], 1.0) and np.allclose(d[ne[0]:ne[0] + ne[1]], 2.0) and np.allclose(d[ne[0] + ne[1]:], 3.0)


def test_splatted_normals_of_a_plane_jump_by_one_across_it():
    # Samples of the plane z = 0.37 with area weights: along every z-line of edges, the jumps
    # g sum to the indicator's unit step (module docstring), and x/y edges get nothing.
    rng = np.random.default_rng(0)
    h, shape, origin = 0.1, (8, 8, 8), np.zeros(3)
    n = 40000
    P = np.column_stack([rng.uniform(0.2, 0.5, n), rng.uniform(0.2, 0.5, n), np.full(n, 0.37)])
    N = np.tile([0.0, 0.0, 1.0], (n, 1))
    a = np.full(n, 0.3 * 0.3 / n)
    g = splat_normals(P, N, a, shape, origin, h)
    nx = 7 * 8 * 8
    gz = g[2 * nx:].reshape(8, 8, 7)
    assert np.allclose(g[:2 * nx], 0.0)
    column = gz.sum(axis=2)
    inner = column[3:5, 3:5]  # columns whose support lies inside the sampled square
    assert np.allclose(inner, 1.0, atol=0.03)
    assert abs(gz.sum() * h * h - 0.3 * 0.3) < 1e-9  # total flux = sampled area


def test_point_areas_of_a_uniform_sample():
    rng = np.random.default_rng(1)
    n = 20000
    P = np.column_stack([rng.uniform(0, 1, n), rng.uniform(0, 1, n), np.zeros(n)])
    a = point_areas(P)
    assert 0.6 / n < np.median(a) < 1.6 / n  # about 1/n of the unit square each


@pytest.mark.parametrize("noise", [0.0, 0.002])
def test_indicator_level_set_of_a_sphere(noise):
    rng = np.random.default_rng(2)
    R, c = 0.1, np.array([0.01, -0.02, 0.03])
    P, N = _sphere_samples(30000, R, c, rng, noise)
    field = indicator_field(P, N, cells=48)
    # outside indicator: low inside, high outside, the level set through the data
    assert field(c[None])[0] < field.iso < field(c[None] + [2.0 * R, 0, 0])[0]
    V, F = level_set_mesh(field)
    r = np.linalg.norm(V - c, axis=1)
    assert is_closed(F)
    assert np.abs(r - R).max() < 0.5 * field.spacing
    assert abs(np.mean(r) - R) < 0.1 * field.spacing
    # outward orientation: positive enclosed volume close to the sphere's
    vol = np.einsum("ij,ij->i", V[F[:, 0]], np.cross(V[F[:, 1]], V[F[:, 2]])).sum() / 6
    assert abs(vol / (4 / 3 * np.pi * R**3) - 1) < 0.03
    # well-shaped triangles (the mesh operators need them)
    e = [np.linalg.norm(V[F[:, i]] - V[F[:, (i + 1) % 3]], axis=1) for i in range(3)]
    area = 0.5 * np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)
    q = 4 * np.sqrt(3) * area / (e[0] ** 2 + e[1] ** 2 + e[2] ** 2)
    assert q.min() > 0.2 and np.median(q) > 0.85


def test_level_set_error_falls_with_the_grid_spacing():
    rng = np.random.default_rng(3)
    R = 0.1
    P, N = _sphere_samples(60000, R, np.zeros(3), rng)
    errs = []
    for cells in (16, 32):
        field = indicator_field(P, N, cells=cells)
        V, _ = level_set_mesh(field, 2000)
        errs.append(np.sqrt(np.mean((np.linalg.norm(V, axis=1) - R) ** 2)))
    assert errs[1] < 0.6 * errs[0]  # first order in h (measured ratio 0.46)


def test_inverted_normals_do_not_give_the_object():
    rng = np.random.default_rng(4)
    P, N = _sphere_samples(20000, 0.1, np.zeros(3), rng)
    field = indicator_field(P, -N, cells=32)
    assert field(np.zeros((1, 3)))[0] > field.iso  # the centre now reads as "outside"


def test_taubin_smoothing_keeps_the_shape_and_damps_roughness():
    rng = np.random.default_rng(5)
    V, F = icosphere(4, 1.0)
    noisy = V * (1 + 0.01 * rng.normal(size=(V.shape[0], 1)))
    before = noisy.copy()
    S = taubin_smooth(noisy, F, 10)
    r = np.linalg.norm(S, axis=1)
    assert np.std(r) < 0.5 * 0.01  # roughness damped (measured 0.37x: white noise has smooth parts too)
    assert abs(np.mean(r) - 1.0) < 0.003  # no shrinking (plain Laplacian smoothing shrinks ~2 %)
    assert np.array_equal(noisy, before)  # input untouched
    assert np.allclose(taubin_smooth(V, F, 0), V)


def test_implicit_template_on_a_sphere_scan_and_bad_input():
    rng = np.random.default_rng(6)
    P, N = _sphere_samples(20000, 0.1, np.zeros(3), rng, 0.001)
    for target in (1500,):
        T = implicit_template(P, N, target, cells=32)
        assert is_closed(T.F) and abs(np.mean(np.linalg.norm(T.V, axis=1)) - 0.1) < 1e-3
        assert 0.75 * target < T.n_vertices < 1.25 * target
    # finer than the grid allows (point spacing bound): resampled finer, still the sphere
    T = implicit_template(P[:3000], N[:3000], 20000, cells=32)
    assert 0.75 * 20000 < T.n_vertices < 1.25 * 20000 and abs(np.mean(np.linalg.norm(T.V, axis=1)) - 0.1) < 2e-3
    T2 = implicit_template(P, N, edge_length=0.01, cells=32)
    assert 0.008 < T2.mean_edge_length < 0.0125
    with pytest.raises(InputError, match="normals"):
        indicator_field(P, N[:10])
    with pytest.raises(InputError, match="at least 16"):
        indicator_field(P[:5], N[:5])


def test_surface_area_of_a_coarse_field_and_the_grid_it_sets(monkeypatch):
    rng = np.random.default_rng(8)
    P, N = _sphere_samples(30000, 0.1, np.zeros(3), rng, 0.0005)
    a = point_areas(P)
    exact = 4.0 * np.pi * 0.1**2
    # all points, and every second one standing for two (more points than the samples)
    for samples in (50000, 15000):
        assert abs(_surface_area(P, N, a, {}, samples=samples) / exact - 1.0) < 0.03
    # the grid follows the wanted count, not `cells` (a floor): one field at the spacing marching
    # cubes needs, 4x the vertices at half the spacing (level_set_mesh would resample any grid)
    import surfkf.implicit as implicit

    solved = []

    def recording(*args, **kwargs):
        field = indicator_field(*args, **kwargs)
        if kwargs.get("spacing") is not None:
            solved.append(field.spacing)
        return field

    monkeypatch.setattr(implicit, "indicator_field", recording)
    n1 = implicit_template(P, N, 1500, cells=8).n_vertices
    n4 = implicit_template(P, N, 6000, cells=8).n_vertices
    assert 0.8 * 1500 < n1 < 1.2 * 1500 and 0.8 * 6000 < n4 < 1.2 * 6000
    assert len(solved) == 2 and solved[0] / solved[1] == pytest.approx(2.0, rel=0.05)


def test_dense_samples_is_one_query_for_strays_and_areas():
    from surfkf.fit import isolated_points

    rng = np.random.default_rng(9)
    P, _ = _sphere_samples(5000, 0.1, np.zeros(3), rng)
    far = rng.uniform(-1.0, 1.0, (20, 3)) * 3.0  # sparse, far outside
    Q = np.vstack([P, far])
    keep, a = dense_samples(Q)
    assert np.array_equal(keep, ~isolated_points(Q)) and not keep[-20:].any() and keep[:-20].mean() > 0.99
    # the strays are never among a dense point's 10 neighbours here: the same areas as measured alone
    assert np.allclose(a, point_areas(Q[keep]))
    keep_few, a_few = dense_samples(Q[:8])  # too few to measure areas: the template says why
    assert keep_few.shape == (8,) and a_few is None


def test_indicator_field_takes_precomputed_areas():
    rng = np.random.default_rng(4)
    P, N = _sphere_samples(4000, 0.1, np.zeros(3), rng)
    N[:7] = 0.0  # rows without a normal are dropped, with their areas
    ok = np.linalg.norm(N, axis=1) > 0.5
    ref = indicator_field(P, N, cells=24)
    a = np.ones(len(P))
    a[ok] = point_areas(P[ok])
    got = indicator_field(P, N, cells=24, areas=a)
    assert np.array_equal(got.values, ref.values) and got.iso == ref.iso
    a[:7] = -1.0  # ignored: their normals are dropped
    assert np.array_equal(indicator_field(P, N, cells=24, areas=a).values, ref.values)
    T = implicit_template(P, N, 3000, cells=24)
    assert np.array_equal(implicit_template(P, N, 3000, cells=24, areas=a).V, T.V)
    with pytest.raises(InputError, match="areas"):
        indicator_field(P, N, areas=a[:-1])
    a[10] = 0.0
    with pytest.raises(InputError, match="areas"):
        indicator_field(P, N, areas=a)


def test_prior_smoothing_keeps_planes_and_damps_roughness():
    from surfkf.prior import prior_smoothed
    from surfkf.shapes import grid_patch
    from surfkf.surface import TriMesh

    V, F = grid_patch(21, 21, size=(1.0, 1.0))
    tilted = V.copy()
    tilted[:, 2] = 0.3 * V[:, 0] - 0.2 * V[:, 1] + 0.1  # an affine field: the thin plate's null space
    S = prior_smoothed(TriMesh(tilted, F), 0.2)
    assert np.abs(S.V - tilted).max() < 1e-9
    rng = np.random.default_rng(7)
    noisy = V.copy()  # the plane z = 0 with rough heights (measured relative to the plane)
    noisy[:, 2] += 0.01 * rng.normal(size=V.shape[0])
    R = prior_smoothed(TriMesh(noisy, F), 0.2).V[:, 2]
    assert np.std(R) < 0.1 * 0.01  # measured 0.07x
    R2 = prior_smoothed(TriMesh(noisy, F), 0.4).V[:, 2]
    assert np.std(R2) < np.std(R)  # longer length, stronger damping


def test_thin_plate_smoothing_keeps_a_closed_surface_membrane_would_shrink_it():
    from surfkf.prior import prior_smoothed
    from surfkf.surface import TriMesh

    V, F = icosphere(4, 0.1)
    T = TriMesh(V, F)
    ell = 1.5 * T.mean_edge_length
    r_tp = np.linalg.norm(prior_smoothed(T, ell, "thin-plate").V, axis=1).mean()
    r_m = np.linalg.norm(prior_smoothed(T, ell, "membrane").V, axis=1).mean()
    assert abs(r_tp - 0.1) < 2e-4  # measured 0.07 mm of 100
    assert 0.1 - r_m > 10 * (0.1 - r_tp)  # the membrane low-pass is a curvature flow


def test_edge_laplacian_and_divergence_equal_the_products_with_g():
    from surfkf.implicit import edge_divergence, edge_laplacian

    rng = np.random.default_rng(2)
    for shape in [(4, 5, 6), (2, 3, 7), (5, 2, 2)]:
        G = edge_differences(shape)
        n = int(np.prod(shape))
        d = rng.uniform(0, 1, n)
        L = edge_laplacian(shape, d)
        assert abs(L - (G.T @ G + sp.diags(d))).max() < 1e-14
        g = rng.standard_normal(G.shape[0])
        np.testing.assert_allclose(edge_divergence(shape, g), G.T @ g, atol=1e-12)
    with pytest.raises(InputError):
        edge_divergence((3, 3, 3), np.zeros(5))


def test_noise_bounds_the_screening_weight():
    # sigma caps beta at SCREENING_NOISE (h / sigma)^2 and changes nothing below the cap
    from surfkf.implicit import SCREENING_NOISE

    rng = np.random.default_rng(7)
    P, N = _sphere_samples(4000, 0.1, np.zeros(3), rng, noise=1e-3)
    base = indicator_field(P, N, cells=24)
    h = base.spacing
    sig = 2.0 * h  # (h / sigma)^2 = 0.25, below the default weight 4
    capped = indicator_field(P, N, cells=24, sigma=sig)
    same = indicator_field(P, N, cells=24, screening=SCREENING_NOISE * (h / sig) ** 2)
    assert np.allclose(capped.values, same.values, atol=1e-12) and capped.iso == same.iso
    assert not np.allclose(capped.values, base.values, atol=1e-3)
    small = indicator_field(P, N, cells=24, sigma=1e-3 * h)  # far below the cap: the default weight
    assert np.allclose(small.values, base.values, atol=1e-12)
    with pytest.raises(InputError, match="sigma"):
        indicator_field(P, N, cells=24, sigma=-1.0)


def test_noise_aware_screening_keeps_a_noisy_thin_slab_unfolded():
    # A rounded slab (rim radius ~ 3 mm) sampled with 2.5 mm noise, about the grid spacing: at the
    # default screening the level set follows the noise and folds at the rims; bounded by the
    # noise it stays within half the error.
    from surfkf.metrics import signed_distances
    from surfkf.surface import TriMesh

    U, F = icosphere(5, 1.0)
    V = U * (np.sum(U**6, axis=1) ** (-1 / 6))[:, None] * np.array([0.06, 0.05, 0.0125])
    m = TriMesh(V, F)
    rng = np.random.default_rng(0)
    n, sig = 60000, 2.5e-3
    f = rng.choice(len(F), n, p=m.face_areas / m.face_areas.sum())
    X = np.einsum("ij,ijk->ik", rng.dirichlet(np.ones(3), n), V[F[f]])
    P = X + sig * rng.normal(size=(n, 3))
    errs = {}
    for s in (None, sig):
        T = implicit_template(P, m.face_normals[f], 6000, sigma=s)
        e = signed_distances(T.V, V, F)
        errs[s] = (np.sqrt(np.mean(e**2)), np.abs(e).max())
    assert errs[sig][0] < 0.7 * errs[None][0]  # measured 0.45 vs 0.79 mm
    assert errs[sig][1] < 0.6 * errs[None][1]  # measured 1.38 vs 3.41 mm
