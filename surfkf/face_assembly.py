"""Sparse matrices assembled from one ``3 x 3`` block per triangle, on a fixed pattern.

A spring attached inside a triangle couples only that triangle's three vertices, so the data
part of eq. (12), ``H^T R^-1 H``, is a sum of per-triangle ``3 x 3`` blocks.  Summing the points
into their triangles first (``bincount``) and scattering the triangle blocks into the CSR
pattern of "vertices sharing a triangle" -- fixed for a mesh, computed once -- costs a fifth of
forming ``H`` (9 entries per point) and the product ``H^T R^-1 H`` (measured: 0.03 s against
0.14 s for 147k points on 9k vertices).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from .errors import InputError

__all__ = ["FacePairPattern", "face_pair_pattern", "assemble_face_blocks", "sum_per_face"]


@dataclass(frozen=True, eq=False)
class FacePairPattern:
    """CSR pattern of the vertex pairs that share a triangle, with each block entry's slot.

    Attributes
    ----------
    n_vertices : int
    indptr : (n + 1,) int64
    indices : (nnz,) int64
        Sorted column indices per row (every vertex pair of a triangle, the diagonal included).
    slot : (t * 9,) int64
        Position in ``data`` of entry ``(F[f, a], F[f, b])``, at index ``9 f + 3 a + b``.
    """

    n_vertices: int
    indptr: np.ndarray
    indices: np.ndarray
    slot: np.ndarray

    @property
    def n_faces(self) -> int:
        return int(self.slot.size // 9)

    @property
    def nnz(self) -> int:
        return int(self.indices.size)


def face_pair_pattern(F, n_vertices: int) -> FacePairPattern:
    """The pattern of :func:`assemble_face_blocks` for the triangles ``F``.

    Parameters
    ----------
    F : (t, 3) int64
        Triangles (indices into ``n_vertices`` vertices; validated by the caller, e.g.
        :class:`surfkf.surface.TriMesh`).
    n_vertices : int

    Returns
    -------
    FacePairPattern
    """
    F = np.asarray(F, dtype=np.int64)
    if isinstance(n_vertices, bool) or not isinstance(n_vertices, (int, np.integer)) or n_vertices < 1:
        raise InputError(f"n_vertices: expected a positive integer, got {n_vertices!r}")
    n = int(n_vertices)
    if F.ndim != 2 or F.shape[1] != 3:
        raise InputError(f"F: expected shape (t, 3), got {F.shape}")
    if F.size and (F.min() < 0 or F.max() >= n):
        raise InputError(f"F: indices must lie in [0, {n}), got [{F.min()}, {F.max()}]")
    rows = np.repeat(F, 3, axis=1).ravel()  # 9 f + 3 a + b -> F[f, a]
    cols = np.tile(F, (1, 3)).ravel()  # 9 f + 3 a + b -> F[f, b]
    keys, slot = np.unique(rows * n + cols, return_inverse=True)
    indptr = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(np.bincount(keys // n, minlength=n), out=indptr[1:])
    return FacePairPattern(n, indptr, (keys % n).astype(np.int64), slot.astype(np.int64).ravel())


def sum_per_face(face, values, n_faces: int) -> np.ndarray:
    """``out[f] = sum of values[i]`` over the points ``i`` with ``face[i] == f``.

    Parameters
    ----------
    face : (m,) int64
        Triangle of every point.
    values : (m, ...) float64
        Per-point quantities of any trailing shape.
    n_faces : int

    Returns
    -------
    (n_faces, ...) float64
    """
    values = np.asarray(values, dtype=np.float64)
    face = np.asarray(face, dtype=np.int64)
    if values.ndim == 0 or face.shape != values.shape[:1]:
        raise InputError(f"face: expected shape {values.shape[:1]}, got {face.shape}")
    if face.size and (face.min() < 0 or face.max() >= int(n_faces)):
        raise InputError(f"face: expected triangle indices in [0, {int(n_faces)}), got [{face.min()}, {face.max()}]")
    tail = values.shape[1:]
    k = int(np.prod(tail)) if tail else 1
    idx = (face[:, None] * k + np.arange(k)).ravel()
    return np.bincount(idx, weights=values.ravel(), minlength=int(n_faces) * k).reshape((int(n_faces),) + tail)


def assemble_face_blocks(pattern: FacePairPattern, blocks) -> sp.csr_matrix:
    """``A = sum_f P_f^T B_f P_f``: the ``(n, n)`` matrix of per-triangle ``3 x 3`` blocks.

    Parameters
    ----------
    pattern : FacePairPattern
        From :func:`face_pair_pattern` of the triangles the blocks belong to.
    blocks : (t, 3, 3) float64
        ``blocks[f, a, b]`` is added at ``(F[f, a], F[f, b])``.

    Returns
    -------
    A : (n, n) csr_matrix
        On the pattern (entries of triangles whose block is zero are explicit zeros).
    """
    B = np.asarray(blocks, dtype=np.float64)
    if B.shape != (pattern.n_faces, 3, 3):
        raise InputError(f"blocks: expected shape ({pattern.n_faces}, 3, 3), got {B.shape}")
    data = np.bincount(pattern.slot, weights=B.ravel(), minlength=pattern.nnz)
    n = pattern.n_vertices
    return sp.csr_matrix((data, pattern.indices.copy(), pattern.indptr.copy()), shape=(n, n))
