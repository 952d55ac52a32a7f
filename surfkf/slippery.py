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
``O(m k)``, no ``m x n`` matrices).  Triangles whose upper bound ``phi_1(h) Phi(-dist/sigma)``
is below ``e^-40`` times the best triangle's exact contribution are dropped as negligible.  The
truncation is reported per point as ``coverage = sum_j M_ij`` (1 on a flat surface when the
neighbourhood holds all the Gaussian's mass: choose ``k`` so the neighbourhood spans ~4 sigma;
``k='auto'`` does).

*Limits.*  On a plane, ``sum_j I_ij = phi_1(h_i)``: the slippery energy is *exactly* the
point-to-plane energy ``h_i^2 / (2 sigma^2) + log(sqrt(2 pi) sigma)`` -- the 1-D density of
:class:`surfkf.robust.ContaminatedGaussian` with ``dim=1`` -- and a tangential shift of the surface
exerts no force.  On a curved or bounded surface the two differ by ``O(sigma / R)`` and near
boundaries (where the slippery spring rightly pulls the border towards the data).

EM (majorize-minimize)
----------------------
E-step: the soft attachments ``a_ij = I_ij / sum_j' I_ij'`` (the posterior that ``d_i`` came from
triangle ``j``) and, within each triangle, the posterior mean ``ybar_ij`` and covariance ``C_ij``
of the barycentric coordinates.  Jensen's inequality gives, for any surface ``v``,

    E_i(v) <= sum_j a_ij [ |d_i - v(ybar_ij)|^2 + sum_kl C_ij,kl V_k . V_l ] / (2 sigma^2) + const,

equal at the linearization surface.  The M-step is therefore the spring problem with ``d_i``
attached to *several* surface points ``ybar_ij`` with stiffnesses ``a_ij / sigma^2`` (3 rows each)
plus the within-triangle spread (6 rows each, zero target: a weak shrinking term of relative size
``(sigma / edge)^2``; ``variance=False`` drops it, giving 3 rows per pair but no exact bound).
With a contaminated kernel the outlier component is a fixed spring at the closest point with
stiffness ``a_out / sigma2^2`` (its broad density is not localized on the surface: it is the
1-D density of the closest distance, as in :mod:`surfkf.robust`).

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


def gaussian_triangle_moments(U, *, moments: bool = True):
    """Mass and moments of the standard 2-D normal over triangles.

    Parameters
    ----------
    U : (p, 3, 2) float64
        Triangle vertices (counter-clockwise), in units of sigma, relative to the Gaussian's
        centre.
    moments : bool
        Also return the first and second moments.

    Returns
    -------
    M : (p,) float64
        ``int_T phi_2(u) du`` (in ``[0, 1]``).
    m1 : (p, 2) float64
        ``int_T u phi_2(u) du`` (only with ``moments=True``).
    m2 : (p, 2, 2) float64
        ``int_T u u^T phi_2(u) du`` (only with ``moments=True``).

    Notes
    -----
    The mass is ``[origin inside] - sum_e s_e (T(p_e, tB_e/p_e) - T(p_e, tA_e/p_e))`` over the
    edges (``p_e`` distance of the edge line from the origin, ``tA, tB`` the edge's end
    coordinates along it, ``s_e`` the side of the origin, ``T`` Owen's function); moments follow
    from ``int_T grad phi = oint phi n ds``.  Degenerate (zero-length) edges contribute nothing.
    """
    U = np.asarray(U, dtype=np.float64)
    A = U
    B = np.roll(U, -1, axis=1)
    E = B - A
    L = np.linalg.norm(E, axis=2)
    good = L > 0
    t = E / np.where(good, L, 1.0)[..., None]
    n = np.stack([t[..., 1], -t[..., 0]], axis=-1)  # outward normals of a ccw triangle
    cross = A[..., 0] * B[..., 1] - A[..., 1] * B[..., 0]
    rho = np.where(good, cross / np.where(good, L, 1.0), 0.0)  # > 0: origin on the inner side
    tA = np.einsum("pec,pec->pe", A, t)
    tB = np.einsum("pec,pec->pe", B, t)
    p = np.abs(rho)
    live = good & (p > 0)
    dT = np.zeros_like(p)
    if live.any():
        dT[live] = _owen_diff(p[live], tA[live], tB[live])
    inside = (rho > 0).all(axis=1)
    M = inside.astype(np.float64) - (np.sign(rho) * dT).sum(axis=1)
    M = np.clip(M, 0.0, 1.0)
    if not moments:
        return M
    pr = _phi(rho) * good
    J0 = pr * _ndtr_diff(tA, tB)  # int phi along the edge
    J1 = pr * (_phi(tA) - _phi(tB))  # int tau phi along the edge
    m1 = -np.einsum("pe,pec->pc", J0, n)
    w = rho[..., None] * n * J0[..., None] + t * J1[..., None]  # int u phi along the edge
    m2 = M[:, None, None] * np.eye(2) - np.einsum("pea,peb->pab", w, n)
    m2 = 0.5 * (m2 + np.swapaxes(m2, 1, 2))
    return M, m1, m2


