"""Validation at the public boundary: one place, typed errors, conversions done once.

Every public function of surfkf converts its array arguments through these helpers, which return
new float64 / int64 arrays (never views that alias and could be mutated) and raise
:class:`surfkf.errors.InputError` with a message that says what was received and what was expected.
"""

from __future__ import annotations

from numbers import Integral, Real

import numpy as np

from .errors import InputError

__all__ = [
    "as_points",
    "as_vertices",
    "as_faces",
    "as_pose",
    "as_sigma",
    "as_positive",
    "as_rng",
    "finite_rows",
]


def _describe(x) -> str:
    if isinstance(x, np.ndarray):
        return f"array of shape {x.shape} and dtype {x.dtype}"
    return f"{type(x).__name__}"


def _as_float_array(x, name: str) -> np.ndarray:
    try:
        a = np.array(x, dtype=np.float64, copy=True)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name}: expected a numeric array, got {_describe(x)} ({exc})") from None
    return a


def as_points(P, name: str = "points", *, dim: int = 3, allow_empty: bool = True) -> np.ndarray:
    """Return ``P`` as a new ``(n, dim)`` float64 array of finite values.

    Parameters
    ----------
    P : array_like, (n, dim)
        Point coordinates.  float32 and integer input is converted.
    name : str
        Name used in error messages.
    dim : int
        Expected number of columns.
    allow_empty : bool
        Whether ``n == 0`` is acceptable.

    Raises
    ------
    InputError
        Wrong shape, non-numeric, NaN/inf entries, or empty when not allowed.
    """
    a = _as_float_array(P, name)
    if a.ndim == 1 and a.size == 0:
        a = a.reshape(0, dim)
    if a.ndim != 2 or a.shape[1] != dim:
        raise InputError(f"{name}: expected shape (n, {dim}), got shape {a.shape}")
    if a.shape[0] == 0 and not allow_empty:
        raise InputError(f"{name}: expected at least one point, got none")
    bad = ~np.isfinite(a).all(axis=1)
    if bad.any():
        raise InputError(
            f"{name}: {int(bad.sum())} of {a.shape[0]} rows contain NaN or inf "
            f"(first at row {int(np.flatnonzero(bad)[0])})"
        )
    return a


def as_vertices(V, name: str = "V") -> np.ndarray:
    """Vertex array ``V : (n, 3) float64`` (2-D vertices are accepted and padded with z = 0)."""
    a = _as_float_array(V, name)
    if a.ndim == 2 and a.shape[1] == 2:
        a = np.column_stack([a, np.zeros(a.shape[0])])
    return as_points(a, name, dim=3, allow_empty=False)


def as_faces(F, n_vertices: int, name: str = "F") -> np.ndarray:
    """Triangle array ``F : (m, 3) int64`` with every index in ``[0, n_vertices)``.

    Raises
    ------
    InputError
        Non-integer entries, wrong shape, any index out of range, or a degenerate
        triangle that repeats a vertex.
    """
    try:
        raw = np.asarray(F)
    except Exception as exc:  # pragma: no cover - numpy raises many types here
        raise InputError(f"{name}: expected an integer array, got {_describe(F)} ({exc})") from None
    if raw.size and not (np.issubdtype(raw.dtype, np.integer) or np.issubdtype(raw.dtype, np.floating)):
        raise InputError(f"{name}: expected an integer array, got dtype {raw.dtype}")
    if raw.size and np.issubdtype(raw.dtype, np.floating):
        if not np.all(np.isfinite(raw)) or not np.all(raw == np.round(raw)):
            raise InputError(f"{name}: expected integer vertex indices, got non-integer values")
    a = np.array(raw, dtype=np.int64, copy=True)
    if a.ndim != 2 or a.shape[1] != 3:
        raise InputError(f"{name}: expected shape (m, 3), got shape {a.shape}")
    if a.size:
        lo, hi = int(a.min()), int(a.max())
        if lo < 0 or hi >= n_vertices:
            bad = np.flatnonzero(((a < 0) | (a >= n_vertices)).any(axis=1))
            raise InputError(
                f"{name}: {bad.size} faces index outside [0, {n_vertices}) "
                f"(first: face {int(bad[0])} = {a[bad[0]].tolist()})"
            )
        degenerate = (a[:, 0] == a[:, 1]) | (a[:, 1] == a[:, 2]) | (a[:, 0] == a[:, 2])
        if degenerate.any():
            raise InputError(
                f"{name}: {int(degenerate.sum())} faces repeat a vertex "
                f"(first: face {int(np.flatnonzero(degenerate)[0])})"
            )
    return a


