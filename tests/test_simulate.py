"""Virtual range scanner: exact depths, analytic sphere, noise and outlier statistics, conventions, files."""

import json

import numpy as np
import pytest
from PIL import Image

from surfkf import shapes
from surfkf import simulate as sim
from surfkf.errors import InputError
from surfkf.metrics import surface_distances
from surfkf.validate import as_pose

K_SMALL = sim.Intrinsics.from_fov(64, 48, 50.0)


def _plane(z=0.0, size=1.0):
    return shapes.grid_patch(3, 3, size=size, center=(0.0, 0.0, z))


def _overhead_camera(K, height):
    # Looking straight down at the origin; up=y so the look-at is not degenerate.
    return sim.Camera(K, sim.look_at((0.0, 0.0, height), (0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0)))


# ---------------------------------------------------------------------------- conventions


def test_look_at_target_projects_to_principal_point_and_axes():
    K = sim.Intrinsics(80, 60, 70.0, 75.0, 41.3, 28.6)
    eye, target, up = np.array([0.4, -0.3, 0.25]), np.array([0.01, 0.02, -0.03]), np.array([0.0, 0.0, 1.0])
    T = sim.look_at(eye, target, up)
    as_pose(T)  # a proper rotation with det +1
    cam = sim.Camera(K, T)
    uv, z = cam.project([target])
    np.testing.assert_allclose(uv[0], [K.cx, K.cy], atol=1e-12)
    np.testing.assert_allclose(z[0], np.linalg.norm(target - eye), rtol=1e-14)
    # A point above the target appears higher in the image (smaller v); y is down.
    uv_up, _ = cam.project([target + 0.05 * up])
    assert uv_up[0, 1] < K.cy and abs(uv_up[0, 0] - K.cx) < 1e-9
    # Image right is z x up.
    right = np.cross(T[:3, 2], up)
    uv_r, _ = cam.project([target + 0.05 * right / np.linalg.norm(right)])
    assert uv_r[0, 0] > K.cx
    np.testing.assert_allclose(cam.sensor_to_world(cam.world_to_sensor([eye + 1.0])), [eye + 1.0], atol=1e-14)


def test_a_pose_orthonormal_to_its_digits_is_snapped_to_the_nearest_rotation():
    """as_pose: R^T R = I to 1e-4 (a pose typed with few digits) becomes the polar factor of R.

    Projection uses R^T as R's inverse; a matrix that is not a rotation would make the
    world-to-sensor and sensor-to-world maps disagree (found by review).
    """
    T = sim.look_at((0.4, -0.3, 0.25), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0))
    assert as_pose(T) is not T and np.array_equal(as_pose(T), T)  # a rotation to rounding: kept as given
    rounded = T.copy()
    rounded[:3, :3] = np.round(T[:3, :3], 4)
    err = np.abs(rounded[:3, :3].T @ rounded[:3, :3] - np.eye(3)).max()
    assert 1e-12 < err < 1e-3
    P = as_pose(rounded)
    R = P[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-15)
    assert np.linalg.det(R) > 0 and np.abs(R - rounded[:3, :3]).max() < 1e-4
    np.testing.assert_array_equal(P[:3, 3], rounded[:3, 3])
    U, _, Vt = np.linalg.svd(rounded[:3, :3])
    np.testing.assert_allclose(R, U @ Vt, atol=1e-15)  # the nearest rotation (Frobenius)
    assert np.abs(rounded[:3, :3] - np.round(T[:3, :3], 4)).max() == 0  # the input is not mutated


def test_look_at_degenerate_up_still_gives_rotation_and_errors():
    T = sim.look_at((0, 0, 1.0), (0, 0, 0), up=(0, 0, 1))
    as_pose(T)
    np.testing.assert_allclose(T[:3, 2], [0, 0, -1], atol=1e-15)
    with pytest.raises(InputError):
        sim.look_at((1, 2, 3), (1, 2, 3))


