"""Procedural ground-truth shapes: exact counts, geometry, orientation, determinism, the bump."""

import numpy as np
import pytest

from surfkf import shapes
from surfkf.errors import InputError
from surfkf.metrics import boundary_edge_count, is_closed


def _signed_volume(V, F):
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    return np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0


def _face_normals(V, F):
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    return n / np.linalg.norm(n, axis=1, keepdims=True)


@pytest.mark.parametrize("k", [0, 1, 2, 3])
def test_icosphere_counts_radius_euler_closed(k):
    V, F = shapes.icosphere(k, radius=0.3, center=(1.0, -2.0, 0.5))
    assert V.shape == (10 * 4**k + 2, 3) and V.dtype == np.float64
    assert F.shape == (20 * 4**k, 3) and F.dtype == np.int64
    np.testing.assert_allclose(np.linalg.norm(V - [1.0, -2.0, 0.5], axis=1), 0.3, rtol=1e-14)
    n_edges = 3 * F.shape[0] // 2
    assert V.shape[0] - n_edges + F.shape[0] == 2  # Euler characteristic of the sphere
    assert is_closed(F) and boundary_edge_count(F) == 0
    # Every vertex used: no isolated midpoints.
    assert np.unique(F).size == V.shape[0]


def test_icosphere_outward_orientation_and_volume_converges():
    errs = []
    for k in range(5):
        V, F = shapes.icosphere(k)
        # Outward: each face normal points away from the centre.
        assert (np.einsum("ij,ij->i", _face_normals(V, F), V[F].mean(axis=1)) > 0).all()
        errs.append(4 / 3 * np.pi - _signed_volume(V, F))
    errs = np.array(errs)
    assert (errs > 0).all()  # inscribed polyhedra
    # Second-order convergence in the edge length h ~ 2^-k: the error ratio tends to 4.
    ratios = errs[:-1] / errs[1:]
    assert 3.8 < ratios[-1] < 4.2


def test_icosphere_is_nested_and_deterministic():
    V2, F2 = shapes.icosphere(2)
    V3, F3 = shapes.icosphere(3)
    np.testing.assert_array_equal(V3[: V2.shape[0]], V2)
    V3b, F3b = shapes.icosphere(3)
    np.testing.assert_array_equal(V3, V3b)
    np.testing.assert_array_equal(F3, F3b)


def test_icosphere_rejects_bad_level():
    with pytest.raises(InputError):
        shapes.icosphere(-1)
    with pytest.raises(InputError):
        shapes.icosphere(2.5)
    with pytest.raises(InputError):
        shapes.icosphere(2, radius=0.0)


def test_blob_is_star_shaped_closed_and_about_25cm():
    V, F = shapes.blob(4)
    assert is_closed(F)
    extent = V.max(axis=0) - V.min(axis=0)
    assert (extent > 0.18).all() and (extent < 0.34).all()
    rho = np.linalg.norm(V, axis=1)
    assert rho.min() >= 0.125 * 0.75 - 1e-12 and rho.max() <= 0.125 * 1.25 + 1e-12
    # Radial function: vertex distances are exactly blob_radius of their directions.
    np.testing.assert_allclose(rho, shapes.blob_radius(V), rtol=1e-13)
    # Star-shaped and outward: no face turns its back to the centre.
    assert (np.einsum("ij,ij->i", _face_normals(V, F), V[F].mean(axis=1)) > 0).all()
    assert _signed_volume(V, F) > 0


def test_blob_deterministic_per_seed_and_same_surface_at_every_level():
    V1, _ = shapes.blob(3, rng=7)
    V2, _ = shapes.blob(3, rng=7)
    V3, _ = shapes.blob(3, rng=8)
    np.testing.assert_array_equal(V1, V2)
    assert np.abs(V1 - V3).max() > 1e-3
    # Nested icosphere vertices: the coarse blob's vertices are the fine blob's first vertices.
    V4, _ = shapes.blob(4, rng=7)
    np.testing.assert_allclose(V4[: V1.shape[0]], V1, atol=1e-15)


def test_blob_fixed_coefficients_and_amplitude():
    c = np.zeros(12)
    c[2] = 1.0  # the zonal 3 z^2 - 1 term
    V, _ = shapes.blob(3, radius=0.1, amplitude=0.2, coefficients=c)
    rho = np.linalg.norm(V, axis=1)
    # 3z^2 - 1 peaks at the poles (|value| 2 there, 1 on the equator): r(pole) = 0.1 * 1.2.
    z = V[:, 2] / rho
    np.testing.assert_allclose(rho, 0.1 * (1 + 0.2 * (3 * z**2 - 1) / 2), rtol=1e-13)
    V0, _ = shapes.blob(2, radius=0.1, amplitude=0.0)
    np.testing.assert_allclose(np.linalg.norm(V0, axis=1), 0.1, rtol=1e-14)
    with pytest.raises(InputError):
        shapes.blob(2, amplitude=1.0)
    with pytest.raises(InputError):
        shapes.blob(2, coefficients=np.ones(5))


