"""Deformation energies of Appendix A on triangle meshes (linear finite elements).

Every energy returns a symmetric positive semidefinite ``scipy.sparse.csr_matrix`` ``K`` with

    1/2 u^T K u  ~  1/2 * E_q(u),

where ``E_q`` is the order-``q`` deformation energy (32) of the paper, i.e.

* membrane (q = 1):   u^T K u ~ integral w |grad u|^2
* thin plate (q = 2): u^T K u ~ integral w |Hess u|_F^2 = integral w (u_xx^2 + 2 u_xy^2 + u_yy^2),

so that ``E(u) = 1/2 u^T K u + P(u)`` is the paper's (8).  ``u : (n,)`` holds one value per
vertex, and the vertex order of ``V`` *is* the state order: nothing here reorders, merges or
drops vertices.  A vertex that no (non-degenerate) face uses gets an all-zero row and column.

Conventions
-----------
* Positive semidefinite sign: ``cotan_laplacian`` is ``-`` (weak Laplace-Beltrami), i.e. the
  linear-FEM stiffness matrix, with positive diagonal.
* Degenerate faces: a face whose doubled area is at most ``1e-12 * (longest edge)^2`` is treated
  as having zero area; it contributes nothing to any matrix (no NaN, no inf).
* Gradients are stacked by component: rows ``[0, m)`` hold d/dx of every face, ``[m, 2m)`` d/dy,
  ``[2m, 3m)`` d/dz (the libigl / gpytoolbox layout).

References
----------
Szeliski & Terzopoulos, Appendix A, eqs. (32)-(34).
Pinkall & Polthier 1993 (cotangent formula); Meyer, Desbrun, Schroeder & Barr 2003 (mixed
Voronoi areas); Stein, Grinspun, Wardetzky & Jacobson 2018, "Natural boundary conditions for
smoothing in geometry processing" (mixed-FEM Hessian energy).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from .errors import InputError
from .validate import as_faces, as_vertices

__all__ = [
    "face_areas",
    "face_normals",
    "vertex_normals",
    "boundary_edges",
    "boundary_vertices",
    "gradient_operator",
    "cotan_laplacian",
    "mass_matrix",
    "membrane_energy",
    "thin_plate_energy",
]

# Doubled area below this fraction of the squared longest edge is rounding noise, not a triangle.
_DEGENERATE_RTOL = 1e-12
_MASS_KINDS = ("voronoi", "barycentric", "full")
_THIN_PLATE_KINDS = ("auto", "bilaplacian", "hessian")
_WEIGHT_LOCATIONS = ("auto", "faces", "vertices")


# ----------------------------------------------------------------------------------------------
# validation and per-face geometry (private)
# ----------------------------------------------------------------------------------------------

# Corner a's successors in the face: NEXT[a] = a + 1, PREV[a] = a + 2 (mod 3).
_NEXT = [1, 2, 0]
_PREV = [2, 0, 1]


def _mesh(V, F) -> tuple[np.ndarray, np.ndarray]:
    V = as_vertices(V)
    F = as_faces(F, V.shape[0])
    return V, F


def _faces_only(F) -> np.ndarray:
    # Topology-only helpers have no vertex count; any non-negative index is acceptable.
    return as_faces(F, np.iinfo(np.int64).max)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    # np.cross is several times slower than this on millions of rows.
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1]
    out[..., 1] = a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2]
    out[..., 2] = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    return out


class _Geometry:
    """Per-face quantities shared by the operators (computed once per call).

    ``E[:, a]`` is the edge opposite corner ``a``, oriented ``F[:, a+1] -> F[:, a+2]``; ``N`` the
    unnormalised normal with ``|N| = dblA = 2 * area`` (``dblA = 0`` and ``N = 0`` on degenerate
    faces, ``ok`` False there).
    """

    def __init__(self, V: np.ndarray, F: np.ndarray):
        self.n, self.m = V.shape[0], F.shape[0]
        self.F = F
        P = V[F]  # (m, 3 corners, 3 xyz)
        self.E = P[:, _PREV] - P[:, _NEXT]
        N = _cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0])
        dblA = np.sqrt(np.einsum("fx,fx->f", N, N))
        self.l2 = np.einsum("fax,fax->fa", self.E, self.E)
        lmax2 = self.l2.max(axis=1) if self.m else np.zeros(0)
        self.ok = dblA > _DEGENERATE_RTOL * lmax2
        self.dblA = np.where(self.ok, dblA, 0.0)
        self.N = np.where(self.ok[:, None], N, 0.0)
        self._inv_dblA = np.where(self.ok, 1.0 / np.where(self.ok, dblA, 1.0), 0.0)

    @property
    def area(self) -> np.ndarray:
        return 0.5 * self.dblA

    def cot(self) -> np.ndarray:
        """``cot[:, a]``: cotangent of the angle at corner ``a`` (0 on degenerate faces)."""
        # The angle at a lies between the edges opposite a+1 and a+2: cot = -<E_b, E_c> / (2A).
        dots = -np.einsum("fax,fax->fa", self.E[:, _NEXT], self.E[:, _PREV])
        return dots * self._inv_dblA[:, None]

    def hat_gradients(self) -> np.ndarray:
        """``g[f, a]``: gradient of corner ``a``'s hat function on face ``f``, ``(m, 3, 3)``."""
        # n/(2A) x e_a = N x e_a / |N|^2: from edge e_a towards corner a, length 1/height.
        return _cross(self.N[:, None, :], self.E) * (self._inv_dblA**2)[:, None, None]

    def unit_normals(self) -> np.ndarray:
        return self.N * self._inv_dblA[:, None]

    def voronoi_corner_areas(self) -> np.ndarray:
        """Mixed-Voronoi area of every corner, ``(m, 3)`` (Meyer et al. 2003)."""
        cot = self.cot()
        l2 = self.l2
        # Voronoi part of corner a: (|e_b|^2 cot_b + |e_c|^2 cot_c) / 8, e_b, e_c the edges at a.
        voronoi = (l2[:, _NEXT] * cot[:, _NEXT] + l2[:, _PREV] * cot[:, _PREV]) / 8.0
        obtuse = cot < 0  # angle > 90 degrees: the circumcentre leaves the triangle
        fallback = np.where(obtuse, self.area[:, None] / 2.0, self.area[:, None] / 4.0)
        return np.where(obtuse.any(axis=1)[:, None], fallback, voronoi)

    def vertex_sum(self, values: np.ndarray) -> np.ndarray:
        """Sum per-face ``(m,)`` or per-corner ``(m, 3)`` values onto the vertices, ``(n,)``."""
        vals = np.broadcast_to(values.reshape(self.m, -1), (self.m, 3))
        return np.bincount(self.F.ravel(), weights=vals.ravel(), minlength=self.n)