def test_ring_of_cameras_all_look_at_center_from_radius():
    c = np.array([0.1, -0.2, 0.3])
    poses = sim.ring_of_cameras(7, 0.6, c, elevations_deg=(-30, 30))
    assert poses.shape == (7, 4, 4)
    for k, T in enumerate(poses):
        as_pose(T)
        np.testing.assert_allclose(np.linalg.norm(T[:3, 3] - c), 0.6, rtol=1e-14)
        np.testing.assert_allclose(T[:3, 2], (c - T[:3, 3]) / 0.6, atol=1e-14)
        el = np.degrees(np.arcsin((T[2, 3] - c[2]) / 0.6))
        np.testing.assert_allclose(el, (-30, 30)[k % 2], atol=1e-10)


def test_intrinsics_from_fov_and_validation():
    K = sim.Intrinsics.from_fov(160, 120, 40.0)
    np.testing.assert_allclose(K.fx, 80 / np.tan(np.radians(20)), rtol=1e-14)
    assert (K.cx, K.cy) == (79.5, 59.5)
    assert K.to_dict() == {"width": 160, "height": 120, "fx": K.fx, "fy": K.fy, "cx": 79.5, "cy": 59.5}
    with pytest.raises(InputError):
        sim.Intrinsics(0, 10, 1.0, 1.0, 0.0, 0.0)
    with pytest.raises(InputError):
        sim.Intrinsics(10, 10, -1.0, 1.0, 0.0, 0.0)
    with pytest.raises(InputError):
        sim.Camera(K, np.diag([1.0, 1.0, -1.0, 1.0]))  # a reflection is not a pose


# ---------------------------------------------------------------------------- exact rendering


def test_render_plane_gives_exact_depth_and_footprint():
    K = K_SMALL
    V, F = _plane(z=0.0, size=0.5)
    depth = sim.render_depth(V, F, _overhead_camera(K, 0.7))
    hit = depth > 0
    assert np.all(depth[hit] == 0.7)
    # Which pixels see the 0.5 m square at 0.7 m: those whose ray meets it inside |x|, |y| < 0.25.
    v, u = np.mgrid[0 : K.height, 0 : K.width]
    x, y = (u - K.cx) / K.fx * 0.7, (v - K.cy) / K.fy * 0.7
    inside = (np.abs(x) < 0.25 - 1e-6) & (np.abs(y) < 0.25 - 1e-6)
    outside = (np.abs(x) > 0.25 + 1e-6) | (np.abs(y) > 0.25 + 1e-6)
    assert hit[inside].all() and not hit[outside].any()


def test_render_tilted_plane_matches_analytic_depth():
    # Plane through (0, 0, 0.5) with normal n, seen by a camera at the origin looking along +z.
    n = np.array([0.3, -0.2, 1.0])
    n /= np.linalg.norm(n)
    V, F = shapes.grid_patch(2, 2, size=2.0)
    a = np.cross([0, 0, 1.0], n)
    ang = np.arccos(n[2])
    a /= np.linalg.norm(a)
    Kx = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    R = np.eye(3) + np.sin(ang) * Kx + (1 - np.cos(ang)) * Kx @ Kx
    V = V @ R.T + [0, 0, 0.5]
    K = K_SMALL
    depth = sim.render_depth(V, F, sim.Camera(K, np.eye(4)))
    d = K.pixel_rays()
    expected = (0.5 * n[2]) / (d @ n)  # n . (t d - p0) = 0
    np.testing.assert_allclose(depth.ravel(), expected, rtol=1e-12)


