"""Reconstruction metrics: exact distances, known offsets, sampling uniformity, closedness, regions."""

import numpy as np
import pytest

from surfkf import metrics as M
from surfkf import shapes
from surfkf import simulate as sim
from surfkf.errors import InputError


def _slow_distance_to_mesh(p, V, F):
    """Reference: per triangle, the plane distance if the projection is inside, else the nearest edge."""
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    h = np.einsum("ij,ij->i", p - a, n)
    q = p - h[:, None] * n
    # Inside test by same-side signs of the sub-triangle normals.
    inside = np.ones(F.shape[0], dtype=bool)
    for x, y in ((a, b), (b, c), (c, a)):
        inside &= np.einsum("ij,ij->i", np.cross(y - x, q - x), n) >= 0
    best = np.where(inside, np.abs(h), np.inf)
    for x, y in ((a, b), (b, c), (c, a)):
        s = np.clip(np.einsum("ij,ij->i", p - x, y - x) / np.einsum("ij,ij->i", y - x, y - x), 0, 1)
        best = np.minimum(best, np.linalg.norm(p - (x + s[:, None] * (y - x)), axis=1))
    return best.min()


def test_surface_distances_match_slow_reference():
    rng = np.random.default_rng(0)
    V, F = shapes.blob(2, radius=0.1, rng=4)
    # Random points plus near-surface ones (just off vertices, on face centroids).
    P = np.concatenate([rng.uniform(-0.2, 0.2, size=(300, 3)), V[:50] * 1.001, V[F[:50]].mean(axis=1)])
    fast = M.surface_distances(P, V, F)
    slow = np.array([_slow_distance_to_mesh(p, V, F) for p in P])
    np.testing.assert_allclose(fast, slow, rtol=1e-12, atol=1e-15)
    assert fast.dtype == np.float64


def test_surface_distance_single_triangle_regions():
    V = np.array([[0.0, 0, 0], [1.0, 0, 0], [0.0, 1, 0]])
    F = np.array([[0, 1, 2]])
    P = np.array([
        [0.2, 0.2, 0.3],     # above the interior: height
        [-1.0, -1.0, 0.0],   # vertex region of A
        [2.0, -0.5, 0.0],    # vertex region of B
        [0.5, -2.0, 1.0],    # edge AB
        [1.0, 1.0, 0.0],     # edge BC
    ])
    expected = [0.3, np.sqrt(2), np.sqrt(1.25), np.sqrt(5), np.sqrt(0.5)]
    np.testing.assert_allclose(M.surface_distances(P, V, F), expected, rtol=1e-14)
    cp = M.closest_points(P, V, F)
    np.testing.assert_allclose(cp.points[0], [0.2, 0.2, 0.0], atol=1e-16)
    np.testing.assert_allclose(cp.points[4], [0.5, 0.5, 0.0], atol=1e-16)


def test_identical_meshes_give_zero_chamfer_and_full_fscore():
    V, F = shapes.blob(3)
    r = M.compare_meshes(V, F, V, F, n_samples=20_000)
    assert r["chamfer"] < 1e-15 and r["hausdorff"] < 1e-14
    assert r["fscore"] == [1.0, 1.0, 1.0] and r["precision"] == [1.0, 1.0, 1.0]
    assert r["n_accuracy"] == r["n_completeness"] == 20_000


def test_offset_sphere_gives_offset_distance_and_step_fscore():
    r0, d = 0.1, 0.001
    V, F = shapes.icosphere(4, radius=r0)
    V2, F2 = shapes.icosphere(4, radius=r0 + d)
    res = M.compare_meshes(V2, F2, V, F, n_samples=20_000, thresholds=(0.5 * d, 0.9 * d, 1.1 * d, 2 * d))
    # Concentric similar polyhedra: face planes are d * cos(face angular radius) >= 0.998 d apart.
    for key in ("accuracy", "completeness", "chamfer", "accuracy_median", "completeness_p90"):
        assert 0.995 * d < res[key] <= d * (1 + 1e-9), key
    assert res["fscore"] == [0.0, 0.0, 1.0, 1.0]
    assert res["precision"] == res["recall"] == [0.0, 0.0, 1.0, 1.0]


def test_compare_meshes_is_deterministic_and_asymmetric():
    V, F = shapes.icosphere(3, radius=0.1)
    Fh = F[(V[F][:, :, 2] > -1e-9).all(axis=1)]  # only the upper hemisphere's faces
    a = M.compare_meshes(V, Fh, V, F, n_samples=10_000, rng=3)
    b = M.compare_meshes(V, Fh, V, F, n_samples=10_000, rng=3)
    assert a == b
    # Half a sphere is perfectly accurate but only about half complete.
    assert a["accuracy"] < 1e-15 and a["precision"] == [1.0, 1.0, 1.0]
    assert 0.45 < a["recall"][-1] < 0.6 and a["completeness"] > 0.02


def test_points_to_mesh_accuracy_and_completeness():
    V, F = shapes.icosphere(3, radius=0.1)
    P = M.sample_surface(V, F, 50_000, rng=1).points
    r = M.compare_points_to_mesh(P, V, F, n_samples=5_000, rng=2)
    assert r["accuracy"] < 1e-15
    # Completeness of a uniform cloud of density lam per m^2 is its mean nearest-neighbour
    # distance, 1 / (2 sqrt(lam)) for a Poisson process (~0.8 mm here).
    area = 0.5 * np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1).sum()
    np.testing.assert_allclose(r["completeness"], 0.5 / np.sqrt(50_000 / area), rtol=0.05)
    shifted = P * (1.002 / 1.0)
    r2 = M.compare_points_to_mesh(shifted, V, F, n_samples=5_000, rng=2)
    assert 0.99 * 2e-4 < r2["accuracy"] <= 2e-4 * (1 + 1e-9)


