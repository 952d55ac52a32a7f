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
smoothing in geometry processing" (why the thin plate on open meshes must not be the bilaplacian).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from .errors import InputError
from .validate import as_faces, as_vertices

__all__ = [
    "face_areas",
    "enclosed_volume",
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
        self._cot = None

    @property
    def area(self) -> np.ndarray:
        return 0.5 * self.dblA

    def cot(self) -> np.ndarray:
        """``cot[:, a]``: cotangent of the angle at corner ``a`` (0 on degenerate faces)."""
        if self._cot is None:
            # The angle at a lies between the edges opposite a+1 and a+2: cot = -<E_b, E_c> / (2A).
            dots = -np.einsum("fax,fax->fa", self.E[:, _NEXT], self.E[:, _PREV])
            self._cot = dots * self._inv_dblA[:, None]
        return self._cot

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
        vals = np.broadcast_to(values if values.ndim == 2 else values[:, None], (self.m, 3))
        # float64 even when there are no faces (bincount would return int64 then).
        return np.bincount(self.F.ravel(), weights=vals.ravel(), minlength=self.n).astype(np.float64, copy=False)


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


def _has_boundary(F: np.ndarray) -> bool:
    """Whether some edge is used by exactly one face (cheaper than :func:`_edge_multiplicity`)."""
    if F.shape[0] == 0:
        return False
    a, b = F.ravel(), F[:, _NEXT].ravel()
    key = np.sort(np.minimum(a, b) * (int(F.max()) + 1) + np.maximum(a, b))
    single = np.ones(key.size, dtype=bool)
    same = key[1:] == key[:-1]
    single[1:] &= ~same
    single[:-1] &= ~same
    return bool(single.any())


def _symmetric_csr(K) -> sp.csr_matrix:
    """``(K + K^T) / 2`` as csr with sorted indices: exactly symmetric (a + b == b + a in IEEE)."""
    K = sp.csr_matrix(K)
    K.sum_duplicates()
    K.sort_indices()
    KT = K.T.tocsr()
    KT.sort_indices()
    if np.array_equal(K.indptr, KT.indptr) and np.array_equal(K.indices, KT.indices):
        # Same (symmetric) pattern: average the data arrays directly, no sparse addition.
        return sp.csr_matrix(((K.data + KT.data) * 0.5, K.indices, K.indptr), shape=K.shape)
    S = sp.csr_matrix((K + KT) * 0.5)
    S.sort_indices()
    return S


def _scale_rows(A: sp.csr_matrix, s: np.ndarray) -> sp.csr_matrix:
    """``diag(s) @ A`` without a sparse product."""
    A = sp.csr_matrix(A, copy=True)
    A.data *= np.repeat(s, np.diff(A.indptr))
    return A


def _weights(weights, n: int, m: int, weights_at: str, name: str = "weights"):
    """Normalise ``weights`` to ``(location, array)``, location in {"scalar", "faces", "vertices"}."""
    if weights_at not in _WEIGHT_LOCATIONS:
        raise InputError(f"weights_at: expected one of {_WEIGHT_LOCATIONS}, got {weights_at!r}")
    if weights is None:
        return "scalar", np.ones(1)
    try:
        w = np.array(weights, dtype=np.float64, copy=True)
    except (TypeError, ValueError) as exc:
        raise InputError(
            f"{name}: expected None, a number or a numeric array, got {type(weights).__name__} ({exc})"
        ) from None
    if w.ndim == 0:
        loc, w = "scalar", w.reshape(1)
    elif w.ndim == 1:
        if weights_at == "auto" and w.shape[0] == m == n:
            raise InputError(
                f"{name}: length {n} matches both the vertex and the face count; "
                "pass weights_at='faces' or weights_at='vertices'"
            )
        if weights_at == "auto":
            loc = "faces" if w.shape[0] == m else "vertices" if w.shape[0] == n else None
        else:
            loc = weights_at if w.shape[0] == (m if weights_at == "faces" else n) else None
        if loc is None:
            where = {"auto": f"({m},) per face or ({n},) per vertex", "faces": f"({m},) per face",
                     "vertices": f"({n},) per vertex"}[weights_at]
            raise InputError(f"{name}: expected a scalar or shape {where}, got shape {w.shape}")
    else:
        raise InputError(f"{name}: expected a scalar or a 1-D array, got shape {w.shape}")
    if not np.isfinite(w).all() or (w < 0).any():
        bad = np.flatnonzero(~np.isfinite(w) | (w < 0))
        raise InputError(
            f"{name}: every weight must be finite and >= 0; {bad.size} are not "
            f"(first: index {int(bad[0])} = {w[bad[0]]!r})"
        )
    return loc, w


def _face_weights(weights, geo: _Geometry, weights_at: str) -> np.ndarray:
    """Per-face weights ``(m,)``; per-vertex weights are averaged over each face's corners."""
    loc, w = _weights(weights, geo.n, geo.m, weights_at)
    if loc == "scalar":
        return np.full(geo.m, w[0])
    if loc == "vertices":
        return w[geo.F].mean(axis=1)
    return w


def _vertex_weights(loc: str, w: np.ndarray, geo: _Geometry, active: np.ndarray) -> np.ndarray:
    """Per-vertex weights ``(n,)`` for energies whose stencils are centred on vertices.

    Per-face weights become the area-weighted *harmonic* mean over each vertex's ``active``
    faces (stiffnesses in series), and 0 if any active face has weight 0: smooth weights barely
    change, while a band of zero-weight faces cuts every stencil that straddles it.
    """
    if loc == "scalar":
        return np.full(geo.n, w[0])
    if loc == "vertices":
        return w
    wa = np.where(active, w, 1.0)
    cut = np.bincount(geo.F[active & (w == 0)].ravel(), minlength=geo.n) > 0
    dblA = np.where(active, geo.dblA, 0.0)
    area = geo.vertex_sum(dblA)
    inv = geo.vertex_sum(np.where(wa > 0, dblA / np.where(wa > 0, wa, 1.0), 0.0))
    out = np.where(inv > 0, area / np.where(inv > 0, inv, 1.0), 0.0)
    out[cut] = 0.0
    return out


def _tangent_frames(geo: _Geometry) -> np.ndarray:
    """Orthonormal bases ``T : (n, 3, 2)`` of each vertex's tangent plane.

    The plane is orthogonal to the dominant eigenvector of ``sum_f A_f n_f n_f^T`` over the
    vertex's faces: the area-weighted normal direction, but independent of face orientation
    (scanned meshes are not always consistently oriented).  On a flat mesh it is the mesh plane.
    """
    nn = np.einsum("fi,fj->fij", geo.N, geo.N) * (0.5 * geo._inv_dblA)[:, None, None]  # A n n^T
    C = np.empty((geo.n, 3, 3))
    for i in range(3):
        for j in range(i, 3):
            C[:, i, j] = C[:, j, i] = geo.vertex_sum(nn[:, i, j])  # bincount: np.add.at is slow
    _, vecs = np.linalg.eigh(C)  # ascending eigenvalues: the two smallest span the tangent plane
    return vecs[:, :, :2]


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
    return _Geometry(*_mesh(V, F)).area


def enclosed_volume(V, F) -> float:
    """Signed volume enclosed by a closed mesh (divergence theorem: ``sum_f v0 . (v1 x v2) / 6``).

    Positive when the faces are wound counter-clockwise seen from outside (outward normals).

    Parameters
    ----------
    V : (n, 3) float64
    F : (m, 3) int64
    """
    V, F = _mesh(V, F)
    return float(np.einsum("ij,ij->i", V[F[:, 0]], _cross(V[F[:, 1]], V[F[:, 2]])).sum() / 6.0)


def face_normals(V, F) -> np.ndarray:
    """Unit normal of every face, right-handed with respect to the corner order ``F[f]``.

    Returns
    -------
    N : (m, 3) float64
        ``(V1 - V0) x (V2 - V0)`` normalised; the zero vector for degenerate faces.
    """
    return _Geometry(*_mesh(V, F)).unit_normals()


def vertex_normals(V, F) -> np.ndarray:
    """Area-weighted unit vertex normals.

    Returns
    -------
    N : (n, 3) float64
        ``normalize(sum_f area_f * n_f)`` over the faces of each vertex; the zero vector for a
        vertex used by no non-degenerate face (or whose face normals cancel exactly).
    """
    geo = _Geometry(*_mesh(V, F))
    S = np.column_stack([geo.vertex_sum(geo.N[:, c]) for c in range(3)])  # |N| = 2A: area weights
    norm = np.sqrt(np.einsum("vx,vx->v", S, S))
    return S * np.where(norm > 0, 1.0 / np.where(norm > 0, norm, 1.0), 0.0)[:, None]


def boundary_edges(F) -> np.ndarray:
    """Edges used by exactly one face, oriented as in that face.

    Parameters
    ----------
    F : (m, 3) int64
        Triangles.

    Returns
    -------
    E : (b, 2) int64
        Boundary edges ``[F[f, c], F[f, c+1]]`` in face order (face index, then corner), so on a
        consistently oriented mesh they chain into loops.  Non-manifold edges (three or more
        faces) are not boundary.  Shape (0, 2) for a closed mesh.
    """
    F = _faces_only(F)
    on_boundary = _edge_multiplicity(F) == 1
    return np.stack([F[on_boundary], F[:, _NEXT][on_boundary]], axis=1).reshape(-1, 2)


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
        rows.  ``G.T @ diags(tile(area, 3)) @ G`` equals :func:`cotan_laplacian`.

    Notes
    -----
    ``grad phi_a = n_f x e_a / (2 A_f)`` with ``e_a`` the edge opposite corner ``a``.
    """
    geo = _Geometry(*_mesh(V, F))
    m = geo.m
    g = geo.hat_gradients()  # (m, 3 corners, 3 xyz)
    rows = np.arange(3)[None, None, :] * m + np.arange(m)[:, None, None] + np.zeros((1, 3, 1), dtype=np.int64)
    cols = np.broadcast_to(geo.F[:, :, None], (m, 3, 3))
    G = sp.csr_matrix((g.ravel(), (rows.ravel(), cols.ravel())), shape=(3 * m, geo.n))
    G.sum_duplicates()
    return G


# ----------------------------------------------------------------------------------------------
# Laplacian and mass
# ----------------------------------------------------------------------------------------------


def _cotan_assembly(geo: _Geometry, face_scale: np.ndarray | None = None) -> sp.csr_matrix:
    keep = geo.ok if face_scale is None else geo.ok & (face_scale > 0)
    half_cot = 0.5 * geo.cot()[keep]
    if face_scale is not None:
        half_cot *= face_scale[keep, None]
    Fk = geo.F[keep]
    # The cotangent at corner a weights the edge opposite a: (F[:, a+1], F[:, a+2]).
    i, j, w = Fk[:, _NEXT].ravel(), Fk[:, _PREV].ravel(), half_cot.ravel()
    n = geo.n
    diag = np.bincount(i, weights=w, minlength=n) + np.bincount(j, weights=w, minlength=n)
    # Assemble the strict upper triangle once and mirror it: exactly symmetric by construction.
    U = sp.csr_matrix((-w, (np.minimum(i, j), np.maximum(i, j))), shape=(n, n))
    U.sum_duplicates()
    K = sp.csr_matrix(U + U.T.tocsr() + sp.diags(diag.astype(np.float64), format="csr"))
    K.sort_indices()
    return K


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
        Sign convention: ``L = -`` (weak Laplace-Beltrami operator).  Constants are in the null
        space, whose dimension is the number of connected components (plus unused vertices).

    References
    ----------
    Pinkall & Polthier 1993; the membrane term (q = 1) of the paper's (32).
    """
    return _cotan_assembly(_Geometry(*_mesh(V, F)))


def mass_matrix(V, F, kind: str = "voronoi") -> sp.csr_matrix:
    """Finite-element mass matrix.

    Parameters
    ----------
    V : (n, 3) float64
    F : (m, 3) int64
    kind : {"voronoi", "barycentric", "full"}
        ``"voronoi"``: lumped mixed-Voronoi areas of Meyer et al. 2003 (each corner's Voronoi
        cell on non-obtuse faces; on an obtuse face A/2 to the obtuse corner, A/4 to the others).
        ``"barycentric"``: lumped, A/3 to each corner.
        ``"full"``: consistent linear-FEM mass, A/6 on the diagonal and A/12 off it.

    Returns
    -------
    M : (n, n) csr_matrix, float64
        Symmetric positive semidefinite, ``u^T M u ~ integral u^2`` (exact for "full"); every kind
        sums to the total area.  The lumped kinds are diagonal and positive for every vertex of a
        non-degenerate face, zero for vertices no such face uses.
    """
    V, F = _mesh(V, F)
    if kind not in _MASS_KINDS:
        raise InputError(f"kind: expected one of {_MASS_KINDS}, got {kind!r}")
    geo = _Geometry(V, F)
    if kind == "full":
        local = geo.area[:, None, None] / 12.0 * (1.0 + np.eye(3))
        rows = np.broadcast_to(F[:, :, None], local.shape)
        cols = np.broadcast_to(F[:, None, :], local.shape)
        return _symmetric_csr(sp.coo_matrix((local.ravel(), (rows.ravel(), cols.ravel())), shape=(geo.n, geo.n)))
    corner = geo.area[:, None] / 3.0 if kind == "barycentric" else geo.voronoi_corner_areas()
    return sp.diags(geo.vertex_sum(corner), format="csr")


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
        Tension ``w_1`` of (32), non-negative (None = 1).  Per-face arrays are used as is;
        per-vertex arrays are averaged over each face's three corners.  ``w = 0`` on a band of
        faces lets ``u`` jump across it: the two sides decouple.
    weights_at : {"auto", "faces", "vertices"}
        Where a 1-D ``weights`` lives; needed only when ``n == m`` makes its length ambiguous.

    Returns
    -------
    K : (n, n) csr_matrix, float64
        ``K = sum_f w_f area_f G_f^T G_f`` (``G_f``: face gradient), symmetric PSD, with
        ``1/2 u^T K u = 1/2 * integral w |grad u|^2`` exactly for piecewise-linear ``u``.
        Constants are in the null space on every mesh.  Boundary conditions are natural (free).

    References
    ----------
    Paper eq. (32) with q = 1; its Euler-Lagrange operator is (34) with m = 1.
    """
    geo = _Geometry(*_mesh(V, F))
    return _cotan_assembly(geo, _face_weights(weights, geo, weights_at))


def thin_plate_energy(V, F, weights=None, kind: str = "auto", *, weights_at: str = "auto") -> sp.csr_matrix:
    """Thin-plate (second-order, "rigidity") stiffness on a triangle mesh.

    Parameters
    ----------
    V : (n, 3) float64
    F : (m, 3) int64
    weights : None, float, (n,) or (m,) float64, optional
        Rigidity ``w_2`` of (32), non-negative (None = 1).  Both kinds are sums of vertex-centred
        stencils ("molecules"), so weights act per vertex; per-vertex arrays are used as is.
        Per-face arrays: ``"bilaplacian"`` gives each vertex the area-weighted harmonic mean of
        its faces' weights, 0 if any of them is 0; ``"hessian"`` treats faces of weight 0 as
        removed (its molecules never reach across them) and gives each vertex the harmonic mean
        of its remaining faces.  Either way a band of zero-weight faces decouples its two sides.
        With per-vertex weights, ``"hessian"`` also removes every face with a zero-weight corner.
    kind : {"auto", "bilaplacian", "hessian"}
        ``"bilaplacian"``: ``K = L diag(w / M) L`` (``L`` cotan Laplacian, ``M`` lumped
        mixed-Voronoi mass), i.e. ``u^T K u ~ integral w (Lap u)^2``.  Right for closed surfaces:
        there ``integral (Lap u)^2 = integral |Hess u|^2 + integral K_gauss |grad u|^2``, which is
        the Hessian energy on flat closed domains (tori).  Null space: the constants.  *Not* for
        meshes with boundary: its boundary rows carry the Neumann flux, so affine functions are
        penalised and the energy of a generic smooth ``u`` grows like 1/h under refinement.

        ``"hessian"``: a Hessian energy with natural (free) boundary conditions -- nothing is
        imposed on the boundary, which is treated like the interior, so minimisers satisfy the
        natural boundary conditions of ``integral w |Hess u|^2`` (the point of Stein et al. 2018):

            u^T K u = sum_k w_k M_k |Hess_k u|_F^2,

        ``M_k`` the mixed-Voronoi area and ``Hess_k u`` the Hessian of the least-squares
        quadratic ``u_k + g.xi + xi^T H xi / 2`` through ``u_k`` fitted to the values on a patch
        around ``k``, in coordinates ``xi`` of the vertex's tangent plane.  The patch is the
        1-ring, grown to the 2- or 3-ring where that does not determine a quadratic well
        (boundary and corner vertices, low valence, skinny neighbourhoods); a vertex whose 3-ring
        still does not determine one carries no molecule.  The fit reproduces quadratics
        exactly, so on any flat mesh, with or without boundary and however irregular, affine
        functions have zero energy and a quadratic's energy is exact (up to rounding); on a flat
        triangulated square the null space is exactly {1, x, y}.  On curved surfaces it
        approximates the covariant Hessian (on the unit sphere ``u = z`` converges to
        ``integral |Hess z|^2 = 8 pi / 3``).  Measured: O(h^2) energy error for smooth ``u`` on
        regular and jittered flat squares and on icospheres, at least O(h) on random Delaunay
        triangulations.  (The lumped-mass mixed FEM of Stein et al. also kills affine functions
        but its energy does not converge on irregular meshes; the fit is our replacement.)

        ``"auto"``: ``"bilaplacian"`` if the mesh has no boundary edge, else ``"hessian"``.
    weights_at : {"auto", "faces", "vertices"}
        Where a 1-D ``weights`` lives; needed only when ``n == m``.

    Returns
    -------
    K : (n, n) csr_matrix, float64
        Symmetric PSD with ``1/2 u^T K u ~ 1/2 * integral w |Hess u|_F^2`` on flat domains.

    References
    ----------
    Paper eq. (32) with q = 2 (its multinomial weights give ``u_xx^2 + 2 u_xy^2 + u_yy^2``), (34).
    Stein, Grinspun, Wardetzky & Jacobson 2018 (natural boundary conditions for smoothing).
    """
    V, F = _mesh(V, F)
    if kind not in _THIN_PLATE_KINDS:
        raise InputError(f"kind: expected one of {_THIN_PLATE_KINDS}, got {kind!r}")
    geo = _Geometry(V, F)
    loc, w = _weights(weights, geo.n, geo.m, weights_at)
    if kind == "auto":
        kind = "bilaplacian" if geo.m and not _has_boundary(F) else "hessian"
    if kind == "bilaplacian":
        wv = _vertex_weights(loc, w, geo, np.ones(geo.m, dtype=bool))
        mass = geo.vertex_sum(geo.voronoi_corner_areas())
        c = np.where(mass > 0, wv / np.where(mass > 0, mass, 1.0), 0.0)
        L = _cotan_assembly(geo)
        return _symmetric_csr(_scale_rows(L, c).T @ L)  # L diag(c) L, L symmetric
    if loc == "faces":
        active = geo.ok & (w > 0)
    elif loc == "vertices":
        active = geo.ok & (w[F] > 0).all(axis=1)
    else:
        active = geo.ok & (w[0] > 0)
    wv = _vertex_weights(loc, w, geo, active)
    mass = geo.vertex_sum(np.where(active[:, None], geo.voronoi_corner_areas(), 0.0))
    c = wv * mass
    H = _fitted_hessian(V, geo, active, rows_wanted=c > 0)
    Hs = _scale_rows(H, np.repeat(np.sqrt(c), 3))
    return _symmetric_csr(Hs.T @ Hs)


# A patch whose normal matrix has 25 / (tr G tr G^-1) (~ 1 / condition number) below this does not
# determine a quadratic well and is grown by one ring; the last ring only needs to be non-singular.
_FIT_WELLPOSED = 1e-2
_FIT_WELLPOSED_LAST = 1e-10
_FIT_MAX_RINGS = 3


def _fitted_hessian(V: np.ndarray, geo: _Geometry, active: np.ndarray, rows_wanted: np.ndarray) -> sp.csr_matrix:
    """Least-squares-fit Hessians ``H : (3n, n)``: rows ``3k + (0, 1, 2)`` give
    ``(H_11, sqrt(2) H_12, H_22)`` at vertex ``k`` in its tangent frame (so the squared row norm
    is the squared Frobenius norm); zero rows for vertices without a molecule."""
    n = geo.n
    T = _tangent_frames(geo)
    Fa = geo.F[active]
    i, j = Fa.ravel(), Fa[:, _NEXT].ravel()
    A = sp.csr_matrix((np.ones(2 * i.size), (np.concatenate([i, j]), np.concatenate([j, i]))), shape=(n, n))
    pending = np.flatnonzero(rows_wanted)
    patch = sp.csr_matrix((np.ones(pending.size), (np.arange(pending.size), pending)), shape=(pending.size, n))
    rows, cols, vals = [], [], []
    for ring in range(1, _FIT_MAX_RINGS + 1):
        if pending.size == 0:
            break
        patch = sp.csr_matrix(patch @ A + patch)  # grow by one ring (through active faces only)
        patch.sum_duplicates()
        patch.data[:] = 1.0
        done = np.zeros(pending.size, dtype=bool)
        sizes = np.diff(patch.indptr)
        for s in np.unique(sizes):
            group = np.flatnonzero(sizes == s)
            k = pending[group]
            P = patch.indices[patch.indptr[group][:, None] + np.arange(s)]  # (b, s), self included
            coef, wellposed = _quadratic_fit_rows(V, T, k, P)
            ok = wellposed > (_FIT_WELLPOSED if ring < _FIT_MAX_RINGS else _FIT_WELLPOSED_LAST)
            if not ok.any():
                continue
            done[group[ok]] = True
            k, P, coef = k[ok], P[ok], coef[ok]
            # coef (b, 3, s): Hessian entries as combinations of u_P - u_k.
            for c in range(3):
                r = 3 * k + c
                rows += [np.repeat(r, s), r]
                cols += [P.ravel(), k]
                vals += [coef[:, c, :].ravel(), -coef[:, c, :].sum(axis=1)]
        pending, patch = pending[~done], patch[~done]
    if not rows:
        return sp.csr_matrix((3 * n, n))
    H = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(3 * n, n))
    H.sum_duplicates()
    return H


def _quadratic_fit_rows(V, T, k, P):
    """Batched least-squares fit of ``u_P - u_k ~ g.xi + xi^T H xi / 2`` on patches ``P``.

    Returns ``coef : (b, 3, s)`` with ``(H_11, sqrt(2) H_12, H_22) = coef @ (u_P - u_k)`` and a
    well-posedness measure ``(b,)`` of the normal matrix ``G``: ``25 / (tr G tr G^-1)``, which lies
    within a factor 5 of ``1 / cond(G)`` (1: perfectly conditioned, 0: the patch determines no
    quadratic).  The design columns
    ``(x, y, x^2/2, xy/sqrt(2), y^2/2)`` are an orthonormal parametrisation of (gradient, Hessian),
    so rotating the tangent frame changes ``G`` by an orthogonal similarity and leaves the measure
    -- hence the choice of patch -- invariant.  Works on per-column ``(b, s)`` arrays: far faster
    than einsum over tiny trailing axes.
    """
    d = V[P] - V[k][:, None, :]  # (b, s, 3)
    Tk = T[k]
    x = d[..., 0] * Tk[:, None, 0, 0] + d[..., 1] * Tk[:, None, 1, 0] + d[..., 2] * Tk[:, None, 2, 0]
    y = d[..., 0] * Tk[:, None, 0, 1] + d[..., 1] * Tk[:, None, 1, 1] + d[..., 2] * Tk[:, None, 2, 1]
    r2 = (x * x + y * y).max(axis=1)
    r2 = np.where(r2 > 0, r2, 1.0)
    inv_r = 1.0 / np.sqrt(r2)[:, None]
    x, y = x * inv_r, y * inv_r  # scaled by the (rotation-invariant) patch radius: G is O(1)
    D = [x, y, 0.5 * x * x, np.sqrt(0.5) * x * y, 0.5 * y * y]  # the self row is 0
    G = [[None] * 5 for _ in range(5)]
    for a in range(5):
        for b in range(a, 5):
            G[a][b] = G[b][a] = np.einsum("bs,bs->b", D[a], D[b])
    L, dpiv, dinv = _ldl(G)
    coef = np.empty((k.size, 3, P.shape[1]))
    trace_inv = np.zeros(k.size)
    for c in range(5):
        X = _ldl_solve_unit(L, dinv, c)  # column c of G^-1
        trace_inv += X[c]
        if c >= 2:  # the Hessian coefficients
            coef[:, c - 2] = sum(X[a][:, None] * D[a] for a in range(5)) / r2[:, None]
    trace = sum(G[a][a] for a in range(5))
    singular = (np.stack(dinv) == 0).any(axis=0)
    wellposed = np.where(singular | (trace <= 0), 0.0, 25.0 / np.where(singular, 1.0, trace * trace_inv))
    return coef, np.clip(wellposed, 0.0, 1.0)


def _ldl(G):
    """Unrolled LDL^T of a stack of small symmetric PSD matrices given entry-wise (``G[i][j]``
    are ``(b,)`` arrays).  numpy's batched LAPACK costs microseconds per 5x5; this nanoseconds.

    Returns the unit lower factor ``L[i][j]``, the pivots ``d`` and inverse pivots (0 where a
    pivot vanished, which zeroes that unknown).
    """
    p = len(G)
    L = [[None] * p for _ in range(p)]
    d, dinv = [None] * p, [None] * p
    for j in range(p):
        gjj = G[j][j]
        dj = gjj - sum((L[j][q] ** 2 * d[q] for q in range(j)), np.zeros_like(gjj))
        good = (gjj > 0) & (dj > 1e-14 * gjj)
        d[j] = np.where(good, dj, 0.0)
        dinv[j] = np.where(good, 1.0 / np.where(good, dj, 1.0), 0.0)
        for i in range(j + 1, p):
            num = G[i][j] - sum((L[i][q] * L[j][q] * d[q] for q in range(j)), np.zeros_like(gjj))
            L[i][j] = num * dinv[j]
    return L, d, dinv


def _ldl_solve_unit(L, dinv, c):
    """Solve ``L D L^T x = e_c`` with the factors of :func:`_ldl`; ``x`` as a list of ``(b,)``."""
    p = len(dinv)
    zero = np.zeros_like(dinv[0])
    y = [zero + (1.0 if i == c else 0.0) for i in range(p)]
    for i in range(p):  # forward: L y = e_c
        for q in range(i):
            y[i] = y[i] - L[i][q] * y[q]
    y = [y[i] * dinv[i] for i in range(p)]
    for i in range(p - 1, -1, -1):  # backward: L^T x = D^-1 y
        for q in range(i + 1, p):
            y[i] = y[i] - L[q][i] * y[q]
    return y