def _edge_multiplicity(F: np.ndarray) -> np.ndarray:
    """``count[f, c]``: number of faces sharing edge ``F[f, c] -- F[f, c+1]``, ``(m, 3)`` int64."""
    m = F.shape[0]
    if m == 0:
        return np.zeros((0, 3), dtype=np.int64)
    a, b = F, F[:, _NEXT]
    lo, hi = np.minimum(a, b).ravel(), np.maximum(a, b).ravel()
    key = lo * (int(hi.max()) + 1) + hi  # exact in int64 for any mesh that fits in memory
    order = np.argsort(key, kind="stable")
    sk = key[order]
    starts = np.flatnonzero(np.concatenate([[True], sk[1:] != sk[:-1]]))
    runs = np.diff(np.concatenate([starts, [sk.size]]))
    count = np.empty(sk.size, dtype=np.int64)
    count[order] = np.repeat(runs, runs)
    return count.reshape(m, 3)


def _symmetric_csr(K) -> sp.csr_matrix:
    K = sp.csr_matrix(K)
    K = (K + K.T.tocsr()) * 0.5  # a + b == b + a in IEEE arithmetic: exactly symmetric
    K = sp.csr_matrix(K)
    K.sort_indices()
    return K


def _weights(weights, n: int, m: int, weights_at: str, name: str = "weights"):
    """Normalise ``weights`` to ``(location, array)`` with location in {"scalar", "faces", "vertices"}."""
    if weights_at not in _WEIGHT_LOCATIONS:
        raise InputError(f"weights_at: expected one of {_WEIGHT_LOCATIONS}, got {weights_at!r}")
    if weights is None:
        return "scalar", np.ones(1)
    try:
        w = np.array(weights, dtype=np.float64, copy=True)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name}: expected None, a number or a numeric array, got {type(weights).__name__} ({exc})") from None
    if w.ndim == 0:
        loc = "scalar"
        w = w.reshape(1)
    elif w.ndim == 1:
        if weights_at == "faces":
            want = m
        elif weights_at == "vertices":
            want = n
        elif w.shape[0] == m == n:
            raise InputError(
                f"{name}: length {n} matches both the vertex and the face count; "
                "pass weights_at='faces' or weights_at='vertices'"
            )
        else:
            want = m if w.shape[0] == m else n
        if w.shape[0] != want or (weights_at == "auto" and w.shape[0] not in (m, n)):
            raise InputError(
                f"{name}: expected a scalar, shape ({m},) per face or ({n},) per vertex, got shape {w.shape}"
                + ("" if weights_at == "auto" else f" (weights_at={weights_at!r})")
            )
        loc = "faces" if want == m else "vertices"
    else:
        raise InputError(f"{name}: expected a scalar or a 1-D array, got shape {w.shape}")
    if not np.isfinite(w).all() or (w < 0).any():
        raise InputError(f"{name}: every weight must be finite and >= 0 (min {np.nanmin(w)!r})")
    return loc, w


