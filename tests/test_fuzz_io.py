"""Fuzz the readers: corrupted small files either load (finite float64 output) or raise SurfkfError.

Fixed seed, a few hundred cases.  Corruptions: truncation at random offsets, random byte flips,
inserted bytes, and header edits (bigger/smaller counts, other types, other formats).  Any other
exception type, non-finite or mis-shaped output, or a case running longer than a few seconds
(a hang) fails the test.  Truncating a binary file whose every byte is claimed by its header
must always be detected.
"""

from __future__ import annotations

import contextlib
import json
import re
import signal
import threading
import zlib
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from surfkf.errors import SurfkfError
from surfkf.io import (
    Intrinsics,
    load_sequence,
    read_depth,
    read_mesh,
    read_points,
    write_depth_png,
    write_mesh_ply,
    write_points_ply,
)

SEED = 20240607
K = Intrinsics(width=6, height=5, fx=5.0, fy=5.0, cx=2.5, cy=2.0)
CASE_TIMEOUT_S = 5.0


class _Hang(Exception):
    pass


@contextlib.contextmanager
def _time_limit(seconds: float):
    """Abort a case that runs too long (a hang), where SIGALRM is usable (main thread, POSIX)."""
    if not hasattr(signal, "setitimer") or threading.current_thread() is not threading.main_thread():
        yield
        return

    def on_alarm(signum, frame):
        raise _Hang()

    old = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def _lzf_literals(data: bytes) -> bytes:
    """A valid LZF stream made of literal runs only (enough to exercise the decoder)."""
    out = bytearray()
    for i in range(0, len(data), 32):
        chunk = data[i:i + 32]
        out.append(len(chunk) - 1)
        out += chunk
    return bytes(out)


def _pcd(data_kind: str, P: np.ndarray) -> bytes:
    n = len(P)
    head = (f"# .PCD v0.7\nVERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 2\nTYPE F F F U\nCOUNT 1 1 1 1\n"
            f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data_kind}\n").encode()
    inten = np.arange(n, dtype="<u2")
    if data_kind == "ascii":
        return head + "".join(f"{a:.6g} {b:.6g} {c:.6g} {i}\n" for (a, b, c), i in zip(P, inten)).encode()
    P32 = P.astype("<f4")
    if data_kind == "binary":
        rec = np.zeros(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("i", "<u2")])
        rec["x"], rec["y"], rec["z"], rec["i"] = P32[:, 0], P32[:, 1], P32[:, 2], inten
        return head + rec.tobytes()
    raw = P32[:, 0].tobytes() + P32[:, 1].tobytes() + P32[:, 2].tobytes() + inten.tobytes()
    comp = _lzf_literals(raw)
    return head + np.array([len(comp), len(raw)], "<u4").tobytes() + comp


def _base_files(folder: Path) -> dict[str, tuple[bytes, str, bool]]:
    """name -> (bytes, reader kind, strictly-sized binary?)."""
    rng = np.random.default_rng(SEED)
    P = rng.normal(size=(6, 3))
    F = np.array([[0, 1, 2], [1, 2, 3], [3, 4, 5], [0, 4, 5]])
    out = {}
    write_mesh_ply(folder / "base_le.ply", P, F, {"variance": np.abs(P[:, 0])})
    out["mesh_le.ply"] = ((folder / "base_le.ply").read_bytes(), "mesh", True)
    write_mesh_ply(folder / "base_be.ply", P, F, format="binary_big_endian", coordinate_type="float")
    out["mesh_be.ply"] = ((folder / "base_be.ply").read_bytes(), "mesh", True)
    write_mesh_ply(folder / "base_a.ply", P, F, format="ascii")
    ascii_mesh = (folder / "base_a.ply").read_bytes().replace(
        b"end_header\n", b"element extra 2\nproperty list uchar float w\nend_header\n") + b"2 0.5 1.5\n0\n"
    out["mesh_ascii.ply"] = (ascii_mesh, "mesh", False)
    write_points_ply(folder / "base_p.ply", P, normals=P / np.linalg.norm(P, axis=1, keepdims=True))
    out["points_le.ply"] = ((folder / "base_p.ply").read_bytes(), "points", True)
    for kind in ("ascii", "binary", "binary_compressed"):
        out[f"cloud_{kind}.pcd"] = (_pcd(kind, P), "points", kind == "binary")
    quads = (b"ply\nformat binary_big_endian 1.0\nelement vertex 6\nproperty double x\nproperty double y\n"
             b"property double z\nelement face 2\nproperty list uchar int vertex_indices\nproperty uchar flag\n"
             b"end_header\n" + P.astype(">f8").tobytes()
             + np.array([3], "u1").tobytes() + np.array([0, 1, 2], ">i4").tobytes() + b"\x01"
             + np.array([4], "u1").tobytes() + np.array([1, 2, 3, 4], ">i4").tobytes() + b"\x02")
    out["mesh_quads.ply"] = (quads, "mesh", True)  # varying list lengths: the row-by-row path
    obj = "".join(f"v {float(a)!r} {float(b)!r} {float(c)!r}\n" for a, b, c in P) + "f 1 2 3\nf 2/2 3/3 4/4 5/5\nf -1 -2 -3\n"
    out["mesh.obj"] = (obj.encode(), "mesh", False)
    off = "OFF\n6 2 0\n" + "".join(f"{float(a)!r} {float(b)!r} {float(c)!r}\n" for a, b, c in P) + "3 0 1 2\n4 1 2 3 4\n"
    out["mesh.off"] = (off.encode(), "mesh_only", False)
    np.save(folder / "base.npy", P)
    out["arr.npy"] = ((folder / "base.npy").read_bytes(), "points", True)
    np.savez_compressed(folder / "base.npz", points=P)
    out["arr.npz"] = ((folder / "base.npz").read_bytes(), "points", False)
    out["pts.xyz"] = ("".join(f"{float(a)!r} {float(b)!r} {float(c)!r}\n" for a, b, c in P).encode(), "points", False)
    depth = rng.uniform(0.5, 2.0, size=(5, 6))
    depth[0, :2] = 0
    write_depth_png(folder / "base.png", depth, 1000.0)
    out["depth.png"] = ((folder / "base.png").read_bytes(), "depth", False)
    man = {"sensor": {"sigma": 0.001}, "frames": [
        {"points": "arr.npy", "pose": np.eye(4).tolist(), "time": 0.0},
        {"depth": "depth.png", "intrinsics": K.to_dict(), "depth_scale": 1000.0, "time": 1.0}]}
    out["seq.json"] = (json.dumps(man, indent=1).encode(), "sequence", False)
    return out


