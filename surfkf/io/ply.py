"""Strict PLY reader and writer (ascii, binary_little_endian, binary_big_endian).

Why our own parser: open3d's reader prints a warning and returns a partial cloud on a truncated
file, and like most readers it allocates whatever the header claims.  This one checks the claim
against the file size *before* allocating anything, reads the body with numpy (structured dtypes
for binary, ``np.loadtxt`` for ascii blocks), never reorders rows, and raises
:class:`~surfkf.errors.FormatError` naming the file and the problem.

Returned arrays: float properties as float64 (ascii values are parsed straight to float64, like
open3d, so a decimal in the file is not rounded to the declared float32), integer properties as
int64, list properties as :class:`PlyList`.  Elements that are not asked for are skipped without
being parsed (their row count / byte extent is still checked when a later element is read).
"""

from __future__ import annotations

import io
import os
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Iterable, Mapping, Sequence

import numpy as np

from ..errors import FormatError, InputError
from ._files import input_file, parse_guard

__all__ = [
    "PlyProperty",
    "PlyElement",
    "PlyHeader",
    "PlyList",
    "PlyData",
    "read_ply",
    "read_ply_header",
    "encode_ply",
    "MAX_ROWS",
    "MAX_HEADER_BYTES",
]

#: Largest element count accepted (a sanity limit well above any real scan).
MAX_ROWS = 2_000_000_000
#: A header longer than this is rejected (real headers are a few hundred bytes).
MAX_HEADER_BYTES = 1 << 20

_FORMATS = ("ascii", "binary_little_endian", "binary_big_endian")
_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip
_STRUCT = {"i1": "b", "u1": "B", "i2": "h", "u2": "H", "i4": "i", "u4": "I", "f4": "f", "f8": "d"}
#: numpy dtype -> PLY type name used when writing.
PLY_TYPE_NAMES = {"i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort",
                  "i4": "int", "u4": "uint", "f4": "float", "f8": "double"}  # fmt: skip


@dataclass(frozen=True)
class PlyProperty:
    """One property of an element; ``count_type`` is set for list properties."""

    name: str
    type: str  # numpy type code without byte order: 'f4', 'i4', 'u1', ...
    count_type: str | None = None

    @property
    def is_list(self) -> bool:
        return self.count_type is not None


@dataclass(frozen=True)
class PlyElement:
    name: str
    count: int
    properties: tuple[PlyProperty, ...]

    @property
    def has_lists(self) -> bool:
        return any(p.is_list for p in self.properties)

    def min_row_bytes(self) -> int:
        """Bytes of one binary row when every list is empty (a lower bound)."""
        return sum(np.dtype(p.count_type if p.is_list else p.type).itemsize for p in self.properties)


@dataclass(frozen=True)
class PlyHeader:
    format: str
    elements: tuple[PlyElement, ...]
    comments: tuple[str, ...]
    data_offset: int  # byte offset of the body

    def element(self, name: str) -> PlyElement | None:
        for e in self.elements:
            if e.name == name:
                return e
        return None


@dataclass(frozen=True)
class PlyList:
    """A list property: row ``i`` holds ``values[offsets[i]:offsets[i+1]]``.

    Attributes
    ----------
    counts : (n,) int64
    values : (counts.sum(),) float64 or int64
    """

    counts: np.ndarray
    values: np.ndarray

    def width(self) -> int | None:
        """The common list length, or None when rows differ (or there are no rows)."""
        if self.counts.size == 0:
            return None
        k = int(self.counts[0])
        return k if bool((self.counts == k).all()) else None

    def as_matrix(self) -> np.ndarray:
        """``(n, k)`` view of uniform lists; raises ``ValueError`` when lengths differ."""
        k = self.width()
        if k is None:
            if self.counts.size == 0:
                return self.values.reshape(0, 0)
            raise ValueError("list lengths differ between rows")
        return self.values.reshape(self.counts.size, k)


@dataclass(frozen=True)
class PlyData:
    header: PlyHeader
    path: Path
    elements: dict[str, dict[str, np.ndarray | PlyList]] = field(default_factory=dict)


# --------------------------------------------------------------------------------------- header


def _header_error(path, lineno: int, msg: str) -> FormatError:
    return FormatError(f"{path}: bad PLY header, line {lineno}: {msg}")


