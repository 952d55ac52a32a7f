"""Projective data association of depth images (surfkf.projective) and Fuser.step_depth."""

import numpy as np
import pytest
from association_reference import reference_association

from surfkf.errors import InputError
from surfkf.fuse import Fuser, FuseSettings
from surfkf.measurements import point_to_plane_terms
from surfkf.projective import MIN_COS, face_sample_pattern, lookup_depth, project_points, projective_association
from surfkf.shapes import blob, grid_patch
from surfkf.simulate import Intrinsics, backproject_depth, static_sequence
from surfkf.surface import Attachment, TriMesh

K = Intrinsics.from_fov(64, 48, 40.0)
EYE = np.eye(4)


def facing_plane(z=0.5, size=0.1, n=11, shift=(0.0, 0.0)):
    """A square in the plane ``z`` facing a sensor at the origin (normals along -z)."""
    V, F = grid_patch(n, n, size, center=(shift[0], shift[1], z))
    return TriMesh(V, F[:, ::-1])


def test_sample_pattern_tiles_the_triangle():
    for k in (1, 4, 9, 16):
        B = face_sample_pattern(k)
        assert B.shape == (k, 3)
        np.testing.assert_allclose(B.sum(axis=1), 1.0)
        assert (B > 0).all()
        # equal-area tiling: the samples' mean is the centroid, and they are distinct
        np.testing.assert_allclose(B.mean(axis=0), 1 / 3)
        assert np.unique(np.round(B, 12), axis=0).shape[0] == k
    with pytest.raises(InputError):
        face_sample_pattern(2)


def test_projection_matches_the_pinhole_model():
    X = np.array([[0.1, -0.05, 0.5], [0.0, 0.0, -1.0]])
    uv, z, _ = project_points(X, K, EYE)
    np.testing.assert_allclose(uv[0], [K.fx * 0.2 + K.cx, -K.fy * 0.1 + K.cy])
    assert z[1] < 0 and np.isnan(uv[1]).all()


def test_bilinear_lookup_is_exact_on_a_linear_depth_ramp_and_falls_back_at_edges():
    v, u = np.mgrid[0:K.height, 0:K.width]
    D = 0.5 + 1e-3 * u + 2e-3 * v
    uv = np.array([[10.3, 7.6], [0.2, 0.9]])
    d, exact, _ = lookup_depth(D, uv)
    np.testing.assert_allclose(d, 0.5 + 1e-3 * uv[:, 0] + 2e-3 * uv[:, 1], rtol=0, atol=1e-14)
    assert exact.all()
    D[8, 11] = 0.0  # a missing neighbour: the nearest pixel's return instead
    d, exact, nearest = lookup_depth(D, uv[:1])
    assert not exact[0] and tuple(nearest[0]) == (10, 8) and d[0] == D[8, 10]


@pytest.mark.parametrize("bilinear", [True, False])
def test_plane_rows_are_the_analytic_point_to_plane_residuals(bilinear):
    mesh = facing_plane(z=0.5)
    D = np.full((K.height, K.width), 0.52)
    a = projective_association(mesh, D, K, EYE, 0.001, gate=0.05, samples_per_face=4, bilinear=bilinear)
    assert a.m == mesh.n_faces * 4  # the whole square is in view and faces the sensor
    # normal (0, 0, -1): r = n . (p - s) = -(0.52 - 0.5) for every sample
    np.testing.assert_allclose(a.measurement.r, -0.02, rtol=0, atol=1e-12)
    np.testing.assert_allclose(a.measurement.Rinv, 1e6)
    # rows interpolate the offsets with the barycentric weights (n . N = 1 on a plane)
    np.testing.assert_allclose(a.measurement.H @ np.ones(mesh.n_vertices), 1.0, atol=1e-12)
    # the same rows as the closest-point path's point-to-plane terms for this attachment
    ref = point_to_plane_terms(mesh, a.points, a.sigma, Attachment(a.face, a.bary, a.samples, mesh.face_normals[a.face]))
    np.testing.assert_allclose(ref.r, a.measurement.r, atol=1e-14)
    assert abs(ref.H - a.measurement.H).max() < 1e-14
    # the rows stand for the pixels the square covers: (0.1 m * f / 0.5 m)^2
    np.testing.assert_allclose(a.pixels.sum(), (0.1 * K.fx / 0.5) * (0.1 * K.fy / 0.5), rtol=1e-12)


