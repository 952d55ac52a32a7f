"""Pictures of surfaces coloured by a per-vertex quantity (error, standard deviation), headless.

A ray-cast renderer: open3d's ``RaycastingScene`` gives, for every pixel, the first triangle hit
and its barycentric coordinates, so the picture is z-buffered exactly, needs no OpenGL context,
and costs one ray per pixel.  The quantity is interpolated linearly over each triangle, mapped
through a matplotlib colormap and shaded with a headlight (Lambert); a colorbar with its label
is drawn beside the surface.  Files are written atomically.
"""

from __future__ import annotations

import numpy as np

from .errors import InputError
from .validate import as_faces, as_vertices

__all__ = ["render_scalar", "render_scalar_figure", "render_scalar_png"]


def _camera(V, view, width, height, fov_deg):
    elev, azim = np.radians(view[0]), np.radians(view[1])
    lo, hi = V.min(axis=0), V.max(axis=0)
    c = 0.5 * (lo + hi)
    r = 0.5 * float(np.linalg.norm(hi - lo))
    d = np.array([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)])
    dist = 0.9 * r / np.sin(np.radians(fov_deg) / 2)  # the bounding sphere (loose) nearly fills the view
    eye = c + dist * d
    fwd = (c - eye) / np.linalg.norm(c - eye)
    up0 = np.array([0.0, 0.0, 1.0]) if abs(fwd[2]) < 0.99 else np.array([0.0, 1.0, 0.0])
    right = np.cross(fwd, up0)
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    f = 0.5 * height / np.tan(np.radians(fov_deg) / 2)
    u, v = np.meshgrid(np.arange(width) + 0.5 - width / 2, np.arange(height) + 0.5 - height / 2)
    D = fwd[None, None] * f + u[..., None] * right - v[..., None] * up
    D /= np.linalg.norm(D, axis=2, keepdims=True)
    return eye, D


def _value_range(values, vmin, vmax) -> tuple[float, float]:
    """The colour range: given bounds, else the 2nd-98th percentile of the finite values."""
    q = np.asarray(values, dtype=np.float64)
    finite = q[np.isfinite(q)]
    lo = float(vmin) if vmin is not None else (float(np.percentile(finite, 2)) if finite.size else 0.0)
    hi = float(vmax) if vmax is not None else (float(np.percentile(finite, 98)) if finite.size else 1.0)
    return lo, (hi if hi > lo else lo + 1e-12)


def render_scalar(V, F, values, *, view=(20.0, -60.0), size=(640, 480), cmap: str = "viridis", vmin=None,
                  vmax=None, up: str = "z", fov_deg: float = 30.0) -> np.ndarray:
    """RGB image ``(height, width, 3) uint8`` of the mesh coloured by ``values``.

    Parameters
    ----------
    V : (n, 3) float64
    F : (m, 3) int64
    values : (n,) float64
        Per-vertex quantity (NaN: drawn grey).
    view : (elevation, azimuth) in degrees
        Direction from the mesh centre to the camera.
    size : (width, height) pixels
    cmap, vmin, vmax
        Colormap and its range (default: the 2nd-98th percentile of ``values``).
    up : {'x', 'y', 'z'}
        World axis that points up in the picture (the Stanford bunny: 'y').
    """
    import open3d as o3d
    from matplotlib import colormaps

    V = as_vertices(V)
    F = as_faces(F, V.shape[0])
    q = np.asarray(values, dtype=np.float64).reshape(-1)
    if q.shape[0] != V.shape[0]:
        raise InputError(f"values: expected one per vertex ({V.shape[0]}), got {q.shape[0]}")
    if up not in ("x", "y", "z"):
        raise InputError(f"up: expected 'x', 'y' or 'z', got {up!r}")
    width, height = int(size[0]), int(size[1])
    if width < 8 or height < 8:
        raise InputError(f"size: expected at least 8 x 8 pixels, got {size}")
    # Render in a frame whose z is the requested up axis.
    perm = {"z": [0, 1, 2], "y": [2, 0, 1], "x": [1, 2, 0]}[up]
    W = V[:, perm]
    lo, hi = _value_range(q, vmin, vmax)
    eye, D = _camera(W, view, width, height, fov_deg)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(W.astype(np.float32), F.astype(np.uint32))
    rays = np.concatenate([np.broadcast_to(eye, D.shape), D], axis=2).reshape(-1, 6).astype(np.float32)
    hit = scene.cast_rays(o3d.core.Tensor(rays))
    tid = hit["primitive_ids"].numpy().astype(np.int64)
    uv = hit["primitive_uvs"].numpy().astype(np.float64)
    ok = tid != np.iinfo(np.uint32).max
    img = np.full((tid.size, 3), 255.0)
    if ok.any():
        t = tid[ok]
        b = np.column_stack([1.0 - uv[ok, 0] - uv[ok, 1], uv[ok, 0], uv[ok, 1]])
        val = np.einsum("ij,ij->i", b, q[F[t]])
        rgb = colormaps[cmap]((np.clip(val, lo, hi) - lo) / (hi - lo))[:, :3]
        rgb[~np.isfinite(val)] = 0.6
        Nf = np.cross(W[F[t, 1]] - W[F[t, 0]], W[F[t, 2]] - W[F[t, 0]])
        Nf /= np.maximum(np.linalg.norm(Nf, axis=1, keepdims=True), 1e-300)
        shade = 0.35 + 0.65 * np.abs(np.einsum("ij,ij->i", Nf, D.reshape(-1, 3)[ok]))
        img[ok] = 255.0 * rgb * shade[:, None]
    return img.reshape(height, width, 3).astype(np.uint8)


