"""Readers of surfkf.io: PLY, PCD, XYZ/TXT, NPY/NPZ, depth PNG, meshes; and their failures."""

from __future__ import annotations

import io
import struct
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from surfkf.errors import FormatError, InputError, MissingInputError, SurfkfError
from surfkf.io import (
    Intrinsics,
    backproject,
    read_depth,
    read_depth_png,
    read_mesh,
    read_mesh_data,
    read_pcd,
    read_ply,
    read_points,
    write_mesh_ply,
    write_png,
    write_points_ply,
)
from surfkf.io.pcd import lzf_decompress

BUNNY = Path(__file__).resolve().parents[2] / "shared" / "data" / "stanford_bunny"
needs_bunny = pytest.mark.skipif(not (BUNNY / "data" / "bun000.ply").exists(), reason="Stanford bunny data absent")


def _raises(exc_type, path, fn, *args, match=None, **kw):
    """Call fn, require exactly exc_type (a SurfkfError) and a message naming ``path``."""
    with pytest.raises(exc_type) as ei:
        fn(*args, **kw)
    assert isinstance(ei.value, SurfkfError)
    msg = str(ei.value)
    assert Path(path).name in msg, msg
    if match:
        assert match.lower() in msg.lower(), msg
    return msg


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


def _ascii_ply(P, faces=None, extra=""):
    lines = ["ply", "format ascii 1.0", "comment test", f"element vertex {len(P)}",
             "property float x", "property float y", "property float z"]
    if faces is not None:
        lines += [f"element face {len(faces)}", "property list uchar int vertex_indices"]
    lines += [extra] if extra else []
    lines.append("end_header")
    body = [" ".join(repr(float(v)) for v in p) for p in P]
    if faces is not None:
        body += [" ".join(str(int(v)) for v in [len(f), *f]) for f in faces]
    return ("\n".join(lines + body) + "\n").encode()


# ------------------------------------------------------------------------------------------ PLY


@pytest.mark.parametrize("fmt,endian", [("binary_little_endian", "<"), ("binary_big_endian", ">")])
def test_binary_ply_hand_built_with_extras(tmp_path, rng, fmt, endian):
    """Hand-built bytes (not our writer): float32 xyz, an extra uchar property, faces with a
    trailing per-face scalar, an extra element after the faces.  Values must come back exactly."""
    n, m = 7, 4
    P = rng.normal(size=(n, 3)).astype(np.float32)
    F = rng.integers(0, n, size=(m, 3))
    F[:, 1] = (F[:, 0] + 1) % n
    F[:, 2] = (F[:, 0] + 2) % n
    head = (f"ply\nformat {fmt} 1.0\nelement vertex {n}\nproperty float x\nproperty float y\n"
            f"property float z\nproperty uchar quality\nelement face {m}\n"
            f"property list uchar int vertex_indices\nproperty short flags\n"
            f"element extra 2\nproperty double w\nend_header\n").encode()
    vrec = np.zeros(n, dtype=[("x", endian + "f4"), ("y", endian + "f4"), ("z", endian + "f4"), ("q", "u1")])
    vrec["x"], vrec["y"], vrec["z"], vrec["q"] = P[:, 0], P[:, 1], P[:, 2], 7
    frec = np.zeros(m, dtype=[("n", "u1"), ("v", endian + "i4", (3,)), ("fl", endian + "i2")])
    frec["n"], frec["v"], frec["fl"] = 3, F, -5
    erec = np.array([1.5, 2.5], dtype=endian + "f8")
    path = tmp_path / "hand.ply"
    path.write_bytes(head + vrec.tobytes() + frec.tobytes() + erec.tobytes())

    ps = read_points(path)
    assert ps.points.dtype == np.float64 and ps.points.shape == (n, 3)
    np.testing.assert_array_equal(ps.points, P.astype(np.float64))
    V, F2 = read_mesh(path)
    np.testing.assert_array_equal(V, P.astype(np.float64))
    np.testing.assert_array_equal(F2, F)
    d = read_ply(path)
    np.testing.assert_array_equal(d.elements["extra"]["w"], [1.5, 2.5])
    np.testing.assert_array_equal(d.elements["face"]["flags"], -5)
    assert d.elements["vertex"]["quality"].dtype == np.int64