def _face_weights(weights, V, F, weights_at) -> np.ndarray:
    """Per-face weights ``(m,)``; per-vertex weights are averaged over each face's corners."""
    n, m = V.shape[0], F.shape[0]
    loc, w = _weights(weights, n, m, weights_at)
    if loc == "scalar":
        return np.full(m, w[0])
    if loc == "vertices":
        return w[F].mean(axis=1)
    return w


def _vertex_weights(weights, V, F, dblA, weights_at) -> np.ndarray:
    """Per-vertex weights ``(n,)`` for energies whose stencils are centred on vertices.

    Per-face weights become the area-weighted *harmonic* mean over each vertex's faces (stiffnesses
    in series): smooth weights are barely changed, but a vertex touching any face of weight 0 gets
    weight 0, so a band of zero-weight faces cuts every stencil that straddles it.
    """
    n, m = V.shape[0], F.shape[0]
    loc, w = _weights(weights, n, m, weights_at)
    if loc == "scalar":
        return np.full(n, w[0])
    if loc == "vertices":
        return w
    cut = np.bincount(F[w == 0].ravel(), minlength=n) > 0
    area = _vertex_incidence_sum(F, dblA, n)
    inv = _vertex_incidence_sum(F, np.where(w > 0, dblA / np.where(w > 0, w, 1.0), 0.0), n)
    out = np.where(inv > 0, area / np.where(inv > 0, inv, 1.0), 0.0)
    out[cut] = 0.0
    return out


def _tangent_frames(V: np.ndarray, F: np.ndarray, N: np.ndarray) -> np.ndarray:
    """Orthonormal tangent bases ``T : (n, 3, 2)`` of each vertex's (area-weighted) tangent plane.

    The plane normal is the dominant eigenvector of ``sum_f A_f n_f n_f^T`` over the vertex's
    faces, which ignores face orientation (scans are not always consistently oriented).  On a flat
    mesh the frame spans exactly the mesh plane.
    """
    n = V.shape[0]
    dblA = np.linalg.norm(N, axis=1)
    outer = np.einsum("fi,fj->fij", N, N) / np.where(dblA > 0, dblA, 1.0)[:, None, None]
    C = np.zeros((n, 3, 3))
    for a in range(3):
        _scatter_add33(C, F[:, a], outer)
    _, vecs = np.linalg.eigh(C)  # ascending eigenvalues: the two smallest span the tangent plane
    return vecs[:, :, :2]


