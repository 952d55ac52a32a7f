"""Slippery springs (eqs. 36-37): exact triangle integrals, point-to-plane limit, no tangential
force, EM majorization against a brute-force quadrature of the integral."""

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.special import log_ndtr, ndtr

from surfkf.errors import InputError
from surfkf.measurements import point_to_plane_terms, spring_terms
from surfkf.prior import offset_prior, prior_stiffness
from surfkf.robust import ContaminatedGaussian
from surfkf.slippery import auto_k, gaussian_triangle_moments, slippery_energy, slippery_terms
from scipy.sparse.linalg import spsolve
from surfkf.surface import Attachment, TriMesh
from surfkf.shapes import grid_patch
from surfkf.templates import icosphere

LOG_SQ2PI = 0.5 * np.log(2 * np.pi)


def _flat(n=21, h=0.01):
    L = (n - 1) * h
    V, F = grid_patch(n, n, size=L, center=(L / 2, L / 2, 0.0))
    return TriMesh(V, F)


def _bent(n=7, h=0.01, R=0.05):
    """A grid patch bent onto a cylinder (normals vary across it)."""
    V, F = grid_patch(n, n, size=(n - 1) * h)
    x = V[:, 0]
    V = np.column_stack([R * np.sin(x / R), V[:, 1], R * (1 - np.cos(x / R))])
    return TriMesh(V, F)


# Degree-5 seven-point rule on a triangle (barycentric points, weights summing to 1).
_A1, _B1, _A2, _B2 = 0.0597158717, 0.4701420641, 0.7974269853, 0.1012865073
_QB = np.array([[1 / 3, 1 / 3, 1 / 3], [_A1, _B1, _B1], [_B1, _A1, _B1], [_B1, _B1, _A1],
                [_A2, _B2, _B2], [_B2, _A2, _B2], [_B2, _B2, _A2]])
_QW = np.array([0.225] + [0.1323941527] * 3 + [0.1259391805] * 3)


def _subdivided_rule(level):
    """Barycentric quadrature points and weights on the unit simplex, 4**level sub-triangles."""
    n = 2**level
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    up = (i + j) < n
    dn = (i + j) < n - 1
    corners = []
    for (a, b), (c, d), (e, f), mask in [((0, 0), (1, 0), (0, 1), up), ((1, 0), (1, 1), (0, 1), dn)]:
        corners.append(np.stack([np.stack([(i + a) / n, (j + b) / n], -1)[mask],
                                 np.stack([(i + c) / n, (j + d) / n], -1)[mask],
                                 np.stack([(i + e) / n, (j + f) / n], -1)[mask]], 1))
    T = np.concatenate(corners)  # (4^L, 3 corners, 2 = (s, t))
    st = np.einsum("qk,tkc->tqc", _QB, T).reshape(-1, 2)
    beta = np.column_stack([1 - st.sum(1), st])
    return beta, np.tile(_QW, len(T)) / len(T)


def _brute_force(mesh, P, sigma, N, level=5):
    """Energy (37) and the EM quadratic (A, b) by brute-force quadrature over *all* triangles."""
    beta, wq = _subdivided_rule(level)
    tri = mesh.V[mesh.F]  # (t, 3, 3)
    Y = np.einsum("qk,tkc->tqc", beta, tri)  # (t, q, 3)
    W = wq[None, :] * mesh.face_areas[:, None]  # dS weights
    n = mesh.n_vertices
    A = np.zeros((n, n))
    b = np.zeros(n)
    E = 0.0
    for d in P:  # a slow reference: loops are fine here
        r2 = ((d - Y) ** 2).sum(-1)
        logw = np.log(W) - 0.5 * r2 / sigma**2 - 3 * np.log(sigma) - 3 * LOG_SQ2PI
        c = logw.max()
        S = np.exp(logw - c).sum()
        E += -(c + np.log(S))
        post = np.exp(logw - c) / S / sigma**2  # (t, q)
        for f in range(mesh.n_faces):
            cols = mesh.F[f]
            Nc = N[cols]
            pw = post[f]
            M2 = np.einsum("q,qk,ql->kl", pw, beta, beta)
            A[np.ix_(cols, cols)] += M2 * (Nc @ Nc.T)
            b[cols] += np.einsum("q,qk,kc,qc->k", pw, beta, Nc, d - Y[f])
    return E, A, b


