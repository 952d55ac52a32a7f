"""Strict PCD (Point Cloud Library) reader: DATA ascii, binary and binary_compressed (LZF).

The header's POINTS x row size is checked against the file size before anything is allocated;
for ``binary_compressed`` the stored uncompressed size must equal it exactly and the compressed
size must fit in the file.  The ``VIEWPOINT`` (tx ty tz qw qx qy qz) is returned as metadata and
NOT applied to the points (PCL stores it alongside, not baked in).
"""

from __future__ import annotations

import io
import math
import os
import struct
from dataclasses import dataclass

import numpy as np

from ..errors import FormatError
from ._files import input_file, parse_guard

__all__ = ["PcdHeader", "read_pcd", "lzf_decompress", "MAX_POINTS"]

MAX_POINTS = 2_000_000_000
_MAX_HEADER_BYTES = 1 << 16
_KEYS = ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT", "POINTS", "DATA")


@dataclass(frozen=True)
class PcdHeader:
    fields: tuple[str, ...]
    sizes: tuple[int, ...]
    types: tuple[str, ...]
    counts: tuple[int, ...]
    width: int
    height: int
    viewpoint: tuple[float, ...]  # tx ty tz qw qx qy qz
    points: int
    data: str
    data_offset: int

    @property
    def row_bytes(self) -> int:
        return sum(s * c for s, c in zip(self.sizes, self.counts))


def _int(tok: str, key: str, path) -> int:
    if not tok.isdigit():
        raise FormatError(f"{path}: bad PCD header: {key} expects non-negative integers, got {tok!r}")
    return int(tok)


def _parse_header(head: bytes, path) -> PcdHeader:
    vals: dict[str, list[str]] = {}
    pos = 0
    data_offset = None
    while True:
        nl = head.find(b"\n", pos)
        if nl < 0:
            raise FormatError(f"{path}: PCD header has no DATA line (not a PCD file, or truncated)")
        raw = head[pos:nl]
        pos = nl + 1
        try:
            line = raw.decode("ascii").strip()
        except UnicodeDecodeError:
            raise FormatError(f"{path}: not a PCD file (non-ASCII header)") from None
        if not line or line.startswith("#"):
            continue
        tok = line.split()
        key = tok[0].upper()
        if key not in _KEYS:
            raise FormatError(f"{path}: bad PCD header: unknown keyword {tok[0]!r}")
        if key in vals:
            raise FormatError(f"{path}: bad PCD header: {key} appears twice")
        vals[key] = tok[1:]
        if key == "DATA":
            data_offset = pos
            break
    for key in ("FIELDS", "SIZE", "TYPE", "WIDTH", "DATA"):
        if key not in vals:
            raise FormatError(f"{path}: bad PCD header: missing {key}")
    fields = tuple(vals["FIELDS"])
    nf = len(fields)
    if nf == 0 or len(set(fields)) != nf:
        raise FormatError(f"{path}: bad PCD header: FIELDS must list distinct names")
    sizes = tuple(_int(t, "SIZE", path) for t in vals["SIZE"])
    types = tuple(t.upper() for t in vals["TYPE"])
    counts = tuple(_int(t, "COUNT", path) for t in vals.get("COUNT", ["1"] * nf))
    for key, seq in (("SIZE", sizes), ("TYPE", types), ("COUNT", counts)):
        if len(seq) != nf:
            raise FormatError(f"{path}: bad PCD header: {key} has {len(seq)} entries for {nf} FIELDS")
    for f, s, t, c in zip(fields, sizes, types, counts):
        ok = (t == "F" and s in (4, 8)) or (t in ("U", "I") and s in (1, 2, 4, 8))
        if not ok:
            raise FormatError(f"{path}: bad PCD header: field {f!r} has unsupported TYPE {t} SIZE {s}")
        if c < 1 or c > 1 << 20:
            raise FormatError(f"{path}: bad PCD header: field {f!r} has COUNT {c}")
    if len(vals["WIDTH"]) != 1:
        raise FormatError(f"{path}: bad PCD header: WIDTH takes one value")
    width = _int(vals["WIDTH"][0], "WIDTH", path)
    h = vals.get("HEIGHT", ["1"])
    if len(h) != 1:
        raise FormatError(f"{path}: bad PCD header: HEIGHT takes one value")
    height = _int(h[0], "HEIGHT", path)
    pts = vals.get("POINTS", [str(width * height)])
    if len(pts) != 1:
        raise FormatError(f"{path}: bad PCD header: POINTS takes one value")
    points = _int(pts[0], "POINTS", path)
    if points != width * height:
        raise FormatError(f"{path}: bad PCD header: POINTS {points} != WIDTH x HEIGHT = {width * height}")
    if points > MAX_POINTS:
        raise FormatError(f"{path}: PCD header claims {points} points (limit {MAX_POINTS})")
    vp = vals.get("VIEWPOINT", ["0", "0", "0", "1", "0", "0", "0"])
    try:
        viewpoint = tuple(float(v) for v in vp)
    except ValueError:
        raise FormatError(f"{path}: bad PCD header: VIEWPOINT must be 7 numbers") from None
    if len(viewpoint) != 7:
        raise FormatError(f"{path}: bad PCD header: VIEWPOINT must be 7 numbers")
    data = vals["DATA"]
    if len(data) != 1 or data[0].lower() not in ("ascii", "binary", "binary_compressed"):
        raise FormatError(f"{path}: bad PCD header: DATA must be ascii, binary or binary_compressed, got {data}")
    return PcdHeader(fields, sizes, types, counts, width, height, viewpoint, points, data[0].lower(), data_offset)


