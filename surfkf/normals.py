"""Surface normals of range data: local plane fits, oriented toward the sensor that saw them.

A range scan sees the side of a surface that faces its sensor, so a point's normal is oriented
to have a positive component toward that sensor.  Without sensor positions the orientation is
propagated over a tangent-plane graph (open3d) and turned outward by majority.
"""

from __future__ import annotations

import numpy as np

from .errors import InputError
from .validate import as_points

__all__ = ["estimate_normals", "orient_toward", "oriented_normals", "scan_normals", "sensor_directions",
           "sensors_known", "subsample_scans"]


def estimate_normals(points, k: int = 20) -> np.ndarray:
    """Unit normals of the least-squares plane through each point's ``k`` nearest neighbours.

    Parameters
    ----------
    points : (n, 3) float64
    k : int
        Neighbours per plane fit (>= 3).

    Returns
    -------
    N : (n, 3) float64
        Unit normals, sign arbitrary (see :func:`orient_toward`).
    """
    import open3d as o3d

    P = as_points(points)
    if int(k) < 3:
        raise InputError(f"k: expected >= 3 neighbours, got {k}")
    if P.shape[0] == 0:
        return np.zeros((0, 3))
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(int(min(k, max(P.shape[0] - 1, 3)))))
    N = np.asarray(pc.normals).copy()
    bad = ~np.isfinite(N).all(axis=1) | (np.linalg.norm(N, axis=1) < 0.5)
    N[bad] = 0.0
    return N


def orient_toward(normals, toward) -> np.ndarray:
    """Flip each normal that points away from ``toward`` (a new array).

    Parameters
    ----------
    normals : (n, 3) float64
    toward : (n, 3) or (3,) float64
        Direction from each point toward its sensor.
    """
    N = np.asarray(normals, dtype=np.float64)
    D = np.broadcast_to(np.asarray(toward, dtype=np.float64), N.shape)
    s = np.where(np.einsum("ij,ij->i", N, D) < 0, -1.0, 1.0)
    return N * s[:, None]


def oriented_normals(points, toward=None, *, k: int = 20) -> np.ndarray:
    """Normals oriented toward the sensors (``toward``), or outward when those are unknown.

    Parameters
    ----------
    points : (n, 3) float64
    toward : (n, 3) float64, optional
        Direction from each point toward the sensor that measured it.  When omitted, the
        orientation is made consistent over a tangent-plane graph (open3d) and then outward
        from the centroid by majority -- slower, and unreliable across thin parts.
    k : int
        Neighbours per plane fit.

    Returns
    -------
    N : (n, 3) float64
        Unit normals (zero rows where no plane could be fitted).
    """
    P = as_points(points)
    N = estimate_normals(P, k)
    if toward is not None:
        T = np.asarray(toward, dtype=np.float64)
        if T.shape != P.shape:
            raise InputError(f"toward: expected shape {P.shape}, got {T.shape}")
        return orient_toward(N, T)
    if P.shape[0] < 4:
        return N
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
    pc.normals = o3d.utility.Vector3dVector(N)
    try:
        pc.orient_normals_consistent_tangent_plane(int(min(k, P.shape[0] - 1)))
        N = np.asarray(pc.normals).copy()
    except RuntimeError:
        # open3d's graph needs a Delaunay triangulation (Qhull), which fails on degenerate input
        # (e.g. exactly cospherical points): orient away from the centroid instead.
        N = orient_toward(N, P - P.mean(axis=0))
    if np.einsum("ij,ij->i", N, P - P.mean(axis=0)).sum() < 0:
        N = -N
    return N