def test_tilted_plane_residual_is_the_normal_distance():
    # a surface at z = 0.5 and a measured plane z = 0.5 + 0.2 x: the normal distance at each
    # sample is (0.2 x_p) n.z-component along the ray, i.e. r = -(z_p - z_s) exactly
    mesh = facing_plane(z=0.5, size=0.08)
    v, u = np.mgrid[0:K.height, 0:K.width]
    xr = (u - K.cx) / K.fx  # x / z of each pixel's ray
    D = 0.5 / (1.0 - 0.2 * xr)  # z on the ray with z = 0.5 + 0.2 x = 0.5 + 0.2 xr z
    a = projective_association(mesh, D, K, EYE, 0.001, gate=0.05, bilinear=False)
    assert a.m > 0
    np.testing.assert_allclose(a.measurement.r, -(a.points[:, 2] - a.samples[:, 2]), atol=1e-14)
    np.testing.assert_allclose(a.points[:, 2], 0.5 + 0.2 * a.points[:, 0], atol=1e-12)


def test_back_faces_points_behind_outside_missing_and_far_get_no_rows():
    D = np.full((K.height, K.width), 0.52)
    front = facing_plane(z=0.5)
    args = dict(gate=0.05)
    assert projective_association(TriMesh(front.V, front.F[:, ::-1]), D, K, EYE, 0.001, **args).m == 0  # facing away
    behind = facing_plane(z=-0.5)
    behind = TriMesh(behind.V, behind.F[:, ::-1])  # faces the sensor's position, but behind it
    assert projective_association(behind, D, K, EYE, 0.001, **args).m == 0
    assert projective_association(facing_plane(z=0.5, shift=(1.0, 0.0)), D, K, EYE, 0.001, **args).m == 0
    assert projective_association(front, np.zeros_like(D), K, EYE, 0.001, **args).m == 0
    assert projective_association(front, np.full_like(D, 0.6), K, EYE, 0.001, **args).m == 0  # beyond the gate
    # half the square outside the image: only samples that land inside get rows
    half = facing_plane(z=0.5, size=0.4, n=41)
    a = projective_association(half, D, K, EYE, 0.001, **args)
    uv, _, _ = project_points(a.samples, K, EYE)
    assert 0 < a.m < half.n_faces * 4 and a.n_candidates == a.m
    assert (uv >= -0.5).all() and (uv[:, 0] < K.width - 0.5).all() and (uv[:, 1] < K.height - 0.5).all()



@pytest.mark.parametrize("bilinear, k, image_noise", [(True, 4, False), (False, 1, True), (True, 9, True)])
def test_compiled_association_gives_the_rows_of_the_vectorized_reference(bilinear, k, image_noise):
    # a noisy blob frame with outliers, self-occlusion and depth edges; a template 1 mm off
    V, F = blob(3)
    Kb = Intrinsics.from_fov(160, 120, 40.0)
    fr = static_sequence(V, F, n_views=3, intrinsics=Kb, sigma=1e-3, outlier_fraction=0.05, rng=2).frames[1]
    mesh = TriMesh(V, F)
    mesh = TriMesh(V - 1e-3 * mesh.vertex_normals, F)
    D, T = fr.scan.depth, fr.camera.pose
    sigma = np.random.default_rng(0).uniform(5e-4, 2e-3, D.shape) if image_noise else 1e-3
    a = projective_association(mesh, D, Kb, T, sigma, gate=0.01, samples_per_face=k, bilinear=bilinear)
    n_cand, face, bary, S, P, sig, pixels, r, H = reference_association(
        mesh.V, mesh.F, mesh.vertex_normals, D, Kb, T, sigma, 0.01, face_sample_pattern(k), bilinear, MIN_COS)
    assert a.m > 300 and a.n_candidates == n_cand > a.m  # the gate rejected some
    np.testing.assert_array_equal(a.face, face)
    np.testing.assert_array_equal(a.bary, bary)
    np.testing.assert_array_equal(a.sigma, sig)
    for got, want in ((a.samples, S), (a.points, P), (a.measurement.r, r), (a.measurement.H.toarray(), H.toarray())):
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-13)
    np.testing.assert_allclose(a.pixels, pixels, rtol=1e-12)