_LAST_ROW = np.array([0.0, 0.0, 0.0, 1.0])


def as_pose(T, name: str = "pose", *, tol: float = 1e-6) -> np.ndarray:
    """A finite rigid transform ``T : (4, 4) float64`` (rotation with det +1, last row 0 0 0 1).

    A rotation block that is orthonormal only to the given digits (``|R^T R - I|`` up to
    ``1e3 tol``, e.g. a pose typed into a manifest) is replaced by the nearest rotation (the
    polar factor ``U V^T`` of its SVD), so that every consumer applies one rigid
    transform: ``R^T`` is then its inverse, as projection and back-projection assume.

    Raises
    ------
    InputError
        Wrong shape, non-finite entries, a non-orthonormal or reflecting rotation block, or a
        last row other than ``[0, 0, 0, 1]``.
    """
    a = _as_float_array(T, name)
    if a.shape != (4, 4):
        raise InputError(f"{name}: expected a 4x4 matrix, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise InputError(f"{name}: contains NaN or inf")
    if (np.abs(a[3] - _LAST_ROW) > tol + 1e-5 * _LAST_ROW).any():  # np.allclose's test, without its overhead
        raise InputError(f"{name}: last row must be [0, 0, 0, 1], got {a[3].tolist()}")
    R = a[:3, :3]
    err = np.abs(R.T @ R - np.eye(3)).max()
    if err > 1e3 * tol or np.linalg.det(R) < 0:
        raise InputError(
            f"{name}: upper-left 3x3 block is not a rotation "
            f"(|R^T R - I| = {err:.3g}, det = {np.linalg.det(R):.3g})"
        )
    if err > 1e-12:  # beyond rounding: the nearest rotation, not the given matrix
        U, _, Vt = np.linalg.svd(R)
        a[:3, :3] = U @ Vt  # a is a copy already
    return a


def as_positive(x, name: str, *, allow_zero: bool = False) -> float:
    """A finite positive (or non-negative) real scalar as ``float``."""
    if isinstance(x, bool) or not isinstance(x, (Real, np.floating, np.integer)):
        raise InputError(f"{name}: expected a real number, got {type(x).__name__}")
    v = float(x)
    if not np.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        want = "non-negative" if allow_zero else "positive"
        raise InputError(f"{name}: expected a finite {want} number, got {v!r}")
    return v


def as_sigma(sigma, n: int, name: str = "sigma") -> np.ndarray:
    """Per-point noise standard deviation as a new ``(n,)`` float64 array of positive values.

    ``sigma`` may be a scalar (broadcast) or an array of length ``n``.
    """
    a = _as_float_array(sigma, name)
    if a.ndim == 0:
        a = np.full(n, float(a))
    if a.shape != (n,):
        raise InputError(f"{name}: expected a scalar or shape ({n},), got shape {a.shape}")
    if n and (not np.isfinite(a).all() or (a <= 0).any()):
        raise InputError(f"{name}: every sigma must be finite and > 0 (min {np.nanmin(a) if a.size else 'n/a'})")
    return a


def as_directions(U, n: int, name: str = "toward") -> np.ndarray:
    """Per-point directions as a new ``(n, 3)`` float64 array of finite values (any length).

    ``U`` may also be a list of ``(n_i, 3)`` arrays (one per scan), stacked in order.
    """
    if isinstance(U, (list, tuple)):
        parts = [as_points(u, f"{name}[{i}]") for i, u in enumerate(U)]
        a = np.vstack(parts) if parts else np.zeros((0, 3))
    else:
        a = as_points(U, name)
    if a.shape[0] != n:
        raise InputError(f"{name}: expected {n} directions (one per point), got {a.shape[0]}")
    return a


def as_rng(rng) -> np.random.Generator:
    """A ``numpy.random.Generator`` from ``rng : Generator | int | None``.

    ``None`` gives fresh OS entropy; pass an int for reproducible results.  The global numpy
    random state is never used.
    """
    if isinstance(rng, np.random.Generator):
        return rng
    if rng is None or (isinstance(rng, Integral) and not isinstance(rng, bool)):
        return np.random.default_rng(rng)
    raise InputError(f"rng: expected numpy.random.Generator, int or None, got {type(rng).__name__}")


def finite_rows(P: np.ndarray) -> np.ndarray:
    """Boolean mask of the rows of ``P`` whose entries are all finite."""
    return np.isfinite(P).all(axis=1)
