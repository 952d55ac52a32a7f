#!/usr/bin/env python3
"""Benchmark surfkf against open3d screened Poisson and TSDF fusion on the same data.

    python scripts/bench.py [--out bench-out] [--quick] [--modes ray,box] [--no-bunny]

Datasets
--------
* ``synthetic-<mode>``: ``blob(5)`` (0.25 m across), 10 all-round views (``static_sequence``,
  160 x 120 px), range noise sigma 1 mm, 5 % gross outliers ('ray' or 'box' mode).
* ``bunny``: the 10 Stanford bunny scans registered by ``bun.conf`` against ``bun_zipper.ply``
  (skipped when ``../shared/data/stanford_bunny`` is absent).

Methods
-------
* ``surfkf fit`` / ``surfkf fuse``: the command line (``surfkf.cli.main``, in process) with default
  settings on the written manifest (or ``bun.conf``); seconds exclude interpreter start-up and
  are the fastest of ``--repeat`` runs (as are Poisson's, for its chosen setting).
* ``poisson``: statistical outlier removal, PCA normals oriented toward the sensor origins
  (bunny: propagated consistently over a tangent-plane graph, no origins there), depths x
  density-trim quantiles; the setting with the best chamfer is reported (an oracle choice: it
  uses the ground truth, which flatters Poisson).
* ``tsdf``: open3d VoxelBlockGrid on the simulated depth images (voxel 2 mm and 1 mm).
* ``surfkf fit (sphere template)``: ``--template sphere`` (the template nricp starts from);
  ``surfkf slippery + robust``: ``--measurement slippery --outliers auto`` (eqs. 35-37).
* ``nricp_amberg``: trimesh's optimal-step non-rigid ICP from the same sphere template onto the
  SOR-cleaned cloud subsampled to 20000 points; two stiffness schedules
  (``bench_peers.NRICP_STEPS``) x distance thresholds 0.1 and 0.3 (units of the template's
  bounding-box diagonal; 0.03 collapses the far template: no vertex finds a match).  The best
  chamfer is reported (an oracle choice, as for Poisson) with its seconds.  Slow: ~2.5 s per
  iteration on 10k vertices (a sparse LU of a 40k-unknown system), so each run is capped at
  15-16 iterations.

``--methods`` selects groups (e.g. ``--methods nricp``); ``--merge`` then joins runs (rows of the
same dataset are concatenated), so each command stays short.

Outputs in ``--out``: ``results.json``, ``results.md`` (tables), ``*.png`` (bar charts) and the
meshes/manifests used.  Distances are millimetres; definitions in :mod:`surfkf.metrics`.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_peers  # noqa: E402

BUNNY = ROOT.parent / "shared" / "data" / "stanford_bunny"
THRESHOLDS = (0.5e-3, 1e-3, 2e-3)
#: Method groups of --methods.
METHODS = ("fit", "sphere", "slippery", "fuse", "poisson", "tsdf", "nricp")
#: Further `surfkf fit` runs: (--methods key, row label, CLI options).
EXTRA_FITS = (
    ("sphere", "surfkf fit (sphere template)", ("--template", "sphere")),
    ("slippery", "surfkf slippery + robust", ("--measurement", "slippery", "--outliers", "auto")),
)


# ------------------------------------------------------------------------------------------
# helpers


def _score(V, F, Vg, Fg, n_samples):
    from surfkf.metrics import compare_meshes, is_closed

    F = np.asarray(F)
    V = np.asarray(V)
    e = V[F[:, 1]] - V[F[:, 0]] if F.shape[0] else np.zeros((0, 3))
    area = float(np.linalg.norm(np.cross(e, V[F[:, 2]] - V[F[:, 0]]), axis=1).sum()) if F.shape[0] else 0.0
    if F.shape[0] == 0 or not area > 0:  # nothing, or collapsed (a failed registration)
        return dict(accuracy=float("nan"), completeness=float("nan"), chamfer=float("nan"),
                    fscore=[0.0] * len(THRESHOLDS), closed=False, n_vertices=0)
    m = compare_meshes(V, F, Vg, Fg, n_samples=n_samples, thresholds=THRESHOLDS)
    return dict(accuracy=float(m["accuracy"]), completeness=float(m["completeness"]),
                chamfer=float(m["chamfer"]), fscore=[float(x) for x in m["fscore"]],
                closed=bool(is_closed(F)), n_vertices=int(np.asarray(V).shape[0]))


#: Timed runs per reported seconds of surfkf and of Poisson's chosen setting (``--repeat``): the
#: fastest is reported.  On this 2-core machine one run of the same work varies by 15-30 %, and a
#: process's first run also pays one-time imports.
REPEAT = 2


def _cli(*args, repeat: int = 1):
    """Run ``surfkf ARGS`` in this process (same code path as the shell command, without the
    interpreter/open3d start-up of a few seconds) ``repeat`` times (same outputs: the command is
    deterministic); returns the fastest wall-clock seconds."""
    from surfkf.cli import main as surfkf_main

    best = np.inf
    for _ in range(max(int(repeat), 1)):
        t0 = time.perf_counter()
        code = surfkf_main([str(a) for a in args])
        best = min(best, time.perf_counter() - t0)
        if code != 0:
            raise RuntimeError(f"surfkf {' '.join(map(str, args))} failed with exit code {code}")
    return best, ""


def _log(msg):
    print(msg, flush=True)


def _row(method, setting, seconds, metrics, **extra):
    r = dict(method=method, setting=setting, seconds=float(seconds))
    r.update(metrics)
    r.update(extra)
    return r


def _run_surfkf(rows, inputs, work: Path, Vg, Fg, n_samples, *, fit=True, fuse=True, extra_fits=(), log=_log,
                repeat: int = 1):
    from surfkf.io import read_mesh

    if fit:
        out = work / "surfkf_fit.ply"
        dt, _ = _cli("fit", *inputs, "-o", out, "--report", work / "surfkf_fit.json", "--quiet", repeat=repeat)
        V, F = read_mesh(out)
        rep = json.loads((work / "surfkf_fit.json").read_text())
        rows.append(_row("surfkf fit", "defaults", dt, _score(V, F, Vg, Fg, n_samples),
                         converged=bool(rep.get("converged")), iterations=len(rep.get("iterations", []))))
        log(f"  surfkf fit: {dt:.1f} s, chamfer {rows[-1]['chamfer'] * 1e3:.3f} mm")
    for label, opts in extra_fits:
        stem = "surfkf_" + "".join(c if c.isalnum() else "_" for c in label)
        out = work / f"{stem}.ply"
        dt, _ = _cli("fit", *inputs, "-o", out, "--report", work / f"{stem}.json", "--quiet", *opts, repeat=repeat)
        V, F = read_mesh(out)
        rep = json.loads((work / f"{stem}.json").read_text())
        rows.append(_row(label, " ".join(opts), dt, _score(V, F, Vg, Fg, n_samples),
                         converged=bool(rep.get("converged")), iterations=len(rep.get("iterations", []))))
        log(f"  {label}: {dt:.1f} s, chamfer {rows[-1]['chamfer'] * 1e3:.3f} mm")
    if not fuse:
        return
    outdir = work / "surfkf_fuse"
    dt, _ = _cli("fuse", *inputs, "-o", outdir, "--quiet", repeat=repeat)
    V, F = read_mesh(outdir / "surface.ply")
    rows.append(_row("surfkf fuse", "defaults", dt, _score(V, F, Vg, Fg, n_samples)))
    log(f"  surfkf fuse: {dt:.1f} s, chamfer {rows[-1]['chamfer'] * 1e3:.3f} mm")


def _run_poisson(rows, P, O, Vg, Fg, n_samples, depths, trims, *, orient="origins", log=_log, repeat: int = 1):
    """Sweep; choose by chamfer on a cheap score, rescore the winner with the full sample count."""
    pcd, t_prep = bench_peers.prepare_oriented_cloud(P, O, orient=orient)
    cands = bench_peers.poisson_sweep(pcd, depths, trims)
    sweep = []
    pick_samples = max(2000, n_samples // 4)
    for c in cands:
        m = _score(c["V"], c["F"], Vg, Fg, pick_samples)
        sweep.append(dict(depth=c["depth"], trim=c["trim"], seconds=t_prep + c["seconds"], chamfer=m["chamfer"],
                          fscore=m["fscore"], closed=m["closed"]))
    i = int(np.nanargmin([s["chamfer"] for s in sweep]))
    best = cands[i]
    for _ in range(max(int(repeat), 1) - 1):  # the chosen setting timed again, cleaning included
        pcd_r, t_r = bench_peers.prepare_oriented_cloud(P, O, orient=orient)
        again = bench_peers.poisson_sweep(pcd_r, (best["depth"],), (best["trim"],))[0]
        sweep[i]["seconds"] = min(sweep[i]["seconds"], t_r + again["seconds"])
    m = _score(best["V"], best["F"], Vg, Fg, n_samples)
    rows.append(_row("poisson (best of sweep)", f"depth {best['depth']}, trim {best['trim']:g}, normals {orient}",
                     sweep[i]["seconds"], m, sweep=sweep, n_points_after_sor=len(pcd.points)))
    log(f"  poisson: best depth {best['depth']} trim {best['trim']:g}, chamfer {m['chamfer'] * 1e3:.3f} mm")
    # Also the fixed, untuned setting a user would start from (depth 8, no trim), if swept.
    for j, c in enumerate(cands):
        if c["depth"] == 8 and c["trim"] == 0.0 and j != i:
            m8 = _score(c["V"], c["F"], Vg, Fg, n_samples)
            rows.append(_row("poisson (untuned)", f"depth 8, trim 0, normals {orient}", sweep[j]["seconds"], m8))


def _run_nricp(rows, V0, F0, P, Vg, Fg, n_samples, *, quick=False, log=_log):
    """trimesh ``nricp_amberg`` from the surfkf sphere template; best schedule by chamfer (oracle)."""
    if quick:
        sched = {"amberg": [[1.0, 0, 0.5, 1]]}
        cands = bench_peers.nricp_sweep(V0, F0, P, schedules=sched, thresholds=(0.1,), max_points=2000)
    else:
        cands = bench_peers.nricp_sweep(V0, F0, P, thresholds=(0.1, 0.3))
    pick_samples = max(2000, n_samples // 4)
    sweep = []
    for c in cands:
        m = _score(c["V"], c["F"], Vg, Fg, pick_samples)
        sweep.append(dict(schedule=c["schedule"], threshold=c["threshold"], seconds=c["seconds"],
                          chamfer=m["chamfer"], fscore=m["fscore"]))
        log(f"  nricp {c['schedule']}, threshold {c['threshold']:g}: {c['seconds']:.1f} s, "
            f"chamfer {m['chamfer'] * 1e3:.3f} mm")
    i = int(np.nanargmin([s["chamfer"] for s in sweep]))
    best = cands[i]
    m = _score(best["V"], best["F"], Vg, Fg, n_samples)
    rows.append(_row("nricp_amberg (best of sweep)",
                     f"{best['schedule']}, threshold {best['threshold']:g}, sphere template, "
                     f"{best['n_target']} target points", best["seconds"], m, sweep=sweep))


# ------------------------------------------------------------------------------------------
# datasets


def synthetic(mode: str, out: Path, quick: bool, n_samples: int, log=_log, methods=None, repeat: int = 1) -> list:
    from surfkf.shapes import blob
    from surfkf.simulate import Intrinsics, depth_scan_to_points, static_sequence, write_sequence

    work = out / f"synthetic-{mode}"
    work.mkdir(parents=True, exist_ok=True)
    if quick:
        V, F = blob(3)
        seq = static_sequence(V, F, n_views=4, sigma=0.001, outlier_fraction=0.05, outlier_mode=mode,
                              intrinsics=Intrinsics.from_fov(64, 48, 40.0), rng=0)
    else:
        V, F = blob(5)
        seq = static_sequence(V, F, n_views=10, sigma=0.001, outlier_fraction=0.05, outlier_mode=mode, rng=0)
    manifest = write_sequence(work / "data", seq, kind="points", sigma=0.001)
    P, O = [], []
    for fr in seq.frames:
        ps = depth_scan_to_points(fr.scan)
        P.append(ps.points_world)
        O.append(np.broadcast_to(fr.camera.center, ps.points_world.shape))
    P, O = np.vstack(P), np.vstack(O)
    log(f"synthetic-{mode}: {len(seq.frames)} views, {P.shape[0]} points, truth {V.shape[0]} vertices")
    rows: list = []
    methods = set(METHODS if methods is None else methods)
    extra = [(label, opts) for key, label, opts in EXTRA_FITS if key in methods]
    if {"fit", "fuse"} & methods or extra:
        _run_surfkf(rows, [manifest], work, V, F, n_samples, fit="fit" in methods, fuse="fuse" in methods,
                    extra_fits=extra, log=log, repeat=repeat)
    if "poisson" in methods:
        depths, trims = ((6,), (0.0, 0.05)) if quick else ((7, 8, 9), (0.0, 0.01, 0.02, 0.05, 0.1))
        _run_poisson(rows, P, O, V, F, n_samples, depths, trims, log=log, repeat=repeat)
    if "tsdf" in methods:
        K = seq.frames[0].camera.intrinsics.K
        for vox in ((0.002,) if quick else (0.002, 0.001)):
            Vt, Ft, dt = bench_peers.tsdf_fuse([fr.scan.depth for fr in seq.frames], K,
                                               [fr.camera.pose for fr in seq.frames], vox)
            rows.append(_row("tsdf", f"voxel {vox * 1e3:g} mm", dt, _score(Vt, Ft, V, F, n_samples)))
            log(f"  tsdf {vox * 1e3:g} mm: {dt:.1f} s, chamfer {rows[-1]['chamfer'] * 1e3:.3f} mm")
    if "nricp" in methods:
        from surfkf.templates import sphere_template

        T = sphere_template(P)  # the template of `surfkf fit --template sphere`
        _run_nricp(rows, T.V, T.F, P, V, F, n_samples, quick=quick, log=log)
    return rows


def bunny(out: Path, quick: bool, n_samples: int, log=_log, *, with_fit: bool = False,
          repeat: int = 1) -> list | None:
    conf = BUNNY / "data" / "bun.conf"
    gt = BUNNY / "reconstruction" / "bun_zipper.ply"
    if not (conf.exists() and gt.exists()):
        log(f"bunny: {BUNNY} absent, skipped")
        return None
    from surfkf.io import load_sequence, read_mesh

    Vg, Fg = read_mesh(gt)
    seq = load_sequence([conf])
    work = out / "bunny"
    work.mkdir(parents=True, exist_ok=True)
    clouds = [fr.load() for fr in seq]
    if quick:  # two scans, thinned: exercises the code path only
        rng = np.random.default_rng(0)
        clouds = [c[rng.choice(c.shape[0], 3000, replace=False)] for c in clouds[:2]]
        for k, c in enumerate(clouds):
            np.save(work / f"scan_{k}.npy", c)
        man = dict(frames=[dict(points=f"scan_{k}.npy", pose=np.eye(4).tolist(), time=float(k))
                           for k in range(len(clouds))], sensor=dict(sigma=0.001))
        (work / "manifest.json").write_text(json.dumps(man))
        inputs = [work / "manifest.json"]
    else:
        inputs = [conf]
    P = np.vstack(clouds)
    log(f"bunny: {len(clouds)} scans, {P.shape[0]} points, truth {Vg.shape[0]} vertices")
    rows: list = []
    _run_surfkf(rows, inputs, work, Vg, Fg, n_samples, fit=with_fit and not quick, log=log, repeat=repeat)
    depths, trims = ((6,), (0.0,)) if quick else ((7, 8, 9), (0.0, 0.01, 0.02, 0.05, 0.1))
    _run_poisson(rows, P, None, Vg, Fg, n_samples, depths, trims, orient="tangent", log=log, repeat=repeat)
    return rows


# ------------------------------------------------------------------------------------------
# reporting


def markdown(results: dict, command: str) -> str:
    lines = [f"Command: `{command}`", ""]
    for name, rows in results["datasets"].items():
        if rows is None:
            lines += [f"### {name}", "", "skipped (data absent)", ""]
            continue
        lines += [f"### {name}", "",
                  "| method | setting | accuracy mm | completeness mm | chamfer mm | F@0.5mm | F@1mm | F@2mm "
                  "| closed | vertices | seconds |",
                  "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | --- | ---: | ---: |"]
        for r in rows:
            f = r["fscore"]
            lines.append(f"| {r['method']} | {r['setting']} | {r['accuracy'] * 1e3:.3f} | "
                         f"{r['completeness'] * 1e3:.3f} | {r['chamfer'] * 1e3:.3f} | {f[0]:.3f} | {f[1]:.3f} | "
                         f"{f[2]:.3f} | {'yes' if r['closed'] else 'no'} | {r['n_vertices']} | {r['seconds']:.1f} |")
        lines.append("")
    return "\n".join(lines)


def figures(results: dict, out: Path) -> list:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except Exception:  # figures are optional
        return []
    paths = []
    for name, rows in results["datasets"].items():
        if not rows:
            continue
        labels = [f"{r['method']}\n{r['setting'].split(',')[0]}" for r in rows]
        fig, ax = plt.subplots(1, 2, figsize=(11, 3.8))
        x = np.arange(len(rows))
        ax[0].bar(x, [r["chamfer"] * 1e3 for r in rows], color="tab:blue")
        ax[0].set_ylabel("chamfer (mm)")
        ax[1].bar(x, [r["fscore"][1] for r in rows], color="tab:green")
        ax[1].set_ylabel("F-score @ 1 mm")
        ax[1].set_ylim(0, 1)
        for a in ax:
            a.set_xticks(x)
            a.set_xticklabels(labels, rotation=35, ha="right", fontsize=7)
        fig.suptitle(name)
        fig.tight_layout()
        p = out / f"{name}.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(str(p))
    return paths


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="bench-out", help="output folder [default: bench-out]")
    ap.add_argument("--quick", action="store_true", help="tiny sizes (smoke test)")
    ap.add_argument("--modes", default="ray,box", help="synthetic outlier modes, comma-separated [default: ray,box]")
    ap.add_argument("--no-bunny", action="store_true", help="skip the Stanford bunny")
    ap.add_argument("--methods", default=",".join(METHODS),
                    help=f"comma-separated subset of {','.join(METHODS)} (synthetic data) [default: all]")
    ap.add_argument("--bunny-fit", action="store_true",
                    help="also run 'surfkf fit' on the bunny (slow: > 5 min on 2 cores)")
    ap.add_argument("--merge", default=None, metavar="RESULTS.json",
                    help="add the datasets of an earlier results.json to this run's tables")
    ap.add_argument("--repeat", type=int, default=None,
                    help=f"timed runs of each surfkf command and of Poisson's chosen setting; the fastest is "
                         f"reported [default: {REPEAT}; --quick: 1]")
    ap.add_argument("--samples", type=int, default=None,
                    help="surface samples per mesh for the metrics [default: 200000, --quick 5000]")
    args = ap.parse_args(argv)
    if args.repeat is not None and args.repeat < 1:
        ap.error(f"--repeat: expected a count >= 1, got {args.repeat}")
    repeat = args.repeat or (1 if args.quick else REPEAT)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    n_samples = args.samples or (5000 if args.quick else 200_000)
    t0 = time.perf_counter()
    results = dict(command="python scripts/bench.py " + " ".join(argv if argv is not None else sys.argv[1:]),
                   n_samples=n_samples, thresholds_m=list(THRESHOLDS), datasets={})
    for mode in [m for m in args.modes.split(",") if m]:
        results["datasets"][f"synthetic-{mode}"] = synthetic(mode, out, args.quick, n_samples,
                                                             methods=[m for m in args.methods.split(",") if m],
                                                             repeat=repeat)
    if not args.no_bunny:
        results["datasets"]["bunny"] = bunny(out, args.quick, n_samples, with_fit=args.bunny_fit, repeat=repeat)
    if args.merge:
        old = json.loads(Path(args.merge).read_text())
        # Rows of a dataset in both runs are concatenated (earlier run first).
        merged = dict(old["datasets"])
        for name, rows in results["datasets"].items():
            merged[name] = (merged.get(name) or []) + (rows or []) if name in merged else rows
        results["datasets"] = merged
        results["command"] = old["command"] + " && " + results["command"]
    results["total_seconds"] = time.perf_counter() - t0
    results["figures"] = figures(results, out)
    (out / "results.json").write_text(json.dumps(results, indent=1) + "\n")
    md = markdown(results, results["command"])
    (out / "results.md").write_text(md + "\n")
    print(md)
    print(f"total {results['total_seconds']:.0f} s; wrote {out / 'results.md'} and {out / 'results.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