def test_grid_patch_layout_area_normals_boundary():
    V, F = shapes.grid_patch(4, 3, size=(0.3, 0.2), center=(0, 0, 0.5))
    assert V.shape == (12, 3) and F.shape == (2 * 3 * 2, 3)
    np.testing.assert_allclose(V[1] - V[0], [0.1, 0, 0], atol=1e-15)  # x fastest
    np.testing.assert_allclose(V[4] - V[0], [0, 0.1, 0], atol=1e-15)
    np.testing.assert_array_equal(V[:, 2], 0.5)
    area = 0.5 * np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)
    np.testing.assert_allclose(area.sum(), 0.06, rtol=1e-13)
    np.testing.assert_allclose(_face_normals(V, F), np.tile([0, 0, 1.0], (F.shape[0], 1)), atol=1e-15)
    assert boundary_edge_count(F) == 2 * 3 + 2 * 2
    assert not is_closed(F)
    with pytest.raises(InputError):
        shapes.grid_patch(1, 3)


def test_bump_keeps_indices_is_local_and_returns_to_rest():
    V0, F = shapes.blob(4)
    bump = shapes.TravellingBump(height=0.008, width=0.025, t_start=2.0, t_end=6.0)
    for t in (-1.0, 2.0, 6.0, 9.0):  # before, at the ends, after: exactly the rest shape
        np.testing.assert_array_equal(shapes.deforming_blob(V0, F, t, bump), V0)
    Vt = shapes.deforming_blob(V0, F, 4.0, bump)
    assert Vt.shape == V0.shape
    d = Vt - V0
    dn = np.linalg.norm(d, axis=1)
    assert 0.95 * 0.008 < dn.max() <= 0.008 + 1e-15  # full height at mid-time, near a vertex
    # Along the outward normal (rising): radial component positive where it moves.
    moved = dn > 1e-6
    assert (np.einsum("ij,ij->i", d[moved], V0[moved]) > 0).all()
    # Local: more than 4 widths from the centre the displacement is < 1e-3 of the height.
    c = bump.direction_at(4.0) * np.linalg.norm(V0, axis=1)[:, None]
    far = np.linalg.norm(V0 - c, axis=1) > 4 * 0.025
    assert dn[far].max() < 1e-3 * 0.008


def test_bump_travels_from_start_to_end():
    V0, F = shapes.blob(4)
    bump = shapes.TravellingBump(start=(1, 0, 0), end=(0, 1, 0), t_start=0.0, t_end=1.0)
    peaks = []
    for t in (0.25, 0.5, 0.75):
        dn = np.linalg.norm(shapes.bump_displacement(V0, F, t, bump), axis=1)
        u = V0[np.argmax(dn)] / np.linalg.norm(V0[np.argmax(dn)])
        peaks.append(np.degrees(np.arctan2(u[1], u[0])))
        np.testing.assert_allclose(bump.height_at(t), 0.008 * np.sin(np.pi * t) ** 2)
    # Azimuth of the peak goes 22.5 -> 45 -> 67.5 degrees (to within the mesh's vertex spacing).
    np.testing.assert_allclose(peaks, [22.5, 45.0, 67.5], atol=4.0)
    seq = shapes.bump_sequence(V0, F, [0.0, 0.5, 1.0], bump)
    assert seq.shape == (3,) + V0.shape
    np.testing.assert_array_equal(seq[0], V0)
    np.testing.assert_array_equal(seq[2], V0)


def test_moving_region_mask_covers_path_only():
    V0, F = shapes.blob(3)
    bump = shapes.TravellingBump(start=(1, 0, 0), end=(0, 1, 0))
    m = shapes.moving_region_mask(V0, F, bump, threshold=1e-4)
    cen = V0[F].mean(axis=1)
    assert m[np.argmax(cen[:, 0])] and m[np.argmax(cen[:, 1])]  # path ends
    assert not m[np.argmin(cen[:, 0])] and not m[np.argmax(cen[:, 2])]  # far side, pole
    assert 0.02 < m.mean() < 0.4


def test_bump_rejects_bad_parameters():
    with pytest.raises(InputError):
        shapes.TravellingBump(start=(1, 0, 0), end=(-1, 0, 0))
    with pytest.raises(InputError):
        shapes.TravellingBump(t_start=1.0, t_end=1.0)
    with pytest.raises(InputError):
        shapes.TravellingBump(width=0.0)
