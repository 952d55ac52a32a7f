"""Spring measurements assembled per triangle, and the incidence-angle noise model."""

import numpy as np
import pytest
import scipy.sparse as sp

from surfkf.errors import InputError
from surfkf.face_assembly import assemble_face_blocks, face_pair_pattern, sum_per_face
from surfkf.incidence import COS_CLIP, incidence_cosines, incidence_exponent, normal_noise_factor
from surfkf.measurements import Measurement, SpringMeasurement, spring_terms
from surfkf.shapes import icosphere
from surfkf.surface import Attachment, TriMesh


def _attached(mesh, m, rng):
    face = rng.integers(0, mesh.n_faces, m)
    bary = rng.dirichlet([1.0, 1.0, 1.0], m)
    pts = np.einsum("mk,mkj->mj", bary, mesh.V[mesh.F[face]])
    att = Attachment(face, bary, pts, mesh.face_normals[face])
    return att, pts + 1e-3 * rng.standard_normal((m, 3))


def test_face_blocks_are_the_sum_of_scattered_triangle_blocks():
    rng = np.random.default_rng(0)
    V, F = icosphere(2, 1.0)
    B = rng.standard_normal((F.shape[0], 3, 3))
    A = assemble_face_blocks(face_pair_pattern(F, V.shape[0]), B)
    # slow reference: a coo matrix of every block entry (duplicates summed)
    rows = np.repeat(F, 3, axis=1).ravel()
    cols = np.tile(F, (1, 3)).ravel()
    ref = sp.coo_matrix((B.ravel(), (rows, cols)), shape=(V.shape[0],) * 2).tocsr()
    assert abs(A - ref).max() < 1e-12 * abs(ref).max()
    # the pattern is that of the vertices sharing a triangle (here every edge plus the diagonal)
    n_edges = 3 * F.shape[0] // 2
    assert A.nnz == V.shape[0] + 2 * n_edges
    assert A.has_sorted_indices
    # symmetric blocks give a symmetric matrix; the pattern is not shared with the result
    S = assemble_face_blocks(face_pair_pattern(F, V.shape[0]), B + B.transpose(0, 2, 1))
    assert abs(S - S.T).max() == 0.0
    pat = face_pair_pattern(F, V.shape[0])
    M = assemble_face_blocks(pat, B)
    M.indices[:] = 0
    assert pat.indices.max() > 0
    with pytest.raises(InputError, match="blocks"):
        assemble_face_blocks(pat, B[:-1])
    with pytest.raises(InputError, match="indices"):
        face_pair_pattern(F, V.shape[0] - 1)


def test_sum_per_face_matches_a_loop():
    rng = np.random.default_rng(1)
    face = rng.integers(0, 7, 200)
    vals = rng.standard_normal((200, 2, 3))
    out = sum_per_face(face, vals, 9)
    ref = np.zeros((9, 2, 3))
    for f, v in zip(face, vals):
        ref[f] += v
    np.testing.assert_allclose(out, ref, atol=1e-12)
    assert not out[7:].any()
    with pytest.raises(InputError, match="face"):
        sum_per_face(face[:-1], vals, 9)


