"""Static fit of a template surface to point clouds (MAP estimate, eqs. 12, 30-31).

The fit alternates two steps until the surface stops moving:

1. *attach*: every data point is attached to its closest surface point (open3d
   ``RaycastingScene``; triangle and barycentric coordinates) -- the measurement function
   ``h(u)`` of eq. (30) evaluated at the current estimate;
2. *solve*: the MAP update of the vertex offsets along the current vertex normals, i.e. eq. (12)
   for the linearized measurements (eq. 31) with the smoothness prior on the positions,
   ``(lam K o NN^T + H^T R^-1 H) delta = H^T R^-1 r - g``, solved with multigrid (hierarchy
   reused across iterations: only the data term changes).

With fixed-attachment springs the step minimizes an upper bound of the true energy (prior plus
squared point-to-surface distances), so the total energy decreases monotonically
(majorize-minimize); the convergence test is on the relative energy decrease and the step size.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from .errors import InputError
from .measurements import point_to_plane_terms, spring_terms
from .prior import offset_prior, prior_order, prior_stiffness, smoothness_weight
from .solve import MapSolver
from .surface import TriMesh
from .templates import make_template
from .validate import as_points, as_positive, as_sigma

__all__ = ["FitResult", "fit_surface"]

#: Iterations during which the prior weight follows the surface area (see fit_surface).
WARMUP = 3


@dataclass
class FitResult:
    """Result of :func:`fit_surface`.

    Attributes
    ----------
    mesh : TriMesh
        The fitted surface (template's faces and vertex order).
    template : TriMesh
        The template it started from.
    energy : list of float
        Total energy (prior + data) after every iteration, starting with the template's.
    iterations : list of dict
        Per-iteration statistics (residual RMS, step RMS, solver iterations, seconds).
    settings : dict
        The settings used (resolved defaults included).
    converged : bool
    """

    mesh: TriMesh
    template: TriMesh
    energy: list = field(default_factory=list)
    iterations: list = field(default_factory=list)
    settings: dict = field(default_factory=dict)
    converged: bool = False

    @property
    def V(self):
        return self.mesh.V

    @property
    def F(self):
        return self.mesh.F


def _data_term(mesh, P, sigma, measurement, N):
    att = mesh.closest_points(P)
    if measurement == "spring":
        meas = spring_terms(mesh, P, sigma, att, N)
    else:
        meas = point_to_plane_terms(mesh, P, sigma, att, N)
    return meas, att


def fit_surface(
    points,
    sigma=0.001,
    template="auto",
    *,
    resolution=None,
    prior: str = "thin-plate",
    smoothing: float | None = None,
    measurement: str = "spring",
    origins=None,
    max_iterations: int = 60,
    tol: float = 1e-6,
    rtol: float = 1e-6,
    callback=None,
) -> FitResult:
    """Fit a template to point data (already in one world frame).

    Parameters
    ----------
    points : (m, 3) float64, or a sequence of such arrays (several scans)
        Data points.
    sigma : float or (m,) float64
        Range noise standard deviation per point (metres); spring stiffness ``1 / sigma^2``.
    template : {'auto', 'sphere', 'plane'}, path, TriMesh or (V, F)
        Initial surface (see :mod:`surfkf.templates`).
    resolution : int or float, optional
        Template vertex count (>= 1) or edge length in metres (< 1); default follows the data
        density (about 8 points per vertex).
    prior : {'thin-plate', 'membrane'}
        Smoothness energy on the positions (Appendix A).
    smoothing : float, optional
        Smoothing length ``ell`` in metres (see :func:`surfkf.prior.smoothness_weight`);
        default: the template's mean edge length.
    measurement : {'spring', 'point-to-plane'}
        Fixed-attachment springs (monotone MM iteration) or point-to-plane springs.
    origins : (k, 3) float64, optional
        Sensor positions (used by ``template='auto'``).
    max_iterations : int
    tol : float
        Stop when the relative energy decrease falls below ``tol`` and the RMS step is below
        ``1e-3`` of the mean edge length.
    rtol : float
        Relative residual tolerance of each multigrid solve.
    callback : callable, optional
        Called as ``callback(iteration, mesh, stats)`` after every iteration.

    Returns
    -------
    FitResult
    """
    if isinstance(points, (list, tuple)) and len(points) and np.ndim(points[0]) == 2:
        arrays = [as_points(p, f"points[{i}]") for i, p in enumerate(points)]
        P = np.vstack(arrays)
        if np.ndim(sigma) == 0:
            s = as_sigma(sigma, P.shape[0])
        else:
            s = np.concatenate([as_sigma(si, a.shape[0]) for si, a in zip(sigma, arrays)])
    else:
        P = as_points(points)
        s = as_sigma(sigma, P.shape[0])
    if P.shape[0] < 4:
        raise InputError(f"points: a fit needs at least 4 points, got {P.shape[0]}")
    if measurement not in ("spring", "point-to-plane"):
        raise InputError(f"measurement: expected 'spring' or 'point-to-plane', got {measurement!r}")
    prior_order(prior)

    tmpl = make_template(template, P, resolution=resolution, origins=origins)
    mesh = tmpl
    K = prior_stiffness(tmpl, prior)
    ell = tmpl.mean_edge_length if smoothing is None else as_positive(smoothing, "smoothing")
    w = 1.0 / s**2
    result = FitResult(mesh, tmpl, settings=dict(
        template=template if isinstance(template, str) else "mesh", n_vertices=tmpl.n_vertices,
        prior=prior, smoothing=ell, measurement=measurement, n_points=int(P.shape[0]),
    ))
    solver = None
    delta = None
    prev_E = None
    edge = tmpl.mean_edge_length
    for it in range(max_iterations):
        t0 = time.perf_counter()
        N = mesh.vertex_normals
        meas, att = _data_term(mesh, P, s, measurement, N)
        # Data information density per area of the current surface sets lam (see prior.py); it is
        # frozen after a few warm-up iterations (the surface has reached the data by then), so the
        # objective is fixed and the energy decreases monotonically from there on.
        if it < WARMUP:
            lam = smoothness_weight(w.sum() / mesh.face_areas.sum(), ell, prior)
        Ap, bp, Ep = offset_prior(K, mesh.V, N, lam)
        Ad, bd = meas.normal_equations()
        E = Ep + meas.energy()
        if it == 0:
            result.energy.append(E)
        elif prev_E is not None:
            result.energy[-1] = E  # energy after re-attachment at the new surface
        A = (Ap + Ad).tocsr()
        # A vertex that no data touch and whose prior row vanishes would be singular.
        A = A + sp.diags(np.full(A.shape[0], 1e-12 * (A.diagonal().mean() + 1e-300)))
        b = bp + bd
        if solver is None:
            solver = MapSolver(A, order=prior_order(prior), coordinates=mesh.V, rtol=rtol)
        else:
            solver.update(A)
        delta, info = solver.solve(b, x0=None if delta is None else np.zeros_like(b))
        # Majorizer value after the step (exact: the offset energy is quadratic).
        E_new = E - float(b @ delta) + 0.5 * float(delta @ (A @ delta))
        mesh = mesh.with_vertices(mesh.V + delta[:, None] * N)
        step_rms = float(np.sqrt(np.mean(delta**2)))
        stats = dict(
            iteration=it, energy=E, energy_bound=E_new, residual_rms=float(np.sqrt(np.mean(meas.r**2))),
            step_rms=step_rms, solver_iterations=info.iterations, solver_method=info.method,
            lam=lam, seconds=time.perf_counter() - t0,
        )
        result.iterations.append(stats)
        result.energy.append(E_new)
        if callback is not None:
            callback(it, mesh, stats)
        rel = (E - E_new) / max(abs(E), 1e-300)
        prev_E = E
        if it >= WARMUP and rel < tol and step_rms < 1e-3 * edge:
            result.converged = True
            break
    # Final energy at the final attachments.
    meas, _ = _data_term(mesh, P, s, measurement, mesh.vertex_normals)
    _, _, Ep = offset_prior(K, mesh.V, mesh.vertex_normals, lam)
    result.energy[-1] = Ep + meas.energy()
    result.mesh = mesh
    return result
