"""Sequential fusion of range scans: the physically-based Kalman filter on a template mesh.

State.  The surface is ``X = X_T + diag(u) N_T``: the template's vertices ``X_T`` moved by a scalar
offset ``u`` along the template's unit vertex normals ``N_T``.  The template is the rest shape
(``u = 0``), the prior and the dynamics act on ``u`` exactly as on positions (see
:mod:`surfkf.prior`: ``K_u = K o N_T N_T^T``), and the filter of :mod:`surfkf.kalman` runs on the
fixed coordinates ``u`` -- vertex indices are state indices.

Each frame (sec. 4, eqs. 25-31):

1. ``predict(dt)``: the Lagrangian dynamics (eq. 16) pull ``u`` toward the rest shape with the
   part of the smoothness placed in the dynamics; process noise lowers the certainty ``S'``;
2. *linearize* (EKF, eqs. 30-31): attach the frame's points to the predicted surface (closest
   points), giving point-to-plane (or fixed-spring) rows ``H`` in ``u`` and residuals ``r``;
   contaminated-Gaussian weights (eq. 35) down-weight gross outliers;
3. ``update``: ``(K_s + S' + H^T R^-1 H) du = H^T R^-1 r`` by multigrid; the linearization is
   iterated within the frame (iterated EKF) while the surface still moves by more than a small
   fraction of the vertex spacing.

Depth images (:meth:`Fuser.step_depth`) skip the closest-point search of step 2: the surface is
projected into the image (:mod:`surfkf.projective`, projective data association), so a
linearization costs work proportional to the surface's triangles, not to the image's pixels;
steps 1 and 3 are shared with :meth:`Fuser.step`.

Where the smoothness lives is the ``memory`` setting: ``'sticky'`` (all in the prior: the surface
keeps what it has seen), ``'rest'`` (all in the dynamics: it relaxes to the template when data
vanish) or a blend ``alpha`` in [0, 1] (see :func:`surfkf.kalman.memory_model`).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import numpy as np
import scipy.sparse as sp

from .dynamics import LagrangianDynamics, relaxation_damping
from .errors import InputError
from .kalman import InformationKalmanFilter, _memory_split, _prior_fraction, update_solver
from .measurements import point_to_plane_terms, spring_terms
from .projective import MIN_COS, SAMPLES_PER_FACE
from .prior import prior_order, prior_stiffness, smoothness_weight
from .surface import TriMesh
from .validate import as_directions, as_points, as_positive, as_rng, as_sigma

__all__ = ["FuseSettings", "FrameStats", "Fuser"]

#: The update solver's hierarchy is built on ``K_s + f rho A_i`` with this ``f``: prior-dominated,
#: because the prior-dominated (unseen) regions are the hard part for multigrid; data-dominated
#: rows are diagonally dominant and smoothed well by any hierarchy.
PREPARE_FRACTION = 1e-3
#: Default process noise (m / sqrt(s)) of 'sticky' fusion: a static object.
STATIC_PROCESS_NOISE = 1e-5
#: Default process noise of 'rest' and blend fusion, in sensor sigmas per sqrt(second): a
#: deforming object.  Measured (scripts/bench_deforming.py, docs/deforming.md): with 1 sigma the
#: filter lags a 16 mm bump moving at 30 mm/s (mean 1.04 mm, worst instant 2.9 mm) because the
#: robust sensor rejects the moved surface's points as outliers; 3 sigma tracks it (0.17 mm)
#: and costs at most 6 % on the slowest bump.
DEFORMING_PROCESS_SIGMAS = 3.0
#: Mean noise variance of a bilinear depth lookup relative to one pixel's, ``E[sum_k b_k^2] =
#: (2/3)^2`` for a uniform sub-pixel position.
BILINEAR_NOISE = 4.0 / 9.0
#: The iterated EKF re-linearizes a frame while its last update moved the surface by more than
#: this fraction of the mean edge length (RMS over vertices).
RELINEARIZE_FRACTION = 0.02
#: The robust model's EM runs on at most this many residuals of a frame (evenly spaced): the
#: inlier scale to ~1.6 % (standard error ``1 / sqrt(2 m)``) and the outlier fraction to
#: ``sqrt(eps (1 - eps) / m)`` (0.005 at 5 %), at 0.6x the EM's cost at 4096.
ROBUST_SAMPLE = 2048
#: ``prefilter`` of the update solver's smoothed aggregation (``MapSolver(prefilter=...)``; 0.05
#: for one-off solves).  A frame takes one CG iteration (``FuseSettings.rtol``), so a cheaper
#: cycle and hierarchy update beat a stronger cycle.  Measured on ``scripts/bench_fuse_speed.py``'s
#: frames, 0.05 / 0.2 / 0.3: a steady 40k-vertex depth frame 27.5-29.1 / 25.9-27.9 / 25.8-27.8 ms,
#: the solver's setup 372-377 / 319-327 / 301-316 ms, the same chamfer (10k: 8.5-9.4 / 8.4-8.6 /
#: 8.3-15.0 ms, setup 93-96 / 80-81 / 75-89 ms; three runs each, the 0.3 ranges widened by one slow run).  Beyond 0.2 the weaker cycle shows: on the 6-view blob
#: of ``tests/test_projective.py`` the filter ends 6-7 um from the exact one at 0.2 and 12-13 um
#: at 0.3 (estimation error 80-84 um); at 0.5 some frames take two iterations.
FUSE_PREFILTER = 0.2
#: Default association gate of depth frames: the larger of this many sigmas and ...
GATE_SIGMAS = 20.0
#: ... this many mean edge lengths.
GATE_EDGES = 4.0


def _lumped_rows(H, rinv, rule: str) -> np.ndarray:
    """The filter's lumping rule (:func:`surfkf.kalman._lump`) of ``H^T diag(rinv) H`` without forming it.

    :func:`surfkf.normal_equations.lumped_information`: the fuser's rows hold distinct columns
    (a triangle's corners) and share a sign, so its row sums of ``|H|^T diag(rinv) |H|`` are
    those of ``|W|``.
    """
    from .normal_equations import _lumped_information

    return _lumped_information(H, rinv, rule)


def _frame(method):
    """A filter frame: all or nothing, with one BLAS thread.

    If the frame raises -- bad input, or an interrupt (``surfkf.errors.Interrupted``,
    ``KeyboardInterrupt``) in the middle of its update -- the fuser is put back exactly as it was
    before the frame (filter state, time, frame count, subsampling seed), so a checkpoint
    written afterwards resumes *at* that frame instead of silently skipping it.

    One BLAS thread: a frame is sparse mat-vecs, Gauss-Seidel sweeps and vector operations on
    ``n`` values; OpenBLAS threads for the few dense calls among them (dot products, small
    factorizations) then spin and take the CPU from the single-threaded rest: 25 % of a
    40k-vertex depth frame on 2 cores (``scripts/bench_fuse_speed.py``).  threadpoolctl restores
    the setting on exit.
    """
    from functools import wraps

    @wraps(method)
    def wrapper(self, *args, **kwargs):
        if self._threads is None:  # scanning the loaded libraries costs ~3 ms: once per fuser
            from threadpoolctl import ThreadpoolController

            self._threads = ThreadpoolController()
        saved = self._frame_state()
        try:
            with self._threads.limit(limits=1, user_api="blas"):
                return method(self, *args, **kwargs)
        except BaseException:
            self._restore_frame_state(saved)
            raise

    return wrapper


@dataclass
class FuseSettings:
    """Settings of :class:`Fuser` (all have defaults that work on ordinary registered scans).

    Attributes
    ----------
    prior : {'thin-plate', 'membrane'}
    smoothing : float or None
        Smoothing length in metres (default: the template's mean edge length).
    measurement : {'point-to-plane', 'spring'}
        Data attachment (default point-to-plane, the tangentially free limit of slippery springs;
        full slippery springs are available in :func:`surfkf.fit.fit_surface`).
    outliers : 'auto', 'off' or float
        Contaminated-Gaussian sensor (eq. 35): outlier fraction estimated, none, or fixed.
    memory : 'rest', 'sticky' or float in [0, 1]
        Where the smoothness lives (sec. 4).
    process_noise : float or None
        Standard deviation of the random change of the surface per sqrt(second), metres
        (``q = process_noise**2`` per second).  How fast the object may change.  Default
        (``None``): ``STATIC_PROCESS_NOISE`` in 'sticky' mode (a static object: long memory, best
        averaging), ``DEFORMING_PROCESS_SIGMAS`` (3) sensor sigmas per sqrt(second) in 'rest' and
        blend modes (a deforming
        object: the filter must be able to leave its rest shape to follow it).
    relax_time : float
        Time constant (seconds) with which the smoothest deformation relaxes toward the rest
        shape in 'rest' mode (faster for rougher ones).
    iterations : int
        Maximum linearizations per frame (iterated EKF).
    points_per_vertex : float
        Per-frame cap on the points used, relative to the vertex count; a larger frame is
        subsampled at random (fixed seed) and its weights scaled so its information is kept.
    rtol : float
        Relative tolerance of the per-frame multigrid solve, relative to each solve's initial
        residual (a relinearization's warm start included).  Loose, because the filter carries
        the state: the next frame's innovation is taken from the state a frame left, so what
        one solve leaves undone is not lost.  0.3 takes one CG iteration per linearization of
        a steady depth frame (3 at 3e-2, 5-8 at 1e-3), with chamfers within 1 um of 3e-2's
        (``scripts/bench_fuse_speed.py``: 0.031 against 0.032 mm at 10k vertices, 0.033
        against 0.034 at 40k) and the same tracking error (``scripts/bench_deforming.py``);
        the tests check it against solves to 1e-8.
    seed : int
        Seed of the subsampling.
    """

    prior: str = "thin-plate"
    smoothing: float | None = None
    measurement: str = "point-to-plane"
    outliers: object = "auto"
    memory: object = "sticky"
    process_noise: float | None = None
    relax_time: float = 10.0
    iterations: int = 4
    points_per_vertex: float = 6.0
    rtol: float = 0.3
    seed: int = 0

    def validate(self) -> "FuseSettings":
        prior_order(self.prior)
        if self.smoothing is not None:
            as_positive(self.smoothing, "smoothing")
        if self.measurement not in ("point-to-plane", "spring"):
            raise InputError(f"measurement: fuse supports point-to-plane (the limit of slippery springs) or "
                             f"spring, got {self.measurement!r}")
        if not (self.outliers in ("auto", "off") or (isinstance(self.outliers, float) and 0 < self.outliers < 1)):
            raise InputError(f"outliers: expected 'auto', 'off' or a fraction in (0, 1), got {self.outliers!r}")
        if not (self.memory in ("rest", "sticky") or (isinstance(self.memory, float) and 0 <= self.memory <= 1)):
            raise InputError(f"memory: expected 'rest', 'sticky' or a blend in [0, 1], got {self.memory!r}")
        if self.process_noise is not None:
            as_positive(self.process_noise, "process_noise", allow_zero=True)
        as_positive(self.relax_time, "relax_time")
        if int(self.iterations) < 1:
            raise InputError(f"iterations: expected >= 1, got {self.iterations}")
        as_positive(self.points_per_vertex, "points_per_vertex")
        as_positive(self.rtol, "rtol")
        return self

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class FrameStats:
    """Per-frame statistics (one row of ``report.json``)."""

    index: int
    time: float
    points_in: int
    points_used: int = 0
    outliers_rejected: int = 0
    residual_rms: float = float("nan")
    residual_rms_after: float = float("nan")
    linearizations: int = 0
    solver_iterations: int = 0
    seconds: float = 0.0
    #: The contaminated-Gaussian sensor model of the frame (eq. 35), estimated from its residuals
    #: at the frame's first linearization (``outliers='auto'``): inlier sigma / stated sigma, and
    #: the outlier probability.  While the surface has not reached the data (the first frames)
    #: the scale also holds the misfit.
    noise_scale: float = float("nan")
    outlier_fraction: float = float("nan")


class Fuser:
    """Precompute-then-step fusion of a scan sequence on a fixed template.

    The constructor precomputes what depends on the template and the settings only: the prior
    stiffness and the update solver's multigrid hierarchy.  The prior's weight is proportional
    to the first frame's information density, and smoothed aggregation is invariant to a
    scale of its matrix, so the hierarchy is built here for unit density and scaled when the
    first frame fixes it (:meth:`surfkf.solve.MapSolver.scaled`): no frame pays for a multigrid
    setup (measured in ``docs/kalman.md``).

    Parameters
    ----------
    template : TriMesh
        Rest shape and topology (kept: vertex ``i`` of every output is template vertex ``i``).
    settings : FuseSettings, optional
    info_density : float, optional
        Data information (sum of 1/sigma^2) per unit area of a typical frame; sets the prior
        weight (:func:`surfkf.prior.smoothness_weight`).  Default: taken from the first
        non-empty frame.
    """

    def __init__(self, template: TriMesh, settings: FuseSettings | None = None, *, info_density=None):
        self.template = template
        self.settings = (settings or FuseSettings()).validate()
        self.N = template.vertex_normals.copy()
        self.X0 = template.V.copy()
        n = template.n_vertices
        K = sp.csr_matrix(prior_stiffness(template, self.settings.prior), copy=True)
        K.sum_duplicates()
        # Prior on positions, expressed in normal offsets: K_u = K o (N N^T), on K's own pattern;
        # N_i . N_j one coordinate at a time (gathers from one contiguous column: 3x faster)
        row, col = np.repeat(np.arange(n), np.diff(K.indptr)), K.indices
        Nt = np.ascontiguousarray(self.N.T)
        dots = Nt[0][row] * Nt[0][col] + Nt[1][row] * Nt[1][col] + Nt[2][row] * Nt[2][col]
        self._K_unit = sp.csr_matrix((K.data * dots, K.indices, K.indptr), shape=(n, n))
        self.smoothing = self.settings.smoothing or template.mean_edge_length
        self.edge = template.mean_edge_length
        self.kf: InformationKalmanFilter | None = None
        self.lam = None
        #: Lumped diagonal of the data *noise* the filter took in, ``sum_k lump(H_k^T R_k^-1 C_k
        #: R_k^-1 H_k)`` at the nominal sigma: equal to its data information unless rows stand
        #: for several returns (subsampled frames, depth samples weighted by their pixels), whose
        #: noise is that of one return.  Used by :func:`surfkf.calibration.calibrated_fuser_variance`.
        self.noise_information = None
        self.time = None
        self.frames_done = 0
        self._rng = as_rng(self.settings.seed)
        self._threads = None
        st = self.settings
        # rtol relative to a solve's initial residual: a relinearization, warm-started from the
        # last one's update, still moves (relative to |b| a loose rtol would accept the start)
        self._solver_options = dict(order=prior_order(st.prior), rtol=st.rtol, relative_to="initial",
                                    prefilter=FUSE_PREFILTER, **self._near_null())
        self._unit_parts = self._build_unit_parts()
        if info_density is not None:
            self._build(as_positive(info_density, "info_density"))

    # -- construction -------------------------------------------------------------------------
    def _build(self, info_density: float, sigma_ref: float | None = None, *, process_noise: float | None = None) -> None:
        st = self.settings
        q = st.process_noise if process_noise is None else process_noise
        if q is None:
            q = STATIC_PROCESS_NOISE if st.memory == "sticky" else DEFORMING_PROCESS_SIGMAS * float(sigma_ref or 1e-3)
        self.process_noise = q
        n = self.template.n_vertices
        self.lam = smoothness_weight(info_density, self.smoothing, st.prior)
        if st.memory == "sticky":
            K_F, damping = sp.csr_matrix((n, n)), 1.0  # a random walk; the damping value is irrelevant
        else:
            K = (self.lam * self._K_unit).tocsr()
            K_F = _memory_split(K, _prior_fraction(st.memory))[1]  # K is the prior's own: no check
            # From the full K: a blend alpha then relaxes 1 / (1 - alpha) times slower than 'rest'.
            damping = relaxation_damping(K, st.relax_time, dt=1.0)
        dyn = LagrangianDynamics(
            K_F, damping=damping, rest=np.zeros(n), process_noise=q**2,
            solver_options=dict(order=prior_order(st.prior), coordinates=self.X0, rtol=1e-8),
        )
        # The filter and the hierarchy of its update matrix, both built at unit density with the
        # Fuser (_unit_parts): K_s, S0 and the matrix are all proportional to the density.
        unit_kf, unit = self._unit_parts or self._build_unit_parts()
        self._unit_parts = None  # not kept beside the filter's (a second _build rebuilds them)
        self.kf = unit_kf.scaled(info_density, dynamics=dyn)
        self.kf.prepare_solver(solver=unit.scaled(info_density))
        self.noise_information = np.zeros(n)

    def _prepare_matrix(self, K_s, info_density: float) -> sp.csr_matrix:
        """What the update solver's hierarchy is built on: ``K_s`` plus the typical data diagonal."""
        return (K_s + sp.diags(PREPARE_FRACTION * info_density * self.template.vertex_areas)).tocsr()

    def _build_unit_parts(self):
        """The filter and its update solver for unit information density (``lam = ell^(2q)``), to be scaled.

        The prior's weight, its split between prior and dynamics (:func:`memory_model`), the
        template's whisper of information ``S0`` and the typical data diagonal are all
        proportional to the density the first frame sets.  What depends on the pattern alone
        is found here rather than in the first frame: the filter's check of ``K_s`` (a
        transposition, 7-11 ms at 40k vertices), its pattern with an explicit diagonal and the
        triangles' positions in it (``InformationKalmanFilter.scaled`` shares them), and the
        solver's hierarchy (``MapSolver.scaled``).
        """
        st = self.settings
        K_s1 = _memory_split((smoothness_weight(1.0, self.smoothing, st.prior) * self._K_unit).tocsr(),
                             _prior_fraction(st.memory))[0]
        # A whisper of information on the template keeps K_s + S' definite on the prior's null
        # space (rigid motions in offset space) before data arrive.
        kf = InformationKalmanFilter(K_s1, None, np.zeros(self.template.n_vertices), S0=1e-9 * self.template.vertex_areas,
                                     information="diagonal", elements=self.template.F, **self._solver_options)
        kf._positions_of_elements()  # builds the pattern, and widens it where K_s lacks a triangle's couplings
        return kf, update_solver(self._prepare_matrix(K_s1, 1.0), K_s1, **self._solver_options)

    def _near_null(self) -> dict:
        """Near-null space of the update solver's smoothed aggregation.

        A closed surface's offset field ``u_i = N_i . t`` (a translation) is what the thin plate
        on positions leaves (nearly) free, so ``B = N``, rank-revealed; 3 coarse unknowns per
        aggregate instead of 4 for ``{1, x, y, z}``: 8 % faster per depth frame at the same
        accuracy (``scripts/bench_fuse_speed.py``).  An open patch keeps ``{1, x, y, z}``: a
        nearly flat one has ``N`` ~ constant, and its free fields are the tilts ``x, y``.

        Not the constants alone: with them a frame's loose solve (``FuseSettings.rtol``) lands
        2-4x farther from the exact update (10k-vertex blob, RMS over the seen vertices 3.2-4.7
        against 0.8-2.0 um after 1, 3 and 12 frames, 12-16 against 1-4 um where unseen),
        although the first frame took half the time.
        """
        if prior_order(self.settings.prior) <= 1:
            return {}  # a membrane: the constants (MapSolver's own choice), a third of the setup
        if not self.template.is_closed:
            return dict(coordinates=self.X0)
        return dict(near_null_space=self.N)  # MapSolver takes its rank-revealed span

    # -- state --------------------------------------------------------------------------------
    @property
    def offsets(self) -> np.ndarray:
        """Current normal offsets ``u : (n,)`` (zeros before the first frame)."""
        if self.kf is None:
            return np.zeros(self.template.n_vertices)
        return np.array(self.kf.mean)

    def vertices(self, u=None) -> np.ndarray:
        """Surface vertices ``X_T + diag(u) N_T : (n, 3)``."""
        u = self.offsets if u is None else u
        return self.X0 + u[:, None] * self.N

    def mesh(self) -> TriMesh:
        return self.template.with_vertices(self.vertices())

    def normal_variance(self, method: str = "auto", rng=0) -> np.ndarray:
        """Posterior variance of each vertex's position along its (current) surface normal.

        ``var(u_i)`` from ``diag(S^-1)`` (filter information, eq. 28), projected from the template
        normal onto the current normal: ``(n_i . N_i)^2 var(u_i)``.
        """
        n = self.template.n_vertices
        if self.kf is None:
            return np.full(n, np.inf)
        from .uncertainty import posterior_variance

        var = posterior_variance(self.kf.information_matrix(), method=method, rng=rng).variance
        cos = np.einsum("ij,ij->i", self.mesh().vertex_normals, self.N)
        return var * cos**2

    # -- the filter ---------------------------------------------------------------------------
    def _measure(self, mesh: TriMesh, P, s, U=None):
        if U is None:
            att = mesh.closest_points(P)
        else:  # along the sensor rays (unbiased for along-ray noise; see TriMesh.ray_points)
            from .fit import ray_reach

            att = mesh.ray_points(P, U, ray_reach(self.edge, s))[0]
        if self.settings.measurement == "spring":
            meas = spring_terms(mesh, P, s, att, self.N)
        else:
            meas = point_to_plane_terms(mesh, P, s, att, self.N)
        return meas

    @_frame
    def step(self, points, sigma, t: float, *, index: int | None = None, toward=None) -> FrameStats:
        """Predict to time ``t`` and fuse one frame of world-frame points.

        Parameters
        ----------
        points : (m, 3) float64
            World-frame points (``m = 0``: a frame without data -- predict only).
        sigma : float or (m,) float64
            Range noise per point (metres).
        t : float
            Frame time in seconds (non-decreasing; equal times: no prediction between them).
        toward : (m, 3) float64, optional
            Directions from the points toward the sensor: each point is then attached where
            its ray crosses the surface (:meth:`surfkf.surface.TriMesh.ray_points`), not at its
            closest point (outward-biased on convex parts under along-ray noise).
        """
        t0 = time.perf_counter()
        P = as_points(points)
        s = as_sigma(sigma, P.shape[0])
        U = None if toward is None else as_directions(toward, P.shape[0])
        t = self._check_time(t)
        stats = FrameStats(self.frames_done if index is None else int(index), t, int(P.shape[0]))
        if self.kf is None and P.shape[0]:
            seen = self.template.closest_points(P).face
            area = self.template.face_areas[np.unique(seen)].sum()
            self._build(float(np.sum(1.0 / s**2) / max(area, 1e-300)), float(np.median(s)))
        if not self._advance(t) or P.shape[0] == 0:
            return self._finish(stats, t0)
        # Work proportional to the surface, not the frame: subsample large frames, keeping
        # their total information by scaling the weights.
        cap = int(self.settings.points_per_vertex * self.template.n_vertices)
        scale = 1.0
        if P.shape[0] > cap:
            keep = np.sort(self._rng.choice(P.shape[0], cap, replace=False))
            scale = P.shape[0] / cap
            P, s = P[keep], s[keep]
            U = None if U is None else U[keep]
        stats.points_used = int(P.shape[0])

        def linearize(mesh):  # a kept point: its own noise, `scale` x weight
            return self._measure(mesh, P, s, U), s, scale, scale, None

        self._iterated_update(linearize, stats)
        return self._finish(stats, t0)

    @_frame
    def step_depth(self, depth, intrinsics, pose, sigma, t: float, *, index: int | None = None,
                   samples_per_face: int = SAMPLES_PER_FACE, bilinear: bool = True,
                   gate: float | None = None) -> FrameStats:
        """Predict to time ``t`` and fuse one depth image by projective data association.

        The surface is projected into the image (:func:`surfkf.projective.projective_association`):
        each of ``samples_per_face`` samples per triangle facing the sensor takes the depth
        measured where it lands and gives one point-to-plane row, weighted by the number of
        pixels it stands for.  No closest-point search: the cost per linearization is
        proportional to the surface, not to the image.  Prediction, robust weights, the update
        and the iterated linearization are those of :meth:`step`.

        Parameters
        ----------
        depth : (height, width) float64
            Metric depth along the sensor's +z (0 = no return; an all-zero image is a frame
            without data).
        intrinsics : Intrinsics
            Pinhole model (``width, height, fx, fy, cx, cy``).
        pose : (4, 4) float64
            Sensor-to-world transform.
        sigma : float or (height, width) float64
            Range noise (metres).
        t : float
            Frame time in seconds (non-decreasing).
        samples_per_face : int
            Samples per triangle, a square number (1, 4, 9...).
        bilinear : bool
            Sub-pixel depth lookup.
        gate : float, optional
            Largest sample-to-measurement distance (metres) associated; default
            ``max(GATE_SIGMAS * sigma, GATE_EDGES * mean edge)``.

        Returns
        -------
        FrameStats
            ``points_in``: returns in the image; ``points_used``: rows of the last linearization.
        """
        from .projective import _associate, as_depth_image, depth_noise, face_sample_pattern
        from .validate import as_pose

        t0 = time.perf_counter()
        D = as_depth_image(depth, intrinsics)
        T = as_pose(pose)
        sigma = depth_noise(sigma, D)
        pattern = face_sample_pattern(samples_per_face)
        t = self._check_time(t)
        n_returns = int(np.count_nonzero(D))
        stats = FrameStats(self.frames_done if index is None else int(index), t, n_returns)
        s_ref = float(sigma) if np.ndim(sigma) == 0 else float(np.median(np.asarray(sigma)[D > 0])) if n_returns else 1.0
        g = as_positive(gate, "gate") if gate is not None else max(GATE_SIGMAS * s_ref, GATE_EDGES * self.edge)

        def associate(mesh):  # surfkf.projective.projective_association, inputs validated above
            return _associate(mesh.V, mesh.F, self.N, D, intrinsics, T, sigma, g, pattern, bool(bilinear), MIN_COS,
                              points=False)

        first = []  # the template's association, which the first linearization repeats (u = 0)
        if self.kf is None and n_returns:
            a = associate(self.template)
            if a.m:
                # the returns' information over the triangles they were associated with
                seen = np.zeros(self.template.F.shape[0], dtype=bool)
                seen[a.face] = True  # a mask, not np.unique's sort (3 ms at 40k vertices)
                area = self.template.face_areas[seen].sum()
                self._build(float(n_returns * np.mean(1.0 / a.sigma**2) / area), float(np.median(a.sigma)))
                first.append(a)
        if not self._advance(t) or n_returns == 0:
            return self._finish(stats, t0)

        # Noise of a row relative to its information: a sample standing for p > 1 pixels has the
        # noise of one (bilinear: sum b_k^2, 4/9 on average) lookup, but where samples are denser
        # than pixels they read the same pixels, and together carry those pixels' noise once.
        beta = BILINEAR_NOISE if bilinear else 1.0

        def linearize(mesh):
            a = first.pop() if first and np.array_equal(mesh.V, self.template.V) else associate(mesh)
            first.clear()
            stats.points_used = a.m
            return a.measurement, a.sigma, a.pixels, np.maximum(1.0, beta * a.pixels), a.face

        self._iterated_update(linearize, stats)
        return self._finish(stats, t0)

    # -- the shared parts of a frame ----------------------------------------------------------
    def _frame_state(self):
        kf = None if self.kf is None else self.kf.snapshot()
        noise = None if self.noise_information is None else self.noise_information.copy()
        return (kf, self.time, self.frames_done, self._rng.bit_generator.state,
                self.lam, getattr(self, "process_noise", None), noise, self._unit_parts)

    def _restore_frame_state(self, saved) -> None:
        kf, self.time, self.frames_done, rng_state, lam, q, noise, self._unit_parts = saved
        self._rng.bit_generator.state = rng_state
        if kf is None:  # the failed frame was the one that built the filter
            self.kf, self.lam, self.noise_information = None, None, None
            return
        self.lam, self.process_noise, self.noise_information = lam, q, noise
        self.kf.restore(kf)

    def _check_time(self, t) -> float:
        t = float(t)
        if not np.isfinite(t):
            raise InputError(f"time: expected a finite number, got {t}")
        if self.time is not None and t < self.time:
            raise InputError(f"time: frames must not go back in time ({t} after {self.time})")
        return t

    def _advance(self, t: float) -> bool:
        """Predict to ``t`` and count the frame; ``False`` while the filter is not built yet."""
        if self.kf is not None:
            self.kf.predict(0.0 if self.time is None else t - self.time)
        self.time = t
        self.frames_done += 1
        return self.kf is not None

    @staticmethod
    def _finish(stats: FrameStats, t0: float) -> FrameStats:
        stats.seconds = time.perf_counter() - t0
        return stats

    def _iterated_update(self, linearize, stats: FrameStats) -> None:
        """The iterated EKF update of one frame (eqs. 30-31), committed to the filter.

        ``linearize(mesh) -> (Measurement, sigma : (p,), scale, noise, face)`` attaches the frame
        to a surface; ``scale`` (scalar or per point) multiplies the weights (information a row
        stands for), ``noise`` is the covariance of a row's data term relative to its information
        (:attr:`noise_information`), ``face`` (or ``None``) the triangle whose corners are each
        row's columns (the filter's shortcut for ``H^T R^-1 H``).
        """
        snap = self.kf.snapshot()
        u = np.array(self.kf.mean)
        total_it = 0
        info = None
        robust = None
        committed = None
        for it in range(int(self.settings.iterations)):
            meas, s, scale, noise, face = linearize(self.template.with_vertices(self.vertices(u)))
            if meas.m == 0:
                break  # nothing attached (at the first linearization: a frame without data)
            if it:
                self.kf.restore(snap)
            w = np.ones(meas.m)
            if self.settings.outliers != "off" and len(s) >= 2:
                # the sensor model is estimated at the first linearization of the frame only:
                # re-linearizing moves the attachments, not the sensor's statistics
                w, stats.outliers_rejected, robust = self._robust_weights(meas, s, robust if it else None)
                if robust is not None:
                    stats.noise_scale, _, stats.outlier_fraction = (float(v) for v in robust)
                elif isinstance(self.settings.outliers, float):
                    stats.noise_scale, stats.outlier_fraction = 1.0, float(self.settings.outliers)
            rows_per_point = meas.m // len(s)
            Rinv = meas.Rinv * w * (np.repeat(scale, rows_per_point) if np.ndim(scale) else scale)
            committed = meas.H, Rinv * w * (np.repeat(noise, rows_per_point) if np.ndim(noise) else noise)
            if it == 0:
                stats.residual_rms = float(np.sqrt(np.mean(meas.r**2)))
            # Iterated EKF: linearized at u, d_lin - H u_pred = r + H (u - u_pred)   (eqs. 30-31)
            d_lin = meas.r + meas.H @ u
            info = self.kf.update(meas.H, Rinv, d_lin, x0=u, element=face)
            total_it += info.iterations
            u_new = np.array(self.kf.mean)
            step = float(np.sqrt(np.mean((u_new - u) ** 2)))
            u = u_new
            stats.linearizations = it + 1
            if step < RELINEARIZE_FRACTION * self.edge:
                break
        if info is not None:
            stats.residual_rms_after = info.residual_rms_after
        if committed is not None:
            self.noise_information = self.noise_information + _lumped_rows(*committed, self.kf.data_information)
        stats.solver_iterations = total_it

    def _robust_weights(self, meas, s, params=None):
        """Contaminated-Gaussian (eq. 35) EM weights of the rows, relative to ``1/sigma^2``.

        The model (inlier scale, outlier fraction and spread) is estimated from this
        linearization's residuals (``outliers='auto'``; EM on an evenly spaced subset of at most
        ``ROBUST_SAMPLE`` of them) unless ``params`` (an earlier call's) are given, or uses the
        fixed outlier fraction.  Returns the factor on ``R^-1`` per row, the number of points
        more likely outliers, and the parameters.
        """
        from .robust import ContaminatedGaussian, estimate_parameters

        rows_per_point = meas.m // len(s)
        r = meas.r
        rn = np.abs(r) if rows_per_point == 1 else np.linalg.norm(r.reshape(len(s), rows_per_point), axis=1)
        if self.settings.outliers == "auto":
            if params is None:
                sub = slice(None, None, max(1, -(-rn.size // ROBUST_SAMPLE)))
                est = estimate_parameters(rn[sub], s[sub], dim=rows_per_point)
                params = (est.scale, est.model.sigma2, est.model.epsilon)
            scale, sigma2, eps = params
            model = ContaminatedGaussian(scale * s, sigma2, eps, rows_per_point)
        else:
            model = ContaminatedGaussian(s, epsilon=float(self.settings.outliers), dim=rows_per_point)
        w = model.responsibilities(rn)
        factor = model.stiffness(rn, responsibilities=w) * s**2
        return np.repeat(factor, rows_per_point), int(np.sum(w < 0.5)), params

    # -- checkpoints --------------------------------------------------------------------------
    def state_arrays(self) -> dict:
        """Arrays that, with the settings and template, restore this fuser exactly."""
        if self.kf is None:
            return dict(built=np.array(0), frames_done=np.array(self.frames_done),
                        time=np.array(np.nan if self.time is None else self.time))
        snap = self.kf.snapshot()
        snap.pop("information")  # a string (always 'diagonal' here): not storable without pickle
        out = {f"kf_{k}": np.asarray(v) for k, v in snap.items()}
        out.update(built=np.array(1), lam_density=np.array(self._density()), process_noise=np.array(self.process_noise),
                   noise_information=np.asarray(self.noise_information),
                   frames_done=np.array(self.frames_done),
                   time=np.array(self.time), rng_state=np.frombuffer(repr(self._rng.bit_generator.state).encode(), np.uint8))
        return out

    def _density(self) -> float:
        return self.lam / self.smoothing ** (2 * prior_order(self.settings.prior))

    def load_state(self, arrays: dict) -> None:
        """Inverse of :meth:`state_arrays`."""
        import ast

        self.frames_done = int(arrays["frames_done"])
        tm = float(arrays["time"])
        self.time = None if np.isnan(tm) else tm
        if int(arrays["built"]) == 0:
            return
        self._build(float(arrays["lam_density"]), process_noise=float(arrays["process_noise"]))
        snap = {k[3:]: np.array(v) for k, v in arrays.items() if k.startswith("kf_")}
        snap["information"] = np.array(self.kf.information)
        self.kf.restore(snap)
        if "noise_information" in arrays:
            self.noise_information = np.array(arrays["noise_information"], dtype=np.float64)
        else:  # a checkpoint written before 2026-12-14: assume one return per row so far
            S = self.kf.information_matrix()
            self.noise_information = np.maximum(S.diagonal() - self.kf.K_s.diagonal(), 0.0)
        self._rng.bit_generator.state = ast.literal_eval(bytes(arrays["rng_state"]).decode())