def _parse_header(head: bytes, path, file_size: int) -> PlyHeader:
    if not head.startswith(b"ply"):
        raise FormatError(f"{path}: not a PLY file (does not start with 'ply')")
    lines: list[bytes] = []
    pos = 0
    while True:
        nl = head.find(b"\n", pos)
        line = head[pos:] if nl < 0 else head[pos:nl]
        if line.strip() == b"end_header":
            data_offset = len(head) if nl < 0 else nl + 1
            break
        if nl < 0:
            if len(head) >= MAX_HEADER_BYTES:
                raise FormatError(f"{path}: PLY header longer than {MAX_HEADER_BYTES} bytes or no 'end_header'")
            raise FormatError(f"{path}: PLY header has no 'end_header' line (truncated file?)")
        lines.append(line)
        pos = nl + 1
    if nl < 0 and file_size > len(head):  # 'end_header' cut at the read limit
        raise FormatError(f"{path}: PLY header longer than {MAX_HEADER_BYTES} bytes")

    fmt = None
    comments: list[str] = []
    elements: list[tuple[str, int, list[PlyProperty]]] = []
    for lineno, raw in enumerate(lines, start=1):
        try:
            text = raw.decode("ascii").strip()
        except UnicodeDecodeError:
            raise _header_error(path, lineno, "non-ASCII bytes") from None
        tok = text.split()
        if lineno == 1:
            if tok != ["ply"]:
                raise _header_error(path, 1, "first line must be 'ply'")
            continue
        if not tok:
            continue
        kw = tok[0]
        if kw in ("comment", "obj_info"):
            comments.append(text[len(kw):].strip())
        elif kw == "format":
            if fmt is not None:
                raise _header_error(path, lineno, "second 'format' line")
            if len(tok) != 3 or tok[1] not in _FORMATS:
                raise _header_error(path, lineno, f"expected 'format <{'|'.join(_FORMATS)}> 1.0', got {text!r}")
            if elements:
                raise _header_error(path, lineno, "'format' must come before the elements")
            fmt = tok[1]
        elif kw == "element":
            if len(tok) != 3 or not tok[2].isdigit():
                raise _header_error(path, lineno, f"expected 'element <name> <count>', got {text!r}")
            count = int(tok[2])
            if count > MAX_ROWS:
                raise _header_error(path, lineno, f"element '{tok[1]}' claims {count} rows (limit {MAX_ROWS})")
            if any(e[0] == tok[1] for e in elements):
                raise _header_error(path, lineno, f"element '{tok[1]}' declared twice")
            elements.append((tok[1], count, []))
        elif kw == "property":
            if not elements:
                raise _header_error(path, lineno, "'property' before any 'element'")
            props = elements[-1][2]
            if len(tok) == 5 and tok[1] == "list":
                ct, vt, name = tok[2], tok[3], tok[4]
                if ct not in _TYPES or _TYPES[ct][0] not in "iu":
                    raise _header_error(path, lineno, f"list count type must be an integer type, got {ct!r}")
                if vt not in _TYPES:
                    raise _header_error(path, lineno, f"unknown type {vt!r}")
                prop = PlyProperty(name, _TYPES[vt], _TYPES[ct])
            elif len(tok) == 3 and tok[1] != "list":
                if tok[1] not in _TYPES:
                    raise _header_error(path, lineno, f"unknown type {tok[1]!r}")
                prop = PlyProperty(tok[2], _TYPES[tok[1]])
            else:
                raise _header_error(path, lineno, f"expected 'property <type> <name>' or "
                                    f"'property list <count type> <type> <name>', got {text!r}")
            if any(p.name == prop.name for p in props):
                raise _header_error(path, lineno, f"property '{prop.name}' declared twice")
            props.append(prop)
        else:
            raise _header_error(path, lineno, f"unknown keyword {kw!r}")
    if fmt is None:
        raise FormatError(f"{path}: PLY header has no 'format' line")
    els = []
    for name, count, props in elements:
        if count and not props:
            raise FormatError(f"{path}: PLY element '{name}' has {count} rows but no properties")
        els.append(PlyElement(name, count, tuple(props)))
    return PlyHeader(fmt, tuple(els), tuple(comments), data_offset)