def test_sample_surface_is_area_uniform():
    # Two triangles with areas 1/2 and 3/2.
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [3, 0, 0], [3, 1, 0], [6, 0, 0.0]])
    F = np.array([[0, 1, 2], [3, 5, 4]])
    n = 40_000
    s = M.sample_surface(V, F, n, rng=11)
    counts = np.bincount(s.faces, minlength=2)
    expected = n * np.array([0.25, 0.75])
    chi2 = ((counts - expected) ** 2 / expected).sum()
    assert chi2 < 10.8  # 1 degree of freedom, p = 0.001
    # Uniform inside a triangle: in the right triangle x + y <= 1, E[x] = 1/3, E[x^2] = 1/6.
    p0 = s.points[s.faces == 0]
    assert (p0[:, 0] >= 0).all() and (p0[:, 1] >= 0).all() and (p0.sum(axis=1) <= 1 + 1e-12).all()
    np.testing.assert_allclose(p0[:, 0].mean(), 1 / 3, atol=4 * np.sqrt(1 / 18) / np.sqrt(p0.shape[0]))
    np.testing.assert_allclose((p0[:, 0] ** 2).mean(), 1 / 6, atol=0.01)
    again = M.sample_surface(V, F, n, rng=11)
    np.testing.assert_array_equal(s.points, again.points)


def test_closedness_and_boundary_edges():
    V, F = shapes.icosphere(2)
    assert M.is_closed(F) and M.boundary_edge_count(F) == 0
    assert not M.is_closed(F[1:]) and M.boundary_edge_count(F[1:]) == 3
    assert not M.is_closed(np.concatenate([F, F[:1]]))  # an edge in three faces
    _, Fg = shapes.grid_patch(5, 4)
    assert M.boundary_edge_count(Fg) == 2 * 4 + 2 * 3
    assert not M.is_closed(np.zeros((0, 3), dtype=np.int64))


def test_signed_distances_closed_and_open():
    V, F = shapes.icosphere(4, radius=0.1)
    P = np.array([[0, 0, 0.05], [0.2, 0, 0], [0, -0.09, 0], [0, 0.0, -0.13]])
    s = M.signed_distances(P, V, F)
    assert (np.sign(s) == [-1, 1, -1, 1]).all()
    np.testing.assert_allclose(np.abs(s), M.surface_distances(P, V, F), rtol=0, atol=0)
    Vg, Fg = shapes.grid_patch(3, 3, size=1.0)
    s = M.signed_distances([[0.1, 0.1, 0.2], [0.1, -0.2, -0.3]], Vg, Fg)
    np.testing.assert_allclose(s, [0.2, -0.3], rtol=1e-14)


def test_seen_region_mask_and_restricted_comparison():
    V, F = shapes.icosphere(3, radius=0.1)
    K = sim.Intrinsics.from_fov(120, 120, 40.0)
    cam = sim.Camera(K, sim.look_at((0.5, 0, 0), (0, 0, 0)))
    seen = M.seen_region_mask(V, F, [cam])
    cen = V[F].mean(axis=1)
    # Visible cap from 0.5 m: x > r^2 / 0.5 = 0.02; faces near the limb are grazed by few rays.
    assert seen[cen[:, 0] > 0.05].all() and not seen[cen[:, 0] < 0.015].any()
    grown = M.seen_region_mask(V, F, cam, rings=1)
    assert grown.sum() > seen.sum() and (grown | ~seen).all() and grown[cen[:, 0] > 0.03].all()
    # A reconstruction that is wrong only on the far side (x < 0) is perfect on the seen region.
    Vr = V.copy()
    Vr[V[:, 0] < -0.05] *= 1.01
    full = M.compare_meshes(Vr, F, V, F, n_samples=20_000)
    part = M.compare_meshes(Vr, F, V, F, n_samples=20_000, gt_face_mask=seen)
    assert full["chamfer"] > 1e-4 and part["chamfer"] < 1e-12
    assert part["fscore"] == [1.0, 1.0, 1.0]
    assert part["n_accuracy"] < 20_000


def test_deforming_region_chamfer():
    # The rest shape compared with the truth at mid-bump: error only where the bump moved.
    V0, F = shapes.blob(4)
    bump = shapes.TravellingBump()
    Vt = shapes.deforming_blob(V0, F, 0.5, bump)
    moving = shapes.moving_region_mask(V0, F, bump)
    still = M.compare_meshes(V0, F, Vt, F, n_samples=20_000, gt_face_mask=~moving)
    move = M.compare_meshes(V0, F, Vt, F, n_samples=20_000, gt_face_mask=moving)
    # Outside the region the truth moved by < 1e-4 m (the mask's threshold).
    assert still["completeness_p90"] < 1e-4 and still["chamfer"] < 1e-4
    assert move["chamfer"] > 5e-4 and move["hausdorff"] > 0.007


def test_metrics_reject_bad_input():
    V, F = shapes.icosphere(1)
    with pytest.raises(InputError):
        M.compare_meshes(V, F, V, F, thresholds=(0.0,))
    with pytest.raises(InputError):
        M.compare_meshes(V, F, V, F, gt_face_mask=np.zeros(F.shape[0], dtype=bool))
    with pytest.raises(InputError):
        M.compare_meshes(V, F, V, F, gt_face_mask=np.ones(3, dtype=bool))
    with pytest.raises(InputError):
        M.surface_distances(np.zeros((2, 2)), V, F)
    with pytest.raises(InputError):
        M.sample_surface(V, F, -1)
    with pytest.raises(InputError):
        M.compare_meshes(V, np.zeros((0, 3), dtype=np.int64), V, F)
