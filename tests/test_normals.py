"""Normals of range data: plane fits and their orientation toward the sensors."""

import numpy as np
import pytest

from surfkf.errors import InputError
from surfkf.io.manifest import Frame
from surfkf.normals import estimate_normals, orient_toward, oriented_normals, scan_normals


def _frame(origin, parallel=False):
    pose = np.eye(4)
    pose[:3, 3] = origin
    return Frame(0, 0.0, pose, 0.001, "points", None, parallel_view=parallel)


def _sphere(n, rng, R=0.1):
    X = rng.normal(size=(n, 3))
    X /= np.linalg.norm(X, axis=1, keepdims=True)
    return R * X, X


def test_plane_normals_and_orientation():
    rng = np.random.default_rng(0)
    P = np.column_stack([rng.uniform(size=500), rng.uniform(size=500), 0.3 + 1e-4 * rng.normal(size=500)])
    N = estimate_normals(P)
    assert np.all(np.abs(N[:, 2]) > 0.99)
    up = orient_toward(N, [0, 0, 1])
    assert np.all(up[:, 2] > 0.99) and np.all(orient_toward(N, [0, 0, -1])[:, 2] < -0.99)
    with pytest.raises(InputError, match="neighbours"):
        estimate_normals(P, k=2)


def test_sphere_normals_toward_outside_sensors_are_outward():
    rng = np.random.default_rng(1)
    P, X = _sphere(4000, rng)
    sensors = 3.0 * X  # each point seen from outside, along its radius
    N = oriented_normals(P, sensors - P)
    assert np.median(np.einsum("ij,ij->i", N, X)) > 0.99 and np.all(np.einsum("ij,ij->i", N, X) > 0)


def test_scan_normals_with_and_without_known_sensors():
    rng = np.random.default_rng(2)
    P, X = _sphere(6000, rng)
    front, back = X[:, 0] > 0.15, X[:, 0] < -0.15  # what sensors at x = +-1 see of a 0.1 m sphere
    scans = [(P[front], _frame([1.0, 0, 0])), (P[back], _frame([-1.0, 0, 0]))]
    N = scan_normals(scans)
    assert all(np.all(np.einsum("ij,ij->i", n, X[m]) > 0) for n, m in zip(N, (front, back)))
    # parallel view: every point's sensor direction is the pose's +z
    cap = P[X[:, 2] > 0.3]
    assert np.all(scan_normals([(cap, _frame([0, 0, 0], parallel=True))])[0][:, 2] > 0)
    # a scan frame whose +z points down: the assumed view makes the normals inward overall,
    # so they are flipped to the outward majority
    fr = Frame(0, 0.0, np.diag([1.0, -1.0, -1.0, 1.0]), 0.001, "points", None, parallel_view=True)
    assert np.all(scan_normals([(cap, fr)])[0][:, 2] > 0)
    # a sensor origin inside the data (world-frame points, identity pose): tangent-plane
    # propagation, made outward -- still outward on a sphere
    N = scan_normals([(P, _frame([0.0, 0, 0]))])[0]
    assert np.mean(np.einsum("ij,ij->i", N, X) > 0) > 0.99
    # a bare world-frame file: identity pose, no sensor -- even with the origin outside the data
    bare = _frame([0.0, 0, 0])
    bare = Frame(0, 0.0, bare.pose, 0.001, "points", None, sensor_known=False)
    Ps = P * (1 + 1e-4 * rng.normal(size=(P.shape[0], 1))) + [0.0, 0.5, 0.0]  # real data are not cospherical
    N = scan_normals([(Ps, bare)])[0]
    assert np.mean(np.einsum("ij,ij->i", N, X) > 0) > 0.99
    assert scan_normals([]) == []


def test_sensors_known_ignores_outliers_reaching_toward_the_sensors():
    from surfkf.normals import sensor_directions, sensors_known

    rng = np.random.default_rng(4)
    P, X = _sphere(6000, rng)
    front, back = X[:, 0] > 0.15, X[:, 0] < -0.15
    o1, o2 = np.array([1.0, 0, 0]), np.array([-1.0, 0, 0])
    # 0.5 % gross outliers along the first sensor's rays, some of them beyond that sensor
    Q = P[front]
    out = Q[:30] + rng.uniform(0.0, 1.5, (30, 1)) * (o1 - Q[:30]) / np.linalg.norm(o1 - Q[:30], axis=1, keepdims=True)
    scans = [(np.vstack([Q, out]), _frame(o1)), (P[back], _frame(o2))]
    assert sensors_known(scans) == [True, True]  # the full bounding box would contain sensor 1
    U = sensor_directions(scans)
    assert U.shape == (sum(s[0].shape[0] for s in scans), 3)
    assert np.allclose(U[0], (o1 - scans[0][0][0]) / np.linalg.norm(o1 - scans[0][0][0]))
    # world-frame points with an identity pose, or a parallel view: no sensor positions, no rays
    assert sensors_known([(P, _frame([0.0, 0, 0]))]) == [False]
    assert sensor_directions([(P, _frame([0.0, 0, 0], parallel=True))]) is None
    # mixed: the scan without a sensor position gets zero rows (no ray), the other its rays
    U = sensor_directions([scans[0], (P[back], _frame([0.0, 0, 0]))])
    n0 = scans[0][0].shape[0]
    assert np.allclose(np.linalg.norm(U[:n0], axis=1), 1.0) and not U[n0:].any()