def _scatter_add33(C: np.ndarray, idx: np.ndarray, vals: np.ndarray) -> None:
    # np.add.at is slow on millions of rows; nine bincounts are not.
    n = C.shape[0]
    for i in range(3):
        for j in range(3):
            C[:, i, j] += np.bincount(idx, weights=vals[:, i, j], minlength=n)


# ----------------------------------------------------------------------------------------------
# small geometric helpers
# ----------------------------------------------------------------------------------------------


def face_areas(V, F) -> np.ndarray:
    """Area of every face.

    Parameters
    ----------
    V : (n, 3) float64
        Vertex positions (2-D input is padded with z = 0).
    F : (m, 3) int64
        Triangles as vertex indices.

    Returns
    -------
    A : (m,) float64
        Face areas; 0 for degenerate faces (see module notes).
    """
    V, F = _mesh(V, F)
    _, _, dblA, _ = _face_geometry(V, F)
    return 0.5 * dblA


def face_normals(V, F) -> np.ndarray:
    """Unit normal of every face, right-handed with respect to the corner order ``F[f]``.

    Returns
    -------
    N : (m, 3) float64
        ``(V1 - V0) x (V2 - V0)`` normalised; the zero vector for degenerate faces.
    """
    V, F = _mesh(V, F)
    _, N, dblA, ok = _face_geometry(V, F)
    return np.where(ok[:, None], N / np.where(ok, dblA, 1.0)[:, None], 0.0)


def vertex_normals(V, F) -> np.ndarray:
    """Area-weighted unit vertex normals.

    Returns
    -------
    N : (n, 3) float64
        ``normalize(sum_f area_f * n_f)`` over the faces of each vertex; the zero vector for
        vertices used by no non-degenerate face (or whose face normals cancel exactly).
    """
    V, F = _mesh(V, F)
    n = V.shape[0]
    _, N, _, ok = _face_geometry(V, F)
    N = np.where(ok[:, None], N, 0.0)  # |N| = 2 A, so summing N is area weighting
    S = np.column_stack([_vertex_incidence_sum(F, N[:, c], n) for c in range(3)])
    norm = np.linalg.norm(S, axis=1)
    return np.where(norm[:, None] > 0, S / np.where(norm > 0, norm, 1.0)[:, None], 0.0)


def boundary_edges(F) -> np.ndarray:
    """Edges used by exactly one face, oriented as in that face.

    Parameters
    ----------
    F : (m, 3) int64
        Triangles.

    Returns
    -------
    E : (b, 2) int64
        Boundary edges ``[i, j]`` in face order (face index, then corner), so for a consistently
        oriented mesh they chain into loops.  Non-manifold edges (3 or more faces) are not
        boundary.  Empty (0, 2) for a closed mesh.
    """
    F = _faces_only(F)
    E = F[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2)
    if E.shape[0] == 0:
        return np.zeros((0, 2), dtype=np.int64)
    _, inverse, counts = np.unique(np.sort(E, axis=1), axis=0, return_inverse=True, return_counts=True)
    return E[counts[inverse.ravel()] == 1].copy()


def boundary_vertices(F) -> np.ndarray:
    """Sorted indices ``(k,) int64`` of the vertices on a boundary edge (empty if closed)."""
    return np.unique(boundary_edges(F)).astype(np.int64)


