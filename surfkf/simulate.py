"""A virtual range scanner: pinhole depth cameras ray-cast against triangle meshes.

Conventions
-----------
* Pinhole camera looking along its +z axis, x to the right of the image, y down (OpenCV).  Pixel
  ``(u, v)`` (column, row) has its centre at integer coordinates; its ray in the sensor frame is
  ``d = ((u - cx) / fx, (v - cy) / fy, 1)``, so a hit at ray parameter ``t`` has depth ``z = t``.
* ``pose`` is the 4x4 sensor-to-world transform: ``X_world = R @ X_sensor + p``.
* Depth images are ``(height, width) float64`` metres along +z, ``0`` where there is no return.
* Noise is *range* noise: a return moves along its own ray, its distance from the sensor centre
  perturbed by ``N(0, sigma_i**2)``.  ``sigma`` always means that along-ray standard deviation in
  metres; the error across the ray is zero.

The ray casting runs on ``open3d.t.geometry.RaycastingScene`` (float32), then every hit distance is
recomputed in float64 against the plane of the triangle Embree reported, so noiseless returns lie
exactly on that triangle's plane (a plane at 0.7 m renders as 0.7 exactly) and within ~1e-10 m of
the mesh where float32 picked a neighbour right at an edge.

Files written by :func:`write_sequence` follow the manifest of ``surfkf fuse``::

    {"frames": [{"points": "scan_000.npy", "pose": [[...4x4...]], "time": 0.0, "sigma": 0.001}, ...],
     "sensor": {"sigma": 0.001}}

or, for depth images, frames ``{"depth": "depth_000.png", "intrinsics": {...}, "depth_scale": 10000.0,
"pose": ..., "time": ..., "sigma": ...}`` (16-bit PNG, ``depth_scale`` units per metre).
"""

from __future__ import annotations

import io
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .io.depth import Intrinsics as _Intrinsics
from .errors import InputError
from .shapes import TravellingBump, bump_sequence
from .validate import as_faces, as_points, as_pose, as_positive, as_rng, as_vertices

__all__ = [
    "Intrinsics",
    "Camera",
    "look_at",
    "ring_of_cameras",
    "render_depth",
    "DepthScan",
    "PointScan",
    "scan_depth",
    "scan_points",
    "backproject_depth",
    "depth_scan_to_points",
    "Frame",
    "Sequence",
    "static_sequence",
    "deforming_sequence",
    "write_sequence",
    "write_ground_truth",
    "write_ply",
]

SIGMA_MODELS = ("constant", "range", "incidence", "range_incidence")
OUTLIER_MODES = ("ray", "box")


# --------------------------------------------------------------------------------------------
# cameras


class Intrinsics(_Intrinsics):
    """Pinhole intrinsics (the manifest's :class:`surfkf.io.Intrinsics`) plus simulation helpers."""

    @classmethod
    def from_fov(cls, width: int, height: int, fov_x_deg: float) -> "Intrinsics":
        """Square pixels, horizontal field of view ``fov_x_deg``, principal point at the image centre."""
        fov = as_positive(fov_x_deg, "fov_x_deg")
        if fov >= 180:
            raise InputError(f"fov_x_deg: expected < 180, got {fov}")
        f = (width / 2.0) / np.tan(np.radians(fov) / 2.0)
        return cls(int(width), int(height), float(f), float(f), (width - 1) / 2.0, (height - 1) / 2.0)

    @property
    def K(self) -> np.ndarray:
        """Calibration matrix ``(3, 3) float64``."""
        return self.matrix()

    def pixel_rays(self) -> np.ndarray:
        """Sensor-frame ray of every pixel, ``(height * width, 3) float64`` with z = 1, row-major."""
        v, u = np.mgrid[0 : self.height, 0 : self.width]
        return np.column_stack([((u - self.cx) / self.fx).ravel(), ((v - self.cy) / self.fy).ravel(),
                                np.ones(u.size)])


