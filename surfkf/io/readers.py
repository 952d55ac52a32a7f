"""Point-cloud and mesh readers: one entry point per kind, one validation path, typed errors.

``read_points`` dispatches on the extension (.ply .pcd .xyz .txt .npy .npz), ``read_depth``
back-projects a 16-bit depth PNG, ``read_mesh`` / ``read_mesh_data`` read PLY, OBJ and OFF
meshes without ever reordering or merging vertices (a vertex index is a state index in surfkf).

Every reader returns float64 arrays and raises :class:`~surfkf.errors.MissingInputError` (no
such file) or :class:`~surfkf.errors.FormatError` (anything wrong with the bytes) with a message
that starts with the file's path.
"""

from __future__ import annotations

import io
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import FormatError, InputError
from ..validate import as_faces
from ._files import input_file, parse_guard, suffix
from .depth import Intrinsics, backproject, read_depth_png
from .npy import read_npy, read_npz
from .pcd import read_pcd
from .ply import PlyList, read_ply, vertex_table

__all__ = [
    "PointSet",
    "MeshData",
    "POINT_EXTENSIONS",
    "MESH_EXTENSIONS",
    "read_points",
    "read_depth",
    "read_mesh",
    "read_mesh_data",
]

#: Extensions ``read_points`` understands (lower case).
POINT_EXTENSIONS = (".ply", ".pcd", ".xyz", ".txt", ".npy", ".npz")
#: Extensions ``read_mesh`` understands.
MESH_EXTENSIONS = (".ply", ".obj", ".off")


@dataclass(frozen=True)
class PointSet:
    """Points read from one file.

    Attributes
    ----------
    points : (n, 3) float64
        Finite coordinates in the file's (sensor) frame, in file order minus dropped rows.
    normals : (n, 3) float64 or None
        Per-point normals when the file has them (passed through unchecked).
    n_dropped_nonfinite : int
        Rows with a NaN/inf coordinate that were dropped (invalid pixels of organized clouds).
    source : Path or None
    uv : (n, 2) int64 or None
        Pixel (column, row) of every point, for depth images.
    meta : dict
        Format-specific extras, e.g. ``{'viewpoint': (tx, ty, tz, qw, qx, qy, qz)}`` for PCD.
    """

    points: np.ndarray
    normals: np.ndarray | None
    n_dropped_nonfinite: int
    source: Path | None
    uv: np.ndarray | None = None
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return self.points.shape[0]


@dataclass(frozen=True)
class MeshData:
    """A triangle mesh exactly as stored: ``V : (n, 3) float64``, ``F : (m, 3) int64``."""

    V: np.ndarray
    F: np.ndarray
    vertex_properties: dict[str, np.ndarray]
    source: Path | None