def test_pose_moves_the_sensor():
    # the same scene seen from a sensor translated by t and the plane translated by t
    t = np.array([0.3, -0.2, 1.0])
    T = np.eye(4)
    T[:3, 3] = t
    mesh = facing_plane(z=0.5)
    moved = TriMesh(mesh.V + t, mesh.F)
    D = np.full((K.height, K.width), 0.52)
    a = projective_association(mesh, D, K, EYE, 0.001, gate=0.05)
    b = projective_association(moved, D, K, T, 0.001, gate=0.05)
    np.testing.assert_allclose(b.measurement.r, a.measurement.r, atol=1e-12)
    np.testing.assert_allclose(b.points, a.points + t, atol=1e-12)


def _clean_sequence():
    V, F = blob(3)
    seq = static_sequence(V, F, n_views=6, sigma=2e-4, rng=1)
    # the template: the true shape moved 2 mm inward along a smooth field
    tm = TriMesh(V, F)
    u0 = -0.002 * (1.0 + 0.5 * tm.vertex_normals[:, 0])
    return seq, TriMesh(V + u0[:, None] * tm.vertex_normals, F), -u0


def test_step_depth_and_step_on_the_backprojected_points_reach_the_same_surface():
    seq, template, u_true = _clean_sequence()
    settings = FuseSettings(outliers="off")
    a, b = Fuser(template, settings), Fuser(template, settings)
    for fr in seq.frames:
        K_ = fr.camera.intrinsics
        P, _ = backproject_depth(fr.scan.depth, K_)
        a.step(fr.camera.sensor_to_world(P), 2e-4, fr.time)
        st = b.step_depth(fr.scan.depth, K_, fr.camera.pose, 2e-4, fr.time)
        assert st.points_used > 0 and st.points_in == np.count_nonzero(fr.scan.depth)
    # both recover the 2 mm offset field to a small fraction of it, and agree with each other
    ea, eb = a.offsets - u_true, b.offsets - u_true
    assert np.sqrt(np.mean(ea**2)) < 1.5e-4 and np.sqrt(np.mean(eb**2)) < 1.5e-4
    assert np.sqrt(np.mean((a.offsets - b.offsets) ** 2)) < 1.5e-4
    # the prior weight comes out alike from points and from depth images
    assert 0.5 < b.lam / a.lam < 2.0


def test_empty_depth_image_is_a_frame_without_data():
    seq, template, _ = _clean_sequence()
    fr = seq.frames[0]
    K_ = fr.camera.intrinsics
    empty = np.zeros((K_.height, K_.width))
    fu = Fuser(template)
    st = fu.step_depth(empty, K_, fr.camera.pose, 1e-3, 0.0)
    assert fu.kf is None and st.points_in == 0 and st.points_used == 0 and fu.frames_done == 1
    fu.step_depth(fr.scan.depth, K_, fr.camera.pose, 2e-4, 1.0)
    u = fu.offsets
    st = fu.step_depth(empty, K_, fr.camera.pose, 1e-3, 2.0)
    assert st.points_in == 0 and st.linearizations == 0 and fu.time == 2.0
    np.testing.assert_array_equal(fu.offsets, u)  # sticky, static: nothing moves without data
    with pytest.raises(InputError):
        fu.step_depth(empty, K_, fr.camera.pose, 1e-3, 1.0)  # back in time
    with pytest.raises(InputError):
        fu.step_depth(np.zeros((3, 3)), K_, fr.camera.pose, 1e-3, 3.0)


