"""Triangle-mesh surfaces: geometry, closest-point attachment of data, barycentric interpolation.

:class:`TriMesh` is a thin façade (trimesh-style) over plain functions: it validates ``V, F``
once, caches derived quantities, and answers closest-point queries with open3d's C++
``RaycastingScene`` (point-to-triangle, with triangle ids and barycentric coordinates).  The
vertex order is the state order of every estimator in surfkf: nothing here reorders or merges
vertices.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import scipy.sparse as sp

from .errors import InputError
from .validate import as_directions, as_faces, as_points, as_vertices

__all__ = ["TriMesh", "Attachment", "barycentric_matrix"]


@dataclass(frozen=True)
class Attachment:
    """Where data points attach to a surface (their closest surface points).

    Attributes
    ----------
    face : (m,) int64
        Triangle index of each attachment.
    bary : (m, 3) float64
        Barycentric coordinates within that triangle (rows sum to 1, non-negative).
    points : (m, 3) float64
        Attachment locations ``sum_k bary[:, k] * V[F[face, k]]``.
    normals : (m, 3) float64
        Unit normals of the attached triangles.
    """

    face: np.ndarray
    bary: np.ndarray
    points: np.ndarray
    normals: np.ndarray

    def __len__(self) -> int:
        return int(self.face.shape[0])


def _barycentric(uv) -> np.ndarray:
    """Barycentric coordinates ``(m, 3) float64`` from open3d's ``primitive_uvs``: (u, v) weigh
    vertices 1 and 2, vertex 0 gets 1 - u - v; clipped to the triangle and renormalized (the
    float32 answer can fall just outside)."""
    uv = np.asarray(uv, dtype=np.float64)
    bary = np.column_stack([1.0 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]])
    np.clip(bary, 0.0, 1.0, out=bary)
    return bary / bary.sum(axis=1, keepdims=True)


def barycentric_matrix(F: np.ndarray, face: np.ndarray, bary: np.ndarray, n_vertices: int) -> sp.csr_matrix:
    """Interpolation matrix ``H : (m, n)`` with ``H @ V = sum_k bary[:, k] V[F[face, k]]``.

    Parameters
    ----------
    F : (t, 3) int64
        Triangles.
    face : (m,) int64
        Triangle of each row.
    bary : (m, 3) float64
        Barycentric weights.
    n_vertices : int
        Number of columns.

    Returns
    -------
    H : (m, n) csr_matrix
        The spring measurement matrix of eq. (10) for attachments on a mesh.
    """
    m = face.shape[0]
    rows = np.repeat(np.arange(m), 3)
    cols = F[face].ravel()
    return sp.csr_matrix((bary.ravel(), (rows, cols)), shape=(m, n_vertices))


def _frozen(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


class TriMesh:
    """A triangle mesh ``(V, F)`` with cached geometry and closest-point queries.

    Parameters
    ----------
    V : (n, 3) float64
        Vertex positions.
    F : (m, 3) int64
        Triangles (counter-clockwise seen from outside for closed meshes).
    """

    def __init__(self, V, F):
        V = as_vertices(V)
        F = as_faces(F, V.shape[0])
        if F.shape[0] == 0:
            from .errors import InputError

            raise InputError("F: a surface needs at least one triangle")
        self._set_arrays(V, F)

    def _set_arrays(self, V: np.ndarray, F: np.ndarray) -> None:
        """Hold validated ``V`` and ``F``, read-only (the one place a mesh's state is set)."""
        self.V, self.F = V, F
        self.V.setflags(write=False)
        self.F.setflags(write=False)

    @property
    def n_vertices(self) -> int:
        return int(self.V.shape[0])

    @property
    def n_faces(self) -> int:
        return int(self.F.shape[0])

    def with_vertices(self, V) -> "TriMesh":
        """A new mesh with the same faces and new vertex positions (topology caches shared)."""
        V = as_vertices(V)
        if V.shape[0] != self.n_vertices:
            return TriMesh(V, self.F)  # other vertices: the faces are checked against them
        # the same vertex count: this mesh's faces (validated, read-only) hold for it as they are
        mesh = TriMesh.__new__(TriMesh)
        mesh._set_arrays(V, self.F)
        if "face_pairs" in self.__dict__:
            mesh.__dict__["face_pairs"] = self.__dict__["face_pairs"]
        return mesh

    @cached_property
    def face_pairs(self):
        """:class:`surfkf.face_assembly.FacePairPattern` of the faces (depends on ``F`` only)."""
        from .face_assembly import face_pair_pattern

        return face_pair_pattern(self.F, self.n_vertices)

    # Geometry delegates to the plain functions of surfkf.mesh_energy (cached, read-only).
    @cached_property
    def face_normals(self) -> np.ndarray:
        """(m, 3) float64 unit face normals (zero for degenerate faces)."""
        from .mesh_energy import face_normals

        return _frozen(face_normals(self.V, self.F))

    @cached_property
    def face_areas(self) -> np.ndarray:
        """(m,) float64 triangle areas."""
        from .mesh_energy import face_areas

        return _frozen(face_areas(self.V, self.F))

    @cached_property
    def vertex_normals(self) -> np.ndarray:
        """(n, 3) float64 area-weighted unit vertex normals."""
        from .mesh_energy import vertex_normals

        return _frozen(vertex_normals(self.V, self.F))

    @cached_property
    def vertex_areas(self) -> np.ndarray:
        """(n,) float64 barycentric (one third of adjacent face areas) vertex areas."""
        A = np.bincount(self.F.ravel(), weights=np.repeat(self.face_areas / 3.0, 3), minlength=self.n_vertices)
        return _frozen(A)

    @cached_property
    def mean_edge_length(self) -> float:
        e = np.concatenate([self.V[self.F[:, k]] - self.V[self.F[:, (k + 1) % 3]] for k in range(3)])
        return float(np.linalg.norm(e, axis=1).mean())

    @cached_property
    def boundary_edge_count(self) -> int:
        """Edges used by exactly one triangle (0 for a closed surface)."""
        from .metrics import boundary_edge_count

        return int(boundary_edge_count(self.F))

    @property
    def is_closed(self) -> bool:
        return self.boundary_edge_count == 0

    @cached_property
    def _scene(self):
        import open3d as o3d

        scene = o3d.t.geometry.RaycastingScene()
        tm = o3d.t.geometry.TriangleMesh()
        tm.vertex.positions = o3d.core.Tensor(self.V.astype(np.float32))
        tm.triangle.indices = o3d.core.Tensor(self.F.astype(np.int32))
        scene.add_triangles(tm)
        return scene

    def closest_points(self, P) -> Attachment:
        """Attach points to their closest surface points.

        Parameters
        ----------
        P : (m, 3) float64
            Query points.

        Returns
        -------
        Attachment
            Triangle, barycentric coordinates, location (recomputed in float64 from the
            barycentric coordinates, so it lies exactly on the float64 surface) and unit normal.

        Notes
        -----
        open3d answers in float32; the barycentric coordinates it returns are then clipped to the
        triangle and renormalized, which moves an attachment by at most float32 round-off.
        """
        import open3d as o3d

        P = as_points(P, "points")
        if P.shape[0] == 0:
            z = np.zeros((0, 3))
            return Attachment(np.zeros(0, np.int64), z, z, z)
        res = self._scene.compute_closest_points(o3d.core.Tensor(P.astype(np.float32)))
        face = res["primitive_ids"].numpy().astype(np.int64)
        return self._attachment(face, _barycentric(res["primitive_uvs"].numpy()))

    def attachment_at(self, face, bary) -> Attachment:
        """The attachment at barycentric coordinates ``bary : (m, 3)`` in triangles
        ``face : (m,)`` of this mesh, located in float64 (e.g. another mesh's attachments,
        with the same faces, carried to this one)."""
        face = np.asarray(face, dtype=np.int64)
        bary = np.asarray(bary, dtype=np.float64)
        if face.ndim != 1 or bary.shape != (face.shape[0], 3):
            raise InputError(f"face, bary: expected shapes (m,) and (m, 3), got {face.shape} and {bary.shape}")
        if face.size and (face.min() < 0 or face.max() >= self.n_faces):
            raise InputError(f"face: expected triangle indices in [0, {self.n_faces}), "
                             f"got [{face.min()}, {face.max()}]")
        return self._attachment(face, bary)

    def _attachment(self, face, bary) -> Attachment:
        """The attachment at ``bary`` in triangles ``face``, located in float64."""
        pts = np.einsum("mk,mkj->mj", bary, self.V[self.F[face]])
        return Attachment(face, bary, pts, self.face_normals[face])

    def ray_points(self, P, toward, reach: float) -> tuple[Attachment, np.ndarray]:
        """Attach points where their sensor rays cross the surface (projective association).

        A range sensor errs along its rays, so the surface point a return measured lies on the
        return's ray, not (at oblique views of a curved surface) at its closest point: with
        along-ray noise ``e`` at incidence ``theta`` the closest point is off by ``e sin(theta)``
        across the surface, and the distance to it exceeds the normal error by about
        ``kappa (e sin(theta))^2 / 2`` on a convex part (curvature ``kappa``) -- an outward bias
        of every closest-point fit to noisy range data.  Along the ray the error is ``e`` itself.

        Parameters
        ----------
        P : (m, 3) float64
            Points.
        toward : (m, 3) float64
            Direction from each point toward its sensor (normalized here; zero rows: no ray).
        reach : float
            The crossing is searched on the ray within ``reach`` (metres) of the point, on both
            sides; the first crossing seen from the sensor's side is taken.

        Returns
        -------
        att : Attachment
            The crossings; rows without one within ``reach`` keep their closest point.
        hit : (m,) bool
            Which rows have a crossing.
        """
        import open3d as o3d

        P = as_points(P, "points")
        U = as_directions(toward, P.shape[0])
        reach = float(reach)
        if not (np.isfinite(reach) and reach > 0):
            raise InputError(f"reach: expected a positive distance, got {reach!r}")
        if P.shape[0] == 0:
            return self.closest_points(P), np.zeros(0, bool)
        length = np.linalg.norm(U, axis=1)
        ok = length > 0
        U = U / np.where(ok, length, 1.0)[:, None]
        rays = np.hstack([P + reach * U, -U]).astype(np.float32)
        res = self._scene.cast_rays(o3d.core.Tensor(rays))
        t = res["t_hit"].numpy()
        hit = ok & np.isfinite(t) & (t <= 2.0 * reach)
        face = np.zeros(P.shape[0], np.int64)
        bary = np.zeros((P.shape[0], 3))
        face[hit] = res["primitive_ids"].numpy()[hit].astype(np.int64)
        bary[hit] = _barycentric(res["primitive_uvs"].numpy()[hit])
        if not hit.all():  # the rest: closest points (queried for them only)
            miss = self.closest_points(P[~hit])
            face[~hit], bary[~hit] = miss.face, miss.bary
        return self._attachment(face, bary), hit

    def interpolation_matrix(self, att: Attachment) -> sp.csr_matrix:
        """``H : (m, n)`` barycentric interpolation matrix of an attachment (eq. 10)."""
        return barycentric_matrix(self.F, att.face, att.bary, self.n_vertices)

    def distances(self, P) -> np.ndarray:
        """Unsigned distances ``(m,)`` from points to the surface (float64 recomputation)."""
        att = self.closest_points(P)
        return np.linalg.norm(as_points(P) - att.points, axis=1)
