"""Spring measurements of range data on a surface (eqs. 10-12, 20, Appendix B).

Two parameterizations are offered.

* **Positions** (:func:`position_springs`): the state is the vertex positions ``X : (n, 3)``;
  a data point ``d_i`` attached at barycentric location ``x_i`` gives the row ``H_i`` with
  ``H_i X = v(x_i)`` and stiffness ``1 / sigma_i^2`` (eq. 10).  The three coordinates decouple, so
  one scalar ``(n, n)`` system serves all three columns.
* **Normal offsets** (:func:`spring_terms`, :func:`point_to_plane_terms`): the state is a scalar
  offset ``delta`` per vertex along fixed unit directions ``N`` (the vertex normals of the
  linearization surface), ``X = X0 + diag(delta) N``.  This is the linearization of eqs. (30-31)
  used by the iterative fit and by the filter: the attachment point moves with
  ``dv(x_i) = sum_k b_ik N_k delta_k``, so a fixed-attachment spring is exactly quadratic in
  ``delta`` and the Jacobian rows are ``b_ik N_k`` (3 rows per point), while the point-to-plane
  spring (the limit of a slippery spring, Appendix B) keeps only the component along the
  attached triangle's normal ``n_i``: rows ``b_ik (n_i . N_k)``.

Each term function returns a :class:`Measurement` ``(H, Rinv, r)`` in the offset space, whose
normal equations ``H^T R^-1 H delta = H^T R^-1 r`` are the data part of eq. (12).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import scipy.sparse as sp

from .errors import InputError
from .face_assembly import assemble_face_blocks, sum_per_face
from .surface import Attachment, TriMesh
from .validate import as_points, as_sigma

__all__ = ["Measurement", "SpringMeasurement", "position_springs", "spring_terms", "point_to_plane_terms"]


@dataclass
class Measurement:
    """A linear(ized) Gaussian measurement ``r = H delta + noise``, ``noise ~ N(0, R)`` (eq. 24).

    Attributes
    ----------
    H : (m, n) csr_matrix
        Measurement matrix (eq. 31: the Jacobian at the linearization point).
    Rinv : (m,) float64
        Diagonal of ``R^-1`` (spring stiffnesses ``1 / sigma^2``).
    r : (m,) float64
        Residual at the linearization point (``d - h(u_hat)``).
    """

    H: sp.csr_matrix
    Rinv: np.ndarray
    r: np.ndarray

    @property
    def m(self) -> int:
        return int(self.r.shape[0])

    def normal_equations(self) -> tuple[sp.csr_matrix, np.ndarray]:
        """``(H^T R^-1 H, H^T R^-1 r)``."""
        HtRi = (self.H.T.multiply(self.Rinv[None, :])).tocsr()
        return (HtRi @ self.H).tocsr(), HtRi @ self.r

    def scaled(self, weight) -> "Measurement":
        """The same rows with the stiffnesses multiplied by ``weight`` (a scalar or one per row)."""
        return Measurement(self.H, self.Rinv * _factor(weight, self.Rinv.shape[0], "row"), self.r)

    def energy(self, delta=None) -> float:
        """``1/2 (r - H delta)^T R^-1 (r - H delta)`` (eq. 20)."""
        res = self.r if delta is None else self.r - self.H @ delta
        return 0.5 * float(np.sum(self.Rinv * res * res))

    @staticmethod
    def empty(n: int) -> "Measurement":
        return Measurement(sp.csr_matrix((0, n)), np.zeros(0), np.zeros(0))


def _factor(weight, n: int, per: str):
    """``weight`` as a scalar or an ``(n,)`` array of finite non-negative factors."""
    w = np.asarray(weight, dtype=np.float64)
    if w.ndim and w.shape != (n,):
        raise InputError(f"weight: expected a scalar or one factor per {per} ({n},), got shape {w.shape}")
    if not (np.isfinite(w).all() and (w >= 0).all()):
        raise InputError("weight: expected finite factors >= 0")
    return w if w.ndim else float(w)


def _prepare(mesh: TriMesh, points, sigma, att: Attachment | None):
    P = as_points(points, "points")
    s = as_sigma(sigma, P.shape[0])
    if att is None:
        att = mesh.closest_points(P)
    elif len(att) != P.shape[0]:
        raise InputError(f"attachment: expected {P.shape[0]} rows, got {len(att)}")
    return P, s, att


def position_springs(mesh: TriMesh, points, sigma, att: Attachment | None = None):
    """Springs in the position parameterization (eq. 10).

    Parameters
    ----------
    mesh : TriMesh
    points : (m, 3) float64
        Data ``d``.
    sigma : float or (m,) float64
        Noise standard deviation per point; stiffness ``1 / sigma^2``.
    att : Attachment, optional
        Where each point attaches (default: its closest surface point).

    Returns
    -------
    H : (m, n) csr_matrix
        Barycentric interpolation (``H @ V`` = attachment points).
    Rinv : (m,) float64
    d : (m, 3) float64
    """
    P, s, att = _prepare(mesh, points, sigma, att)
    return mesh.interpolation_matrix(att), 1.0 / s**2, P


def _directions(mesh: TriMesh, N):
    if N is None:
        return mesh.vertex_normals
    N = np.asarray(N, dtype=np.float64)
    if N.shape != (mesh.n_vertices, 3):
        raise InputError(f"N: expected shape ({mesh.n_vertices}, 3), got {N.shape}")
    return N


def spring_terms(mesh: TriMesh, points, sigma, att: Attachment | None = None, N=None) -> Measurement:
    """Fixed-attachment springs in the normal-offset parameterization.

    Three rows per point (x, y, z of ``d_i - v(x_i)``); exactly quadratic in ``delta``, and an
    upper bound of the squared point-to-surface distance for any ``delta`` (so re-attaching at
    the closest point can only lower it: the fit is a majorize-minimize iteration).
    """
    P, s, att = _prepare(mesh, points, sigma, att)
    N = _directions(mesh, N)
    m = P.shape[0]
    if m == 0:
        return Measurement.empty(mesh.n_vertices)
    return SpringMeasurement(mesh, att.face, att.bary, N, 1.0 / s**2, P - att.points)


class SpringMeasurement(Measurement):
    """:func:`spring_terms`' rows, kept per point: ``H`` is formed only when asked for.

    Row ``3 i + c`` is ``sum_k b_ik N[F[f_i, k], c] delta_k`` with residual ``d_ic`` and
    stiffness ``w_i``.  Its normal equations are sums over the points of each triangle,

        (H^T R^-1 H)_ab = sum_f sum_{i in f} w_i b_ia b_ib (N_a . N_b)
        (H^T R^-1 r)_a  = sum_f N_a . sum_{i in f} w_i b_ia d_i

    (``a, b`` the triangle's vertices), so they are assembled from per-triangle moments of the
    barycentric weights (:mod:`surfkf.face_assembly`) without the ``9 m`` entries of ``H``.

    Parameters
    ----------
    mesh : TriMesh
        The attachment surface.
    face : (m,) int64
    bary : (m, 3) float64
        Attachments (validated by :func:`spring_terms`).
    N : (n, 3) float64
        Offset directions.
    stiffness : (m,) float64
        ``1 / sigma_i^2`` per point.
    d : (m, 3) float64
        Residuals ``d_i - v(x_i)``.
    """

    def __init__(self, mesh: TriMesh, face, bary, N, stiffness, d):
        face = np.asarray(face, dtype=np.int64)
        m = face.shape[0] if face.ndim == 1 else -1
        bary, N = np.asarray(bary, dtype=np.float64), np.asarray(N, dtype=np.float64)
        w, d = np.asarray(stiffness, dtype=np.float64), np.asarray(d, dtype=np.float64)
        if m < 0 or bary.shape != (m, 3) or w.shape != (m,) or d.shape != (m, 3) \
                or N.shape != (mesh.n_vertices, 3):
            raise InputError(f"SpringMeasurement: expected face (m,), bary (m, 3), stiffness (m,), d (m, 3) and "
                             f"N ({mesh.n_vertices}, 3), got {face.shape}, {bary.shape}, {w.shape}, {d.shape}, "
                             f"{N.shape}")
        if m and (face.min() < 0 or face.max() >= mesh.n_faces):
            raise InputError(f"face: expected triangle indices in [0, {mesh.n_faces})")
        self._mesh, self._face, self._bary, self._N, self._w, self._d = mesh, face, bary, N, w, d

    def __repr__(self) -> str:
        return f"SpringMeasurement({self._face.shape[0]} points, {self._mesh.n_vertices} vertices)"

    @property
    def Rinv(self) -> np.ndarray:
        """(3m,) float64: each point's stiffness on its three rows (a copy: derived, read-only)."""
        return np.repeat(self._w, 3)

    @property
    def r(self) -> np.ndarray:
        """(3m,) float64: the residuals ``d_i - v(x_i)``, x y z per point (read-only view)."""
        r = self._d.reshape(-1)
        r.flags.writeable = False
        return r

    @cached_property
    def H(self) -> sp.csr_matrix:
        """(3m, n) csr_matrix: the rows (formed on first use, then kept)."""
        m, cols = self._face.shape[0], self._mesh.F[self._face]  # (m, 3)
        vals = self._bary[:, :, None] * self._N[cols]  # (m, 3 vertices, 3 coords)
        rows = (np.arange(m)[:, None, None] * 3 + np.arange(3)[None, None, :]).repeat(3, axis=1)
        return sp.csr_matrix(
            (vals.ravel(), (rows.ravel(), np.repeat(cols[:, :, None], 3, axis=2).ravel())),
            shape=(3 * m, self._mesh.n_vertices),
        )

    def scaled(self, weight) -> "SpringMeasurement":
        """The same springs with the stiffnesses multiplied by ``weight`` (a scalar or one per point)."""
        w = self._w * _factor(weight, self._w.shape[0], "point")
        return SpringMeasurement(self._mesh, self._face, self._bary, self._N, w, self._d)

    def normal_equations(self) -> tuple[sp.csr_matrix, np.ndarray]:
        """``(H^T R^-1 H : (n, n) csr_matrix, H^T R^-1 r : (n,) float64)``, per triangle."""
        mesh, b = self._mesh, self._bary
        t = mesh.n_faces
        wb = self._w[:, None] * b  # (m, 3)
        # second moments sum w b_a b_b per triangle (symmetric: 6 of the 9)
        q = np.column_stack([wb[:, 0] * b[:, 0], wb[:, 0] * b[:, 1], wb[:, 0] * b[:, 2],
                             wb[:, 1] * b[:, 1], wb[:, 1] * b[:, 2], wb[:, 2] * b[:, 2]])
        Q = sum_per_face(self._face, q, t)[:, [0, 1, 2, 1, 3, 4, 2, 4, 5]].reshape(t, 3, 3)
        NF = self._N[mesh.F]  # (t, 3 vertices, 3 coords)
        A = assemble_face_blocks(mesh.face_pairs, Q * np.einsum("fac,fbc->fab", NF, NF))
        D = sum_per_face(self._face, wb[:, :, None] * self._d[:, None, :], t)  # (t, 3, 3): sum w b_a d
        rhs = np.bincount(mesh.F.ravel(), weights=np.einsum("fac,fac->fa", D, NF).ravel(),
                          minlength=mesh.n_vertices)
        return A, rhs


def point_to_plane_terms(mesh: TriMesh, points, sigma, att: Attachment | None = None, N=None) -> Measurement:
    """Point-to-plane springs (the tangentially free limit of a slippery spring).

    One row per point: ``n_i . (d_i - v(x_i))`` with Jacobian ``b_ik (n_i . N_k)``, ``n_i`` the
    attached triangle's unit normal.  A tangential displacement of ``d_i`` leaves it unchanged.
    """
    P, s, att = _prepare(mesh, points, sigma, att)
    N = _directions(mesh, N)
    m = P.shape[0]
    if m == 0:
        return Measurement.empty(mesh.n_vertices)
    cols = mesh.F[att.face]
    vals = att.bary * np.einsum("mj,mkj->mk", att.normals, N[cols])
    H = sp.csr_matrix((vals.ravel(), (np.repeat(np.arange(m), 3), cols.ravel())), shape=(m, mesh.n_vertices))
    r = np.einsum("mj,mj->m", att.normals, P - att.points)
    return Measurement(H, 1.0 / s**2, r)