@pytest.mark.parametrize("fail_at", [0, 2])
def test_a_frame_interrupted_mid_update_leaves_the_fuser_as_before(fail_at):
    """All or nothing: after an interrupt inside frame k, resuming at k equals the uninterrupted run."""
    from surfkf.errors import Interrupted

    seq, template, _ = _clean_sequence()
    frames = seq.frames[:4]

    def run(fu, frs):
        for fr in frs:
            fu.step_depth(fr.scan.depth, fr.camera.intrinsics, fr.camera.pose, 2e-4, fr.time)

    ref = Fuser(template)
    run(ref, frames)
    fu = Fuser(template)
    run(fu, frames[:fail_at])
    import surfkf.kalman as kalman

    orig = kalman.InformationKalmanFilter.update
    calls = []

    def boom(self, *a, **k):
        calls.append(1)
        orig(self, *a, **k)  # half-way: the filter has changed ...
        raise Interrupted(2)  # ... when the signal lands

    kalman.InformationKalmanFilter.update = boom
    try:
        with pytest.raises(Interrupted):
            run(fu, frames[fail_at:fail_at + 1])
    finally:
        kalman.InformationKalmanFilter.update = orig
    assert calls and fu.frames_done == fail_at
    resumed = Fuser(template)
    resumed.load_state(fu.state_arrays())
    run(resumed, frames[fail_at:])
    np.testing.assert_array_equal(resumed.vertices(), ref.vertices())


def test_frame_statistics_report_the_estimated_sensor_model():
    seq, template, _ = _clean_sequence()
    fu = Fuser(template)
    rows = [fu.step_depth(fr.scan.depth, fr.camera.intrinsics, fr.camera.pose, 2e-4, fr.time) for fr in seq.frames]
    for st in rows:
        assert st.noise_scale >= 1.0  # the stated sigma is a floor (robust.estimate_parameters)
        assert 0.0 < st.outlier_fraction <= 0.5
    # the first frame's residuals hold the template's 2 mm misfit (10 sigma); as the surface
    # reaches the data the estimate falls toward the sensor's own (plus this coarse mesh's chords)
    assert rows[0].noise_scale > 5.0 and rows[-1].noise_scale < rows[0].noise_scale / 2
    off = Fuser(template, FuseSettings(outliers="off")).step_depth(
        seq.frames[0].scan.depth, seq.frames[0].camera.intrinsics, seq.frames[0].camera.pose, 2e-4, 0.0)
    assert np.isnan(off.noise_scale) and np.isnan(off.outlier_fraction)


def test_step_along_sensor_rays_removes_the_curvature_bias_of_closest_points():
    # along-ray noise on a sphere, one frame per sensor: closest points push the fused surface
    # out by about kappa (e sin theta)^2 / 2, the rays do not (beyond the linear mesh's offset)
    from surfkf.calibration import discretization_offset
    from surfkf.shapes import icosphere
    from ray_scans import ray_scans

    P, U = ray_scans()
    T = TriMesh(*icosphere(4, 0.05))
    b = discretization_offset(T.V, T.F).mean()
    bias = {}
    for rays in (False, True):
        fu = Fuser(T)
        for k in range(6):
            sl = slice(10000 * k, 10000 * (k + 1))
            fu.step(P[sl], 4e-3, 0.0, toward=U[sl] if rays else None)
        bias[rays] = np.linalg.norm(fu.vertices(), axis=1).mean() - 0.05 - b
    assert bias[False] > 4e-5  # measured 1.3e-4
    assert abs(bias[True]) < 0.2 * bias[False]  # measured 7.7e-6
    with pytest.raises(InputError, match="toward"):
        Fuser(T).step(P[:10], 4e-3, 0.0, toward=U[:9])


