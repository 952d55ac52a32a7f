"""Tests of surfkf.mesh_energy: hand-computed stencils, null spaces, symmetry/PSD, convergence
rates against continuum integrals, agreement with the 5-point grid stiffness, weight decoupling."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.spatial import Delaunay

from surfkf.errors import InputError
from surfkf.mesh_energy import (
    boundary_edges,
    boundary_vertices,
    cotan_laplacian,
    face_areas,
    face_normals,
    gradient_operator,
    mass_matrix,
    membrane_energy,
    thin_plate_energy,
    vertex_normals,
)

PI = np.pi


# ----------------------------------------------------------------------------------------------
# meshes and references built here, independently of the module under test
# ----------------------------------------------------------------------------------------------


def grid_mesh(a, b, hx=1.0, hy=None, diagonal="/"):
    """Right-triangle triangulation of an (a rows x b columns) grid, C-order vertex numbering:
    vertex ``r * b + c`` sits at ``(x, y) = (c * hx, r * hy)``; every face counter-clockwise."""
    hy = hx if hy is None else hy
    r, c = np.mgrid[0:a, 0:b]
    V = np.column_stack([c.ravel() * hx, r.ravel() * hy, np.zeros(a * b)])
    idx = np.arange(a * b).reshape(a, b)
    v00, v01 = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
    v10, v11 = idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    if diagonal == "/":
        F = np.concatenate([np.column_stack([v00, v01, v11]), np.column_stack([v00, v11, v10])])
    else:
        F = np.concatenate([np.column_stack([v00, v01, v10]), np.column_stack([v01, v11, v10])])
    return V, F


def unit_square(N, diagonal="/"):
    return grid_mesh(N + 1, N + 1, 1.0 / N, diagonal=diagonal)


def delaunay_square(n_points, seed):
    """Random flat triangulation of the unit square (obtuse and skinny faces included)."""
    rng = np.random.default_rng(seed)
    corners = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    P = np.vstack([corners, rng.uniform(0, 1, (n_points - 4, 2))])
    return np.column_stack([P, np.zeros(len(P))]), Delaunay(P).simplices.astype(np.int64)


def icosphere(level):
    """Unit icosphere by midpoint subdivision (vertices projected to the sphere), outward faces."""
    t = (1 + 5**0.5) / 2
    V = np.array([[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
                  [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]], float)
    F = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
                  [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
                  [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]])
    V /= np.linalg.norm(V, axis=1)[:, None]
    for _ in range(level):
        E = np.sort(F[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2), axis=1)
        U, inv = np.unique(E, axis=0, return_inverse=True)
        mid = V[U].mean(axis=1)
        mid /= np.linalg.norm(mid, axis=1)[:, None]
        ab, bc, ca = (inv.reshape(-1, 3) + len(V)).T
        V = np.vstack([V, mid])
        a, b, c = F.T
        F = np.concatenate([np.column_stack(x) for x in [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]])
    return V, F


def bumpy_patch(N=7, seed=0):
    """A curved open patch with jittered vertices."""
    rng = np.random.default_rng(seed)
    V, F = unit_square(N)
    V[:, :2] += rng.uniform(-0.25, 0.25, (len(V), 2)) / N
    V[:, 2] = 0.3 * np.sin(3 * V[:, 0]) * np.cos(2 * V[:, 1]) + 0.05 * rng.standard_normal(len(V))
    return V, F


def slow_stiffness(V, F):
    """Loop reference: per face, barycentric gradients from the inverse of a local 2-D frame."""
    n = len(V)
    K = np.zeros((n, n))
    for f in F:
        p = V[f]
        e1, e2 = p[1] - p[0], p[2] - p[0]
        x = e1 / np.linalg.norm(e1)
        y = e2 - (e2 @ x) * x
        y /= np.linalg.norm(y)
        B = np.array([[e1 @ x, e2 @ x], [e1 @ y, e2 @ y]])  # local coordinates of p1 - p0, p2 - p0
        area = 0.5 * abs(np.linalg.det(B))
        # lambda_1,2 = B^-1 (q - p0): rows of B^-1 are the gradients of lambda_1, lambda_2.
        Binv = np.linalg.inv(B)
        grads = np.vstack([-Binv.sum(axis=0), Binv])
        K[np.ix_(f, f)] += area * grads @ grads.T
    return K


def five_point_stiffness(a, b, hx, hy):
    """5-point membrane stiffness on an (a x b) grid, natural boundaries: each edge carries the
    flux weight (dual edge length / edge length), halved on edges that lie on the boundary."""
    idx = np.arange(a * b).reshape(a, b)
    on_row_boundary = np.isin(np.arange(a), [0, a - 1])[:, None]  # horizontal edges in rows 0, a-1
    on_col_boundary = np.isin(np.arange(b), [0, b - 1])[None, :]  # vertical edges in columns 0, b-1
    w_horizontal = np.where(on_row_boundary, 0.5, 1.0) * hy / hx * np.ones((a, b - 1))
    w_vertical = np.where(on_col_boundary, 0.5, 1.0) * hx / hy * np.ones((a - 1, b))
    K = sp.lil_matrix((a * b, a * b))
    for i, j, w in [(idx[:, :-1], idx[:, 1:], w_horizontal), (idx[:-1, :], idx[1:, :], w_vertical)]:
        for p, q, wpq in zip(i.ravel(), j.ravel(), w.ravel()):
            K[p, q] -= wpq
            K[q, p] -= wpq
            K[p, p] += wpq
            K[q, q] += wpq
    return sp.csr_matrix(K)


def slope(h, err):
    """Least-squares slope of log(err) against log(h): the observed convergence order."""
    return np.polyfit(np.log(h), np.log(err), 1)[0]


def null_dim(K, rtol=1e-10):
    ev = np.linalg.eigvalsh(K.toarray())
    return int((ev < rtol * ev[-1]).sum()), ev


def all_operators(V, F):
    return {
        "cotan": cotan_laplacian(V, F),
        "membrane": membrane_energy(V, F),
        "bilaplacian": thin_plate_energy(V, F, kind="bilaplacian"),
        "hessian": thin_plate_energy(V, F, kind="hessian"),
        "mass_full": mass_matrix(V, F, "full"),
    }


# ----------------------------------------------------------------------------------------------
# (a) hand-computed single triangles
# ----------------------------------------------------------------------------------------------


def test_right_triangle_hand_computed():
    V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    F = np.array([[0, 1, 2]])
    # cot 90 = 0 for the hypotenuse, cot 45 = 1 for the legs: weights 1/2.
    L_expected = np.array([[1.0, -0.5, -0.5], [-0.5, 0.5, 0.0], [-0.5, 0.0, 0.5]])
    np.testing.assert_allclose(cotan_laplacian(V, F).toarray(), L_expected, atol=1e-15)
    np.testing.assert_allclose(membrane_energy(V, F).toarray(), L_expected, atol=1e-15)
    # Circumcentre at the hypotenuse midpoint: A/2 for the right-angle corner, A/4 for the others.
    np.testing.assert_allclose(mass_matrix(V, F, "voronoi").diagonal(), [0.25, 0.125, 0.125], atol=1e-15)
    np.testing.assert_allclose(mass_matrix(V, F, "barycentric").diagonal(), [1 / 6] * 3, atol=1e-15)
    np.testing.assert_allclose(mass_matrix(V, F, "full").toarray(), (np.ones((3, 3)) + np.eye(3)) / 24, atol=1e-15)
    np.testing.assert_allclose(face_areas(V, F), [0.5])
    np.testing.assert_allclose(face_normals(V, F), [[0, 0, 1]])
    G = gradient_operator(V, F).toarray()  # rows: d/dx, d/dy, d/dz of the single face
    np.testing.assert_allclose(G, [[-1, 1, 0], [-1, 0, 1], [0, 0, 0]], atol=1e-15)


def test_equilateral_triangle_hand_computed():
    s = 2.0
    V = np.array([[0.0, 0, 0], [s, 0, 0], [s / 2, s * np.sqrt(3) / 2, 0]])
    F = np.array([[0, 1, 2]])
    c = 1 / np.sqrt(3)  # cot 60
    L_expected = c / 2 * np.array([[2.0, -1, -1], [-1, 2, -1], [-1, -1, 2]])
    np.testing.assert_allclose(cotan_laplacian(V, F).toarray(), L_expected, rtol=1e-14, atol=1e-15)
    A = np.sqrt(3) / 4 * s**2
    np.testing.assert_allclose(face_areas(V, F), [A], rtol=1e-15)
    # The circumcentre is the centroid: Voronoi = barycentric = A/3.
    np.testing.assert_allclose(mass_matrix(V, F).diagonal(), [A / 3] * 3, rtol=1e-14)
    np.testing.assert_allclose(mass_matrix(V, F, "barycentric").diagonal(), [A / 3] * 3, rtol=1e-14)
    np.testing.assert_allclose(mass_matrix(V, F, "full").toarray(), A / 12 * (np.ones((3, 3)) + np.eye(3)), rtol=1e-14)


def test_obtuse_triangle_mixed_voronoi_and_psd():
    V = np.array([[0.0, 0, 0], [4, 0, 0], [2, 0.5, 0]])  # obtuse at vertex 2
    F = np.array([[0, 1, 2]])
    A = 1.0
    np.testing.assert_allclose(mass_matrix(V, F).diagonal(), [A / 4, A / 4, A / 2], rtol=1e-14)
    L = cotan_laplacian(V, F).toarray()
    assert L[0, 1] > 0  # the obtuse angle's negative cotangent
    np.testing.assert_allclose(L, slow_stiffness(V, F), rtol=1e-12, atol=1e-14)
    assert np.linalg.eigvalsh(L).min() > -1e-14


# ----------------------------------------------------------------------------------------------
# helpers: gradients, normals, areas, boundaries
# ----------------------------------------------------------------------------------------------


def test_cotan_matches_slow_reference_and_gradient_form():
    V, F = bumpy_patch(6, seed=1)
    L = cotan_laplacian(V, F)
    np.testing.assert_allclose(L.toarray(), slow_stiffness(V, F), rtol=1e-11, atol=1e-12)
    G, A = gradient_operator(V, F), face_areas(V, F)
    assert G.shape == (3 * len(F), len(V))
    np.testing.assert_allclose((G.T @ sp.diags(np.tile(A, 3)) @ G).toarray(), L.toarray(), atol=1e-12)


def test_gradient_operator_exact_on_affine_functions():
    V, F = bumpy_patch(5, seed=2)
    a = np.array([0.3, -1.2, 2.0])
    g = (gradient_operator(V, F) @ (V @ a + 0.7)).reshape(3, -1).T
    Nf = face_normals(V, F)
    tangential = a - (Nf @ a)[:, None] * Nf  # the surface gradient of an ambient linear function
    np.testing.assert_allclose(g, tangential, atol=1e-11)


def test_face_and_vertex_normals_and_areas():
    V, F = icosphere(2)
    Nf, Nv = face_normals(V, F), vertex_normals(V, F)
    np.testing.assert_allclose(np.linalg.norm(Nf, axis=1), 1.0, rtol=1e-14)
    assert (np.einsum("fx,fx->f", Nf, V[F].mean(axis=1)) > 0).all()  # outward, right-handed
    assert np.einsum("vx,vx->v", Nv, V).min() > 0.999  # area-weighted normal ~ radial direction
    np.testing.assert_allclose(face_normals(V, F[:, ::-1]), -Nf)
    areas = face_areas(V, F)
    assert 0.97 * 4 * PI < areas.sum() < 4 * PI  # an inscribed polyhedron
    Vg, Fg = unit_square(3)
    np.testing.assert_array_equal(vertex_normals(Vg, Fg), np.tile([0.0, 0, 1], (len(Vg), 1)))
    np.testing.assert_allclose(face_areas(Vg, Fg).sum(), 1.0, rtol=1e-14)


def test_boundary_edges_and_vertices():
    a, b = 4, 5
    V, F = grid_mesh(a, b)
    E = boundary_edges(F)
    assert E.shape == (2 * (a - 1) + 2 * (b - 1), 2) and E.dtype == np.int64
    perimeter = np.unique(np.concatenate([np.arange(b), np.arange(b) + (a - 1) * b,
                                          np.arange(a) * b, np.arange(a) * b + b - 1]))
    np.testing.assert_array_equal(boundary_vertices(F), perimeter)
    # Oriented as the faces: each boundary vertex starts and ends one edge, and the loop is
    # counter-clockwise (positive shoelace area) like the faces.
    np.testing.assert_array_equal(np.sort(E[:, 0]), np.sort(E[:, 1]))
    x, y = V[:, 0], V[:, 1]
    assert 0.5 * np.sum(x[E[:, 0]] * y[E[:, 1]] - x[E[:, 1]] * y[E[:, 0]]) == pytest.approx((a - 1) * (b - 1))
    assert boundary_edges(icosphere(1)[1]).shape == (0, 2)
    assert boundary_vertices(icosphere(1)[1]).size == 0
    np.testing.assert_array_equal(boundary_edges([[0, 1, 2]]), [[0, 1], [1, 2], [2, 0]])
    # A non-manifold edge (0, 1) shared by three faces is not a boundary edge.
    Fn = np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4]])
    assert not any(set(e) == {0, 1} for e in boundary_edges(Fn).tolist())
    assert boundary_edges(np.zeros((0, 3), dtype=np.int64)).shape == (0, 2)


def test_mass_matrix_kinds_integrate_exactly():
    V, F = bumpy_patch(6, seed=3)
    total = face_areas(V, F).sum()
    for kind in ("voronoi", "barycentric", "full"):
        M = mass_matrix(V, F, kind)
        assert M.sum() == pytest.approx(total, rel=1e-13)
        if kind != "full":
            assert M.nnz == len(V) and (M.diagonal() > 0).all()
    # The consistent mass integrates products of piecewise-linear functions exactly.
    Vs, Fs = unit_square(4)
    x = Vs[:, 0]
    assert x @ mass_matrix(Vs, Fs, "full") @ x == pytest.approx(1 / 3, rel=1e-14)


# ----------------------------------------------------------------------------------------------
# robustness and validation
# ----------------------------------------------------------------------------------------------


def test_degenerate_faces_contribute_nothing():
    V, F = unit_square(3)
    n = len(V)
    # A collinear face (new vertex at an edge midpoint) and a face with two coincident vertices.
    Vd = np.vstack([V, 0.5 * (V[0] + V[1]), V[5]])
    Fd = np.vstack([F, [[0, 1, n]], [[5, n + 1, 6]]])
    with np.errstate(divide="raise", invalid="raise", over="raise"):  # no inf/NaN produced
        ops_d = all_operators(Vd, Fd)
        masses = [mass_matrix(Vd, Fd, k) for k in ("voronoi", "barycentric")]
        extras = [face_normals(Vd, Fd), vertex_normals(Vd, Fd), gradient_operator(Vd, Fd).toarray(), face_areas(Vd, Fd)]
    ops = all_operators(V, F)
    for name, K in ops.items():
        Kd = ops_d[name].toarray()
        assert np.isfinite(Kd).all(), name
        np.testing.assert_allclose(Kd[:n, :n], K.toarray(), atol=1e-12 * abs(Kd).max(), err_msg=name)
        np.testing.assert_array_equal(Kd[n:, :], 0.0)
    for M in masses:
        assert np.isfinite(M.toarray()).all() and (M.diagonal()[n:] == 0).all()
    assert all(np.isfinite(x).all() for x in extras)
    np.testing.assert_array_equal(extras[0][-2:], 0.0)
    np.testing.assert_array_equal(extras[3][-2:], 0.0)


def test_scale_invariance_and_scaling_laws():
    V, F = bumpy_patch(5, seed=4)
    L, M = cotan_laplacian(V, F).toarray(), mass_matrix(V, F).toarray()
    T = thin_plate_energy(V, F, kind="hessian").toarray()
    B = thin_plate_energy(V, F, kind="bilaplacian").toarray()
    for s in (1e-8, 1e8):
        Vs = s * V
        np.testing.assert_allclose(cotan_laplacian(Vs, F).toarray(), L, rtol=1e-10, atol=1e-12 * abs(L).max())
        np.testing.assert_allclose(mass_matrix(Vs, F).toarray(), s**2 * M, rtol=1e-10)
        for kind, ref in (("hessian", T), ("bilaplacian", B)):
            scaled = thin_plate_energy(Vs, F, kind=kind).toarray() * s**2  # a second-order energy: 1/s^2
            np.testing.assert_allclose(scaled, ref, rtol=1e-8, atol=1e-10 * abs(ref).max(), err_msg=kind)


def test_unreferenced_vertex_gets_zero_rows_and_keeps_order():
    V, F = unit_square(3)
    Vx = np.vstack([[5.0, 5, 5], V])  # vertex 0 is used by no face
    Fx = F + 1
    for name, K in all_operators(Vx, Fx).items():
        Kd = K.toarray()
        assert np.isfinite(Kd).all()
        np.testing.assert_array_equal(Kd[0], 0.0, err_msg=name)
        np.testing.assert_allclose(Kd[1:, 1:], all_operators(V, F)[name].toarray(), atol=1e-12, err_msg=name)
    assert mass_matrix(Vx, Fx).diagonal()[0] == 0
    np.testing.assert_array_equal(vertex_normals(Vx, Fx)[0], 0.0)


def test_inputs_are_not_mutated():
    V, F = bumpy_patch(4)
    V0, F0 = V.copy(), F.copy()
    w = np.linspace(0, 1, len(F))
    w0 = w.copy()
    membrane_energy(V, F, w)
    thin_plate_energy(V, F, w)
    mass_matrix(V, F)
    gradient_operator(V, F)
    boundary_edges(F)
    np.testing.assert_array_equal(V, V0)
    np.testing.assert_array_equal(F, F0)
    np.testing.assert_array_equal(w, w0)


def test_mesh_without_faces_gives_zero_operators():
    V = np.random.default_rng(0).standard_normal((4, 3))
    F = np.zeros((0, 3), dtype=np.int64)
    for name, K in all_operators(V, F).items():
        assert K.shape == (4, 4) and K.nnz == 0 or abs(K).max() == 0, name
    assert gradient_operator(V, F).shape == (0, 4) and boundary_edges(F).shape == (0, 2)


def test_two_dimensional_vertices_are_accepted():
    V, F = unit_square(3)
    np.testing.assert_array_equal(cotan_laplacian(V[:, :2], F).toarray(), cotan_laplacian(V, F).toarray())


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda V, F: cotan_laplacian(V[:, :1], F), "shape"),
        (lambda V, F: cotan_laplacian(np.where(np.arange(len(V))[:, None] == 3, np.nan, V), F), "NaN"),
        (lambda V, F: cotan_laplacian(V, F + 100), "outside"),
        (lambda V, F: cotan_laplacian(V, F[:, :2]), "shape"),
        (lambda V, F: cotan_laplacian(V, F + 0.5), "integer"),
        (lambda V, F: mass_matrix(V, F, "lumped"), "kind"),
        (lambda V, F: thin_plate_energy(V, F, kind="biharmonic"), "kind"),
        (lambda V, F: membrane_energy(V, F, -1.0), ">= 0"),
        (lambda V, F: membrane_energy(V, F, np.full(len(F), np.nan)), ">= 0"),
        (lambda V, F: membrane_energy(V, F, np.ones(len(F) + 1)), "per face"),
        (lambda V, F: membrane_energy(V, F, np.ones((len(F), 2))), "1-D"),
        (lambda V, F: membrane_energy(V, F, "heavy"), "numeric"),
        (lambda V, F: thin_plate_energy(V, F, np.ones(len(V)), weights_at="faces"), "per face"),
        (lambda V, F: membrane_energy(V, F, np.ones(len(V)), weights_at="edges"), "weights_at"),
        (lambda V, F: boundary_edges(np.array([[0, 1, -1]])), "outside"),
    ],
)
def test_invalid_inputs_raise_typed_errors(call, match):
    V, F = unit_square(3)
    with pytest.raises(InputError, match=match):
        call(V, F)


def test_ambiguous_weight_length_needs_weights_at():
    V, F = unit_square(3)  # 16 vertices, 18 faces
    V = np.vstack([V, [[2.0, 2, 0], [3.0, 3, 0]]])  # unused vertices make n == m == 18
    assert len(V) == len(F)
    w = np.linspace(0.5, 2.0, len(F))
    with pytest.raises(InputError, match="weights_at"):
        membrane_energy(V, F, w)
    Kf = membrane_energy(V, F, w, weights_at="faces")
    Kv = membrane_energy(V, F, w, weights_at="vertices")
    np.testing.assert_allclose(Kv.toarray(), membrane_energy(V, F, w[F].mean(axis=1), weights_at="faces").toarray())
    assert abs(Kf - Kv).max() > 0


# ----------------------------------------------------------------------------------------------
# (b) null spaces, (c) symmetry and PSD
# ----------------------------------------------------------------------------------------------


def test_membrane_kills_constants_on_any_mesh():
    for V, F in [icosphere(2), bumpy_patch(6), delaunay_square(40, 0), unit_square(4)]:
        K = membrane_energy(V, F, np.random.default_rng(0).uniform(0.1, 2.0, len(F)))
        assert np.abs(K @ np.ones(len(V))).max() <= 1e-13 * abs(K).max()
        assert null_dim(K)[0] == 1  # connected: only the constants


def test_thin_plate_on_closed_sphere_kills_only_constants():
    V, F = icosphere(2)
    for kind in ("bilaplacian", "hessian"):
        K = thin_plate_energy(V, F, kind=kind)
        assert np.abs(K @ np.ones(len(V))).max() <= 1e-13 * abs(K).max(), kind
        assert null_dim(K)[0] == 1, kind


@pytest.mark.parametrize(
    "mesh",
    [unit_square(8), unit_square(8, "\\"), delaunay_square(60, 1), delaunay_square(60, 2)],
    ids=["grid/", "grid\\", "delaunay1", "delaunay2"],
)
def test_hessian_kind_kills_exactly_affine_functions_on_flat_square(mesh):
    V, F = mesh
    K = thin_plate_energy(V, F, kind="hessian")
    affine = np.column_stack([np.ones(len(V)), V[:, 0], V[:, 1]])
    assert np.abs(K @ affine).max() <= 1e-13 * abs(K).max()
    dim, ev = null_dim(K)
    assert dim == 3
    assert ev[3] > 1e-5 * ev[-1]  # a clear gap (measured >= 4e-4), not a near-null fourth mode
    # The same in 3-D: a rigidly rotated and shifted copy of the flat mesh.
    R = np.linalg.qr(np.random.default_rng(5).standard_normal((3, 3)))[0]
    Vr = V @ R.T + [0.3, -2.0, 1.0]
    Kr = thin_plate_energy(Vr, F, kind="hessian")
    np.testing.assert_allclose(Kr.toarray(), K.toarray(), atol=1e-11 * abs(K).max())
    assert np.abs(Kr @ np.column_stack([np.ones(len(V)), Vr])).max() <= 1e-11 * abs(K).max()


def test_bilaplacian_is_wrong_on_boundary_meshes():
    """The claim in the docstring: the bilaplacian penalises affine functions at a boundary and
    its energy of a generic smooth function grows like 1/h -- hence 'auto' picks 'hessian'."""
    V, F = delaunay_square(60, 3)
    B = thin_plate_energy(V, F, kind="bilaplacian")
    assert V[:, 0] @ B @ V[:, 0] > 1e-3
    h, e = [], []
    for N in (16, 32, 64):
        Vs, Fs = unit_square(N)
        u = np.sin(PI * Vs[:, 0]) * np.sin(PI * Vs[:, 1])
        h.append(1 / N)
        e.append(u @ thin_plate_energy(Vs, Fs, kind="bilaplacian") @ u)  # 720, 1357, 2622 vs pi^4
    assert -1.1 < slope(h, e) < -0.85


def test_hessian_kind_without_enough_points_is_zero_not_nan():
    V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]])
    for F in ([[0, 1, 2]], [[0, 1, 2], [1, 3, 2]]):  # no 3-ring determines a quadratic
        K = thin_plate_energy(V, F, kind="hessian")
        assert K.shape == (4, 4) and abs(K).max() == 0


def test_auto_kind_picks_by_boundary():
    Vc, Fc = icosphere(1)
    assert abs(thin_plate_energy(Vc, Fc) - thin_plate_energy(Vc, Fc, kind="bilaplacian")).max() == 0
    Vo, Fo = bumpy_patch(4)
    assert abs(thin_plate_energy(Vo, Fo) - thin_plate_energy(Vo, Fo, kind="hessian")).max() == 0


@pytest.mark.parametrize("name", ["cotan", "membrane", "bilaplacian", "hessian", "mass_full"])
def test_operators_are_exactly_symmetric_and_psd(name):
    rng = np.random.default_rng(7)
    for V, F in [icosphere(2), bumpy_patch(7, seed=8), delaunay_square(50, 9)]:
        K = all_operators(V, F)[name]
        assert isinstance(K, sp.csr_matrix) and K.dtype == np.float64
        assert abs(K - K.T).max() == 0
        ev = np.linalg.eigvalsh(K.toarray())
        assert ev[0] >= -1e-12 * ev[-1]
    V, F = bumpy_patch(6, seed=10)
    for K in (
        membrane_energy(V, F, rng.uniform(0, 3, len(F))),
        thin_plate_energy(V, F, rng.uniform(0, 3, len(F))),
        thin_plate_energy(V, F, rng.uniform(0, 3, len(V)), kind="bilaplacian"),
    ):
        assert abs(K - K.T).max() == 0
        ev = np.linalg.eigvalsh(K.toarray())
        assert ev[0] >= -1e-12 * ev[-1]


# ----------------------------------------------------------------------------------------------
# (d) energies against continuum integrals, with measured rates
# ----------------------------------------------------------------------------------------------


def jittered_square(N, amplitude, seed):
    """Unit-square grid with interior vertices moved by up to ``amplitude * h`` in x and y."""
    V, F = unit_square(N)
    interior = (V[:, 0] > 0) & (V[:, 0] < 1) & (V[:, 1] > 0) & (V[:, 1] < 1)
    V[interior, :2] += np.random.default_rng(seed).uniform(-amplitude, amplitude, (interior.sum(), 2)) / N
    return V, F


@pytest.mark.parametrize("amplitude", [0.0, 0.3], ids=["regular", "jittered"])
def test_flat_square_energies_converge_at_measured_rates(amplitude):
    sinsin = lambda x, y: np.sin(PI * x) * np.sin(PI * y)  # noqa: E731
    quad = lambda x, y: x * x + x * y  # noqa: E731
    # Exact: integral |grad|^2 = pi^2 / 2; integral |Hess|_F^2 = pi^4 and 6.
    h, mem_sin, hes_sin, hes_quad = [], [], [], []
    for N in (8, 16, 32, 64):
        V, F = jittered_square(N, amplitude, seed=N)
        K, T = membrane_energy(V, F), thin_plate_energy(V, F)  # 'auto' -> 'hessian' here
        us, uq = sinsin(V[:, 0], V[:, 1]), quad(V[:, 0], V[:, 1])
        h.append(1 / N)
        mem_sin.append(abs(us @ K @ us - PI**2 / 2))
        hes_sin.append(abs(us @ T @ us - PI**4))
        # Relative to the rounding scale |u|^T |K| |u| (about 1e8 at N = 64).
        hes_quad.append(abs(uq @ T @ uq - 6.0) / (abs(uq) @ abs(T) @ abs(uq)))
    assert slope(h, mem_sin) > 1.9  # measured 2.00 (regular and jittered)
    assert slope(h, hes_sin) > 1.9  # measured 2.08 / 2.10
    assert hes_sin[-1] < 2e-3 * PI**4
    # The fitted Hessian reproduces quadratics: exact up to rounding, boundary included.
    assert max(hes_quad) < 1e-14


def test_hessian_energy_converges_on_random_delaunay_meshes():
    # Random point sets: skinny and obtuse faces, valences 3 to 10 -- the patch growth matters here.
    h, err = [], []
    for n_points in (250, 1000, 4000, 16000):
        V, F = delaunay_square(n_points, seed=0)
        u = np.sin(PI * V[:, 0]) * np.sin(PI * V[:, 1])
        h.append(n_points**-0.5)
        err.append(abs(u @ thin_plate_energy(V, F) @ u - PI**4))
    assert all(e1 < e0 for e0, e1 in zip(err, err[1:]))  # measured 12.1, 5.0, 2.05, 0.15
    assert slope(h, err) > 1.0 and err[-1] < 0.01 * PI**4


def test_energies_ignore_face_orientation():
    V, F = bumpy_patch(7, seed=13)
    flip = np.random.default_rng(14).random(len(F)) < 0.4
    Fm = np.where(flip[:, None], F[:, ::-1], F)
    for name, K in all_operators(V, F).items():
        np.testing.assert_allclose(all_operators(V, Fm)[name].toarray(), K.toarray(), rtol=1e-12,
                                   atol=1e-12 * abs(K).max(), err_msg=name)
    np.testing.assert_allclose(mass_matrix(V, Fm).diagonal(), mass_matrix(V, F).diagonal(), rtol=1e-13)


def test_membrane_energy_of_a_quadratic_is_second_order():
    h, err = [], []
    for N in (8, 16, 32):
        V, F = jittered_square(N, 0.3, seed=N)
        u = V[:, 0] ** 2 + V[:, 0] * V[:, 1]  # integral |grad u|^2 = 3
        h.append(1 / N)
        err.append(abs(u @ membrane_energy(V, F) @ u - 3.0))
    assert slope(h, err) > 1.8


def test_unit_sphere_energies_of_a_degree_one_harmonic_converge():
    # u = z: integral |grad z|^2 = 8 pi / 3, integral (Lap z)^2 = 4 integral z^2 = 16 pi / 3,
    # integral |Hess z|^2 = integral 2 z^2 = 8 pi / 3 (Hess z = -z g on the unit sphere).
    h, mem, bil, hes = [], [], [], []
    for level in (1, 2, 3, 4):
        V, F = icosphere(level)
        u = V[:, 2]
        h.append(np.linalg.norm(V[F[:, 0]] - V[F[:, 1]], axis=1).mean())
        mem.append(abs(u @ membrane_energy(V, F) @ u - 8 * PI / 3))
        bil.append(abs(u @ thin_plate_energy(V, F) @ u - 16 * PI / 3))
        hes.append(abs(u @ thin_plate_energy(V, F, kind="hessian") @ u - 8 * PI / 3))
    assert slope(h, mem) > 1.9  # measured 2.04
    assert slope(h, bil) > 1.9  # measured 2.04
    assert slope(h, hes) > 1.9  # measured 2.08
    assert mem[-1] < 2e-3 * 8 * PI / 3 and bil[-1] < 2e-3 * 16 * PI / 3


# ----------------------------------------------------------------------------------------------
# (e) grid and mesh operators agree
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("diagonal", ["/", "\\"])
@pytest.mark.parametrize("hx, hy", [(0.37, 0.37), (0.3, 0.7)])
def test_cotan_of_grid_triangulation_is_the_five_point_stiffness(diagonal, hx, hy):
    a, b = 5, 7
    V, F = grid_mesh(a, b, hx, hy, diagonal)
    K = membrane_energy(V, F).toarray()
    ref = five_point_stiffness(a, b, hx, hy).toarray()
    np.testing.assert_allclose(K, ref, rtol=0, atol=1e-13 * abs(ref).max())  # interior and boundary rows
    # The diagonal edges carry weight 0 (the right angle faces them), so the stencil is 5-point.
    assert (np.count_nonzero(np.abs(K) > 1e-13, axis=1) <= 5).all()


def test_cotan_agrees_with_grid_energy_module():
    """Cross-check with surfkf.grid_energy.  Its quadrature gives every first difference a full
    cell (documented there: boundary strips are added, O(h)), so its boundary-parallel edges weigh
    1 where the exact piecewise-linear integral gives 1/2: interior rows agree exactly and the
    difference is exactly those half-weight boundary edges."""
    grid_energy = pytest.importorskip("surfkf.grid_energy")
    a, b, h = 6, 9, 0.25
    V, F = grid_mesh(a, b, h)
    Kg = sp.csr_matrix(grid_energy.membrane_energy_grid((a, b), spacing=h, periodic=False)).toarray()
    Km = membrane_energy(V, F).toarray()
    boundary = boundary_vertices(F)
    interior = np.setdiff1d(np.arange(a * b), boundary)
    tol = 1e-12 * abs(Kg).max()
    np.testing.assert_allclose(Km[interior], Kg[interior], rtol=0, atol=tol)
    E = boundary_edges(F)
    half = sp.csr_matrix((np.full(len(E), 0.5), (E[:, 0], E[:, 1])), shape=Km.shape)
    half = half + half.T
    boundary_laplacian = (sp.diags(np.asarray(half.sum(axis=1)).ravel()) - half).toarray()
    np.testing.assert_allclose(Kg - Km, boundary_laplacian, rtol=0, atol=tol)


# ----------------------------------------------------------------------------------------------
# (f) weights
# ----------------------------------------------------------------------------------------------


def _band_split(N=8, band_column=3):
    """Unit-square grid with zero weight on one column of cells; vertex sets left/right of it."""
    V, F = unit_square(N)
    h = 1 / N
    cx = V[F, 0].mean(axis=1)
    w = np.where((cx > band_column * h) & (cx < (band_column + 1) * h), 0.0, 1.0)
    left = np.flatnonzero(V[:, 0] < band_column * h + 1e-9)
    right = np.flatnonzero(V[:, 0] > (band_column + 1) * h - 1e-9)
    return V, F, w, left, right


def test_membrane_zero_weight_band_decouples_the_sides():
    V, F, w, left, right = _band_split()
    K = membrane_energy(V, F, w)
    assert K[left][:, right].nnz == 0
    step = np.zeros(len(V))
    step[right] = 1.0
    assert np.abs(K @ step).max() <= 1e-13 * abs(K).max()  # a jump across the band costs nothing
    # The energy is the sum of the two sides' energies computed on their own.
    u = np.random.default_rng(0).standard_normal(len(V))
    side_energy = 0.0
    for keep in (w > 0) & (V[F, 0].mean(axis=1) < 0.5), (w > 0) & (V[F, 0].mean(axis=1) > 0.5):
        side_energy += u @ membrane_energy(V, F[keep]) @ u
    assert u @ K @ u == pytest.approx(side_energy, rel=1e-12)


def test_thin_plate_zero_weight_band_decouples_the_sides():
    V, F, w, left, right = _band_split()
    for kind in ("hessian", "bilaplacian"):
        K = thin_plate_energy(V, F, w, kind=kind)
        assert K[left][:, right].nnz == 0, kind
    # A different plane on each side (a crease and a jump) costs nothing with the Hessian energy.
    x, y = V[:, 0], V[:, 1]
    u = np.where(x < 0.5, 1 + 2 * x - y, -3 + 0.5 * x + 4 * y)
    K = thin_plate_energy(V, F, w)
    assert np.abs(K @ u).max() <= 1e-12 * abs(K).max()
    # On a closed sphere (bilaplacian) an equatorial band of zero weight decouples the hemispheres.
    Vs, Fs = icosphere(3)
    zc = Vs[Fs, 2].mean(axis=1)
    Ks = thin_plate_energy(Vs, Fs, np.where(np.abs(zc) < 0.2, 0.0, 1.0))
    north, south = np.flatnonzero(Vs[:, 2] > 0.2), np.flatnonzero(Vs[:, 2] < -0.2)
    assert Ks[north][:, south].nnz == 0
    assert np.abs(Ks @ (Vs[:, 2] > 0)).max() <= 1e-12 * abs(Ks).max()


def test_thin_plate_zero_vertex_weight_column_decouples_the_sides():
    V, F = unit_square(8)
    column = np.isclose(V[:, 0], 3 / 8)
    w = np.where(column, 0.0, 1.0)
    left, right = np.flatnonzero(V[:, 0] < 3 / 8 - 1e-9), np.flatnonzero(V[:, 0] > 3 / 8 + 1e-9)
    for kind in ("hessian", "bilaplacian"):
        K = thin_plate_energy(V, F, w, kind=kind)
        assert K[left][:, right].nnz == 0, kind
    # With the 'hessian' kind the zero-weight vertices drop out entirely (their faces are removed).
    K = thin_plate_energy(V, F, w, kind="hessian")
    assert abs(K[np.flatnonzero(column)]).max() == 0


def test_weight_forms_are_consistent():
    V, F = bumpy_patch(5, seed=11)
    rng = np.random.default_rng(12)
    K, T = membrane_energy(V, F), thin_plate_energy(V, F)
    np.testing.assert_allclose(membrane_energy(V, F, 2.5).toarray(), 2.5 * K.toarray(), rtol=1e-14)
    np.testing.assert_allclose(membrane_energy(V, F, np.full(len(F), 2.5)).toarray(), 2.5 * K.toarray(), rtol=1e-14)
    tol = 1e-12 * abs(T).max()
    np.testing.assert_allclose(thin_plate_energy(V, F, 2.5).toarray(), 2.5 * T.toarray(), rtol=1e-12, atol=tol)
    # Constant per-face weights: the harmonic mean leaves them unchanged.
    T_faces = thin_plate_energy(V, F, np.full(len(F), 2.5)).toarray()
    np.testing.assert_allclose(T_faces, 2.5 * T.toarray(), rtol=1e-12, atol=tol)
    # Per-vertex membrane weights are averaged over the face corners.
    wv = rng.uniform(0.1, 2.0, len(V))
    K_vertices = membrane_energy(V, F, wv).toarray()
    np.testing.assert_allclose(K_vertices, membrane_energy(V, F, wv[F].mean(axis=1)).toarray(), rtol=1e-14)
    # Membrane energy is linear in the face weights: K(w) = sum_f w_f K_f.
    wf = rng.uniform(0.0, 2.0, len(F))
    ref = sum(wf[f] * membrane_energy(V, F[f : f + 1]) for f in range(len(F)))
    np.testing.assert_allclose(membrane_energy(V, F, wf).toarray(), ref.toarray(), atol=1e-12)
    assert abs(membrane_energy(V, F, 0.0)).max() == 0 and abs(thin_plate_energy(V, F, 0.0)).max() == 0