def test_render_sphere_matches_ray_sphere_intersection():
    c, r = np.array([0.02, -0.01, 0.0]), 0.1
    V, F = shapes.icosphere(6, radius=r, center=c)
    K = sim.Intrinsics.from_fov(96, 72, 40.0)
    cam = sim.Camera(K, sim.look_at((0.4, 0.1, 0.15), c))
    depth = sim.render_depth(V, F, cam).ravel()
    o, D = cam.rays()
    # |o + t D - c|^2 = r^2 with D = R (x, y, 1): smaller root is the depth.
    a = np.einsum("ij,ij->i", D, D)
    b = 2 * D @ (o - c)
    disc = b**2 - 4 * a * ((o - c) @ (o - c) - r**2)
    # Rays passing within 0.7 r of the centre (disc = 4 a (r^2 - ray-to-centre distance^2)): away
    # from the silhouette, where the level-6 polyhedron's ~5e-6 m radial sag grows as 1 / cos(incidence).
    clear = disc > 0.5 * 4 * a * r**2
    t = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
    assert clear.sum() > 1000
    assert np.all(depth[clear] > 0)
    assert np.abs(depth[clear] - t[clear]).max() < 1e-5
    # The polyhedron is inscribed: it is never in front of the sphere.
    assert (depth[clear] >= t[clear] - 1e-12).all()
    assert np.all(depth[disc < 0] == 0)


def test_noiseless_points_lie_on_the_surface_in_world_frame():
    V, F = shapes.blob(3)
    cam = sim.Camera(K_SMALL, sim.look_at((0.45, 0.1, 0.2), (0, 0, 0)))
    ps = sim.scan_points(V, F, cam, sigma=0.0, rng=0)
    assert ps.points.shape[0] > 500 and not ps.outlier.any()
    np.testing.assert_allclose(ps.points @ cam.pose[:3, :3].T + cam.pose[:3, 3], ps.points_world, atol=1e-15)
    # On the surface up to Embree's float32 choice of triangle right at an edge (~1e-10 m).
    assert surface_distances(ps.points_world, V, F).max() < 1e-9
    # Sensor-frame points are in front of the sensor and project back to their pixels.
    uv, z = cam.project(ps.points_world)
    assert (z > 0).all()
    np.testing.assert_allclose(uv, ps.pixels, atol=1e-9)


# ---------------------------------------------------------------------------- noise, outliers, dropout


def test_range_noise_statistics_constant_sigma():
    K = sim.Intrinsics.from_fov(200, 200, 60.0)
    V, F = _plane(z=0.0, size=3.0)
    cam = _overhead_camera(K, 0.8)
    sc = sim.scan_depth(V, F, cam, sigma=0.001, rng=12345)
    ok = sc.depth > 0
    assert ok.all()
    dn = np.linalg.norm(K.pixel_rays(), axis=1).reshape(K.height, K.width)
    e = (sc.depth - sc.true_depth) * dn  # error along the ray, in range units
    n = e.size
    assert abs(e.std() / 0.001 - 1) < 0.03
    assert abs(e.mean()) < 4 * 0.001 / np.sqrt(n)
    np.testing.assert_array_equal(sc.sigma, 0.001)
    # Noise moves points along their own ray: back-projected points keep their pixel direction.
    ps = sim.depth_scan_to_points(sc)
    cosang = np.einsum("ij,ij->i", ps.points, K.pixel_rays()) / (
        np.linalg.norm(ps.points, axis=1) * np.linalg.norm(K.pixel_rays(), axis=1))
    assert cosang.min() > 1 - 1e-12


def test_range_and_incidence_sigma_models():
    K = sim.Intrinsics.from_fov(120, 120, 70.0)
    V, F = _plane(z=0.0, size=4.0)
    cam = _overhead_camera(K, 1.5)
    d = K.pixel_rays()
    dn = np.linalg.norm(d, axis=1).reshape(K.height, K.width)
    r = 1.5 * dn  # true range of each pixel
    cos = 1.0 / dn  # plane normal is the optical axis
    sc = sim.scan_depth(V, F, cam, sigma=0.002, sigma_model="range", reference_range=1.0, rng=1)
    np.testing.assert_allclose(sc.sigma, 0.002 * r**2, rtol=1e-12)
    z = (sc.depth - sc.true_depth) * dn / sc.sigma
    assert abs(z.std() - 1) < 0.04
    sc = sim.scan_depth(V, F, cam, sigma=0.002, sigma_model="incidence", rng=1)
    np.testing.assert_allclose(sc.sigma, 0.002 / cos, rtol=1e-12)
    sc = sim.scan_depth(V, F, cam, sigma=0.002, sigma_model="range_incidence", reference_range=2.0, rng=1)
    np.testing.assert_allclose(sc.sigma, 0.002 * (r / 2.0) ** 2 / cos, rtol=1e-12)
    # Grazing incidence is clipped at min_cos.
    sc = sim.scan_depth(V, F, cam, sigma=0.002, sigma_model="incidence", min_cos=0.95, rng=1)
    np.testing.assert_allclose(sc.sigma, 0.002 / np.maximum(cos, 0.95), rtol=1e-12)


