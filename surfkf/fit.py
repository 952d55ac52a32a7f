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

#: Minimum iterations of the adaptation phase (see fit_surface).
WARMUP = 3
#: Upper bound of the robust inlier scale relative to the nominal sigma.
ROBUST_MAX_SCALE = 20.0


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
    system: sp.csr_matrix | None = None

    def normal_variance(self, method: str = "auto", rng=0) -> np.ndarray:
        """Posterior variance ``(n,)`` of each vertex along its normal: ``diag(A^-1)`` (App. C).

        ``A`` is the posterior information of the normal offsets at the fitted surface
        (prior plus linearized data term, eqs. 12, 31).
        """
        from .uncertainty import posterior_variance

        return posterior_variance(self.system, method=method, rng=rng).variance

    @property
    def V(self):
        return self.mesh.V

    @property
    def F(self):
        return self.mesh.F


def isolated_points(P: np.ndarray, k: int = 8, factor: float = 3.0) -> np.ndarray:
    """Mask of points far from their ``k`` nearest neighbours (kd-tree): likely gross outliers.

    A point is isolated when its distance to its k-th neighbour exceeds ``factor`` times the
    median of that distance over all points (scans sample surfaces densely; outliers along rays
    or in the bounding box are sparse).
    """
    from scipy.spatial import cKDTree

    if P.shape[0] <= k:
        return np.zeros(P.shape[0], bool)
    dk = cKDTree(P).query(P, k=k + 1)[0][:, -1]
    return dk > factor * np.median(dk)


class _DataModel:
    """The data term of the fit: Gaussian springs, or contaminated-Gaussian springs (eq. 35).

    The robust sensor is annealed while the fit adapts: the lower bound on the inlier noise scale
    starts at the robust spread of the template's residuals and halves whenever the surface has
    settled at the current scale (RMS step below half of it), down to the nominal sigma; EM
    estimates scale, epsilon and the outlier spread within those bounds.  A far template (all residuals large) thus starts with everything
    an inlier and sharpens as it approaches the data; then the model is frozen.
    """

    def __init__(self, P, s, measurement, outliers):
        self.P, self.s, self.measurement, self.outliers = P, s, measurement, outliers
        self.kind = "point-to-plane" if measurement == "point-to-plane" else "spring"
        self.areas = None  # slippery: the quadrature measure, frozen with the sensor model
        self.model = None
        self.frozen = False
        self.start = None
        self.it = 0
        lo, hi = P.min(axis=0), P.max(axis=0)
        self.extent = float(np.linalg.norm(hi - lo)) or 1.0
        # While adapting, isolated points are left out: a far template cannot yet tell them
        # from data, and sparse outliers in front of the surface would hold it back.
        self.dense = None if outliers == "off" else ~isolated_points(P)
        self.use_all = False

    def finish_adapting(self) -> None:
        """From now on: every point, and one more estimate of the sensor model, then fixed."""
        self.use_all = True
        self.model = None

    def lower_scale(self) -> float:
        return min(ROBUST_MAX_SCALE, max(1.0, self.start * 0.5**self.it))

    @property
    def annealed(self) -> bool:
        return self.outliers == "off" or (self.start is not None and self.lower_scale() <= 1.0)

    def advance(self, step_rms: float) -> None:
        """Halve the lower noise-scale bound once the surface has settled at the current one."""
        if self.start is not None and step_rms < 0.5 * self.lower_scale() * float(np.median(self.s)):
            self.it += 1

    def terms(self, mesh, N):
        """``(Measurement, true data energy, inlier probabilities or None)`` at ``mesh``."""
        if self.outliers == "off":
            if self.measurement == "slippery":
                return self._slippery(mesh, N, self.P, self.s, None)
            att = mesh.closest_points(self.P)
            make = spring_terms if self.kind == "spring" else point_to_plane_terms
            meas = make(mesh, self.P, self.s, att, N)
            return meas, meas.energy(), None
        from .robust import ContaminatedGaussian, estimate_parameters, robust_terms

        if not self.use_all and self.dense is not None and self.dense.sum() >= 4:
            P, s = self.P[self.dense], self.s[self.dense]
        else:
            P, s = self.P, self.s
        att = mesh.closest_points(P)
        d = P - att.points
        r = np.linalg.norm(d, axis=1) if self.kind == "spring" else np.abs(np.einsum("mj,mj->m", att.normals, d))
        if not self.frozen or self.model is None:
            if self.start is None:
                self.start = float(np.median(r / s) / 0.6745)
            lo = self.lower_scale()
            if self.outliers == "auto":
                self.model = estimate_parameters(r, s, extent=self.extent,
                                                 scale_bounds=(lo, ROBUST_MAX_SCALE)).model
            else:
                self.model = ContaminatedGaussian(s * lo, epsilon=float(self.outliers))
        if self.measurement == "slippery":
            return self._slippery(mesh, N, P, None, self.model)
        meas, st = robust_terms(mesh, P, self.model, att, N, kind=self.kind)
        return meas, st.energy, st.responsibilities

    def _slippery(self, mesh, N, P, s, model):
        """Slippery springs (eqs. 36-37), Gaussian or contaminated-Gaussian kernel."""
        from .slippery import slippery_terms

        if self.frozen and self.areas is None:
            self.areas = mesh.face_areas.copy()  # a fixed measure keeps the EM bound exact
        if model is None:
            meas, st = slippery_terms(mesh, P, s, N, areas=self.areas)
            return meas, st.energy, None
        meas, st = slippery_terms(mesh, P, None, N, kernel=model, areas=self.areas)
        return meas, st.energy, 1.0 - st.outlier


