"""Writers of surfkf.io: exact round trips, other libraries read our files, atomicity, checkpoints."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from surfkf.errors import InputError, MissingInputError, ResumeError
from surfkf.io import (
    atomic_write,
    load_checkpoint,
    read_depth_png,
    read_mesh,
    read_mesh_data,
    read_ply,
    read_points,
    save_checkpoint,
    to_jsonable,
    write_depth_png,
    write_json,
    write_mesh_ply,
    write_png,
    write_points_ply,
)


@pytest.fixture
def mesh():
    """A closed octahedron with irrational-looking coordinates (sub-micron digits matter)."""
    rng = np.random.default_rng(7)
    V = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
    V = V * 0.0123456789012345 + rng.normal(scale=1e-7, size=V.shape)
    F = np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]])
    return V, F


def _listing(folder: Path) -> list[str]:
    return sorted(os.listdir(folder))


@pytest.mark.parametrize("fmt", ["binary_little_endian", "binary_big_endian", "ascii"])
def test_mesh_round_trip_bit_exact(tmp_path, mesh, fmt):
    V, F = mesh
    var = np.linspace(1e-9, 3e-6, V.shape[0])
    f = tmp_path / "m.ply"
    write_mesh_ply(f, V, F, {"variance": var, "label": np.arange(6, dtype=np.int32)}, format=fmt)
    md = read_mesh_data(f)
    assert md.V.dtype == np.float64 and md.F.dtype == np.int64
    np.testing.assert_array_equal(md.V, V)  # bit-exact: doubles, same count and order
    np.testing.assert_array_equal(md.F, F)
    np.testing.assert_array_equal(md.vertex_properties["variance"], var)
    np.testing.assert_array_equal(md.vertex_properties["label"], np.arange(6))
    assert _listing(tmp_path) == ["m.ply"]


def test_open3d_and_trimesh_read_our_mesh(tmp_path, mesh):
    import open3d as o3d
    import trimesh

    V, F = mesh
    f = tmp_path / "m.ply"
    write_mesh_ply(f, V, F, {"variance": np.full(6, 0.5)})
    o = o3d.io.read_triangle_mesh(str(f))
    np.testing.assert_array_equal(np.asarray(o.vertices), V)
    np.testing.assert_array_equal(np.asarray(o.triangles), F)
    t = trimesh.load(f, process=False)
    np.testing.assert_array_equal(t.vertices, V)
    np.testing.assert_array_equal(t.faces, F)
    # float32 option: smaller file, values rounded to float32
    write_mesh_ply(f, V, F, coordinate_type="float")
    np.testing.assert_array_equal(read_mesh(f)[0], V.astype(np.float32).astype(np.float64))
    np.testing.assert_array_equal(np.asarray(o3d.io.read_triangle_mesh(str(f)).vertices), V.astype(np.float32))


def test_large_mesh_order_survives_other_readers(tmp_path):
    """A random (unsorted, duplicate-position) vertex set keeps its count and order."""
    import trimesh

    rng = np.random.default_rng(3)
    V = rng.normal(size=(500, 3))
    V[10] = V[20]  # duplicates must not be merged
    F = np.array([rng.choice(500, 3, replace=False) for _ in range(800)])
    f = tmp_path / "big.ply"
    write_mesh_ply(f, V, F)
    V2, F2 = read_mesh(f)
    np.testing.assert_array_equal(V2, V)
    np.testing.assert_array_equal(F2, F)
    t = trimesh.load(f, process=False)
    assert len(t.vertices) == 500
    np.testing.assert_array_equal(t.faces, F)


def test_points_ply_round_trip_and_open3d(tmp_path):
    import open3d as o3d

    rng = np.random.default_rng(5)
    P, N = rng.normal(size=(30, 3)), rng.normal(size=(30, 3))
    f = tmp_path / "p.ply"
    write_points_ply(f, P, N, {"sigma": np.full(30, 1e-3)})
    ps = read_points(f)
    np.testing.assert_array_equal(ps.points, P)
    np.testing.assert_array_equal(ps.normals, N)
    np.testing.assert_array_equal(read_ply(f).elements["vertex"]["sigma"], 1e-3)
    pc = o3d.io.read_point_cloud(str(f))
    np.testing.assert_array_equal(np.asarray(pc.points), P)
    np.testing.assert_array_equal(np.asarray(pc.normals), N)


def test_writer_input_validation(tmp_path, mesh):
    V, F = mesh
    f = tmp_path / "m.ply"
    for bad in (dict(V=np.full((6, 3), np.nan), F=F), dict(V=V, F=F + 10), dict(V=V[:, :1], F=F)):
        with pytest.raises(InputError):
            write_mesh_ply(f, **bad)
    with pytest.raises(InputError, match="shape"):
        write_mesh_ply(f, V, F, {"variance": np.ones(5)})
    with pytest.raises(InputError, match="reserved"):
        write_mesh_ply(f, V, F, {"x": np.ones(6)})
    with pytest.raises(InputError, match="identifier"):
        write_mesh_ply(f, V, F, {"bad name": np.ones(6)})
    with pytest.raises(MissingInputError, match="does not exist"):
        write_mesh_ply(tmp_path / "no" / "m.ply", V, F)
    assert _listing(tmp_path) == []


# --------------------------------------------------------------------------------------- atomic


def test_atomic_write_failure_leaves_old_file_and_no_temp(tmp_path):
    f = tmp_path / "keep.bin"
    f.write_bytes(b"original contents")
    with pytest.raises(RuntimeError, match="boom"):
        with atomic_write(f, "wb") as fh:
            fh.write(b"partial new data" * 1000)
            raise RuntimeError("boom")
    assert f.read_bytes() == b"original contents"
    assert _listing(tmp_path) == ["keep.bin"]


def test_writer_raising_midway_keeps_existing_mesh(tmp_path, mesh, monkeypatch):
    """A failure inside the PLY encoder (after the header was written) changes nothing."""
    import surfkf.io.writers as w

    V, F = mesh
    f = tmp_path / "m.ply"
    write_mesh_ply(f, V, F)
    before = f.read_bytes()

    def broken(fh, *a, **k):
        fh.write(b"ply\nformat binary_little_endian 1.0\n")
        raise OSError("disk full")

    monkeypatch.setattr(w, "encode_ply", broken)
    with pytest.raises(OSError, match="disk full"):
        write_mesh_ply(f, V * 2, F)
    assert f.read_bytes() == before
    assert _listing(tmp_path) == ["m.ply"]


def test_atomic_write_text_and_permissions(tmp_path):
    f = tmp_path / "t.txt"
    with atomic_write(f, "w") as fh:
        fh.write("héllo\n")
    assert f.read_text(encoding="utf-8") == "héllo\n"
    umask = os.umask(0o022)
    os.umask(umask)
    assert (f.stat().st_mode & 0o777) == (0o666 & ~umask)
    with pytest.raises(InputError):
        with atomic_write(f, "a"):
            pass
    with pytest.raises(InputError, match="folder"):
        with atomic_write(tmp_path, "wb"):
            pass


# ------------------------------------------------------------------------------------ JSON / PNG


def test_write_json_numpy_aware(tmp_path):
    obj = {"a": np.float32(1.5), "b": np.arange(3), "c": (np.int64(2), np.bool_(True)), "d": float("nan"),
           "e": tmp_path, 3: "int key"}
    f = tmp_path / "r.json"
    write_json(f, obj)
    back = json.loads(f.read_text())
    assert back == {"a": 1.5, "b": [0, 1, 2], "c": [2, True], "d": None, "e": str(tmp_path), "3": "int key"}
    with pytest.raises(InputError, match="set"):
        to_jsonable({1, 2})
    assert _listing(tmp_path) == ["r.json"]


def test_png_round_trips(tmp_path):
    rng = np.random.default_rng(0)
    for name, img in [("d.png", rng.integers(0, 65536, (9, 7)).astype(np.uint16)),
                      ("g.png", rng.integers(0, 256, (9, 7)).astype(np.uint8)),
                      ("c.png", rng.integers(0, 256, (9, 7, 3)).astype(np.uint8))]:
        write_png(tmp_path / name, img)
        from PIL import Image

        with Image.open(tmp_path / name) as im:
            np.testing.assert_array_equal(np.array(im), img)
    with pytest.raises(InputError):
        write_png(tmp_path / "bad.png", np.zeros((3, 3), np.float32))
    depth = np.array([[0.5, np.nan], [-1.0, 1.2345]])
    write_depth_png(tmp_path / "m.png", depth, 1000.0)
    np.testing.assert_array_equal(read_depth_png(tmp_path / "m.png"), [[500, 0], [0, 1234]])
    with pytest.raises(InputError, match="65535"):
        write_depth_png(tmp_path / "o.png", np.full((2, 2), 70.0), 1000.0)


# ----------------------------------------------------------------------------------- checkpoints


def test_checkpoint_round_trip(tmp_path):
    arrays = {"u": np.linspace(0, 1, 11), "P": np.eye(3, dtype=np.float32), "mask": np.array([True, False]),
              "step": np.array(4)}
    meta = {"frame": np.int64(17), "fingerprint": "ab" * 32, "sigma": np.float64(1e-3)}
    f = tmp_path / "ck.npz"
    save_checkpoint(f, arrays, meta)
    a2, m2 = load_checkpoint(f)
    assert set(a2) == set(arrays)
    for k in arrays:
        np.testing.assert_array_equal(a2[k], arrays[k])
        assert a2[k].dtype == arrays[k].dtype and a2[k].flags.writeable
    assert m2 == {"frame": 17, "fingerprint": "ab" * 32, "sigma": 1e-3}
    with pytest.raises(InputError):
        save_checkpoint(f, {"__meta__": np.zeros(1)}, {})
    with pytest.raises(InputError):
        save_checkpoint(f, {"o": np.array([None])}, {})
    with pytest.raises(InputError):
        save_checkpoint(f, {}, {"x": object()})
    assert load_checkpoint(f)[1] == m2  # failed saves left the good checkpoint intact


def test_corrupt_checkpoints_raise_resume_error(tmp_path):
    f = tmp_path / "ck.npz"
    save_checkpoint(f, {"u": np.arange(1000.0)}, {"k": 1})
    good = f.read_bytes()
    with pytest.raises(ResumeError, match="no checkpoint"):
        load_checkpoint(tmp_path / "missing.npz")
    bad = tmp_path / "bad.npz"
    variants = {
        "truncated": good[: len(good) // 2],
        "garbage": b"not a zip at all",
        "flipped": good[:2000] + bytes([good[2000] ^ 0xFF]) + good[2001:],
    }
    for what, data in variants.items():
        bad.write_bytes(data)
        with pytest.raises(ResumeError) as ei:
            load_checkpoint(bad)
        assert "bad.npz" in str(ei.value), what
    np.savez(bad, u=np.zeros(3))  # a valid npz that is not a checkpoint
    with pytest.raises(ResumeError, match="not a surfkf checkpoint"):
        load_checkpoint(bad)
    np.savez(bad, u=np.zeros(3), __meta__=np.frombuffer(b"{}", np.uint8), __format__=np.array([99]))
    with pytest.raises(ResumeError, match="version"):
        load_checkpoint(bad)
    np.savez(bad, __meta__=np.frombuffer(b"{not json", np.uint8), __format__=np.array([1]))
    with pytest.raises(ResumeError, match="metadata"):
        load_checkpoint(bad)