def test_step_depth_validates_its_inputs_once_and_leaves_the_fuser_unchanged():
    seq, template, _ = _clean_sequence()
    fr = seq.frames[0]
    K_ = fr.camera.intrinsics
    fu = Fuser(template)
    fu.step_depth(fr.scan.depth, K_, fr.camera.pose, 2e-4, 0.0)
    u, done = fu.offsets, fu.frames_done
    bad_pose = fr.camera.pose.copy()
    bad_pose[:3, :3] *= 2.0
    for kwargs in (dict(gate=-1.0), dict(gate=float("nan")), dict(sigma=np.ones((3, 3))), dict(pose=bad_pose),
                   dict(sigma=np.full((K_.height, K_.width), np.nan)), dict(samples_per_face=3)):
        args = dict(depth=fr.scan.depth, intrinsics=K_, pose=fr.camera.pose, sigma=2e-4, t=1.0)
        args.update(kwargs)
        with pytest.raises(InputError):
            fu.step_depth(**args)
        assert fu.frames_done == done and fu.time == 0.0
        np.testing.assert_array_equal(fu.offsets, u)


def test_loose_per_frame_tolerance_stays_close_to_the_exact_filter():
    """The default per-frame rtol (multigrid, n > DIRECT_THRESHOLD) against solves to 1e-8.

    Each solve leaves rtol of its initial residual unsolved; the next frame's innovation is
    computed from the state it left, so the loose filter stays within a small fraction of the
    estimation error of the exact one (measured at rtol 0.3 with ``FUSE_PREFILTER`` 0.2: 6.1 um
    RMS apart, 81 against 82 um from the truth, sigma 1 mm; with prefilter 0.05: 7.4 um; with
    0.3: 12.4 um, which fails; at rtol 3e-2: 1.6 um apart).
    """
    from surfkf.solve import DIRECT_THRESHOLD

    V, F = blob(5)
    assert V.shape[0] > DIRECT_THRESHOLD
    seq = static_sequence(V, F, n_views=6, intrinsics=Intrinsics.from_fov(160, 120, 40.0), sigma=1e-3, rng=1)
    tm = TriMesh(V, F)
    u_true = 0.002 * (1.0 + 0.5 * tm.vertex_normals[:, 0])
    template = TriMesh(V - u_true[:, None] * tm.vertex_normals, F)
    out = {}
    for rtol in (1e-8, FuseSettings().rtol):
        fu = Fuser(template, FuseSettings(outliers="off", rtol=rtol))
        its = [fu.step_depth(fr.scan.depth, fr.camera.intrinsics, fr.camera.pose, 1e-3, fr.time).solver_iterations
               for fr in seq.frames]
        out[rtol] = fu.offsets, its
    (exact, its_exact), (loose, its_loose) = out.values()
    err = np.sqrt(np.mean((exact - u_true) ** 2))
    assert sum(its_loose) < 0.2 * sum(its_exact)  # the point of it
    assert np.sqrt(np.mean((loose - exact) ** 2)) < 0.15 * err
    assert np.sqrt(np.mean((loose - u_true) ** 2)) < 1.05 * err


def test_every_linearization_of_a_frame_takes_a_solver_step():
    """The loose per-frame rtol counts from each solve's initial residual.

    A relinearization starts from the last one's update; relative to ``|g|`` that start already
    meets rtol = 0.3, the solve takes no step, the surface does not move and the iterated EKF
    stops after two linearizations (measured: 2 linearizations and 1 CG iteration per frame).
    """
    from surfkf.kalman import UPDATE_DIRECT_THRESHOLD

    V, F = blob(4)
    assert V.shape[0] > UPDATE_DIRECT_THRESHOLD  # multigrid CG, not the direct solve
    seq = static_sequence(V, F, n_views=3, intrinsics=Intrinsics.from_fov(160, 120, 40.0), sigma=1e-3, rng=1)
    tm = TriMesh(V, F)
    template = TriMesh(V - 0.002 * tm.vertex_normals, F)  # 2 mm inside: the first frame relinearizes
    fu = Fuser(template, FuseSettings(outliers="off"))
    stats = [fu.step_depth(fr.scan.depth, fr.camera.intrinsics, fr.camera.pose, 1e-3, fr.time) for fr in seq.frames]
    assert stats[0].linearizations > 2
    assert all(st.solver_iterations >= st.linearizations for st in stats)