def test_ray_outliers_fraction_and_range():
    K = sim.Intrinsics.from_fov(160, 120, 60.0)
    V, F = _plane(z=0.0, size=3.0)
    sc = sim.scan_depth(V, F, _overhead_camera(K, 0.8), sigma=0.0005, outlier_fraction=0.1,
                        outlier_mode="ray", outlier_depth_range=(0.2, 1.5), rng=3)
    n = (sc.depth > 0).sum()
    assert n == K.width * K.height
    frac = sc.outlier.mean()
    assert abs(frac - 0.1) < 4 * np.sqrt(0.1 * 0.9 / n)
    zo = sc.depth[sc.outlier]
    assert zo.min() >= 0.2 and zo.max() <= 1.5
    assert abs(zo.mean() - 0.85) < 0.02  # uniform on [0.2, 1.5]
    inl = ~sc.outlier
    assert np.abs(sc.depth[inl] - sc.true_depth[inl]).max() < 6 * 0.0005


def test_box_outliers_inside_box_and_fraction():
    V, F = shapes.blob(3)
    K = sim.Intrinsics.from_fov(120, 90, 45.0)
    cam = sim.Camera(K, sim.look_at((0.5, 0.0, 0.0), (0, 0, 0)))
    box = np.array([[-0.2, -0.2, -0.2], [0.2, 0.2, 0.2]])
    ps = sim.scan_points(V, F, cam, sigma=0.0, outlier_fraction=0.2, outlier_mode="box", outlier_box=box, rng=5)
    X = ps.points_world[ps.outlier]
    # Pixel quantisation moves a box point sideways by < 1 pixel footprint (~z / f).
    tol = 0.8 / K.fx
    assert (X >= box[0] - tol).all() and (X <= box[1] + tol).all()
    assert abs(ps.outlier.mean() - 0.2) < 0.04
    # The non-outliers are surface points (to the float32 choice of triangle at edges).
    assert surface_distances(ps.points_world[~ps.outlier], V, F).max() < 1e-9


def test_dropout_fraction_and_determinism():
    K = sim.Intrinsics.from_fov(160, 120, 60.0)
    V, F = _plane(z=0.0, size=3.0)
    cam = _overhead_camera(K, 0.8)
    sc = sim.scan_depth(V, F, cam, sigma=0.001, dropout=0.3, rng=9)
    n = K.width * K.height
    assert abs((sc.depth == 0).mean() - 0.3) < 4 * np.sqrt(0.3 * 0.7 / n)
    again = sim.scan_depth(V, F, cam, sigma=0.001, dropout=0.3, rng=9)
    np.testing.assert_array_equal(sc.depth, again.depth)
    other = sim.scan_depth(V, F, cam, sigma=0.001, dropout=0.3, rng=10)
    assert not np.array_equal(sc.depth, other.depth)


def test_occluder_blocks_rays():
    V, F = shapes.icosphere(3, radius=0.1)
    plate = shapes.grid_patch(2, 2, size=0.05, center=(0.0, 0.0, 0.3))
    cam = _overhead_camera(K_SMALL, 0.6)
    free = sim.scan_depth(V, F, cam, sigma=0.0, rng=0)
    sc = sim.scan_depth(V, F, cam, sigma=0.0, occluders=[plate], rng=0)
    shadow = free.hit_object & ~sc.hit_object
    assert shadow.sum() > 20
    assert (sc.depth[shadow] == 0).all()
    np.testing.assert_allclose(sc.true_depth[shadow], 0.3, atol=1e-12)
    np.testing.assert_array_equal(sc.depth[sc.hit_object], free.depth[sc.hit_object])
    seen = sim.scan_depth(V, F, cam, sigma=0.0, occluders=[plate], occluder_returns=True, rng=0)
    np.testing.assert_allclose(seen.depth[shadow], 0.3, atol=1e-12)
    with pytest.raises(InputError):
        sim.scan_depth(V, F, cam, occluders=plate)  # a bare (V, F), not a list of them


