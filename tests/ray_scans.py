"""Test data: along-ray range noise on a sphere seen all round (shared by the fit and fuse tests)."""

import numpy as np


def ray_scans(R=0.05, sigma=4e-3, per_view=10000, seed=0, incidence=False):
    """Along-ray noise on a sphere seen by 6 sensors all round: points, directions toward them.

    ``incidence``: the noise grows as ``sigma / cos(theta)`` at incidence ``theta`` (constant
    along the normal) instead of being ``sigma`` along every ray."""
    rng = np.random.default_rng(seed)
    sensors = 0.4 * np.vstack([np.eye(3), -np.eye(3)])
    P, U = [], []
    for o in sensors:
        d = rng.standard_normal((4 * per_view, 3))
        x = R * d / np.linalg.norm(d, axis=1, keepdims=True)
        u = o - x
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        seen = np.flatnonzero(np.einsum("ij,ij->i", x, u) > 0.1 * R)[:per_view]  # facing the sensor
        x, u = x[seen], u[seen]
        s = sigma / np.einsum("ij,ij->i", x / R, u)[:, None] if incidence else sigma
        P.append(x - s * rng.standard_normal((x.shape[0], 1)) * u)
        U.append(u)
    return np.vstack(P), np.vstack(U)