def _header_edit(data: bytes, rng) -> bytes:
    edits = [
        (rb"element (\w+) (\d+)", lambda m: b"element %s %d" % (m.group(1), int(m.group(2)) * int(rng.integers(2, 10**9)))),
        (rb"element (\w+) (\d+)", lambda m: b"element %s %d" % (m.group(1), max(0, int(m.group(2)) - 1))),
        (rb"property (float|double|uchar|int)", lambda m: b"property " + rng.choice([b"double", b"uchar", b"int", b"short", b"float"])),
        (rb"binary_little_endian|binary_big_endian|ascii", lambda m: rng.choice([b"ascii", b"binary_big_endian", b"binary_little_endian"])),
        (rb"POINTS (\d+)", lambda m: b"POINTS %d" % int(rng.integers(0, 10**10))),
        (rb"WIDTH (\d+)", lambda m: b"WIDTH %d" % int(rng.integers(0, 10**10))),
        (rb"SIZE 4 4 4 2", lambda m: rng.choice([b"SIZE 8 4 4 2", b"SIZE 4 4 4 8", b"SIZE 1 4 4 2", b"SIZE 4 4"])),
        (rb"TYPE F F F U", lambda m: rng.choice([b"TYPE F F F F", b"TYPE U F F U", b"TYPE F F F"])),
        (rb"'shape': \((\d+), (\d+)\)", lambda m: b"'shape': (%d, %d)" % (int(rng.integers(0, 10**6)), int(rng.integers(0, 5)))),
        (rb"'descr': '[^']*'", lambda m: rng.choice([b"'descr': '<f4'", b"'descr': '|O'", b"'descr': '>i8'", b"'descr': 'zz'"])),
        (rb"\"time\": 1.0", lambda m: rng.choice([b"\"time\": -1.0", b"\"time\": \"x\"", b"\"time\": NaN"])),
        (rb"\"sigma\": 0.001", lambda m: rng.choice([b"\"sigma\": 0", b"\"sigma\": null", b"\"sigma\": []"])),
        (rb"\"fx\": 5.0", lambda m: rng.choice([b"\"fx\": -5.0", b"\"fx\": 1e400", b"\"fy\": 5.0"])),
    ]
    applicable = [(pat, fn) for pat, fn in edits if re.search(pat, data[:4096])]
    if not applicable:
        return data
    pat, fn = applicable[int(rng.integers(len(applicable)))]
    matches = list(re.finditer(pat, data[:4096]))
    m = matches[int(rng.integers(len(matches)))]
    return data[:m.start()] + fn(m) + data[m.end():]


def _mutate(data: bytes, rng) -> tuple[str, bytes]:
    kind = ["truncate", "flip", "insert", "header"][int(rng.integers(4))]
    if kind == "truncate":
        return kind, data[: int(rng.integers(0, len(data)))]
    if kind == "flip":
        b = bytearray(data)
        for _ in range(int(rng.integers(1, 5))):
            i = int(rng.integers(len(b)))
            b[i] ^= int(rng.integers(1, 256))
        return kind, bytes(b)
    if kind == "insert":
        i = int(rng.integers(len(data) + 1))
        return kind, data[:i] + rng.bytes(int(rng.integers(1, 9))) + data[i:]
    return kind, _header_edit(data, rng)