def test_scan_rejects_bad_options():
    V, F = shapes.icosphere(1, 0.1)
    cam = _overhead_camera(K_SMALL, 0.5)
    for kw in ({"sigma_model": "quadratic"}, {"outlier_mode": "sky"}, {"outlier_fraction": 1.0},
               {"dropout": -0.1}, {"sigma": -1.0}, {"min_cos": 0.0}):
        with pytest.raises(InputError):
            sim.scan_depth(V, F, cam, **kw)
    with pytest.raises(InputError):
        sim.scan_depth(V, F, np.eye(4))


# ---------------------------------------------------------------------------- sequences and files


def test_static_sequence_all_round_coverage():
    V, F = shapes.blob(3)
    seq = sim.static_sequence(V, F, 8, intrinsics=K_SMALL, sigma=0.0, rng=0)
    assert [fr.time for fr in seq.frames] == list(range(8))
    assert seq.vertices.shape == (8,) + V.shape
    seen = np.concatenate([sim.depth_scan_to_points(fr.scan).points_world for fr in seq.frames])
    # Every direction of the object is seen from some view (all-round).
    dirs = V / np.linalg.norm(V, axis=1, keepdims=True)
    s = seen / np.linalg.norm(seen, axis=1, keepdims=True)
    assert (dirs @ s.T).max(axis=1).min() > np.cos(np.radians(12))


def test_deforming_sequence_times_two_sensors_and_ground_truth():
    V0, F = shapes.blob(3)
    seq = sim.deforming_sequence(V0, F, n_still=3, n_moving=5, intrinsics=K_SMALL, sigma=0.0, rng=0)
    times = [fr.time for fr in seq.frames]
    assert times == [0, 1, 2, 3, 3, 4, 4, 5, 5, 6, 6, 7, 7]
    np.testing.assert_array_equal(seq.times, np.arange(8.0))
    np.testing.assert_array_equal(seq.ground_truth(0.0), V0)
    np.testing.assert_array_equal(seq.ground_truth(3.0), V0)  # bump not risen yet
    np.testing.assert_array_equal(seq.ground_truth(7.0), V0)  # and sunk back
    # Mid-path: risen (the level-3 vertices are ~17 mm apart, so the peak falls between them).
    assert 0.004 < np.linalg.norm(seq.ground_truth(5.0) - V0, axis=1).max() <= 0.008
    # Each moving frame is an exact scan of the ground truth at its own time.
    for fr in seq.frames[3:]:
        ps = sim.depth_scan_to_points(fr.scan)
        assert surface_distances(ps.points_world, seq.ground_truth(fr.time), F).max() < 1e-9
    # Two distinct fixed sensors.
    assert not np.allclose(seq.frames[3].camera.pose, seq.frames[4].camera.pose)
    np.testing.assert_array_equal(seq.frames[3].camera.pose, seq.frames[5].camera.pose)


def test_write_sequence_points_roundtrip(tmp_path):
    V, F = shapes.blob(3)
    seq = sim.static_sequence(V, F, 3, intrinsics=K_SMALL, sigma=0.001, rng=0)
    frames = list(seq.frames) + [sim.Frame(3.0, seq.frames[0].camera, None)]
    path = sim.write_sequence(tmp_path / "seq", frames, kind="points", ground_truth=seq)
    m = json.loads(path.read_text())
    assert m["sensor"] == {"sigma": 0.001}
    assert len(m["frames"]) == 4 and m["frames"][3]["points"] is None
    for fr, e in zip(seq.frames, m["frames"]):
        P = np.load(tmp_path / "seq" / e["points"])
        np.testing.assert_array_equal(P, sim.depth_scan_to_points(fr.scan).points)
        np.testing.assert_array_equal(np.array(e["pose"]), fr.camera.pose)
        assert e["time"] == fr.time and e["sigma"] == 0.001
    gt = json.loads((tmp_path / "seq" / "ground_truth.json").read_text())
    assert [g["time"] for g in gt["meshes"]] == [0.0, 1.0, 2.0]
    assert {g["mesh"] for g in gt["meshes"]} == {"ground_truth/mesh_000.ply"}  # static: one file
    assert not list((tmp_path / "seq").glob("*.tmp"))
    assert not (tmp_path / "seq" / "simulation.json").exists()


