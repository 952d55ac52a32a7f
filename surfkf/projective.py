"""Projective data association of a depth image with a surface (the depth-fusion shortcut).

Attaching each of a frame's points to its closest surface point (:meth:`surfkf.surface.TriMesh.
closest_points`) costs a spatial search per *pixel*.  A depth image is already organized by
the sensor's rays, so the search can be run the other way round, as TSDF and KinectFusion-style
fusion do: *project the surface into the image*.  Each surface sample ``s`` (fixed barycentric
points on every triangle) lands at a pixel position ``(u, v)``; the depth measured there gives
the measured point ``p`` on (nearly) the same ray, and the pair gives one point-to-plane row of
:func:`surfkf.measurements.point_to_plane_terms` in the normal offsets ``u`` of the filter:

    r = n . (p - s),      H_ik = b_ik (n . N_k)                      (eqs. 30-31)

with ``n`` the unit normal of the sample's triangle, ``b`` its barycentric weights and ``N`` the
fixed offset directions.  The work is proportional to the surface's samples, not to the pixels.

Visibility: a sample gets a row only if it lies in front of the sensor, inside the image, on a
triangle facing the sensor (``n . ray < -min_cos``), the pixel has a return, and the measured
point lies within ``gate`` of the sample (occluders, background and gross outliers beyond the
gate are dropped; the contaminated-Gaussian weights of the filter handle the rest).

Sub-pixel lookup (``bilinear=True``): the depth is interpolated bilinearly at ``(u, v)`` when
the four neighbouring returns exist and agree within ``gate``; then ``p`` lies exactly on the
ray through ``s`` (``p = s_c * D / z_s`` in sensor coordinates).  Otherwise the nearest pixel's
return is used (its own ray, at most half a pixel off).

Each row stands for ``pixels`` returns: the sample's share of its triangle's projected area,
``area fx fy |n . X| / z^3 / k`` (``k`` samples per triangle, ``X`` in the
sensor frame).  The filter scales the row weights
by it so that a frame carries the information of its pixels, as the subsampled point path does.

References
----------
Szeliski & Terzopoulos, eqs. (10), (30)-(31) (linearized measurements), Appendix B (the
point-to-plane limit of slippery springs).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from .errors import InputError
from .measurements import Measurement
from .surface import TriMesh
from .validate import as_pose, as_positive

__all__ = ["DepthAssociation", "face_sample_pattern", "project_points", "lookup_depth", "projective_association",
           "as_depth_image"]

#: Default samples per triangle (m^2 for an m-fold subdivision of each triangle).
SAMPLES_PER_FACE = 4
#: Triangles seen more grazingly than this cosine get no rows (their depth is unreliable).
MIN_COS = 0.05


@dataclass(frozen=True)
class DepthAssociation:
    """Rows of a projective association (one per associated surface sample).

    Attributes
    ----------
    measurement : Measurement
        ``(H, Rinv, r)`` in the normal offsets: ``H : (m, n)`` csr, ``Rinv = 1 / sigma^2 : (m,)``,
        ``r = n . (p - s) : (m,)``.
    face : (m,) int64
        Triangle of each sample.
    bary : (m, 3) float64
        Barycentric coordinates of each sample in its triangle (``None`` on the fuser's
        internal path, which does not need them, nor ``samples`` and ``points``).
    samples : (m, 3) float64
        Sample positions ``s`` on the surface (world frame; ``None`` on the fuser's path).
    points : (m, 3) float64
        Measured points ``p`` (world frame; ``None`` on the fuser's path).
    sigma : (m,) float64
        Range noise of each row.
    pixels : (m,) float64
        Returns each row stands for (projected area of its share of the triangle, in pixels).
    n_candidates : int
        Samples that were in front of the sensor, inside the image and facing it (before the
        depth lookup and the gate).
    """

    measurement: Measurement
    face: np.ndarray
    bary: np.ndarray | None
    samples: np.ndarray | None
    points: np.ndarray | None
    sigma: np.ndarray
    pixels: np.ndarray
    n_candidates: int

    @property
    def m(self) -> int:
        return int(self.face.shape[0])


def face_sample_pattern(samples_per_face: int) -> np.ndarray:
    """Barycentric sample points of a triangle: the centroids of its ``m``-fold subdivision.

    Parameters
    ----------
    samples_per_face : int
        ``m^2`` for ``m = 1, 2, 3, ...`` (1, 4, 9, 16, ...).

    Returns
    -------
    (m^2, 3) float64
        Rows sum to 1; the samples tile the triangle with equal areas, so each stands for
        ``1 / m^2`` of it.
    """
    k = int(samples_per_face)
    m = int(round(np.sqrt(k)))
    if k < 1 or m * m != k:
        raise InputError(f"samples_per_face: expected a square number (1, 4, 9, ...), got {samples_per_face!r}")
    rows = []
    for i in range(m):
        for j in range(m - i):
            rows.append(((i + 1 / 3) / m, (j + 1 / 3) / m, (m - 1 - i - j + 1 / 3) / m))  # upward sub-triangles
    for i in range(m - 1):
        for j in range(m - 1 - i):
            rows.append(((i + 2 / 3) / m, (j + 2 / 3) / m, (m - 2 - i - j + 2 / 3) / m))  # downward ones
    return np.array(rows)


def _check_intrinsics(intrinsics):
    for k in ("width", "height", "fx", "fy", "cx", "cy"):
        if not hasattr(intrinsics, k):
            raise InputError(f"intrinsics: expected an Intrinsics (width, height, fx, fy, cx, cy), "
                             f"got {type(intrinsics).__name__}")
    return intrinsics


def as_depth_image(depth, intrinsics) -> np.ndarray:
    """A depth image as a ``(height, width) float64`` array of finite non-negative metres."""
    K = _check_intrinsics(intrinsics)
    D = np.asarray(depth, dtype=np.float64)
    if D.shape != (K.height, K.width):
        raise InputError(f"depth: expected shape {(K.height, K.width)} (height, width), got {D.shape}")
    if not np.isfinite(D).all() or (D < 0).any():
        raise InputError("depth: expected finite non-negative metres (0 = no return)")
    return D


def project_points(X, intrinsics, pose) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pinhole projection of world points (sensor looks along +z, x right, y down).

    Parameters
    ----------
    X : (m, 3) float64
        World points.
    intrinsics : Intrinsics
    pose : (4, 4) float64
        Sensor-to-world transform.

    Returns
    -------
    uv : (m, 2) float64
        Pixel coordinates ``(fx x / z + cx, fy y / z + cy)`` (pixel centres at integers); NaN for
        ``z <= 0``.
    z : (m,) float64
        Depth along the sensor's +z.
    Xs : (m, 3) float64
        The points in the sensor frame.
    """
    K = _check_intrinsics(intrinsics)
    T = as_pose(pose)
    u, v, Xs, _ = _project(np.asarray(X, dtype=np.float64).T, K, T)
    uv = np.column_stack([u, v])
    uv[Xs[2] <= 0] = np.nan
    return uv, Xs[2].copy(), np.ascontiguousarray(Xs.T)


def _project(X, K, T):
    """:func:`project_points` of ``X : (3, m)`` world points: ``(u, v, Xs : (3, m), 1 / z)``.

    Any values where ``z <= 0`` (the caller masks them).
    """
    Xs = T[:3, :3].T @ (X - T[:3, 3, None])  # sensor frame
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / Xs[2]
        return K.fx * Xs[0] * inv + K.cx, K.fy * Xs[1] * inv + K.cy, Xs, inv


def lookup_depth(depth, uv, *, bilinear: bool = True, max_jump: float = np.inf):
    """Measured depth at sub-pixel positions.

    Parameters
    ----------
    depth : (h, w) float64
        Metres, 0 = no return.
    uv : (m, 2) float64
        Positions inside the image (``-0.5 <= u < w - 0.5``, same for ``v``).
    bilinear : bool
        Interpolate where the four neighbouring returns exist and differ by at most
        ``max_jump`` (a depth edge or an outlier among them falls back to the nearest pixel).
    max_jump : float
        Metres.

    Returns
    -------
    d : (m,) float64
        Depth (0 = no return).
    exact : (m,) bool
        ``True`` where ``d`` was interpolated at ``uv`` itself (the point ``d * ray(uv)`` lies on
        the ray through ``uv``); ``False`` where it is the nearest pixel's return.
    nearest : (m, 2) int64
        The nearest pixel ``(u, v)``.
    """
    uv = np.asarray(uv, dtype=np.float64)
    d, exact, ui, vi = _lookup(np.asarray(depth, dtype=np.float64), uv[:, 0], uv[:, 1], bilinear, max_jump)
    return d, exact, np.column_stack([ui, vi])


def _lookup(depth, u, v, bilinear: bool, max_jump: float):
    """:func:`lookup_depth` on separate coordinate arrays: ``(d, exact, ui, vi)``."""
    h, w = depth.shape
    ui = np.rint(u).astype(np.int64)
    vi = np.rint(v).astype(np.int64)
    np.clip(ui, 0, w - 1, out=ui)
    np.clip(vi, 0, h - 1, out=vi)
    flat = depth.ravel()
    d = flat[vi * w + ui]
    if not (bilinear and d.size):
        return d, np.zeros(d.shape, dtype=bool), ui, vi
    u0 = np.floor(u).astype(np.int64)
    v0 = np.floor(v).astype(np.int64)
    np.clip(u0, 0, w - 2, out=u0)
    np.clip(v0, 0, h - 2, out=v0)
    fu = np.clip(u - u0, 0.0, 1.0)
    fv = np.clip(v - v0, 0.0, 1.0)
    i00 = v0 * w + u0
    d00, d01, d10, d11 = flat[i00], flat[i00 + 1], flat[i00 + w], flat[i00 + w + 1]
    lo = np.minimum(np.minimum(d00, d01), np.minimum(d10, d11))
    hi = np.maximum(np.maximum(d00, d01), np.maximum(d10, d11))
    ok = (lo > 0) & (hi - lo <= max_jump)
    top = d00 + fu * (d01 - d00)
    di = top + fv * (d10 + fu * (d11 - d10) - top)
    return np.where(ok, di, d), ok, ui, vi


def projective_association(mesh: TriMesh, depth, intrinsics, pose, sigma, *, gate: float, N=None,
                           samples_per_face: int = SAMPLES_PER_FACE, bilinear: bool = True,
                           min_cos: float = MIN_COS) -> DepthAssociation:
    """Point-to-plane rows of a depth image on a surface by projecting the surface into it.

    Parameters
    ----------
    mesh : TriMesh
        Current surface (outward-oriented triangles: back faces are culled).
    depth : (height, width) float64
        Metric depth along the sensor's +z, 0 = no return.
    intrinsics : Intrinsics
        ``width, height, fx, fy, cx, cy`` (pixels).
    pose : (4, 4) float64
        Sensor-to-world transform.
    sigma : float or (height, width) float64
        Range noise (metres) of the returns; an image is read at the nearest pixel.
    gate : float
        Largest distance ``|p - s|`` (metres) of an associated pair.
    N : (n, 3) float64, optional
        Offset directions of the state (default the mesh's vertex normals).
    samples_per_face : int
        Square number of samples per triangle (:func:`face_sample_pattern`).
    bilinear : bool
        Sub-pixel depth lookup (:func:`lookup_depth`).
    min_cos : float
        Triangles with ``n . (-ray) <= min_cos`` (facing away or grazing) get no rows.

    Returns
    -------
    DepthAssociation
        ``m`` rows (``m = 0``: nothing associated).

    Notes
    -----
    Cost: ``O(F k)`` for ``F`` triangles and ``k`` samples each, plus the rows; independent of
    the image size.  A sample that projects to a pixel showing another part of the surface in
    front of it (self-occlusion) is rejected by the gate or down-weighted by the robust model.
    """
    D = as_depth_image(depth, intrinsics)
    T = as_pose(pose)
    gate = as_positive(gate, "gate")
    min_cos = as_positive(min_cos, "min_cos", allow_zero=True)
    sigma = depth_noise(sigma, D)
    pattern = face_sample_pattern(samples_per_face)
    n = mesh.n_vertices
    Nd = mesh.vertex_normals if N is None else np.asarray(N, dtype=np.float64)
    if Nd.shape != (n, 3):
        raise InputError(f"N: expected shape ({n}, 3), got {Nd.shape}")
    return _associate(mesh.V, mesh.F, Nd, D, intrinsics, T, sigma, gate, pattern, bilinear, min_cos)


def depth_noise(sigma, depth):
    """``sigma`` of :func:`projective_association` validated: a positive float or a finite image."""
    if np.ndim(sigma) == 0:
        return as_positive(sigma, "sigma")
    sig_img = np.asarray(sigma, dtype=np.float64)
    if sig_img.shape != depth.shape or not np.isfinite(sig_img).all():
        raise InputError(f"sigma: expected a positive number or a finite {depth.shape} image, got shape {sig_img.shape}")
    return sig_img


def _associate(V, F, Nd, D, K, T, sigma, gate, pattern, bilinear, min_cos, points=True) -> DepthAssociation:
    """:func:`projective_association` on validated inputs (``sigma`` a float or an image).

    ``points=False`` (the fuser's path) leaves ``bary``, ``samples`` and ``points`` out (``None``).

    The loop is compiled (:func:`surfkf.association_kernel.associate_rows`), imported here so
    that work without depth images does not load it.
    """
    from .association_kernel import associate_rows

    def ro(a, dtype=np.float64):  # read-only contiguous views: one compiled signature for every caller
        a = np.ascontiguousarray(a, dtype=dtype).view()
        a.flags.writeable = False
        return a

    n = V.shape[0]
    if n >= 2**31:
        raise InputError(f"V: {n} vertices is more than the association's 32-bit column indices hold")
    sig_img = ro(sigma) if np.ndim(sigma) else ro(np.zeros((0, 0)))
    n_cand, face, sample, S, P, sig, pixels, r, hv, cols = associate_rows(
        ro(V), ro(F, np.int64), ro(Nd), ro(D), float(K.fx), float(K.fy), float(K.cx), float(K.cy), ro(T[:3, :3]),
        ro(T[:3, 3]), sig_img, 1.0 if sig_img.size else float(sigma), float(gate), ro(pattern), bool(bilinear),
        float(min_cos), bool(points))
    if (sig <= 0).any():
        raise InputError("sigma: the noise image must be positive wherever there is a return")
    m = face.size
    # int32 indices where they fit: what scipy keeps anyway (no scan and copy inside csr_matrix)
    idx = np.int32 if 3 * m < 2**31 else np.int64
    H = sp.csr_matrix((hv.ravel(), cols.ravel().astype(idx, copy=False), np.arange(0, 3 * m + 1, 3, dtype=idx)),
                      shape=(m, n))
    if not points:
        return DepthAssociation(Measurement(H, 1.0 / sig**2, r), face, None, None, None, sig, pixels, int(n_cand))
    return DepthAssociation(Measurement(H, 1.0 / sig**2, r), face, pattern[sample], S, P, sig, pixels, int(n_cand))
