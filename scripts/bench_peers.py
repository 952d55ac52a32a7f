"""Peer reconstruction methods for ``scripts/bench.py`` (open3d and trimesh; no surfkf imports).

* :func:`poisson_sweep` -- screened Poisson surface reconstruction (Kazhdan & Hoppe 2013, open3d's
  implementation) run the way a competent user would: statistical outlier removal, normals from
  local PCA, oriented toward each point's sensor origin (or consistently, when there are none),
  a sweep over octree depths and low-density trims.
* :func:`tsdf_fuse` -- truncated signed distance fusion of depth images (Curless & Levoy 1996,
  open3d ``VoxelBlockGrid``), marching cubes at the end.
* :func:`nricp_sweep` -- optimal-step non-rigid ICP (Amberg et al. 2007, trimesh's
  ``registration.nricp_amberg``) of a template mesh onto the cleaned, subsampled cloud, for
  several stiffness schedules and distance thresholds.

Every function returns plain numpy arrays ``V : (n, 3) float64, F : (m, 3) int64`` and the
seconds it took, so the caller can score them with any metric.
"""

from __future__ import annotations

import time

import numpy as np


def _o3d():
    import open3d as o3d

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    return o3d


def prepare_oriented_cloud(points, origins=None, *, sor_neighbors: int = 20, sor_std: float = 2.0,
                           normal_k: int = 30, orient: str = "origins", center=None):
    """Clean a merged cloud and give it oriented normals.

    Parameters
    ----------
    points : (n, 3) float64
        Merged world-frame points of all views.
    origins : (n, 3) float64, optional
        Sensor centre that produced each point (``orient='origins'``).
    sor_neighbors, sor_std : int, float
        Statistical outlier removal: drop points whose mean distance to their ``sor_neighbors``
        nearest neighbours exceeds the global mean by ``sor_std`` standard deviations.
    normal_k : int
        Neighbours of the PCA normal estimate.
    orient : {'origins', 'tangent', 'outward'}
        Flip each normal toward its sensor origin; propagate one orientation over a
        Riemannian graph (``orient_normals_consistent_tangent_plane``); or point normals away
        from ``center`` (default the bounding-box centre).

    Returns
    -------
    pcd : open3d.geometry.PointCloud
        Cleaned points with oriented normals.
    seconds : float
    """
    o3d = _o3d()
    t0 = time.perf_counter()
    P = np.asarray(points, dtype=np.float64)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
    _, keep = pcd.remove_statistical_outlier(nb_neighbors=sor_neighbors, std_ratio=sor_std)
    keep = np.asarray(keep, dtype=np.int64)
    pcd = pcd.select_by_index(keep)
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn=normal_k))
    N = np.asarray(pcd.normals).copy()
    Q = np.asarray(pcd.points)
    if orient == "origins":
        if origins is None:
            raise ValueError("orient='origins' needs per-point origins")
        O = np.asarray(origins, dtype=np.float64)[keep]
        flip = np.einsum("ij,ij->i", N, O - Q) < 0
        N[flip] *= -1
        pcd.normals = o3d.utility.Vector3dVector(N)
    elif orient == "outward":
        c = (Q.min(axis=0) + Q.max(axis=0)) / 2 if center is None else np.asarray(center, float)
        flip = np.einsum("ij,ij->i", N, Q - c) < 0
        N[flip] *= -1
        pcd.normals = o3d.utility.Vector3dVector(N)
    elif orient == "tangent":
        # Start from the outward guess so the propagated sign is the outside one.
        c = (Q.min(axis=0) + Q.max(axis=0)) / 2
        flip = np.einsum("ij,ij->i", N, Q - c) < 0
        N[flip] *= -1
        pcd.normals = o3d.utility.Vector3dVector(N)
        pcd.orient_normals_consistent_tangent_plane(15)
        N2 = np.asarray(pcd.normals)
        if np.mean(np.einsum("ij,ij->i", N2, Q - c) > 0) < 0.5:  # global sign: outward majority
            pcd.normals = o3d.utility.Vector3dVector(-N2)
    else:
        raise ValueError(f"orient: unknown {orient!r}")
    return pcd, time.perf_counter() - t0