def test_written_manifest_loads_with_surfkf_io(tmp_path):
    io = pytest.importorskip("surfkf.io")
    V, F = shapes.blob(3)
    seq = sim.static_sequence(V, F, 2, intrinsics=K_SMALL, sigma=0.001, sigma_model="range", rng=0)
    frames = list(seq.frames) + [sim.Frame(2.0, seq.frames[0].camera, None)]
    for kind, tol in (("points", 0.0), ("depth", 0.6e-4)):
        path = sim.write_sequence(tmp_path / kind, frames, kind=kind, depth_scale=10000.0)
        loaded = io.load_sequence(path)
        assert len(loaded) == 3 and loaded[2].is_empty
        for fr, lf in zip(seq.frames, loaded):
            ps = sim.depth_scan_to_points(fr.scan)
            np.testing.assert_allclose(lf.load(), ps.points_world, atol=tol + 1e-15)
            assert lf.time == fr.time and lf.sigma == 0.001
        side = json.loads((tmp_path / kind / "simulation.json").read_text())
        sig = np.load(tmp_path / kind / side["frames"][0]["sigma_per_point"])
        ref = sim.depth_scan_to_points(seq.frames[0].scan).sigma if kind == "points" else seq.frames[0].scan.sigma
        np.testing.assert_array_equal(sig, ref)
        assert side["frames"][2]["sigma_per_point"] is None


def test_write_sequence_depth_png_roundtrip(tmp_path):
    V, F = shapes.blob(3)
    seq = sim.static_sequence(V, F, 2, intrinsics=K_SMALL, sigma=0.001, rng=0)
    path = sim.write_sequence(tmp_path, seq.frames, kind="depth", depth_scale=10000.0)
    m = json.loads(path.read_text())
    for fr, e in zip(seq.frames, m["frames"]):
        q = np.array(Image.open(tmp_path / e["depth"]))
        assert q.dtype == np.uint16 and q.shape == (K_SMALL.height, K_SMALL.width)
        np.testing.assert_allclose(q / e["depth_scale"], fr.scan.depth, atol=0.5 / 10000 + 1e-12)
        assert e["intrinsics"] == K_SMALL.to_dict()
    with pytest.raises(InputError):  # 0.5 m does not fit 16 bits at 1e6 units per metre
        sim.write_sequence(tmp_path / "x", seq.frames, kind="depth", depth_scale=1e6)


def test_write_ply_preserves_vertex_order(tmp_path):
    import trimesh

    V, F = shapes.blob(2, rng=3)
    sim.write_ply(tmp_path / "b.ply", V, F)
    m = trimesh.load(tmp_path / "b.ply", process=False)
    np.testing.assert_array_equal(np.asarray(m.vertices), V)
    np.testing.assert_array_equal(np.asarray(m.faces), F)


def test_bundled_example_is_current_and_small(tmp_path):
    import importlib.util
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    spec = importlib.util.spec_from_file_location("make_sample_data", root / "scripts" / "make_sample_data.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    if not (root / "meshes" / "example" / "manifest.json").exists():
        pytest.skip("meshes/example not generated")
    names = [p.relative_to(tmp_path) for p in mod.write_all(tmp_path)]
    stale = mod._same_tree(root / "meshes", tmp_path, names)
    assert not stale, f"run scripts/make_sample_data.py: {stale}"
    assert sum((root / "meshes" / n).stat().st_size for n in names) < 1.5e6
