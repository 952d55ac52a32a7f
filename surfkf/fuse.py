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
from .kalman import InformationKalmanFilter, memory_model
from .measurements import point_to_plane_terms, spring_terms
from .prior import prior_order, prior_stiffness, smoothness_weight
from .surface import TriMesh
from .validate import as_points, as_positive, as_rng, as_sigma

__all__ = ["FuseSettings", "FrameStats", "Fuser"]

#: The update solver's hierarchy is built on ``K_s + f rho A_i`` with this ``f``: prior-dominated,
#: because the prior-dominated (unseen) regions are the hard part for multigrid; data-dominated
#: rows are diagonally dominant and smoothed well by any hierarchy.
PREPARE_FRACTION = 1e-3
#: Default process noise (m / sqrt(s)) of 'sticky' fusion: a static object.
STATIC_PROCESS_NOISE = 1e-5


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
        averaging), the sensor sigma per sqrt(second) in 'rest' and blend modes (a deforming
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
        Relative tolerance of the per-frame multigrid solve (loose: the filter carries the state).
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
    rtol: float = 1e-5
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


class Fuser:
    """Precompute-then-step fusion of a scan sequence on a fixed template.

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
        K = prior_stiffness(template, self.settings.prior).tocoo()
        # Prior on positions, expressed in normal offsets: K_u = K o (N N^T).
        dots = np.einsum("ij,ij->i", self.N[K.row], self.N[K.col])
        self._K_unit = sp.csr_matrix((K.data * dots, (K.row, K.col)), shape=(n, n))
        self.smoothing = self.settings.smoothing or template.mean_edge_length
        self.edge = template.mean_edge_length
        self.kf: InformationKalmanFilter | None = None
        self.lam = None
        self.time = None
        self.frames_done = 0
        self._rng = as_rng(self.settings.seed)
        if info_density is not None:
            self._build(as_positive(info_density, "info_density"))

    # -- construction -------------------------------------------------------------------------
    def _build(self, info_density: float, sigma_ref: float | None = None) -> None:
        st = self.settings
        q = st.process_noise
        if q is None:
            q = STATIC_PROCESS_NOISE if st.memory == "sticky" else float(sigma_ref or 1e-3)
        self.process_noise = q
        n = self.template.n_vertices
        self.lam = smoothness_weight(info_density, self.smoothing, st.prior)
        K = (self.lam * self._K_unit).tocsr()
        K_s, K_F = memory_model(K, st.memory)
        if st.memory == "sticky":
            damping = 1.0  # K_F = 0: a random walk; the damping value is irrelevant
        else:
            # From the full K: a blend alpha then relaxes 1 / (1 - alpha) times slower than 'rest'.
            damping = relaxation_damping(K, st.relax_time, dt=1.0)
        dyn = LagrangianDynamics(
            K_F, damping=damping, rest=np.zeros(n), process_noise=q**2,
            solver_options=dict(order=prior_order(st.prior), coordinates=self.X0, rtol=1e-8),
        )
        # A whisper of information on the template keeps K_s + S' definite on the prior's null
        # space (rigid motions in offset space) before data arrive.
        s0 = 1e-9 * info_density * self.template.vertex_areas
        self.kf = InformationKalmanFilter(
            K_s, dyn, np.zeros(n), S0=s0, information="diagonal",
            order=prior_order(st.prior), coordinates=self.X0, rtol=st.rtol,
        )
        # The hierarchy comes from a data-independent matrix (prior plus the typical data
        # information per vertex), so a resumed run rebuilds exactly the same one.
        self.kf.prepare_solver((K_s + sp.diags(PREPARE_FRACTION * info_density * self.template.vertex_areas)).tocsr())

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
    def _measure(self, mesh: TriMesh, P, s):
        att = mesh.closest_points(P)
        if self.settings.measurement == "spring":
            meas = spring_terms(mesh, P, s, att, self.N)
        else:
            meas = point_to_plane_terms(mesh, P, s, att, self.N)
        return meas

    def step(self, points, sigma, t: float, *, index: int | None = None) -> FrameStats:
        """Predict to time ``t`` and fuse one frame of world-frame points.

        Parameters
        ----------
        points : (m, 3) float64
            World-frame points (``m = 0``: a frame without data -- predict only).
        sigma : float or (m,) float64
            Range noise per point (metres).
        t : float
            Frame time in seconds (non-decreasing; equal times: no prediction between them).
        """
        t0 = time.perf_counter()
        P = as_points(points)
        s = as_sigma(sigma, P.shape[0])
        t = float(t)
        if self.time is not None and t < self.time:
            raise InputError(f"time: frames must not go back in time ({t} after {self.time})")
        idx = self.frames_done if index is None else int(index)
        stats = FrameStats(idx, t, int(P.shape[0]))
        n = self.template.n_vertices
        if self.kf is None:
            if P.shape[0] == 0:
                self.time = t
                self.frames_done += 1
                stats.seconds = time.perf_counter() - t0
                return stats
            seen = self.template.closest_points(P).face
            area = self.template.face_areas[np.unique(seen)].sum()
            self._build(float(np.sum(1.0 / s**2) / max(area, 1e-300)), float(np.median(s)))
        dt = 0.0 if self.time is None else t - self.time
        self.kf.predict(dt)
        self.time = t
        self.frames_done += 1
        if P.shape[0] == 0:
            stats.seconds = time.perf_counter() - t0
            return stats
        # Work proportional to the surface, not the frame: subsample large frames, keeping
        # their total information by scaling the weights.
        cap = int(self.settings.points_per_vertex * n)
        scale = 1.0
        if P.shape[0] > cap:
            keep = np.sort(self._rng.choice(P.shape[0], cap, replace=False))
            scale = P.shape[0] / cap
            P, s = P[keep], s[keep]
        stats.points_used = int(P.shape[0])
        snap = self.kf.snapshot()
        u = np.array(self.kf.mean)
        total_it = 0
        for it in range(int(self.settings.iterations)):
            mesh = self.template.with_vertices(self.vertices(u))
            meas = self._measure(mesh, P, s)
            w = np.ones(meas.m)
            if self.settings.outliers != "off":
                w, n_out = self._robust_weights(meas, s)
                stats.outliers_rejected = n_out
            Rinv = meas.Rinv * w * scale
            if it == 0:
                stats.residual_rms = float(np.sqrt(np.mean(meas.r**2)))
            else:
                self.kf.restore(snap)
            # Iterated EKF: linearized at u, d_lin - H u_pred = r + H (u - u_pred)   (eqs. 30-31)
            d_lin = meas.r + meas.H @ u
            info = self.kf.update(meas.H, Rinv, d_lin, x0=u)
            total_it += info.iterations
            u_new = np.array(self.kf.mean)
            step = float(np.sqrt(np.mean((u_new - u) ** 2)))
            u = u_new
            stats.linearizations = it + 1
            if step < 0.02 * self.edge:
                break
        stats.residual_rms_after = info.residual_rms_after
        stats.solver_iterations = total_it
        stats.seconds = time.perf_counter() - t0
        return stats

    def _robust_weights(self, meas, s):
        """Contaminated-Gaussian (eq. 35) EM weights of the rows, relative to ``1/sigma^2``.

        The model (inlier scale, outlier fraction and spread) is re-estimated from this
        linearization's residuals (``outliers='auto'``), or uses the fixed outlier fraction.
        Returns the factor on ``R^-1`` per row and the number of points more likely outliers.
        """
        from .robust import ContaminatedGaussian

        rows_per_point = meas.m // len(s)
        rn = np.linalg.norm(meas.r.reshape(len(s), rows_per_point), axis=1)
        if self.settings.outliers == "auto":
            model = ContaminatedGaussian.auto(rn, s, dim=rows_per_point)
        else:
            model = ContaminatedGaussian(s, epsilon=float(self.settings.outliers), dim=rows_per_point)
        w = model.responsibilities(rn)
        factor = model.stiffness(rn) * s**2
        return np.repeat(factor, rows_per_point), int(np.sum(w < 0.5))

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
        self._build(float(arrays["lam_density"]), float(arrays["process_noise"]))
        snap = {k[3:]: np.array(v) for k, v in arrays.items() if k.startswith("kf_")}
        snap["information"] = np.array(self.kf.information)
        self.kf.restore(snap)
        self._rng.bit_generator.state = ast.literal_eval(bytes(arrays["rng_state"]).decode())
