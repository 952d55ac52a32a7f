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

While the surface is still adapting (travelling from the template, annealing the robust sensor)
only a fixed, order-independent subsample of the points (about ``ADAPT_POINTS_PER_VERTEX`` per
vertex, stiffnesses scaled up to keep the data information) is attached: closest-point queries
from a far template are the most expensive step of the fit, and accuracy only matters once the
objective is frozen, where every point is used.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from .errors import InputError
from .measurements import point_to_plane_terms, spring_terms
from .prior import default_smoothing, offset_prior, prior_order, prior_stiffness, smoothness_weight
from .solve import MapSolver
from .surface import Attachment, TriMesh
from .templates import FIT_POINTS_PER_VERTEX, _target_vertices, make_template
from .threads import blas_single_threaded
from .validate import as_directions, as_points, as_positive, as_sigma

__all__ = ["FitResult", "fit_surface"]

#: Minimum iterations of the adaptation phase (see fit_surface).  One: a template that starts
#: at the data (the implicit one) has nothing to adapt, and a far one keeps adapting anyway
#: (its steps exceed a tenth of an edge, its robust scale is not yet annealed).
WARMUP = 1
#: Convergence: RMS step below this many mean edge lengths (with the relative energy test).
STEP_TOL = 1e-3
#: Upper bound of the robust inlier scale relative to the nominal sigma.
ROBUST_MAX_SCALE = 20.0
#: Data points per template vertex attached while the fit adapts (all points afterwards).
ADAPT_POINTS_PER_VERTEX = 3.0
#: Relative residual tolerance of the multigrid solves while the fit adapts.
ADAPT_RTOL = 1e-3
#: Slippery springs in the fit: pairs below exp(-SLIPPERY_PRUNE_LOG) of a point's best triangle
#: are dropped (1e-7: far below the float32 precision of the attachments; 3x fewer pairs than
#: the exhaustive default of :func:`surfkf.slippery.slippery_terms`).
SLIPPERY_PRUNE_LOG = 16.0
#: Ray-consistent Gauss-Newton steps (at most) from the adapted surface when the sensors are
#: known (``toward``; see fit_surface), as a correction after the closest-point fit, and how far
#: along a ray (in mean edge lengths) its crossing is searched.  From the adapted surface the
#: benchmark scans took one step (the second, 1.5 um, was below the tolerance), the sphere of
#: tests/test_fit.py two, blob3 at 2 mm noise three.  As a correction, more than two steps let
#: a slowly contracting correction pass (the quick benchmark's 832-vertex template: 0.19, 0.10,
#: 0.05, 0.04 mm kept gave 0.68 mm chamfer; the closest-point fit, 0.51 mm).
RAY_ITERATIONS, RAY_CORRECTION_ITERATIONS = 4, 2
RAY_REACH_EDGES = 3.0
#: ... or this many noise levels, if more (noise comparable to the edges).
RAY_REACH_SIGMAS = 4.0
#: Ray steps from the adapted surface go on while each is at most this fraction of the one
#: before; as a correction after the closest-point fit they are kept if the last is at most this
#: fraction of the first (otherwise the closest-point fit stands).
RAY_CONTRACTION = 0.5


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
        Total energy (prior + data) after every adaptation and majorize-minimize iteration,
        starting with the template's (the ray steps' objective is another: not in it).
    iterations : list of dict
        Per-iteration statistics (residual RMS, step RMS, solver iterations, seconds).
    settings : dict
        The settings used (resolved defaults included).
    converged : bool
        The iteration that produced ``mesh`` met its convergence test: the majorize-minimize
        iteration (closest points), or with ``toward`` the ray steps when they are kept
        (``settings['ray_kept']``): their last step was below the tolerance, or the steps still
        to come were bounded below it (``remaining_bound`` in that step's statistics).
    system : (n, n) csr_matrix
        Posterior information of the normal offsets at ``mesh`` (prior plus linearized data
        term, eqs. 12, 31).
    attachment : surfkf.surface.Attachment or None
        Where every point was attached when ``system`` was assembled at ``mesh`` (closest points
        or ray crossings; when the ray steps ended on the bound of the steps to come, the
        crossings on the surface before the last step, carried to ``mesh`` with their triangles
        and barycentric coordinates), row ``i`` for point ``i`` as given; ``None`` where no single
        attachment exists (slippery springs) or the last assembly used the adaptation's subsample.
    data_sigma : (m,) float64
        Noise level of every point in that data term: the given ``sigma`` times the robust
        sensor's inlier scale (eq. 35; 1 with ``outliers='off'``), along the rays also times
        ``g^-1/2`` with ``g`` the incidence factor of its crossing (:mod:`surfkf.incidence`;
        ``cos^-2(1-p)`` at its attachment over the inlier mean, 1 without a ray): the noise along
        the normal up to one common factor, which the calibrated variance estimates from the residuals
        (:func:`surfkf.calibration.noise_scale`).  ``system``'s data part was
        built with it, so it is what residuals are measured against
        (:func:`surfkf.calibration.calibrated_fit_variance`).
    points_digest : str or None
        :func:`points_digest` of the fitted points (with ``attachment``): the attachment is
        reused only for the same points in the same order.
    """

    mesh: TriMesh
    template: TriMesh
    energy: list = field(default_factory=list)
    iterations: list = field(default_factory=list)
    settings: dict = field(default_factory=dict)
    converged: bool = False
    system: sp.csr_matrix | None = None
    attachment: Attachment | None = None
    data_sigma: np.ndarray | None = None
    points_digest: str | None = None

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


#: A point is isolated beyond this many times the median distance to the k-th neighbour.
ISOLATION_FACTOR = 3.0


def isolated_points(P: np.ndarray, k: int = 8, factor: float = ISOLATION_FACTOR, subset=None) -> np.ndarray:
    """Mask of points far from their ``k`` nearest neighbours (kd-tree): likely gross outliers.

    A point is isolated when its distance to its k-th neighbour exceeds ``factor`` times the
    median of that distance over all points (scans sample surfaces densely; outliers along rays
    or in the bounding box are sparse).  With ``subset`` (a boolean mask or indices) only those
    points are tested (against all of ``P``; the median over the subset) and the mask has the
    subset's length.
    """
    from scipy.spatial import cKDTree

    Q = P if subset is None else P[subset]
    if P.shape[0] <= k or Q.shape[0] == 0:
        return np.zeros(Q.shape[0], bool)
    return _far_from_neighbours(cKDTree(P).query(Q, k=k + 1, workers=-1)[0][:, -1], factor)


def _far_from_neighbours(dk: np.ndarray, factor: float = ISOLATION_FACTOR) -> np.ndarray:
    """:func:`isolated_points`' rule on the k-th neighbour distances ``dk`` of the tested points."""
    return dk > factor * np.median(dk)


def hash_subsample(P: np.ndarray, fraction: float) -> np.ndarray:
    """Mask keeping about ``fraction`` of the points, chosen by a hash of their coordinates.

    The choice depends only on each point's own coordinates (rounded to float32), so it does not
    depend on the order of the points or on their input precision, and needs no random state.
    """
    if fraction >= 1.0:
        return np.ones(P.shape[0], bool)
    return (value_hash(P) >> np.uint64(11)).astype(np.float64) < fraction * float(2**53)


def value_hash(X) -> np.ndarray:
    """``(m,) uint64`` hash of each row of ``X : (m, k)`` from its values rounded to float32
    (splitmix64-style mixing of each column's bits): the same for the same values whatever the
    rows' order or input precision, with no random state."""
    b = np.ascontiguousarray(X, dtype=np.float32).view(np.uint32).astype(np.uint64)
    h = np.zeros(b.shape[0], np.uint64)
    with np.errstate(over="ignore"):
        for c in range(b.shape[1]):
            h = (h ^ b[:, c]) * np.uint64(0x9E3779B97F4A7C15)
            h ^= h >> np.uint64(31)
            h *= np.uint64(0xBF58476D1CE4E5B9)
            h ^= h >> np.uint64(29)
    return h


class _DataModel:
    """The data term of the fit: Gaussian springs, or contaminated-Gaussian springs (eq. 35).

    The robust sensor is annealed while the fit adapts: the lower bound on the inlier noise scale
    starts at the robust spread of the template's residuals and, whenever the surface has settled
    at the current scale (RMS step below half of it), drops to twice the robust spread of the
    current residuals (at least halving, never below the nominal sigma); EM estimates scale,
    epsilon and the outlier spread within those bounds.  A far template (all residuals large)
    thus starts with everything an inlier and sharpens as it approaches the data; then the model
    is frozen.

    While adapting, a hash subsample of the points is used (see :func:`hash_subsample`), without
    its isolated points, with stiffnesses scaled by ``1 / fraction`` so that the information (and
    the prior weight that follows it) is that of all the non-isolated points.  Slippery springs
    (expensive: a dozen point-triangle pairs per point) start once the objective is frozen; the
    surface adapts with closest-point springs.
    """

    def __init__(self, P, s, measurement, outliers, n_vertices):
        self.P, self.s, self.measurement, self.outliers = P, s, measurement, outliers
        self.kind = "point-to-plane" if measurement == "point-to-plane" else "spring"
        self.areas = None  # slippery: the quadrature measure, frozen with the sensor model
        self.model = None
        self.frozen = False
        self.start = None
        self.lo = None
        self.spread = None
        lo, hi = P.min(axis=0), P.max(axis=0)
        self.extent = float(np.linalg.norm(hi - lo)) or 1.0
        m = P.shape[0]
        sub = np.flatnonzero(hash_subsample(P, ADAPT_POINTS_PER_VERTEX * n_vertices / m))
        if sub.size < 4:
            sub = np.arange(m)
        if outliers != "off":
            # While adapting, isolated points are left out: a far template cannot yet tell them
            # from data, and sparse outliers in front of the surface would hold it back.
            dense = ~isolated_points(P, subset=sub)
            if dense.sum() >= 4:
                # Stiffness scale: the subsample stands for all non-isolated points.
                self.weight = m * float(dense.mean()) / int(dense.sum())
                sub = sub[dense]
            else:
                self.weight = m / sub.size
        else:
            self.weight = m / sub.size
        self.sub = sub
        self.use_all = False
        self.toward = None  # (m, 3) directions toward the sensors: attach along the rays
        self.reach = None
        self.last = None  # (mesh, Attachment) of the last evaluation with every point
        self.exponent = None  # along-ray noise exponent p of the ray phase (surfkf.incidence)
        self.gain = None  # its per-point stiffness factors at the last evaluation

    def attach(self, mesh, P, hold: bool = False):
        """Closest points, or (after :meth:`use_rays`) the crossings of the points' sensor rays
        (then also which rows have one, else None); with ``hold``, the last evaluation's
        attachments (triangles and barycentric coordinates) on ``mesh``."""
        if hold:
            att = self.last[1]
            return mesh.attachment_at(att.face, att.bary), None
        if self.toward is None or not self.use_all:
            return mesh.closest_points(P), None
        return mesh.ray_points(P, self.toward, self.reach)

    def _incidence(self, att, hit, P, inlier):
        """Per-point stiffness factors ``(sigma / sigma_n)^2`` of the ray phase (None otherwise).

        ``sigma_n = sigma cos^(1-p)`` is a return's noise along the normal
        (:mod:`surfkf.incidence`), ``theta`` between the point's ray and the normal where it is
        attached: a crossing, or for a ray without one the closest point, whose residual is the
        normal component of the same along-ray error (near the silhouettes of few views these
        hold the edges of the seen region; measured on blob9 from 3 views: 0.064 mm, 0.072 with
        them at factor 1, cosines clipped at 0.3).  ``p`` is estimated once, with the sensor
        model, from the along-ray residuals ``|P - att|`` of the crossings within ``FIT_COS_MIN`` of
        head-on (weighted by the inlier
        probabilities, the search reach accounted for), and the factors are frozen with it.
        They are divided by their inlier mean: the information, and so the meaning of the prior
        weight that follows it, stays the sensor model's (the MAP depends only on the weights'
        ratios).  Rows without a ray keep factor 1; when the residuals cannot tell ``p``
        (``nan``) the weights stay uniform.
        """
        from .incidence import COS_CLIP, FIT_COS_MIN, incidence_cosines, incidence_exponent, normal_noise_factor

        if self.toward is None or not self.use_all:
            self.gain = None
            return None
        if self.exponent is None:
            r = np.linalg.norm(P - att.points, axis=1)
            hit = np.zeros(len(r), bool) if hit is None else hit
            raw = incidence_cosines(att.normals, self.toward, clip=1e-12)
            w = np.ones_like(r) if inlier is None else inlier
            use = hit & (raw > FIT_COS_MIN)
            self.exponent = incidence_exponent(r[use], self.s[use], raw[use], w[use], reach=self.reach)
            self.gain = None
            ray = np.linalg.norm(self.toward, axis=1) > 0  # rows without a ray keep factor 1
            if np.isfinite(self.exponent) and float(w[ray].sum()) > 0:
                f = normal_noise_factor(np.maximum(raw[ray], COS_CLIP), self.exponent) ** -2.0
                self.gain = np.ones_like(r)
                self.gain[ray] = f / (float(w[ray] @ f) / float(w[ray].sum()))
        return self.gain

    def noise_levels(self) -> np.ndarray:
        """``(m,)`` noise level of every point in the current data term (``sigma1 = scale sigma``
        of the robust sensor, the given sigma of Gaussian springs), along the normal in the ray
        phase (:meth:`_incidence`)."""
        g = 1.0 if self.gain is None else 1.0 / np.sqrt(self.gain)
        if self.model is None:
            return self.s * g
        used = self.s if self.use_all else self.s[self.sub]
        return float(np.median(np.asarray(self.model.sigma1) / used)) * self.s * g

    def use_rays(self, toward, reach) -> None:
        """From now on attach every point where its sensor ray crosses the surface (``None``:
        at its closest point again)."""
        if toward is not None:
            length = np.linalg.norm(toward, axis=1, keepdims=True)
            toward = toward / np.where(length > 0, length, 1.0)
        self.toward, self.reach = toward, None if reach is None else float(reach)
        self.exponent, self.gain = None, None

    def finish_adapting(self) -> None:
        """From now on: every point, and one more estimate of the sensor model, then fixed."""
        self.use_all = True
        self.model = None

    @property
    def annealed(self) -> bool:
        return self.outliers == "off" or (self.lo is not None and self.lo <= 1.0)

    def advance(self, step_rms: float) -> None:
        """Lower the noise-scale bound once the surface has settled at the current one."""
        if self.lo is not None and step_rms < 0.5 * self.lo * float(np.median(self.s)):
            self.lo = max(1.0, min(0.5 * self.lo, 2.0 * self.spread))

    def terms(self, mesh, N, hold: bool = False):
        """``(Measurement, true data energy, inlier probabilities or None)`` at ``mesh`` (``hold``:
        attached as at the last evaluation, :meth:`attach`)."""
        if self.use_all:
            P, s, wt = self.P, self.s, 1.0
        else:
            P, s, wt = self.P[self.sub], self.s[self.sub], self.weight
        slippery = self.measurement == "slippery" and self.use_all
        if self.outliers == "off":
            if slippery:
                self.last = None
                return self._slippery(mesh, N, P, s, None)
            att, hit = self.attach(mesh, P, hold)
            self.last = (mesh, att) if self.use_all else None
            make = spring_terms if self.kind == "spring" else point_to_plane_terms
            meas = make(mesh, P, s, att, N)
            gain = self._incidence(att, hit, P, None)
            E = wt * meas.energy()
            return _scaled(meas, wt if gain is None else wt * gain), E, None
        from .robust import ContaminatedGaussian, estimate_parameters, robust_terms

        att, hit = self.attach(mesh, P, hold)
        self.last = (mesh, att) if self.use_all else None
        d = P - att.points
        r = np.linalg.norm(d, axis=1) if self.kind == "spring" else np.abs(np.einsum("mj,mj->m", att.normals, d))
        if not self.frozen or self.model is None:
            self.spread = float(np.median(r / s) / 0.6745)
            if self.start is None:
                self.start = self.spread
                self.lo = min(ROBUST_MAX_SCALE, max(1.0, self.start))
            if self.outliers == "auto":
                self.model = estimate_parameters(r, s, extent=self.extent,
                                                 scale_bounds=(self.lo, ROBUST_MAX_SCALE)).model
            else:
                self.model = ContaminatedGaussian(s * self.lo, epsilon=float(self.outliers))
        if slippery:
            self.last = None
            return self._slippery(mesh, N, P, None, self.model)
        meas, st = robust_terms(mesh, P, self.model, att, N, kind=self.kind)
        gain = self._incidence(att, hit, P, st.responsibilities)
        return _scaled(meas, wt if gain is None else wt * gain), wt * st.energy, st.responsibilities

    def _slippery(self, mesh, N, P, s, model):
        """Slippery springs (eqs. 36-37), Gaussian or contaminated-Gaussian kernel."""
        from .slippery import auto_k, slippery_terms

        if self.areas is None:
            self.areas = mesh.face_areas.copy()  # a fixed measure keeps the EM bound exact
            # Triangles within 3 sigma (plus an edge) of the closest point; with the pruning
            # below the rest carry less than 1e-6 of a point's responsibility.
            self.k = auto_k(mesh, s if model is None else model.sigma1, radius=3.0)
        kw = dict(areas=self.areas, prune_log=SLIPPERY_PRUNE_LOG, k=self.k)
        if model is None:
            meas, st = slippery_terms(mesh, P, s, N, **kw)
            return meas, st.energy, None
        meas, st = slippery_terms(mesh, P, None, N, kernel=model, **kw)
        return meas, st.energy, 1.0 - st.outlier


def points_digest(P) -> str:
    """Digest of a point array as float64 (order and values): ties an attachment to its points."""
    import hashlib

    return hashlib.blake2b(np.ascontiguousarray(P, dtype=np.float64).tobytes(), digest_size=16).hexdigest()


def _settled(step_rms: float, E: float, E_bound: float, edge: float, tol: float, solved: bool) -> bool:
    """Majorize-minimize stopping rule: the majorizer's minimizer (``solved``: the solve
    converged, so the step is that minimizer, not a breakdown's zero) is within ``STEP_TOL``
    edges and lowers it by less than ``tol`` (relative).  The majorizer touches the energy at
    the current surface with the same gradient, so the surface is then stationary to that
    tolerance."""
    return solved and step_rms < STEP_TOL * edge and (E - E_bound) <= tol * max(abs(E), 1e-300)


def ray_reach(edge: float, sigma) -> float:
    """How far along a ray its crossing is searched: :data:`RAY_REACH_EDGES` mean edge lengths,
    or :data:`RAY_REACH_SIGMAS` noise levels (the median of ``sigma``) if more."""
    return max(RAY_REACH_EDGES * float(edge), RAY_REACH_SIGMAS * float(np.median(sigma)))


def _with_floor(A) -> sp.csr_matrix:
    """``A`` plus a negligible diagonal: a vertex no data touch and whose prior row vanishes
    would make it singular."""
    A = A.tocsr()
    return A + sp.diags(np.full(A.shape[0], 1e-12 * (A.diagonal().mean() + 1e-300)))


def _scaled(meas, weight):
    """The measurement with its stiffnesses multiplied by ``weight`` (scalar or per point)."""
    return meas if np.ndim(weight) == 0 and weight == 1.0 else meas.scaled(weight)


@blas_single_threaded
def fit_surface(
    points,
    sigma=0.001,
    template="auto",
    *,
    resolution=None,
    prior: str = "thin-plate",
    smoothing=None,
    measurement: str = "spring",
    outliers="auto",
    origins=None,
    toward=None,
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
        density (about ``FIT_POINTS_PER_VERTEX`` = 24 points per vertex).
    prior : {'thin-plate', 'membrane'}
        Smoothness energy on the positions (Appendix A).
    smoothing : float, 'auto' or None
        Smoothing length ``ell`` in metres (see :func:`surfkf.prior.smoothness_weight`), or
        ``'auto'``: chosen from the data where the objective is frozen, by Stein's unbiased risk
        estimate over a geometric grid of lengths around the mean edge of a mesh with 8 points
        per vertex (:func:`surfkf.prior.default_smoothing`; see
        :mod:`surfkf.smoothing_selection`; the choice is in ``settings['smoothing_selection']``,
        absent if the objective never froze, e.g. the iterations ran out while adapting;
        more accurate on dense all-round scans, but the calibrated variance is not yet
        calibrated at the lengths it chooses, docs/benchmarks.md).  Default (None): for a
        template built here at the default resolution the mean edge of a mesh with 8 points per
        vertex, otherwise the template's mean edge length.
    measurement : {'spring', 'point-to-plane', 'slippery'}
        Fixed-attachment springs at the closest point (monotone MM iteration), point-to-plane
        springs, or slippery springs (eqs. 36-37: the attachment marginalized over nearby
        triangles; EM, monotone once the measure is frozen).
    outliers : 'auto', 'off' or float
        Contaminated-Gaussian sensor (eq. 35) with parameters estimated by EM (``'auto'``),
        plain Gaussian springs (``'off'``), or a fixed outlier fraction.
    origins : (k, 3) float64, optional
        Sensor positions (used by ``template='auto'``).
    toward : (m, 3) float64, optional
        Direction from each point toward the sensor that measured it (e.g.
        :meth:`surfkf.io.Frame.toward_sensor`; one array per scan with a list of scans).  Once the
        adaptation ends, every point is attached where its ray crosses the surface (up to
        :data:`RAY_ITERATIONS` steps, see Notes); ignored by ``measurement='slippery'``.
    max_iterations : int
    max_adapt : int
        Iterations of the adaptation phase at most (see Notes).
    tol : float
        Stop when the relative energy decrease falls below ``tol`` and the RMS step is below
        ``STEP_TOL`` (1e-3) of the mean edge length (see Notes).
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

    The adaptation attaches a fixed hash subsample of about ``ADAPT_POINTS_PER_VERTEX`` points
    per vertex (stiffnesses scaled to the full information) and solves to ``ADAPT_RTOL``; with
    ``measurement='slippery'`` it uses closest-point springs, and the slippery springs (the
    frozen objective) start with the first majorize-minimize iteration.  The iteration stops when
    the step it would take is below ``STEP_TOL`` edges and lowers the majorizer by less than
    ``tol`` (relative): the majorizer touches the energy at the current surface with the same
    gradient, so that surface is stationary, and the step is not taken, so the system just built
    is the posterior one (no re-attachment after the last step).  The older test on the true
    energy at the re-attached surface still applies.

    With ``toward``, Gauss-Newton steps on the ray-consistent residuals replace the
    majorize-minimize iterations once the objective is fixed
    (:meth:`surfkf.surface.TriMesh.ray_points`: a range sensor errs along its rays; closest
    points put every convex part ``kappa (e sin theta)^2 / 2`` too far out, 0.1-0.4 mm at 2 mm
    noise on the benchmark objects), with the sensor model estimated once from the ray residuals
    and the prior of the adaptation; points whose ray does not cross the surface within
    :data:`RAY_REACH_EDGES` edges (or :data:`RAY_REACH_SIGMAS` noise levels) keep their closest
    point.  With the rays known, every spring is weighted by the noise its return has along the
    surface normal, ``sigma cos(theta)^(1-p)`` at incidence ``theta`` (:mod:`surfkf.incidence`),
    ``p`` (how the along-ray noise grows at grazing incidence) estimated with the sensor model
    from the ray residuals and frozen with it (``settings['incidence_exponent']``): a constant
    along-ray noise makes grazing returns the most precise (measured on 147k points of a torus:
    chamfer 0.0495 -> 0.0390 mm with ``p`` 0.05 for the true 0; 0.95 for the true 1).
    They go on while every step is at most :data:`RAY_CONTRACTION` of the one before, until
    one is below ``STEP_TOL`` edges (settled: not taken, ``converged``) or the steps still to
    come, at most ``step q / (1 - q)`` at the measured contraction ``q``, would be (taken; the
    system is then assembled at the new surface with the points attached where they were), at
    most :data:`RAY_ITERATIONS`.  If they do not settle so (a template still far from the data), the
    closest-point iterations run from the adapted surface as without ``toward``; then (also when
    the iterations ran out while adapting) at most :data:`RAY_CORRECTION_ITERATIONS` ray steps
    follow as a correction, kept if they settle or the last is at most :data:`RAY_CONTRACTION` of
    the first (``settings['ray_kept']``; otherwise the
    closest-point fit stands; ``settings['ray_steps']`` counts the steps taken and kept).  The
    ray steps' objective is not the closest-point one, so they are not part of ``energy``
    (their statistics are in ``iterations`` with ``phase='ray'``); ``system`` is then the one at
    the final ray attachments.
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
    U = None if toward is None else as_directions(toward, P.shape[0])
    if measurement not in ("spring", "point-to-plane", "slippery"):
        raise InputError(f"measurement: expected 'spring', 'point-to-plane' or 'slippery', got {measurement!r}")
    if not (outliers in ("auto", "off") or (isinstance(outliers, float) and 0.0 < outliers < 1.0)):
        raise InputError(f"outliers: expected 'auto', 'off' or a fraction in (0, 1), got {outliers!r}")
    prior_order(prior)

    # a template built here at the default resolution (not a mesh given or read from a file)
    built = resolution is None and isinstance(template, str) and template in ("auto", "implicit", "sphere", "plane")
    if built:
        resolution = _target_vertices(P.shape[0], None, FIT_POINTS_PER_VERTEX)
    tmpl = make_template(template, P, resolution=resolution, origins=origins)
    mesh = tmpl
    K = prior_stiffness(tmpl, prior)
    if isinstance(smoothing, str) and smoothing != "auto":
        raise InputError(f"smoothing: expected a length in metres, 'auto' or None, got {smoothing!r}")
    select = smoothing == "auto"
    if select or (smoothing is None and built):
        ell = default_smoothing(tmpl, P.shape[0])
    elif smoothing is not None:
        ell = as_positive(smoothing, "smoothing")
    else:
        ell = tmpl.mean_edge_length
    data = _DataModel(P, s, measurement, outliers, tmpl.n_vertices)
    result = FitResult(mesh, tmpl, settings=dict(
        template=template if isinstance(template, str) else "mesh", n_vertices=tmpl.n_vertices,
        prior=prior, smoothing=ell, measurement=measurement, outliers=outliers, n_points=int(P.shape[0]),
        adapt_points=int(data.sub.size),
    ))
    solver = None

    def solve(A, b, tol):
        """The MAP step: one hierarchy, built at the first system and updated after."""
        nonlocal solver
        if solver is None:
            solver = MapSolver(A, order=prior_order(prior), coordinates=tmpl.V, rtol=rtol)
        else:
            solver.update(A)
        return solver.solve(b, rtol=tol)

    edge = tmpl.mean_edge_length

    def choose_smoothing(mesh, meas, Ap, bp, Ep, Ad, bd):
        """Once, where the objective freezes: the data-driven smoothing length (``select``).

        Returns the prior terms rescaled to the chosen weight.
        """
        nonlocal lam, ell, select
        from .calibration import _normal_residuals
        from .smoothing_selection import select_smoothing

        select = False
        att = data.last[1] if data.last is not None and data.last[0] is mesh else None
        r, _ = _normal_residuals(P, mesh, att)
        choice = select_smoothing(Ap / lam, bp / lam, Ad, bd, meas.H, meas.Rinv, lam, prior_order(prior), r,
                                  data.noise_levels(), floor=_with_floor)
        scale = choice.lam / lam
        lam, ell = choice.lam, ell * choice.factor
        result.settings["smoothing_selection"] = dict(
            factor=choice.factor, factors=choice.factors.tolist(), risk=choice.risk.tolist(),
            gamma=choice.gamma.tolist(), noise_scale=choice.noise_scale if np.isfinite(choice.noise_scale) else None)
        return Ap * scale, bp * scale, Ep * scale

    rays = U is not None and measurement != "slippery" and max_iterations > 0
    frozen_at = None
    lam = None

    def closest_point_iterations(mesh, it0: int, until_frozen: bool):
        """Adaptation, then majorize-minimize steps, from loop iteration ``it0``.

        Returns the surface and the ``(Ap, Ad)`` of its last evaluation, and whether the loop
        stopped where the objective froze (``until_frozen``; that system is then stale).
        """
        nonlocal frozen_at, lam
        step_rms = np.inf
        Ap = Ad = None
        for it in range(it0, max_iterations + 1):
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
            if select and frozen_at is not None:
                Ap, bp, Ep = choose_smoothing(mesh, meas, Ap, bp, Ep, Ad, bd)
            E = Ep + E_data
            if it == 0:
                result.energy.append(E)
            else:
                # The true energy at the new surface, re-attached; from frozen_at on all energies
                # belong to one objective, so the decrease is a convergence test.
                E_prev = result.energy[-2] if frozen_at is not None and it > frozen_at else None
                result.energy[-1] = E
                if E_prev is not None and (E_prev - E) / max(abs(E_prev), 1e-300) < tol and step_rms < STEP_TOL * edge:
                    result.converged = True
                    break
            if it == max_iterations:
                break
            A = _with_floor(Ap + Ad)
            b = bp + bd
            # Any CG iterate lowers the quadratic majorizer (CG minimizes it over growing Krylov
            # spaces from 0), so a loose tolerance while adapting costs no monotonicity.
            delta, info = solve(A, b, max(rtol, ADAPT_RTOL) if frozen_at is None else rtol)
            # Majorizer value after the step (exact: the offset energy is quadratic).
            E_new = E - float(b @ delta) + 0.5 * float(delta @ (A @ delta))
            step_rms = float(np.sqrt(np.mean(delta**2)))
            stats = dict(
                iteration=len(result.iterations), energy=E, energy_bound=E_new,
                residual_rms=float(np.sqrt(np.mean(meas.r**2))), step_rms=step_rms,
                solver_iterations=info.iterations, solver_method=info.method,
                lam=lam, phase="adapt" if frozen_at is None else "mm", seconds=time.perf_counter() - t0,
            )
            if frozen_at is not None and _settled(step_rms, E, E_new, edge, tol, info.converged):
                # The majorizer touches the energy here and its minimizer is within the tolerance:
                # the surface is stationary.  The step is not taken, so the system above is the
                # posterior one at the returned surface (no re-attachment to evaluate it).
                stats["step_taken"] = False
                result.iterations.append(stats)
                result.converged = True
                if callback is not None:
                    callback(stats["iteration"], mesh, stats)
                break
            mesh = mesh.with_vertices(mesh.V + delta[:, None] * N)
            if inlier is not None:
                stats["inlier_fraction"] = float(np.mean(inlier > 0.5))
                stats["sigma1"] = float(np.median(data.model.sigma1))
                stats["epsilon"] = float(data.model.epsilon)
            result.iterations.append(stats)
            result.energy.append(E_new)
            if callback is not None:
                callback(stats["iteration"], mesh, stats)
            if frozen_at is None:
                data.advance(step_rms)
                if (it >= WARMUP - 1 and data.annealed and step_rms < 0.1 * edge) or it + 1 >= max_adapt:
                    frozen_at = it + 1
                    data.finish_adapting()
                    if until_frozen:
                        return mesh, None, None, True
        return mesh, Ap, Ad, False

    def ray_iterations(mesh, each_contracts: bool, max_steps: int):
        """Gauss-Newton steps on the ray attachments (sensor model and prior fixed).

        Stops when settled: the converged step is below ``STEP_TOL`` edges (not taken, the
        system is the one at ``mesh``), or the steps contract by ``q <= RAY_CONTRACTION`` and
        all later ones together, at most ``step q / (1 - q)``, would be (taken; the system is
        then assembled at the new surface with the attachments held); or, with
        ``each_contracts``, at the first step that is not at most :data:`RAY_CONTRACTION` of
        the one before.  Returns the surface, its last ``(Ap, Ad)`` (at ``mesh`` only when
        settled), the step sizes, whether it settled and how many steps it took.
        """
        steps = []
        for _ in range(max_steps):
            t0 = time.perf_counter()
            N = mesh.vertex_normals
            meas, E_data, inlier = data.terms(mesh, N)
            Ap, bp, Ep = offset_prior(K, mesh.V, N, lam)
            Ad, bd = meas.normal_equations()
            if select:
                Ap, bp, Ep = choose_smoothing(mesh, meas, Ap, bp, Ep, Ad, bd)
            delta, info = solve(_with_floor(Ap + Ad), bp + bd, rtol)
            step_rms = float(np.sqrt(np.mean(delta**2)))
            steps.append(step_rms)
            stats = dict(iteration=len(result.iterations), energy=Ep + E_data,
                         residual_rms=float(np.sqrt(np.mean(meas.r**2))), step_rms=step_rms,
                         solver_iterations=info.iterations, solver_method=info.method, lam=lam, phase="ray",
                         seconds=time.perf_counter() - t0)
            settled = info.converged and step_rms < STEP_TOL * edge
            q = step_rms / steps[-2] if len(steps) > 1 and steps[-2] > 0 else np.inf
            diverging = each_contracts and len(steps) > 1 and q > RAY_CONTRACTION
            # Contracting by q per step, the steps after this one add up to at most
            # step q / (1 - q) (a linearly convergent fixed-point iteration): below the
            # tolerance, this step is the last one.
            last = (not settled and info.converged and q <= RAY_CONTRACTION
                    and step_rms * q / (1.0 - q) < STEP_TOL * edge)
            if settled or diverging:
                stats["step_taken"] = False
            else:
                mesh = mesh.with_vertices(mesh.V + delta[:, None] * N)
            if last:
                stats["step_taken"], stats["remaining_bound"] = True, step_rms * q / (1.0 - q)
            result.iterations.append(stats)
            if callback is not None:
                callback(stats["iteration"], mesh, stats)
            if last:
                # The posterior system at the new surface, its points attached where they were
                # (moved with their triangles): the full re-attachment would move them by about
                # q times the step, the same order as the bound.
                Ap, Ad = posterior_terms(mesh, hold=True)
                return mesh, Ap, Ad, steps, True, len(steps)
            if settled or diverging:
                return mesh, Ap, Ad, steps, settled, len(steps) - 1
        return mesh, Ap, Ad, steps, False, len(steps)

    def posterior_terms(mesh, hold: bool = False):
        """``(Ap, Ad)`` at ``mesh`` with the current sensor model (``hold``: the last
        evaluation's attachments carried to ``mesh``, not new ones)."""
        N = mesh.vertex_normals
        meas, _, _ = data.terms(mesh, N, hold)
        return offset_prior(K, mesh.V, N, lam)[0], meas.normal_equations()[0]

    # With the sensors known, the rays replace the closest points as soon as the objective is
    # fixed (measured on the benchmark scans: from the adapted surface one ray step of 77 um,
    # then 1.5 um; closest points first took 2 MM iterations and 2 ray steps to the same chamfer).
    # The sensor model then comes from the ray residuals (along the rays: the range noise itself),
    # in the fallback from the closest-point ones.  Where the ray steps from the adapted surface
    # do not settle with every step contracting (a template still far from the data: coarse
    # meshes, few views), or the adaptation did not finish, the closest-point iterations converge
    # first and the rays follow as a correction.
    mesh, Ap, Ad, at_freeze = closest_point_iterations(mesh, 0, until_frozen=rays)
    data_sigma = None
    if rays:
        fast_settled = False
        if at_freeze:
            adapted = mesh
            data.frozen = True
            data.use_rays(U, ray_reach(edge, s))
            fast = ray_iterations(mesh, True, RAY_ITERATIONS)
            fast_settled = fast[4]
            if fast_settled:
                mesh, Ap, Ad, steps, _, taken = fast
                result.converged = True
                result.settings["ray_steps"], result.settings["ray_kept"] = taken, True
            else:
                data.use_rays(None, None)  # closest points, with their own sensor model
                data.frozen, data.model = False, None
                mesh, Ap, Ad, _ = closest_point_iterations(adapted, frozen_at, until_frozen=False)
        if not fast_settled:
            # The correction: from the closest-point fit (or the surface where the iterations ran out).
            closest = (mesh, Ap, Ad, data.noise_levels(), data.last)
            closest_weight = (lam, ell, select)  # the correction may choose the smoothing
            if not data.use_all:  # stopped while adapting: one estimate of the sensor model, then fixed
                data.finish_adapting()
            data.frozen = True
            data.use_rays(U, ray_reach(edge, s))
            mesh, Ap, Ad, steps, settled, taken = ray_iterations(mesh, False, RAY_CORRECTION_ITERATIONS)
            if not settled and len(steps) > 1 and steps[-1] > RAY_CONTRACTION * steps[0]:
                # Not contracting (4 views of 64 x 48 pixels, a 642-vertex sphere: 0.48 then 0.30
                # mm, tests/test_fit.py): the crossings are not a small correction there; keep
                # the closest-point fit, with its sensor model and attachments.
                mesh, Ap, Ad, data_sigma, data.last = closest
                data.use_rays(None, None)
                lam, ell, select = closest_weight  # the system above was built with these
                result.settings.pop("smoothing_selection", None)
                result.settings["ray_steps"], result.settings["ray_kept"] = 0, False
            else:
                if not settled:  # the posterior system at the final surface and ray attachments
                    Ap, Ad = posterior_terms(mesh)
                result.converged = result.converged and settled
                # steps taken; the surface and system are the ray-attached ones even with none taken
                result.settings["ray_steps"], result.settings["ray_kept"] = taken, True
    # The posterior system at the final surface and attachments (the last evaluation above).
    result.system = (Ap + Ad).tocsr()
    if data.last is not None and data.last[0] is mesh:
        result.attachment = data.last[1]
        result.points_digest = points_digest(P)
    result.data_sigma = data.noise_levels() if data_sigma is None else data_sigma
    result.settings["frozen_at"] = frozen_at
    p = data.exponent
    result.settings["incidence_exponent"] = float(p) if p is not None and np.isfinite(p) else None
    result.settings["smoothing"] = ell
    result.settings["prior_weight"] = lam
    result.mesh = mesh
    return result
