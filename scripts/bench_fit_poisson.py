#!/usr/bin/env python3
"""``surfkf fit`` against screened Poisson on written scan sets, side by side in one process.

    python scripts/bench_fit_poisson.py DIR [DIR ...] [--depths 7] [--repeat 2] [-- FIT OPTIONS]

Every ``DIR`` holds a point manifest ``DIR/manifest.json`` and the true surface in
``DIR/ground_truth/*.ply``, as written by ``scripts/bench_objects.py`` (``OUT/<object>_<views>/points``)
or ``scripts/bench.py`` (``bench-out/synthetic-ray/data``).  For each it runs the command
``surfkf fit DIR/manifest.json`` (defaults, variance included, plus any options after ``--``)
and Poisson as ``scripts/bench.py`` runs it (statistical outlier removal, PCA normals oriented
toward each point's sensor, each octree depth of ``--depths`` untrimmed), alternating, and
reports the fastest of ``--repeat`` runs of each (after one warm-up fit), the chamfer distance of
both to the truth (200k samples), and their ratios.  Not a unit test: a benchmark (this machine's
timings vary by 15-30 % between runs; the two alternate so that both see the same load).
"""

from __future__ import annotations

import argparse
import glob
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 usage="%(prog)s DIR [DIR ...] [--depths D ...] [--repeat N] [-- FIT OPTIONS]")
    ap.add_argument("dirs", nargs="+", help="scan sets: DIR/manifest.json and DIR/ground_truth/*.ply")
    ap.add_argument("--depths", type=int, nargs="+", default=[7], help="Poisson octree depths [7]")
    ap.add_argument("--repeat", type=int, default=2, help="timed runs of each, the fastest reported [2]")
    argv = list(sys.argv[1:] if argv is None else argv)
    extra = argv[argv.index("--") + 1:] if "--" in argv else []
    args = ap.parse_args(argv[: argv.index("--")] if "--" in argv else argv)
    if args.repeat < 1:
        ap.error("--repeat: expected at least 1")

    import bench_peers
    from surfkf.cli import main as cli
    from surfkf.errors import SurfkfError
    from surfkf.io import load_sequence, read_mesh
    from surfkf.metrics import compare_meshes

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        out = str(Path(tmp) / "fit.ply")
        for d in args.dirs:
            manifest = Path(d) / "manifest.json"
            truth = sorted(glob.glob(str(Path(d) / "ground_truth" / "*.ply")))
            if not manifest.is_file() or not truth:
                print(f"{d}: no manifest.json or ground_truth/*.ply, skipped", file=sys.stderr)
                continue
            try:
                P, O = [], []
                for fr in load_sequence([str(manifest)]):
                    p = fr.load()
                    P.append(p)
                    O.append(np.broadcast_to(fr.pose[:3, 3], p.shape))
                P, O = np.vstack(P), np.vstack(O)
                Vg, Fg = read_mesh(truth[0])
            except SurfkfError as exc:
                print(f"{d}: {exc}, skipped", file=sys.stderr)
                continue
            fit_args = ["fit", str(manifest), "-o", out, "--quiet", *extra]

            def fit_once() -> bool:
                try:
                    return cli(fit_args) == 0
                except SystemExit as exc:  # a bad option after --
                    return exc.code == 0

            if not fit_once():  # warm-up (imports, first-call costs)
                print(f"{d}: surfkf fit {' '.join(extra)} failed, skipped", file=sys.stderr)
                continue
            t_fit, t_poisson, best = [], {k: [] for k in args.depths}, {}
            for _ in range(args.repeat):
                t = time.perf_counter()
                ok = fit_once()
                t_fit.append(time.perf_counter() - t)
                if not ok:
                    break
                pcd, t_prep = bench_peers.prepare_oriented_cloud(P, O)
                for c in bench_peers.poisson_sweep(pcd, tuple(args.depths), (0.0,)):
                    t_poisson[c["depth"]].append(t_prep + c["seconds"])
                    best[c["depth"]] = c
            if not ok:
                print(f"{d}: surfkf fit failed, skipped", file=sys.stderr)
                continue
            V, F = read_mesh(out)
            fit_ch = compare_meshes(V, F, Vg, Fg, n_samples=200_000)["chamfer"]
            for depth, c in best.items():
                ch = compare_meshes(c["V"], c["F"], Vg, Fg, n_samples=200_000)["chamfer"]
                rows.append((Path(d).parent.name if Path(d).name in ("points", "data") else Path(d).name, P.shape[0],
                             V.shape[0], fit_ch, min(t_fit), depth, ch, min(t_poisson[depth])))
                print(f"{rows[-1][0]}: fit {fit_ch * 1e3:.4f} mm {min(t_fit):.2f} s | poisson d{depth} "
                      f"{ch * 1e3:.4f} mm {min(t_poisson[depth]):.2f} s", file=sys.stderr, flush=True)
    if not rows:
        print("no scan set could be measured", file=sys.stderr)
        return 1
    print("| data | points | fit (vertices) | Poisson | chamfer ratio | time ratio |")
    print("|---|---|---|---|---|---|")
    for name, m, nv, fc, ft, depth, pc, pt in rows:
        print(f"| {name} | {m / 1000:.0f}k | {fc * 1e3:.4f} mm, {ft:.2f} s ({nv:,}) | depth {depth}: {pc * 1e3:.4f} mm, "
              f"{pt:.2f} s | {fc / pc:.2f} | {ft / pt:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