@dataclass(frozen=True, eq=False)
class Camera:
    """A posed pinhole sensor: ``intrinsics`` and the sensor-to-world ``pose : (4, 4) float64``."""

    intrinsics: Intrinsics
    pose: np.ndarray

    def __post_init__(self):
        if not isinstance(self.intrinsics, Intrinsics):
            raise InputError(f"intrinsics: expected Intrinsics, got {type(self.intrinsics).__name__}")
        T = as_pose(self.pose)
        T.flags.writeable = False
        object.__setattr__(self, "pose", T)

    @property
    def center(self) -> np.ndarray:
        """Optical centre in world coordinates, ``(3,) float64``."""
        return self.pose[:3, 3].copy()

    def world_to_sensor(self, X) -> np.ndarray:
        """World points ``(n, 3)`` in the sensor frame."""
        X = as_points(X)
        return (X - self.pose[:3, 3]) @ self.pose[:3, :3]

    def sensor_to_world(self, X) -> np.ndarray:
        """Sensor-frame points ``(n, 3)`` in world coordinates."""
        X = as_points(X)
        return X @ self.pose[:3, :3].T + self.pose[:3, 3]

    def project(self, X) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates ``uv : (n, 2) float64`` and depth ``z : (n,) float64`` of world points."""
        Xs = self.world_to_sensor(X)
        z = Xs[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = np.column_stack([self.intrinsics.fx * Xs[:, 0] / z + self.intrinsics.cx,
                                  self.intrinsics.fy * Xs[:, 1] / z + self.intrinsics.cy])
        return uv, z

    def rays(self) -> tuple[np.ndarray, np.ndarray]:
        """World-frame rays of all pixels: ``origin : (3,)`` and ``directions : (h * w, 3)``.

        The directions are the rotated sensor rays with z = 1 (not normalised), so the ray
        parameter of a hit is its depth.
        """
        return self.center, self.intrinsics.pixel_rays() @ self.pose[:3, :3].T


def _as_vec3(x, name: str) -> np.ndarray:
    a = np.array(x, dtype=np.float64, copy=True)
    if a.ndim == 0:
        a = np.full(3, float(a))
    return as_points(a.reshape(1, -1), name)[0]


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Sensor-to-world pose of a camera at ``eye`` looking at ``target``.

    The sensor z axis points from ``eye`` to ``target``, x is ``z x up`` (image right) and y is
    ``z x x`` (image down), so ``up`` appears towards the top of the image.  If ``up`` is parallel to
    the viewing direction, the world axis least aligned with it is used instead.

    Parameters
    ----------
    eye, target : (3,) array_like
        Camera centre and the point that projects to the principal point ``(cx, cy)``.
    up : (3,) array_like
        World direction that should appear upwards in the image.

    Returns
    -------
    pose : (4, 4) float64
        Sensor-to-world transform.
    """
    e, t, u = _as_vec3(eye, "eye"), _as_vec3(target, "target"), _as_vec3(up, "up")
    z = t - e
    nz = np.linalg.norm(z)
    if nz == 0:
        raise InputError("look_at: eye and target coincide")
    z /= nz
    if np.linalg.norm(u) == 0:
        raise InputError("look_at: up is the zero vector")
    x = np.cross(z, u)
    if np.linalg.norm(x) < 1e-9 * np.linalg.norm(u):
        x = np.cross(z, np.eye(3)[np.argmin(np.abs(z))])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, e
    return T