def test_spring_normal_equations_equal_the_product_of_their_rows():
    rng = np.random.default_rng(2)
    mesh = TriMesh(*icosphere(3, 0.1))
    att, P = _attached(mesh, 5000, rng)
    s = rng.uniform(5e-4, 2e-3, 5000)
    N = mesh.vertex_normals + 0.1 * rng.standard_normal(mesh.V.shape)  # any directions
    meas = spring_terms(mesh, P, s, att, N)
    assert isinstance(meas, SpringMeasurement) and isinstance(meas, Measurement)
    A, b = meas.normal_equations()
    H = meas.H  # built on demand: 3 rows per point, x y z of d - v(x)
    assert H.shape == (15000, mesh.n_vertices) and meas.Rinv.shape == (15000,)
    delta = rng.standard_normal(mesh.n_vertices)
    moved_att = np.einsum("mk,mkj->mj", att.bary, (delta[:, None] * N)[mesh.F[att.face]])
    np.testing.assert_allclose((H @ delta).reshape(-1, 3), moved_att, atol=1e-12)
    np.testing.assert_allclose(meas.r, (P - att.points).ravel())
    A0 = (H.T @ sp.diags(meas.Rinv) @ H).tocsr()
    b0 = H.T @ (meas.Rinv * meas.r)
    assert abs(A - A0).max() < 1e-12 * abs(A0).max()
    np.testing.assert_allclose(b, b0, rtol=0, atol=1e-12 * np.abs(b0).max())
    # per-point scaling = scaling each point's three rows
    g = rng.uniform(0.5, 2.0, 5000)
    A2, b2 = meas.scaled(g).normal_equations()
    A2r = (H.T @ sp.diags(meas.Rinv * np.repeat(g, 3)) @ H).tocsr()
    assert abs(A2 - A2r).max() < 1e-12 * abs(A2r).max()
    assert meas.scaled(2.0).energy() == pytest.approx(2.0 * meas.energy(), rel=1e-12)
    with pytest.raises(InputError, match="one factor per point"):
        meas.scaled(g[:-1])
    with pytest.raises(InputError, match=">= 0"):
        meas.scaled(-1.0)
    # the face pattern is a property of the faces: shared by meshes with new positions
    moved = mesh.with_vertices(mesh.V * 1.01)
    assert moved.face_pairs is mesh.face_pairs


def test_incidence_exponent_recovers_the_sensor_law():
    rng = np.random.default_rng(3)
    m = 40000
    cos = rng.uniform(COS_CLIP, 1.0, m)
    sigma = rng.uniform(1e-3, 2e-3, m)  # stated per return
    for p in (0.0, 0.5, 1.0, 1.7):
        e = 0.6 * sigma * cos**-p * rng.standard_normal(m)  # a common scale 0.6 is not p
        assert incidence_exponent(e, sigma, cos) == pytest.approx(p, abs=0.04)
    # outliers weighted out by their inlier probabilities
    e = sigma * rng.standard_normal(m)
    bad = rng.random(m) < 0.1
    e[bad] = rng.uniform(-0.05, 0.05, bad.sum()) * cos[bad] ** -3  # worst at grazing
    w = (~bad).astype(float)
    assert incidence_exponent(e, sigma, cos, w) == pytest.approx(0.0, abs=0.04)
    assert incidence_exponent(e, sigma, cos) > 0.5  # unweighted, they would decide it
    # nothing to learn from one angle, or from too few residuals: nan (the fit then keeps
    # uniform weights)
    assert np.isnan(incidence_exponent(e, sigma, np.full(m, 0.7)))
    assert np.isnan(incidence_exponent(e[:10], sigma[:10], cos[:10]))
    with pytest.raises(InputError, match="sigma"):
        incidence_exponent(e, sigma[:-1], cos)
    with pytest.raises(InputError, match="weights"):
        incidence_exponent(e, sigma, cos, -w)
    with pytest.raises(InputError, match="bounds"):
        incidence_exponent(e, sigma, cos, bounds=(1.0, 1.0))
    with pytest.raises(InputError, match="shapes"):
        incidence_exponent(e, sigma, cos[:-1])


def test_incidence_cosines_and_noise_factor():
    n = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    u = np.array([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.6, 0.8, 0.0]])
    np.testing.assert_allclose(incidence_cosines(n, u), [1.0, COS_CLIP, 0.6])
    # a constant along-ray noise (p = 0) reaches the surface as sigma cos; p = 1 as sigma
    np.testing.assert_allclose(normal_noise_factor([0.5, 1.0], 0.0), [0.5, 1.0])
    np.testing.assert_allclose(normal_noise_factor([0.5, 1.0], 1.0), [1.0, 1.0])
    with pytest.raises(InputError, match="clip"):
        incidence_cosines(n, u, clip=0.0)
    with pytest.raises(InputError, match="normals, rays"):
        incidence_cosines(n, u[:2])