def gradient_operator(V, F) -> sp.csr_matrix:
    """Per-face gradient of the piecewise-linear function with vertex values ``u``.

    Parameters
    ----------
    V : (n, 3) float64
    F : (m, 3) int64

    Returns
    -------
    G : (3m, n) csr_matrix, float64
        ``(G @ u).reshape(3, m).T`` is the gradient of ``u`` on every face (a vector in the
        face's plane); rows ``[c*m, (c+1)*m)`` hold component ``c``.  Degenerate faces get zero
        rows.  ``G.T @ diag(tile(area, 3)) @ G`` equals :func:`cotan_laplacian`.

    Notes
    -----
    ``grad phi_a = n_f x e_a / (2 A_f)`` with ``e_a`` the edge opposite corner ``a``.
    """
    V, F = _mesh(V, F)
    n, m = V.shape[0], F.shape[0]
    E, N, dblA, ok = _face_geometry(V, F)
    g = _hat_gradients(E, N, dblA, ok)  # (m, 3 corners, 3 xyz)
    rows = (np.arange(3)[None, None, :] * m + np.arange(m)[:, None, None]) + np.zeros((1, 3, 1), dtype=np.int64)
    cols = np.broadcast_to(F[:, :, None], (m, 3, 3))
    G = sp.csr_matrix((g.ravel(), (rows.ravel(), cols.ravel())), shape=(3 * m, n))
    G.sum_duplicates()
    return G


def _test_gradient_flux(F, E, N, dblA, ok, g) -> np.ndarray:
    """``beta[f, a] = -A_f grad phi_a + 1/2 sum_{boundary edges e of f at a} |e| nu_e``, (m, 3, 3).

    Summed over the faces of vertex k, ``beta . grad u_f`` is the integration by parts of
    ``integral phi_k d_p d_q u`` *including* the boundary term (``nu_e``: outward conormal).  On a
    flat mesh the sum of beta over a vertex star vanishes exactly (discrete divergence theorem),
    which is why affine functions have zero weak Hessian at every vertex, boundary ones included.
    """
    m = F.shape[0]
    area = 0.5 * dblA
    beta = -area[:, None, None] * g
    if m == 0:
        return beta
    Nhat = N * np.where(ok, 1.0 / np.where(ok, dblA, 1.0), 0.0)[:, None]
    # Edge c runs F[:, c] -> F[:, c+1]; with counter-clockwise corners e x n points outwards.
    E_dir = np.roll(E, -2, axis=1)  # E_dir[:, c] = V[F[:, c+1]] - V[F[:, c]]
    half_flux = 0.5 * np.cross(E_dir, Nhat[:, None, :])
    edge_keys = np.sort(F[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2), axis=1)
    _, inverse, counts = np.unique(edge_keys, axis=0, return_inverse=True, return_counts=True)
    on_boundary = (counts[inverse.ravel()] == 1).reshape(m, 3)
    half_flux = np.where(on_boundary[:, :, None], half_flux, 0.0)
    # Edge c touches corners c and c+1.
    return beta + half_flux + np.roll(half_flux, 1, axis=1)


def _hat_gradients(E, N, dblA, ok) -> np.ndarray:
    """``g[f, a]`` = gradient of the hat function of corner ``a`` on face ``f``, ``(m, 3, 3)``."""
    # n/(2A) x e_a = N x e_a / |N|^2 ; it points from edge e_a towards corner a with length 1/height.
    scale = np.where(ok, 1.0 / np.where(ok, dblA, 1.0) ** 2, 0.0)
    return np.cross(N[:, None, :], E) * scale[:, None, None]


# ----------------------------------------------------------------------------------------------
# Laplacian and mass
# ----------------------------------------------------------------------------------------------


def _cotan_assembly(V: np.ndarray, F: np.ndarray, face_scale: np.ndarray | None) -> sp.csr_matrix:
    n = V.shape[0]
    E, _, dblA, ok = _face_geometry(V, F)
    keep = ok if face_scale is None else ok & (face_scale > 0)
    half_cot = 0.5 * _cotangents(E[keep], dblA[keep], ok[keep])
    if face_scale is not None:
        half_cot *= face_scale[keep, None]
    Fk = F[keep]
    # The corner-a cotangent weights the edge opposite a, i.e. (F[:, a+1], F[:, a+2]).
    i = np.roll(Fk, -1, axis=1).ravel()
    j = np.roll(Fk, -2, axis=1).ravel()
    w = half_cot.ravel()
    diag = np.bincount(i, weights=w, minlength=n) + np.bincount(j, weights=w, minlength=n)
    rows = np.concatenate([i, j, np.arange(n)])
    cols = np.concatenate([j, i, np.arange(n)])
    vals = np.concatenate([-w, -w, diag])
    return _symmetric_csr(sp.coo_matrix((vals, (rows, cols)), shape=(n, n)))