def _check_claims(header: PlyHeader, available: int, path) -> None:
    """Fail fast, before allocating, when the header claims more data than the file holds."""
    if header.format == "ascii":
        # every row holds >= 1 token per property; each token needs >= 1 char plus a separator
        need = sum(e.count * 2 * len(e.properties) for e in header.elements) - 1
        unit = "characters"
    else:
        need = sum(e.count * e.min_row_bytes() for e in header.elements)
        unit = "bytes"
    if need > available:
        claims = ", ".join(f"{e.count} {e.name}" for e in header.elements)
        raise FormatError(
            f"{path}: PLY header claims {claims} rows, needing at least {need} {unit}, but only "
            f"{available} bytes follow the header (truncated file or lying header)"
        )


def read_ply_header(path) -> PlyHeader:
    """Parse and sanity-check only the header of the PLY file at ``path``."""
    p = input_file(path, "PLY file")
    with parse_guard(p, "PLY"):
        size = os.path.getsize(p)
        with open(p, "rb") as f:
            head = f.read(MAX_HEADER_BYTES)
        header = _parse_header(head, p, size)
        _check_claims(header, size - header.data_offset, p)
    return header


# ----------------------------------------------------------------------------------------- body


def read_ply(path, elements: Iterable[str] | None = None) -> PlyData:
    """Read a PLY file strictly.

    Parameters
    ----------
    path : str or os.PathLike
    elements : iterable of str, optional
        Names of the elements to parse (default: all).  Others are skipped unparsed.

    Returns
    -------
    PlyData
        ``data.elements[name][prop]`` is a ``(count,)`` float64/int64 array or a :class:`PlyList`.

    Raises
    ------
    MissingInputError
        No such file.
    FormatError
        Not PLY, bad header, header claims more rows than the file holds, a row with the wrong
        number of values, non-numeric values, ...
    """
    p = input_file(path, "PLY file")
    with parse_guard(p, "PLY"):
        size = os.path.getsize(p)
        with open(p, "rb") as f:
            head = f.read(MAX_HEADER_BYTES)
            header = _parse_header(head, p, size)
            _check_claims(header, size - header.data_offset, p)
            f.seek(header.data_offset)
            body = f.read()
        wanted = {e.name for e in header.elements} if elements is None else set(elements)
        if header.format == "ascii":
            out = _read_ascii(body, header, wanted, p)
        else:
            out = _read_binary(body, header, wanted, p, "<" if header.format == "binary_little_endian" else ">")
    return PlyData(header, p, out)


def _typed(values: np.ndarray, ptype: str, where: str) -> np.ndarray:
    """float64 for float properties; int64 (checked integral and in range) for integer ones."""
    if ptype[0] == "f":
        with np.errstate(invalid="ignore"):  # signalling NaNs in float32 data
            return np.ascontiguousarray(values, dtype=np.float64)
    if values.dtype.kind == "f":
        info = np.iinfo(np.dtype(ptype))
        ok = np.isfinite(values) & (values == np.round(values)) & (values >= info.min) & (values <= info.max)
        if not ok.all():
            bad = int(np.flatnonzero(~ok)[0])
            raise FormatError(f"{where}: value {values[bad]!r} is not a valid {PLY_TYPE_NAMES[ptype]}")
    return np.ascontiguousarray(values, dtype=np.int64)


def _data_lines(body: bytes) -> tuple[np.ndarray, np.ndarray]:
    """Start/end byte offsets of the non-blank lines of ``body`` (vectorised)."""
    buf = np.frombuffer(body, dtype=np.uint8)
    nl = np.flatnonzero(buf == 10)
    starts = np.concatenate(([0], nl + 1))
    ends = np.concatenate((nl, [buf.size]))
    lengths = ends - starts
    blank = lengths == 0
    # Only short lines can plausibly be whitespace-only; check those in one vectorised pass.
    # (A longer all-blank line is counted as a row and then fails to parse, with a clear message.)
    short = np.flatnonzero((lengths > 0) & (lengths <= 16))
    if short.size:
        j = np.arange(16)
        idx = np.minimum(starts[short, None] + j, buf.size - 1)
        c = buf[idx]
        ws = (c == 32) | (c == 9) | (c == 13) | (c == 11) | (c == 12)
        blank[short] = ~((~ws) & (j < lengths[short, None])).any(axis=1)
    keep = ~blank
    return starts[keep], ends[keep]