# ---------------------------------------------------------------------------------------------


def test_triangle_moments_exact_in_the_tails():
    """A huge right triangle with its corner at (a, b) is a quadrant: mass Q(a) Q(b), truncated
    normal moments -- far into the tails, where naive formulas cancel."""
    Q = lambda x: ndtr(-x)  # noqa: E731
    phi = lambda x: np.exp(-0.5 * x * x) / np.sqrt(2 * np.pi)  # noqa: E731
    R = 2000.0
    for a, b in [(0.0, 0.0), (-1.0, 2.0), (6.0, -1.0), (8.0, 7.0), (3.0, 12.0), (25.0, -30.0)]:
        U = np.array([[[a, b], [a + R, b], [a, b + R]]])
        M, m1, m2 = gaussian_triangle_moments(U)
        assert M[0] == pytest.approx(Q(a) * Q(b), rel=1e-9)
        mx, my = phi(a) / Q(a), phi(b) / Q(b)
        assert m1[0] / M[0] == pytest.approx([mx, my], rel=1e-8)
        assert m2[0, 0, 0] / M[0] == pytest.approx(1 + a * mx, rel=1e-8)
        assert m2[0, 1, 1] / M[0] == pytest.approx(1 + b * my, rel=1e-8)
        assert m2[0, 0, 1] / M[0] == pytest.approx(mx * my, rel=1e-8)
    # Generic triangles against brute-force quadrature (mass, mean, second moment).
    beta, wq = _subdivided_rule(7)
    rng = np.random.default_rng(2)
    U = rng.normal(size=(6, 3, 2)) * 1.5 + rng.normal(size=(6, 1, 2))
    U[:2] += [4.0, 1.0]  # two far triangles
    e, g = U[:, 1] - U[:, 0], U[:, 2] - U[:, 0]
    cross = e[:, 0] * g[:, 1] - e[:, 1] * g[:, 0]
    U[cross < 0] = U[cross < 0][:, [0, 2, 1]]
    M, m1, m2 = gaussian_triangle_moments(U)
    for t in range(len(U)):
        y = beta @ U[t]
        area = 0.5 * abs(cross[t])
        w = wq * area * np.exp(-0.5 * (y**2).sum(1)) / (2 * np.pi)
        assert M[t] == pytest.approx(w.sum(), rel=1e-8)
        assert m1[t] == pytest.approx(w @ y, rel=1e-7, abs=1e-12)
        assert m2[t] == pytest.approx(np.einsum("q,qa,qb->ab", w, y, y), rel=1e-7, abs=1e-12)


def test_on_a_plane_the_energy_is_exactly_point_to_plane():
    mesh = _flat()
    rng = np.random.default_rng(0)
    P = np.column_stack([0.06 + 0.08 * rng.random(40), 0.06 + 0.08 * rng.random(40), 1e-3 * rng.standard_normal(40)])
    for sigma in (2e-4, 1e-3, 3e-3):  # sigma / edge from 0.02 to 0.3
        E = slippery_energy(mesh, P, sigma)
        Ep = point_to_plane_terms(mesh, P, sigma).energy() + len(P) * np.log(np.sqrt(2 * np.pi) * sigma)
        assert E == pytest.approx(Ep, rel=1e-9, abs=1e-7)
    # The contaminated kernel reduces to the 1-D contaminated Gaussian of the normal distance.
    model = ContaminatedGaussian(1e-3, 0.05, 0.1)
    _, st = slippery_terms(mesh, P, kernel=model)
    assert np.allclose(st.energies, model.energy(np.abs(P[:, 2])), rtol=1e-9, atol=1e-8)
    assert np.allclose(st.outlier + st.responsibilities.sum(1), 1.0)
    assert np.allclose(st.mass, 1.0, atol=1e-8)


