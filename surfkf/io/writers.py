"""Writers for meshes, point clouds, JSON and PNG images; every one is atomic.

All of them validate their inputs once (``surfkf.validate``) and write through
:func:`surfkf.io.atomic.atomic_write`, so a crash or an exception never leaves a half-written
file under the final name and never damages an existing one.
"""

from __future__ import annotations

import io
import json
import math
import re
from pathlib import Path, PurePath
from typing import Mapping

import numpy as np

from ..errors import InputError
from ..validate import as_faces, as_points, as_vertices
from .atomic import atomic_write
from .ply import encode_ply

__all__ = ["write_mesh_ply", "write_points_ply", "write_json", "to_jsonable", "write_png", "write_depth_png"]

_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_COORD_TYPES = {"double": np.float64, "float": np.float32}
# numpy kinds/sizes PLY can store; anything else is widened to float64.
_PLY_STORABLE = {"i1", "u1", "i2", "u2", "i4", "u4", "f4", "f8"}


def _vertex_columns(V: np.ndarray, props: Mapping | None, coordinate_type: str, reserved: set) -> list:
    if coordinate_type not in _COORD_TYPES:
        raise InputError(f"coordinate_type: expected 'double' or 'float', got {coordinate_type!r}")
    ct = _COORD_TYPES[coordinate_type]
    cols = [(k, np.ascontiguousarray(V[:, j], dtype=ct)) for j, k in enumerate("xyz")]
    for name, arr in (props or {}).items():
        if not isinstance(name, str) or not _NAME.match(name):
            raise InputError(f"vertex_properties: property name {name!r} must be an identifier")
        if name in reserved:
            raise InputError(f"vertex_properties: name {name!r} is reserved")
        a = np.asarray(arr)
        if a.shape != (V.shape[0],):
            raise InputError(f"vertex_properties[{name!r}]: expected shape ({V.shape[0]},), got {a.shape}")
        if a.dtype == np.bool_:
            a = a.astype(np.uint8)
        elif a.dtype.kind in "iu" and a.dtype.str[1:] not in _PLY_STORABLE:  # int64/uint64
            info = np.iinfo(np.int32)
            if a.size and (a.min() < info.min or a.max() > info.max):
                raise InputError(f"vertex_properties[{name!r}]: integer values exceed int32")
            a = a.astype(np.int32)
        elif a.dtype.str[1:] not in _PLY_STORABLE:
            try:
                a = a.astype(np.float64)
            except (TypeError, ValueError):
                raise InputError(f"vertex_properties[{name!r}]: expected numbers, got dtype {a.dtype}") from None
        cols.append((name, np.ascontiguousarray(a)))
    return cols


def write_mesh_ply(
    path,
    V,
    F,
    vertex_properties: Mapping[str, np.ndarray] | None = None,
    *,
    coordinate_type: str = "double",
    format: str = "binary_little_endian",
    comments: tuple[str, ...] = (),
) -> Path:
    """Atomically write a triangle mesh as PLY.

    Parameters
    ----------
    path : str or os.PathLike
    V : (n, 3) array_like of float
        Finite vertex positions, written in this order.
    F : (m, 3) array_like of int
        Triangles indexing ``V``; written as ``property list uchar int vertex_indices``.
    vertex_properties : dict of str -> (n,) array, optional
        Extra per-vertex properties (e.g. ``{'variance': var}``), in dict order after x y z.
        float64 -> 'double', float32 -> 'float', small ints keep their type, bool -> 'uchar'.
    coordinate_type : {'double', 'float'}
        x y z as float64 (default, exact round trip) or float32.
    format : {'binary_little_endian', 'binary_big_endian', 'ascii'}
    comments : tuple of str

    Returns
    -------
    Path
        ``path``.

    Raises
    ------
    InputError
        Bad V/F (non-finite, wrong shape, index out of range, degenerate), bad property.
    MissingInputError
        The destination folder does not exist.
    """
    V = as_vertices(V, "V")
    F = as_faces(F, V.shape[0], "F")
    if F.size and F.max() > np.iinfo(np.int32).max:  # pragma: no cover - needs 2^31 vertices
        raise InputError("F: indices exceed the PLY int range")
    cols = _vertex_columns(V, vertex_properties, coordinate_type, {"x", "y", "z"})
    with atomic_write(path, "wb") as f:
        encode_ply(f, cols, F.astype(np.int32), format=format, comments=comments)
    return Path(path)