def test_ascii_ply_with_extra_properties_and_blank_lines(tmp_path):
    text = (b"ply\r\nformat ascii 1.0\r\nobj_info whatever 1\r\nelement vertex 3\r\nproperty double x\r\n"
            b"property double y\r\nproperty double z\r\nproperty double nx\r\nproperty double ny\r\n"
            b"property double nz\r\nproperty int label\r\nelement grid 4\r\nproperty list uchar int idx\r\n"
            b"end_header\r\n"
            b"0.1 0.2 0.3 0 0 1 5\r\n\r\n1e-3 -2 3.25 0 1 0 6\r\n4 5 6 1 0 0 7\r\n"
            b"0\r\n1 0\r\n2 1 2\r\n0\r\n\r\n")
    path = tmp_path / "a.ply"
    path.write_bytes(text)
    ps = read_points(path)
    np.testing.assert_array_equal(ps.points, [[0.1, 0.2, 0.3], [1e-3, -2, 3.25], [4, 5, 6]])
    np.testing.assert_array_equal(ps.normals, [[0, 0, 1], [0, 1, 0], [1, 0, 0]])
    g = read_ply(path).elements["grid"]["idx"]
    assert g.counts.tolist() == [0, 1, 2, 0] and g.values.tolist() == [0, 1, 2] and g.width() is None


def test_ascii_polygons_are_fan_triangulated_in_order(tmp_path):
    P = np.arange(15, dtype=float).reshape(5, 3)
    path = tmp_path / "quad.ply"
    path.write_bytes(_ascii_ply(P, faces=[[0, 1, 2, 3], [1, 2, 4]]))
    V, F = read_mesh(path)
    np.testing.assert_array_equal(V, P)
    assert F.tolist() == [[0, 1, 2], [0, 2, 3], [1, 2, 4]]


def test_binary_varying_lists_slow_path(tmp_path):
    """A binary face element mixing triangles and a quad goes through the row-by-row path."""
    P = np.arange(15, dtype=float).reshape(5, 3)
    head = b"ply\nformat binary_little_endian 1.0\nelement vertex 5\nproperty double x\nproperty double y\n" \
           b"property double z\nelement face 2\nproperty list uchar uint vertex_indices\nend_header\n"
    body = P.astype("<f8").tobytes() + struct.pack("<B3I", 3, 0, 1, 2) + struct.pack("<B4I", 4, 1, 2, 3, 4)
    path = tmp_path / "mixed.ply"
    path.write_bytes(head + body)
    V, F = read_mesh(path)
    assert F.tolist() == [[0, 1, 2], [1, 2, 3], [1, 3, 4]]
    path.write_bytes(head + body[:-2])
    _raises(FormatError, path, read_mesh, path, match="truncated")


@needs_bunny
def test_bunny_scan_matches_open3d_exactly():
    """Real scan (ascii, 'range_grid' extra element): our values equal Open3D's bit for bit."""
    import open3d as o3d

    f = BUNNY / "data" / "bun000.ply"
    ps = read_points(f)
    assert ps.points.shape == (40256, 3) and ps.n_dropped_nonfinite == 0
    np.testing.assert_array_equal(ps.points, np.asarray(o3d.io.read_point_cloud(str(f)).points))
    grid = read_ply(f).elements["range_grid"]["vertex_indices"]
    assert grid.counts.size == 400 * 512 and int(grid.counts.sum()) == 40256
    assert np.all(np.diff(grid.values) > 0)  # SOURCE.md: indices increase with the grid index


@needs_bunny
def test_bunny_reconstruction_matches_open3d_and_trimesh():
    import open3d as o3d
    import trimesh

    f = BUNNY / "reconstruction" / "bun_zipper.ply"
    md = read_mesh_data(f)
    assert md.V.shape == (35947, 3) and md.F.shape == (69451, 3)
    assert set(md.vertex_properties) == {"confidence", "intensity"}
    o = o3d.io.read_triangle_mesh(str(f))
    np.testing.assert_array_equal(md.V, np.asarray(o.vertices))
    np.testing.assert_array_equal(md.F, np.asarray(o.triangles))
    t = trimesh.load(f, process=False)
    np.testing.assert_array_equal(md.F, t.faces)
    # trimesh rounds ascii values to the declared float32; we (like Open3D) keep the decimal.
    np.testing.assert_array_equal(md.V.astype(np.float32), t.vertices.astype(np.float32))


