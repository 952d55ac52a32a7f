#!/usr/bin/env python3
"""Compare a reconstructed mesh with a ground-truth mesh: accuracy, completeness, chamfer, F-scores.

    python scripts/evaluate.py RECONSTRUCTION.ply GROUND_TRUTH.ply [--json OUT.json]

Distances in millimetres; definitions in :mod:`surfkf.metrics`.
"""

from __future__ import annotations

import argparse
import sys


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("reconstruction")
    ap.add_argument("ground_truth")
    ap.add_argument("--samples", type=int, default=200_000)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    from surfkf.errors import SurfkfError
    from surfkf.io import read_mesh, write_json
    from surfkf.metrics import compare_meshes, is_closed

    try:
        V, F = read_mesh(args.reconstruction)
        Vg, Fg = read_mesh(args.ground_truth)
    except SurfkfError as exc:
        print(f"evaluate: error: {exc}", file=sys.stderr)
        return 2
    m = compare_meshes(V, F, Vg, Fg, n_samples=args.samples)
    m["closed"] = bool(is_closed(F))
    keys = [k for k in ("accuracy", "completeness", "chamfer") if k in m]
    print("  ".join(f"{k} {m[k] * 1e3:.3f} mm" for k in keys), end="")
    fs = "  ".join(f"F@{t * 1e3:g}mm {f:.3f}" for t, f in zip(m["thresholds"], m["fscore"]))
    print(f"  {fs}  closed {m['closed']}")
    if args.json:
        write_json(args.json, m)
    return 0


if __name__ == "__main__":
    sys.exit(main())