def ring_of_cameras(n: int, radius: float, center=0.0, elevations_deg=(0.0,), *, up=(0.0, 0.0, 1.0),
                    azimuth0_deg: float = 0.0) -> np.ndarray:
    """Poses of ``n`` cameras around ``center``, all looking at it, for all-round coverage.

    View ``k`` sits at azimuth ``azimuth0_deg + 360 k / n`` about ``up`` and elevation
    ``elevations_deg[k % len(elevations_deg)]`` above the plane normal to ``up``, at distance
    ``radius``; alternating elevations give staggered rings that also see the poles' caps.

    Returns
    -------
    poses : (n, 4, 4) float64
        Sensor-to-world transforms (see :func:`look_at`).
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise InputError(f"n: expected a positive int, got {n!r}")
    r = as_positive(radius, "radius")
    c = _as_vec3(center, "center")
    el = np.atleast_1d(np.array(elevations_deg, dtype=np.float64))
    if el.ndim != 1 or el.size == 0 or not np.isfinite(el).all() or (np.abs(el) > 90).any():
        raise InputError(f"elevations_deg: expected finite angles in [-90, 90], got {elevations_deg!r}")
    w = _as_vec3(up, "up")
    w /= np.linalg.norm(w)
    a = np.cross(w, np.eye(3)[np.argmin(np.abs(w))])
    a /= np.linalg.norm(a)
    b = np.cross(w, a)
    poses = np.empty((int(n), 4, 4))
    for k in range(int(n)):
        az = np.radians(azimuth0_deg + 360.0 * k / n)
        e = np.radians(el[k % el.size])
        d = np.cos(e) * (np.cos(az) * a + np.sin(az) * b) + np.sin(e) * w
        poses[k] = look_at(c + r * d, c, w)
    return poses


# --------------------------------------------------------------------------------------------
# ray casting


class _Scene:
    """Object mesh (label 0) and occluders (labels 1..) in one float32 Embree scene, float64 copies."""

    def __init__(self, meshes):
        import open3d as o3d

        Vs, Fs, labels, off = [], [], [], 0
        for i, (V, F) in enumerate(meshes):
            name = "V" if i == 0 else f"occluders[{i - 1}] V"
            V = as_vertices(V, name)
            F = as_faces(F, V.shape[0], name.replace("V", "F"))
            Vs.append(V)
            Fs.append(F + off)
            labels.append(np.full(F.shape[0], i, dtype=np.int64))
            off += V.shape[0]
        self.V, self.F, self.label = np.concatenate(Vs), np.concatenate(Fs), np.concatenate(labels)
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(self.V.astype(np.float32)),
                                 o3d.core.Tensor(self.F.astype(np.uint32)))

    def cast(self, origin: np.ndarray, D: np.ndarray):
        """First hits of rays ``origin + t D``: ``hit (k,) bool``, ``t (k,) float64``, ``face (k,) int64``."""
        import open3d as o3d

        rays = np.empty((D.shape[0], 6), dtype=np.float32)
        rays[:, :3], rays[:, 3:] = origin, D
        ans = self.scene.cast_rays(o3d.core.Tensor(rays))
        prim = ans["primitive_ids"].numpy().astype(np.int64)
        t32 = ans["t_hit"].numpy().astype(np.float64)
        hit = (prim != int(self.scene.INVALID_ID)) & np.isfinite(t32)
        face = np.where(hit, prim, -1)
        t = np.zeros(D.shape[0])
        f = face[hit]
        a = self.V[self.F[f, 0]]
        n = np.cross(self.V[self.F[f, 1]] - a, self.V[self.F[f, 2]] - a)
        den = np.einsum("ij,ij->i", n, D[hit])
        num = np.einsum("ij,ij->i", n, a - origin)
        # Refine in float64 against the reported triangle's plane; keep Embree's value at grazing rays.
        ok = np.abs(den) > 1e-12 * np.linalg.norm(n, axis=1) * np.linalg.norm(D[hit], axis=1)
        t_hit = np.where(ok, num / np.where(ok, den, 1.0), t32[hit])
        t[hit] = t_hit
        return hit, t, face

    def face_normals(self, face: np.ndarray) -> np.ndarray:
        a = self.V[self.F[face, 0]]
        n = np.cross(self.V[self.F[face, 1]] - a, self.V[self.F[face, 2]] - a)
        return n / np.linalg.norm(n, axis=1, keepdims=True)


def _as_camera(camera) -> Camera:
    if not isinstance(camera, Camera):
        raise InputError(f"camera: expected surfkf.simulate.Camera, got {type(camera).__name__}")
    return camera


def render_depth(V, F, camera: Camera) -> np.ndarray:
    """Noiseless depth image of the mesh ``(V, F)`` seen by ``camera``.

    Parameters
    ----------
    V : (n, 3) array_like
        Vertices (world frame, metres).
    F : (m, 3) array_like
        Triangles; both sides are visible.
    camera : Camera
        Sensor.

    Returns
    -------
    depth : (height, width) float64
        Depth along the sensor +z axis in metres, exactly the hit triangle's plane depth (float64);
        0 where the ray misses.
    """
    camera = _as_camera(camera)
    scene = _Scene([(V, F)])
    o, D = camera.rays()
    hit, t, _ = scene.cast(o, D)
    K = camera.intrinsics
    return np.where(hit, t, 0.0).reshape(K.height, K.width)


# --------------------------------------------------------------------------------------------
# noisy scans


@dataclass(frozen=True, eq=False)
class DepthScan:
    """One simulated depth frame.

    Attributes
    ----------
    camera : Camera
    depth : (h, w) float64
        Measured depth in metres, 0 = no return.
    sigma : (h, w) float64
        Along-ray standard deviation used for each return (0 where there is none).
    outlier : (h, w) bool
        Returns that are outliers rather than noisy surface points.
    true_depth : (h, w) float64
        Noiseless depth of the first surface hit (object or occluder), before dropout; 0 = miss.
    hit_object : (h, w) bool
        The first surface hit is the object (not an occluder).
    nominal_sigma : float
        The ``sigma`` argument (the along-ray std of the constant model, or at the reference).
    sigma_model : str
    """

    camera: Camera
    depth: np.ndarray
    sigma: np.ndarray
    outlier: np.ndarray
    true_depth: np.ndarray
    hit_object: np.ndarray
    nominal_sigma: float
    sigma_model: str = "constant"


@dataclass(frozen=True, eq=False)
class PointScan:
    """The returns of a :class:`DepthScan` as points.

    Attributes
    ----------
    camera : Camera
    points : (n, 3) float64
        Sensor-frame points (what the manifest stores).
    points_world : (n, 3) float64
        The same points in world coordinates (``camera.pose`` applied).
    sigma : (n,) float64
        Along-ray standard deviation of each point.
    outlier : (n,) bool
    pixels : (n, 2) int64
        ``(u, v)`` pixel of each point.
    hit_object : (n,) bool
        The pixel's first surface hit is the object.
    nominal_sigma : float
    sigma_model : str
    """

    camera: Camera
    points: np.ndarray
    points_world: np.ndarray
    sigma: np.ndarray
    outlier: np.ndarray
    pixels: np.ndarray
    hit_object: np.ndarray
    nominal_sigma: float
    sigma_model: str = "constant"


def _fraction(x, name: str, *, upper_open: bool) -> float:
    v = as_positive(x, name, allow_zero=True)
    if v > 1 or (upper_open and v == 1):
        raise InputError(f"{name}: expected a fraction in [0, 1{')' if upper_open else ']'}, got {v}")
    return v


def _range_sigma(sigma, model, rng_m, cos, reference_range, min_cos):
    s = np.full(rng_m.shape, sigma)
    if model in ("range", "range_incidence"):
        s = s * (rng_m / reference_range) ** 2
    if model in ("incidence", "range_incidence"):
        s = s / np.maximum(cos, min_cos)
    return s


def scan_depth(V, F, camera: Camera, *, sigma: float = 0.001, sigma_model: str = "constant",
               reference_range: float = 1.0, min_cos: float = 0.1, outlier_fraction: float = 0.0,
               outlier_mode: str = "ray", outlier_depth_range=None, outlier_box=None,
               dropout: float = 0.0, occluders=(), occluder_returns: bool = False,
               rng=None) -> DepthScan:
    """Simulate one noisy depth frame of the mesh ``(V, F)``.

    Parameters
    ----------
    V : (n, 3) array_like
        Object vertices, world frame, metres.
    F : (m, 3) array_like
        Object triangles.
    camera : Camera
        Sensor.
    sigma : float
        Along-ray noise standard deviation in metres (``>= 0``): the value everywhere for
        ``sigma_model='constant'``, the value at ``reference_range`` and normal incidence otherwise.
    sigma_model : {'constant', 'range', 'incidence', 'range_incidence'}
        ``sigma_i = sigma * (r_i / reference_range)**2`` for 'range' (r = distance from the optical
        centre), ``sigma / max(cos(theta_i), min_cos)`` for 'incidence' (theta = angle between ray
        and surface normal), and their product for 'range_incidence'.
    reference_range : float
        Range in metres at which the 'range' model has std ``sigma``.
    min_cos : float
        Lower clip of ``cos(theta)``, so grazing returns get at most ``sigma / min_cos``.
    outlier_fraction : float
        Expected fraction of returns that are gross outliers, in ``[0, 1)``.
    outlier_mode : {'ray', 'box'}
        'ray': a return (chosen with probability ``outlier_fraction``) is replaced by a depth drawn
        uniformly in ``outlier_depth_range`` along the same ray.  'box': ``Binomial(n_returns,
        outlier_fraction)`` points are drawn uniformly in ``outlier_box`` and written into the pixel
        they project to (replacing that pixel's return or creating one), so the returned point is
        the box point moved laterally by less than one pixel.
    outlier_depth_range : (2,) array_like, optional
        ``(near, far)`` depths for 'ray' outliers; default ``(0.5 * min, 1.5 * max)`` of this frame's
        noiseless return depths.
    outlier_box : (2, 3) array_like, optional
        ``(lower, upper)`` corners for 'box' outliers; default the object's bounding box grown by
        10 % of its diagonal on every side.
    dropout : float
        Probability that a surface return is missing, in ``[0, 1]``.
    occluders : sequence of (V, F)
        Extra meshes in the scene that block rays.
    occluder_returns : bool
        Whether occluder hits produce (noisy) returns; by default they only block.
    rng : numpy.random.Generator, int or None
        Randomness for dropout, noise and outliers.

    Returns
    -------
    DepthScan
    """
    camera = _as_camera(camera)
    sigma = as_positive(sigma, "sigma", allow_zero=True)
    if sigma_model not in SIGMA_MODELS:
        raise InputError(f"sigma_model: expected one of {SIGMA_MODELS}, got {sigma_model!r}")
    if outlier_mode not in OUTLIER_MODES:
        raise InputError(f"outlier_mode: expected one of {OUTLIER_MODES}, got {outlier_mode!r}")
    reference_range = as_positive(reference_range, "reference_range")
    min_cos = as_positive(min_cos, "min_cos")
    if min_cos > 1:
        raise InputError(f"min_cos: expected a value in (0, 1], got {min_cos}")
    f_out = _fraction(outlier_fraction, "outlier_fraction", upper_open=True)
    f_drop = _fraction(dropout, "dropout", upper_open=False)
    occ = []
    for i, m in enumerate(occluders):
        if len(m) != 2 or np.ndim(m[0]) != 2:
            raise InputError(f"occluders[{i}]: expected a (V, F) pair; pass a list of pairs, e.g. [(V, F)]")
        occ.append((m[0], m[1]))
    rng = as_rng(rng)

    scene = _Scene([(V, F)] + occ)
    Vobj = scene.V[scene.F[scene.label == 0]].reshape(-1, 3)
    K = camera.intrinsics
    N = K.width * K.height
    o, D = camera.rays()
    hit, t, face = scene.cast(o, D)
    label = np.where(hit, scene.label[np.maximum(face, 0)], -1)
    hit_object = label == 0
    returns = hit_object | (hit & bool(occluder_returns))
    if f_drop > 0:
        returns &= rng.random(N) >= f_drop

    dn = np.linalg.norm(D, axis=1)
    cos = np.ones(N)
    if hit.any():
        cos[hit] = np.abs(np.einsum("ij,ij->i", scene.face_normals(face[hit]), D[hit])) / dn[hit]
    sig = np.where(returns, _range_sigma(sigma, sigma_model, t * dn, cos, reference_range, min_cos), 0.0)
    e = rng.standard_normal(N) * sig
    # Range r = t |D| becomes r + e, so the depth (= ray parameter) becomes t + e / |D|.
    depth = np.where(returns, np.maximum(t + e / dn, 1e-9), 0.0)
    outlier = np.zeros(N, dtype=bool)

    if f_out > 0 and returns.any():
        if outlier_mode == "ray":
            if outlier_depth_range is None:
                lo, hi = 0.5 * t[returns].min(), 1.5 * t[returns].max()
            else:
                lo, hi = np.array(outlier_depth_range, dtype=np.float64).reshape(2)
                if not (np.isfinite([lo, hi]).all() and 0 < lo < hi):
                    raise InputError(f"outlier_depth_range: expected 0 < near < far, got {outlier_depth_range!r}")
            sel = returns & (rng.random(N) < f_out)
            depth[sel] = rng.uniform(lo, hi, int(sel.sum()))
            outlier[sel] = True
        else:
            if outlier_box is None:
                lo3, hi3 = Vobj.min(axis=0), Vobj.max(axis=0)
                g = 0.1 * np.linalg.norm(hi3 - lo3)
                lo3, hi3 = lo3 - g, hi3 + g
            else:
                box = as_points(outlier_box, "outlier_box")
                if box.shape != (2, 3) or not (box[1] > box[0]).all():
                    raise InputError("outlier_box: expected [[xmin, ymin, zmin], [xmax, ymax, zmax]] with min < max")
                lo3, hi3 = box
            k = int(rng.binomial(int(returns.sum()), f_out))
            pix, z = _box_outliers(camera, lo3, hi3, k, rng)
            depth[pix] = z
            returns[pix] = True
            outlier[pix] = True
        # Outliers get the sigma model at their own range (normal incidence): what a sensor reports.
        sig[outlier] = _range_sigma(sigma, sigma_model, depth[outlier] * dn[outlier], np.ones(int(outlier.sum())),
                                    reference_range, min_cos)

    shape = (K.height, K.width)
    return DepthScan(
        camera=camera,
        depth=depth.reshape(shape),
        sigma=sig.reshape(shape),
        outlier=outlier.reshape(shape),
        true_depth=np.where(hit, t, 0.0).reshape(shape),
        hit_object=hit_object.reshape(shape),
        nominal_sigma=sigma,
        sigma_model=sigma_model,
    )


def _box_outliers(camera: Camera, lo, hi, k: int, rng) -> tuple[np.ndarray, np.ndarray]:
    """``k`` uniform box points that are in front of the camera and inside its image."""
    K = camera.intrinsics
    pix, zs, need = [], [], k
    for _ in range(50):
        if need <= 0:
            break
        X = rng.uniform(lo, hi, size=(max(2 * need, 16), 3))
        uv, z = camera.project(X)
        u, v = np.rint(uv[:, 0]), np.rint(uv[:, 1])
        ok = (z > 0) & (u >= 0) & (u < K.width) & (v >= 0) & (v < K.height)
        idx = np.flatnonzero(ok)[:need]
        pix.append((v[idx] * K.width + u[idx]).astype(np.int64))
        zs.append(z[idx])
        need -= idx.size
    if need > 0:
        raise InputError("outlier_box: the box is (almost) never inside the camera's view")
    return (np.concatenate(pix), np.concatenate(zs)) if pix else (np.zeros(0, np.int64), np.zeros(0))


def backproject_depth(depth, intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Sensor-frame points of the non-zero pixels of a depth image.

    Parameters
    ----------
    depth : (height, width) array_like
        Depth in metres, 0 = no return.
    intrinsics : Intrinsics

    Returns
    -------
    points : (n, 3) float64
        ``depth * ((u - cx) / fx, (v - cy) / fy, 1)``, row-major pixel order.
    pixels : (n, 2) int64
        ``(u, v)`` of each point.
    """
    if not isinstance(intrinsics, Intrinsics):
        raise InputError(f"intrinsics: expected Intrinsics, got {type(intrinsics).__name__}")
    d = np.array(depth, dtype=np.float64)
    if d.shape != (intrinsics.height, intrinsics.width):
        raise InputError(f"depth: expected shape {(intrinsics.height, intrinsics.width)}, got {d.shape}")
    if not np.isfinite(d).all() or (d < 0).any():
        raise InputError("depth: expected finite non-negative values")
    v, u = np.nonzero(d > 0)
    z = d[v, u]
    P = np.column_stack([(u - intrinsics.cx) / intrinsics.fx * z, (v - intrinsics.cy) / intrinsics.fy * z, z])
    return P, np.column_stack([u, v]).astype(np.int64)


def depth_scan_to_points(scan: DepthScan) -> PointScan:
    """The returns of ``scan`` as a :class:`PointScan` (sensor and world frame)."""
    if not isinstance(scan, DepthScan):
        raise InputError(f"scan: expected DepthScan, got {type(scan).__name__}")
    P, px = backproject_depth(scan.depth, scan.camera.intrinsics)
    u, v = px[:, 0], px[:, 1]
    return PointScan(
        camera=scan.camera,
        points=P,
        points_world=scan.camera.sensor_to_world(P),
        sigma=scan.sigma[v, u].copy(),
        outlier=scan.outlier[v, u].copy(),
        pixels=px,
        hit_object=scan.hit_object[v, u].copy(),
        nominal_sigma=scan.nominal_sigma,
        sigma_model=scan.sigma_model,
    )


def scan_points(V, F, camera: Camera, **options) -> PointScan:
    """Simulate one noisy frame as points; ``options`` are those of :func:`scan_depth`."""
    return depth_scan_to_points(scan_depth(V, F, camera, **options))


# --------------------------------------------------------------------------------------------
# sequences


@dataclass(frozen=True, eq=False)
class Frame:
    """One manifest frame: a time, the posed sensor, and its scan (``None`` = no data)."""

    time: float
    camera: Camera
    scan: DepthScan | None = None

    def __post_init__(self):
        t = self.time
        if isinstance(t, bool) or not isinstance(t, (int, float, np.integer, np.floating)) or not np.isfinite(t):
            raise InputError(f"time: expected a finite number, got {t!r}")
        object.__setattr__(self, "time", float(t))
        _as_camera(self.camera)
        if self.scan is not None and not isinstance(self.scan, DepthScan):
            raise InputError(f"scan: expected DepthScan or None, got {type(self.scan).__name__}")


@dataclass(frozen=True, eq=False)
class Sequence:
    """Simulated frames and the ground truth at every distinct frame time.

    Attributes
    ----------
    frames : tuple of Frame
        In time order; frames that share a time were taken at the same instant.
    F : (m, 3) int64
        Ground-truth triangles (the same at every time).
    times : (k,) float64
        Distinct frame times, increasing.
    vertices : (k, n, 3) float64
        Ground-truth vertices at each of ``times``, same vertex order throughout.
    """

    frames: tuple
    F: np.ndarray
    times: np.ndarray
    vertices: np.ndarray

    def ground_truth(self, t: float) -> np.ndarray:
        """Ground-truth vertices ``(n, 3) float64`` at frame time ``t``."""
        i = np.flatnonzero(np.isclose(self.times, float(t), rtol=0, atol=1e-9))
        if i.size == 0:
            raise InputError(f"t: {t} is not a frame time of this sequence ({self.times.tolist()})")
        return self.vertices[i[0]].copy()


_DEFAULT_INTRINSICS = Intrinsics.from_fov(160, 120, 40.0)


def static_sequence(V, F, n_views: int = 12, *, distance: float = 0.5, center=None,
                    elevations_deg=(-30.0, 30.0), intrinsics: Intrinsics | None = None,
                    dt: float = 1.0, t0: float = 0.0, rng=None, **scan_options) -> Sequence:
    """All-round scans of a still object: one view per instant on staggered rings.

    Parameters
    ----------
    V, F : array_like
        Object mesh.
    n_views : int
        Number of frames; view ``k`` is taken at time ``t0 + k * dt`` (see :func:`ring_of_cameras`).
    distance : float
        Camera distance from ``center`` in metres.
    center : (3,) array_like, optional
        Point looked at; the bounding-box centre of ``V`` by default.
    elevations_deg : sequence of float
        Ring elevations, cycled over the views.
    intrinsics : Intrinsics, optional
        Default 160 x 120 pixels, 40 degree horizontal field of view.
    dt, t0 : float
        Time step and first time.
    rng : numpy.random.Generator, int or None
        One generator for the whole sequence.
    **scan_options
        Keyword arguments of :func:`scan_depth` (sigma, sigma_model, outlier_fraction, ...).
    """
    V = as_vertices(V)
    F = as_faces(F, V.shape[0])
    K = _DEFAULT_INTRINSICS if intrinsics is None else intrinsics
    c = (V.min(axis=0) + V.max(axis=0)) / 2 if center is None else _as_vec3(center, "center")
    rng = as_rng(rng)
    frames = []
    for k, pose in enumerate(ring_of_cameras(n_views, distance, c, elevations_deg)):
        cam = Camera(K, pose)
        frames.append(Frame(float(t0 + k * dt), cam, scan_depth(V, F, cam, rng=rng, **scan_options)))
    times = np.array(sorted({fr.time for fr in frames}))
    return Sequence(tuple(frames), F, times, np.broadcast_to(V, (times.size,) + V.shape).copy())


def deforming_sequence(V0, F, *, n_still: int = 8, n_moving: int = 12, bump: TravellingBump | None = None,
                       distance: float = 0.5, still_elevations_deg=(-30.0, 30.0),
                       sensor_spread_deg: float = 25.0, intrinsics: Intrinsics | None = None,
                       dt: float = 1.0, rng=None, **scan_options) -> Sequence:
    """A still all-round phase, then a travelling bump watched by two fixed sensors.

    Times ``0, dt, ..., (n_still - 1) dt`` each have one all-round view of the rest shape
    (as :func:`static_sequence`).  Times ``(n_still + j) dt``, ``j < n_moving``, each have two frames
    (the same ``time``), one per fixed sensor, of the object deformed by ``bump``.  The two sensors
    look at ``bump.center`` from directions tilted by ``+-sensor_spread_deg`` across the bump's path
    from its mid-path direction, so both see the whole path.

    Parameters
    ----------
    V0, F : array_like
        Rest shape.
    n_still, n_moving : int
        Number of instants in each phase (``n_moving >= 2``).
    bump : TravellingBump, optional
        Default: ``TravellingBump()`` re-timed to rise at the first moving instant and be flat
        again at the last one.
    distance, still_elevations_deg, intrinsics, dt, rng, **scan_options
        As in :func:`static_sequence`.

    Returns
    -------
    Sequence
        Ground truth at each of the ``n_still + n_moving`` instants.
    """
    V0 = as_vertices(V0, "V0")
    F = as_faces(F, V0.shape[0])
    for name, v, lo in (("n_still", n_still, 0), ("n_moving", n_moving, 2)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
            raise InputError(f"{name}: expected an int >= {lo}, got {v!r}")
    dt = as_positive(dt, "dt")
    t_move = (n_still + np.arange(n_moving)) * dt
    if bump is None:
        bump = TravellingBump(t_start=float(t_move[0]), t_end=float(t_move[-1]))
    K = _DEFAULT_INTRINSICS if intrinsics is None else intrinsics
    c = _as_vec3(bump.center, "bump.center")
    rng = as_rng(rng)
    frames = []
    if n_still:
        for k, pose in enumerate(ring_of_cameras(n_still, distance, c, still_elevations_deg)):
            cam = Camera(K, pose)
            frames.append(Frame(float(k * dt), cam, scan_depth(V0, F, cam, rng=rng, **scan_options)))
    mid = bump.direction_at((bump.t_start + bump.t_end) / 2)
    across = np.cross(np.asarray(bump.start, float), np.asarray(bump.end, float))
    across -= (across @ mid) * mid
    if np.linalg.norm(across) < 1e-12:
        across = np.cross(mid, np.eye(3)[np.argmin(np.abs(mid))])
    across /= np.linalg.norm(across)
    s = np.radians(sensor_spread_deg)
    cams = [Camera(K, look_at(c + distance * (np.cos(s) * mid + sgn * np.sin(s) * across), c))
            for sgn in (1.0, -1.0)]
    Vt = bump_sequence(V0, F, t_move, bump)
    for t, V in zip(t_move, Vt):
        for cam in cams:
            frames.append(Frame(float(t), cam, scan_depth(V, F, cam, rng=rng, **scan_options)))
    times = np.concatenate([np.arange(n_still) * dt, t_move])
    vertices = np.concatenate([np.broadcast_to(V0, (n_still,) + V0.shape), Vt])
    return Sequence(tuple(frames), F, times, vertices)


# --------------------------------------------------------------------------------------------
# files


def _atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as fh:
        fh.write(data)
    os.replace(tmp, path)


def write_ply(path, V, F=None) -> Path:
    """Write a binary little-endian PLY: float64 vertices and, if given, int32 triangles.

    The vertex order is kept exactly (load with ``trimesh.load(..., process=False)``).

    Parameters
    ----------
    path : str or Path
    V : (n, 3) array_like
    F : (m, 3) array_like, optional
    """
    V = as_points(V, "V")
    header = ["ply", "format binary_little_endian 1.0", "comment written by surfkf.simulate",
              f"element vertex {V.shape[0]}", "property double x", "property double y", "property double z"]
    body = [V.astype("<f8").tobytes()]
    if F is not None:
        F = as_faces(F, V.shape[0])
        if F.size and F.max() >= 2**31:
            raise InputError("F: indices do not fit the PLY int32 face list")
        header += [f"element face {F.shape[0]}", "property list uchar int vertex_indices"]
        rec = np.zeros(F.shape[0], dtype=[("n", "u1"), ("i", "<i4", (3,))])
        rec["n"], rec["i"] = 3, F
        body.append(rec.tobytes())
    header.append("end_header")
    path = Path(path)
    _atomic_write(path, ("\n".join(header) + "\n").encode("ascii") + b"".join(body))
    return path


def _npy_bytes(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a, allow_pickle=False)
    return buf.getvalue()


def _png16_bytes(q: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(q.astype(np.uint16)).save(buf, format="PNG")
    return buf.getvalue()


def write_ground_truth(folder, sequence: Sequence) -> Path:
    """Write the ground-truth meshes of ``sequence`` and ``ground_truth.json`` listing them.

    ``ground_truth.json`` is ``{"meshes": [{"time": t, "mesh": "ground_truth/mesh_000.ply"}, ...]}``
    with one entry per distinct frame time; times with identical vertices share one file (a
    static sequence writes a single mesh).  All meshes share the faces and vertex order.
    """
    if not isinstance(sequence, Sequence):
        raise InputError(f"sequence: expected Sequence, got {type(sequence).__name__}")
    folder = Path(folder)
    (folder / "ground_truth").mkdir(parents=True, exist_ok=True)
    entries, files = [], []  # files: (vertices, name) of the meshes written so far
    for t, V in zip(sequence.times, sequence.vertices):
        name = next((n for W, n in files if np.array_equal(V, W)), None)
        if name is None:
            name = f"ground_truth/mesh_{len(files):03d}.ply"
            write_ply(folder / name, V, sequence.F)
            files.append((V, name))
        entries.append({"time": float(t), "mesh": name})
    out = folder / "ground_truth.json"
    _atomic_write(out, (json.dumps({"meshes": entries}, indent=1) + "\n").encode())
    return out


def write_sequence(folder, frames, *, kind: str = "points", sigma: float | None = None,
                   depth_scale: float = 10000.0, points_dtype="float64",
                   ground_truth: Sequence | None = None, comment: str | None = None) -> Path:
    """Write frames as a ``surfkf fuse`` manifest folder and return the manifest's path.

    Parameters
    ----------
    folder : str or Path
        Created if missing; existing files of the same names are replaced (atomically, one by one).
    frames : sequence of Frame, or Sequence
        Frames with ``scan=None`` (or, for points, no returns) are written as ``"points": null``
        with their pose and time (for ``kind='depth'`` too: the manifest has no empty depth frame).
    kind : {'points', 'depth'}
        'points': ``scan_###.npy`` with the sensor-frame points ``(n, 3)``.  'depth': 16-bit
        ``depth_###.png`` with ``"intrinsics"`` and ``"depth_scale"``.
    sigma : float, optional
        ``sensor.sigma`` of the manifest; by default the first scanned frame's nominal sigma.  Each
        scanned frame also gets its own ``"sigma"`` (the scan's nominal sigma).
    depth_scale : float
        Depth-image units per metre (10000: 0.1 mm steps, up to 6.5535 m).
    points_dtype : {'float64', 'float32'}
        Storage type of the point files.
    ground_truth : Sequence, optional
        Also write its meshes (see :func:`write_ground_truth`).  Used automatically when ``frames``
        is a Sequence.
    comment : str, optional
        The manifest's ``"comment"``.

    Notes
    -----
    When a scan's sigma model is not 'constant', its per-point sigma goes to ``sigma_###.npy``
    (points kind) or ``sigma_###.npy`` of the ``(h, w)`` image (depth kind), listed in the sidecar
    ``simulation.json`` as ``{"frames": [{"sigma_per_point": name or null}, ...]}``: the manifest
    itself only holds the keys ``surfkf fuse`` accepts.

    Raises
    ------
    InputError
        Unknown kind, a depth beyond ``65535 / depth_scale`` metres, or frames that are not Frame.
    """
    if isinstance(frames, Sequence):
        ground_truth = frames if ground_truth is None else ground_truth
        frames = frames.frames
    if kind not in ("points", "depth"):
        raise InputError(f"kind: expected 'points' or 'depth', got {kind!r}")
    if np.dtype(points_dtype) not in (np.float64, np.float32):
        raise InputError(f"points_dtype: expected float64 or float32, got {points_dtype!r}")
    scale = as_positive(depth_scale, "depth_scale")
    frames = list(frames)
    for i, fr in enumerate(frames):
        if not isinstance(fr, Frame):
            raise InputError(f"frames[{i}]: expected Frame, got {type(fr).__name__}")
    if sigma is None:
        scanned = [fr.scan.nominal_sigma for fr in frames if fr.scan is not None and fr.scan.nominal_sigma > 0]
        sigma = scanned[0] if scanned else 0.001
    sigma = as_positive(sigma, "sigma")

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    entries, side = [], []
    for k, fr in enumerate(frames):
        entry, extra = {}, {"sigma_per_point": None}
        scan = fr.scan
        if kind == "points":
            ps = depth_scan_to_points(scan) if scan is not None else None
            if ps is None or ps.points.shape[0] == 0:
                entry["points"], scan = None, None
            else:
                name = f"scan_{k:03d}.npy"
                _atomic_write(folder / name, _npy_bytes(ps.points.astype(points_dtype)))
                entry["points"] = name
                if ps.sigma_model != "constant":
                    extra["sigma_per_point"] = f"sigma_{k:03d}.npy"
                    _atomic_write(folder / extra["sigma_per_point"], _npy_bytes(ps.sigma))
        elif scan is None:
            entry["points"] = None
        else:
            q = np.rint(scan.depth * scale)
            if q.max(initial=0) > 65535:
                raise InputError(
                    f"frames[{k}]: depth {scan.depth.max():.4g} m exceeds the 16-bit range "
                    f"{65535 / scale:.4g} m of depth_scale={scale}; lower depth_scale"
                )
            name = f"depth_{k:03d}.png"
            _atomic_write(folder / name, _png16_bytes(q))
            entry["depth"] = name
            entry["intrinsics"] = fr.camera.intrinsics.to_dict()
            entry["depth_scale"] = scale
            if scan.sigma_model != "constant":
                extra["sigma_per_point"] = f"sigma_{k:03d}.npy"
                _atomic_write(folder / extra["sigma_per_point"], _npy_bytes(scan.sigma))
        entry["pose"] = fr.camera.pose.tolist()
        entry["time"] = float(fr.time)
        if scan is not None:
            entry["sigma"] = float(scan.nominal_sigma) if scan.nominal_sigma > 0 else sigma
        entries.append(entry)
        side.append(extra)
    manifest = {} if comment is None else {"comment": str(comment)}
    manifest.update({"frames": entries, "sensor": {"sigma": sigma}})
    out = folder / "manifest.json"
    _atomic_write(out, (json.dumps(manifest, indent=1) + "\n").encode())
    if any(e["sigma_per_point"] for e in side):
        _atomic_write(folder / "simulation.json", (json.dumps({"frames": side}, indent=1) + "\n").encode())
    if ground_truth is not None:
        write_ground_truth(folder, ground_truth)
    return out