def cotan_laplacian(V, F) -> sp.csr_matrix:
    """Cotangent Laplacian: the linear-FEM stiffness matrix of the Dirichlet energy.

    Parameters
    ----------
    V : (n, 3) float64
        Vertex positions (the state order; never reordered).
    F : (m, 3) int64
        Triangles.  Obtuse faces are fine; degenerate faces contribute nothing.

    Returns
    -------
    L : (n, n) csr_matrix, float64
        Symmetric positive semidefinite, ``L[i, j] = -1/2 (cot alpha_ij + cot beta_ij)`` for an
        edge ``ij`` and ``L[i, i] = -sum_j L[i, j]``, so that
        ``1/2 u^T L u = 1/2 * integral |grad u|^2`` over the piecewise-linear surface exactly.
        Sign convention: ``L = -`` (weak Laplace-Beltrami operator); constants are in the null
        space (of dimension = number of connected components, plus unused vertices).

    References
    ----------
    Pinkall & Polthier 1993; the membrane term (m = 1) of the paper's (32).
    """
    V, F = _mesh(V, F)
    return _cotan_assembly(V, F, None)


def mass_matrix(V, F, kind: str = "voronoi") -> sp.csr_matrix:
    """Finite-element mass matrix.

    Parameters
    ----------
    V : (n, 3) float64
    F : (m, 3) int64
    kind : {"voronoi", "barycentric", "full"}
        ``"voronoi"``: lumped mixed-Voronoi areas of Meyer et al. 2003 (the Voronoi cell of each
        corner on non-obtuse faces; on an obtuse face A/2 to the obtuse corner, A/4 to the others).
        ``"barycentric"``: lumped, A/3 to each corner.
        ``"full"``: consistent linear-FEM mass, A/6 on the diagonal and A/12 off it.

    Returns
    -------
    M : (n, n) csr_matrix, float64
        Symmetric positive semidefinite, ``u^T M u ~ integral u^2``; every kind sums to the total
        area.  The lumped kinds are diagonal and positive for every vertex of a non-degenerate
        face (zero for vertices no such face uses).
    """
    V, F = _mesh(V, F)
    if kind not in _MASS_KINDS:
        raise InputError(f"kind: expected one of {_MASS_KINDS}, got {kind!r}")
    n = V.shape[0]
    E, _, dblA, ok = _face_geometry(V, F)
    area = 0.5 * dblA
    if kind == "full":
        a = np.broadcast_to(area[:, None, None] / 12.0, (F.shape[0], 3, 3)) * (1.0 + np.eye(3))
        rows = np.broadcast_to(F[:, :, None], a.shape)
        cols = np.broadcast_to(F[:, None, :], a.shape)
        return _symmetric_csr(sp.coo_matrix((a.ravel(), (rows.ravel(), cols.ravel())), shape=(n, n)))
    if kind == "barycentric":
        corner = np.repeat(area[:, None] / 3.0, 3, axis=1)
    else:
        corner = _mixed_voronoi_corner_areas(E, dblA, ok)
    return sp.diags(_vertex_incidence_sum(F, corner, n), format="csr")


def _mixed_voronoi_corner_areas(E, dblA, ok) -> np.ndarray:
    cot = _cotangents(E, dblA, ok)
    l2 = np.einsum("fax,fax->fa", E, E)
    # Voronoi part of corner a: (|e_b|^2 cot_b + |e_c|^2 cot_c) / 8 (e_b, e_c: edges at a).
    voronoi = (np.roll(l2, -1, axis=1) * np.roll(cot, -1, axis=1) + np.roll(l2, -2, axis=1) * np.roll(cot, -2, axis=1)) / 8.0
    area = 0.5 * dblA
    obtuse = cot < 0  # angle > 90 degrees
    any_obtuse = obtuse.any(axis=1)
    fallback = np.where(obtuse, area[:, None] / 2.0, area[:, None] / 4.0)
    return np.where(any_obtuse[:, None], fallback, voronoi)