def test_tangential_shift_exerts_no_force_fixed_spring_does():
    mesh = _flat()
    sigma = 1e-3
    # A point 3 mm and 2 mm off (tangentially) its attachment, far from the boundary.
    p = np.array([[0.104, 0.097, 0.0015]])
    att = mesh.closest_points(p - [[0.003, -0.002, 0.0]])  # a fixed spring's attachment

    def fixed_at(m):  # the same (face, barycentric) attachment on a moved mesh
        pts = np.einsum("mk,mkc->mc", att.bary, m.V[m.F[att.face]])
        return Attachment(att.face, att.bary, pts, m.face_normals[att.face])

    # (a) Energy under a rigid tangential shift of the surface.
    shifts = [-2e-3, -1e-3, 0.0, 1e-3, 2e-3]
    moved = [mesh.with_vertices(mesh.V + [s, 0, 0]) for s in shifts]
    E_slip = [slippery_energy(m, p, sigma) for m in moved]
    E_fix = [spring_terms(m, p, sigma, fixed_at(m)).energy() for m in moved]
    assert np.ptp(E_slip) < 1e-9 * abs(E_slip[2])
    assert np.ptp(E_fix) > 1.0
    # (b) Force along a tangential direction field N: the gradient -1^T H^T R^-1 r of the
    # majorizer equals the energy's gradient (Jensen touches at delta = 0).
    T = np.tile([1.0, 0.0, 0.0], (mesh.n_vertices, 1))
    meas, _ = slippery_terms(mesh, p, sigma, T)
    force = float(np.sum(meas.H.T @ (meas.Rinv * meas.r)))
    fixed = spring_terms(mesh, p, sigma, att, T)
    force_fixed = float(np.sum(fixed.H.T @ (fixed.Rinv * fixed.r)))
    assert force_fixed == pytest.approx(0.003 / sigma**2, rel=1e-5)  # the spring pulls sideways
    assert abs(force) < 1e-8 * abs(force_fixed)
    # Finite-difference check of the slippery force along a normal field (it is not zero there).
    meas_n, st_n = slippery_terms(mesh, p, sigma)
    g_n = -float(np.sum(meas_n.H.T @ (meas_n.Rinv * meas_n.r)))
    h = 1e-7
    fd = (slippery_energy(mesh.with_vertices(mesh.V + [0, 0, h]), p, sigma)
          - slippery_energy(mesh.with_vertices(mesh.V - [0, 0, h]), p, sigma)) / (2 * h)
    assert g_n == pytest.approx(fd, rel=1e-5)
    assert g_n == pytest.approx(-0.0015 / sigma**2, rel=1e-6)


def test_point_to_plane_is_the_narrow_kernel_limit():
    """(a) The EM quadratic of an interior point tends to the point-to-plane one as
    (sigma / edge)^2; (b) on a bounded patch the energy excess over point-to-plane (the boundary
    seen by the kernel) vanishes in proportion to sigma / extent."""
    mesh = _flat()
    f = 250
    tri = mesh.V[mesh.F[f]]
    la = np.linalg.norm(tri[[1, 2, 0]] - tri[[2, 0, 1]], axis=1)  # side opposite each vertex
    bary = la / la.sum()
    p = (bary @ tri + [0, 0, 4e-4])[None]  # above the incentre: far from the edges
    att = Attachment(np.array([f]), bary[None], (bary @ tri)[None], mesh.face_normals[[f]])
    ref = point_to_plane_terms(mesh, p, 1.0, att)
    A0, b0 = ref.normal_equations()
    diffs = []
    for sigma in (4e-4, 2e-4, 1e-4):
        meas, _ = slippery_terms(mesh, p, sigma)
        A, b = meas.normal_equations()
        diffs.append(abs(A * sigma**2 - A0).max())
        assert np.abs(b * sigma**2 - b0).max() < 1e-9 * np.abs(b0).max()
    assert diffs[0] / diffs[1] == pytest.approx(4.0, rel=0.05)
    assert diffs[1] / diffs[2] == pytest.approx(4.0, rel=0.05)
    rng = np.random.default_rng(1)
    P = np.column_stack([0.2 * rng.random(4000), 0.2 * rng.random(4000), 1e-4 * rng.standard_normal(4000)])
    excess = []
    for sigma in (4e-3, 2e-3, 1e-3):
        E = slippery_energy(mesh, P, sigma)
        Ep = point_to_plane_terms(mesh, P, sigma).energy() + len(P) * np.log(np.sqrt(2 * np.pi) * sigma)
        excess.append(E - Ep)
    assert excess[0] > 0
    assert excess[0] / excess[1] == pytest.approx(2.0, rel=0.15)
    assert excess[1] / excess[2] == pytest.approx(2.0, rel=0.15)


