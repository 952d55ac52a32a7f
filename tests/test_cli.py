"""The command line: outputs, bad input (exit code, one message, no traceback, outputs intact),
resume after SIGKILL, and the rest/sticky memory behaviours with default settings."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from surfkf.io import read_mesh, read_mesh_data
from surfkf.metrics import is_closed

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "meshes" / "example" / "manifest.json"


def run(*args, timeout=300, check=None):
    p = subprocess.run([sys.executable, "-m", "surfkf", *map(str, args)], capture_output=True, text=True,
                       timeout=timeout, cwd=ROOT)
    if check is not None:
        assert p.returncode == check, p.stderr
    return p


def assert_clean_failure(p, *needles):
    assert p.returncode == 2, (p.returncode, p.stderr)
    assert "Traceback" not in p.stderr and "Traceback" not in p.stdout
    err = p.stderr.strip().splitlines()
    assert err and err[-1].startswith("surfkf: error:"), p.stderr
    for n in needles:
        assert n in p.stderr, (n, p.stderr)


def _sphere_cloud(path: Path, m=4000, seed=0):
    rng = np.random.default_rng(seed)
    d = rng.standard_normal((m, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    np.save(path, d * (0.1 + 5e-4 * rng.standard_normal((m, 1))))
    return path


def test_fit_writes_mesh_with_variance(tmp_path):
    cloud = _sphere_cloud(tmp_path / "cloud.npy")
    out = tmp_path / "fit.ply"
    run("fit", cloud, "-o", out, "--template", "sphere", "--resolution", 642, "--sigma", 5e-4, "--quiet",
        "--report", tmp_path / "r.json", check=0)
    md = read_mesh_data(out)
    assert md.V.shape == (642, 3) and md.F.shape == (1280, 3)
    var = md.vertex_properties["variance"]
    assert np.all(var > 0) and np.all(np.isfinite(var))
    # ~6 points per vertex at sigma 0.5 mm: the normal std is a fraction of sigma.
    assert 1e-5 < np.sqrt(np.median(var)) < 5e-4
    r = np.linalg.norm(md.V, axis=1)
    assert abs(r.mean() - 0.1) < 2e-4
    rep = json.loads((tmp_path / "r.json").read_text())
    assert rep["settings"]["n_vertices"] == 642


def test_fuse_example_outputs(tmp_path):
    out = tmp_path / "run"
    run("fuse", EXAMPLE, "-o", out, "--resolution", 642, "--save-frames", "--quiet", check=0)
    md = read_mesh_data(out / "surface.ply")
    # auto: all-round data -> the implicit level-set template, closed, about the asked size
    assert 0.8 * 642 < md.V.shape[0] < 1.2 * 642 and "variance" in md.vertex_properties
    assert is_closed(md.F)
    rep = json.loads((out / "report.json").read_text())
    assert rep["template_kind"] == "implicit"
    # sticky memory (the default): surface.ply carries the calibrated MSE, the frames the posterior
    assert rep["variance"] == "calibrated" and 0.2 < rep["calibration"]["noise_scale"] < 2.0
    last = read_mesh_data(out / "frames" / "000009.ply").vertex_properties["variance"]
    cal = md.vertex_properties["variance"]
    assert np.all(np.isfinite(cal)) and np.all(cal > 0)
    assert not np.allclose(cal, last)
    frames = sorted((out / "frames").iterdir())
    assert [f.name for f in frames] == [f"{i:06d}.ply" for i in range(10)]
    V0, F0 = read_mesh(frames[-1])
    assert np.array_equal(F0, md.F) and np.allclose(V0, md.V)
    rep = json.loads((out / "report.json").read_text())
    assert len(rep["frames"]) == 10
    row = rep["frames"][3]
    for key in ("points_in", "outliers_rejected", "residual_rms", "solver_iterations", "seconds"):
        assert key in row
    assert row["points_in"] > 1000 and row["outliers_rejected"] > 0
    assert rep["settings"]["memory"] == "sticky"


@pytest.mark.parametrize("case", ["missing", "nan_pose", "empty_frames", "corrupt_ply", "bad_sigma_manifest"])
def test_bad_input_fails_cleanly_and_keeps_outputs(tmp_path, case):
    out = tmp_path / "out"
    out.mkdir()
    keep = out / "surface.ply"
    keep.write_bytes(b"earlier result")
    if case == "missing":
        args, needle = [tmp_path / "nope.ply"], "nope.ply"
    else:
        cloud = _sphere_cloud(tmp_path / "c.npy", m=500)
        man = {"frames": [{"points": "c.npy"}]}
        needle = "manifest.json"
        if case == "nan_pose":
            man["frames"][0]["pose"] = [[1, 0, 0, float("nan")], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
            text = json.dumps(man)  # Python's json writes (and reads) NaN
        elif case == "empty_frames":
            man = {"frames": []}
            text = json.dumps(man)
        elif case == "bad_sigma_manifest":
            man["frames"][0]["sigma"] = -1.0
            text = json.dumps(man)
        else:
            (tmp_path / "c.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 1000\n"
                                             b"property float x\nproperty float y\nproperty float z\nend_header\n" + b"\0" * 30)
            man = {"frames": [{"points": "c.ply"}]}
            text, needle = json.dumps(man), "c.ply"
        assert cloud.exists()
        (tmp_path / "manifest.json").write_text(text)
        args = [tmp_path / "manifest.json"]
    p = run("fuse", *args, "-o", out, "--quiet")
    assert_clean_failure(p, needle)
    assert keep.read_bytes() == b"earlier result"
    p = run("fit", *args, "-o", out / "surface.ply", "--quiet")
    assert_clean_failure(p, needle)
    assert keep.read_bytes() == b"earlier result"


def test_bad_options_are_usage_errors(tmp_path):
    cloud = _sphere_cloud(tmp_path / "c.npy", m=200)
    p = run("fuse", cloud, "-o", tmp_path / "o", "--sigma", "-1")
    assert p.returncode == 2 and "Traceback" not in p.stderr and "--sigma" in p.stderr
    p = run("fuse", cloud, "-o", tmp_path / "o", "--memory", "2")
    assert p.returncode == 2 and "Traceback" not in p.stderr


def _long_manifest(tmp_path: Path, n_frames: int) -> Path:
    src = json.loads(EXAMPLE.read_text())
    frames = []
    for i in range(n_frames):
        f = dict(src["frames"][i % len(src["frames"])])
        f["points"] = str(EXAMPLE.parent / f["points"])
        f["time"] = float(i)
        frames.append(f)
    man = dict(src, frames=frames)
    p = tmp_path / "long.json"
    p.write_text(json.dumps(man))
    return p


def test_resume_after_sigkill_matches_uninterrupted_run(tmp_path):
    n = 60
    man = _long_manifest(tmp_path, n)
    common = ["--resolution", 642, "--checkpoint-every", 1, "--quiet", "--variance", "off"]
    ref = tmp_path / "ref"
    run("fuse", man, "-o", ref, *common, check=0)
    out = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "surfkf", "fuse", str(man), "-o", str(out), *map(str, common)],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    ckpt = out / "checkpoint.npz"
    t0 = time.time()
    while time.time() - t0 < 120:
        if ckpt.exists():
            break
        time.sleep(0.005)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert not (out / "surface.ply").exists(), "the run finished before it could be killed"
    # A different setting must be refused ...
    p = run("fuse", man, "-o", out, *common, "--prior", "membrane", "--resume")
    assert_clean_failure(p, "different")
    # ... the same settings continue and reproduce the uninterrupted surface.
    run("fuse", man, "-o", out, *common, "--resume", check=0)
    Va, Fa = read_mesh(ref / "surface.ply")
    Vb, Fb = read_mesh(out / "surface.ply")
    assert np.array_equal(Fa, Fb)
    assert np.abs(Va - Vb).max() <= 1e-9 * np.abs(Va).max()
    rep = json.loads((out / "report.json").read_text())
    assert [r["index"] for r in rep["frames"]] == list(range(n))


def test_resume_without_checkpoint_is_refused(tmp_path):
    p = run("fuse", EXAMPLE, "-o", tmp_path / "fresh", "--resume", "--quiet")
    assert_clean_failure(p, "checkpoint")


def _bump_manifests(tmp_path: Path, n_empty: int = 50):
    """All-round still phase, then a bump rising to its full height while two sensors watch;
    the second manifest adds ``n_empty`` frames without data, 1 s apart."""
    from surfkf.shapes import TravellingBump, blob
    from surfkf.simulate import Intrinsics, deforming_sequence, write_sequence

    V0, F = blob(3)
    n_still, n_moving = 10, 6
    # Half a bump period over the moving phase: at its last instant the bump is at full height.
    bump = TravellingBump(height=0.012, width=0.03, t_start=n_still, t_end=n_still + 2 * (n_moving - 1))
    seq = deforming_sequence(V0, F, n_still=n_still, n_moving=n_moving, bump=bump,
                             intrinsics=Intrinsics.from_fov(64, 48, 40.0), sigma=5e-4, rng=3)
    man = write_sequence(tmp_path / "seq", seq, kind="points", sigma=5e-4)
    data = json.loads(man.read_text())
    last = data["frames"][-1]["time"]
    empty = dict(data, frames=data["frames"] + [{"points": None, "time": last + 1.0 + k} for k in range(n_empty)])
    occluded = man.with_name("occluded.json")
    occluded.write_text(json.dumps(empty))
    return man, occluded


def test_fuse_without_sticky_memory_writes_the_posterior_variance(tmp_path):
    """The calibration replays a filter that keeps all data; rest memory reports the posterior."""
    out = tmp_path / "rest"
    run("fuse", EXAMPLE, "-o", out, "--resolution", 162, "--memory", "rest", "--quiet", check=0)
    rep = json.loads((out / "report.json").read_text())
    assert rep["variance"] == "posterior" and rep["calibration"] is None
    assert np.all(read_mesh_data(out / "surface.ply").vertex_properties["variance"] > 0)


def test_rest_relaxes_and_sticky_keeps_shape_with_defaults(tmp_path):
    seen, occluded = _bump_manifests(tmp_path)
    common = ["--quiet", "--variance", "off"]
    dist = {}
    for mode in ("rest", "sticky"):
        run("fuse", seen, "-o", tmp_path / f"{mode}_a", "--memory", mode, *common, check=0)
        run("fuse", occluded, "-o", tmp_path / f"{mode}_b", "--memory", mode, *common, check=0)
        Va, _ = read_mesh(tmp_path / f"{mode}_a" / "surface.ply")
        Vb, _ = read_mesh(tmp_path / f"{mode}_b" / "surface.ply")
        dist[mode] = float(np.abs(Va - Vb).max())
    # 50 empty frames 1 s apart: the rest surface visibly relaxes (the bump sinks back toward
    # the rest shape) ...
    assert dist["rest"] >= 2.0 * dist["sticky"], dist
    assert dist["rest"] > 2e-3, dist
    # ... while the sticky one stays where it was.
    assert dist["sticky"] < 1e-4, dist


def test_sample_writes_samples_envelope_and_picture(tmp_path):
    cloud = _sphere_cloud(tmp_path / "c.npy", m=3000)
    out = tmp_path / "s"
    run("sample", cloud, "-o", out, "--resolution", 642, "-n", 3, "--sigma", 5e-4, "--quiet", check=0)
    mean = read_mesh_data(out / "mean.ply")
    var = mean.vertex_properties["variance"]
    lo, _ = read_mesh(out / "envelope_minus.ply")
    hi, _ = read_mesh(out / "envelope_plus.ply")
    # The envelope is +-2 sigma along the normals: its half-width is 2 std everywhere.
    assert np.allclose(np.linalg.norm(hi - lo, axis=1) / 2, 2 * np.sqrt(var), rtol=1e-6)
    S = np.stack([read_mesh(out / f"sample_{j:03d}.ply")[0] for j in range(3)])
    dev = np.linalg.norm(S - mean.V[None], axis=2)
    # Samples scatter by about one posterior std (not 0, not the noise sigma).
    assert 0.3 < np.median(dev / np.sqrt(var)[None]) < 2.0
    assert (out / "std.png").stat().st_size > 10_000
    p = run("sample", "-o", tmp_path / "p", "--kind", "posterior")
    assert_clean_failure(p, "INPUT")


def _default_sigint():
    """In the child before exec: SIGINT to its default, so that Python installs its handler even
    when this run was started in the background (a non-interactive shell's ``&`` ignores SIGINT
    in its children, and Python then leaves it ignored)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def test_ctrl_c_writes_checkpoint_and_exits_130(tmp_path):
    man = _long_manifest(tmp_path, 400)
    out = tmp_path / "int"
    (out).mkdir()
    (out / "surface.ply").write_bytes(b"earlier")
    proc = subprocess.Popen([sys.executable, "-m", "surfkf", "fuse", str(man), "-o", str(out), "--resolution", "642",
                             "--checkpoint-every", "50", "--quiet", "--variance", "off"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_default_sigint)
    t0 = time.time()
    while not (out / "checkpoint.npz").exists() and time.time() - t0 < 120:  # into the frame loop
        time.sleep(0.01)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "--resume" in err
    from surfkf.io import load_checkpoint

    arrays, _ = load_checkpoint(out / "checkpoint.npz")
    assert 50 <= int(arrays["frames_done"]) < 400  # the run stopped early, with its state saved
    assert (out / "surface.ply").read_bytes() == b"earlier"


def test_fuse_depth_png_sequence_both_associations(tmp_path):
    # Depth frames: projective association (default) and closest points on the back-projected
    # pixels reach the same object; both within a fraction of sigma of the truth.
    import surfkf.simulate as sim
    from surfkf import shapes
    from surfkf.metrics import compare_meshes

    V, F = shapes.blob(3)
    seq = sim.static_sequence(V, F, 6, intrinsics=sim.Intrinsics.from_fov(96, 72, 40.0), sigma=0.001, rng=1)
    manifest = sim.write_sequence(tmp_path / "d", seq.frames, kind="depth", sigma=0.001, depth_scale=10000.0)
    ch = {}
    for assoc in ("projective", "closest"):
        out = tmp_path / assoc
        run("fuse", manifest, "-o", out, "--association", assoc, "--quiet", "--variance", "off", check=0)
        md = read_mesh_data(out / "surface.ply")
        ch[assoc] = compare_meshes(md.V, md.F, V, F, n_samples=20_000)["chamfer"]
    assert max(ch.values()) < 0.5e-3, ch
    assert abs(ch["projective"] - ch["closest"]) < 0.2e-3, ch


def test_fuse_flips_an_inward_wound_template_file(tmp_path):
    from surfkf.io import write_mesh_ply
    from surfkf.shapes import icosphere

    V, F = icosphere(2, 0.12)
    write_mesh_ply(tmp_path / "inward.ply", V, F[:, ::-1].copy())
    p = run("fuse", EXAMPLE, "-o", tmp_path / "run", "--template", tmp_path / "inward.ply", "--quiet",
            "--variance", "off", check=0)
    assert "wound inward" in p.stderr
    md = read_mesh_data(tmp_path / "run" / "surface.ply")
    assert np.array_equal(md.V.shape, V.shape) and is_closed(md.F)
    vol = np.einsum("ij,ij->i", md.V[md.F[:, 0]], np.cross(md.V[md.F[:, 1]], md.V[md.F[:, 2]])).sum() / 6
    assert vol > 0


def test_interrupt_inside_exec_of_a_string_still_exits_130(tmp_path):
    # CPython re-raises SIGINT at exit after a KeyboardInterrupt passed through exec/eval of a
    # string (dataclass creation, namedtuple), even when caught: the CLI must not use KeyboardInterrupt.
    code = textwrap.dedent("""
        import argparse, sys
        import surfkf.cli as cli

        def busy(args):
            exec("import os, signal\\nos.kill(os.getpid(), signal.SIGINT)\\nfor _ in range(10**7): pass")
            return 0

        class P(argparse.ArgumentParser):
            def parse_args(self, argv=None):
                return argparse.Namespace(func=busy)

        cli.build_parser = lambda: P()
        sys.exit(cli.main([]))
    """)
    (tmp_path / "busy_cli.py").write_text(code)
    # run with -m, as ``python -m surfkf`` is: that path ends in Py_RunMain, which checks the flag
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.run([sys.executable, "-m", "busy_cli"], cwd=tmp_path, env=env, capture_output=True, text=True,
                          timeout=120, preexec_fn=_default_sigint)
    assert proc.returncode == 130, (proc.returncode, proc.stderr)
    assert "interrupted" in proc.stderr


def test_cli_does_not_load_open3d_ml(tmp_path):
    # Open3D-ML (datasets -> scikit-learn) is half of open3d's import time and unused by surfkf
    code = ("import sys, surfkf.cli as c\nc._lighter_open3d()\nimport open3d\n"
            "import open3d.t.geometry as g\nassert hasattr(g, 'RaycastingScene')\n"
            "print('sklearn' in sys.modules)")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "False"


def test_an_ignored_sigint_stays_ignored():
    code = ("import signal\nfrom surfkf.cli import _interrupts_raise\nsignal.signal(signal.SIGINT, signal.SIG_IGN)\n"
            "with _interrupts_raise():\n    assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN\n"
            "    assert signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL\n"
            "assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL\nprint('ok')")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr


def test_fit_calibrated_variance_tracks_the_true_error(tmp_path):
    """The default variance: the per-vertex MSE of surfkf.calibration, reported with its noise scale."""
    cloud = _sphere_cloud(tmp_path / "cloud.npy", m=8000)  # radius 0.1 m, radial noise 0.5 mm
    common = ["--template", "sphere", "--resolution", 642, "--sigma", 1e-3, "--quiet"]  # stated sigma: 2x too large
    run("fit", cloud, "-o", tmp_path / "post.ply", *common, "--posterior-variance", "--report", tmp_path / "p.json",
        check=0)
    run("fit", cloud, "-o", tmp_path / "cal.ply", *common, "--report", tmp_path / "r.json", check=0)
    assert json.loads((tmp_path / "p.json").read_text())["variance"] == "posterior"
    p = run("fit", cloud, "-o", tmp_path / "x.ply", *common, "--posterior-variance", "--calibrated-variance")
    assert p.returncode == 2 and "not allowed with" in p.stderr and "Traceback" not in p.stderr
    post = read_mesh_data(tmp_path / "post.ply").vertex_properties["variance"]
    cal = read_mesh_data(tmp_path / "cal.ply")
    var = cal.vertex_properties["variance"]
    assert np.all(np.isfinite(var)) and np.all(var > 0)
    rep = json.loads((tmp_path / "r.json").read_text())
    assert rep["variance"] == "calibrated"
    assert 0.35 < rep["calibration"]["noise_scale"] < 0.7  # the residuals reveal sigma ~ 0.5 mm
    # the posterior at the stated 1 mm overstates the error (all vertices within 2 sigma); the
    # calibrated MSE -- mostly the chords' outward offset here -- is tighter and still covers it
    err = np.linalg.norm(cal.V, axis=1) - 0.1
    assert np.median(var) < np.median(post)
    assert np.mean(np.abs(err) < 2 * np.sqrt(post)) == 1.0
    assert 0.88 < np.mean(np.abs(err) < 2 * np.sqrt(var)) < 0.995


def test_one_sided_scans_fit_and_fuse_on_a_plane_patch(tmp_path):
    """Data seen from one side: auto picks an open plane patch (a tilted planar template of more
    than DIRECT_THRESHOLD vertices, multigrid: this used to fail with a singular coarse level)."""
    from surfkf.shapes import grid_patch
    from surfkf.simulate import Camera, Frame, Intrinsics, look_at, scan_depth, write_sequence

    V, F = grid_patch(121, 121, 0.3)
    V[:, 2] = 0.01 * np.sin(2 * np.pi * V[:, 0] / 0.15) * np.cos(2 * np.pi * V[:, 1] / 0.2)
    K = Intrinsics.from_fov(160, 120, 40.0)
    rng = np.random.default_rng(2)
    eyes = [(0.05, 0.0, 0.45), (-0.08, 0.06, 0.42), (0.0, -0.09, 0.44)]
    frames = []
    for k, e in enumerate(eyes):
        cam = Camera(K, look_at(e, (0, 0, 0), up=(0, 1, 0)))
        frames.append(Frame(float(k), cam, scan_depth(V, F, cam, sigma=1e-3, rng=rng)))
    man = write_sequence(tmp_path / "scans", frames, kind="points")
    run("fit", man, "-o", tmp_path / "fit.ply", "--resolution", 6000, "--report", tmp_path / "fit.json", "--quiet",
        check=0)
    run("fuse", man, "-o", tmp_path / "fuse", "--resolution", 6000, "--quiet", check=0)
    assert json.loads((tmp_path / "fuse" / "report.json").read_text())["template_kind"] == "plane"
    for ply in (tmp_path / "fit.ply", tmp_path / "fuse" / "surface.ply"):
        md = read_mesh_data(ply)
        assert md.V.shape[0] > 4000 and not is_closed(md.F)
        inner = (np.abs(md.V[:, 0]) < 0.12) & (np.abs(md.V[:, 1]) < 0.12)
        z = 0.01 * np.sin(2 * np.pi * md.V[:, 0] / 0.15) * np.cos(2 * np.pi * md.V[:, 1] / 0.2)
        assert np.sqrt(np.mean((md.V[inner, 2] - z[inner]) ** 2)) < 1e-3  # the waves are followed
        assert np.all(md.vertex_properties["variance"] > 0)


def test_fit_association_rays_or_closest_points(tmp_path):
    # posed point frames know their sensors: the fit attaches along the rays unless told not to
    from surfkf.shapes import blob
    from surfkf.simulate import Intrinsics, static_sequence, write_sequence

    V, F = blob(3)
    seq = static_sequence(V, F, n_views=6, sigma=1e-3, intrinsics=Intrinsics.from_fov(64, 48, 40.0), rng=0)
    man = write_sequence(tmp_path / "data", seq, kind="points", sigma=1e-3)
    reports = {}
    for assoc in ("projective", "closest"):
        rep = tmp_path / f"{assoc}.json"
        run("fit", man, "-o", tmp_path / f"{assoc}.ply", "--template", "sphere", "--association", assoc,
            "--no-variance", "--report", rep, "--quiet", check=0)
        reports[assoc] = json.loads(rep.read_text())
    assert reports["projective"]["settings"]["association"] == "projective"
    assert "ray_steps" in reports["projective"]["settings"]
    assert any(it["phase"] == "ray" for it in reports["projective"]["iterations"])
    assert "ray_steps" not in reports["closest"]["settings"]
    assert not any(it["phase"] == "ray" for it in reports["closest"]["iterations"])
    p = run("fit", man, "-o", tmp_path / "x.ply", "--association", "sideways")
    assert p.returncode == 2 and "Traceback" not in p.stderr


def test_fit_default_template_and_smoothing(tmp_path):
    # the command's own template has ~24 points per vertex and the smoothing of an 8-per-vertex mesh,
    # as fit_surface's own default templates (surfkf.prior.default_smoothing); --smoothing auto
    # chooses it from the data around that (surfkf.smoothing_selection)
    from surfkf.shapes import blob
    from surfkf.simulate import Intrinsics, static_sequence, write_sequence

    V, F = blob(3)
    seq = static_sequence(V, F, n_views=6, sigma=1e-3, intrinsics=Intrinsics.from_fov(160, 120, 40.0), rng=0)
    man = write_sequence(tmp_path / "data", seq, kind="points", sigma=1e-3)
    rep_path = tmp_path / "fit.json"
    run("fit", man, "-o", tmp_path / "fit.ply", "--no-variance", "--report", rep_path, "--quiet", check=0)
    st = json.loads(rep_path.read_text())["settings"]
    n, m = st["n_vertices"], st["n_points"]
    assert m / n == pytest.approx(24.0, rel=0.1)
    out = read_mesh_data(tmp_path / "fit.ply")
    edge = np.linalg.norm(out.V[out.F[:, [1, 2, 0]]] - out.V[out.F], axis=2).mean()
    assert st["smoothing"] == pytest.approx(edge * np.sqrt(8.0 * n / m), rel=0.1)  # about edge / sqrt(3)
    assert "smoothing_selection" not in st
    auto = tmp_path / "auto.json"
    run("fit", man, "-o", tmp_path / "auto.ply", "--no-variance", "--report", auto, "--quiet",
        "--smoothing", "auto", check=0)
    sa = json.loads(auto.read_text())["settings"]
    assert sa["n_vertices"] == n
    assert sa["smoothing"] == pytest.approx(st["smoothing"] * sa["smoothing_selection"]["factor"])
    fixed = tmp_path / "fixed.json"
    run("fit", man, "-o", tmp_path / "fixed.ply", "--no-variance", "--report", fixed, "--quiet",
        "--smoothing", "0.004", check=0)
    st = json.loads(fixed.read_text())["settings"]
    assert st["smoothing"] == 0.004 and "smoothing_selection" not in st
    p = run("fit", man, "-o", tmp_path / "x.ply", "--smoothing", "gcv")
    assert p.returncode == 2 and "'auto'" in p.stderr and "Traceback" not in p.stderr