def _read_ascii(body: bytes, header: PlyHeader, wanted: set, path) -> dict:
    starts, ends = _data_lines(body)
    out: dict = {}
    row = 0
    last_needed = max((i for i, e in enumerate(header.elements) if e.name in wanted), default=-1)
    for i, el in enumerate(header.elements):
        if i > last_needed:
            break
        if row + el.count > starts.size:
            raise FormatError(
                f"{path}: PLY element '{el.name}' claims {el.count} rows but only {starts.size - row} "
                f"lines remain (truncated file or lying header)"
            )
        if el.name in wanted:
            block = body[starts[row]:ends[row + el.count - 1]] if el.count else b""
            out[el.name] = _parse_ascii_element(block, el, f"{path}: PLY element '{el.name}'")
        row += el.count
    return out


def _parse_ascii_element(block: bytes, el: PlyElement, where: str) -> dict:
    if el.count == 0:
        return {p.name: (PlyList(np.zeros(0, np.int64), np.zeros(0, np.float64 if p.type[0] == "f" else np.int64))
                         if p.is_list else np.zeros(0, np.float64 if p.type[0] == "f" else np.int64))
                for p in el.properties}
    table = None
    try:
        table = np.loadtxt(io.BytesIO(block), dtype=np.float64, ndmin=2, comments=None)
    except ValueError as exc:
        if not el.has_lists:
            raise FormatError(f"{where}: {exc} (rows counted from the element's first line)") from None
    if table is not None:
        if table.shape[0] != el.count:
            raise FormatError(f"{where}: expected {el.count} rows, parsed {table.shape[0]}")
        res = _split_columns(table, el, where)
        if res is not None:
            return res
        if not el.has_lists:
            raise FormatError(f"{where}: expected {len(el.properties)} values per row, got {table.shape[1]}")
    return _parse_ascii_rows(block, el, where)


def _split_columns(table: np.ndarray, el: PlyElement, where: str) -> dict | None:
    """Columns of a rectangular ascii table -> properties; None when lists vary in length."""
    out: dict = {}
    col = 0
    n = table.shape[0]
    for p in el.properties:
        if col >= table.shape[1]:
            return None
        if not p.is_list:
            out[p.name] = _typed(table[:, col], p.type, f"{where}, property '{p.name}'")
            col += 1
            continue
        counts = table[:, col]
        k = counts[0]
        if not (np.isfinite(k) and k >= 0 and k == int(k) and (counts == k).all()) or col + 1 + int(k) > table.shape[1]:
            return None
        k = int(k)
        vals = _typed(table[:, col + 1:col + 1 + k].reshape(-1), p.type, f"{where}, property '{p.name}'")
        out[p.name] = PlyList(np.full(n, k, np.int64), vals)
        col += 1 + k
    return out if col == table.shape[1] else None


def _parse_ascii_rows(block: bytes, el: PlyElement, where: str) -> dict:
    """Slow row-by-row path for lists of varying length."""
    scal: dict[str, list] = {p.name: [] for p in el.properties if not p.is_list}
    lcounts: dict[str, list] = {p.name: [] for p in el.properties if p.is_list}
    lvals: dict[str, list] = {p.name: [] for p in el.properties if p.is_list}
    r = -1
    for line in block.split(b"\n"):
        tok = line.split()
        if not tok:
            continue
        r += 1
        j = 0
        try:
            for p in el.properties:
                if not p.is_list:
                    scal[p.name].append(float(tok[j]))
                    j += 1
                else:
                    k = int(tok[j])
                    if k < 0:
                        raise FormatError(f"{where}, row {r}: negative list length {k}")
                    if j + 1 + k > len(tok):
                        raise FormatError(f"{where}, row {r}: list '{p.name}' claims {k} values, row has fewer")
                    lcounts[p.name].append(k)
                    lvals[p.name].extend(float(t) for t in tok[j + 1:j + 1 + k])
                    j += 1 + k
        except IndexError:
            raise FormatError(f"{where}, row {r}: too few values") from None
        except ValueError as exc:
            raise FormatError(f"{where}, row {r}: {exc}") from None
        if j != len(tok):
            raise FormatError(f"{where}, row {r}: {len(tok) - j} values more than the header declares")
    if r + 1 != el.count:
        raise FormatError(f"{where}: expected {el.count} rows, parsed {r + 1}")
    out: dict = {}
    for p in el.properties:
        w = f"{where}, property '{p.name}'"
        if p.is_list:
            out[p.name] = PlyList(np.asarray(lcounts[p.name], np.int64),
                                  _typed(np.asarray(lvals[p.name], np.float64), p.type, w))
        else:
            out[p.name] = _typed(np.asarray(scal[p.name], np.float64), p.type, w)
    return out