# ----------------------------------------------------------------------------------------------
# energies
# ----------------------------------------------------------------------------------------------


def membrane_energy(V, F, weights=None, *, weights_at: str = "auto") -> sp.csr_matrix:
    """Membrane (first-order, "tension") stiffness on a triangle mesh.

    Parameters
    ----------
    V : (n, 3) float64
    F : (m, 3) int64
    weights : None, float, (m,) or (n,) float64, optional
        Tension ``w_1`` of (32); non-negative.  Per-face arrays are used as is; per-vertex arrays
        are averaged over each face's three corners.  ``w = 0`` on a band of faces lets ``u``
        jump across it (the two sides decouple).
    weights_at : {"auto", "faces", "vertices"}
        Where a 1-D ``weights`` lives; only needed when ``n == m`` makes the length ambiguous.

    Returns
    -------
    K : (n, n) csr_matrix, float64
        ``K = sum_f w_f area_f G_f^T G_f`` (``G_f``: face gradient), symmetric PSD, with
        ``1/2 u^T K u = 1/2 * integral w |grad u|^2`` exactly for piecewise-linear ``u``.
        Constants are in the null space on every mesh.  Natural (free) boundary conditions.

    References
    ----------
    Paper eq. (32) with q = 1 (and (34), m = 1, for the Euler-Lagrange operator).
    """
    V, F = _mesh(V, F)
    w = _face_weights(weights, V, F, weights_at)
    return _cotan_assembly(V, F, w)


def thin_plate_energy(V, F, weights=None, kind: str = "auto", *, weights_at: str = "auto") -> sp.csr_matrix:
    """Thin-plate (second-order, "rigidity") stiffness on a triangle mesh.

    Parameters
    ----------
    V : (n, 3) float64
    F : (m, 3) int64
    weights : None, float, (n,) or (m,) float64, optional
        Rigidity ``w_2`` of (32); non-negative.  Both discretisations below are sums of
        vertex-centred stencils, so weights live on vertices: per-vertex arrays are used as is,
        per-face arrays become the area-weighted harmonic mean over each vertex's faces (0 if any
        of them is 0, so a band of zero-weight faces decouples the two sides).
    kind : {"auto", "bilaplacian", "hessian"}
        ``"bilaplacian"``: ``K = L^T diag(w / M) L`` (``L`` cotan Laplacian, ``M`` lumped
        mixed-Voronoi mass), i.e. ``u^T K u ~ integral w (Lap u)^2``.  On a closed surface this
        is the right thin plate (for smooth ``w`` on a flat torus it equals ``integral |Hess u|^2``;
        on a curved closed surface ``integral (Lap u)^2 = integral |Hess u|^2 + integral K_gauss |grad u|^2``).
        Its null space is the constants (per component).  On a mesh with boundary it is *wrong*:
        its boundary rows impose a zero-normal-derivative condition, so affine functions are
        penalised and the energy of a generic smooth ``u`` grows like 1/h under refinement.
        ``"hessian"``: the mixed-FEM Hessian energy of Stein et al. 2018 with *natural (free)
        boundary conditions*: ``u^T K u = sum_{k interior} (w_k / M_k) |H_k u|_F^2`` where
        ``(H_k u)_{pq} = -sum_{f ni k} A_f (T_k^T grad phi_k)_p (T_k^T grad u)_q`` is the weak
        (integrated) Hessian at vertex ``k`` in an orthonormal frame ``T_k`` of its tangent
        plane, and boundary vertices carry no Hessian (their test functions would need the
        boundary term of the integration by parts).  On a flat mesh, with or without boundary,
        it is exactly Stein et al.'s energy and kills every affine function exactly; on the flat
        triangulated square its null space is exactly {1, x, y}.  On curved meshes the tangent
        projection makes ``H_k u / M_k`` approximate the covariant Hessian.  The energy misses
        the boundary vertices' cells, an O(h) error near the boundary.
        ``"auto"``: ``"bilaplacian"`` if the mesh has no boundary edge, else ``"hessian"``.
    weights_at : {"auto", "faces", "vertices"}
        Where a 1-D ``weights`` lives; only needed when ``n == m``.

    Returns
    -------
    K : (n, n) csr_matrix, float64
        Symmetric PSD with ``1/2 u^T K u ~ 1/2 * integral w |Hess u|_F^2``.

    References
    ----------
    Paper eq. (32) with q = 2 (multinomial weights give ``u_xx^2 + 2 u_xy^2 + u_yy^2``), (34).
    Stein, Grinspun, Wardetzky & Jacobson 2018 (mixed FEM, natural boundary conditions).
    """
    V, F = _mesh(V, F)
    if kind not in _THIN_PLATE_KINDS:
        raise InputError(f"kind: expected one of {_THIN_PLATE_KINDS}, got {kind!r}")
    n = V.shape[0]
    E, N, dblA, ok = _face_geometry(V, F)
    w = _vertex_weights(weights, V, F, dblA, weights_at)
    mass = _vertex_incidence_sum(F, _mixed_voronoi_corner_areas(E, dblA, ok), n)
    if kind == "auto":
        kind = "bilaplacian" if F.shape[0] and boundary_edges(F).shape[0] == 0 else "hessian"
    if kind == "bilaplacian":
        c = np.where(mass > 0, w / np.where(mass > 0, mass, 1.0), 0.0)
        L = _cotan_assembly(V, F, None)
        return _symmetric_csr(L.T @ (sp.diags(c) @ L))
    c = np.where(mass > 0, w / np.where(mass > 0, mass, 1.0), 0.0)
    H = _weak_hessian(V, F, E, N, dblA, ok, row_mask=c > 0)
    Hs = sp.diags(np.repeat(np.sqrt(c), 4)) @ H
    return _symmetric_csr(Hs.T @ Hs)


