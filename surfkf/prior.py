"""The smoothness prior of a surface estimate in the normal-offset parameterization.

The prior energy acts on vertex *positions* (eqs. 8, 18): ``E_p(X) = lam/2 sum_c (X_c - Xr_c)^T K
(X_c - Xr_c)`` with ``K`` a membrane or thin-plate stiffness of the template mesh and ``Xr`` an
optional rest shape.  With ``X = X0 + diag(delta) N`` it is exactly quadratic in ``delta``:

    E_p(delta) = E_p(X0) + g^T delta + 1/2 delta^T (lam K o (N N^T)) delta,
    g = lam sum_c N_c o (K (X0_c - Xr_c)),

where ``o`` is the elementwise product restricted to K's sparsity pattern.

The weight ``lam`` is set from a *smoothing length* ``ell`` (metres) so that it means the same on
every data set: balancing ``lam |k|^(2q)`` against the data information density ``rho`` (sum of
``1/sigma^2`` per unit area) at wavenumber ``1/ell`` gives ``lam = rho * ell^(2q)`` for a prior
of order ``q``.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from .errors import InputError
from .surface import TriMesh

__all__ = ["prior_stiffness", "offset_prior", "smoothness_weight", "default_smoothing", "prior_smoothed", "PRIORS"]

PRIORS = ("membrane", "thin-plate")


def prior_stiffness(mesh: TriMesh, prior: str = "thin-plate", weights=None) -> sp.csr_matrix:
    """Unit-weight prior stiffness ``K : (n, n)`` of a mesh (membrane or thin plate)."""
    from .mesh_energy import membrane_energy, thin_plate_energy

    if prior == "membrane":
        return membrane_energy(mesh.V, mesh.F, weights)
    if prior == "thin-plate":
        return thin_plate_energy(mesh.V, mesh.F, weights)
    raise InputError(f"prior: expected one of {PRIORS}, got {prior!r}")


def prior_order(prior: str) -> int:
    if prior not in PRIORS:
        raise InputError(f"prior: expected one of {PRIORS}, got {prior!r}")
    return 1 if prior == "membrane" else 2


def smoothness_weight(info_density: float, length: float, prior: str) -> float:
    """``lam = rho * ell^(2q)``: prior weight for smoothing length ``ell`` (see module docs)."""
    if not (info_density > 0 and length > 0):
        raise InputError(f"smoothness_weight: expected positive density and length, got {info_density}, {length}")
    return float(info_density) * float(length) ** (2 * prior_order(prior))


#: Data points per vertex of the mesh whose mean edge is the default smoothing length.
SMOOTHING_POINTS_PER_VERTEX = 8.0


def default_smoothing(mesh: TriMesh, n_points: int) -> float:
    """Smoothing length of a default-resolution template: the mean edge a mesh of the same
    surface would have with :data:`SMOOTHING_POINTS_PER_VERTEX` data points per vertex, at most
    ``mesh``'s own.

    Edges scale as ``1 / sqrt(vertices)`` over a fixed area, so this is
    ``e sqrt(SMOOTHING_POINTS_PER_VERTEX n / n_points)`` for a mesh of ``n`` vertices and mean
    edge ``e``.  The fit's default template has about three times the points per vertex
    (:data:`surfkf.templates.FIT_POINTS_PER_VERTEX`) and keeps the smoothing of the denser mesh
    (``smoothing='auto'`` starts there, :mod:`surfkf.smoothing_selection`): the smoothing
    length, not the vertex spacing, sets the accuracy there.  (A user's coarse
    template with dense data keeps its own edge: with the prior weakened below the mesh scale the
    ray steps of the fit stop contracting, tests/test_fit.py.)

    Parameters
    ----------
    mesh : TriMesh
    n_points : int
        Number of data points (> 0).
    """
    if int(n_points) <= 0:
        raise InputError(f"n_points: expected a positive count, got {n_points}")
    e = mesh.mean_edge_length
    return float(e * min(1.0, np.sqrt(SMOOTHING_POINTS_PER_VERTEX * mesh.n_vertices / int(n_points))))


def offset_prior(K: sp.csr_matrix, X0: np.ndarray, N: np.ndarray, lam: float, rest=None):
    """Quadratic prior in the offsets: returns ``(A_p, b_p, E0)``.

    ``A_p = lam K o (N N^T)``; ``b_p = -g`` (the force: minus the gradient at ``delta = 0``);
    ``E0 = E_p(X0)``.
    """
    K = K.tocoo()
    dots = np.einsum("ij,ij->i", N[K.row], N[K.col])
    Ap = sp.csr_matrix((lam * K.data * dots, (K.row, K.col)), shape=K.shape)
    Y = X0 if rest is None else X0 - rest
    KY = K.tocsr() @ Y
    bp = -lam * np.einsum("ij,ij->i", N, KY)
    E0 = 0.5 * lam * float(np.einsum("ij,ij->", Y, KY))
    return Ap, bp, E0


def prior_smoothed(mesh: TriMesh, length: float, prior: str = "thin-plate") -> TriMesh:
    """The mesh low-pass filtered by the prior itself: ``argmin 1/2 |X - X_T|_M^2 + 1/2 ell^(2q) X^T K X``.

    Solves ``(M + ell^(2q) K) X = M X_T`` per coordinate (``M`` the lumped mass matrix, ``K``
    :func:`prior_stiffness` of order ``q``): features shorter than about ``length`` are damped,
    longer ones kept.  Used on a template whose fine-scale error the filter's prior (which
    acts on the deformation *from* the template) would otherwise keep (``docs/kalman.md``).

    Parameters
    ----------
    mesh : TriMesh
    length : float
        Smoothing length ``ell`` in metres (> 0).
    prior : {'membrane', 'thin-plate'}

    Returns
    -------
    TriMesh
        Same faces and vertex order, new vertices.
    """
    from .solve import MapSolver
    from .validate import as_positive

    ell = as_positive(length, "length")
    q = prior_order(prior)
    M = sp.diags(mesh.vertex_areas)
    A = (M + ell ** (2 * q) * prior_stiffness(mesh, prior)).tocsr()
    solver = MapSolver(A, order=q, coordinates=mesh.V, rtol=1e-10)
    X, _ = solver.solve(M @ mesh.V, x0=mesh.V.copy())
    return mesh.with_vertices(np.asarray(X))