def test_ply_bad_headers(tmp_path):
    good = _ascii_ply(np.zeros((2, 3)))
    cases = {
        "notply.ply": (b"plx\n" + good[4:], "not a PLY"),
        "nofmt.ply": (good.replace(b"format ascii 1.0\n", b""), "format"),
        "badfmt.ply": (good.replace(b"ascii", b"binary_middle_endian"), "format"),
        "badtype.ply": (good.replace(b"property float y", b"property flt y"), "unknown type"),
        "noend.ply": (good.replace(b"end_header", b"end_headr"), "end_header"),
        "negcount.ply": (good.replace(b"vertex 2", b"vertex -2"), "element"),
        "hugecount.ply": (good.replace(b"vertex 2", b"vertex 9000000000"), "limit"),
        "dupprop.ply": (good.replace(b"property float y", b"property float x"), "twice"),
        "keyword.ply": (good.replace(b"comment test", b"bogus line"), "unknown keyword"),
        "noxyz.ply": (good.replace(b"property float z", b"property float w"), "z"),
        "listcount.ply": (good.replace(b"property float z", b"property list float int z"), "count type"),
    }
    for name, (data, match) in cases.items():
        p = tmp_path / name
        p.write_bytes(data)
        _raises(FormatError, p, read_points, p, match=match)


def test_ply_ascii_row_problems(tmp_path):
    P = np.ones((3, 3))
    good = _ascii_ply(P)
    cases = {
        "short.ply": good.replace(b"1.0 1.0 1.0\n", b"1.0 1.0\n", 1),
        "text.ply": good.replace(b"1.0 1.0 1.0\n", b"1.0 abc 1.0\n", 1),
        "fewer.ply": good.replace(b"1.0 1.0 1.0\n", b"", 1),
        "long.ply": good.replace(b"1.0 1.0 1.0\n", b"1.0 1.0 1.0 1.0\n", 1),
    }
    for name, data in cases.items():
        p = tmp_path / name
        p.write_bytes(data)
        _raises(FormatError, p, read_points, p)
    p = tmp_path / "badface.ply"
    p.write_bytes(_ascii_ply(P, faces=[[0, 1, 5]]))
    _raises(FormatError, p, read_mesh, p, match="outside")
    p.write_bytes(_ascii_ply(P, faces=[[0, 1, 1]]))
    _raises(FormatError, p, read_mesh, p, match="repeat")
    p.write_bytes(_ascii_ply(P, faces=[[0, 1]]))
    _raises(FormatError, p, read_mesh, p, match="need >= 3")
    p.write_bytes(_ascii_ply([[0, 0, np.nan], [1, 0, 0], [0, 1, 0]], faces=[[0, 1, 2]]))
    _raises(FormatError, p, read_mesh, p, match="NaN")


