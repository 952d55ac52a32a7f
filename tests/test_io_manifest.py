"""Sequences: manifests, folders, Stanford .conf, fingerprints, and every bad-input case."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from surfkf.errors import FormatError, InputError, MissingInputError, SurfkfError
from surfkf.io import (
    Frame,
    Sequence,
    load_sequence,
    natural_key,
    quaternion_matrix,
    read_mesh,
    read_stanford_conf,
    write_depth_png,
    write_points_ply,
)

BUNNY = Path(__file__).resolve().parents[2] / "shared" / "data" / "stanford_bunny"
needs_bunny = pytest.mark.skipif(not (BUNNY / "data" / "bun.conf").exists(), reason="Stanford bunny data absent")


def _pose(rng) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=rng.integers(1 << 31)).as_matrix()
    T[:3, 3] = rng.normal(size=3)
    return T


@pytest.fixture
def scene(tmp_path):
    """Three scans in sensor frames plus a manifest with poses, sigma and times."""
    rng = np.random.default_rng(11)
    P = [rng.normal(size=(20 + i, 3)) for i in range(3)]
    for i, p in enumerate(P):
        write_points_ply(tmp_path / f"scan_{i:03d}.ply", p)
    poses = [_pose(rng) for _ in P]
    man = {"sensor": {"sigma": 0.001},
           "frames": [{"points": f"scan_{i:03d}.ply", "pose": T.tolist(), "time": 0.5 * i} for i, T in enumerate(poses)]}
    man["frames"][1]["sigma"] = 0.002
    (tmp_path / "m.json").write_text(json.dumps(man, indent=1))
    return tmp_path, P, poses, man


def _write(folder: Path, man, name="m.json") -> Path:
    f = folder / name
    f.write_text(json.dumps(man, indent=1) if not isinstance(man, str) else man)
    return f


def test_manifest_frames_world_points_and_defaults(scene):
    folder, P, poses, _ = scene
    seq = load_sequence([folder / "m.json"])
    assert isinstance(seq, Sequence) and len(seq) == 3
    for i, fr in enumerate(seq):
        assert isinstance(fr, Frame) and fr.index == i and fr.kind == "points"
        assert fr.time == 0.5 * i
        np.testing.assert_allclose(fr.load(), P[i] @ poses[i][:3, :3].T + poses[i][:3, 3], rtol=0, atol=1e-14)
        np.testing.assert_array_equal(fr.origin, poses[i][:3, 3])
        np.testing.assert_array_equal(fr.read().points, P[i])
    assert [f.sigma for f in seq] == [0.001, 0.002, 0.001]
    with pytest.raises(ValueError):
        seq[0].pose[0, 3] = 5.0  # frames are immutable descriptions
    assert seq[1:].__len__() == 2


def test_sigma_precedence_and_default_time(tmp_path):
    write_points_ply(tmp_path / "a.ply", np.zeros((2, 3)))
    f = _write(tmp_path, {"frames": [{"points": "a.ply"}, {"points": "a.ply", "sigma": 0.5}, {"points": None}]})
    seq = load_sequence(f, default_sigma=0.25)
    assert [fr.sigma for fr in seq] == [0.25, 0.5, 0.25]
    assert [fr.time for fr in seq] == [0.0, 1.0, 2.0]
    assert seq[2].is_empty and seq[2].load().shape == (0, 3)
    assert load_sequence(f)[0].sigma is None
    with pytest.raises(InputError, match="default_sigma"):
        load_sequence(f, default_sigma=-1.0)


def test_depth_frames(tmp_path):
    K = {"width": 8, "height": 6, "fx": 10.0, "fy": 11.0, "cx": 3.5, "cy": 2.5}
    depth = np.full((6, 8), 1.25)
    depth[0, 0] = 0.0
    write_depth_png(tmp_path / "d0.png", depth, 1000.0)
    write_depth_png(tmp_path / "d1.png", np.zeros((6, 8)), 1000.0)  # all-zero: a valid empty frame
    T = np.eye(4)
    T[:3, 3] = [1, 2, 3]
    f = _write(tmp_path, {"sensor": {"intrinsics": K, "depth_scale": 1000.0},
                          "frames": [{"depth": "d0.png", "pose": T.tolist()}, {"depth": "d1.png", "time": 1.0}]})
    seq = load_sequence(f)
    assert seq[0].kind == "depth" and seq[0].intrinsics.fx == 10.0
    ps = seq[0].read()
    assert ps.points.shape == (47, 3) and ps.uv.shape == (47, 2)
    np.testing.assert_allclose(seq[0].load(), ps.points + [1, 2, 3])
    np.testing.assert_allclose(seq[0].depth_image()[1:, 1:], 1.25)
    assert seq[1].load().shape == (0, 3)
    # the image size is checked against the intrinsics when the sequence is loaded
    write_depth_png(tmp_path / "d2.png", np.ones((7, 8)), 1000.0)
    f = _write(tmp_path, {"frames": [{"depth": "d2.png", "intrinsics": K, "depth_scale": 1000.0}]}, "bad.json")
    with pytest.raises(InputError, match="8x7"):
        load_sequence(f)
    with pytest.raises(InputError, match="no depth image"):
        Frame(0, 0.0, np.eye(4), None, "points", None, origin_note="x").depth_image()


def test_folder_natural_order_and_single_files(tmp_path):
    for name in ["scan10.ply", "scan2.ply", "scan1.xyz", "README.md", ".hidden.ply"]:
        (tmp_path / name).write_text("1 2 3\n") if name.endswith((".xyz", ".md")) else write_points_ply(
            tmp_path / name, np.zeros((1, 3)))
    seq = load_sequence([tmp_path])
    assert [f.source.name for f in seq] == ["scan1.xyz", "scan2.ply", "scan10.ply"]
    seq2 = load_sequence([tmp_path / "scan10.ply", tmp_path / "scan2.ply"])
    assert [f.source.name for f in seq2] == ["scan10.ply", "scan2.ply"] and [f.time for f in seq2] == [0.0, 1.0]
    assert sorted(["a10", "a2", "A1", "a1b"], key=natural_key) == ["A1", "a1b", "a2", "a10"]
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(InputError, match="no point-cloud files"):
        load_sequence([empty])


def _expect(exc_type, f, *matches, inputs=None):
    with pytest.raises(exc_type) as ei:
        load_sequence(inputs or [f])
    msg = str(ei.value)
    assert isinstance(ei.value, SurfkfError) and Path(f).name in msg, msg
    for m in matches:
        assert m in msg, msg
    return msg


def test_manifest_errors_name_file_frame_and_key(scene):
    folder, _, poses, man = scene
    good = json.loads(json.dumps(man))

    def variant(edit, name="bad.json"):
        m = json.loads(json.dumps(good))
        edit(m)
        return _write(folder, m, name)

    # malformed JSON with line and column
    f = _write(folder, '{\n  "frames": [\n    {"points": "scan_000.ply",}\n  ]\n}', "syntax.json")
    _expect(FormatError, f, "line 3", "column")
    _expect(FormatError, _write(folder, "[1, 2]", "list.json"), "JSON object")
    _expect(FormatError, _write(folder, '{"frames": [{"points": null, "pose": 1, "pose": 2}]}', "dup.json"),
            "'pose'", "twice")
    _expect(FormatError, variant(lambda m: m.update(extra=1)), "unknown key", "extra")
    _expect(FormatError, variant(lambda m: m["frames"][2].update(posse=1)), "frame 2", "posse")
    _expect(FormatError, variant(lambda m: m["sensor"].update(sigmaa=1)), "sensor", "sigmaa")
    _expect(FormatError, variant(lambda m: m["frames"][1].update(points=5)), "frame 1", "'points'", "number")
    _expect(FormatError, variant(lambda m: m["frames"][1].update(depth="x.png")), "frame 1", "exactly one")
    _expect(FormatError, variant(lambda m: m.update(frames={"a": 1})), "'frames'", "array")
    _expect(FormatError, variant(lambda m: m.pop("frames")), "'frames'")
    _expect(FormatError, variant(lambda m: m.update(version=2)), "version")
    _expect(FormatError, variant(lambda m: m["frames"][0].update(intrinsics={})), "frame 0", "depth frames")
    _expect(FormatError, variant(lambda m: m["frames"].__setitem__(0, {"depth": "d.png"})), "frame 0", "intrinsics")
    # values
    _expect(InputError, variant(lambda m: m.update(frames=[])), "empty")
    _expect(InputError, variant(lambda m: m["frames"][1].update(sigma=0)), "frame 1", "'sigma'")
    _expect(InputError, variant(lambda m: m["frames"][1].update(sigma="big")), "frame 1", "'sigma'")
    _expect(InputError, variant(lambda m: m["sensor"].update(sigma=-1e-3)), "sensor", "sigma")
    _expect(InputError, variant(lambda m: m["frames"][2].update(time=0.1)), "frame 2", "earlier")
    _expect(InputError, variant(lambda m: m["frames"][2].update(time="later")), "frame 2", "time")
    _expect(InputError, variant(lambda m: m["frames"][0].update(pose=[[1, 0], [0, 1]])), "frame 0", "4x4")
    _expect(InputError, variant(lambda m: m["frames"][0].update(pose=np.diag([2.0, 1, 1, 1]).tolist())), "frame 0", "rotation")
    _expect(InputError, variant(lambda m: m["frames"][0].update(pose=np.diag([-1.0, 1, 1, 1]).tolist())), "rotation")
    nan_pose = _write(folder, json.dumps(good).replace(str(poses[1][0][0]), "NaN", 1), "nan.json")
    _expect(InputError, nan_pose, "frame 1", "NaN")
    _expect(MissingInputError, variant(lambda m: m["frames"][1].update(points="gone.ply")), "frame 1", "gone.ply")
    (folder / "scan.stl").write_text("solid")
    _expect(FormatError, variant(lambda m: m["frames"][1].update(points="scan.stl")), "frame 1", "unsupported")
    # a frame time shared with the previous one is fine
    assert len(load_sequence(variant(lambda m: m["frames"][2].update(time=0.5), "tie.json"))) == 3


def test_input_level_errors(tmp_path):
    with pytest.raises(MissingInputError, match="nothing.json"):
        load_sequence([tmp_path / "nothing.json"])
    (tmp_path / "scan.stl").write_text("solid")
    with pytest.raises(FormatError, match="scan.stl"):
        load_sequence([tmp_path / "scan.stl"])
    with pytest.raises(InputError, match="no frames"):
        load_sequence([])
    with pytest.raises(InputError):
        load_sequence([3])


def test_fingerprint_tracks_content_not_location(scene, tmp_path_factory):
    folder, *_ = scene
    fp = load_sequence([folder / "m.json"]).fingerprint()
    assert fp == load_sequence([folder / "m.json"]).fingerprint() and len(fp) == 64
    copy = tmp_path_factory.mktemp("copy")
    for f in folder.iterdir():
        shutil.copy(f, copy / f.name)
    assert load_sequence([copy / "m.json"]).fingerprint() == fp  # moved data keeps its fingerprint
    data = bytearray((copy / "scan_001.ply").read_bytes())
    data[-1] ^= 1  # one bit of one coordinate
    (copy / "scan_001.ply").write_bytes(bytes(data))
    assert load_sequence([copy / "m.json"]).fingerprint() != fp
    m = json.loads((folder / "m.json").read_text())
    m["frames"][0]["sigma"] = 0.003
    (copy / "m2.json").write_text(json.dumps(m))
    shutil.copy(folder / "scan_001.ply", copy / "scan_001.ply")
    assert load_sequence([copy / "m.json"]).fingerprint() == fp
    assert load_sequence([copy / "m2.json"]).fingerprint() != fp


# -------------------------------------------------------------------------------- Stanford .conf


def test_quaternion_matrix_matches_scipy():
    rng = np.random.default_rng(2)
    for _ in range(5):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        np.testing.assert_allclose(quaternion_matrix(q), Rotation.from_quat(q).as_matrix(), atol=1e-14)


def test_conf_parsing_and_errors(tmp_path):
    write_points_ply(tmp_path / "s.ply", np.array([[1.0, 0, 0]]))
    q = Rotation.from_euler("z", 90, degrees=True).as_quat()  # (x, y, z, w)
    (tmp_path / "a.conf").write_text(f"camera 0 0 0 0 0 0 1\nbmesh s.ply 1 2 3 {q[0]} {q[1]} {q[2]} {q[3]}\n")
    [(path, T)] = read_stanford_conf(tmp_path / "a.conf")
    assert path == tmp_path / "s.ply"
    seq = load_sequence([tmp_path / "a.conf"])
    # p_w = R(q)^T p + t: rotating x by -90 deg about z gives -y
    np.testing.assert_allclose(seq[0].load(), [[1, 1, 3]], atol=1e-12)
    # Stanford scanners look along the scan frame's -z: toward the sensor is the pose's +z axis
    assert seq[0].parallel_view
    np.testing.assert_allclose(seq[0].toward_sensor(np.zeros((2, 3))), np.tile(seq[0].pose[:3, 2], (2, 1)))
    for text, exc, match in [("bmesh s.ply 1 2 3 0 0 0\n", FormatError, "7 numbers"),
                             ("bmesh s.ply 1 2 x 0 0 0 1\n", FormatError, "line 1"),
                             ("mesh s.ply 0 0 0 0 0 0 1\n", FormatError, "bmesh"),
                             ("bmesh s.ply 0 0 0 0 0 0 2\n", InputError, "norm"),
                             ("bmesh s.ply nan 0 0 0 0 0 1\n", InputError, "NaN"),
                             ("bmesh gone.ply 0 0 0 0 0 0 1\n", MissingInputError, "gone.ply")]:
        (tmp_path / "b.conf").write_text(text)
        _expect(exc, tmp_path / "b.conf", match)


@needs_bunny
def test_bunny_conf_aligns_scans_to_reconstruction():
    """Real data: with p_w = R(q)^T p + t every scan lies ~0.1 mm from bun_zipper (SOURCE.md),
    while the rejected convention p_w = R(q) p + t is tens of mm off."""
    import open3d as o3d

    seq = load_sequence([BUNNY / "data" / "bun.conf"])
    assert len(seq) == 10 and seq[0].source.name == "bun000.ply"
    np.testing.assert_array_equal(seq[0].pose, np.eye(4))
    V, F = read_mesh(BUNNY / "reconstruction" / "bun_zipper.ply")
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(V.astype(np.float32), F.astype(np.uint32))
    rng = np.random.default_rng(0)
    total = 0
    wrong = []
    for fr in seq:
        P = fr.read().points
        total += len(P)
        P = P[rng.choice(len(P), 4000, replace=False)]
        Pw = P @ fr.pose[:3, :3].T + fr.pose[:3, 3]
        d = scene.compute_distance(Pw.astype(np.float32)).numpy()
        assert d.mean() < 0.15e-3, (fr.source.name, d.mean())
        alt = P @ fr.pose[:3, :3] + fr.pose[:3, 3]  # R(q) p + t
        wrong.append(scene.compute_distance(alt.astype(np.float32)).numpy().mean())
    assert total == 362272
    assert np.mean(wrong) > 10e-3
