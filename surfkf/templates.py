"""Templates: the initial surface an estimator deforms, sized and placed from the data.

* ``sphere``: an icosphere around the data (closed objects seen from all round);
* ``implicit``: the level set of a volumetric membrane fit to oriented points
  (:mod:`surfkf.implicit`): closed, with the object's topology and rough shape (ears,
  concavities) -- needs normals oriented toward the sensors;
* ``plane``: a triangulated grid patch on the data's best-fit plane (one-sided data);
* a mesh file or ``(V, F)``: used as given (vertex order kept);
* ``auto``: ``implicit`` (``sphere`` without normals) when the data surround their centroid,
  else ``plane``.

Resolution follows the data density unless set: about one vertex per ``points_per_vertex`` data
points, clamped to a sensible range.
"""

from __future__ import annotations

import numpy as np

from .errors import InputError
from .shapes import grid_patch, icosphere
from .surface import TriMesh
from .validate import as_points, as_sigma

__all__ = ["make_template", "sphere_template", "plane_template", "implicit_surface_template", "implicit_or_sphere", "template_kind", "icosphere",
           "surrounds"]

#: Default data points per template vertex when the resolution follows the data.
POINTS_PER_VERTEX = 8.0
#: ... for :func:`surfkf.fit.fit_surface`, whose default smoothing length stays that of the
#: POINTS_PER_VERTEX mesh (:func:`surfkf.prior.default_smoothing`): the smoothing length, not the
#: vertex spacing, sets its accuracy (measured: half the vertices, the same surfaces to within
#: 3 %; a third, chamfer 0.039 -> 0.041 mm on 151k points of the peanut at 0.75x the time,
#: docs/benchmarks.md).
FIT_POINTS_PER_VERTEX = 24.0
#: Points the command line's fit template is built from, per template vertex (at most): 12 per
#: cell of its grid where the count sets the grid, three times the fewest the grid allows
#: (:func:`surfkf.implicit.implicit_template`).
#: Measured against all the points (16 per vertex): the same fitted surfaces within 0.003 mm on
#: the benchmark objects, 0.15-0.2 s less on the synthetic scans (docs/benchmarks.md); at the
#: fit's 24 points per vertex (a third of the points) against 12 (half), with the incidence
#: weights clipped at 0.3: chamfer 0.0396 / 0.0395 mm on the 147k-point torus, 0.0394 / 0.0394 on
#: the 151k-point peanut, 0.12 s less.
TEMPLATE_POINTS_PER_VERTEX = 8.0
#: ... but never fewer than this many: a coarse template's grid is set by its fewest cells
#: (:data:`surfkf.implicit.MIN_CELLS`), not by the count, and still needs its samples per cell.
TEMPLATE_MIN_POINTS = 20_000


def surrounds(points, origins=None, *, bins: int = 12, coverage: float = 0.6) -> bool:
    """Whether the data surround their centroid (seen from all round).

    The directions from the centroid to the points (or to the sensor origins when given) are
    binned on the sphere; the data surround the object when at least ``coverage`` of the
    equal-area bins are occupied (a one-sided scan covers at most about half).
    """
    P = as_points(points, allow_empty=False)
    c = np.median(P, axis=0)
    if origins is not None:
        O = np.asarray(origins, float).reshape(-1, 3)
        # Origins inside the data (scan-frame origins, e.g. Stanford .conf poses) say nothing
        # about where the sensor was: judge from the points then.
        # (99th percentile: a few gross outliers far out must not hide real sensors)
        reach = float(np.percentile(np.linalg.norm(P - c, axis=1), 99))
        if len(O) < 3 or np.linalg.norm(O - c, axis=1).min() <= reach:
            origins = None
    D = (np.asarray(origins, float) if origins is not None else P) - c
    D = D[np.linalg.norm(D, axis=1) > 0]
    if D.shape[0] < (3 if origins is not None else 4):  # three sensors around can surround
        return False
    D /= np.linalg.norm(D, axis=1, keepdims=True)
    # Equal-area bins: uniform in z = cos(theta) and in azimuth.
    zi = np.clip(((D[:, 2] + 1) / 2 * bins).astype(int), 0, bins - 1)
    ai = np.clip(((np.arctan2(D[:, 1], D[:, 0]) + np.pi) / (2 * np.pi) * 2 * bins).astype(int), 0, 2 * bins - 1)
    occupied = np.unique(zi * 2 * bins + ai).size
    if origins is not None and len(origins) >= 3:
        # Few sensor origins cannot fill many bins: ask for spread instead (resultant length).
        return float(np.linalg.norm(D.mean(axis=0))) < 0.5
    return occupied >= coverage * 2 * bins * bins