def _colorbar(height, cmap, lo, hi, label, scale):
    from matplotlib import colormaps
    from PIL import Image, ImageDraw

    w = 150
    bar = np.full((height, w, 3), 255, np.uint8)
    y0, y1 = int(0.12 * height), int(0.88 * height)
    t = np.linspace(1.0, 0.0, y1 - y0)
    bar[y0:y1, 12:36] = (255 * colormaps[cmap](t)[:, :3]).astype(np.uint8)[:, None, :]
    im = Image.fromarray(bar)
    dr = ImageDraw.Draw(im)
    for frac in (0.0, 0.5, 1.0):
        y = int(y1 - frac * (y1 - y0))
        dr.line([(36, y), (42, y)], fill=(0, 0, 0))
        dr.text((46, y - 6), f"{(lo + frac * (hi - lo)) * scale:.3g}", fill=(0, 0, 0))
    dr.text((6, max(y0 - 24, 2)), label, fill=(0, 0, 0))
    return np.asarray(im)


def render_scalar_figure(V, F, values, *, label: str = "", scale: float = 1.0, title: str | None = None,
                         **options) -> np.ndarray:
    """:func:`render_scalar`'s picture with a colorbar beside it (and an optional title).

    Parameters
    ----------
    V, F, values
        As in :func:`render_scalar`.
    label : str
        Colorbar label, e.g. ``"signed error (mm)"``.
    scale : float
        Factor applied to the colorbar's tick values (e.g. 1000 for metres shown as mm).
    title : str, optional
        Text drawn at the top left.
    **options
        ``view``, ``size``, ``cmap``, ``vmin``, ``vmax``, ``up``, ``fov_deg`` of :func:`render_scalar`.

    Returns
    -------
    (height, width + 150, 3) uint8
    """
    from PIL import Image, ImageDraw

    img = render_scalar(V, F, values, **options)
    lo, hi = _value_range(values, options.get("vmin"), options.get("vmax"))
    out = np.concatenate([img, _colorbar(img.shape[0], options.get("cmap", "viridis"), lo, hi, label, scale)], axis=1)
    if title:
        im = Image.fromarray(out)
        ImageDraw.Draw(im).text((8, 6), title, fill=(0, 0, 0))
        out = np.asarray(im)
    return out


def render_scalar_png(path, V, F, values, **options) -> str:
    """Write :func:`render_scalar_figure` as a PNG (atomically) and return ``path`` as a string."""
    from .io import write_png

    write_png(path, render_scalar_figure(V, F, values, **options))
    return str(path)
