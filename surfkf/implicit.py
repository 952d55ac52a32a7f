"""A closed template from oriented range points: a volumetric membrane model (p = 3) and its level set.

A sphere cannot become a bunny by moving its vertices along its own normals: ears and
concavities are not star-shaped.  This module builds a template with the object's topology and
rough shape from the first frames, in the paper's own terms: a scalar field ``f`` on a regular
3-D grid (Appendix A with parametric dimension p = 3) whose *gradient* is a membrane-regularised
fit to the splatted point normals, screened by springs that put the data points on the level
set (the "screened Poisson" energy, here as a sum of squares)::

    E(f) = 1/2 h sum_e (Delta_e f - g_e)^2                    (membrane on grad f - V, eqs. 1, 8)
         + 1/2 beta h sum_i (a_i / h^2) (f(p_i) - 1/2)^2      (springs at the data, eq. 10)
         + 1/2 gamma h sum_{b in boundary} (f_b - 1)^2        (outside is outside)

``Delta_e f`` is the forward difference of ``f`` along grid edge ``e`` (spacing ``h``) and
``g_e = h V(m_e) . e`` the splatted normal field at the edge midpoint:
``V(x) = sum_i a_i n_i phi_h(x - p_i)`` with ``a_i`` the surface area each point represents and
``phi_h`` the trilinear hat kernel of unit integral.  Across a sampled surface the jumps ``g_e``
add up to one, so ``f`` is a smoothed indicator of the *outside* (0 inside, 1 outside) when the
normals point outward (toward the sensors).  Unseen parts (the base of a scanned object) are
closed smoothly.  The minimiser solves ``(G^T G + beta W^T D_a W + gamma B) f = G^T g + ...``
(``h G^T G`` is the grid membrane stiffness of :func:`surfkf.grid_energy.membrane_energy_grid`)
with regular-grid multigrid.  ``beta`` is bounded by the points' noise when it is known
(:data:`SCREENING_NOISE`): springs stiffer than the data deserve fold the level set.  The
template is the level set ``f = iso`` (iso: the median of ``f`` at the data points) extracted
by marching cubes (scikit-image, Lewiner's topology-consistent variant) on a grid sized for the
wanted vertex count, then relaxed tangentially and projected back onto the level set so its
triangles are well shaped (the cotangent and bi-Laplacian operators of :mod:`surfkf.mesh_energy`
need that).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from .errors import InputError
from .mesh_energy import enclosed_volume
from .validate import as_points, as_positive

#: Taubin iterations applied to the level-set template (measured: bunny fused chamfer 0.077 mm
#: without, 0.078 with 10; the noisier bundled example 0.138 without, 0.096 with 10).
TEMPLATE_SMOOTHING = 10

#: Marching-cubes vertices per h^2 of surface (measured on spheres: 1.49).
MC_VERTICES_PER_CELL_AREA = 1.5
#: Grid cells across the data: of a field without a wanted vertex count (shape fidelity), and
#: at most (for fine meshes).
DEFAULT_CELLS, MAX_CELLS = 80, 128
#: With a wanted vertex count that count sets the grid (:func:`implicit_template`), at least this
#: many cells across.  Measured: 40 instead of a fixed 80-cell field resampled to the count left
#: the fitted and fused surfaces of the four default cases of ``scripts/bench_objects.py`` within
#: 0.001 mm (docs/benchmarks.md).
MIN_CELLS = 40
#: Points per block of :meth:`IndicatorField.value_and_gradient` (its gather of 64 coefficients
#: and their indices takes about 1 kB a point).
GATHER_CHUNK = 50_000
#: The coarse field that measures the surface's area for a template's grid (:func:`_surface_area`).
AREA_SAMPLES, AREA_CELLS = 20000, 24

#: With the data's noise ``sigma`` known, the screening springs are no stiffer than
#: ``SCREENING_NOISE (h / sigma)^2`` (see :func:`indicator_field`).  Measured on the thin slab of
#: ``scripts/bench_objects.py`` at 2 mm noise (h 2.2 mm): screening 4 left folds of up to 3.4 mm
#: at its rims (fit chamfer 0.109 mm, 2-sigma coverage 0.845); in a script 1.0 gave 1.48 mm
#: (0.083 mm, 0.919), 0.5 gave 1.26 mm (0.086 mm, 0.926).
SCREENING_NOISE = 1.0

__all__ = ["IndicatorField", "taubin_smooth", "edge_differences", "edge_laplacian", "edge_divergence", "splat_normals",
           "indicator_field", "level_set_mesh", "implicit_template", "point_areas", "dense_samples"]


@dataclass(frozen=True)
class IndicatorField:
    """A scalar field on a regular grid: node ``(i, j, k)`` sits at ``origin + h (i, j, k)``.

    Attributes
    ----------
    values : (nx, ny, nz) float64
    origin : (3,) float64
    spacing : float
    iso : float
        The level set that passes through the data.
    """

    values: np.ndarray
    origin: np.ndarray
    spacing: float
    iso: float

    def __call__(self, X, order: int = 3) -> np.ndarray:
        """Field values at points ``X : (m, 3)`` (cubic B-spline interpolation, nearest value outside)."""
        from scipy.ndimage import map_coordinates

        X = np.asarray(X, dtype=np.float64).reshape(-1, 3)
        c = ((X - self.origin) / self.spacing).T
        coeffs = self._coeffs(order)
        return map_coordinates(coeffs, c, order=order, mode="nearest", prefilter=False)

    def gradient(self, X) -> np.ndarray:
        """Gradient ``(m, 3)`` of the cubic interpolant at ``X`` (see :meth:`value_and_gradient`)."""
        return self.value_and_gradient(X)[1]

    def value_and_gradient(self, X):
        """Value ``(m,)`` and exact gradient ``(m, 3)`` of the cubic B-spline interpolant at ``X``.

        Both from the same 4 x 4 x 4 coefficients per point, contracted with the cubic B-spline
        weights and their derivatives; outside the grid the coefficients extend by their nearest
        value, as in :meth:`__call__`.  A third of the cost of central differences (six cubic
        interpolations) and exact.
        """
        X = np.asarray(X, dtype=np.float64).reshape(-1, 3)
        if X.shape[0] > GATHER_CHUNK:  # the gather holds 64 coefficients per point
            parts = [self.value_and_gradient(X[i:i + GATHER_CHUNK]) for i in range(0, X.shape[0], GATHER_CHUNK)]
            return np.concatenate([v for v, _ in parts]), np.vstack([g for _, g in parts])
        C = self._coeffs(3)
        c = (X - self.origin) / self.spacing
        i0 = np.floor(c).astype(np.int64)
        t = c - i0
        taps = np.arange(-1, 3)
        W, D, idx = [], [], []
        for k in range(3):
            tk = t[:, k : k + 1]
            W.append(np.hstack([(1 - tk) ** 3, 3 * tk**3 - 6 * tk**2 + 4, -3 * tk**3 + 3 * tk**2 + 3 * tk + 1, tk**3]) / 6)
            D.append(np.hstack([-((1 - tk) ** 2), 3 * tk**2 - 4 * tk, -3 * tk**2 + 2 * tk + 1, tk**2]) / 2)
            idx.append(np.clip(i0[:, k : k + 1] + taps, 0, C.shape[k] - 1))
        n1, n2 = C.shape[1], C.shape[2]
        flat = (idx[0][:, :, None, None] * n1 + idx[1][:, None, :, None]) * n2 + idx[2][:, None, None, :]
        g = C.ravel()[flat]  # (m, 4, 4, 4)
        a = np.einsum("mabc,mc->mab", g, W[2])
        az = np.einsum("mabc,mc->mab", g, D[2])
        b = np.einsum("mab,mb->ma", a, W[1])
        by = np.einsum("mab,mb->ma", a, D[1])
        bz = np.einsum("mab,mb->ma", az, W[1])
        value = np.einsum("ma,ma->m", b, W[0])
        G = np.stack([np.einsum("ma,ma->m", b, D[0]), np.einsum("ma,ma->m", by, W[0]),
                      np.einsum("ma,ma->m", bz, W[0])], axis=1) / self.spacing
        return value, G

    def _coeffs(self, order: int) -> np.ndarray:
        cache = self.__dict__.setdefault("_cache", {})
        if order not in cache:
            from scipy.ndimage import spline_filter

            cache[order] = self.values if order <= 1 else spline_filter(self.values, order=order, mode="nearest")
        return cache[order]


def edge_differences(shape) -> sp.csr_matrix:
    """Forward differences along every grid edge: ``(Delta f)_e = f_j - f_i`` for edge ``e = (i, j)``.

    Parameters
    ----------
    shape : (3,) int
        Grid nodes per axis (C order: the last axis varies fastest).

    Returns
    -------
    G : (n_edges, n_nodes) csr_matrix, float64
        Rows: the x-edges, then the y-edges, then the z-edges, each block in C order over the
        staggered grid (``shape`` with one fewer node along the edge's axis).  ``h G^T G`` is
        the membrane stiffness ``K`` of eq. 8 on the grid (``E = 1/2 f^T K f``).
    """
    shape = tuple(int(s) for s in shape)
    if len(shape) != 3 or min(shape) < 2:
        raise InputError(f"shape: expected 3 axes of >= 2 nodes, got {shape}")
    blocks = []
    for k in range(3):
        mats = [sp.identity(s, format="csr") for s in shape]
        n = shape[k]
        mats[k] = sp.diags([-np.ones(n - 1), np.ones(n - 1)], [0, 1], shape=(n - 1, n), format="csr")
        blocks.append(sp.kron(sp.kron(mats[0], mats[1]), mats[2], format="csr"))
    return sp.vstack(blocks, format="csr")


def edge_laplacian(shape, diagonal=None) -> sp.csr_matrix:
    """``G^T G + diag(diagonal)`` for ``G = edge_differences(shape)``, built from its 7 diagonals.

    The graph Laplacian of the grid (free boundaries): 2 per axis in the interior, 1 at an
    axis' first and last node, -1 to each axis neighbour.  The same matrix as the product, in
    a tenth of the time (no ``G``, no sparse product).

    Parameters
    ----------
    shape : (3,) int
    diagonal : (prod(shape),) float64, optional

    Returns
    -------
    L : (n, n) csr_matrix, float64
    """
    shape = tuple(int(v) for v in shape)
    n = int(np.prod(shape))
    idx = np.indices(shape).reshape(len(shape), -1)
    strides = [int(np.prod(shape[k + 1:])) for k in range(len(shape))]
    diag = np.zeros(n) if diagonal is None else np.array(diagonal, dtype=np.float64)
    offsets, data = [0], [diag]
    for k, st in enumerate(strides):
        has_next = idx[k] < shape[k] - 1  # the edge (i, i + e_k) exists
        diag += has_next
        diag[st:] += has_next[:-st]  # ... and counts at its other end too
        # dia_matrix stores the super-diagonal of offset st at column j: entry (j - st, j)
        sup = np.zeros(n)
        sup[st:] = -has_next[:-st].astype(float)
        sub = -has_next.astype(float)  # sub-diagonal at column j: entry (j + st, j)
        offsets += [st, -st]
        data += [sup, sub]
    return sp.dia_matrix((np.array(data), offsets), shape=(n, n)).tocsr()


def edge_divergence(shape, g) -> np.ndarray:
    """``G^T g`` for ``G = edge_differences(shape)`` without forming ``G``.

    Parameters
    ----------
    shape : (3,) int
    g : (n_edges,) float64
        Edge values in the row order of :func:`edge_differences`.

    Returns
    -------
    (prod(shape),) float64
    """
    shape = tuple(int(v) for v in shape)
    n_edges = sum(int(np.prod(shape)) // shape[k] * (shape[k] - 1) for k in range(len(shape)))
    if np.size(g) != n_edges:
        raise InputError(f"g: expected {n_edges} edge values for shape {shape}, got {np.size(g)}")
    out = np.zeros(shape)
    start = 0
    for k in range(len(shape)):
        st = list(shape)
        st[k] -= 1
        m = int(np.prod(st))
        gk = np.asarray(g[start:start + m], dtype=np.float64).reshape(st)
        start += m
        lo = [slice(None)] * len(shape)
        hi = [slice(None)] * len(shape)
        lo[k], hi[k] = slice(0, shape[k] - 1), slice(1, shape[k])
        out[tuple(lo)] -= gk  # (G f)_e = f_j - f_i: the edge's start node gets -g
        out[tuple(hi)] += gk
    return out.ravel()


def _trilinear(shape, origin, h, P):
    """Trilinear weights ``W : (m, prod(shape))`` of points ``P`` on a grid at ``origin + h * index``."""
    from .grid_energy import grid_interpolation

    return grid_interpolation(tuple(shape), P, spacing=h, origin=origin)


def splat_normals(points, normals, areas, shape, origin, spacing) -> np.ndarray:
    """The edge field ``g = h V(m_e) . e`` of oriented samples (module docstring).

    Parameters
    ----------
    points : (m, 3) float64
    normals : (m, 3) float64
        Unit normals, oriented outward.
    areas : (m,) float64
        Surface area each sample represents (m^2).
    shape : (3,) int
    origin : (3,) float64
    spacing : float

    Returns
    -------
    g : (n_edges,) float64
        In the row order of :func:`edge_differences`.
    """
    P = as_points(points)
    N = np.asarray(normals, dtype=np.float64)
    a = np.asarray(areas, dtype=np.float64)
    h = float(spacing)
    out = []
    for k in range(3):
        s = list(shape)
        s[k] -= 1
        o = np.array(origin, dtype=np.float64)
        o[k] += 0.5 * h  # edge midpoints
        W = _trilinear(s, o, h, P)
        out.append(W.T @ (a * N[:, k]) / h**2)
    return np.concatenate(out)


def point_areas(points, k: int = 10) -> np.ndarray:
    """Surface area per sample ``pi r_k^2 / k`` from the distance ``r_k`` to its k-th neighbour.

    Clipped to [1/4, 4] x the median so a sparse outlier does not weigh like a patch.
    """
    from scipy.spatial import cKDTree

    P = as_points(points)
    if P.shape[0] <= k:
        raise InputError(f"points: need more than {k} points to estimate their spacing, got {P.shape[0]}")
    return _areas_from_distances(cKDTree(P).query(P, k=k + 1, workers=-1)[0][:, -1], k)


def _areas_from_distances(r: np.ndarray, k: int) -> np.ndarray:
    """:func:`point_areas` from the k-th neighbour distances ``r``."""
    a = np.pi * r**2 / k
    med = np.median(a)
    return np.clip(a, 0.25 * med, 4.0 * med)


def dense_samples(points, k_isolated: int = 8, k_area: int = 10):
    """The points that are not isolated (:func:`surfkf.fit.isolated_points`) and their
    :func:`point_areas`, from one kd-tree query.

    The areas are measured among all the points (an isolated point is rarely among a dense
    point's nearest neighbours).

    Returns
    -------
    keep : (n,) bool
    areas : (keep.sum(),) float64 or None
        None when there are too few points to measure them (the template then says why).
    """
    from scipy.spatial import cKDTree

    from .fit import _far_from_neighbours, isolated_points

    P = as_points(points)
    ki, ka = int(k_isolated), int(k_area)
    if P.shape[0] <= max(ki, ka):
        return ~isolated_points(P, ki), None
    d = cKDTree(P).query(P, k=max(ki, ka) + 1, workers=-1)[0]
    keep = ~_far_from_neighbours(d[:, ki])
    return keep, _areas_from_distances(d[keep, ka], ka)


def _oriented_samples(points, normals, areas=None):
    """The points with a valid normal, their normals and areas (:func:`point_areas` if not given)."""
    P = as_points(points, allow_empty=False)
    N = np.asarray(normals, dtype=np.float64)
    if N.shape != P.shape:
        raise InputError(f"normals: expected shape {P.shape}, got {N.shape}")
    ok = np.isfinite(N).all(axis=1) & (np.linalg.norm(N, axis=1) > 0.5)
    if areas is not None:
        areas = np.asarray(areas, dtype=np.float64)
        if areas.shape != (P.shape[0],):
            raise InputError(f"areas: expected shape ({P.shape[0]},), got {areas.shape}")
        areas = areas[ok]
        if not (np.isfinite(areas).all() and (areas > 0).all()):
            raise InputError("areas: expected positive finite values where the normals are valid")
    P, N = P[ok], N[ok]
    if P.shape[0] < 16:
        raise InputError(f"points: need at least 16 points with normals for an implicit template, got {P.shape[0]}")
    return P, N, point_areas(P) if areas is None else areas


def indicator_field(points, normals, *, spacing=None, cells: int = DEFAULT_CELLS, margin: int = 6,
                    screening: float = 4.0, boundary: float = 1e-2, rtol: float = 1e-5, areas=None,
                    sigma=None) -> IndicatorField:
    """Minimise the module's energy ``E(f)`` for oriented samples.

    Parameters
    ----------
    points : (m, 3) float64
    normals : (m, 3) float64
        Unit normals oriented outward (rows of zeros are ignored).
    spacing : float, optional
        Grid spacing ``h`` in metres.  Default: the data's largest extent / ``cells``, but at
        least twice the median point spacing (every cell near the surface must hold samples).
    cells : int
        Grid cells across the largest extent when ``spacing`` is not given.
    margin : int
        Empty cells around the data's bounding box.
    screening : float
        ``beta``: weight of the springs holding the level set to the data (at most; see ``sigma``).
    boundary : float
        ``gamma``: weight pulling the grid's outer faces to "outside" (1).
    rtol : float
        Relative residual of the multigrid solve (1e-5 moves the field by < 1e-4 of its unit step:
        the level set by far less than the grid spacing; measured 4e-5 against 1e-7).
    areas : (m,) float64, optional
        Surface area per point, e.g. :func:`point_areas` (positive; the rows whose normals are
        dropped are ignored).  Default: :func:`point_areas` of the points with valid normals.  A
        caller that builds several fields from the same points computes them once.
    sigma : float, optional
        Noise of the points (metres).  The springs then weigh at most
        ``SCREENING_NOISE (h / sigma)^2``: the field steps from 0 to 1 over about one cell, so a
        level set displaced by ``delta`` changes ``f`` by about ``delta / h``, and a spring of
        stiffness ``1 / sigma^2`` on the position is one of ``(h / sigma)^2`` on the field.  Where
        the noise is comparable to the cell, springs at the default weight make the level set
        follow the noise and fold at tight curvature; with small noise nothing changes.

    Returns
    -------
    IndicatorField
    """
    from .solve import MapSolver

    P, N, a = _oriented_samples(points, normals, areas)
    lo, hi = P.min(axis=0), P.max(axis=0)
    if spacing is None:
        h = max(float((hi - lo).max()) / int(cells), 2.0 * float(np.sqrt(np.median(a))))
    else:
        h = as_positive(spacing, "spacing")
    origin = lo - margin * h
    shape = tuple(int(s) for s in np.ceil((hi - lo) / h).astype(int) + 2 * margin + 1)
    n = int(np.prod(shape))
    beta = as_positive(screening, "screening", allow_zero=True)
    if sigma is not None:
        beta = min(beta, SCREENING_NOISE * (h / as_positive(sigma, "sigma")) ** 2)
    g = splat_normals(P, N, a, shape, origin, h)
    W = _trilinear(shape, origin, h, P)
    wa = beta * a / h**2
    # Boundary nodes: the outer faces of the grid.
    idx = np.indices(shape).reshape(3, -1)
    on_b = np.zeros(n, bool)
    for k in range(3):
        on_b |= (idx[k] == 0) | (idx[k] == shape[k] - 1)
    bw = boundary * on_b.astype(float)
    A = (edge_laplacian(shape, bw) + W.T @ sp.diags(wa) @ W).tocsr()  # G^T G + W^T diag(wa) W + diag(bw)
    b = edge_divergence(shape, g) + W.T @ (wa * 0.5) + bw
    x0 = np.ones(n)
    # Regular-grid multigrid: a membrane plus a diagonal, so multilinear interpolation is all the
    # coarsening it needs; 0.36 s to set up where classical AMG took 3.4 s (640k nodes), same CG
    # iterations (5 vs 4) and the same template.
    f, _ = MapSolver(A, method="geometric", grid_shape=shape, rtol=rtol, maxiter=300).solve(b, x0=x0)
    values = f.reshape(shape)
    field = IndicatorField(values, origin, h, 0.5)
    iso = float(np.median(field(P)))
    return IndicatorField(values, origin, h, iso)


def _largest_component(V, F):
    from scipy.sparse.csgraph import connected_components

    nv = V.shape[0]
    rows = np.repeat(np.arange(F.shape[0]), 3)
    inc = sp.csr_matrix((np.ones(rows.size), (rows, F.ravel())), shape=(F.shape[0], nv))
    adj = inc.T @ inc
    _, lab = connected_components(adj, directed=False)
    face_lab = lab[F[:, 0]]
    big = np.bincount(face_lab).argmax()
    F = F[face_lab == big]
    used = np.unique(F)
    remap = -np.ones(nv, np.int64)
    remap[used] = np.arange(used.size)
    return V[used], remap[F]


def _adjacency(F, nv):
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    Adj = sp.csr_matrix((np.ones(2 * e.shape[0]), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(nv, nv))
    Adj.data[:] = 1.0
    return Adj, np.asarray(Adj.sum(axis=1)).ravel()


def taubin_smooth(V, F, iterations: int = 10, lam: float = 0.5, mu: float = -0.53) -> np.ndarray:
    """Taubin's lambda|mu low-pass filter of a mesh's vertices (uniform umbrella weights).

    Each iteration moves every vertex by ``lam`` then by ``mu`` times the vector to its
    neighbours' mean; with ``mu < -lam`` the pair passes low frequencies without shrinking the
    shape (Taubin 1995) and damps the roughness at the scale of a few edges.

    Parameters
    ----------
    V : (n, 3) float64
    F : (m, 3) int64

    Returns
    -------
    (n, 3) float64
        New vertices (``V`` is not modified).
    """
    V = np.array(V, dtype=np.float64)
    Adj, deg = _adjacency(np.asarray(F), V.shape[0])
    deg = np.maximum(deg, 1.0)[:, None]
    for _ in range(int(iterations)):
        for f in (lam, mu):
            V += f * ((Adj @ V) / deg - V)
    return V


def _relax(V, F, field: IndicatorField, iterations: int) -> np.ndarray:
    """Tangential Laplacian relaxation, each step followed by a Newton projection onto the level set."""
    Adj, deg = _adjacency(F, V.shape[0])
    V = V.copy()
    for it in range(iterations + 1):
        # Two chord-Newton steps onto f = iso along the field's gradient, evaluated once (with
        # the first value): a gradient costs three values; each step is capped at a cell, over
        # which the gradient's direction hardly changes.
        fv, gv = field.value_and_gradient(V)
        g2 = np.einsum("ij,ij->i", gv, gv)
        inv = 1.0 / np.where(g2 > 0, g2, np.inf)
        cap = field.spacing / np.sqrt(np.maximum(g2, 1e-300))
        for j in range(2):
            step = np.clip(((fv if j == 0 else field(V)) - field.iso) * inv, -cap, cap)
            V -= step[:, None] * gv
        if it == iterations:
            break
        n = gv / np.maximum(np.sqrt(g2)[:, None], 1e-300)
        d = (Adj @ V) / deg[:, None] - V
        d -= np.einsum("ij,ij->i", d, n)[:, None] * n
        V += 0.5 * d
    return V


def level_set_mesh(field: IndicatorField, target_vertices: int | None = None, *, relax: int = 8):
    """Closed triangle mesh of the level set ``f = field.iso``, outward oriented.

    Parameters
    ----------
    field : IndicatorField
    target_vertices : int, optional
        Wanted vertex count (about): the field is resampled (cubic) on a grid of matching
        spacing before marching cubes.  Default: the field's own grid.
    relax : int
        Tangential relaxation steps (each followed by a projection onto the level set).

    Returns
    -------
    V : (n, 3) float64
    F : (m, 3) int64
        The largest connected piece (small blobs from stray data are dropped).
    """
    from skimage.measure import marching_cubes

    vol, h, origin = field.values, field.spacing, field.origin
    if target_vertices is not None:
        V0, F0, *_ = marching_cubes(vol, field.iso, spacing=(h, h, h))
        scale = np.sqrt(max(V0.shape[0], 1) / max(int(target_vertices), 4))
        # Sampled coarser than its own grid, the indicator's step (about h wide) aliases; the
        # projection in the relaxation puts the vertices back on the fine level set.
        if abs(scale - 1.0) > 0.05:
            h2 = h * scale
            axes = [origin[k] + h2 * np.arange(int(np.floor((vol.shape[k] - 1) * h / h2)) + 1) for k in range(3)]
            X = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
            vol = field(X).reshape(tuple(a.size for a in axes))
            h = h2
    # Keep level values off the grid nodes: an exact hit gives coincident vertices.
    vol = np.where(vol == field.iso, field.iso + 1e-9, vol)
    V, F, *_ = marching_cubes(vol, field.iso, spacing=(h, h, h), allow_degenerate=False)
    V = V.astype(np.float64) + origin
    F = F.astype(np.int64)
    if F.shape[0] == 0:
        raise InputError("implicit template: the level set is empty (are the normals oriented?)")
    V, F = _largest_component(V, F)
    if enclosed_volume(V, F) < 0:  # outward: positive enclosed volume
        F = F[:, ::-1].copy()
    if relax:
        V = _relax(V, F, field, int(relax))
    return V, F


def _surface_area(P, N, a, options, *, samples: int = AREA_SAMPLES, cells: int = AREA_CELLS) -> float:
    """Area of the level set of a coarse field through at most ``samples`` of the points.

    Only the vertex count of the template depends on it: measured on the synthetic benchmark
    scans, 16 to 128 cells give areas within 0.8 % of each other (the points' own k-NN areas
    overestimate it by 18 %: noise and the scan lattice).
    """
    from .surface import TriMesh

    step = max(int(np.ceil(P.shape[0] / int(samples))), 1)
    # every step-th point stands for step points' area (the splatted normal field keeps its integral)
    field = indicator_field(P[::step], N[::step], cells=cells, areas=a[::step] * step, **options)
    V, F = level_set_mesh(field, None, relax=0)
    return float(TriMesh(V, F).face_areas.sum())


def implicit_template(points, normals, target_vertices: int | None = None, *, edge_length: float | None = None,
                      smooth: int = TEMPLATE_SMOOTHING, **options):
    """Closed, outward-oriented template ``TriMesh`` through oriented points.

    Parameters
    ----------
    points : (m, 3) float64
    normals : (m, 3) float64
        Unit normals oriented outward (toward the sensors).
    target_vertices : int, optional
        About how many vertices (default: the field's own grid).
    edge_length : float, optional
        Wanted mean edge length in metres instead of a vertex count.
    smooth : int
        Taubin iterations (:func:`taubin_smooth`).  A template is a rest shape, and the
        estimators' priors act on the displacement from it, so roughness left in the template
        (the level set follows the noisy points at the grid scale) would be kept instead of
        averaged away by the data.
    **options
        Passed to :func:`indicator_field` (e.g. ``sigma``, the points' noise).  With a vertex
        count or edge length, ``cells`` is the *fewest* grid cells across the data (default
        :data:`MIN_CELLS`): the field is solved once, on the grid whose marching cubes give
        the wanted count (finer than ``cells`` when needed, down to twice the point spacing).
    """
    from .surface import TriMesh

    # once: the field and the spacing floor below use the valid samples and their areas
    P, N, a = _oriented_samples(points, normals, options.pop("areas", None))
    counted = not ((edge_length is None and target_vertices is None) or "spacing" in options)
    cells = options.pop("cells", MIN_CELLS if counted else DEFAULT_CELLS)
    if not counted:
        field = indicator_field(P, N, cells=cells, areas=a, **options)
    else:
        # Marching cubes gives about MC_VERTICES_PER_CELL_AREA vertices per h^2 of surface, so
        # the wanted vertex count sets the grid: one solve at that spacing, not a finer field
        # resampled (same fitted surfaces, half the template's time; benchmarks.md).
        area = _surface_area(P, N, a, options)
        if edge_length is not None:
            # An equilateral mesh of area A and edge e has about 2 A / (sqrt(3) e^2) vertices.
            target_vertices = max(int(2.0 * area / (np.sqrt(3.0) * as_positive(edge_length, "edge_length") ** 2)), 12)
        extent = float(np.ptp(P, axis=0).max())
        h = np.sqrt(MC_VERTICES_PER_CELL_AREA * area / max(int(target_vertices), 12))
        # At least `cells` across (shape fidelity of coarse meshes), at most MAX_CELLS, and never
        # finer than twice the point spacing (every cell near the surface must hold samples).
        h = max(min(h, extent / int(cells)), extent / MAX_CELLS, 2.0 * float(np.sqrt(np.median(a))))
        field = indicator_field(P, N, spacing=float(h), areas=a, **options)
    V, F = level_set_mesh(field, target_vertices)
    if smooth:
        V = taubin_smooth(V, F, int(smooth))
    return TriMesh(V, F)