@pytest.mark.parametrize("smoothing", [None, 1e-3])
def test_the_hierarchy_comes_with_the_fuser_and_equals_one_built_on_the_first_frame(smoothing):
    """Smoothed aggregation is scale-invariant: built for unit density, scaled by the first frame's.

    A 1 mm smoothing length makes the unit-density matrix ~1e-12 of the real one: an absolute
    tolerance anywhere in the setup would show there.
    """
    import types

    from surfkf.prior import smoothness_weight

    V, F = blob(5)
    seq = static_sequence(V, F, n_views=3, intrinsics=Intrinsics.from_fov(160, 120, 40.0), sigma=1e-3, rng=2)
    tm = TriMesh(V, F)
    template = TriMesh(V - 0.002 * tm.vertex_normals, F)

    def run(fu):
        for fr in seq.frames:
            fu.step_depth(fr.scan.depth, fr.camera.intrinsics, fr.camera.pose, 1e-3, fr.time)
        return fu

    settings = FuseSettings(smoothing=smoothing)
    fu = Fuser(template, settings)
    unit_kf, unit = fu._unit_parts
    P0, pattern = unit.ml.levels[0].P, unit_kf._prior_pattern()
    run(fu)
    assert fu.kf._solver.method == "sa" and fu.kf._solver.ml.levels[0].P is P0  # no setup inside a frame
    assert fu._unit_parts is None  # not kept beside the filter's
    # the filter is the unit one scaled: its pattern and triangle positions shared, not found again
    Kd = fu.kf._prior_pattern()
    assert np.shares_memory(Kd.indices, pattern.indices) and Kd is not pattern
    assert fu.kf._element_pos[0] is Kd and fu.kf._element_pos[1] is unit_kf._element_pos[1]
    np.testing.assert_allclose(fu.kf.K_s.toarray(), fu.lam / smoothness_weight(1.0, fu.smoothing, settings.prior)
                               * unit_kf.K_s.toarray(), rtol=1e-14, atol=0)

    def build_on_the_data(self, info_density, *args, **kwargs):  # the hierarchy before 2026-12-24
        Fuser._build(self, info_density, *args, **kwargs)
        self.kf.prepare_solver(self._prepare_matrix(self.kf.K_s, info_density))

    ref = Fuser(template, settings)
    ref._build = types.MethodType(build_on_the_data, ref)
    run(ref)
    levels, ref_levels = fu.kf._solver.ml.levels, ref.kf._solver.ml.levels
    assert len(levels) == len(ref_levels) >= 3 and ref_levels[0].P is not P0
    for lv, lr in zip(levels[:-1], ref_levels[:-1]):  # rounding, amplified by the setup
        assert lv.P.shape == lr.P.shape
        assert np.abs((lv.P - lr.P).toarray()).max() <= 1e-8 * np.abs(lr.P.toarray()).max()
    # the V-cycle runs in float32 (rounding 6e-8): equal prolongators to 1e-12 can round apart
    # there; a setup that is really different (pyamg's absolute tolerance) ends 1.6e-2 away
    rms = np.sqrt(np.mean(ref.offsets**2))
    assert np.sqrt(np.mean((fu.offsets - ref.offsets) ** 2)) <= 1e-7 * rms


def test_the_fusers_lean_association_has_the_same_rows():
    from surfkf.projective import _associate, as_depth_image

    V, F = blob(4)
    seq = static_sequence(V, F, n_views=1, intrinsics=Intrinsics.from_fov(160, 120, 40.0), sigma=1e-3, rng=5)
    fr = seq.frames[0]
    mesh = TriMesh(V, F)
    args = (mesh.V, mesh.F, mesh.vertex_normals, as_depth_image(fr.scan.depth, fr.camera.intrinsics),
            fr.camera.intrinsics, fr.camera.pose, 1e-3, 0.01, face_sample_pattern(4), True, MIN_COS)
    full, lean = _associate(*args), _associate(*args, points=False)
    assert full.m == lean.m > 100 and lean.samples is None and lean.points is None and lean.bary is None
    for a, b in ((full.face, lean.face), (full.sigma, lean.sigma), (full.pixels, lean.pixels),
                 (full.measurement.r, lean.measurement.r), (full.measurement.H.toarray(), lean.measurement.H.toarray())):
        np.testing.assert_array_equal(a, b)