def _target_vertices(n_points: int, resolution, points_per_vertex: float = POINTS_PER_VERTEX) -> int:
    if resolution is None:
        return int(np.clip(n_points / float(points_per_vertex), 642, 163842))
    r = float(resolution)
    if r <= 0:
        raise InputError(f"resolution: expected a positive vertex count or spacing, got {resolution}")
    return -1 if r < 1.0 else int(r)  # r < 1 means a spacing in metres; handled by the caller


def _robust_extent(P: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre and radius of the bulk of the points, ignoring gross outliers.

    Centre: midpoint of the 1st-99th percentile box; radius: the farthest point among those
    within ``median + 5 MAD`` of the centre (gross outliers along sensor rays lie far outside).
    """
    lo, hi = np.percentile(P, [1, 99], axis=0)
    c = 0.5 * (lo + hi)
    d = np.linalg.norm(P - c, axis=1)
    med = np.median(d)
    mad = np.median(np.abs(d - med))
    keep = d <= med + 5.0 * 1.4826 * mad + 1e-12
    return c, float(d[keep].max()) if keep.any() else float(d.max())


def sphere_template(points, resolution=None) -> TriMesh:
    """An icosphere enclosing the bulk of the data (see :func:`_robust_extent`), radius x 1.05.

    ``resolution``: target vertex count (>= 1) or target edge length in metres (< 1).
    """
    P = as_points(points, allow_empty=False)
    c, r = _robust_extent(P)
    radius = 1.05 * r
    if radius <= 0:
        raise InputError("points: all points coincide; cannot size a template")
    target = _target_vertices(P.shape[0], resolution)
    if target < 0:  # a spacing: an icosphere level-k edge is about 1.1 * R / 2**k
        k = int(np.round(np.log2(max(1.1 * radius / float(resolution), 1.0))))
    else:
        # Nearest level in log scale (levels are 4x apart), not the next one up.
        k = int(np.round(np.log((max(target, 12) - 2) / 10.0) / np.log(4.0)))
    V, F = icosphere(int(np.clip(k, 1, 8)), radius, c)
    return TriMesh(V, F)


def plane_template(points, resolution=None, margin: float = 0.05) -> TriMesh:
    """A grid patch on the best-fit plane of the data, covering them with ``margin`` on each side.

    The patch's normal points towards +z of the principal frame; use it for one-sided data.
    """
    P = as_points(points, allow_empty=False)
    c = P.mean(axis=0)
    _, _, Vt = np.linalg.svd(P - c, full_matrices=False)
    u, v = Vt[0], Vt[1]
    q = (P - c) @ np.column_stack([u, v])
    lo, hi = q.min(axis=0), q.max(axis=0)
    ext = hi - lo
    if ext.min() <= 0:
        raise InputError("points: the data are collinear; cannot place a plane template")
    lo -= margin * ext
    ext = ext * (1 + 2 * margin)
    target = _target_vertices(P.shape[0], resolution)
    if target < 0:
        h = float(resolution)
    else:
        h = float(np.sqrt(ext[0] * ext[1] / max(target, 4)))
    nx = max(int(np.ceil(ext[0] / h)) + 1, 2)
    ny = max(int(np.ceil(ext[1] / h)) + 1, 2)
    # A flat patch in the (u, v) frame of the plane; its normal u x v is the plane's normal.
    Q, F = grid_patch(nx, ny, size=(ext[0], ext[1]), center=(lo[0] + ext[0] / 2, lo[1] + ext[1] / 2, 0.0))
    V = c + Q[:, :1] * u + Q[:, 1:2] * v
    return TriMesh(V, F)


def implicit_surface_template(points, normals, resolution=None, *, sigma=None, areas=None, cells=None) -> TriMesh:
    """The closed level-set template of :mod:`surfkf.implicit` through oriented points.

    Parameters
    ----------
    points : (n, 3) float64
    normals : (n, 3) float64
        Unit normals oriented outward (toward the sensors).
    resolution : int or float, optional
        Target vertex count (>= 1) or target edge length in metres (< 1); default: the data
        density (:data:`POINTS_PER_VERTEX`).
    sigma : float or (n,) float64, optional
        The points' noise (metres; its median is used): bounds the weight of the springs that
        hold the level set to the points (:func:`surfkf.implicit.indicator_field`).
    areas : (n,) float64, optional
        Surface area per point (:func:`surfkf.implicit.point_areas`, e.g. from
        :func:`surfkf.implicit.dense_samples`); default: measured here.
    cells : int, optional
        Fewest grid cells across the data (:func:`surfkf.implicit.implicit_template`; default
        :data:`surfkf.implicit.MIN_CELLS`).
    """
    from .implicit import implicit_template

    P = as_points(points, allow_empty=False)
    target = _target_vertices(P.shape[0], resolution)
    s = _noise_level(sigma, P.shape[0])
    extra = {} if cells is None else {"cells": int(cells)}
    if target < 0:
        return implicit_template(P, normals, edge_length=float(resolution), sigma=s, areas=areas, **extra)
    return implicit_template(P, normals, target, sigma=s, areas=areas, **extra)


def _noise_level(sigma, n: int):
    """One noise level (the median) of a scalar or per-point ``sigma``; ``None`` stays ``None``."""
    if sigma is None:
        return None
    return float(np.median(as_sigma(sigma, n)))


def implicit_or_sphere(requested, points, normals, *, resolution=None, origins=None, sigma=None, areas=None,
                       cells=None):
    """The implicit template, or -- when ``requested`` is ``'auto'`` -- a sphere if it fails.

    The implicit template fails when its level set is not closed (it ran into the grid's border:
    the normals could not be oriented consistently, e.g. unknown sensors or too little of the
    object seen) or cannot be built at all.

    Parameters
    ----------
    requested : {'auto', 'implicit'}
        What the user asked for; with ``'implicit'`` a failure raises.
    points : (n, 3) float64
    normals : (n, 3) float64
        Oriented outward (toward the sensors).
    resolution, origins, sigma
        As in :func:`make_template`.
    areas, cells : optional
        As in :func:`implicit_surface_template`.

    Returns
    -------
    kind : {'implicit', 'sphere'}
    template : TriMesh
    problem : str or None
        Why the implicit template was given up (for a warning), else None.

    Raises
    ------
    InputError
        ``requested == 'implicit'`` and the template failed.
    """
    from .metrics import is_closed

    try:
        T = implicit_surface_template(points, normals, resolution, sigma=sigma, areas=areas, cells=cells)
        problem = None if is_closed(T.F) else "it is not closed"
    except InputError as e:
        if requested != "auto":
            raise
        problem = str(e)
    if problem is None:
        return "implicit", T, None
    if requested != "auto":
        raise InputError(f"template 'implicit': {problem} (normals could not be oriented consistently); "
                         "try --template sphere or give sensor poses")
    return "sphere", sphere_template(points, resolution), problem


def template_kind(kind, points, origins=None, have_normals: bool = False):
    """What ``'auto'`` becomes for these data: ``'implicit'`` (``'sphere'`` without normals) for
    all-round data, else ``'plane'``; any other ``kind`` is returned as given."""
    if isinstance(kind, str) and kind == "auto":
        return ("implicit" if have_normals else "sphere") if surrounds(points, origins) else "plane"
    return kind


def make_template(kind, points, *, resolution=None, origins=None, normals=None, sigma=None) -> TriMesh:
    """Template by name (``'auto'``, ``'implicit'``, ``'sphere'``, ``'plane'``), a mesh path, or ``(V, F)``.

    ``normals : (n, 3) float64`` (oriented toward the sensors) are needed by ``'implicit'``; with
    ``'auto'`` they select ``'implicit'`` over ``'sphere'`` for all-round data.  ``sigma`` (the
    points' noise, scalar or per point) is used by ``'implicit'``
    (:func:`implicit_surface_template`).
    """
    if isinstance(kind, TriMesh):
        return kind
    if isinstance(kind, tuple) and len(kind) == 2:
        return TriMesh(*kind)
    kind = template_kind(kind, points, origins, normals is not None)
    if kind == "implicit":
        if normals is None:
            raise InputError("template 'implicit' needs normals oriented toward the sensors")
        return implicit_surface_template(points, normals, resolution, sigma=sigma)
    if kind == "sphere":
        return sphere_template(points, resolution)
    if kind == "plane":
        return plane_template(points, resolution)
    if isinstance(kind, str) or hasattr(kind, "__fspath__"):
        from .io import read_mesh

        V, F = read_mesh(kind)
        return TriMesh(V, F)
    raise InputError(f"template: expected 'auto', 'implicit', 'sphere', 'plane', a mesh path or (V, F), got {kind!r}")