def _read_binary(body: bytes, header: PlyHeader, wanted: set, path, endian: str) -> dict:
    out: dict = {}
    off = 0
    last_needed = max((i for i, e in enumerate(header.elements) if e.name in wanted), default=-1)
    for i, el in enumerate(header.elements):
        if i > last_needed:
            break
        where = f"{path}: PLY element '{el.name}'"
        data, off = _binary_element(body, off, el, endian, where)
        if el.name in wanted:
            out[el.name] = data
    return out


def _truncated(where: str, row: int | None = None) -> FormatError:
    at = "" if row is None else f" at row {row}"
    return FormatError(f"{where}: file ends{at} before the data the header declares (truncated)")


def _binary_element(body: bytes, off: int, el: PlyElement, endian: str, where: str):
    nat = lambda t: np.dtype(t).newbyteorder(endian)  # noqa: E731
    if not el.has_lists:
        dt = np.dtype([(f"f{j}", nat(p.type)) for j, p in enumerate(el.properties)])
        nbytes = el.count * dt.itemsize
        if off + nbytes > len(body):
            raise _truncated(where)
        arr = np.frombuffer(body, dtype=dt, count=el.count, offset=off)
        return {p.name: _typed(arr[f"f{j}"], p.type, where) for j, p in enumerate(el.properties)}, off + nbytes
    if el.count == 0:
        return _parse_ascii_element(b"", el, where), off

    # Fast path: assume every row's lists have the lengths of row 0 (true for triangle meshes).
    ks = []
    o = off
    for p in el.properties:
        if p.is_list:
            cdt = nat(p.count_type)
            if o + cdt.itemsize > len(body):
                raise _truncated(where, 0)
            k = int(np.frombuffer(body, cdt, 1, o)[0])
            if k < 0:
                raise FormatError(f"{where}, row 0: negative list length {k}")
            ks.append(k)
            o += cdt.itemsize + k * np.dtype(p.type).itemsize
        else:
            o += np.dtype(p.type).itemsize
    fields = []
    kit = iter(ks)
    for j, p in enumerate(el.properties):
        if p.is_list:
            fields += [(f"n{j}", nat(p.count_type)), (f"v{j}", nat(p.type), (next(kit),))]
        else:
            fields.append((f"f{j}", nat(p.type)))
    dt = np.dtype(fields)
    if off + el.count * dt.itemsize <= len(body):
        arr = np.frombuffer(body, dtype=dt, count=el.count, offset=off)
        kit = iter(ks)
        uniform = all((arr[f"n{j}"] == next(kit)).all() for j, p in enumerate(el.properties) if p.is_list)
        if uniform:
            res = {}
            kit = iter(ks)
            for j, p in enumerate(el.properties):
                w = f"{where}, property '{p.name}'"
                if p.is_list:
                    res[p.name] = PlyList(np.full(el.count, next(kit), np.int64), _typed(arr[f"v{j}"].reshape(-1), p.type, w))
                else:
                    res[p.name] = _typed(arr[f"f{j}"], p.type, w)
            return res, off + el.count * dt.itemsize
    return _binary_rows(body, off, el, endian, where)


def _binary_rows(body: bytes, off: int, el: PlyElement, endian: str, where: str):
    """Slow row-by-row path for lists of varying length; every read is bounds-checked."""
    n_body = len(body)
    plan = []
    for p in el.properties:
        if p.is_list:
            cs = struct.Struct(endian + _STRUCT[p.count_type])
            plan.append((p, cs, np.dtype(p.type).itemsize))
        else:
            plan.append((p, struct.Struct(endian + _STRUCT[p.type]), 0))
    scal = {p.name: [] for p in el.properties if not p.is_list}
    counts = {p.name: [] for p in el.properties if p.is_list}
    chunks = {p.name: [] for p in el.properties if p.is_list}
    for r in range(el.count):
        for p, st, isz in plan:
            if off + st.size > n_body:
                raise _truncated(where, r)
            (v,) = st.unpack_from(body, off)
            off += st.size
            if isz == 0:
                scal[p.name].append(v)
                continue
            if v < 0:
                raise FormatError(f"{where}, row {r}: negative list length {v}")
            end = off + v * isz
            if end > n_body:
                raise _truncated(where, r)
            counts[p.name].append(v)
            chunks[p.name].append(body[off:end])
            off = end
    res = {}
    for p in el.properties:
        w = f"{where}, property '{p.name}'"
        if p.is_list:
            vals = np.frombuffer(b"".join(chunks[p.name]), np.dtype(p.type).newbyteorder(endian))
            res[p.name] = PlyList(np.asarray(counts[p.name], np.int64), _typed(vals, p.type, w))
        else:
            res[p.name] = _typed(np.asarray(scal[p.name], np.dtype(p.type)), p.type, w)
    return res, off