def test_lying_binary_header_fails_before_allocating(tmp_path):
    """A header claiming 1.9e9 vertices in a 200-byte file: FormatError, and no big allocation."""
    path = tmp_path / "liar.ply"
    write_points_ply(path, np.zeros((3, 3)))
    data = path.read_bytes().replace(b"element vertex 3", b"element vertex 1900000000")
    path.write_bytes(data)
    tracemalloc.start()
    try:
        with pytest.raises(FormatError, match="lying header") as ei:
            read_points(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert "liar.ply" in str(ei.value)
    assert peak < 4 << 20, peak


def test_lying_ascii_header_fails_fast(tmp_path):
    path = tmp_path / "liar_ascii.ply"
    path.write_bytes(_ascii_ply(np.zeros((3, 3))).replace(b"vertex 3", b"vertex 1000000000"))
    _raises(FormatError, path, read_points, path, match="lying header")
    path.write_bytes(_ascii_ply(np.zeros((3, 3))).replace(b"vertex 3", b"vertex 5"))  # slightly more than present
    _raises(FormatError, path, read_points, path, match="truncated")


def test_truncated_binary_ply_every_offset_raises(tmp_path, rng):
    path = tmp_path / "m.ply"
    write_mesh_ply(path, rng.normal(size=(4, 3)), [[0, 1, 2], [0, 2, 3]])
    full = path.read_bytes()
    bad = tmp_path / "cut.ply"
    for cut in range(0, len(full)):
        bad.write_bytes(full[:cut])
        with pytest.raises(FormatError):
            read_mesh(bad)


def test_nonfinite_rows_are_dropped_and_counted(tmp_path):
    P = np.array([[0, 0, 0], [np.nan, 1, 1], [1, 2, 3], [np.inf, 0, 0], [4, 5, 6]], float)
    path = tmp_path / "nan.ply"
    path.write_bytes(_ascii_ply(P))
    ps = read_points(path)
    assert ps.n_dropped_nonfinite == 2
    np.testing.assert_array_equal(ps.points, P[[0, 2, 4]])
    np.save(tmp_path / "nan.npy", P)
    assert read_points(tmp_path / "nan.npy").n_dropped_nonfinite == 2


def test_empty_files_are_empty_point_sets(tmp_path):
    for name, write in [("e.ply", lambda p: write_points_ply(p, np.zeros((0, 3)))),
                        ("e.xyz", lambda p: p.write_text("# only a comment\n\n")),
                        ("e.npy", lambda p: np.save(p, np.zeros((0, 3))))]:
        p = tmp_path / name
        write(p)
        ps = read_points(p)
        assert ps.points.shape == (0, 3) and ps.points.dtype == np.float64


# ------------------------------------------------------------------------------------------ PCD


def test_pcd_from_open3d_all_encodings(tmp_path, rng):
    import open3d as o3d

    P = rng.normal(size=(50, 3))
    N = rng.normal(size=(50, 3))
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
    pc.normals = o3d.utility.Vector3dVector(N)
    for name, kw in [("a.pcd", dict(write_ascii=True)), ("b.pcd", {}), ("c.pcd", dict(compressed=True))]:
        f = tmp_path / name
        assert o3d.io.write_point_cloud(str(f), pc, **kw)
        ps = read_points(f)
        back = np.asarray(o3d.io.read_point_cloud(str(f)).points)
        np.testing.assert_array_equal(ps.points, back)  # exactly what open3d reads back
        np.testing.assert_allclose(ps.points, P, rtol=1e-6, atol=1e-6)
        assert ps.normals is not None and ps.normals.shape == (50, 3)
    assert b"binary_compressed" in (tmp_path / "c.pcd").read_bytes()[:400]


def test_pcd_hand_built_organized_with_nans(tmp_path):
    pts = np.array([[0, 0, 1], [np.nan, np.nan, np.nan], [1, 2, 3], [4, 5, 6]], np.float32)
    head = (b"# .PCD v0.7\nVERSION 0.7\nFIELDS x y z rgb\nSIZE 4 4 4 4\nTYPE F F F U\nCOUNT 1 1 1 1\n"
            b"WIDTH 2\nHEIGHT 2\nVIEWPOINT 1 2 3 1 0 0 0\nPOINTS 4\nDATA binary\n")
    rec = np.zeros(4, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "<u4")])
    rec["x"], rec["y"], rec["z"] = pts.T
    f = tmp_path / "org.pcd"
    f.write_bytes(head + rec.tobytes())
    ps = read_points(f)
    assert ps.n_dropped_nonfinite == 1 and ps.meta["viewpoint"] == (1, 2, 3, 1, 0, 0, 0)
    np.testing.assert_array_equal(ps.points, pts[[0, 2, 3]])
    fields, hdr = read_pcd(f)
    assert list(fields) == ["x", "y", "z", "rgb"] and fields["rgb"].dtype == np.uint32 and hdr.height == 2
    f.write_bytes(head.replace(b"POINTS 4", b"POINTS 400000000").replace(b"WIDTH 2\nHEIGHT 2", b"WIDTH 400000000\nHEIGHT 1") + rec.tobytes())
    _raises(FormatError, f, read_points, f, match="lying header")
    f.write_bytes(head.replace(b"POINTS 4", b"POINTS 5") + rec.tobytes())
    _raises(FormatError, f, read_points, f, match="WIDTH x HEIGHT")
    f.write_bytes(head.replace(b"TYPE F F F U", b"TYPE F F F") + rec.tobytes())
    _raises(FormatError, f, read_points, f, match="TYPE")
    f.write_bytes(head + rec.tobytes()[:-1])
    _raises(FormatError, f, read_points, f, match="truncated")
    f.write_bytes(head.replace(b"FIELDS x y z rgb", b"FIELDS a b c rgb") + rec.tobytes())
    _raises(FormatError, f, read_points, f, match="x/y/z")