def test_incidence_exponent_accounts_for_the_search_reach():
    # A ray crossing is searched within a reach: the grazing returns' largest errors are never
    # seen, and dropping them without saying so makes p come out low.
    rng = np.random.default_rng(4)
    m = 60000
    cos = rng.uniform(COS_CLIP, 1.0, m)
    sigma = 1e-3
    e = sigma * cos**-1.0 * rng.standard_normal(m)  # p = 1
    reach = 2.5 * sigma
    seen = np.abs(e) <= reach
    naive = incidence_exponent(e[seen], sigma, cos[seen])
    fixed = incidence_exponent(e[seen], sigma, cos[seen], reach=reach)
    assert naive < 0.6  # measured 0.29
    assert fixed == pytest.approx(1.0, abs=0.06)  # measured 1.001
    # a smear over the whole reach fits any law: nothing can be told
    assert np.isnan(incidence_exponent(rng.uniform(-reach, reach, m), sigma, cos, reach=reach))
    with pytest.raises(InputError, match="reach"):
        incidence_exponent(e, sigma, cos, reach=0.0)
    with pytest.raises(InputError, match="max_points"):
        incidence_exponent(e, sigma, cos, reach=reach, max_points=3)


def test_truncated_likelihood_gradient_matches_finite_differences():
    from scipy.optimize import check_grad

    from surfkf.incidence import _truncated_nll

    rng = np.random.default_rng(6)
    m = 500
    logc = np.log(rng.uniform(0.2, 1.0, m))
    log_sigma = np.log(rng.uniform(1e-3, 2e-3, m))
    e = rng.uniform(-3e-3, 3e-3, m)
    w = rng.uniform(0.0, 1.0, m)
    for theta in ([0.0, 0.0], [0.5, 1.2], [-1.0, 2.0], [2.0, 0.3]):  # from u >> 1 to u ~ 0.1
        args = (e, log_sigma, logc, w, 3e-3)
        f = lambda t: _truncated_nll(t, *args)[0]  # noqa: E731
        g = lambda t: _truncated_nll(t, *args)[1]  # noqa: E731
        assert check_grad(f, g, np.array(theta), epsilon=1e-6) < 1e-4 * (1.0 + np.abs(g(np.array(theta))).max())


def test_spring_measurement_validates_and_keeps_its_rows_consistent():
    rng = np.random.default_rng(5)
    mesh = TriMesh(*icosphere(2, 0.1))
    att, P = _attached(mesh, 50, rng)
    N = mesh.vertex_normals
    with pytest.raises(InputError, match="SpringMeasurement"):
        SpringMeasurement(mesh, att.face, att.bary[:, :2], N, np.ones(50), P - att.points)
    with pytest.raises(InputError, match="triangle indices"):
        SpringMeasurement(mesh, att.face + mesh.n_faces, att.bary, N, np.ones(50), P - att.points)
    meas = SpringMeasurement(mesh, att.face, att.bary, N, np.ones(50), P - att.points)
    with pytest.raises(ValueError):
        meas.r[0] = 1.0  # derived from the points: read-only
    assert "50 points" in repr(meas) and "H" not in meas.__dict__  # repr does not form H


def test_incidence_exponent_does_not_depend_on_the_order_of_the_residuals():
    rng = np.random.default_rng(7)
    m = 30000  # more than max_points: a subsample is taken
    cos = rng.uniform(COS_CLIP, 1.0, m)
    e = 1e-3 * cos**-0.5 * rng.standard_normal(m)
    seen = np.abs(e) <= 3e-3
    e, cos = e[seen], cos[seen]
    perm = rng.permutation(e.size)
    a = incidence_exponent(e, 1e-3, cos, reach=3e-3, max_points=5000)
    b = incidence_exponent(e[perm], 1e-3, cos[perm], reach=3e-3, max_points=5000)
    assert a == pytest.approx(b, abs=1e-9) and a == pytest.approx(0.5, abs=0.08)