# -------------------------------------------------------------------------------------- writing


def encode_ply(
    f: IO[bytes],
    vertex_columns: Sequence[tuple[str, np.ndarray]],
    faces: np.ndarray | None = None,
    *,
    format: str = "binary_little_endian",
    comments: Sequence[str] = (),
) -> None:
    """Write a PLY with a ``vertex`` element and optionally triangle ``face`` s to ``f``.

    Parameters
    ----------
    f : binary file object
    vertex_columns : sequence of (name, (n,) array)
        Vertex properties in file order; each array's dtype (one of int8..uint32, float32,
        float64) becomes the PLY type.
    faces : (m, 3) integer array, optional
        Written as ``property list uchar int vertex_indices``.  Omit for a point cloud.
    format : {'binary_little_endian', 'binary_big_endian', 'ascii'}
        ascii writes float64 with 17 significant digits, so values round-trip exactly.
    comments : sequence of str
        Header comment lines (no newlines).

    Notes
    -----
    No validation of geometry here: callers (:mod:`surfkf.io.writers`) validate once.
    """
    if format not in _FORMATS:
        raise InputError(f"PLY format must be one of {_FORMATS}, got {format!r}")
    n = len(vertex_columns[0][1]) if vertex_columns else 0
    lines = ["ply", f"format {format} 1.0"]
    for c in comments:
        if "\n" in c or "\r" in c:
            raise InputError("PLY comments must not contain newlines")
        lines.append(f"comment {c}")
    lines.append(f"element vertex {n}")
    for name, col in vertex_columns:
        lines.append(f"property {PLY_TYPE_NAMES[col.dtype.str[1:]]} {name}")
    m = 0 if faces is None else faces.shape[0]
    if faces is not None:
        lines += [f"element face {m}", "property list uchar int vertex_indices"]
    lines.append("end_header")
    f.write(("\n".join(lines) + "\n").encode("ascii"))
    if format == "ascii":
        _encode_ascii(f, vertex_columns, faces, n)
        return
    e = "<" if format == "binary_little_endian" else ">"
    if vertex_columns:
        dt = np.dtype([(f"f{j}", c.dtype.newbyteorder(e)) for j, (_, c) in enumerate(vertex_columns)])
        rec = np.empty(n, dtype=dt)
        for j, (_, c) in enumerate(vertex_columns):
            rec[f"f{j}"] = c
        f.write(rec.tobytes())
    if faces is not None:
        rec = np.empty(m, dtype=[("n", "u1"), ("v", e + "i4", (3,))])
        rec["n"] = 3
        rec["v"] = faces
        f.write(rec.tobytes())


def _encode_ascii(f, vertex_columns, faces, n) -> None:
    if n:
        fmts = ["%.17g" if c.dtype.kind == "f" else "%d" for _, c in vertex_columns]
        table = np.column_stack([c.astype(np.float64 if c.dtype.kind == "f" else np.int64) for _, c in vertex_columns])
        buf = io.StringIO()
        np.savetxt(buf, table, fmt=fmts, delimiter=" ")
        f.write(buf.getvalue().encode("ascii"))
    if faces is not None and faces.shape[0]:
        buf = io.StringIO()
        np.savetxt(buf, np.column_stack([np.full(faces.shape[0], 3), faces]), fmt="%d", delimiter=" ")
        f.write(buf.getvalue().encode("ascii"))


def vertex_table(data: PlyData, where: str) -> Mapping[str, np.ndarray | PlyList]:
    """The parsed ``vertex`` element of ``data`` or a FormatError."""
    if "vertex" not in data.elements:
        raise FormatError(f"{where}: PLY file has no 'vertex' element")
    return data.elements["vertex"]