def poisson_sweep(pcd, depths=(7, 8, 9), trims=(0.0, 0.02, 0.05, 0.1), *, scale: float = 1.1):
    """Screened Poisson at several octree depths, each trimmed at several density quantiles.

    Parameters
    ----------
    pcd : open3d.geometry.PointCloud
        Oriented cloud (see :func:`prepare_oriented_cloud`).
    depths : sequence of int
        Octree depths.
    trims : sequence of float
        Remove the vertices whose Poisson density is below this quantile (0: no trim).
    scale : float
        Bounding-cube scale of the octree.

    Returns
    -------
    list of dict
        ``{"depth", "trim", "V", "F", "seconds"}`` per setting; ``seconds`` is that setting's own
        Poisson solve (shared for all trims of one depth) plus its trim.
    """
    o3d = _o3d()
    out = []
    for d in depths:
        t0 = time.perf_counter()
        mesh, dens = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
            pcd, depth=int(d), scale=scale, linear_fit=False, n_threads=1)
        t_solve = time.perf_counter() - t0
        dens = np.asarray(dens)
        V0, F0 = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
        for q in trims:
            t1 = time.perf_counter()
            if q > 0:
                drop = dens < np.quantile(dens, q)
                keepf = ~drop[F0].any(axis=1)
                F = F0[keepf]
                used = np.unique(F)
                remap = np.full(V0.shape[0], -1, dtype=np.int64)
                remap[used] = np.arange(used.size)
                V, F = V0[used], remap[F]
            else:
                V, F = V0, F0
            out.append(dict(depth=int(d), trim=float(q), V=np.array(V, dtype=np.float64),
                            F=np.array(F, dtype=np.int64), seconds=t_solve + time.perf_counter() - t1))
    return out


def tsdf_fuse(depths, K, poses, voxel: float, *, trunc_voxels: float = 4.0, depth_max: float = 3.0,
              weight_threshold: float = 1.0):
    """TSDF fusion of metric depth images with open3d's VoxelBlockGrid.

    Parameters
    ----------
    depths : sequence of (h, w) float64
        Depth along +z in metres, 0 = no return.
    K : (3, 3) float64
        Pinhole calibration (the same for all frames).
    poses : sequence of (4, 4) float64
        Sensor-to-world transforms.
    voxel : float
        Voxel edge in metres.
    trunc_voxels : float
        Truncation distance in voxels.
    weight_threshold : float
        Minimum fused weight of a voxel used by marching cubes.

    Returns
    -------
    V : (n, 3) float64, F : (m, 3) int64, seconds : float
        ``seconds``: integration of every frame plus one mesh extraction.  Allocating the volume
        is not timed: it is a one-off that grows with ``block_count`` (200k blocks: 0.6-1.6 s,
        more than the integration of 12 frames at 5 mm voxels).  Likewise, building the template
        surfkf starts from is not timed, but building its filter (in the first frame) is.
    """
    o3d = _o3d()
    dev = o3d.core.Device("CPU:0")
    vbg = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight"), attr_dtypes=(o3d.core.float32, o3d.core.float32),
        attr_channels=((1), (1)), voxel_size=float(voxel), block_resolution=8,
        block_count=200_000, device=dev)
    t0 = time.perf_counter()
    intr = o3d.core.Tensor(np.asarray(K, dtype=np.float64))
    for D, T in zip(depths, poses):
        img = o3d.t.geometry.Image(o3d.core.Tensor(np.ascontiguousarray(D, dtype=np.float32)))
        extr = o3d.core.Tensor(np.linalg.inv(np.asarray(T, dtype=np.float64)))
        blocks = vbg.compute_unique_block_coordinates(img, intr, extr, depth_scale=1.0, depth_max=depth_max,
                                                      trunc_voxel_multiplier=trunc_voxels)
        vbg.integrate(blocks, img, intr, extr, depth_scale=1.0, depth_max=depth_max,
                      trunc_voxel_multiplier=trunc_voxels)
    mesh = vbg.extract_triangle_mesh(weight_threshold=weight_threshold).to_legacy()
    V = np.asarray(mesh.vertices, dtype=np.float64)
    F = np.asarray(mesh.triangles, dtype=np.int64)
    return V, F, time.perf_counter() - t0