def test_normal_equations_and_energy_match_brute_force_quadrature():
    mesh = _bent()
    sigma = 3e-3  # 0.3 edge lengths: every point is spread over several triangles
    P = np.array([[0.001, 0.002, 0.0030], [-0.004, -0.003, -0.0012], [0.006, 0.011, 0.0021]])
    N = mesh.vertex_normals
    E_ref, A_ref, b_ref = _brute_force(mesh, P, sigma, N)
    meas, st = slippery_terms(mesh, P, sigma, N, k=mesh.n_faces)
    A, b = meas.normal_equations()
    assert st.energy == pytest.approx(E_ref, rel=1e-6)
    assert np.abs(A.toarray() - A_ref).max() < 1e-5 * np.abs(A_ref).max()
    assert np.abs(b - b_ref).max() < 1e-5 * np.abs(b_ref).max()
    # The default neighbourhood gives the same answer to the truncation it reports.
    meas8, st8 = slippery_terms(mesh, P, sigma, N)
    assert st8.k == auto_k(mesh, sigma) and st8.energy == pytest.approx(E_ref, rel=1e-4)


def test_em_majorizes_and_decreases_the_energy():
    V, F = icosphere(2, 0.1)
    rng = np.random.default_rng(5)
    V = V * (1 + 0.03 * rng.standard_normal((len(V), 1)))
    mesh = TriMesh(V, F)
    d = rng.standard_normal((1500, 3))
    P = 0.1 * d / np.linalg.norm(d, axis=1, keepdims=True) + 5e-4 * rng.standard_normal((1500, 3))
    P[:150] = rng.uniform(-0.15, 0.15, (150, 3))  # gross outliers for the contaminated kernel
    sigma = 0.15 * mesh.mean_edge_length
    areas = mesh.face_areas.copy()  # the parameter-domain measure dx, fixed during the fit
    K = prior_stiffness(mesh, "membrane")
    for kernel in ("gaussian", ContaminatedGaussian(sigma, 0.1, 0.1)):
        s = None if isinstance(kernel, ContaminatedGaussian) else sigma
        cur = mesh
        energies = []
        for it in range(5):
            N = cur.vertex_normals
            meas, st = slippery_terms(cur, P, s, N, kernel=kernel, areas=areas)
            assert meas.energy() + st.constant == pytest.approx(st.energy, rel=1e-12)
            assert st.energy == pytest.approx(slippery_energy(cur, P, s, kernel=kernel, areas=areas), rel=1e-12)
            if it == 0:  # random offsets never go below the bound
                for scale in (1e-4, 1e-3, 5e-3):
                    dl = scale * rng.standard_normal(cur.n_vertices)
                    moved = cur.with_vertices(cur.V + dl[:, None] * N)
                    E_true = slippery_energy(moved, P, s, kernel=kernel, areas=areas)
                    assert E_true <= meas.energy(dl) + st.constant + 1e-9 * abs(st.energy) + st.dropped
            Ap, bp, Ep = offset_prior(K, cur.V, N, 1e3)
            Ad, bd = meas.normal_equations()
            delta = spsolve((Ap + Ad + sp.identity(len(bp)) * 1e-9).tocsc(), bp + bd)
            energies.append(Ep + st.energy)
            cur = cur.with_vertices(cur.V + delta[:, None] * N)
        energies = np.array(energies)
        assert np.all(np.diff(energies) < 0), energies


def test_precision_and_point_order_do_not_matter():
    mesh = _bent()
    rng = np.random.default_rng(3)
    P = np.column_stack([0.02 * rng.standard_normal((300, 2)), 0.002 + 1e-3 * rng.standard_normal(300)])
    meas, st = slippery_terms(mesh, P, 1.5e-3)
    A, b = meas.normal_equations()
    P32 = P.astype(np.float32)
    m32, s32 = slippery_terms(mesh, P32, 1.5e-3)
    m64, s64 = slippery_terms(mesh, P32.astype(np.float64), 1.5e-3)
    assert s32.energy == s64.energy and np.array_equal(m32.r, m64.r)
    assert s32.energy == pytest.approx(st.energy, rel=1e-6)
    perm = rng.permutation(len(P))
    mp, sp_ = slippery_terms(mesh, P[perm], 1.5e-3)
    Ap, bp = mp.normal_equations()
    assert abs(Ap - A).max() <= 1e-12 * abs(A).max()
    assert np.abs(bp - b).max() <= 1e-12 * np.abs(b).max()
    assert sp_.energy == pytest.approx(st.energy, rel=1e-12)
    assert np.allclose(sp_.energies, st.energies[perm], rtol=1e-12)