def _distance_to_triangle_2d(U):
    """Distance from the origin to each triangle ``U : (p, 3, 2)`` (0 inside)."""
    A = U
    E = np.roll(U, -1, axis=1) - A
    ee = np.einsum("pec,pec->pe", E, E)
    s = np.clip(np.einsum("pec,pec->pe", -A, E) / np.where(ee > 0, ee, 1.0), 0.0, 1.0)
    d = np.linalg.norm(A + s[..., None] * E, axis=2).min(axis=1)
    cross = A[..., 0] * E[..., 1] - A[..., 1] * E[..., 0]
    return np.where((cross > 0).all(axis=1), 0.0, d)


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
        the data energy (equality at ``delta = 0``).
    energies : (m,) float64
        Per-point energies ``E_i``.
    faces : (m, k) int64
        Neighbourhood triangles of each point (``-1`` where dropped as negligible).
    responsibilities : (m, k) float64
        Soft attachments ``a_ij`` (rows sum to ``1 - outlier``).
    outlier : (m,) float64
        Outlier responsibility (contaminated kernel; zeros for the Gaussian kernel).
    coverage : (m,) float64
        ``sum_j M_ij``: Gaussian mass inside the neighbourhood (~1 when ``k`` suffices on a
        smooth surface).
    distances : (m,) float64
        Closest-point distances.
    k : int
        Neighbourhood size used.
    n_pairs : int
        Point-triangle pairs carrying rows in the measurement.
    """

    energy: float
    constant: float
    energies: np.ndarray
    faces: np.ndarray
    responsibilities: np.ndarray
    outlier: np.ndarray
    coverage: np.ndarray
    distances: np.ndarray
    k: int
    n_pairs: int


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
        s1 = np.broadcast_to(kernel.sigma1, (m,)).astype(np.float64)
        if sigma is not None and not np.allclose(as_sigma(sigma, m), s1, rtol=1e-12, atol=0):
            raise InputError("sigma: differs from kernel.sigma1; pass sigma=None with a model kernel")
        return s1, kernel
    if sigma is None:
        raise InputError("sigma: required unless kernel is a ContaminatedGaussian")
    s1 = as_sigma(sigma, m)
    if kernel == "gaussian":
        return s1, None
    if kernel == "contaminated":
        return s1, ContaminatedGaussian(s1)
    raise InputError(f"kernel: expected 'gaussian', 'contaminated' or a ContaminatedGaussian, got {kernel!r}")


def _centroid_tree(mesh: TriMesh):
    from scipy.spatial import cKDTree

    return cKDTree(mesh.V[mesh.F].mean(axis=1))


def _neighbourhoods(mesh: TriMesh, att, k: int) -> np.ndarray:
    """``(m, k)`` triangles nearest (by centroid) to each closest point, the closest one included."""
    _, idx = _centroid_tree(mesh).query(att.points, k=k)
    idx = np.asarray(idx, dtype=np.int64).reshape(len(att), k)
    has = (idx == att.face[:, None]).any(axis=1)
    idx[~has, -1] = att.face[~has]
    return idx


def _pair_geometry(mesh: TriMesh, P, s, faces):
    """Per pair (i, j): plane distance h, 2-D triangle in sigma units about the foot, frame data."""
    V, F = mesh.V, mesh.F
    tri = V[F[faces]]  # (m, k, 3, 3)
    a = tri[:, :, 0]
    e1 = tri[:, :, 1] - a
    l1 = np.linalg.norm(e1, axis=-1)
    n = mesh.face_normals[faces]
    ok = (l1 > 0) & (mesh.face_areas[faces] > 0)
    e1 = e1 / np.where(ok, l1, 1.0)[..., None]
    e2 = np.cross(n, e1)
    rel = P[:, None, :] - a
    h = np.einsum("mkc,mkc->mk", rel, n)
    q = np.stack([np.einsum("mkc,mkc->mk", rel, e1), np.einsum("mkc,mkc->mk", rel, e2)], axis=-1)
    ec = tri[:, :, 2] - a
    c2 = np.stack([np.einsum("mkc,mkc->mk", ec, e1), np.einsum("mkc,mkc->mk", ec, e2)], axis=-1)
    P2 = np.zeros(faces.shape + (3, 2))
    P2[..., 1, 0] = l1
    P2[..., 2, :] = c2
    U = (P2 - q[..., None, :]) / s[:, None, None, None]
    return h, U, q, P2, ok


def _soft_attach(mesh, P, s, k, model, areas, moments):
    m = P.shape[0]
    att = mesh.closest_points(P)
    r0 = np.linalg.norm(P - att.points, axis=1)
    faces = _neighbourhoods(mesh, att, k)
    h, U, q, P2, ok = _pair_geometry(mesh, P, s, faces)
    logphi = -0.5 * (h / s[:, None]) ** 2 - np.log(s)[:, None] - _LOG_SQ2PI
    if areas is not None:
        ratio = areas[faces] / np.where(ok, mesh.face_areas[faces], 1.0)
        logphi = logphi + np.log(np.where(ok, ratio, 1.0))
    D = _distance_to_triangle_2d(U.reshape(-1, 3, 2)).reshape(faces.shape)
    # M_ij <= Phi(-D_ij): the triangle lies beyond its supporting line (D = in-plane distance).
    bound = np.where(ok, logphi + np.where(D > 0, log_ndtr(-D), 0.0), -np.inf)
    # Exact value of the most promising triangle per point, then drop what cannot matter.
    best = np.argmax(bound, axis=1)
    rows = np.arange(m)
    Mb = gaussian_triangle_moments(U[rows, best], moments=False)
    with np.errstate(divide="ignore"):
        ref = logphi[rows, best] + np.log(Mb)
    keep = ok & (bound >= np.maximum(ref, bound.max(axis=1) - 2 * PRUNE_LOG)[:, None] - PRUNE_LOG)
    M = np.zeros(faces.shape)
    m1 = np.zeros(faces.shape + (2,))
    m2 = np.zeros(faces.shape + (2, 2))
    if moments:
        Mk, m1k, m2k = gaussian_triangle_moments(U[keep])
        m1[keep], m2[keep] = m1k, m2k
    else:
        Mk = gaussian_triangle_moments(U[keep], moments=False)
    M[keep] = Mk
    with np.errstate(divide="ignore"):
        logI = np.where(keep, logphi + np.log(M), -np.inf)
    from scipy.special import logsumexp

    with np.errstate(divide="ignore"):
        logS = logsumexp(logI, axis=1)
    if model is None:
        logp = logS
        log_out = np.full(m, -np.inf)
    else:
        eps = model.epsilon
        s2 = np.broadcast_to(model.sigma2, (m,))
        with np.errstate(divide="ignore"):
            log_out = np.log(eps) - 0.5 * (r0 / s2) ** 2 - np.log(s2) - _LOG_SQ2PI
            logp = np.logaddexp(np.log1p(-eps) + logS, log_out)
            logI = logI + np.log1p(-eps)
    if not np.isfinite(logp).all():
        bad = int((~np.isfinite(logp)).sum())
        raise InputError(f"points: {bad} points have zero likelihood under the kernel (far beyond the "
                         "surface's edge for a Gaussian kernel); use kernel='contaminated'")
    a = np.exp(logI - logp[:, None])
    a_out = np.exp(log_out - logp)
    return dict(att=att, r0=r0, faces=faces, keep=keep, M=M, m1=m1, m2=m2, q=q, P2=P2, a=a, a_out=a_out,
                energies=-logp, coverage=M.sum(axis=1))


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


def slippery_energy(mesh: TriMesh, points, sigma=None, *, k=8, kernel="gaussian", areas=None) -> float:
    """Discretized eq. (37) summed over the points, at the surface ``mesh``.

    Parameters
    ----------
    mesh : TriMesh
    points : (m, 3) float64
        Data.
    sigma : float or (m,) float64
        Kernel standard deviation (the sensor noise); ``None`` with a model kernel.
    k : int or 'auto'
        Neighbourhood size (triangles per point).
    kernel : {'gaussian', 'contaminated'} or ContaminatedGaussian
        ``p_i``: Gaussian, or eq. (35) (``'contaminated'`` uses ``ContaminatedGaussian(sigma)``).
    areas : (t,) float64, optional
        Fixed parameter-domain areas of the triangles (see the module notes).

    Returns
    -------
    float
        ``sum_i -log( (1-eps) sum_j (a_j/A_j) I_ij + eps phi_1(r_i; sigma2) )``.
    """
    P, s, model, k, areas, _ = _check(mesh, points, sigma, k, kernel, areas)
    if P.shape[0] == 0:
        return 0.0
    return float(_soft_attach(mesh, P, s, k, model, areas, moments=False)["energies"].sum())


def slippery_terms(
    mesh: TriMesh,
    points,
    sigma=None,
    N=None,
    *,
    k=8,
    kernel="gaussian",
    areas=None,
    variance: bool = True,
    prune: float = 1e-12,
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
        Triangles per point (4-16 is typical; see :func:`auto_k`).
    kernel : {'gaussian', 'contaminated'} or ContaminatedGaussian
    areas : (t,) float64, optional
        Fixed parameter-domain triangle areas (exact EM bound while the surface moves).
    variance : bool
        Include the within-triangle spread rows (exact majorizer; 9 instead of 3 rows per pair).
    prune : float
        Pairs with responsibility below this carry no rows (the bound then holds up to
        ``k * prune`` per point).

    Returns
    -------
    Measurement
        Rows, per kept pair ``(i, j)``: 3 springs from ``d_i`` to ``v(ybar_ij)`` and (``variance``)
        6 zero-target rows of the spread, all with stiffness ``a_ij / sigma_i^2``; with a
        contaminated kernel 3 more rows per point (closest-point spring, ``a_out / sigma2^2``).
    SlipperyStats
    """
    P, s, model, k, areas, N = _check(mesh, points, sigma, k, kernel, areas, N)
    prune = as_positive(prune, "prune", allow_zero=True)
    m, n = P.shape[0], mesh.n_vertices
    if m == 0:
        z = np.zeros(0)
        return Measurement.empty(n), SlipperyStats(0.0, 0.0, z, np.zeros((0, k), np.int64), np.zeros((0, k)),
                                                   z, z, z, k, 0)
    st = _soft_attach(mesh, P, s, k, model, areas, moments=True)
    a, keep, faces = st["a"], st["keep"], st["faces"]
    use = keep & (a > prune)
    ii, jj = np.nonzero(use)
    f = faces[ii, jj]
    cols = mesh.F[f]  # (p, 3)
    Mm = st["M"][ii, jj]
    mean2 = st["m1"][ii, jj] / Mm[:, None]
    cov2 = st["m2"][ii, jj] / Mm[:, None, None] - mean2[:, :, None] * mean2[:, None, :]
    si = s[ii]
    # Posterior in the triangle's 2-D frame (metres), then barycentric coordinates.
    y = st["q"][ii, jj] + si[:, None] * mean2
    Cy = (si**2)[:, None, None] * cov2
    P2 = st["P2"][ii, jj]
    bx, cx, cy = P2[:, 1, 0], P2[:, 2, 0], P2[:, 2, 1]
    Ginv = np.zeros((len(f), 2, 2))
    Ginv[:, 0, 0] = 1.0 / bx
    Ginv[:, 0, 1] = -cx / (bx * cy)
    Ginv[:, 1, 1] = 1.0 / cy
    Lmap = np.einsum("kc,pcd->pkd", np.array([[-1.0, -1.0], [1.0, 0.0], [0.0, 1.0]]), Ginv)  # (p, 3, 2)
    beta = np.einsum("pkd,pd->pk", Lmap, y)
    beta[:, 0] += 1.0
    # Spread factor: Cov_beta = L Cy L^T = (L S)(L S)^T with S S^T = Cy.
    lam, Q = np.linalg.eigh(Cy)
    S = Q * np.sqrt(np.clip(lam, 0.0, None))[:, None, :]
    Efac = np.einsum("pkd,pde->pke", Lmap, S)  # (p, 3 vertices, 2)
    w_pair = a[ii, jj] / si**2
    Vc = mesh.V[cols]  # (p, 3, 3)
    Nc = N[cols]
    blocks_vals, blocks_res, blocks_w, blocks_cols = [], [], [], []
    # 3 spring rows per pair: coordinate c of d_i - sum_k beta_k V_k.
    blocks_vals.append(beta[:, None, :] * np.swapaxes(Nc, 1, 2))  # (p, 3 coords, 3 vertices)
    blocks_res.append(P[ii] - np.einsum("pk,pkc->pc", beta, Vc))
    blocks_w.append(np.repeat(w_pair[:, None], 3, axis=1))
    blocks_cols.append(np.repeat(cols[:, None, :], 3, axis=1))
    if variance:
        for e in range(2):
            ek = Efac[:, :, e]  # (p, 3)
            blocks_vals.append(ek[:, None, :] * np.swapaxes(Nc, 1, 2))
            blocks_res.append(-np.einsum("pk,pkc->pc", ek, Vc))
            blocks_w.append(np.repeat(w_pair[:, None], 3, axis=1))
            blocks_cols.append(np.repeat(cols[:, None, :], 3, axis=1))
    vals = np.concatenate(blocks_vals, axis=1)  # (p, R, 3)
    res = np.concatenate(blocks_res, axis=1)  # (p, R)
    wts = np.concatenate(blocks_w, axis=1)
    cc = np.concatenate(blocks_cols, axis=1)
    if model is not None:
        att = st["att"]
        acols = mesh.F[att.face]
        s2 = np.broadcast_to(model.sigma2, (m,))
        ovals = att.bary[:, None, :] * np.swapaxes(N[acols], 1, 2)
        ores = P - att.points
        ow = np.repeat((st["a_out"] / s2**2)[:, None], 3, axis=1)
        ocols = np.repeat(acols[:, None, :], 3, axis=1)
        vals = np.concatenate([vals.reshape(-1, 3), ovals.reshape(-1, 3)])
        res = np.concatenate([res.ravel(), ores.ravel()])
        wts = np.concatenate([wts.ravel(), ow.ravel()])
        cc = np.concatenate([cc.reshape(-1, 3), ocols.reshape(-1, 3)])
    else:
        vals, res, wts, cc = vals.reshape(-1, 3), res.ravel(), wts.ravel(), cc.reshape(-1, 3)
    nrows = res.shape[0]
    H = sp.csr_matrix((vals.ravel(), (np.repeat(np.arange(nrows), 3), cc.ravel())), shape=(nrows, n))
    meas = Measurement(H, wts, res)
    E = float(st["energies"].sum())
    out_faces = np.where(keep, faces, -1)
    stats = SlipperyStats(E, E - meas.energy(), st["energies"], out_faces, np.where(keep, a, 0.0), st["a_out"],
                          st["coverage"], st["r0"], k, int(len(f)))
    return meas, stats