#: Stiffness schedules ``[(ws, wl, wn, max_iter), ...]`` of :func:`nricp_sweep` (trimesh units: the
#: template scaled to its bounding-box diagonal; ``wl`` unused without landmarks).
NRICP_STEPS = {
    # trimesh's default schedule (at most 4 instead of 10 iterations per stage: ~2.5 s each here)
    "trimesh default": [[0.01, 10, 0.5, 4], [0.02, 5, 0.5, 4], [0.03, 2.5, 0.5, 4], [0.01, 0, 0.0, 4]],
    # Amberg et al.: stiffness decreasing from stiff (near-affine) to loose, normals weighted
    "amberg 10 -> 0.1": [[10.0, 0, 0.5, 3], [3.0, 0, 0.5, 3], [1.0, 0, 0.5, 3], [0.3, 0, 0.5, 3],
                          [0.1, 0, 0.5, 3]],
}


def nricp_sweep(V, F, points, *, schedules=None, thresholds=(0.1, 0.3), max_points: int = 20000,
                sor_neighbors: int = 20, sor_std: float = 2.0, rng=0):
    """Non-rigid ICP (Amberg et al. 2007) of the mesh ``(V, F)`` onto a point cloud, several settings.

    Parameters
    ----------
    V : (n, 3) float64, F : (t, 3) int64
        Template (the source mesh; its faces are kept).
    points : (m, 3) float64
        Target cloud; cleaned by statistical outlier removal and subsampled at random to at most
        ``max_points`` (``nricp_amberg`` matches every template vertex to its nearest target point
        and refactors a ``4n x 4n`` system per iteration: a full cloud only adds query time).
    schedules : dict of name -> steps, optional
        Default :data:`NRICP_STEPS`.
    thresholds : sequence of float
        ``distance_threshold`` values (template-scaled units: 0.1 is a tenth of the template's
        bounding-box diagonal) beyond which a match gets zero weight.

    Returns
    -------
    list of dict
        ``{"schedule", "threshold", "V", "F", "seconds", "n_target"}`` per setting; ``seconds``
        includes the cleaning and subsampling.
    """
    import trimesh
    from trimesh.registration import nricp_amberg

    o3d = _o3d()
    t0 = time.perf_counter()
    P = np.asarray(points, dtype=np.float64)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
    _, keep = pcd.remove_statistical_outlier(nb_neighbors=sor_neighbors, std_ratio=sor_std)
    Q = P[np.asarray(keep, dtype=np.int64)]
    if Q.shape[0] > max_points:
        Q = Q[np.sort(np.random.default_rng(rng).choice(Q.shape[0], max_points, replace=False))]
    t_prep = time.perf_counter() - t0
    out = []
    for name, steps in (schedules or NRICP_STEPS).items():
        for thr in thresholds:
            t1 = time.perf_counter()
            src = trimesh.Trimesh(np.array(V, dtype=np.float64), np.array(F, dtype=np.int64), process=False)
            # A point-cloud target needs use_faces=False (trimesh 4.x/5.x reads .faces otherwise);
            # target normals then come from PCA over neighbors_count points.
            X = nricp_amberg(src, Q.copy(), steps=steps, distance_threshold=float(thr), use_faces=False)
            out.append(dict(schedule=name, threshold=float(thr), V=np.asarray(X, dtype=np.float64),
                            F=np.array(F, dtype=np.int64), n_target=int(Q.shape[0]),
                            seconds=t_prep + time.perf_counter() - t1))
    return out
