"""Procedural ground-truth meshes: icospheres, smooth blobs, flat patches and a travelling bump.

Every shape is a pair ``V : (n, 3) float64``, ``F : (m, 3) int64`` with counter-clockwise faces seen
from outside (outward normals), built without any download and deterministic in its vertex order:
a vertex index is a state index elsewhere in surfkf, so the deforming shapes keep ``F`` and the
vertex order of their rest shape at every time.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import InputError
from .validate import as_faces, as_points, as_positive, as_rng, as_vertices

__all__ = [
    "icosphere",
    "blob",
    "blob_radius",
    "grid_patch",
    "TravellingBump",
    "bump_displacement",
    "deforming_blob",
    "bump_sequence",
    "moving_region_mask",
]

_PHI = (1.0 + 5.0**0.5) / 2.0
_ICOSAHEDRON_V = np.array(
    [
        [-1, _PHI, 0], [1, _PHI, 0], [-1, -_PHI, 0], [1, -_PHI, 0],
        [0, -1, _PHI], [0, 1, _PHI], [0, -1, -_PHI], [0, 1, -_PHI],
        [_PHI, 0, -1], [_PHI, 0, 1], [-_PHI, 0, -1], [-_PHI, 0, 1],
    ],
    dtype=np.float64,
)
_ICOSAHEDRON_F = np.array(
    [
        [0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11],
        [1, 5, 9], [5, 11, 4], [11, 10, 2], [10, 7, 6], [7, 1, 8],
        [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9],
        [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1],
    ],
    dtype=np.int64,
)


def _as_level(subdivisions) -> int:
    if isinstance(subdivisions, bool) or not isinstance(subdivisions, (int, np.integer)):
        raise InputError(f"subdivisions: expected an int, got {type(subdivisions).__name__}")
    k = int(subdivisions)
    if not 0 <= k <= 8:
        raise InputError(f"subdivisions: expected 0..8 (level 8 already has 655362 vertices), got {k}")
    return k


def _as_center(center) -> np.ndarray:
    c = np.array(center, dtype=np.float64, copy=True)
    if c.ndim == 0:
        c = np.full(3, float(c))
    return as_points(c.reshape(1, -1), "center")[0]


def _unit_icosphere(k: int) -> tuple[np.ndarray, np.ndarray]:
    V = _ICOSAHEDRON_V / np.linalg.norm(_ICOSAHEDRON_V, axis=1, keepdims=True)
    F = _ICOSAHEDRON_F.copy()
    for _ in range(k):
        # One midpoint per undirected edge; np.unique orders edges lexicographically, which fixes
        # the new vertex numbering independently of hashing or insertion order.
        e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
        edges, inv = np.unique(np.sort(e, axis=1), axis=0, return_inverse=True)
        inv = inv.reshape(3, -1).T + V.shape[0]  # (m, 3): midpoint ids of edges ab, bc, ca
        mid = V[edges[:, 0]] + V[edges[:, 1]]
        V = np.concatenate([V, mid / np.linalg.norm(mid, axis=1, keepdims=True)])
        a, b, c = F.T
        ab, bc, ca = inv.T
        F = np.concatenate(
            [np.stack(t, axis=1) for t in ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))]
        )
    return V, F


def icosphere(subdivisions: int = 3, radius: float = 1.0, center=0.0) -> tuple[np.ndarray, np.ndarray]:
    """Geodesic sphere by repeated 1-to-4 midpoint subdivision of the icosahedron.

    Parameters
    ----------
    subdivisions : int
        Subdivision level ``k`` in ``0..8``; the mesh has ``10 * 4**k + 2`` vertices and
        ``20 * 4**k`` faces.
    radius : float
        Sphere radius in metres; every vertex lies exactly (to rounding) on the sphere.
    center : float or (3,) array_like
        Sphere centre.

    Returns
    -------
    V : (10 * 4**k + 2, 3) float64
        Vertices.  The first ``10 * 4**(k-1) + 2`` are those of level ``k - 1`` (nested hierarchy),
        the new midpoints follow in lexicographic order of their edge's vertex pair.
    F : (20 * 4**k, 3) int64
        Outward-oriented (counter-clockwise seen from outside) triangles.
    """
    k = _as_level(subdivisions)
    r = as_positive(radius, "radius")
    c = _as_center(center)
    V, F = _unit_icosphere(k)
    return V * r + c, F


# Real spherical harmonics of degree 2 and 3 as (unnormalised) harmonic polynomials of the unit
# direction (x, y, z): smooth, zero-mean over the sphere, and free of the degree-1 terms that would
# only translate the object.
def _harmonics(U: np.ndarray) -> np.ndarray:
    x, y, z = U.T
    return np.stack(
        [
            x * y, y * z, 3 * z**2 - 1, x * z, x**2 - y**2,
            y * (3 * x**2 - y**2), x * y * z, y * (5 * z**2 - 1), z * (5 * z**2 - 3),
            x * (5 * z**2 - 1), z * (x**2 - y**2), x * (x**2 - 3 * y**2),
        ],
        axis=1,
    )


_N_HARMONICS = 12
_HARMONIC_DEGREE = np.array([2] * 5 + [3] * 7, dtype=np.float64)
# Directions on which the radial function is normalised: fixed, so the same seed gives the same
# continuous surface at every subdivision level.
_REFERENCE_DIRECTIONS = _unit_icosphere(4)[0]


def _blob_coefficients(amplitude: float, rng, coefficients) -> np.ndarray:
    if coefficients is None:
        # Coefficient variance falling with degree keeps the object potato-like rather than knobbly.
        c = as_rng(rng).standard_normal(_N_HARMONICS) / _HARMONIC_DEGREE
    else:
        c = np.array(coefficients, dtype=np.float64, copy=True)
        if c.shape != (_N_HARMONICS,) or not np.isfinite(c).all():
            raise InputError(f"coefficients: expected {_N_HARMONICS} finite values, got shape {c.shape}")
    peak = np.abs(_harmonics(_REFERENCE_DIRECTIONS) @ c).max()
    if peak == 0:
        return c
    return c * (amplitude / peak)


def blob_radius(directions, radius: float = 0.125, *, amplitude: float = 0.25, rng=0,
                coefficients=None) -> np.ndarray:
    """Radial function ``r(u)`` of :func:`blob` at unit directions ``u``.

    Parameters
    ----------
    directions : (n, 3) array_like
        Directions; normalised internally.
    radius, amplitude, rng, coefficients
        As in :func:`blob`.

    Returns
    -------
    r : (n,) float64
        ``radius * (1 + sum_k c_k Y_k(u))`` with ``max |sum_k c_k Y_k| = amplitude`` over a fixed
        set of 2562 reference directions.
    """
    U = as_points(directions, "directions")
    n = np.linalg.norm(U, axis=1, keepdims=True)
    if (n == 0).any():
        raise InputError("directions: contains a zero vector")
    r = as_positive(radius, "radius")
    a = as_positive(amplitude, "amplitude", allow_zero=True)
    if a >= 1:
        raise InputError(f"amplitude: expected < 1 so the radius stays positive, got {a}")
    c = _blob_coefficients(a, rng, coefficients)
    return r * (1.0 + _harmonics(U / n) @ c)


def blob(subdivisions: int = 4, radius: float = 0.125, *, amplitude: float = 0.25, rng=0,
         coefficients=None, center=0.0) -> tuple[np.ndarray, np.ndarray]:
    """A smooth closed star-shaped object: an icosphere displaced radially by low-order harmonics.

    Parameters
    ----------
    subdivisions : int
        Icosphere level of the triangulation (4 gives 2562 vertices, ~8 mm edges at the default size).
    radius : float
        Mean radius in metres; the default object is about 0.25 m across.
    amplitude : float
        Largest relative radial deviation, ``0 <= amplitude < 1``; ``max |r(u) / radius - 1|``.
    rng : numpy.random.Generator, int or None
        Draws the 12 harmonic coefficients (degrees 2 and 3).  The default seed 0 gives the
        project's standard blob.  Ignored when ``coefficients`` is given.
    coefficients : (12,) array_like, optional
        Fixed harmonic coefficients (rescaled to ``amplitude``).
    center : float or (3,) array_like
        Object centre.

    Returns
    -------
    V : (n, 3) float64
        Vertices, in the vertex order of :func:`icosphere`.
    F : (m, 3) int64
        Outward-oriented triangles, identical to the icosphere's.
    """
    k = _as_level(subdivisions)
    c = _as_center(center)
    U, F = _unit_icosphere(k)
    r = blob_radius(U, radius, amplitude=amplitude, rng=rng, coefficients=coefficients)
    return U * r[:, None] + c, F


def grid_patch(nx: int = 21, ny: int = 21, size=0.2, center=0.0) -> tuple[np.ndarray, np.ndarray]:
    """Flat triangulated rectangle in the plane ``z = center_z`` with normals along +z.

    Parameters
    ----------
    nx, ny : int
        Vertices along x and along y (at least 2 each).
    size : float or (2,) array_like
        Side lengths ``(sx, sy)`` in metres.
    center : float or (3,) array_like
        Centre of the patch.

    Returns
    -------
    V : (nx * ny, 3) float64
        Row-major grid: vertex ``j * nx + i`` is at ``x_i, y_j`` (x varies fastest).
    F : (2 * (nx - 1) * (ny - 1), 3) int64
        Two counter-clockwise (seen from +z) triangles per cell.
    """
    for name, v in (("nx", nx), ("ny", ny)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 2:
            raise InputError(f"{name}: expected an int >= 2, got {v!r}")
    s = np.array(size, dtype=np.float64, copy=True)
    s = np.full(2, float(s)) if s.ndim == 0 else s
    if s.shape != (2,) or not np.isfinite(s).all() or (s <= 0).any():
        raise InputError(f"size: expected a positive scalar or two positive values, got {size!r}")
    c = _as_center(center)
    x = np.linspace(-s[0] / 2, s[0] / 2, int(nx))
    y = np.linspace(-s[1] / 2, s[1] / 2, int(ny))
    X, Y = np.meshgrid(x, y)  # (ny, nx): row j, column i
    V = np.column_stack([X.ravel(), Y.ravel(), np.zeros(X.size)]) + c
    i, j = np.meshgrid(np.arange(nx - 1), np.arange(ny - 1))
    v00 = (j * nx + i).ravel()
    v10, v01, v11 = v00 + 1, v00 + nx, v00 + nx + 1
    F = np.concatenate([np.stack([v00, v10, v11], 1), np.stack([v00, v11, v01], 1)]).astype(np.int64)
    return V, F


def _vertex_normals(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    # Area-weighted: the face cross products have length 2 * area.
    fn = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    N = np.zeros_like(V)
    for k in range(3):
        np.add.at(N, F[:, k], fn)
    n = np.linalg.norm(N, axis=1, keepdims=True)
    return N / np.where(n > 0, n, 1.0)


def _unit(v, name: str) -> np.ndarray:
    a = as_points(np.reshape(np.array(v, dtype=np.float64), (1, -1)), name)[0]
    n = np.linalg.norm(a)
    if n == 0:
        raise InputError(f"{name}: expected a non-zero direction")
    return a / n


@dataclass(frozen=True)
class TravellingBump:
    """A Gaussian bump that travels over a surface while it rises and sinks back.

    Over ``t_start <= t <= t_end`` the bump centre moves at constant angular speed along the great
    circle from direction ``start`` to direction ``end`` (seen from ``center``), and its height is
    ``height * sin(pi * s)**2`` with ``s = (t - t_start) / (t_end - t_start)``: zero, with zero
    rate, at both ends, so the surface is exactly its rest shape for ``t <= t_start`` and
    ``t >= t_end``.  A vertex ``v`` at distance ``rho = |v - center|`` moves along its rest-shape
    normal by ``h(t) * exp(-rho**2 |u_v - d(t)|**2 / (2 width**2))`` with ``u_v`` its unit
    direction; ``rho |u_v - d(t)|`` is the chord to the bump centre at the vertex's own radius,
    close to the distance along the surface for a star-shaped object.

    Attributes
    ----------
    start, end : (3,) tuple of float
        Directions of the bump centre at ``t_start`` and ``t_end`` (not opposite).
    center : (3,) tuple of float
        Object centre the directions refer to.
    height : float
        Peak outward displacement in metres (negative for a dent).
    width : float
        Gaussian standard deviation along the surface in metres.
    t_start, t_end : float
        Time window of the motion.
    """

    start: tuple = (1.0, 0.0, 0.3)
    end: tuple = (0.0, 1.0, 0.3)
    center: tuple = (0.0, 0.0, 0.0)
    height: float = 0.008
    width: float = 0.025
    t_start: float = 0.0
    t_end: float = 1.0

    def __post_init__(self):
        a, b = _unit(self.start, "start"), _unit(self.end, "end")
        if a @ b < -1 + 1e-9:
            raise InputError("TravellingBump: start and end are opposite; the great circle is undefined")
        _as_center(self.center)
        if not np.isfinite(self.height):
            raise InputError(f"height: expected a finite number, got {self.height!r}")
        as_positive(self.width, "width")
        if not (np.isfinite(self.t_start) and np.isfinite(self.t_end) and self.t_end > self.t_start):
            raise InputError(f"TravellingBump: need finite t_start < t_end, got {self.t_start}, {self.t_end}")

    def phase(self, t: float) -> float:
        """Fraction ``s`` in ``[0, 1]`` of the path travelled at time ``t``."""
        return float(np.clip((float(t) - self.t_start) / (self.t_end - self.t_start), 0.0, 1.0))

    def height_at(self, t: float) -> float:
        """Bump height in metres at time ``t`` (exactly 0 outside the open window)."""
        s = self.phase(t)
        if s <= 0.0 or s >= 1.0:
            return 0.0
        return float(self.height * np.sin(np.pi * s) ** 2)

    def direction_at(self, t: float) -> np.ndarray:
        """Unit direction ``(3,) float64`` of the bump centre at time ``t`` (slerp)."""
        a, b = _unit(self.start, "start"), _unit(self.end, "end")
        s = self.phase(t)
        omega = np.arccos(np.clip(a @ b, -1.0, 1.0))
        if omega < 1e-12:
            return a
        d = (np.sin((1 - s) * omega) * a + np.sin(s * omega) * b) / np.sin(omega)
        return d / np.linalg.norm(d)


def bump_displacement(V0, F, t: float, bump: TravellingBump | None = None) -> np.ndarray:
    """Displacement ``(n, 3) float64`` of each rest-shape vertex by ``bump`` at time ``t``.

    Parameters
    ----------
    V0 : (n, 3) array_like
        Rest-shape vertices.
    F : (m, 3) array_like
        Triangles (outward oriented); used for the area-weighted vertex normals.
    t : float
        Time.
    bump : TravellingBump, optional
        Defaults to ``TravellingBump()``.
    """
    V0 = as_vertices(V0, "V0")
    F = as_faces(F, V0.shape[0])
    bump = TravellingBump() if bump is None else bump
    h = bump.height_at(t)
    if h == 0.0:
        return np.zeros_like(V0)
    c = _as_center(bump.center)
    R = V0 - c
    rho = np.linalg.norm(R, axis=1)
    U = R / np.where(rho > 0, rho, 1.0)[:, None]
    chord2 = rho**2 * np.sum((U - bump.direction_at(t)) ** 2, axis=1)
    w = np.exp(-chord2 / (2.0 * bump.width**2))
    return (h * w)[:, None] * _vertex_normals(V0, F)


def deforming_blob(V0, F, t: float, bump: TravellingBump | None = None) -> np.ndarray:
    """Vertices ``(n, 3) float64`` of the deforming object at time ``t``, same order as ``V0``.

    ``V(t) = V0 + bump_displacement(V0, F, t, bump)``; equals ``V0`` exactly when the bump is
    flat (before ``bump.t_start`` and after ``bump.t_end``).  The faces stay ``F``.
    """
    V0 = as_vertices(V0, "V0")
    return V0 + bump_displacement(V0, F, t, bump)


def bump_sequence(V0, F, times, bump: TravellingBump | None = None) -> np.ndarray:
    """Ground-truth vertices ``(len(times), n, 3) float64`` of :func:`deforming_blob` at ``times``."""
    V0 = as_vertices(V0, "V0")
    F = as_faces(F, V0.shape[0])
    ts = np.atleast_1d(np.array(times, dtype=np.float64))
    if ts.ndim != 1 or not np.isfinite(ts).all():
        raise InputError(f"times: expected a finite 1-D sequence, got shape {ts.shape}")
    return np.stack([deforming_blob(V0, F, t, bump) for t in ts]) if ts.size else np.zeros((0,) + V0.shape)


def moving_region_mask(V0, F, bump: TravellingBump | None = None, times=None, *,
                       threshold: float = 1e-4) -> np.ndarray:
    """Faces ``(m,) bool`` that move by more than ``threshold`` metres at some time.

    Parameters
    ----------
    V0, F : array_like
        Rest shape.
    bump : TravellingBump, optional
        Defaults to ``TravellingBump()``.
    times : array_like, optional
        Times to consider; by default 201 instants spanning ``[bump.t_start, bump.t_end]``.
    threshold : float
        Displacement (metres) a face vertex must exceed.
    """
    V0 = as_vertices(V0, "V0")
    F = as_faces(F, V0.shape[0])
    bump = TravellingBump() if bump is None else bump
    thr = as_positive(threshold, "threshold")
    ts = np.linspace(bump.t_start, bump.t_end, 201) if times is None else np.atleast_1d(times)
    moved = np.zeros(V0.shape[0], dtype=bool)
    for t in ts:
        moved |= np.linalg.norm(bump_displacement(V0, F, float(t), bump), axis=1) > thr
    return moved[F].any(axis=1)