def _point_set(P, normals, source: Path, *, uv=None, meta=None) -> PointSet:
    """The single validation path of every point reader: (n,3) float64, non-finite rows dropped."""
    with np.errstate(invalid="ignore"):  # widening a signalling-NaN float32 warns; it is dropped below
        P = np.asarray(P, dtype=np.float64)
        if normals is not None:
            normals = np.asarray(normals, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3:
        raise FormatError(f"{source}: expected points of shape (n, 3), got {P.shape}")
    keep = np.isfinite(P).all(axis=1)
    n_drop = int(P.shape[0] - keep.sum())
    sel = (lambda a: np.array(a[keep], dtype=a.dtype)) if n_drop else (lambda a: np.array(a, copy=True))
    P = sel(P).astype(np.float64, copy=False)
    if normals is not None:
        normals = sel(normals)
    if uv is not None:
        uv = sel(np.asarray(uv, dtype=np.int64))
    return PointSet(P, normals, n_drop, source, uv, dict(meta or {}))


def read_points(path) -> PointSet:
    """Read a point cloud (.ply .pcd .xyz .txt .npy .npz) in its own frame.

    Parameters
    ----------
    path : str or os.PathLike

    Returns
    -------
    PointSet
        An empty file (zero points) gives ``points`` of shape ``(0, 3)``.

    Raises
    ------
    MissingInputError
        No such file.
    FormatError
        Unsupported extension, corrupt/truncated file, header that claims more data than the
        file holds, wrong array shape (npy/npz), fewer than 3 columns (xyz/txt).

    Notes
    -----
    ``.xyz``/``.txt``: whitespace- or comma-separated, 3 or more columns, the first 3 used,
    ``#`` starts a comment.  ``.npy``: an ``(n, 3)`` numeric array.  ``.npz``: key ``'points'``
    (and optional ``'normals'``), or its single array.  Pickled data is never loaded.
    """
    p = input_file(path, "point-cloud file")
    ext = suffix(p)
    if ext == ".ply":
        return _read_ply_points(p)
    if ext == ".pcd":
        return _read_pcd_points(p)
    if ext in (".xyz", ".txt"):
        return _read_xyz(p)
    if ext == ".npy":
        return _point_set(_numeric_points(read_npy(p), str(p)), None, p)
    if ext == ".npz":
        return _read_npz_points(p)
    if ext == ".png":
        raise FormatError(f"{p}: a depth image needs intrinsics and depth_scale; use read_depth() or a manifest")
    raise FormatError(f"{p}: unsupported point-cloud extension {ext or '(none)'!r}; expected one of {POINT_EXTENSIONS}")


def _xyz_columns(table, names, where: str):
    missing = [n for n in names if n not in table]
    if missing:
        raise FormatError(f"{where}: no {'/'.join(missing)} propert{'y' if len(missing) == 1 else 'ies'} "
                          f"(has {sorted(table)})")
    cols = [table[n] for n in names]
    if any(isinstance(c, PlyList) or np.ndim(c) != 1 for c in cols):
        raise FormatError(f"{where}: properties {names} must be scalars")
    return np.column_stack(cols) if cols[0].size else np.zeros((0, len(names)))


def _read_ply_points(p: Path) -> PointSet:
    data = read_ply(p, elements=["vertex"])
    vt = vertex_table(data, str(p))
    P = _xyz_columns(vt, ["x", "y", "z"], f"{p}: PLY vertex element")
    N = _xyz_columns(vt, ["nx", "ny", "nz"], str(p)) if all(k in vt for k in ("nx", "ny", "nz")) else None
    return _point_set(P, N, p)


def _read_pcd_points(p: Path) -> PointSet:
    fields, hdr = read_pcd(p)
    P = _xyz_columns(fields, ["x", "y", "z"], f"{p}: PCD")
    names = ["normal_x", "normal_y", "normal_z"]
    N = _xyz_columns(fields, names, str(p)) if all(k in fields for k in names) else None
    meta = {"viewpoint": hdr.viewpoint, "width": hdr.width, "height": hdr.height}
    return _point_set(P, N, p, meta=meta)


_DATA_LINE = re.compile(rb"^[ \t\r\f\v]*[^#\s]", re.M)


def _read_xyz(p: Path) -> PointSet:
    with parse_guard(p, "text point"):
        data = p.read_bytes()
        if b"\0" in data:
            raise FormatError(f"{p}: binary data in a text point file")
        if not _DATA_LINE.search(data):
            return _point_set(np.zeros((0, 3)), None, p)
        try:
            table = np.loadtxt(io.BytesIO(data.replace(b",", b" ")), dtype=np.float64, usecols=(0, 1, 2),
                               ndmin=2, comments="#")
        except ValueError as exc:
            raise FormatError(f"{p}: expected 3 or more numeric columns per line ({exc})") from None
    return _point_set(table, None, p)


def _numeric_points(a: np.ndarray, where: str) -> np.ndarray:
    if a.dtype.kind not in "fiu":
        raise FormatError(f"{where}: expected a numeric (n, 3) array, got dtype {a.dtype}")
    if a.ndim == 1 and a.size == 0:
        return np.zeros((0, 3))
    if a.ndim != 2 or a.shape[1] != 3:
        raise FormatError(f"{where}: expected an array of shape (n, 3), got shape {a.shape}")
    return a


def _read_npz_points(p: Path) -> PointSet:
    import zipfile

    with parse_guard(p, ".npz"):
        with zipfile.ZipFile(p) as zf:
            keys = [n[:-4] for n in zf.namelist() if n.endswith(".npy")]
    if "points" in keys:
        take = ["points"] + (["normals"] if "normals" in keys else [])
    elif len(keys) == 1:
        take = keys
    else:
        raise FormatError(f"{p}: .npz must hold an array named 'points' or exactly one array, has {keys}")
    arrs = read_npz(p, take)
    P = _numeric_points(arrs[take[0]], f"{p}[{take[0]}]")
    N = None
    if "normals" in arrs:
        N = _numeric_points(arrs["normals"], f"{p}[normals]")
        if N.shape != P.shape:
            raise FormatError(f"{p}: 'normals' has shape {N.shape}, 'points' has {P.shape}")
    return _point_set(P, N, p)


def read_depth(path, intrinsics: Intrinsics | dict, depth_scale: float) -> PointSet:
    """Back-project the 16-bit depth PNG at ``path`` to sensor-frame points.

    Parameters
    ----------
    path : str or os.PathLike
    intrinsics : Intrinsics or dict with width, height, fx, fy, cx, cy
    depth_scale : float
        Raw units per metre, > 0.

    Returns
    -------
    PointSet
        ``uv`` holds each point's pixel; ``meta['shape'] = (height, width)``.  Pixels with value
        0 are not points; an all-zero image gives an empty set.

    See Also
    --------
    surfkf.io.depth.backproject : the camera model.
    """
    K = intrinsics if isinstance(intrinsics, Intrinsics) else Intrinsics.from_dict(intrinsics)
    raw = read_depth_png(path, shape=(K.height, K.width))
    P, uv = backproject(raw, K, depth_scale)
    return _point_set(P, None, Path(path), uv=uv, meta={"shape": raw.shape})


# ----------------------------------------------------------------------------------------- meshes


def read_mesh(path) -> tuple[np.ndarray, np.ndarray]:
    """Read a triangle mesh (.ply .obj .off) exactly as stored.

    Returns
    -------
    V : (n, 3) float64
        Vertices in file order: never reordered, merged or dropped.
    F : (m, 3) int64
        Triangles; polygons are fan-triangulated (0, i, i+1) in place.  A PLY without a face
        element gives ``(0, 3)``.

    Raises
    ------
    MissingInputError, FormatError
        Also for non-finite vertices (they cannot be dropped without renumbering) and for
        face indices out of range or repeating a vertex.
    """
    m = read_mesh_data(path)
    return m.V, m.F


def read_mesh_data(path) -> MeshData:
    """Like :func:`read_mesh`, plus the PLY's other scalar vertex properties (e.g. 'variance')."""
    p = input_file(path, "mesh file")
    ext = suffix(p)
    if ext == ".ply":
        V, F, props = _read_ply_mesh(p)
    elif ext == ".obj":
        with parse_guard(p, "OBJ"):
            V, F = _read_obj(p)
        props = {}
    elif ext == ".off":
        with parse_guard(p, "OFF"):
            V, F = _read_off(p)
        props = {}
    else:
        raise FormatError(f"{p}: unsupported mesh extension {ext or '(none)'!r}; expected one of {MESH_EXTENSIONS}")
    with np.errstate(invalid="ignore"):
        V = np.asarray(V, dtype=np.float64).reshape(-1, 3)
    bad = ~np.isfinite(V).all(axis=1)
    if bad.any():
        raise FormatError(f"{p}: {int(bad.sum())} vertices have NaN/inf coordinates (first: vertex {int(np.flatnonzero(bad)[0])})")
    try:
        F = as_faces(np.asarray(F, dtype=np.int64).reshape(-1, 3), V.shape[0], name="faces")
    except InputError as exc:
        raise FormatError(f"{p}: {exc}") from None
    return MeshData(V, F, props, p)


def _fan(counts: np.ndarray, values: np.ndarray, where: str) -> np.ndarray:
    """Fan-triangulate polygons given as a flat index list; order of polygons preserved."""
    counts = np.asarray(counts, dtype=np.int64)
    if counts.size == 0:
        return np.zeros((0, 3), np.int64)
    if (counts < 3).any():
        i = int(np.flatnonzero(counts < 3)[0])
        raise FormatError(f"{where}: face {i} has {int(counts[i])} vertices (need >= 3)")
    if (counts == 3).all():
        return values.reshape(-1, 3)
    starts = np.concatenate(([0], np.cumsum(counts)[:-1]))
    ntri = counts - 2
    poly = np.repeat(np.arange(counts.size), ntri)
    k = np.arange(ntri.sum()) - np.repeat(np.cumsum(ntri) - ntri, ntri)  # 0..ntri-1 within polygon
    s = starts[poly]
    return np.column_stack([values[s], values[s + k + 1], values[s + k + 2]])


def _read_ply_mesh(p: Path):
    data = read_ply(p, elements=["vertex", "face"])
    vt = vertex_table(data, str(p))
    V = _xyz_columns(vt, ["x", "y", "z"], f"{p}: PLY vertex element")
    props = {k: v for k, v in vt.items() if k not in ("x", "y", "z") and not isinstance(v, PlyList)}
    F = np.zeros((0, 3), np.int64)
    if "face" in data.elements:
        ft = data.elements["face"]
        key = next((k for k in ("vertex_indices", "vertex_index") if k in ft), None)
        if key is None or not isinstance(ft[key], PlyList):
            raise FormatError(f"{p}: PLY face element has no 'vertex_indices' list (has {sorted(ft)})")
        lst = ft[key]
        if lst.values.dtype.kind != "i":
            raise FormatError(f"{p}: PLY face indices must be integers")
        F = _fan(lst.counts, lst.values, f"{p}: PLY")
    return V, F, props


def _obj_index(tok: str, nv: int, where: str) -> int:
    i = int(tok.split("/", 1)[0])
    if i == 0:
        raise FormatError(f"{where}: OBJ indices start at 1, got 0")
    return i - 1 if i > 0 else nv + i


def _read_obj(p: Path):
    V: list = []
    counts: list[int] = []
    idx: list[int] = []
    with open(p, "rb") as fh:
        for lineno, raw in enumerate(fh, start=1):
            tok = raw.split()
            if not tok or tok[0].startswith(b"#"):
                continue
            where = f"{p}: line {lineno}"
            try:
                if tok[0] == b"v":
                    if len(tok) < 4:
                        raise FormatError(f"{where}: vertex needs 3 coordinates")
                    V.append((float(tok[1]), float(tok[2]), float(tok[3])))
                elif tok[0] == b"f":
                    face = [_obj_index(t.decode("ascii"), len(V), where) for t in tok[1:]]
                    counts.append(len(face))
                    idx.extend(face)
            except ValueError as exc:
                raise FormatError(f"{where}: {exc}") from None
    F = _fan(np.asarray(counts, np.int64), np.asarray(idx, np.int64), f"{p}: OBJ")
    return np.asarray(V, np.float64).reshape(-1, 3), F


def _read_off(p: Path):
    lines = []
    with open(p, "rb") as fh:
        for lineno, raw in enumerate(fh, start=1):
            s = raw.split(b"#", 1)[0].split()
            if s:
                lines.append((lineno, s))
    if not lines or not lines[0][1][0] == b"OFF":
        raise FormatError(f"{p}: not an OFF file (first word must be 'OFF')")
    head = lines[0][1][1:]
    rest = lines[1:]
    if not head:
        if not rest:
            raise FormatError(f"{p}: OFF file has no vertex/face counts")
        head, rest = rest[0][1], rest[1:]
    if len(head) < 2 or not all(t.isdigit() for t in head[:3]):
        raise FormatError(f"{p}: OFF counts must be 'nv nf [ne]', got {b' '.join(head).decode('latin1')!r}")
    nv, nf = int(head[0]), int(head[1])
    if nv + nf > len(rest):
        raise FormatError(f"{p}: OFF header claims {nv} vertices and {nf} faces, file has {len(rest)} lines (truncated)")
    try:
        V = np.array([[float(t) for t in s[:3]] for _, s in rest[:nv]], dtype=np.float64).reshape(-1, 3)
    except ValueError as exc:
        raise FormatError(f"{p}: bad OFF vertex ({exc})") from None
    counts, idx = [], []
    for lineno, s in rest[nv:nv + nf]:
        try:
            k = int(s[0])
            face = [int(t) for t in s[1:1 + k]]
        except ValueError as exc:
            raise FormatError(f"{p}: line {lineno}: {exc}") from None
        if len(face) != k:
            raise FormatError(f"{p}: line {lineno}: face claims {k} vertices, has {len(face)}")
        counts.append(k)
        idx.extend(face)
    return V, _fan(np.asarray(counts, np.int64), np.asarray(idx, np.int64), f"{p}: OFF")
