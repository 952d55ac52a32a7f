"""Slippery springs (Appendix B, eqs. 36-37): data attracted by the whole surface, not one point.

When it is unknown which surface point produced a measurement, its likelihood integrates the
sensor density over the surface (eq. 36) and the constraint energy is

    E_i(v) = -log  integral_Omega  p_i(d_i, v(x)) dx                                   (37)

-- a force field that pulls nearby surface points towards ``d_i`` but lets the surface slide past
it.  Here ``p_i`` is a 3-D isotropic Gaussian ``phi_3(d_i - y; sigma_i)``.

How the integral is discretized
-------------------------------
*Domain.*  The surface is the piecewise-planar mesh.  The measure ``dx`` is the area of the
triangles: by default the current triangles' (a purely geometric energy: sliding the surface
tangentially changes nothing), or -- pass ``areas`` -- fixed parameter-domain areas ``a_j``
(e.g. the template's), which is ``dx`` of eq. (36) proper and makes the EM bound below exact
when the surface moves: triangle ``j`` then contributes ``(a_j / A_j) integral_{T_j} ... dS``.

*Quadrature: exact per triangle.*  On a planar triangle the 3-D Gaussian factors into the normal
and in-plane parts, so each triangle's integral is computed in closed form,

    I_ij = integral_{T_j} phi_3(d_i - y) dS(y) = phi_1(h_ij) * M_ij,

with ``h_ij`` the distance from ``d_i`` to the plane of ``T_j`` and ``M_ij`` the probability mass of
the in-plane 2-D Gaussian (centred at the foot of ``d_i``) inside ``T_j``.  ``M_ij`` comes from
Owen's T function (the triangle is a signed sum of right triangles seen from the foot; tails that
would cancel are evaluated from their own series), and the first and second moments of the
truncated Gaussian from edge integrals (divergence theorem: ``erf`` and ``exp`` along the edges).
These are exact to ~1e-9 relative, far into the tails, whatever the ratio of ``sigma`` to the
edge length -- no quadrature points need to resolve the Gaussian.

*Neighbourhood.*  Only the ``k`` triangles whose centroids are nearest to the closest surface
point of ``d_i`` are summed (a scipy ``cKDTree``; the closest triangle is always included; memory
``O(m k)``, no ``m x n`` matrices; points are processed in blocks of ``CHUNK``).  Triangles whose
upper bound ``phi_1(h) Phi(-D)`` (``D`` the in-plane distance from the foot to the triangle) is
below ``e^-40`` times the best triangle's exact contribution are dropped as negligible.
``k='auto'`` (:func:`auto_k`) sizes the neighbourhood to a disc of 4 sigma plus one edge length:
8 triangles when sigma is well below the edge length, at most 64.  ``stats.mass = sum_j M_ij``
reports what each point saw.  Where a triangle's mass underflows (the foot more than ~37 sigma
away in its plane: points far beyond an open surface's edge) ``Phi(-D)`` replaces it.

*Limits and mesh effects.*  On a plane, ``sum_j I_ij = phi_1(h_i)``: the slippery energy is
*exactly* the point-to-plane energy ``h_i^2 / (2 sigma^2) + log(sqrt(2 pi) sigma)`` -- the 1-D
density of :class:`surfkf.robust.ContaminatedGaussian` with ``dim=1`` -- and a tangential shift of
the surface exerts no force.  As the kernel narrows, the EM quadratic of an interior point tends
to the point-to-plane one as ``(sigma / edge)^2`` and boundary effects vanish in proportion to
``sigma / extent``.  Near a boundary the integral sees less surface, so the slippery spring pulls
the border towards the data.  The mesh is piecewise planar: a point at height ``h`` above a
convex edge (bend ``alpha``) has its feet on the two planes pushed apart by ``~h alpha`` and sees a
mass ``~1 - 0.4 h alpha / sigma`` (below a concave edge, more): a small, real property of the
piecewise-planar surface (``mass`` >= 0.92 on a 10k-vertex sphere of 0.1 m with 0.5 mm noise).

EM (majorize-minimize)
----------------------
E-step: the soft attachments ``a_ij = I_ij / sum_j' I_ij'`` (the posterior that ``d_i`` came from
triangle ``j``) and, within each triangle, the posterior mean ``ybar_ij`` and covariance ``C_ij``
of the barycentric coordinates (from the truncated Gaussian's moments).  Jensen's inequality
gives, for any surface ``v`` (with the parameter measure fixed),

    E_i(v) <= sum_j a_ij E_q|d_i - v(y)|^2 / (2 sigma^2) + const
            = sum_j a_ij [ |d_i - v(ybar_ij)|^2 + sum_kl C_ij,kl V_k . V_l ] / (2 sigma^2) + const,

equal at the linearization surface.  The M-step is therefore the spring problem with ``d_i``
attached to *several* surface points ``ybar_ij`` with stiffnesses ``a_ij / sigma^2``, plus the
within-triangle spread (a weak shrinking term of relative size ``(sigma / edge)^2``).  In the
offset parameterization each pair's term is a 3x3 quadratic in its triangle's offsets; it is
returned as its Cholesky factor, 3 whitened rows per pair, whose normal equations are exactly
those of the springs.  With a contaminated kernel the outlier component is a fixed spring at the
closest point with stiffness ``a_out / sigma2^2`` (its broad density is not localized on the
surface: it is the 1-D density of the closest distance, as in :mod:`surfkf.robust`).  Solving the
M-step can only lower the energy (up to the neighbourhood truncation and ``stats.dropped``).

References
----------
Szeliski & Terzopoulos, Appendix B, eqs. (36-37); eqs. (10-12), (30-31) for the linearized springs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.special import log_ndtr, ndtr, owens_t, roots_laguerre

from .errors import InputError
from .measurements import Measurement
from .robust import ContaminatedGaussian
from .surface import TriMesh
from .validate import as_points, as_positive, as_sigma

__all__ = ["SlipperyStats", "slippery_terms", "slippery_energy", "gaussian_triangle_moments", "auto_k"]

_SQ2PI = float(np.sqrt(2.0 * np.pi))
_LOG_SQ2PI = float(np.log(_SQ2PI))
#: Triangles whose bound is below exp(-PRUNE_LOG) times the best one are negligible.
PRUNE_LOG = 40.0
#: Beyond this many sigmas along an edge line, tails use the Laguerre series (no cancellation).
_TAIL_TAU = 4.0
_LAG_X, _LAG_W = roots_laguerre(20)


# --------------------------------------------------------------------------------------------
# Gaussian moments of a triangle


def _phi(x):
    return np.exp(-0.5 * x * x) / _SQ2PI


def _ndtr_diff(a, b):
    """``Phi(b) - Phi(a)`` accurate in both tails."""
    return np.where(a > 0, ndtr(-a) - ndtr(-b), ndtr(b) - ndtr(a))


def _owen_tail(p, tau):
    """``T(p, inf) - T(p, tau / p)`` for ``tau > 0`` (Gauss-Laguerre in the exponent; no cancellation).

    ``T(p,inf) - T(p,a) = 1/(2 pi) int_a^inf exp(-p^2 (1+x^2)/2) / (1+x^2) dx``; with
    ``v = p^2 (x^2 - a^2) / 2`` it is ``p/(2 pi) e^{-(p^2+tau^2)/2} int_0^inf e^{-v} f(v) dv``,
    ``f = 1 / ((p^2 + tau^2 + 2v) sqrt(tau^2 + 2v))`` smooth and slowly varying for ``tau >= 4``.
    """
    t2 = (tau * tau)[..., None] + 2.0 * _LAG_X
    s = (_LAG_W / (((p * p)[..., None] + t2) * np.sqrt(t2))).sum(-1)
    return p / (2.0 * np.pi) * np.exp(-0.5 * (p * p + tau * tau)) * s


def _owen_diff(p, tA, tB):
    """``T(p, tB/p) - T(p, tA/p)`` for ``p > 0`` (signed mass of an edge's right triangles)."""
    out = np.empty_like(p)
    tail = (tA * tB > 0) & (np.minimum(np.abs(tA), np.abs(tB)) >= _TAIL_TAU)
    d = ~tail
    if d.any():
        out[d] = owens_t(p[d], tB[d] / p[d]) - owens_t(p[d], tA[d] / p[d])
    if tail.any():
        pp, a, b = p[tail], tA[tail], tB[tail]
        wa, wb = _owen_tail(pp, np.abs(a)), _owen_tail(pp, np.abs(b))
        out[tail] = np.where(a > 0, wa - wb, wb - wa)
    return out


def _edge_moments(rho, tA, tB, ne, te, moments: bool):
    """Gaussian mass (and moments) of triangles given by their edges.

    ``rho, tA, tB : (p, 3)``: per edge, the signed distance of its line from the origin (> 0 when
    the origin is on the inner side) and its end coordinates along the unit tangent ``te``;
    ``ne, te : (p, 3, 2)`` outward normals and tangents.  All lengths in sigma units.
    """
    p = np.abs(rho)
    live = p > 0
    dT = np.zeros_like(p)
    if live.any():
        dT[live] = _owen_diff(p[live], tA[live], tB[live])
    # Winding number of the origin: 1 inside, 0 outside, the subtended angle / 2 pi on the
    # boundary (an edge through the origin contributes nothing there).
    wind = (rho > 0).all(axis=1).astype(np.float64)
    edge = ~(rho < 0).any(axis=1) & ~(rho > 0).all(axis=1)
    if edge.any():
        r_, a_, b_ = rho[edge], tA[edge], tB[edge]
        ang = np.where(r_ > 0, np.arctan2(r_ * (b_ - a_), r_ * r_ + a_ * b_), 0.0)
        wind[edge] = ang.sum(axis=1) / (2.0 * np.pi)
    M = np.clip(wind - (np.sign(rho) * dT).sum(axis=1), 0.0, 1.0)
    if not moments:
        return M, None, None
    pr = _phi(rho)
    J0 = pr * _ndtr_diff(tA, tB)  # int phi ds along the edge
    J1 = pr * (_phi(tA) - _phi(tB))  # int tau phi ds
    m1 = -(J0[..., None] * ne).sum(axis=1)
    w = rho[..., None] * ne * J0[..., None] + te * J1[..., None]  # int u phi ds
    m2 = -np.matmul(np.swapaxes(w, 1, 2), ne)
    m2[:, 0, 0] += M
    m2[:, 1, 1] += M
    m2 = 0.5 * (m2 + np.swapaxes(m2, 1, 2))
    return M, m1, m2


def _edges_of(U):
    """Edge parameters ``(rho, tA, tB, ne, te)`` of triangles ``U : (p, 3, 2)`` about the origin."""
    A = U
    E = np.roll(U, -1, axis=1) - A
    L = np.linalg.norm(E, axis=2)
    te = E / np.where(L > 0, L, 1.0)[..., None]
    ne = np.stack([te[..., 1], -te[..., 0]], axis=-1)
    rho = np.einsum("pec,pec->pe", A, ne)  # signed distance of the edge line, > 0 inside
    tA = np.einsum("pec,pec->pe", A, te)
    return rho, tA, tA + L, ne, te


def gaussian_triangle_moments(U, *, moments: bool = True):
    """Mass and moments of the standard 2-D normal over triangles.

    Parameters
    ----------
    U : (p, 3, 2) float64
        Triangle vertices (counter-clockwise), in units of sigma, relative to the Gaussian's
        centre.
    moments : bool
        Also compute the first and second moments (else they are ``None``).

    Returns
    -------
    M : (p,) float64
        ``int_T phi_2(u) du`` (in ``[0, 1]``).
    m1 : (p, 2) float64 or None
        ``int_T u phi_2(u) du``.
    m2 : (p, 2, 2) float64 or None
        ``int_T u u^T phi_2(u) du``.

    Notes
    -----
    The mass is ``[origin inside] - sum_e s_e (T(p_e, tB_e/p_e) - T(p_e, tA_e/p_e))`` over the
    edges (``p_e`` distance of the edge line from the origin, ``tA, tB`` the edge's end
    coordinates along it, ``s_e`` the side of the origin, ``T`` Owen's function); the moments
    follow from ``int_T grad phi = oint phi n ds`` (divergence theorem).  Degenerate
    (zero-length) edges contribute nothing.
    """
    U = np.asarray(U, dtype=np.float64)
    if U.ndim != 3 or U.shape[1:] != (3, 2):
        raise InputError(f"U: expected shape (p, 3, 2), got {U.shape}")
    return _edge_moments(*_edges_of(U), moments)


# --------------------------------------------------------------------------------------------
# soft attachment


@dataclass
class SlipperyStats:
    """Statistics of the E-step at the linearization surface.

    Attributes
    ----------
    energy : float
        Discretized eq. (37) summed over the points (the true data energy at this surface).
    constant : float
        ``energy - measurement.energy()``; ``measurement.energy(delta) + constant`` majorizes
        the data energy (equal at ``delta = 0``, up to ``dropped``).
    energies : (m,) float64
        Per-point energies ``E_i``.
    faces : (m, k) int64
        Neighbourhood triangles of each point (``-1`` where negligible).
    responsibilities : (m, k) float64
        Soft attachments ``a_ij`` (each row sums to ``1 - outlier``).
    outlier : (m,) float64
        Outlier responsibility (contaminated kernel; zeros for the Gaussian kernel).
    mass : (m,) float64
        ``sum_j M_ij``, the in-plane Gaussian mass seen by the point: 1 on a plane when the
        neighbourhood is large enough; below 1 near boundaries, above convex edges of the
        piecewise-planar surface (a point off the surface sees less area there) or when ``k`` is
        too small.
    distances : (m,) float64
        Closest-point distances.
    k : int
        Neighbourhood size used.
    n_pairs : int
        Point-triangle pairs carrying rows in the measurement.
    dropped : float
        Total responsibility of pairs below ``prune`` (no rows); the majorizer may exceed the
        energy by at most about this much.
    """

    energy: float
    constant: float
    energies: np.ndarray
    faces: np.ndarray
    responsibilities: np.ndarray
    outlier: np.ndarray
    mass: np.ndarray
    distances: np.ndarray
    k: int
    n_pairs: int
    dropped: float


def auto_k(mesh: TriMesh, sigma, *, radius: float = 4.0, lo: int = 8, hi: int = 64) -> int:
    """Neighbourhood size whose triangles cover a disc of ``radius`` sigmas around the closest point.

    ``k = pi (radius sigma + edge)^2 / mean triangle area``, clipped to ``[lo, hi]``: the disc
    plus a ring of one edge length, so that a point near a vertex sees all incident triangles.
    """
    s = float(np.max(np.asarray(sigma, dtype=np.float64)))
    area = float(np.mean(mesh.face_areas))
    k = int(np.ceil(np.pi * (radius * s + mesh.mean_edge_length) ** 2 / max(area, 1e-300)))
    return int(np.clip(k, lo, max(1, min(hi, mesh.n_faces))))


def _resolve_kernel(kernel, sigma, m):
    """Return ``(sigma1 (m,), model or None)``."""
    if isinstance(kernel, ContaminatedGaussian):
        if kernel.dim != 1:
            raise InputError("kernel: a slippery spring integrates a 3-D Gaussian over the surface, "
                             f"which is the dim=1 residual density; got dim={kernel.dim}")
        try:
            s1 = np.array(np.broadcast_to(kernel.sigma1, (m,)), dtype=np.float64)
        except ValueError:
            raise InputError(f"kernel.sigma1: expected a scalar or shape ({m},), got {kernel.sigma1.shape}") from None
        if sigma is not None and not np.allclose(as_sigma(sigma, m), s1, rtol=1e-12, atol=0):
            raise InputError("sigma: differs from kernel.sigma1; pass sigma=None with a model kernel")
        return s1, kernel
    if sigma is None:
        raise InputError("sigma: required unless kernel is a ContaminatedGaussian")
    s1 = as_sigma(sigma, m)
    if isinstance(kernel, str) and kernel == "gaussian":
        return s1, None
    if isinstance(kernel, str) and kernel == "contaminated":
        return s1, ContaminatedGaussian(s1)
    raise InputError(f"kernel: expected 'gaussian', 'contaminated' or a ContaminatedGaussian, got {kernel!r}")


@dataclass
class _Faces:
    """Per-triangle frames: origin ``o`` (vertex 0), axes ``e1, e2``, normal ``n``, 2-D edges."""

    o: np.ndarray
    e1: np.ndarray
    e2: np.ndarray
    n: np.ndarray
    ok: np.ndarray
    c_rho: np.ndarray  # (t, 3): A_e . n_e
    c_tau: np.ndarray  # (t, 3): A_e . t_e
    L: np.ndarray  # (t, 3) edge lengths
    ne: np.ndarray  # (t, 3, 2)
    te: np.ndarray  # (t, 3, 2)
    Lmap: np.ndarray  # (t, 3, 2): barycentric = [1, 0, 0] + Lmap @ y


def _face_frames(mesh: TriMesh) -> _Faces:
    V, F = mesh.V, mesh.F
    o = V[F[:, 0]]
    e1 = V[F[:, 1]] - o
    l1 = np.linalg.norm(e1, axis=1)
    n = mesh.face_normals
    ok = (l1 > 0) & (mesh.face_areas > 0)
    e1 = e1 / np.where(ok, l1, 1.0)[:, None]
    e2 = np.cross(n, e1)
    c = V[F[:, 2]] - o
    cx, cy = np.einsum("tc,tc->t", c, e1), np.einsum("tc,tc->t", c, e2)
    P2 = np.zeros((F.shape[0], 3, 2))
    P2[:, 1, 0] = l1
    P2[:, 2, 0], P2[:, 2, 1] = cx, cy
    E = np.roll(P2, -1, axis=1) - P2
    L = np.linalg.norm(E, axis=2)
    te = E / np.where(L > 0, L, 1.0)[..., None]
    ne = np.stack([te[..., 1], -te[..., 0]], axis=-1)
    bx = np.where(ok, l1, 1.0)
    cy_ = np.where(ok, cy, 1.0)
    Ginv = np.zeros((F.shape[0], 2, 2))
    Ginv[:, 0, 0] = 1.0 / bx
    Ginv[:, 0, 1] = -cx / (bx * cy_)
    Ginv[:, 1, 1] = 1.0 / cy_
    Lmap = np.einsum("kc,tcd->tkd", np.array([[-1.0, -1.0], [1.0, 0.0], [0.0, 1.0]]), Ginv)
    return _Faces(o, e1, e2, n, ok, np.einsum("tec,tec->te", P2, ne), np.einsum("tec,tec->te", P2, te), L,
                  ne, te, Lmap)


def _neighbourhoods(mesh: TriMesh, att, k: int) -> np.ndarray:
    """``(m, k)`` triangles nearest (by centroid) to each closest point, the closest one included."""
    from scipy.spatial import cKDTree

    tree = cKDTree(mesh.V[mesh.F].mean(axis=1))
    _, idx = tree.query(att.points, k=k, workers=-1)
    idx = np.asarray(idx, dtype=np.int64).reshape(len(att), k)
    has = (idx == att.face[:, None]).any(axis=1)
    idx[~has, -1] = att.face[~has]
    return idx


#: Points processed per block (bounds memory at about 3 kB * k per point).
CHUNK = 16384


def _chunk_attach(fr: _Faces, P, s, faces, areas_ratio, moments, prune_log=PRUNE_LOG):
    """Per pair of one block of points: log I_ij, kept mask, posterior (mean, covariance) in 2-D."""
    m, k = faces.shape
    rel = P[:, None, :] - fr.o[faces]  # (m, k, 3)
    h = (rel * fr.n[faces]).sum(axis=-1)
    q = np.stack([(rel * fr.e1[faces]).sum(axis=-1), (rel * fr.e2[faces]).sum(axis=-1)], -1)
    ne, te = fr.ne[faces], fr.te[faces]  # (m, k, 3, 2)
    inv = (1.0 / s)[:, None, None]
    rho = (fr.c_rho[faces] - (q[:, :, None, :] * ne).sum(axis=-1)) * inv
    tA = (fr.c_tau[faces] - (q[:, :, None, :] * te).sum(axis=-1)) * inv
    tB = tA + fr.L[faces] * inv
    ok = fr.ok[faces]
    logphi = -0.5 * (h / s[:, None]) ** 2 - np.log(s)[:, None] - _LOG_SQ2PI
    if areas_ratio is not None:
        with np.errstate(divide="ignore"):
            logphi = logphi + np.log(areas_ratio[faces])
    # In-plane distance from the foot to the triangle (0 inside): M <= Phi(-D) (supporting line).
    seg = np.sqrt(rho**2 + np.maximum(np.maximum(tA, -tB), 0.0) ** 2)  # distance to each edge segment
    D = np.where((rho > 0).all(axis=2), 0.0, seg.min(axis=2))
    bound = np.where(ok, logphi + np.where(D > 0, log_ndtr(-D), 0.0), -np.inf)
    # Exact value of the most promising triangle, then drop what cannot matter (< e^-40 of it).
    rows = np.arange(m)
    b = np.argmax(bound, axis=1)
    Mb, _, _ = _edge_moments(rho[rows, b], tA[rows, b], tB[rows, b], ne[rows, b], te[rows, b], False)
    with np.errstate(divide="ignore"):
        ref = np.maximum(logphi[rows, b] + np.log(Mb), bound[rows, b] - 2 * prune_log)
    keep = ok & (bound >= (ref - prune_log)[:, None])
    M, m1, m2 = _edge_moments(rho[keep], tA[keep], tB[keep], ne[keep], te[keep], moments)
    # Where the mass underflows (foot > ~37 sigma from the triangle, in its plane: points far
    # beyond an open surface's edge), use the supporting half-plane value Phi(-D) and put the
    # posterior at the triangle's closest point.
    good = M > 0
    logI = np.full((m, k), -np.inf)
    logI[keep] = logphi[keep] + np.where(good, np.log(np.where(good, M, 1.0)), log_ndtr(-D[keep]))
    Mfull = np.zeros((m, k))
    Mfull[keep] = M
    post = None
    if moments:
        Mg = np.where(good, M, 1.0)
        mean = m1 / Mg[:, None]
        cov = m2 / Mg[:, None, None] - mean[:, :, None] * mean[:, None, :]
        if not good.all():
            bad = ~good
            e = seg[keep][bad].argmin(axis=1)
            r_ = np.arange(int(bad.sum()))
            tau = np.clip(0.0, tA[keep][bad][r_, e], tB[keep][bad][r_, e])
            mean[bad] = rho[keep][bad][r_, e][:, None] * ne[keep][bad][r_, e] + tau[:, None] * te[keep][bad][r_, e]
            cov[bad] = 0.0
        si = np.broadcast_to(s[:, None], (m, k))[keep]
        y = q[keep] + si[:, None] * mean  # posterior mean, triangle frame, metres
        Cy = (si**2)[:, None, None] * cov
        post = (y, Cy)
    return logI, keep, Mfull, post


def _block_attach(fr, P, s, faces, r0, model, ratio, moments, prune_log=PRUNE_LOG):
    """E-step of one block of points: energies, responsibilities, outlier part, posteriors."""
    from scipy.special import logsumexp

    m = P.shape[0]
    logI, keep, Mass, post = _chunk_attach(fr, P, s, faces, ratio, moments, prune_log)
    with np.errstate(divide="ignore"):
        logS = logsumexp(logI, axis=1)
    if model is None:
        logp = logS
        log_out = np.full(m, -np.inf)
    else:
        eps = model.epsilon
        s2 = np.broadcast_to(model.sigma2, r0.shape) if model.sigma2.ndim == 0 else model.sigma2
        with np.errstate(divide="ignore"):
            log_out = np.log(eps) - 0.5 * (r0 / s2) ** 2 - np.log(s2) - _LOG_SQ2PI
            logI = logI + np.log1p(-eps)
            logp = np.logaddexp(logS + np.log1p(-eps), log_out)
    return dict(keep=keep, mass=Mass.sum(axis=1), a=np.exp(logI - logp[:, None]), a_out=np.exp(log_out - logp),
                post=post, energies=-logp)


def _blocks(mesh, P, k, areas):
    """Closest points, neighbourhoods, face frames, area ratios and the point blocks."""
    att = mesh.closest_points(P)
    r0 = np.linalg.norm(P - att.points, axis=1)
    faces = _neighbourhoods(mesh, att, k)
    fr = _face_frames(mesh)
    ratio = None
    if areas is not None:
        ratio = np.where(fr.ok, areas / np.where(fr.ok, mesh.face_areas, 1.0), 1.0)
    return att, r0, faces, fr, ratio, [slice(lo, min(lo + CHUNK, P.shape[0])) for lo in range(0, P.shape[0], CHUNK)]


def _model_block(model, sl):
    """The kernel model restricted to a block of points (per-point sigmas sliced)."""
    if model is None or (model.sigma1.ndim == 0 and model.sigma2.ndim == 0):
        return model
    s1 = model.sigma1 if model.sigma1.ndim == 0 else model.sigma1[sl]
    s2 = model.sigma2 if model.sigma2.ndim == 0 else model.sigma2[sl]
    return ContaminatedGaussian(s1, s2, model.epsilon, model.dim)


def _check(mesh, points, sigma, k, kernel, areas, N=None):
    if not isinstance(mesh, TriMesh):
        raise InputError(f"mesh: expected a TriMesh, got {type(mesh).__name__}")
    P = as_points(points, "points")
    s, model = _resolve_kernel(kernel, sigma, P.shape[0])
    if isinstance(k, str):
        if k != "auto":
            raise InputError(f"k: expected a positive integer or 'auto', got {k!r}")
        k = auto_k(mesh, s) if P.shape[0] else 1
    elif isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
        raise InputError(f"k: expected a positive integer or 'auto', got {k!r}")
    k = int(min(k, mesh.n_faces))
    if areas is not None:
        areas = np.asarray(areas, dtype=np.float64)
        if areas.shape != (mesh.n_faces,) or not np.isfinite(areas).all() or (areas < 0).any():
            raise InputError(f"areas: expected ({mesh.n_faces},) non-negative finite values, got shape {areas.shape}")
    if N is None:
        N = mesh.vertex_normals
    else:
        N = np.asarray(N, dtype=np.float64)
        if N.shape != (mesh.n_vertices, 3) or not np.isfinite(N).all():
            raise InputError(f"N: expected shape ({mesh.n_vertices}, 3) of finite values, got {N.shape}")
    return P, s, model, k, areas, N


def slippery_energy(mesh: TriMesh, points, sigma=None, *, k="auto", kernel="gaussian", areas=None,
                    prune_log: float = PRUNE_LOG) -> float:
    """Discretized eq. (37) summed over the points, at the surface ``mesh``.

    Parameters
    ----------
    mesh : TriMesh
    points : (m, 3) float64
        Data.
    sigma : float or (m,) float64
        Kernel standard deviation (the sensor noise); ``None`` with a model kernel.
    k : int or 'auto'
        Neighbourhood size (triangles per point; see :func:`auto_k`).
    kernel : {'gaussian', 'contaminated'} or ContaminatedGaussian
        ``p_i``: Gaussian, or eq. (35) (``'contaminated'`` is ``ContaminatedGaussian(sigma)``).
    areas : (t,) float64, optional
        Fixed parameter-domain areas of the triangles (see the module notes).
    prune_log : float
        Triangles whose bound is below ``exp(-prune_log)`` times the point's best triangle are
        left out (see the module notes); use the value given to :func:`slippery_terms`.

    Returns
    -------
    float
        ``sum_i -log( (1-eps) sum_j (a_j/A_j) I_ij + eps phi_1(r_i; sigma2) )`` (``eps = 0`` for
        the Gaussian kernel), ``r_i`` the closest-point distance.
    """
    P, s, model, k, areas, _ = _check(mesh, points, sigma, k, kernel, areas)
    prune_log = as_positive(prune_log, "prune_log")
    if P.shape[0] == 0:
        return 0.0
    att, r0, faces, fr, ratio, blocks = _blocks(mesh, P, k, areas)
    return float(sum(_block_attach(fr, P[b], s[b], faces[b], r0[b], _model_block(model, b), ratio, False, prune_log)
                     ["energies"].sum() for b in blocks))


def _chol3(A, b):
    """Batched ``A = L L^T`` (3x3 PSD) and ``L^-1 b``; rank-deficient pivots give zero rows."""
    L = np.zeros_like(A)
    y = np.zeros_like(b)
    tiny = 1e-13 * np.maximum(np.trace(A, axis1=1, axis2=2), 1e-300)
    for j in range(3):
        piv = A[:, j, j] - (L[:, j, :j] ** 2).sum(axis=1)
        good = piv > tiny
        d = np.sqrt(np.where(good, piv, 1.0))
        L[:, j, j] = np.where(good, d, 0.0)
        for i in range(j + 1, 3):
            L[:, i, j] = np.where(good, (A[:, i, j] - (L[:, i, :j] * L[:, j, :j]).sum(axis=1)) / d, 0.0)
        y[:, j] = np.where(good, (b[:, j] - (L[:, j, :j] * y[:, :j]).sum(axis=1)) / d, 0.0)
    return L, y


def slippery_terms(
    mesh: TriMesh,
    points,
    sigma=None,
    N=None,
    *,
    k="auto",
    kernel="gaussian",
    areas=None,
    prune: float = 1e-12,
    prune_log: float = PRUNE_LOG,
) -> tuple[Measurement, SlipperyStats]:
    """Slippery springs in the normal-offset parameterization ``X = X0 + diag(delta) N`` (one EM step).

    Parameters
    ----------
    mesh : TriMesh
        Linearization surface.
    points : (m, 3) float64
        Data (float32 is converted).
    sigma : float or (m,) float64
        Kernel standard deviation; ``None`` when ``kernel`` is a ContaminatedGaussian.
    N : (n, 3) float64, optional
        Offset directions (default: vertex normals).
    k : int or 'auto'
        Triangles per point (``'auto'``: :func:`auto_k`, 8 when sigma is well below the edge
        length).
    kernel : {'gaussian', 'contaminated'} or ContaminatedGaussian
    areas : (t,) float64, optional
        Fixed parameter-domain triangle areas.  The EM bound is exact for a fixed measure; with
        the default (the current areas) the measure moves with the surface and the bound holds
        only to first order in the area change.  A fit asserting monotone decrease should freeze
        ``areas`` (e.g. with the prior weight, after its warm-up) and pass the same array to
        :func:`slippery_energy`.
    prune : float
        Pairs with responsibility below this carry no rows (reported as ``stats.dropped``).
    prune_log : float
        Triangles whose upper bound is below ``exp(-prune_log)`` times the point's best triangle
        are not evaluated at all (default ``PRUNE_LOG = 40``: exhaustive).  A fit can use ~16:
        the neglected responsibility is then below ``k e^-16`` per point (3e-6 for ``k = 26``;
        not counted in ``stats.dropped``) and a third of the pairs go.

    Returns
    -------
    Measurement
        The EM majorizer of the data energy as a quadratic in ``delta``.  Each kept pair
        ``(i, j)`` contributes ``a_ij / (2 sigma_i^2) E_q |d_i - v(y)|^2`` (springs from ``d_i``
        to the posterior mean ``v(ybar_ij)`` plus the within-triangle spread), a 3x3 quadratic
        in the triangle's three offsets, stored as its Cholesky factor: 3 whitened rows
        (``R^-1 = 1``) whose normal equations are exactly those of the springs.  With a
        contaminated kernel, 3 more rows per point: the closest-point spring with stiffness
        ``a_out / sigma2^2`` (physical residual ``d_i - v(x_i)``).
    SlipperyStats
        ``stats.energy`` is the true energy; ``measurement.energy(delta) + stats.constant`` the
        majorizer.
    """
    P, s, model, k, areas, N = _check(mesh, points, sigma, k, kernel, areas, N)
    prune = as_positive(prune, "prune", allow_zero=True)
    prune_log = as_positive(prune_log, "prune_log")
    m, n = P.shape[0], mesh.n_vertices
    if m == 0:
        z = np.zeros(0)
        return Measurement.empty(n), SlipperyStats(0.0, 0.0, z, np.zeros((0, k), np.int64), np.zeros((0, k)),
                                                   z, z, z, k, 0, 0.0)
    att, r0, faces, fr, ratio, blocks = _blocks(mesh, P, k, areas)
    parts, stats_parts = [], []
    dropped = 0.0
    n_pairs = 0
    for b in blocks:
        mod = _model_block(model, b)
        st = _block_attach(fr, P[b], s[b], faces[b], r0[b], mod, ratio, True, prune_log)
        rows, drop, npair = _block_rows(mesh, fr, N, P[b], s[b], faces[b], st, prune)
        if mod is not None:  # outlier component: the closest-point spring, stiffness a_out / sigma2^2
            acols = mesh.F[att.face[b]]
            s2 = np.broadcast_to(mod.sigma2, (b.stop - b.start,))
            rows.append(((att.bary[b][:, None, :] * np.swapaxes(N[acols], 1, 2)).reshape(-1, 3),
                         np.repeat(acols[:, None, :], 3, axis=1).reshape(-1, 3),
                         (P[b] - att.points[b]).ravel(), np.repeat(st["a_out"] / s2**2, 3)))
        parts.extend(rows)
        dropped += drop
        n_pairs += npair
        stats_parts.append((st["energies"], np.where(st["keep"], faces[b], -1), np.where(st["keep"], st["a"], 0.0),
                            st["a_out"], st["mass"]))
    H_vals, H_cols, res, wts = (np.concatenate([r[i] for r in parts]) for i in range(4))
    nrows = res.shape[0]
    # Every row has exactly three entries (a triangle's distinct vertices): build CSR directly.
    H = sp.csr_matrix((H_vals.ravel(), H_cols.ravel(), np.arange(0, 3 * nrows + 1, 3)), shape=(nrows, n))
    H.sort_indices()
    meas = Measurement(H, wts, res)
    energies, out_faces, resp, a_out, mass = (np.concatenate([t[i] for t in stats_parts]) for i in range(5))
    E = float(energies.sum())
    stats = SlipperyStats(E, E - meas.energy(), energies, out_faces, resp, a_out, mass, r0, k, n_pairs, dropped)
    return meas, stats


def _block_rows(mesh, fr, N, P, s, faces, st, prune):
    """M-step rows of one block: per kept pair the Cholesky factor of its EM quadratic."""
    a, keep = st["a"], st["keep"]
    y, Cy = st["post"]
    ak = a[keep]
    use = ak > prune
    dropped = float(ak[~use].sum())
    ii, jj = np.nonzero(keep)
    ii, jj = ii[use], jj[use]
    f = faces[ii, jj]
    y, Cy = y[use], Cy[use]
    Lm = fr.Lmap[f]  # (p, 3, 2)
    beta = np.matmul(Lm, y[:, :, None])[:, :, 0]
    beta[:, 0] += 1.0
    S = beta[:, :, None] * beta[:, None, :] + np.matmul(np.matmul(Lm, Cy), np.swapaxes(Lm, 1, 2))  # E_q[beta beta^T]
    cols = mesh.F[f]
    Vc, Nc = mesh.V[cols], N[cols]  # (p, 3, 3)
    w = a[ii, jj] / s[ii] ** 2
    # E-step quadratic of pair (i, j) in the offsets of its triangle:
    #   w/2 E|d - sum_k beta_k (V_k + delta_k N_k)|^2 = const - b . delta + 1/2 delta^T A delta.
    A = w[:, None, None] * S * np.matmul(Nc, np.swapaxes(Nc, 1, 2))
    Ebr = beta[:, :, None] * P[ii][:, None, :] - np.matmul(S, Vc)  # E[beta_k rho]
    bvec = w[:, None] * (Nc * Ebr).sum(axis=-1)
    L, yw = _chol3(A, bvec)
    # Rows r = 0..2 of the pair: H[r, cols_k] = L[k, r]; residual yw[r]; R^-1 = 1.
    p = len(f)
    rows = [(np.swapaxes(L, 1, 2).reshape(-1, 3), np.repeat(cols[:, None, :], 3, axis=1).reshape(-1, 3),
             yw.ravel(), np.ones(3 * p))]
    return rows, dropped, p
