"""Reconstruction quality against ground truth: the definitions every surfkf benchmark uses.

Distances are point-to-surface: Embree (``open3d.t.geometry.RaycastingScene``, float32) finds the
closest triangle, then the distance to that triangle is recomputed in float64 (Ericson's closest
point on a triangle), so points lying on the surface measure ~1e-16 m rather than float32's ~1e-8 m.

Definitions (``S_rec``, ``S_gt``: area-uniform samples of the reconstructed and true surfaces)::

    accuracy      = mean_{x in S_rec} d(x, GT)          (how close what was built is to the truth)
    completeness  = mean_{y in S_gt}  d(y, REC)         (how well the truth is covered)
    chamfer       = (accuracy + completeness) / 2       (metres, the mean of the two directions)
    precision(t)  = fraction of S_rec with d(x, GT)  < t
    recall(t)     = fraction of S_gt  with d(y, REC) < t
    fscore(t)     = 2 P R / (P + R)                     (0 when P + R = 0)

``precision``/``recall``/``fscore`` follow Knapitsch et al., "Tanks and Temples" (SIGGRAPH 2017),
with point-to-surface instead of point-to-point distances.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .errors import InputError
from .validate import as_faces, as_points, as_rng, as_vertices

__all__ = [
    "ClosestPoints",
    "SurfaceSample",
    "closest_points",
    "surface_distances",
    "signed_distances",
    "sample_surface",
    "compare_meshes",
    "compare_points_to_mesh",
    "distance_summary",
    "boundary_edge_count",
    "is_closed",
    "seen_region_mask",
    "grow_face_mask",
]

DEFAULT_THRESHOLDS = (0.5e-3, 1e-3, 2e-3)


class ClosestPoints(NamedTuple):
    """Closest surface points: ``points (n, 3) float64``, ``faces (n,) int64``, ``distances (n,) float64``."""

    points: np.ndarray
    faces: np.ndarray
    distances: np.ndarray


class SurfaceSample(NamedTuple):
    """Surface samples: ``points (n, 3) float64`` and the face ``faces (n,) int64`` each lies on."""

    points: np.ndarray
    faces: np.ndarray


def _mesh(V, F, name: str = "") -> tuple[np.ndarray, np.ndarray]:
    V = as_vertices(V, f"V{name}")
    F = as_faces(F, V.shape[0], f"F{name}")
    if F.shape[0] == 0:
        raise InputError(f"F{name}: expected at least one triangle, got none")
    return V, F


def _closest_on_triangles(P, A, B, C):
    """Closest point of each triangle ``(A, B, C)[i]`` to ``P[i]``, float64 (Ericson 5.1.5).

    Returns the points ``(k, 3)`` and whether each lies strictly inside its triangle ``(k,) bool``.
    """
    dot = lambda x, y: np.einsum("ij,ij->i", x, y)  # noqa: E731
    ab, ac, ap = B - A, C - A, P - A
    d1, d2 = dot(ab, ap), dot(ac, ap)
    bp = P - B
    d3, d4 = dot(ab, bp), dot(ac, bp)
    cp = P - C
    d5, d6 = dot(ab, cp), dot(ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    interior = np.ones(P.shape[0], dtype=bool)
    with np.errstate(divide="ignore", invalid="ignore"):
        den = va + vb + vc
        R = A + ab * (vb / den)[:, None] + ac * (vc / den)[:, None]
        # Later assignments win, reproducing the early-return order A, B, AB, C, AC, BC, interior.
        regions = [
            ((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0),
             lambda: B + (C - B) * ((d4 - d3) / ((d4 - d3) + (d5 - d6)))[:, None]),
            ((vb <= 0) & (d2 >= 0) & (d6 <= 0), lambda: A + ac * (d2 / (d2 - d6))[:, None]),
            ((d6 >= 0) & (d5 <= d6), lambda: C),
            ((vc <= 0) & (d1 >= 0) & (d3 <= 0), lambda: A + ab * (d1 / (d1 - d3))[:, None]),
            ((d3 >= 0) & (d4 <= d3), lambda: B),
            ((d1 <= 0) & (d2 <= 0), lambda: A),
        ]
        for m, point in regions:
            R = np.where(m[:, None], point(), R)
            interior &= ~m
    bad = ~np.isfinite(R).all(axis=1)
    if bad.any():  # degenerate (zero-area) triangles: nearest of the three edges
        cands = [_closest_on_segments(P[bad], X[bad], Y[bad]) for X, Y in ((A, B), (B, C), (C, A))]
        d = np.stack([np.linalg.norm(P[bad] - c, axis=1) for c in cands])
        R[bad] = np.stack(cands)[np.argmin(d, axis=0), np.arange(int(bad.sum()))]
        interior[bad] = False
    return R, interior


def _closest_on_segments(P, A, B):
    AB = B - A
    L2 = np.einsum("ij,ij->i", AB, AB)
    s = np.einsum("ij,ij->i", P - A, AB) / np.where(L2 > 0, L2, 1.0)
    return A + AB * np.clip(s, 0.0, 1.0)[:, None]


def _scene(V, F):
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(V.astype(np.float32)), o3d.core.Tensor(F.astype(np.uint32)))
    return scene


def closest_points(points, V, F) -> ClosestPoints:
    """Closest point on the mesh ``(V, F)`` of every query point.

    Parameters
    ----------
    points : (n, 3) array_like
    V : (nv, 3) array_like
    F : (m, 3) array_like

    Returns
    -------
    ClosestPoints
        ``points`` and ``distances`` recomputed in float64 on the closest triangle ``faces``
        reported by Embree.
    """
    P = as_points(points)
    V, F = _mesh(V, F)
    if P.shape[0] == 0:
        return ClosestPoints(np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0))
    import open3d as o3d

    ans = _scene(V, F).compute_closest_points(o3d.core.Tensor(P.astype(np.float32)))
    face = ans["primitive_ids"].numpy().astype(np.int64)
    T = F[face]
    Q, interior = _closest_on_triangles(P, V[T[:, 0]], V[T[:, 1]], V[T[:, 2]])
    # Float32 cannot separate the triangles around an edge or vertex closer than ~1e-8 m, so where
    # the closest point is on the boundary of the reported face, try every face around its vertices.
    edge = np.flatnonzero(~interior)
    if edge.size:
        Q[edge], face[edge] = _best_among_neighbours(P[edge], V, F, face[edge])
    return ClosestPoints(Q, face, np.linalg.norm(P - Q, axis=1))


def _best_among_neighbours(P, V, F, face):
    """Closest point over the faces sharing a vertex with ``face[i]``, float64."""
    order = np.argsort(F.ravel(), kind="stable")
    vf = order // 3  # faces sorted by vertex
    start = np.searchsorted(F.ravel()[order], np.arange(V.shape[0] + 1))
    verts = F[face]  # (k, 3)
    lo, n = start[verts], start[verts + 1] - start[verts]
    total = n.sum(axis=1)
    q = np.repeat(np.arange(P.shape[0]), total)
    # Flat candidate list: for query i, the incident faces of each of its three vertices.
    lo_f, n_f = lo.ravel(), n.ravel()
    offs = np.repeat(lo_f - np.concatenate([[0], np.cumsum(n_f)[:-1]]), n_f)
    cand = vf[np.arange(n_f.sum()) + offs]
    T = F[cand]
    R, _ = _closest_on_triangles(P[q], V[T[:, 0]], V[T[:, 1]], V[T[:, 2]])
    d = np.linalg.norm(P[q] - R, axis=1)
    best = np.lexsort((d, q))
    first = best[np.concatenate([[0], np.cumsum(total)[:-1]])]
    return R[first], cand[first]


def surface_distances(points, V, F) -> np.ndarray:
    """Unsigned distance ``(n,) float64`` from each point to the mesh ``(V, F)`` (metres)."""
    return closest_points(points, V, F).distances


def signed_distances(points, V, F) -> np.ndarray:
    """Signed distance ``(n,) float64``: negative inside / behind the surface, positive outside.

    For a closed mesh (:func:`is_closed`) the sign is inside/outside by ray parity (Embree
    occupancy, 3 rays per point).  For an open mesh it is the side of the closest triangle's
    plane, positive on its normal side (counter-clockwise orientation); in concave regions where
    the closest point is on an edge this can be ambiguous.
    """
    P = as_points(points)
    V, F = _mesh(V, F)
    cp = closest_points(P, V, F)
    if P.shape[0] == 0:
        return cp.distances
    if is_closed(F):
        import open3d as o3d

        inside = _scene(V, F).compute_occupancy(o3d.core.Tensor(P.astype(np.float32)), nsamples=3).numpy() > 0.5
        sign = np.where(inside, -1.0, 1.0)
    else:
        T = F[cp.faces]
        n = np.cross(V[T[:, 1]] - V[T[:, 0]], V[T[:, 2]] - V[T[:, 0]])
        sign = np.where(np.einsum("ij,ij->i", P - cp.points, n) < 0, -1.0, 1.0)
    return sign * cp.distances


def _face_areas(V, F):
    return 0.5 * np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)


def sample_surface(V, F, n: int, rng=0) -> SurfaceSample:
    """``n`` points drawn uniformly by area on the mesh ``(V, F)``.

    Faces are drawn with probability proportional to their area, then a point uniformly inside
    the face (square-root barycentric map).  Deterministic for a given ``rng`` seed.

    Parameters
    ----------
    V : (nv, 3) array_like
    F : (m, 3) array_like
    n : int
        Number of samples (``>= 0``).
    rng : numpy.random.Generator, int or None

    Returns
    -------
    SurfaceSample
    """
    V, F = _mesh(V, F)
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
        raise InputError(f"n: expected a non-negative int, got {n!r}")
    rng = as_rng(rng)
    area = _face_areas(V, F)
    total = area.sum()
    if not total > 0:
        raise InputError("F: the mesh has zero area")
    face = rng.choice(F.shape[0], size=int(n), p=area / total)
    r1, r2 = rng.random(int(n)), rng.random(int(n))
    s = np.sqrt(r1)
    T = F[face]
    P = (1 - s)[:, None] * V[T[:, 0]] + (s * (1 - r2))[:, None] * V[T[:, 1]] + (s * r2)[:, None] * V[T[:, 2]]
    return SurfaceSample(P, face.astype(np.int64))


def _thresholds(thresholds) -> np.ndarray:
    t = np.atleast_1d(np.array(thresholds, dtype=np.float64))
    if t.ndim != 1 or not np.isfinite(t).all() or (t <= 0).any():
        raise InputError(f"thresholds: expected positive finite distances, got {thresholds!r}")
    return t


def distance_summary(d_accuracy, d_completeness, thresholds=DEFAULT_THRESHOLDS) -> dict:
    """The metric dictionary from the two distance samples (see the module docstring).

    Parameters
    ----------
    d_accuracy : (k,) array_like
        Distances from reconstruction samples to the ground truth.
    d_completeness : (l,) array_like
        Distances from ground-truth samples to the reconstruction.
    thresholds : sequence of float
        Distances (metres) for precision / recall / F-score.

    Returns
    -------
    dict
        ``accuracy``, ``completeness``, ``chamfer``, ``accuracy_median``, ``accuracy_p90``,
        ``completeness_median``, ``completeness_p90``, ``hausdorff`` (max of both directions),
        ``thresholds``, ``precision``, ``recall``, ``fscore`` (lists aligned with ``thresholds``),
        ``n_accuracy``, ``n_completeness``; plain Python floats (JSON-ready).  An empty sample gives
        NaN statistics and precision (recall) 0.
    """
    a = np.asarray(d_accuracy, dtype=np.float64).ravel()
    c = np.asarray(d_completeness, dtype=np.float64).ravel()
    t = _thresholds(thresholds)
    stat = lambda x, f: float(f(x)) if x.size else float("nan")  # noqa: E731
    P = np.array([(a < ti).mean() if a.size else 0.0 for ti in t])
    R = np.array([(c < ti).mean() if c.size else 0.0 for ti in t])
    with np.errstate(invalid="ignore", divide="ignore"):
        Fs = np.where(P + R > 0, 2 * P * R / (P + R), 0.0)
    acc, comp = stat(a, np.mean), stat(c, np.mean)
    return {
        "accuracy": acc,
        "completeness": comp,
        "chamfer": (acc + comp) / 2,
        "accuracy_median": stat(a, np.median),
        "accuracy_p90": stat(a, lambda x: np.percentile(x, 90)),
        "completeness_median": stat(c, np.median),
        "completeness_p90": stat(c, lambda x: np.percentile(x, 90)),
        "hausdorff": max(stat(a, np.max), stat(c, np.max)),
        "thresholds": t.tolist(),
        "precision": P.tolist(),
        "recall": R.tolist(),
        "fscore": Fs.tolist(),
        "n_accuracy": int(a.size),
        "n_completeness": int(c.size),
    }


def _as_face_mask(mask, m: int) -> np.ndarray | None:
    if mask is None:
        return None
    a = np.asarray(mask)
    if a.shape != (m,) or a.dtype != bool:
        raise InputError(f"gt_face_mask: expected a boolean array of shape ({m},), got {a.dtype} {a.shape}")
    if not a.any():
        raise InputError("gt_face_mask: selects no ground-truth face")
    return a.copy()


def _as_count(n, name="n_samples") -> int:
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise InputError(f"{name}: expected a positive int, got {n!r}")
    return int(n)


def compare_meshes(V_rec, F_rec, V_gt, F_gt, *, n_samples: int = 200_000, thresholds=DEFAULT_THRESHOLDS,
                   rng=0, gt_face_mask=None) -> dict:
    """Accuracy, completeness, chamfer and F-scores of a reconstructed mesh against the truth.

    ``chamfer = (accuracy + completeness) / 2`` with accuracy the mean distance from area-uniform
    samples of the reconstruction to the true surface and completeness the mean distance from
    samples of the true surface to the reconstruction (full definitions in the module docstring).

    Parameters
    ----------
    V_rec, F_rec : array_like
        Reconstruction ``(n, 3)`` / ``(m, 3)``.
    V_gt, F_gt : array_like
        Ground truth.
    n_samples : int
        Samples drawn on each surface.
    thresholds : sequence of float
        Distances (metres) for precision, recall and F-score.
    rng : numpy.random.Generator, int or None
        Sampling randomness (default seed 0: repeatable numbers).
    gt_face_mask : (m_gt,) bool, optional
        Restrict the comparison to a region of the truth: completeness uses samples of the masked
        faces only, accuracy only the reconstruction samples whose closest true point lies on a
        masked face.

    Returns
    -------
    dict
        See :func:`distance_summary`.
    """
    V_rec, F_rec = _mesh(V_rec, F_rec, "_rec")
    V_gt, F_gt = _mesh(V_gt, F_gt, "_gt")
    n = _as_count(n_samples)
    t = _thresholds(thresholds)
    mask = _as_face_mask(gt_face_mask, F_gt.shape[0])
    rng = as_rng(rng)
    S_rec = sample_surface(V_rec, F_rec, n, rng)
    acc = closest_points(S_rec.points, V_gt, F_gt)
    d_acc = acc.distances if mask is None else acc.distances[mask[acc.faces]]
    S_gt = sample_surface(V_gt, F_gt if mask is None else F_gt[mask], n, rng)
    d_comp = surface_distances(S_gt.points, V_rec, F_rec)
    return distance_summary(d_acc, d_comp, t)


def compare_points_to_mesh(points, V_gt, F_gt, *, n_samples: int = 200_000, thresholds=DEFAULT_THRESHOLDS,
                           rng=0, gt_face_mask=None) -> dict:
    """The metrics of :func:`compare_meshes` for a reconstruction that is a point cloud.

    Accuracy uses every point (its distance to the true surface); completeness uses ``n_samples``
    area-uniform samples of the true surface and their distance to the nearest cloud point, so it
    includes the cloud's own sampling gaps.

    Parameters
    ----------
    points : (k, 3) array_like
        Reconstructed points (at least one).
    V_gt, F_gt, n_samples, thresholds, rng, gt_face_mask
        As in :func:`compare_meshes`.
    """
    from scipy.spatial import cKDTree

    P = as_points(points, allow_empty=False)
    V_gt, F_gt = _mesh(V_gt, F_gt, "_gt")
    n = _as_count(n_samples)
    t = _thresholds(thresholds)
    mask = _as_face_mask(gt_face_mask, F_gt.shape[0])
    rng = as_rng(rng)
    acc = closest_points(P, V_gt, F_gt)
    d_acc = acc.distances if mask is None else acc.distances[mask[acc.faces]]
    S_gt = sample_surface(V_gt, F_gt if mask is None else F_gt[mask], n, rng)
    d_comp, _ = cKDTree(P).query(S_gt.points, workers=-1)
    return distance_summary(d_acc, d_comp, t)


def _edge_counts(F) -> np.ndarray:
    F = np.asarray(F)
    if F.size == 0:
        return np.zeros(0, dtype=np.int64)
    F = as_faces(F, int(np.max(F)) + 1)
    E = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1).astype(np.int64)
    # one integer key per undirected edge: np.unique on rows (axis=0) is 10x slower
    _, counts = np.unique(E[:, 0] * (int(E.max()) + 1) + E[:, 1], return_counts=True)
    return counts


def boundary_edge_count(F) -> int:
    """Number of undirected edges used by exactly one triangle of ``F : (m, 3)``."""
    return int((_edge_counts(F) == 1).sum())


def is_closed(F) -> bool:
    """Whether ``F`` is a closed surface: non-empty and every undirected edge in exactly two triangles."""
    c = _edge_counts(F)
    return bool(c.size and (c == 2).all())


def grow_face_mask(F, mask, rings: int = 1) -> np.ndarray:
    """Grow a face mask ``(m,) bool`` by ``rings`` rings of faces sharing a vertex with it."""
    F = np.asarray(F)
    F = as_faces(F, int(np.max(F)) + 1 if F.size else 0)
    m = np.array(mask, dtype=bool)
    if m.shape != (F.shape[0],):
        raise InputError(f"mask: expected shape ({F.shape[0]},), got {m.shape}")
    if isinstance(rings, bool) or not isinstance(rings, (int, np.integer)) or rings < 0:
        raise InputError(f"rings: expected a non-negative int, got {rings!r}")
    nv = int(F.max()) + 1 if F.size else 0
    for _ in range(int(rings)):
        touched = np.zeros(nv, dtype=bool)
        touched[F[m].ravel()] = True
        m = touched[F].any(axis=1)
    return m


def seen_region_mask(V, F, cameras, *, occluders=(), rings: int = 0) -> np.ndarray:
    """Faces ``(m,) bool`` of ``(V, F)`` hit by at least one pixel ray of any of ``cameras``.

    Use it to restrict :func:`compare_meshes` to what the sensors could have measured (e.g.
    ``seen & shapes.moving_region_mask(...)`` for the deforming benchmark).  At coarse image
    resolution, faces smaller than a pixel footprint can be missed; ``rings`` grows the mask.

    Parameters
    ----------
    V, F : array_like
        Mesh (world frame), e.g. the ground truth at the frame's time.
    cameras : Camera or sequence of Camera
        Sensors (``surfkf.simulate.Camera``); their full images are cast.
    occluders : sequence of (V, F)
        Meshes that block rays.
    rings : int
        Face rings added around the seen faces (see :func:`grow_face_mask`).
    """
    from .simulate import Camera, _Scene

    V, F = _mesh(V, F)
    cams = [cameras] if isinstance(cameras, Camera) else list(cameras)
    for i, c in enumerate(cams):
        if not isinstance(c, Camera):
            raise InputError(f"cameras[{i}]: expected surfkf.simulate.Camera, got {type(c).__name__}")
    scene = _Scene([(V, F)] + [(o[0], o[1]) for o in occluders])
    seen = np.zeros(F.shape[0], dtype=bool)
    for cam in cams:
        o, D = cam.rays()
        hit, _, face = scene.cast(o, D)
        f = face[hit]
        seen[f[scene.label[f] == 0]] = True
    return grow_face_mask(F, seen, rings) if rings else seen