def fit_surface(
    points,
    sigma=0.001,
    template="auto",
    *,
    resolution=None,
    prior: str = "thin-plate",
    smoothing: float | None = None,
    measurement: str = "spring",
    outliers="auto",
    origins=None,
    max_iterations: int = 60,
    max_adapt: int = 30,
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
    measurement : {'spring', 'point-to-plane', 'slippery'}
        Fixed-attachment springs at the closest point (monotone MM iteration), point-to-plane
        springs, or slippery springs (eqs. 36-37: the attachment marginalized over nearby
        triangles; EM, monotone once the measure is frozen).
    outliers : 'auto', 'off' or float
        Contaminated-Gaussian sensor (eq. 35) with parameters estimated by EM (``'auto'``),
        plain Gaussian springs (``'off'``), or a fixed outlier fraction.
    origins : (k, 3) float64, optional
        Sensor positions (used by ``template='auto'``).
    max_iterations : int
    max_adapt : int
        Iterations of the adaptation phase at most (see Notes).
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

    Notes
    -----
    Two phases.  While the surface is still travelling toward the data (RMS step above a tenth
    of the vertex spacing, at most ``max_adapt`` iterations) the prior weight follows the
    surface's area and the robust sensor's parameters are re-estimated by EM from the current
    residuals: an annealing from the template's scale down to the sensor's.  Then both are
    frozen, the objective is fixed, and every further iteration is a majorize-minimize step
    whose true energy (prior + ``sum -log p(d_i | closest point)``) cannot increase.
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
    if measurement not in ("spring", "point-to-plane", "slippery"):
        raise InputError(f"measurement: expected 'spring', 'point-to-plane' or 'slippery', got {measurement!r}")
    if not (outliers in ("auto", "off") or (isinstance(outliers, float) and 0.0 < outliers < 1.0)):
        raise InputError(f"outliers: expected 'auto', 'off' or a fraction in (0, 1), got {outliers!r}")
    prior_order(prior)

    tmpl = make_template(template, P, resolution=resolution, origins=origins)
    mesh = tmpl
    K = prior_stiffness(tmpl, prior)
    ell = tmpl.mean_edge_length if smoothing is None else as_positive(smoothing, "smoothing")
    data = _DataModel(P, s, measurement, outliers)
    result = FitResult(mesh, tmpl, settings=dict(
        template=template if isinstance(template, str) else "mesh", n_vertices=tmpl.n_vertices,
        prior=prior, smoothing=ell, measurement=measurement, outliers=outliers, n_points=int(P.shape[0]),
    ))
    solver = None
    edge = tmpl.mean_edge_length
    frozen_at = None
    lam = None
    for it in range(max_iterations):
        t0 = time.perf_counter()
        N = mesh.vertex_normals
        meas, E_data, inlier = data.terms(mesh, N)
        if frozen_at is None:
            # The prior weight follows the *effective* data information (robust stiffnesses),
            # so down-weighting suspect points never lets the prior shrink the surface.
            rows = 3 if data.kind == "spring" else 1
            lam = smoothness_weight(meas.Rinv.sum() / rows / mesh.face_areas.sum(), ell, prior)
        else:
            data.frozen = True  # the sensor model of the first MM iteration stays fixed
        Ap, bp, Ep = offset_prior(K, mesh.V, N, lam)
        Ad, bd = meas.normal_equations()
        E = Ep + E_data
        if it == 0:
            result.energy.append(E)
        else:
            result.energy[-1] = E  # the true energy at the new surface, re-attached
        A = (Ap + Ad).tocsr()
        # A vertex that no data touch and whose prior row vanishes would be singular.
        A = A + sp.diags(np.full(A.shape[0], 1e-12 * (A.diagonal().mean() + 1e-300)))
        b = bp + bd
        if solver is None:
            solver = MapSolver(A, order=prior_order(prior), coordinates=mesh.V, rtol=rtol)
        else:
            solver.update(A)
        delta, info = solver.solve(b)
        # Majorizer value after the step (exact: the offset energy is quadratic).
        E_new = E - float(b @ delta) + 0.5 * float(delta @ (A @ delta))
        mesh = mesh.with_vertices(mesh.V + delta[:, None] * N)
        step_rms = float(np.sqrt(np.mean(delta**2)))
        stats = dict(
            iteration=it, energy=E, energy_bound=E_new, residual_rms=float(np.sqrt(np.mean(meas.r**2))),
            step_rms=step_rms, solver_iterations=info.iterations, solver_method=info.method,
            lam=lam, phase="adapt" if frozen_at is None else "mm", seconds=time.perf_counter() - t0,
        )
        if inlier is not None:
            stats["inlier_fraction"] = float(np.mean(inlier > 0.5))
            stats["sigma1"] = float(np.median(data.model.sigma1))
            stats["epsilon"] = float(data.model.epsilon)
        result.iterations.append(stats)
        result.energy.append(E_new)
        if callback is not None:
            callback(it, mesh, stats)
        if frozen_at is None:
            data.advance(step_rms)
            if (it >= WARMUP - 1 and data.annealed and step_rms < 0.1 * edge) or it + 1 >= max_adapt:
                frozen_at = it + 1
                data.finish_adapting()
        elif (E - E_new) / max(abs(E), 1e-300) < tol and step_rms < 1e-3 * edge:
            result.converged = True
            break
    # Final energy and posterior system at the final attachments.
    N = mesh.vertex_normals
    meas, E_data, _ = data.terms(mesh, N)
    Ap, _, Ep = offset_prior(K, mesh.V, N, lam)
    result.energy[-1] = Ep + E_data
    result.system = (Ap + meas.normal_equations()[0]).tocsr()
    result.settings["frozen_at"] = frozen_at
    result.settings["smoothing"] = ell
    result.settings["prior_weight"] = lam
    result.mesh = mesh
    return result