def test_lzf_round_trip_of_known_stream():
    # "aaaaaaaaab": literal 'a', back-reference (len 8, distance 1) then literal 'b'.
    src = bytes([0, ord("a"), (6 << 5) | 0, 0, 0, ord("b")])
    assert lzf_decompress(src, 10) == b"aaaaaaaaab"
    with pytest.raises(FormatError):
        lzf_decompress(src, 11)
    with pytest.raises(FormatError):
        lzf_decompress(bytes([(6 << 5) | 0, 5]), 8)  # back-reference before the start


# ------------------------------------------------------------------------------------ XYZ / NPY


def test_xyz_and_txt_variants(tmp_path):
    (tmp_path / "a.xyz").write_text("# header comment\n1 2 3\n4\t5\t6 7 8\n\n")
    (tmp_path / "b.txt").write_text("1,2,3\n4, 5, 6, 0.5\n")
    for f in ("a.xyz", "b.txt"):
        np.testing.assert_array_equal(read_points(tmp_path / f).points, [[1, 2, 3], [4, 5, 6]])
    (tmp_path / "c.xyz").write_text("1 2 3\n4 5\n")
    _raises(FormatError, tmp_path / "c.xyz", read_points, tmp_path / "c.xyz", match="3 or more")
    (tmp_path / "d.txt").write_text("x y z\n1 2 3\n")
    _raises(FormatError, tmp_path / "d.txt", read_points, tmp_path / "d.txt")


def test_npy_npz_shapes_and_pickle(tmp_path):
    P = np.arange(12, dtype=np.float32).reshape(4, 3)
    np.save(tmp_path / "ok.npy", P)
    np.testing.assert_array_equal(read_points(tmp_path / "ok.npy").points, P)
    np.savez(tmp_path / "one.npz", anything=P)
    np.savez_compressed(tmp_path / "named.npz", points=P, normals=P * 2, other=np.zeros(5))
    np.testing.assert_array_equal(read_points(tmp_path / "one.npz").points, P)
    ps = read_points(tmp_path / "named.npz")
    np.testing.assert_array_equal(ps.normals, P * 2)
    for name, arr, match in [("two.npy", np.zeros((5, 2)), "(n, 3)"), ("cube.npy", np.zeros((2, 2, 3)), "(n, 3)"),
                             ("str.npy", np.array([["a", "b", "c"]]), "numeric")]:
        np.save(tmp_path / name, arr)
        _raises(FormatError, tmp_path / name, read_points, tmp_path / name, match=match)
    np.save(tmp_path / "obj.npy", np.array([[1, 2, 3]], dtype=object), allow_pickle=True)
    _raises(FormatError, tmp_path / "obj.npy", read_points, tmp_path / "obj.npy", match="unpickle")
    np.savez(tmp_path / "many.npz", a=P, b=P)
    _raises(FormatError, tmp_path / "many.npz", read_points, tmp_path / "many.npz", match="'points'")
    # a lying .npy header: claims a huge shape
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": "<f8", "fortran_order": False, "shape": (400000000, 3)})
    (tmp_path / "lie.npy").write_bytes(buf.getvalue() + np.zeros(12).tobytes())
    _raises(FormatError, tmp_path / "lie.npy", read_points, tmp_path / "lie.npy", match="lying header")


def test_missing_unsupported_and_folder(tmp_path):
    _raises(MissingInputError, tmp_path / "nope.ply", read_points, tmp_path / "nope.ply")
    _raises(MissingInputError, tmp_path / "nope.obj", read_mesh, tmp_path / "nope.obj")
    (tmp_path / "x.stl").write_bytes(b"solid")
    _raises(FormatError, tmp_path / "x.stl", read_points, tmp_path / "x.stl", match="unsupported")
    _raises(FormatError, tmp_path / "x.stl", read_mesh, tmp_path / "x.stl", match="unsupported")
    with pytest.raises(InputError, match="folder"):
        read_points(tmp_path)
    (tmp_path / "d.png").write_bytes(b"")
    _raises(FormatError, tmp_path / "d.png", read_points, tmp_path / "d.png", match="intrinsics")


# ------------------------------------------------------------------------------------- OBJ / OFF