def sensors_known(scans, box=None) -> list:
    """Whether each scan's frame says where its sensor was (a point, not a parallel view).

    Parameters
    ----------
    scans : sequence of (points, frame)
        World-frame points and their :class:`surfkf.io.Frame`.
    box : (2, 3) float64, optional
        Lower and upper corners of the object's box (default: the points' 1-99 % box); e.g.
        a template's, so that frames judged one at a time are judged alike.

    Returns
    -------
    list of bool
        False for frames without a sensor position (bare point files, parallel-view ``.conf``
        scans) and for a position inside the box of the points (points already in world
        coordinates with an identity pose).  The box spans the 1st to 99th percentiles per axis:
        gross outliers along the rays reach toward the sensors, and their full bounding box
        contained 2 of 12 cameras on the benchmark scans.
    """
    scans = list(scans)
    if not scans:
        return []
    if box is not None:
        lo, hi = np.asarray(box, dtype=np.float64)
    else:
        allP = np.vstack([as_points(P) for P, _ in scans])
        lo, hi = np.quantile(allP, [0.01, 0.99], axis=0) if allP.shape[0] else (np.zeros(3), np.zeros(3))
    out = []
    for _, fr in scans:
        o = fr.sensor_position
        # a sensor position inside the data is no position (points already in world coordinates)
        out.append(o is not None and not bool(np.all((o >= lo) & (o <= hi))))
    return out


def sensor_directions(scans):
    """Per-point directions toward the sensors, ``(sum n_i, 3) float64``, or None.

    Rows of a scan whose sensor position is not known (:func:`sensors_known`) are zero: no ray,
    so a fit attaches those points to their closest points (:func:`surfkf.fit.fit_surface`'s
    ``toward``, :meth:`surfkf.surface.TriMesh.ray_points`), where a wrong or sign-ambiguous
    direction (parallel views) would attach them to the wrong surface.  None when no scan's
    sensor is known.
    """
    scans = list(scans)
    known = sensors_known(scans)
    if not any(known):
        return None
    return np.vstack([fr.toward_sensor(P) if k else np.zeros((np.shape(P)[0], 3)) for (P, fr), k in zip(scans, known)])


def scan_normals(scans, *, k: int = 20) -> list:
    """Outward normals of several scans, each oriented toward the sensor that measured it.

    Parameters
    ----------
    scans : sequence of (points, frame)
        World-frame points ``(n_i, 3) float64`` and the :class:`surfkf.io.Frame` they came from
        (its ``toward_sensor``).  A frame whose sensor origin lies inside the data's bounding box
        (e.g. points already in world coordinates with an identity pose), or that says it does
        not know (``frame.sensor_known`` false: bare point files), tells nothing about where its
        sensor was.  Parallel-view frames (Stanford ``.conf``) whose assumed view
        direction would make the normals point inward overall are flipped.

    Returns
    -------
    list of (n_i, 3) float64
        Per-scan normals.  When any scan's sensor is unknown, all normals are oriented
        consistently over a tangent-plane graph instead (:func:`oriented_normals`).
    """
    scans = [(as_points(P), fr) for P, fr in scans]
    if not scans:
        return []
    allP = np.vstack([P for P, _ in scans])
    known = [fr.parallel_view or k for (_, fr), k in zip(scans, sensors_known(scans))]
    if all(known):
        out = [oriented_normals(P, fr.toward_sensor(P), k=k) for P, fr in scans]
        if any(fr.parallel_view for _, fr in scans):
            # A parallel-view convention (sensor along +z of the scan frame) is an assumption
            # about the file format: if it makes the normals point inward overall, the scanner
            # looked the other way -- flip (outward majority about the centroid).
            c = allP.mean(axis=0)
            if sum(float(np.einsum("ij,ij->i", N, P - c).sum()) for N, (P, _) in zip(out, scans)) < 0:
                out = [-N for N in out]
        return out
    N = oriented_normals(allP, None, k=k)
    out, i = [], 0
    for P, _ in scans:
        out.append(N[i:i + P.shape[0]])
        i += P.shape[0]
    return out


def subsample_scans(scans, max_points: int, seed: int = 0) -> list:
    """The same fraction of every scan, at random (fixed ``seed``), so all hold ``<= max_points``.

    Parameters
    ----------
    scans : sequence of (points, frame)
    max_points : int

    Returns
    -------
    list of (points, frame)
        Scans unchanged when they already fit; each scan's kept points in their original order.
    """
    scans = list(scans)
    total = sum(int(np.asarray(P).shape[0]) for P, _ in scans)
    if total <= int(max_points):
        return scans
    rng = np.random.default_rng(seed)
    frac = int(max_points) / total
    out = []
    for P, fr in scans:
        n = int(np.asarray(P).shape[0])
        keep = np.sort(rng.choice(n, int(np.floor(frac * n)), replace=False))
        out.append((np.asarray(P)[keep], fr))
    return out
