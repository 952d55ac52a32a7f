"""16-bit depth images: pinhole intrinsics, PNG reading, back-projection to sensor-frame points.

Camera convention (OpenCV / Open3D): the sensor looks along +z, x points right (+u, image
columns), y points down (+v, image rows); pixel ``(u, v)`` has its centre at integer coordinates.
A stored value ``d`` means depth ``z = d / depth_scale`` metres along +z (not range along the
ray); ``d = 0`` means no measurement.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from numbers import Integral, Real
from pathlib import Path

import numpy as np

from ..errors import FormatError, InputError
from ..validate import as_positive
from ._files import input_file, parse_guard

__all__ = ["Intrinsics", "read_depth_png", "png_size", "backproject", "MAX_PIXELS"]

#: Largest image accepted without an expected size (below Pillow's decompression-bomb warning).
MAX_PIXELS = 1 << 26
_KEYS = ("width", "height", "fx", "fy", "cx", "cy")


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole camera: image size in pixels, focal lengths and principal point in pixels."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self):
        for k in ("width", "height"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, Integral) or v <= 0:
                raise InputError(f"intrinsics '{k}': expected a positive integer, got {v!r}")
            object.__setattr__(self, k, int(v))
        for k in ("fx", "fy"):
            object.__setattr__(self, k, as_positive(getattr(self, k), f"intrinsics '{k}'"))
        for k in ("cx", "cy"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, Real) or not math.isfinite(float(v)):
                raise InputError(f"intrinsics '{k}': expected a finite number, got {v!r}")
            object.__setattr__(self, k, float(v))

    @classmethod
    def from_dict(cls, d, where: str = "intrinsics") -> "Intrinsics":
        """Build from ``{"width", "height", "fx", "fy", "cx", "cy"}``; errors are prefixed by ``where``."""
        if not isinstance(d, dict):
            raise InputError(f"{where}: expected an object with keys {list(_KEYS)}, got {type(d).__name__}")
        missing = [k for k in _KEYS if k not in d]
        extra = sorted(set(d) - set(_KEYS))
        if missing or extra:
            raise InputError(f"{where}: " + "; ".join(
                ([f"missing key(s) {missing}"] if missing else []) + ([f"unknown key(s) {extra}"] if extra else [])
            ) + f" (expected exactly {list(_KEYS)})")
        try:
            return cls(**{k: d[k] for k in _KEYS})
        except InputError as exc:
            raise InputError(f"{where}: {exc}") from None

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in _KEYS}

    def matrix(self) -> np.ndarray:
        """``K : (3, 3) float64``."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


def _open_png(p: Path):
    from PIL import Image  # optional import at the edge

    try:
        return Image.open(p, formats=["PNG"])
    except Image.DecompressionBombError as exc:
        raise FormatError(f"{p}: image too large ({exc})") from None


def png_size(path) -> tuple[int, int]:
    """``(width, height)`` of a PNG from its header (the pixels are not decoded)."""
    p = input_file(path, "PNG file")
    with parse_guard(p, "PNG"):
        with _open_png(p) as im:
            return im.size


def read_depth_png(path, *, shape: tuple[int, int] | None = None) -> np.ndarray:
    """Read a 16-bit single-channel PNG as ``(height, width) uint16`` raw depth values.

    Parameters
    ----------
    path : str or os.PathLike
    shape : (height, width), optional
        Expected size, checked from the header before the pixels are decoded.

    Raises
    ------
    MissingInputError
    FormatError
        Not a PNG, truncated/corrupt, not 16-bit grayscale, or not the expected size.
    """
    p = input_file(path, "depth image")
    with parse_guard(p, "PNG"):
        with _open_png(p) as im:
            w, h = im.size
            if shape is not None and (h, w) != tuple(shape):
                raise FormatError(f"{p}: depth image is {w}x{h} pixels, intrinsics say {shape[1]}x{shape[0]}")
            if w * h > MAX_PIXELS:
                raise FormatError(f"{p}: image of {w}x{h} pixels exceeds the limit of {MAX_PIXELS} pixels")
            if im.mode not in ("I;16", "I;16B", "I;16L", "I"):
                raise FormatError(
                    f"{p}: depth images must be 16-bit single-channel PNGs, got mode {im.mode!r}"
                )
            im.load()
            a = np.array(im)
    if a.shape != (h, w):
        raise FormatError(f"{p}: decoded image has shape {a.shape}, expected {(h, w)}")
    if a.dtype != np.uint16:
        if a.size and (a.min() < 0 or a.max() > 65535):
            raise FormatError(f"{p}: depth values outside the 16-bit range")
        a = a.astype(np.uint16)
    return a


def backproject(depth, intrinsics: Intrinsics, depth_scale: float) -> tuple[np.ndarray, np.ndarray]:
    """Back-project a raw depth image to sensor-frame points.

    Parameters
    ----------
    depth : (height, width) array_like of non-negative numbers
        Raw values; 0 (and non-finite) = no measurement.
    intrinsics : Intrinsics
    depth_scale : float
        Raw units per metre (1000 for millimetres), > 0.

    Returns
    -------
    points : (n, 3) float64
        ``z = d / depth_scale``, ``x = (u - cx) z / fx``, ``y = (v - cy) z / fy``, in row-major
        pixel order (row ``v`` first, then column ``u``).
    uv : (n, 2) int64
        Pixel ``(u, v)`` = (column, row) of every point.
    """
    scale = as_positive(depth_scale, "depth_scale")
    d = np.asarray(depth)
    if d.shape != (intrinsics.height, intrinsics.width):
        raise InputError(
            f"depth: shape {d.shape} does not match intrinsics {intrinsics.height}x{intrinsics.width} (rows x cols)"
        )
    d = d.astype(np.float64, copy=False)
    valid = np.isfinite(d) & (d > 0)
    v, u = np.nonzero(valid)
    z = d[v, u] / scale
    x = (u - intrinsics.cx) * z / intrinsics.fx
    y = (v - intrinsics.cy) * z / intrinsics.fy
    return np.column_stack([x, y, z]), np.column_stack([u, v]).astype(np.int64)