def test_obj_and_off_keep_vertex_order(tmp_path):
    (tmp_path / "m.obj").write_text("# c\nv 0 0 0\nv 1 0 0\nvn 0 0 1\nv 1 1 0\nv 0 1 0 1.0\n"
                                    "f 1//1 2//1 3//1\nf -4 -2 -1\nf 1 2 3 4\n")
    V, F = read_mesh(tmp_path / "m.obj")
    np.testing.assert_array_equal(V, [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])
    assert F.tolist() == [[0, 1, 2], [0, 2, 3], [0, 1, 2], [0, 2, 3]]
    (tmp_path / "m.off").write_text("OFF\n4 2 0\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n3 0 1 2\n3 0 2 3\n")
    V2, F2 = read_mesh(tmp_path / "m.off")
    np.testing.assert_array_equal(V2, V)
    assert F2.tolist() == [[0, 1, 2], [0, 2, 3]]
    (tmp_path / "t.off").write_text("OFF\n4 2 0\n0 0 0\n1 0 0\n")
    _raises(FormatError, tmp_path / "t.off", read_mesh, tmp_path / "t.off", match="truncated")
    (tmp_path / "z.obj").write_text("v 0 0 0\nf 0 1 2\n")
    _raises(FormatError, tmp_path / "z.obj", read_mesh, tmp_path / "z.obj", match="start at 1")


# ----------------------------------------------------------------------------------------- depth


def test_backproject_against_open3d(tmp_path, rng):
    import open3d as o3d

    K = Intrinsics(width=40, height=30, fx=35.0, fy=33.0, cx=19.3, cy=14.6)
    raw = rng.integers(500, 3000, size=(30, 40)).astype(np.uint16)
    raw[rng.random(raw.shape) < 0.3] = 0
    f = tmp_path / "d.png"
    write_png(f, raw)
    np.testing.assert_array_equal(read_depth_png(f), raw)
    ps = read_depth(f, K, 1000.0)
    assert ps.points.shape == (int((raw > 0).sum()), 3)
    # pixel (u, v) projects back to itself, depth is raw / scale
    z = ps.points[:, 2]
    np.testing.assert_allclose(z, raw[ps.uv[:, 1], ps.uv[:, 0]] / 1000.0)
    np.testing.assert_allclose(K.fx * ps.points[:, 0] / z + K.cx, ps.uv[:, 0], atol=1e-9)
    np.testing.assert_allclose(K.fy * ps.points[:, 1] / z + K.cy, ps.uv[:, 1], atol=1e-9)
    intr = o3d.camera.PinholeCameraIntrinsic(K.width, K.height, K.fx, K.fy, K.cx, K.cy)
    pc = o3d.geometry.PointCloud.create_from_depth_image(o3d.geometry.Image(raw), intr, depth_scale=1000.0,
                                                         depth_trunc=1e9)
    np.testing.assert_allclose(np.asarray(pc.points), ps.points, rtol=1e-6, atol=1e-9)


def test_depth_errors(tmp_path):
    K = Intrinsics(4, 3, 1.0, 1.0, 1.5, 1.0)
    write_png(tmp_path / "eight.png", np.ones((3, 4), np.uint8))
    _raises(FormatError, tmp_path / "eight.png", read_depth, tmp_path / "eight.png", K, 1000.0, match="16-bit")
    write_png(tmp_path / "big.png", np.ones((5, 4), np.uint16))
    _raises(FormatError, tmp_path / "big.png", read_depth, tmp_path / "big.png", K, 1000.0, match="4x5")
    write_png(tmp_path / "zero.png", np.zeros((3, 4), np.uint16))
    assert read_depth(tmp_path / "zero.png", K, 1000.0).points.shape == (0, 3)
    data = (tmp_path / "big.png").read_bytes()
    (tmp_path / "cut.png").write_bytes(data[: len(data) // 2])
    with pytest.raises(FormatError):
        read_depth_png(tmp_path / "cut.png")
    with pytest.raises(InputError, match="fx"):
        Intrinsics(4, 3, 0.0, 1.0, 1.0, 1.0)
    with pytest.raises(InputError, match="width"):
        Intrinsics.from_dict({"width": 4.5, "height": 3, "fx": 1, "fy": 1, "cx": 0, "cy": 0})
    with pytest.raises(InputError, match="unknown"):
        Intrinsics.from_dict({"width": 4, "height": 3, "fx": 1, "fy": 1, "cx": 0, "cy": 0, "k1": 0})
    with pytest.raises(InputError, match="depth_scale"):
        backproject(np.ones((3, 4)), K, 0.0)
