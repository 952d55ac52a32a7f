"""Static fit (eqs. 12, 30-31): accuracy on known shapes, monotone energy, invariances."""

import numpy as np
import pytest

from surfkf.errors import InputError
from surfkf.fit import WARMUP, fit_surface
from surfkf.measurements import point_to_plane_terms, spring_terms
from surfkf.surface import TriMesh
from surfkf.templates import icosphere, make_template, surrounds

from ray_scans import ray_scans


def _sphere_points(m, radius=0.1, sigma=5e-4, seed=0):
    rng = np.random.default_rng(seed)
    d = rng.standard_normal((m, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return d * (radius + sigma * rng.standard_normal((m, 1))) + np.array([0.3, -0.2, 1.0])


def test_closest_points_lie_on_surface_and_H_reproduces_them():
    V, F = icosphere(3, 0.1)
    mesh = TriMesh(V, F)
    P = _sphere_points(500, 0.12, 0.0) - np.array([0.3, -0.2, 1.0])
    att = mesh.closest_points(P)
    H = mesh.interpolation_matrix(att)
    assert np.allclose(H @ mesh.V, att.points, atol=1e-12)
    assert np.allclose(H.sum(axis=1), 1.0)
    # Every attachment is no farther than any vertex (float32 queries: 1e-6 slack).
    dv = np.linalg.norm(P[:, None, :] - mesh.V[None], axis=2).min(axis=1)
    assert np.all(np.linalg.norm(P - att.points, axis=1) <= dv + 1e-6)


def test_point_to_plane_ignores_tangential_displacement_spring_does_not():
    """A data point slid along a flat surface exerts no tangential force in the slippery limit."""
    from surfkf.shapes import grid_patch

    V, F = grid_patch(11, 11, size=0.1, center=(0.05, 0.05, 0.0))
    mesh = TriMesh(V, F)
    p = np.array([[0.05, 0.05, 0.002]])
    att = mesh.closest_points(p)
    moved = p + np.array([[0.003, -0.002, 0.0]])
    # Same attachment, data moved tangentially: point-to-plane residual unchanged ...
    a = point_to_plane_terms(mesh, p, 1e-3, att)
    b = point_to_plane_terms(mesh, moved, 1e-3, att)
    assert np.allclose(a.r, b.r)
    # ... while the fixed spring's residual changes by the tangential displacement.
    s1 = spring_terms(mesh, p, 1e-3, att)
    s2 = spring_terms(mesh, moved, 1e-3, att)
    assert np.linalg.norm(s2.r - s1.r) == pytest.approx(np.hypot(0.003, 0.002), rel=1e-9)
    # The fixed spring energy bounds the point-to-plane energy from above.
    assert s2.energy() >= b.energy()


def test_fit_sphere_data_accurate_and_energy_monotone():
    P = _sphere_points(20000, sigma=5e-4)
    res = fit_surface(P, sigma=5e-4, template="sphere", resolution=2562)
    c = np.array([0.3, -0.2, 1.0])
    r = np.linalg.norm(res.V - c, axis=1)
    # Vertex radii: unbiased and averaged well below the point noise.
    assert abs(r.mean() - 0.1) < 1e-4
    assert r.std() < 2.5e-4
    E = np.asarray(res.energy)
    k = res.settings["frozen_at"]
    assert np.all(np.diff(E[k:]) <= 1e-9 * np.abs(E[k:-1]))
    assert res.converged
    assert res.mesh.n_vertices == 2562 and res.mesh.is_closed


def test_fit_independent_of_point_order_and_precision():
    P = _sphere_points(6000, sigma=5e-4, seed=2)
    a = fit_surface(P, sigma=5e-4, template="sphere", resolution=642)
    perm = np.random.default_rng(0).permutation(P.shape[0])
    b = fit_surface(P[perm], sigma=5e-4, template="sphere", resolution=642)
    c = fit_surface(P.astype(np.float32), sigma=5e-4, template="sphere", resolution=642)
    assert np.abs(a.V - b.V).max() < 1e-6
    # float32 input rounds the data by ~1e-8 m; the answer must agree to well below sigma.
    assert np.abs(a.V - c.V).max() < 1e-5
    # ... and along the sensor rays, with the incidence weights (their exponent estimated from a
    # subsample chosen by value)
    P, U = ray_scans(sigma=1e-3, per_view=6000)
    T = TriMesh(*icosphere(3, 0.05))
    perm = np.random.default_rng(1).permutation(P.shape[0])
    a = fit_surface(P, 1e-3, T, toward=U)
    b = fit_surface(P[perm], 1e-3, T, toward=U[perm])
    assert a.settings["incidence_exponent"] == pytest.approx(b.settings["incidence_exponent"], abs=1e-9)
    assert np.abs(a.V - b.V).max() < 1e-6


def test_fit_plane_template_noisy_plane():
    rng = np.random.default_rng(5)
    m = 20000
    q = rng.random((m, 2)) * 0.2
    z = 0.05 + 0.1 * q[:, 0] - 0.2 * q[:, 1]
    P = np.column_stack([q, z + 1e-3 * rng.standard_normal(m)])
    assert not surrounds(P)
    res = fit_surface(P, sigma=1e-3, template="auto")
    inside = (res.V[:, 0] > 0.01) & (res.V[:, 0] < 0.19) & (res.V[:, 1] > 0.01) & (res.V[:, 1] < 0.19)
    err = res.V[inside, 2] - (0.05 + 0.1 * res.V[inside, 0] - 0.2 * res.V[inside, 1])
    # ~8 points per vertex with sigma 1 mm: vertex error well under sigma.
    assert np.sqrt(np.mean(err**2)) < 4e-4
    assert not res.mesh.is_closed


def test_three_sensors_around_surround_and_three_on_one_side_do_not():
    """Sensor origins decide (their resultant); three views 120 degrees apart see all round."""
    P = _sphere_points(3000)
    c = np.array([0.3, -0.2, 1.0])  # the points' centre
    ring = c + [(0.5 * np.cos(a), 0.5 * np.sin(a), 0.2 * (-1) ** k) for k, a in enumerate(np.radians([0, 120, 240]))]
    side = c + [(0.5 * np.cos(a), 0.5 * np.sin(a), 0.1) for a in np.radians([-20, 0, 20])]
    assert surrounds(P, ring)
    assert not surrounds(P, side)
    # a few gross outliers far out (beyond the sensors) do not make the sensors look "inside"
    Pout = np.vstack([P, c + [[3.0, 0.0, 0.0], [0.0, -2.5, 1.0]]])
    assert surrounds(Pout, ring)


def test_template_auto_chooses_sphere_for_all_round_data():
    P = _sphere_points(3000)
    assert surrounds(P)
    t = make_template("auto", P)
    assert t.is_closed


def test_fit_rejects_bad_input():
    with pytest.raises(InputError, match="NaN"):
        fit_surface(np.full((10, 3), np.nan))
    with pytest.raises(InputError, match="shape"):
        fit_surface(np.zeros((10, 2)))
    with pytest.raises(InputError, match="sigma"):
        fit_surface(_sphere_points(100), sigma=-1.0)
    with pytest.raises(InputError, match="measurement"):
        fit_surface(_sphere_points(100), measurement="glue")
    with pytest.raises(InputError, match="prior"):
        fit_surface(_sphere_points(100), prior="rubber")


def test_adapt_subsample_is_order_and_precision_independent():
    from surfkf.fit import hash_subsample

    P = _sphere_points(20000, seed=3)
    keep = hash_subsample(P, 0.25)
    assert abs(keep.mean() - 0.25) < 0.02  # about the requested fraction
    perm = np.random.default_rng(1).permutation(P.shape[0])
    assert np.array_equal(hash_subsample(P[perm], 0.25), keep[perm])
    assert np.array_equal(hash_subsample(P.astype(np.float32), 0.25), keep)
    assert hash_subsample(P, 1.0).all()


def test_ray_attachments_are_unbiased_where_closest_points_are_not():
    V, F = icosphere(5, 0.05)
    mesh = TriMesh(V, F)
    P, U = ray_scans()
    cp = mesh.closest_points(P)
    ra, hit = mesh.ray_points(P, U, 0.03)
    assert hit.mean() > 0.98
    # the crossing lies on the point's ray (float32 queries)
    off = np.linalg.norm(np.cross(P[hit] - ra.points[hit], U[hit]), axis=1)
    assert off.max() < 1e-5
    r_cp = np.einsum("ij,ij->i", cp.normals, P - cp.points)
    r_ray = np.einsum("ij,ij->i", ra.normals, P - ra.points)[hit]
    # closest points: outward by kappa (e sin theta)^2 / 2 on average
    sin2 = 1.0 - np.einsum("ij,ij->i", U, cp.normals) ** 2
    bias = 0.5 * 4e-3**2 * np.mean(sin2) / 0.05
    assert r_cp.mean() == pytest.approx(bias, rel=0.3)
    assert abs(r_ray.mean()) < 0.15 * bias
    with pytest.raises(InputError, match="toward"):
        mesh.ray_points(P, U[:-1], 0.03)
    with pytest.raises(InputError, match="reach"):
        mesh.ray_points(P, U, 0.0)


def test_fit_along_sensor_rays_removes_the_curvature_bias():
    from surfkf.fit import STEP_TOL

    P, U = ray_scans()
    T = TriMesh(*icosphere(4, 0.05))
    plain = fit_surface(P, 4e-3, T)
    rays = fit_surface(P, 4e-3, T, toward=U)
    from surfkf.calibration import discretization_offset

    # mean radius error beyond the discretization offset of the linear mesh (about 36 um here)
    b = discretization_offset(T.V, T.F).mean()
    r0 = np.linalg.norm(plain.V, axis=1).mean() - 0.05 - b
    r1 = np.linalg.norm(rays.V, axis=1).mean() - 0.05 - b
    assert r0 > 0.5 * (0.5 * 4e-3**2 * 0.5 / 0.05)  # kappa e^2 <sin^2 theta> / 2, <sin^2> ~ 1/2: measured 122 um
    assert abs(r1) < 0.1 * r0  # measured 0.4 um
    assert rays.settings["ray_steps"] >= 1 and rays.settings["ray_kept"] is True
    # The rays replace the closest points once the objective is fixed (no MM iteration), and the
    # Gauss-Newton steps settle: the last one, below the tolerance, is not taken.
    phases = [it["phase"] for it in rays.iterations]
    assert "mm" not in phases and phases[-1] == "ray" and rays.converged
    assert rays.iterations[-1]["step_taken"] is False
    assert rays.iterations[-1]["step_rms"] < STEP_TOL * T.mean_edge_length
    # iterations that run out while adapting are not converged, with or without rays
    short = fit_surface(P, 4e-3, TriMesh(*icosphere(3, 0.075)), toward=U, max_iterations=1)  # 25 mm away
    assert short.settings["frozen_at"] is None and not short.converged
    # the system's attachments (FitResult.attachment) are the crossings of the points' rays
    d = P - rays.attachment.points
    Uh = U / np.linalg.norm(U, axis=1, keepdims=True)
    off_ray = np.linalg.norm(np.cross(d, Uh), axis=1)  # distance of the attachment from the ray
    assert np.mean(off_ray < 1e-6) > 0.95  # float32 ray casting; residuals are ~4 mm
    assert plain.settings.get("ray_steps") is None
    with pytest.raises(InputError, match="toward"):
        fit_surface(P, 4e-3, T, toward=U[:-1])
    with pytest.raises(InputError, match=r"toward\[0\]"):
        fit_surface([P[:100], P[100:]], 4e-3, T, toward=[U[:100].T, U[100:]])  # a transposed scan
    with pytest.raises(InputError, match="toward"):
        fit_surface(P, 4e-3, T, toward="up")


def test_ray_steps_that_do_not_contract_leave_the_closest_point_fit():
    # 4 views of 64 x 48 pixels, a 642-vertex sphere: the crossings are no small correction there.
    # From the adapted surface the ray steps do not contract (2.0 then 1.5 mm), so the
    # closest-point iterations converge first, exactly as without rays; the ray steps that follow
    # do not contract either (0.48 then 0.30 mm), so the closest-point fit stands.
    from surfkf.fit import RAY_CONTRACTION, RAY_CORRECTION_ITERATIONS
    from surfkf.shapes import blob
    from surfkf.simulate import Intrinsics, depth_scan_to_points, static_sequence

    V, F = blob(3)
    seq = static_sequence(V, F, n_views=4, sigma=1e-3, intrinsics=Intrinsics.from_fov(64, 48, 40.0), rng=0)
    P = [depth_scan_to_points(fr.scan).points_world for fr in seq.frames]
    U = [fr.camera.pose[:3, 3] - p for p, fr in zip(P, seq.frames)]
    plain = fit_surface(P, 1e-3, "sphere", resolution=642)
    kept = fit_surface(P, 1e-3, "sphere", resolution=642, toward=U)
    phases = [it["phase"] for it in kept.iterations]
    first_mm = phases.index("mm")
    fast = [it["step_rms"] for it in kept.iterations[:first_mm] if it["phase"] == "ray"]
    late = [it["step_rms"] for it in kept.iterations[first_mm:] if it["phase"] == "ray"]
    assert len(fast) == 2 and fast[1] > RAY_CONTRACTION * fast[0]  # from the adapted surface
    assert len(late) == RAY_CORRECTION_ITERATIONS and late[-1] > RAY_CONTRACTION * late[0]  # after the MM fit
    assert kept.settings["ray_steps"] == 0 and kept.settings["ray_kept"] is False
    assert kept.converged
    np.testing.assert_array_equal(kept.V, plain.V)
    assert abs(kept.system - plain.system).max() == 0.0


def test_converged_fit_returns_the_posterior_system_at_its_own_surface():
    # The last MM step is below the tolerance and not taken: the returned system must be the one
    # assembled at the returned surface (eq. 12), not at the surface before a final step.
    from surfkf.fit import STEP_TOL
    from surfkf.prior import offset_prior, prior_stiffness

    P = _sphere_points(8000, sigma=5e-4, seed=4)
    res = fit_surface(P, sigma=5e-4, template="sphere", resolution=642, outliers="off")
    assert res.converged
    last = res.iterations[-1]
    assert last["step_taken"] is False and last["step_rms"] < STEP_TOL * res.template.mean_edge_length
    mesh = res.mesh
    N = mesh.vertex_normals
    Ap, _, _ = offset_prior(prior_stiffness(res.template, "thin-plate"), mesh.V, N, res.settings["prior_weight"])
    ref = mesh.closest_points(P)
    Ad, _ = spring_terms(mesh, P, np.full(P.shape[0], 5e-4), ref, N).normal_equations()
    A = (Ap + Ad).tocsr()
    assert abs(res.system - A).max() <= 1e-9 * abs(A).max()
    # ... and the attachments it was assembled with are the returned surface's closest points
    np.testing.assert_array_equal(res.attachment.face, ref.face)
    assert np.abs(res.attachment.points - ref.points).max() < 1e-12
    np.testing.assert_array_equal(res.data_sigma, np.full(P.shape[0], 5e-4))  # Gaussian springs


def test_default_resolution_and_smoothing_of_the_fit():
    from surfkf.prior import SMOOTHING_POINTS_PER_VERTEX, default_smoothing
    from surfkf.templates import FIT_POINTS_PER_VERTEX

    T = TriMesh(*icosphere(3, 0.1))  # 642 vertices
    n, e = T.n_vertices, T.mean_edge_length
    # the mean edge a mesh with 8 points per vertex would have: edges scale as 1/sqrt(vertices)
    assert default_smoothing(T, int(SMOOTHING_POINTS_PER_VERTEX * n)) == pytest.approx(e)
    assert default_smoothing(T, int(2 * SMOOTHING_POINTS_PER_VERTEX * n)) == pytest.approx(e / np.sqrt(2), rel=1e-3)
    assert default_smoothing(T, n) == pytest.approx(e)  # never above the mesh's own edge
    with pytest.raises(InputError, match="n_points"):
        default_smoothing(T, 0)
    P = _sphere_points(2 * int(FIT_POINTS_PER_VERTEX) * 642)  # a 1284-vertex target between levels 3 and 4
    built = fit_surface(P, 5e-4, "sphere", max_iterations=2)
    Tb = built.template
    start = default_smoothing(Tb, P.shape[0])
    assert built.settings["smoothing"] == pytest.approx(start)
    assert start < Tb.mean_edge_length  # the denser mesh's smoothing
    assert "smoothing_selection" not in built.settings
    auto = fit_surface(P, 5e-4, "sphere", smoothing="auto")  # chosen from the data, on the grid around it
    sel = auto.settings["smoothing_selection"]
    assert auto.settings["smoothing"] == pytest.approx(start * sel["factor"])
    assert sel["factor"] in [pytest.approx(f) for f in sel["factors"]]
    # a truth: the chosen length fits the sphere better than the default one (radial RMS error
    # 6.7e-5 against 8.8e-5 m, measured)
    fixed = fit_surface(P, 5e-4, "sphere")
    centre = np.array([0.3, -0.2, 1.0])

    def radial_rms(res):
        return float(np.sqrt(np.mean((np.linalg.norm(res.V - centre, axis=1) - 0.1) ** 2)))

    assert sel["factor"] != 1.0 and radial_rms(auto) < 0.9 * radial_rms(fixed)
    assert auto.settings["prior_weight"] == pytest.approx(
        built.settings["prior_weight"] * sel["factor"] ** 4, rel=0.05)  # thin plate: lam ~ ell^4
    given = fit_surface(P, 5e-4, Tb, max_iterations=2)  # a mesh given keeps its own edge
    assert given.settings["smoothing"] == pytest.approx(Tb.mean_edge_length)
    assert "smoothing_selection" not in given.settings
    chosen = fit_surface(P, 5e-4, "sphere", resolution=642, max_iterations=2)  # a resolution given: its edge
    assert chosen.settings["smoothing"] == pytest.approx(chosen.template.mean_edge_length)
    with pytest.raises(InputError, match="smoothing"):
        fit_surface(P, 5e-4, "sphere", smoothing="gcv")


@pytest.mark.parametrize("incidence", [False, True])
def test_ray_springs_are_weighted_by_their_noise_along_the_normal(incidence, monkeypatch):
    # Along-ray noise sigma reaches the surface as sigma cos(theta): grazing returns are the most
    # precise, and weighting them so (surfkf.incidence) lowers the error.  When the noise is
    # sigma / cos(theta) instead (constant along the normal), the estimated exponent says so
    # and the weights stay about uniform.
    import surfkf.incidence as inc

    P, U = ray_scans(sigma=1e-3, incidence=incidence)
    T = TriMesh(*icosphere(4, 0.05))

    def radial_rms(res):
        return float(np.sqrt(np.mean((np.linalg.norm(res.V, axis=1) - 0.05) ** 2)))

    weighted = fit_surface(P, 1e-3, T, toward=U)
    p = weighted.settings["incidence_exponent"]
    monkeypatch.setattr(inc, "normal_noise_factor", lambda cos, p: np.ones_like(np.asarray(cos, dtype=float)))
    uniform = fit_surface(P, 1e-3, T, toward=U)
    if incidence:  # measured: p 1.02, radial RMS 43.0 against 43.2 um
        assert 0.8 < p < 1.25
        assert radial_rms(weighted) < 1.05 * radial_rms(uniform)
    else:  # measured: p 0.00, radial RMS 31.6 against 40.5 um
        assert p < 0.2
        assert radial_rms(weighted) < 0.85 * radial_rms(uniform)
    assert weighted.converged and uniform.converged


def test_ray_steps_that_end_on_the_bound_of_the_steps_to_come():
    # A linearly contracting iteration has at most step q / (1 - q) left after a step: below the
    # tolerance, that step is the last (taken), and the posterior system is assembled at the new
    # surface with every point attached where it was on the surface before (measured: 411 then
    # 25.9 um at a tolerance of 7.5 um, bound 1.7 um).
    from surfkf.fit import STEP_TOL, ray_reach
    from surfkf.prior import offset_prior, prior_stiffness

    P, U = ray_scans(sigma=4e-3)
    T = TriMesh(*icosphere(3, 0.05))
    seen = []
    res = fit_surface(P, 4e-3, T, toward=U, outliers="off", callback=lambda i, mesh, st: seen.append(mesh))
    rays = [it for it in res.iterations if it["phase"] == "ray"]
    last = rays[-1]
    tol = STEP_TOL * T.mean_edge_length
    assert last["step_taken"] is True and last["step_rms"] > tol  # the old rule would go on
    q = last["step_rms"] / rays[-2]["step_rms"]
    assert last["remaining_bound"] == pytest.approx(last["step_rms"] * q / (1 - q)) and last["remaining_bound"] < tol
    assert res.converged and res.settings["ray_steps"] == len(rays)
    # the attachments: the crossings on the surface before the last step, moved with their triangles
    before = seen[-2]
    crossing, _ = before.ray_points(P, U, ray_reach(T.mean_edge_length, np.full(P.shape[0], 4e-3)))
    np.testing.assert_array_equal(res.attachment.face, crossing.face)
    np.testing.assert_allclose(res.attachment.bary, crossing.bary)
    np.testing.assert_allclose(res.attachment.points, res.mesh.attachment_at(crossing.face, crossing.bary).points)
    # and the system is the posterior at the returned surface with those attachments
    N = res.mesh.vertex_normals
    Ap = offset_prior(prior_stiffness(T, "thin-plate"), res.mesh.V, N, res.settings["prior_weight"])[0]
    from surfkf.measurements import spring_terms

    Ad = spring_terms(res.mesh, P, res.data_sigma, res.attachment, N).normal_equations()[0]
    A = (Ap + Ad).tocsr()
    assert abs(res.system - A).max() <= 1e-9 * abs(A).max()
    with pytest.raises(InputError, match="triangle indices"):
        res.mesh.attachment_at(crossing.face + res.mesh.n_faces, crossing.bary)
    with pytest.raises(InputError, match="shapes"):
        res.mesh.attachment_at(crossing.face, crossing.bary[:, :2])


def test_rows_without_a_ray_keep_the_mean_incidence_weight():
    P, U = ray_scans(sigma=1e-3, per_view=3000)
    T = TriMesh(*icosphere(3, 0.05))
    U = U.copy()
    U[::2] = 0.0  # every other point without a known sensor
    res = fit_surface(P, 1e-3, T, toward=U)
    assert res.settings["incidence_exponent"] is not None
    ds = res.data_sigma
    np.testing.assert_allclose(ds[::2], ds[0])  # factor 1: all alike
    assert np.ptp(ds[1::2]) > 0.1 * ds[0]  # with a ray: by incidence
    # the weights average to 1 over the rows with a ray (inlier-weighted; here nearly all inliers)
    assert np.mean((ds[0] / ds[1::2]) ** 2) == pytest.approx(1.0, rel=0.05)
    # no ray at all: nothing to learn, uniform weights
    none = fit_surface(P, 1e-3, T, toward=np.zeros_like(U))
    assert none.settings["incidence_exponent"] is None
    np.testing.assert_allclose(none.data_sigma, none.data_sigma[0])