def _field_dtype(t: str, s: int) -> np.dtype:
    return np.dtype({"F": "<f", "U": "<u", "I": "<i"}[t] + str(s))


def read_pcd(path) -> tuple[dict[str, np.ndarray], PcdHeader]:
    """Read a PCD file.

    Returns
    -------
    fields : dict of str -> (points,) or (points, count) ndarray
        Every field in its stored dtype, in file order.
    header : PcdHeader

    Raises
    ------
    MissingInputError, FormatError
    """
    p = input_file(path, "PCD file")
    with parse_guard(p, "PCD"):
        size = os.path.getsize(p)
        with open(p, "rb") as f:
            head = f.read(_MAX_HEADER_BYTES)
            hdr = _parse_header(head, p)
            available = size - hdr.data_offset
            f.seek(hdr.data_offset)
            if hdr.data == "ascii":
                return _read_ascii(f, hdr, available, p), hdr
            if hdr.data == "binary":
                need = hdr.points * hdr.row_bytes
                if need > available:
                    raise FormatError(
                        f"{p}: PCD header claims {hdr.points} points x {hdr.row_bytes} bytes = {need} bytes "
                        f"but only {available} bytes follow the header (truncated file or lying header)"
                    )
                body = f.read(need)
                dt = np.dtype([(name, _field_dtype(t, s), (c,) if c > 1 else ())
                               for name, t, s, c in zip(hdr.fields, hdr.types, hdr.sizes, hdr.counts)])
                rec = np.frombuffer(body, dtype=dt, count=hdr.points)
                return {name: rec[name] for name in hdr.fields}, hdr
            return _read_compressed(f, hdr, available, p), hdr


def _read_ascii(f, hdr: PcdHeader, available: int, p) -> dict[str, np.ndarray]:
    ncol = sum(hdr.counts)
    if hdr.points * 2 * ncol - 1 > available:
        raise FormatError(
            f"{p}: PCD header claims {hdr.points} points of {ncol} values but only {available} bytes "
            f"follow the header (truncated file or lying header)"
        )
    body = f.read()
    if hdr.points == 0:
        table = np.zeros((0, ncol))
    else:
        try:
            table = np.loadtxt(io.BytesIO(body), dtype=np.float64, ndmin=2, comments=None)
        except ValueError as exc:
            raise FormatError(f"{p}: bad PCD ascii data: {exc}") from None
    if table.shape != (hdr.points, ncol):
        raise FormatError(
            f"{p}: PCD header claims {hdr.points} points of {ncol} values, data has shape {table.shape}"
        )
    out, col = {}, 0
    for name, c in zip(hdr.fields, hdr.counts):
        out[name] = table[:, col] if c == 1 else table[:, col:col + c]
        col += c
    return out


def _read_compressed(f, hdr: PcdHeader, available: int, p) -> dict[str, np.ndarray]:
    if available < 8:
        raise FormatError(f"{p}: PCD binary_compressed data is truncated (no size words)")
    csize, usize = struct.unpack("<II", f.read(8))
    need = hdr.points * hdr.row_bytes
    if usize != need:
        raise FormatError(
            f"{p}: PCD binary_compressed says {usize} uncompressed bytes, header implies {need} "
            f"({hdr.points} points x {hdr.row_bytes} bytes)"
        )
    if csize > available - 8:
        raise FormatError(
            f"{p}: PCD binary_compressed claims {csize} compressed bytes, only {available - 8} present (truncated)"
        )
    raw = lzf_decompress(f.read(csize), usize, str(p)) if need else b""
    # Decompressed layout is field-major ("structure of arrays"): all x, then all y, ...
    out, off = {}, 0
    for name, t, s, c in zip(hdr.fields, hdr.types, hdr.sizes, hdr.counts):
        dt = _field_dtype(t, s)
        a = np.frombuffer(raw, dtype=dt, count=hdr.points * c, offset=off)
        out[name] = a.reshape(hdr.points, c) if c > 1 else a
        off += hdr.points * c * s
    return out


def lzf_decompress(src: bytes, out_len: int, where: str = "LZF data") -> bytes:
    """Decompress liblzf data (as used by PCL's binary_compressed) into exactly ``out_len`` bytes.

    Every literal run and back-reference is bounds-checked; a stream that would read or write
    outside its buffers, or that does not produce exactly ``out_len`` bytes, raises FormatError.
    """
    out = bytearray(out_len)
    ip = op = 0
    n = len(src)
    bad = lambda why: FormatError(f"{where}: corrupt LZF stream ({why})")  # noqa: E731
    while ip < n:
        ctrl = src[ip]
        ip += 1
        if ctrl < 32:  # literal run of ctrl + 1 bytes
            ln = ctrl + 1
            if ip + ln > n or op + ln > out_len:
                raise bad("literal run overruns")
            out[op:op + ln] = src[ip:ip + ln]
            ip += ln
            op += ln
            continue
        ln = ctrl >> 5
        if ln == 7:
            if ip >= n:
                raise bad("truncated length byte")
            ln += src[ip]
            ip += 1
        if ip >= n:
            raise bad("truncated offset byte")
        ref = op - ((ctrl & 0x1F) << 8) - 1 - src[ip]
        ip += 1
        ln += 2
        if ref < 0 or op + ln > out_len:
            raise bad("back-reference out of range")
        dist = op - ref
        if dist >= ln:
            out[op:op + ln] = out[ref:ref + ln]
        else:  # overlapping copy repeats the last `dist` bytes
            pat = bytes(out[ref:op])
            out[op:op + ln] = (pat * math.ceil(ln / dist))[:ln]
        op += ln
    if op != out_len:
        raise bad(f"produced {op} of {out_len} bytes")
    return bytes(out)