def test_blocks_of_points_give_the_same_answer(monkeypatch):
    """Points are processed in blocks (memory); per-point sigmas must follow their points."""
    import surfkf.slippery as slippery

    mesh = _bent()
    rng = np.random.default_rng(8)
    P = np.column_stack([0.02 * rng.standard_normal((100, 2)), 0.002 + 1e-3 * rng.standard_normal(100)])
    sig = rng.uniform(5e-4, 2e-3, 100)
    model = ContaminatedGaussian(sig, 0.05, 0.1)
    meas, st = slippery_terms(mesh, P, kernel=model)
    monkeypatch.setattr(slippery, "CHUNK", 7)
    meas7, st7 = slippery_terms(mesh, P, kernel=model)
    A, b = meas.normal_equations()
    A7, b7 = meas7.normal_equations()
    assert abs(A7 - A).max() <= 1e-12 * abs(A).max() and np.allclose(b7, b, rtol=1e-12, atol=0)
    assert np.array_equal(st7.energies, st.energies) and np.array_equal(st7.outlier, st.outlier)
    assert slippery_energy(mesh, P, kernel=model) == pytest.approx(st.energy, rel=1e-13)


def test_rejects_bad_input():
    mesh = _flat(5)
    P = np.array([[0.01, 0.01, 0.001]])
    with pytest.raises(InputError, match="sigma"):
        slippery_terms(mesh, P)
    with pytest.raises(InputError, match="kernel"):
        slippery_terms(mesh, P, 1e-3, kernel="laplace")
    with pytest.raises(InputError, match="dim"):
        slippery_terms(mesh, P, kernel=ContaminatedGaussian(1e-3, dim=3))
    with pytest.raises(InputError, match="sigma"):
        slippery_terms(mesh, P, 2e-3, kernel=ContaminatedGaussian(1e-3))
    with pytest.raises(InputError, match="k"):
        slippery_terms(mesh, P, 1e-3, k=0)
    with pytest.raises(InputError, match="areas"):
        slippery_terms(mesh, P, 1e-3, areas=np.ones(3))
    with pytest.raises(InputError, match="N"):
        slippery_terms(mesh, P, 1e-3, np.ones((2, 3)))
    with pytest.raises(InputError, match="points"):
        slippery_energy(mesh, np.array([[np.nan, 0, 0]]), 1e-3)


def test_points_beyond_an_open_edge_pull_the_edge_outwards():
    """Near and beyond a boundary the integral sees less surface: the slippery spring draws the
    border towards the data (a tangential force a point-to-plane spring cannot exert)."""
    mesh = _flat(11)  # 0.1 m square
    sigma = 1e-3
    T = np.tile([1.0, 0.0, 0.0], (mesh.n_vertices, 1))
    for x in (0.0995, 0.102, 0.15, 10.0):  # inside near the edge, just beyond, 50 and 1e4 sigma beyond
        p = np.array([[x, 0.05, 5e-4]])
        meas, st = slippery_terms(mesh, p, sigma, T)
        force = float(np.sum(meas.H.T @ (meas.Rinv * meas.r)))  # along +x on the whole mesh
        assert np.isfinite(st.energy) and force > 0
        E = slippery_energy(mesh, p, sigma)
        E_shift = slippery_energy(mesh.with_vertices(mesh.V + [1e-5, 0, 0]), p, sigma)
        assert E_shift < E
        if x > 0.1:
            # Each triangle's in-plane mass is at most Phi(-D), D = distance to the border.
            D = (x - 0.1) / sigma
            bound = 0.5 * (5e-4 / sigma) ** 2 + np.log(np.sqrt(2 * np.pi) * sigma) - np.log(st.k) - log_ndtr(-D)
            assert E >= bound - 1e-9 * abs(bound)
            assert E < bound + np.log(st.k) + 2 * np.log(D + 2)  # and not much more (vertex/edge tails)
