#!/usr/bin/env python3
"""Every benchmark of the project in one run, one after another, into one report.

    python scripts/bench_all.py --out bench-all [--quick] [--skip NAME ...]

Runs, sequentially (2 cores: one heavy job at a time), each benchmark script with its output in
``OUT/<name>/`` and its printed tables captured:

* ``peers``     scripts/bench.py: surfkf fit / slippery / fuse vs screened Poisson, TSDF,
                nricp_amberg on synthetic scans (ray and box outliers) and the Stanford bunny;
* ``figures``   scripts/figures.py on the bunny fuse (signed error and std pictures);
* ``example-fuse``, ``example-figures``: the bundled example fused with ``--save-frames``, then its
                error and mean std after every frame (``per_frame.png``) and its pictures;
* ``deforming`` scripts/bench_deforming.py: the travelling bump, tracking vs TSDF / Poisson;
* ``speed``     scripts/bench_fuse_speed.py: per-frame seconds on 640x480 depth frames vs TSDF;
* ``solver``    scripts/bench_solver.py: multigrid vs direct / CHOLMOD, membrane and thin plate;
* ``variance``  scripts/bench_variance.py: variance methods, seconds and error;
* ``calibration`` scripts/calibration.py: 2-sigma coverage of the reported variance.

Writes ``OUT/report.md`` (every table, with the command that produced it, and the pictures) and
``OUT/report.json`` (commands, exit codes, seconds).  A failing benchmark is reported and the
others still run; the exit code is non-zero if any failed.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = ROOT / "scripts"
BUNNY = ROOT.parent / "shared" / "data" / "stanford_bunny"


def _jobs(out: Path, quick: bool) -> list[tuple[str, list[str]]]:
    q = ["--quick"] if quick else []
    py = sys.executable
    jobs = [
        ("peers", [py, str(SCRIPTS / "bench.py"), "--out", str(out / "peers"), *q]),
    ]
    if (BUNNY / "data" / "bun.conf").exists():
        jobs.append(("figures", [py, str(SCRIPTS / "figures.py"), str(out / "peers" / "bunny" / "surfkf_fuse"),
                                 "--ground-truth", str(BUNNY / "reconstruction" / "bun_zipper.ply"), "--up", "y",
                                 "--view=15,60", "--view=-35,60", "--figures", str(out / "figures")]))
    jobs += [
        ("example-fuse", [py, "-m", "surfkf", "fuse", str(ROOT / "meshes" / "example" / "manifest.json"),
                          "-o", str(out / "example"), "--save-frames", "--quiet"]),
        ("example-figures", [py, str(SCRIPTS / "figures.py"), str(out / "example"), "--ground-truth",
                             str(ROOT / "meshes" / "example" / "ground_truth.ply"), "--figures",
                             str(out / "example-figures")]),
        ("deforming", [py, str(SCRIPTS / "bench_deforming.py"), "--out", str(out / "deforming"), *q]),
        ("speed", [py, str(SCRIPTS / "bench_fuse_speed.py"), *q]),
        ("solver", [py, str(SCRIPTS / "bench_solver.py"), *q, "--json", str(out / "solver.json")]),
        ("variance", [py, str(SCRIPTS / "bench_variance.py"), *(["--sizes", "100", "200"] if quick else [])]),
        ("calibration", [py, str(SCRIPTS / "calibration.py"), *q]),
    ]
    return jobs


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--quick", action="store_true", help="small sizes everywhere (minutes, not an hour)")
    ap.add_argument("--skip", nargs="*", default=[], metavar="NAME", help="benchmarks to leave out")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    report, md = [], [f"# surfkf benchmarks ({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())})", ""]
    for name, cmd in _jobs(args.out, args.quick):
        if name in args.skip:
            continue
        t0 = time.perf_counter()
        print(f"bench_all: {name}: {' '.join(cmd)}", file=sys.stderr, flush=True)
        p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
        dt = time.perf_counter() - t0
        (args.out / f"{name}.log").write_text(p.stdout + "\n--- stderr ---\n" + p.stderr)
        report.append(dict(name=name, command=cmd, returncode=p.returncode, seconds=round(dt, 1)))
        rel = [c.replace(str(ROOT) + "/", "") for c in cmd[1:]]
        md += [f"## {name}", "", f"`python {' '.join(rel)}` — exit {p.returncode}, {dt:.0f} s", ""]
        if name == "peers" and (args.out / "peers" / "results.md").exists():
            md += [(args.out / "peers" / "results.md").read_text(), ""]
        elif name == "deforming" and (args.out / "deforming" / "results.md").exists():
            md += [(args.out / "deforming" / "results.md").read_text(), "", "![deforming](deforming/deforming.png)", ""]
        elif name == "figures":
            md += ["![error](figures/error.png)", "", "![std](figures/std.png)", ""]
        elif name == "example-figures":
            md += ["Error and mean posterior std after every frame:", "", "![per frame](example-figures/per_frame.png)",
                   "", "![error](example-figures/error.png)", "", "![std](example-figures/std.png)", ""]
        else:
            md += ["```", p.stdout.strip()[-6000:], "```", ""]
        if p.returncode != 0:
            md += ["", f"**failed** (see `{name}.log`):", "", "```", p.stderr.strip()[-2000:], "```", ""]
    (args.out / "report.md").write_text("\n".join(md))
    (args.out / "report.json").write_text(json.dumps(report, indent=1))
    print(args.out / "report.md")
    return 1 if any(r["returncode"] for r in report) else 0


if __name__ == "__main__":
    sys.exit(main())