def write_points_ply(
    path,
    P,
    normals=None,
    vertex_properties: Mapping[str, np.ndarray] | None = None,
    *,
    coordinate_type: str = "double",
    format: str = "binary_little_endian",
    comments: tuple[str, ...] = (),
) -> Path:
    """Atomically write a point cloud as PLY (a ``vertex`` element, no faces).

    Parameters
    ----------
    P : (n, 3) array_like of float
        Finite points (n may be 0).
    normals : (n, 3) array_like of float, optional
        Written as ``nx ny nz``.
    vertex_properties, coordinate_type, format, comments
        As in :func:`write_mesh_ply`.
    """
    P = as_points(P, "P")
    props: dict = {}
    if normals is not None:
        N = as_points(normals, "normals")
        if N.shape != P.shape:
            raise InputError(f"normals: expected shape {P.shape}, got {N.shape}")
        props.update(nx=N[:, 0], ny=N[:, 1], nz=N[:, 2])
    cols = _vertex_columns(P, props, coordinate_type, {"x", "y", "z"})
    cols += _vertex_columns(P, vertex_properties, coordinate_type, {"x", "y", "z", *props})[3:]
    with atomic_write(path, "wb") as f:
        encode_ply(f, cols, None, format=format, comments=comments)
    return Path(path)


def to_jsonable(obj):
    """``obj`` with numpy scalars/arrays, tuples and paths turned into JSON types.

    Non-finite floats become ``None`` (JSON has no NaN/inf); dict keys become strings.
    """
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return to_jsonable(obj.item())
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, (str, int, bool)) or obj is None:
        return obj
    if isinstance(obj, PurePath):
        return str(obj)
    raise InputError(f"cannot write an object of type {type(obj).__name__} to JSON")


def write_json(path, obj, *, indent: int | None = 2) -> Path:
    """Atomically write ``obj`` as UTF-8 JSON (numpy-aware, see :func:`to_jsonable`)."""
    text = json.dumps(to_jsonable(obj), indent=indent, allow_nan=False, ensure_ascii=False)
    with atomic_write(path, "w") as f:
        f.write(text + "\n")
    return Path(path)


def write_png(path, image) -> Path:
    """Atomically write an image as PNG.

    Parameters
    ----------
    image : (h, w) uint8 or uint16, or (h, w, 3|4) uint8
        uint16 single-channel images (depth) are stored as 16-bit grayscale.
    """
    from PIL import Image  # optional import at the edge

    a = np.asarray(image)
    ok = (a.ndim == 2 and a.dtype in (np.uint8, np.uint16)) or (a.ndim == 3 and a.shape[2] in (3, 4) and a.dtype == np.uint8)
    if not ok or a.size == 0:
        raise InputError(f"image: expected (h, w) uint8/uint16 or (h, w, 3|4) uint8, got shape {a.shape} dtype {a.dtype}")
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(a)).save(buf, format="PNG")
    with atomic_write(path, "wb") as f:
        f.write(buf.getvalue())
    return Path(path)


def write_depth_png(path, depth, depth_scale: float = 1000.0) -> Path:
    """Atomically write metric depth ``(h, w)`` as a 16-bit PNG: ``round(depth * depth_scale)``.

    NaN, inf and values <= 0 are stored as 0 (no measurement).  Values that would not fit in
    16 bits raise InputError rather than wrap around.
    """
    from ..validate import as_positive

    s = as_positive(depth_scale, "depth_scale")
    d = np.asarray(depth, dtype=np.float64)
    if d.ndim != 2:
        raise InputError(f"depth: expected shape (h, w), got {d.shape}")
    valid = np.isfinite(d) & (d > 0)
    raw = np.zeros(d.shape, np.float64)
    raw[valid] = np.round(d[valid] * s)
    if raw.max(initial=0) > 65535:
        raise InputError(f"depth: {d[valid].max():.6g} m x depth_scale {s:g} exceeds 65535")
    return write_png(path, raw.astype(np.uint16))