def _weak_hessian(V, F, E, N, dblA, ok, row_mask) -> sp.csr_matrix:
    """Weak Hessian ``H : (4n, n)``, row ``4k + 2p + q`` = entry ``(p, q)`` of the 2x2 weak
    Hessian at vertex ``k`` in its tangent frame; only vertices with ``row_mask`` get rows."""
    n = V.shape[0]
    T = _tangent_frames(V, F, np.where(ok[:, None], N, 0.0))
    g = _hat_gradients(E, N, dblA, ok)
    beta = _test_gradient_flux(F, E, N, dblA, ok, g)
    # Only (face, corner) pairs whose corner vertex carries a Hessian row are needed.
    f_idx, a_idx = np.nonzero(ok[:, None] & row_mask[F])
    k = F[f_idx, a_idx]
    Tk = T[k]
    # s[r, b, q] = T_k^T grad phi_b on face f, for the corner-a vertex k of pair r.
    s = np.einsum("rxq,rbx->rbq", Tk, g[f_idx])
    t = np.einsum("rxp,rx->rp", Tk, beta[f_idx, a_idx])
    # (H_k u)_{pq} = sum_f (T^T beta_{f,k})_p (T^T grad u_f)_q, grad u_f = sum_b grad phi_b u_b.
    vals = t[:, None, :, None] * s[:, :, None, :]  # (r, b, p, q)
    rows = 4 * k[:, None, None, None] + 2 * np.arange(2)[None, None, :, None] + np.arange(2)[None, None, None, :]
    rows = np.broadcast_to(rows, vals.shape)
    cols = np.broadcast_to(F[f_idx][:, :, None, None], vals.shape)
    idx = np.int32 if 4 * n < np.iinfo(np.int32).max else np.int64
    H = sp.csr_matrix(
        (vals.ravel(), (rows.ravel().astype(idx), cols.ravel().astype(idx))), shape=(4 * n, n)
    )
    H.sum_duplicates()
    return H
