#!/usr/bin/env python3
"""Other objects and views through the real command line: accuracy and calibration (not a unit test).

    python scripts/bench_objects.py [--objects torus thinbox peanut blob9] [--views 12 4 3 2]
                                    [--width 320] [--sigma 1] [--outliers 0.05] [--outlier-mode ray]
                                    [--sigma-model constant] [--seed 5] [--out DIR]
                                    [--commands depth-fuse points-fuse fit]

For every object x number of views it simulates all-round depth scans
(:func:`surfkf.simulate.static_sequence`: a ring of cameras at +-30 degrees elevation, along-ray
noise ``--sigma`` mm, ``--outliers`` gross outliers along the rays), writes them as a depth-image
manifest and as a point manifest (:func:`surfkf.simulate.write_sequence`), runs ``surfkf fuse`` on
both and ``surfkf fit`` on the points with DEFAULT settings, and reports the template the CLI
chose, vertices, seconds, chamfer distance to the true surface (:mod:`surfkf.metrics`) and the
2-sigma coverage of the written ``variance`` (fraction of vertices whose signed distance to the
truth is within two reported standard deviations; issue #5 asks for 0.93-0.97).

Objects (about 0.25 m across): ``torus`` (genus 1, trimesh), ``thinbox`` (a rounded slab
0.24 x 0.20 x 0.05 m), ``peanut`` (a waisted ellipsoid), ``blob<seed>`` (``surfkf.shapes.blob``,
amplitude 0.35).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def make_object(name: str):
    """Ground-truth ``(V, F)`` of a named object."""
    from surfkf.shapes import blob, icosphere

    if name == "torus":
        import trimesh

        m = trimesh.creation.torus(major_radius=0.09, minor_radius=0.035, major_sections=128, minor_sections=64)
        return np.asarray(m.vertices, float), np.asarray(m.faces, np.int64)
    U, F = icosphere(6, 1.0)
    if name == "thinbox":
        r = np.sum(U**6, axis=1) ** (-1 / 6)
        return U * r[:, None] * np.array([0.12, 0.10, 0.025]), F
    if name == "peanut":
        rad = 0.06 * (1 + 0.6 * np.cos(np.pi * U[:, 2]) ** 2)
        return np.c_[U[:, 0] * rad, U[:, 1] * rad, U[:, 2] * 0.14], F
    if name.startswith("blob") and name[4:].isdigit():
        return blob(6, rng=int(name[4:]), amplitude=0.35)
    raise SystemExit(f"unknown object {name!r}: torus, thinbox, peanut or blob<seed>")


COMMANDS = ("depth-fuse", "points-fuse", "fit")


def run_case(name, views, width, sigma, outliers, out: Path, seed: int = 5, commands=COMMANDS,
             **scan_options) -> list:
    from surfkf.io import read_mesh_data
    from surfkf.metrics import compare_meshes, signed_distances
    from surfkf.simulate import Intrinsics, static_sequence, write_sequence
    from surfkf.uncertainty import coverage

    V, F = make_object(name)
    seq = static_sequence(V, F, views, intrinsics=Intrinsics.from_fov(width, width * 3 // 4, 40.0), sigma=sigma,
                          rng=seed, outlier_fraction=outliers, **scan_options)
    rows = []
    for kind in ("depth", "points"):
        if f"{kind}-fuse" not in commands and (kind == "depth" or "fit" not in commands):
            continue
        man = write_sequence(out / kind, seq, kind=kind)
        runs = []
        if f"{kind}-fuse" in commands:
            runs.append(("fuse", ["fuse", str(man), "-o", str(out / f"{kind}_fuse")],
                         out / f"{kind}_fuse" / "surface.ply", out / f"{kind}_fuse" / "report.json"))
        if kind == "points" and "fit" in commands:
            runs.append(("fit", ["fit", str(man), "-o", str(out / "fit.ply"), "--report", str(out / "fit.json")],
                         out / "fit.ply", out / "fit.json"))
        for what, cmd, ply, rep_path in runs:
            p = subprocess.run([sys.executable, "-m", "surfkf", *cmd, "--quiet"], capture_output=True, text=True,
                               cwd=ROOT)
            row = dict(object=name, views=views, frames=kind, command=what, rc=p.returncode)
            if p.returncode:
                row["error"] = p.stderr.strip().splitlines()[-1] if p.stderr.strip() else ""
                rows.append(row)
                continue
            rep = json.loads(rep_path.read_text())
            md = read_mesh_data(ply)
            m = compare_meshes(md.V, md.F, V, F)
            e = signed_distances(md.V, V, F)
            var = md.vertex_properties["variance"]
            row.update(template=rep.get("template_kind", rep["settings"].get("template")), vertices=int(md.V.shape[0]),
                       seconds=float(rep["seconds"]), chamfer_mm=1e3 * m["chamfer"],
                       coverage2=coverage(e, np.sqrt(var), 2.0), variance=rep.get("variance"))
            rows.append(row)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--objects", nargs="+", default=["torus", "thinbox", "peanut", "blob9"])
    ap.add_argument("--views", nargs="+", type=int, default=[12])
    ap.add_argument("--width", type=int, default=320, help="image width (height 3/4 of it) [320]")
    ap.add_argument("--sigma", type=float, default=1.0, help="along-ray noise in mm [1]")
    ap.add_argument("--outliers", type=float, default=0.05, help="gross outlier fraction [0.05]")
    ap.add_argument("--outlier-mode", choices=("ray", "box"), default="ray",
                    help="outliers along the rays or uniform in the object's bounding box [ray]")
    ap.add_argument("--sigma-model", choices=("constant", "range", "incidence", "range_incidence"), default="constant",
                    help="noise model of surfkf.simulate.scan_depth: constant, growing with the squared range, with the incidence angle [constant]")
    ap.add_argument("--seed", type=int, default=5, help="seed of the simulated scans (noise, outliers) [5]")
    ap.add_argument("--out", default=None, help="work folder [a temporary one]")
    ap.add_argument("--json", default=None)
    ap.add_argument("--commands", nargs="+", choices=COMMANDS, default=list(COMMANDS),
                    help="what to run on every case [all: depth-fuse points-fuse fit]")
    args = ap.parse_args(argv)
    base = Path(args.out or tempfile.mkdtemp(prefix="surfkf-objects-"))
    rows = []
    print("| object | views | frames | command | template | vertices | seconds | chamfer mm | 2σ coverage |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name in args.objects:
        for views in args.views:
            for r in run_case(name, views, args.width, args.sigma * 1e-3, args.outliers, base / f"{name}_{views}",
                              seed=args.seed, commands=args.commands, outlier_mode=args.outlier_mode,
                              sigma_model=args.sigma_model):
                rows.append(r)
                if r["rc"]:
                    print(f"| {name} | {views} | {r['frames']} | {r['command']} | failed (exit {r['rc']}): "
                          f"{r.get('error', '')} | | | | |", flush=True)
                else:
                    print(f"| {name} | {views} | {r['frames']} | {r['command']} | {r['template']} | {r['vertices']} | "
                          f"{r['seconds']:.1f} | {r['chamfer_mm']:.3f} | {r['coverage2']:.3f} |", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0 if all(r["rc"] == 0 for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