def _check_points(ps, what):
    P = ps.points
    assert isinstance(P, np.ndarray) and P.dtype == np.float64 and P.ndim == 2 and P.shape[1] == 3, what
    assert np.isfinite(P).all(), what


def _run(path: Path, reader: str):
    if reader == "mesh":
        V, F = read_mesh(path)
        assert V.dtype == np.float64 and V.ndim == 2 and V.shape[1] == 3 and np.isfinite(V).all()
        assert F.dtype == np.int64 and F.ndim == 2 and F.shape[1] == 3
        assert F.size == 0 or (F.min() >= 0 and F.max() < len(V))
        if path.suffix == ".ply":
            _check_points(read_points(path), path)
    elif reader == "mesh_only":
        V, F = read_mesh(path)
        assert V.dtype == np.float64 and np.isfinite(V).all() and F.dtype == np.int64
        assert F.size == 0 or (F.min() >= 0 and F.max() < len(V))
    elif reader == "points":
        _check_points(read_points(path), path)
    elif reader == "depth":
        _check_points(read_depth(path, K, 1000.0), path)
    else:
        seq = load_sequence([path])
        for fr in seq:
            P = fr.load()
            assert P.dtype == np.float64 and P.shape[1:] == (3,) and np.isfinite(P).all()


def test_corrupted_files_load_or_raise_surfkf_error(tmp_path):
    rng = np.random.default_rng(SEED)
    base_dir = tmp_path / "base"
    base_dir.mkdir()
    bases = _base_files(base_dir)
    case_dir = tmp_path / "cases"
    case_dir.mkdir()
    # the manifest refers to these two; keep them intact so its own corruptions are what is tested
    (case_dir / "arr.npy").write_bytes(bases["arr.npy"][0])
    (case_dir / "depth.png").write_bytes(bases["depth.png"][0])
    for name, (data, reader, _) in bases.items():  # sanity: every pristine file loads
        f = case_dir / f"ok_{name}"
        f.write_bytes(data)
        _run(f, reader)

    outcomes: Counter = Counter()
    names = sorted(bases)
    n_cases = 600
    for case in range(n_cases):
        name = names[case % len(names)]
        data, reader, strict = bases[name]
        kind, bad = _mutate(data, rng)
        f = case_dir / (f"c{case}_{name}" if reader != "sequence" else f"c{case}.json")
        f.write_bytes(bad)
        what = f"case {case}: {kind} of {name} ({len(bad)}/{len(data)} bytes)"
        try:
            with _time_limit(CASE_TIMEOUT_S):
                _run(f, reader)
            outcome = "loaded"
        except SurfkfError:
            outcome = "error"
        except _Hang:
            pytest.fail(f"{what}: still running after {CASE_TIMEOUT_S} s")
        except Exception as exc:  # the contract under test: nothing else may escape
            pytest.fail(f"{what}: raised {type(exc).__name__}: {exc}")
        if strict and kind == "truncate":
            assert outcome == "error", f"{what}: a truncated binary file was accepted"
        outcomes[(kind, outcome)] += 1
        f.unlink()
    # The corruptions must actually bite: most truncations and header edits are rejected.
    assert outcomes[("truncate", "error")] > 0.8 * (outcomes[("truncate", "error")] + outcomes[("truncate", "loaded")])
    assert outcomes[("header", "error")] > 20
    assert sum(outcomes.values()) == n_cases


@pytest.mark.parametrize("name", ["mesh_le.ply", "mesh_quads.ply", "cloud_binary.pcd", "arr.npy"])
def test_every_truncation_of_a_binary_file_is_detected(tmp_path, name):
    data, reader, strict = _base_files(tmp_path)[name]
    assert strict
    f = tmp_path / f"cut_{name}"
    for cut in range(len(data)):
        f.write_bytes(data[:cut])
        with pytest.raises(SurfkfError):
            _run(f, reader)


def test_zlib_corruption_in_png_is_a_format_error(tmp_path):
    """Flip a byte inside the IDAT stream but fix the chunk CRC, so only zlib can notice."""
    from surfkf.errors import FormatError

    data = bytearray(_base_files(tmp_path)["depth.png"][0])
    i = data.index(b"IDAT")
    n = int.from_bytes(data[i - 4:i], "big")
    data[i + 4 + n // 2] ^= 0x55
    data[i + 4 + n:i + 8 + n] = zlib.crc32(bytes(data[i:i + 4 + n])).to_bytes(4, "big")
    f = tmp_path / "z.png"
    f.write_bytes(bytes(data))
    try:
        ps = read_depth(f, K, 1000.0)
    except FormatError as exc:
        assert "z.png" in str(exc)
    else:  # a flip that still decodes must give finite points
        _check_points(ps, f)
