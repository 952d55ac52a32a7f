#!/usr/bin/env python3
"""Pictures of a ``surfkf fuse`` result: signed error, standard deviation, and per-frame curves.

    python scripts/figures.py OUTDIR --ground-truth GT.ply [--figures DIR] [--up y] [--view=20,60 --view=-35,60]

Writes into ``--figures`` (default ``OUTDIR/figures``):

* ``error.png``: the fused surface coloured by its signed distance to the ground truth
  (mm, +: outside), one picture per view;
* ``std.png``: the same views coloured by the posterior standard deviation along the normal
  (the ``variance`` vertex property of ``surface.ply``);
* ``per_frame.png`` when ``OUTDIR/frames/`` exists (``surfkf fuse --save-frames``): chamfer
  distance to the ground truth and mean standard deviation after every frame.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np


def _views(text):
    out = []
    for item in text:
        e, a = item.split(",")
        out.append((float(e), float(a)))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("outdir", type=Path, help="a surfkf fuse output folder")
    ap.add_argument("--ground-truth", type=Path, required=True, metavar="GT.ply")
    ap.add_argument("--figures", type=Path, default=None, help="where to write the PNGs [default: OUTDIR/figures]")
    ap.add_argument("--up", default="z", choices=("x", "y", "z"), help="world axis pointing up [default: z]")
    ap.add_argument("--view", action="append", default=None, metavar="ELEV,AZIM", dest="views",
                    help="a camera direction in degrees, repeatable; write negative ones as --view=-35,60 "
                         "[default: 20,-60 and -35,60]")
    ap.add_argument("--size", default="560,420", help="pixels per view, W,H [default: 560,420]")
    ap.add_argument("--error-range", type=float, default=0.5, metavar="MM",
                    help="colour range of the signed error, +-MM [default: 0.5]")
    args = ap.parse_args(argv)

    from surfkf.io import read_mesh, read_mesh_data, write_png
    from surfkf.metrics import compare_meshes, signed_distances
    from surfkf.render import render_scalar_figure

    surf = args.outdir / "surface.ply"
    if not surf.exists():
        print(f"figures: error: {surf} not found (run surfkf fuse first)", file=sys.stderr)
        return 2
    figdir = args.figures or args.outdir / "figures"
    figdir.mkdir(parents=True, exist_ok=True)
    md = read_mesh_data(surf)
    Vg, Fg = read_mesh(args.ground_truth)
    err = signed_distances(md.V, Vg, Fg)
    size = tuple(int(x) for x in args.size.split(","))
    views = _views(args.views or ["20,-60", "-35,60"])
    r = args.error_range * 1e-3

    def strip(name, values, **opt):
        parts = [render_scalar_figure(md.V, md.F, values, view=v, size=size, up=args.up, **opt) for v in views]
        write_png(figdir / f"{name}.png", np.concatenate(parts, axis=1))
        return figdir / f"{name}.png"

    written = [strip("error", err, label="signed error (mm)", scale=1e3, cmap="coolwarm", vmin=-r, vmax=r)]
    if "variance" in md.vertex_properties:
        std = np.sqrt(np.maximum(md.vertex_properties["variance"], 0.0))
        written.append(strip("std", std, label="posterior std (mm)", scale=1e3, cmap="viridis"))
    frames = sorted((args.outdir / "frames").glob("*.ply")) if (args.outdir / "frames").is_dir() else []
    if frames:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        ch, sd = [], []
        for f in frames:
            m = read_mesh_data(f)
            ch.append(compare_meshes(m.V, m.F, Vg, Fg, n_samples=50_000)["chamfer"] * 1e3)
            v = m.vertex_properties.get("variance")
            sd.append(float(np.mean(np.sqrt(np.maximum(v, 0)))) * 1e3 if v is not None else np.nan)
        fig = Figure(figsize=(7, 3.5), dpi=100)
        FigureCanvasAgg(fig)
        ax = fig.add_subplot(111)
        idx = [int(f.stem) for f in frames]
        ax.plot(idx, ch, "o-", label="chamfer to ground truth")
        ax.plot(idx, sd, "s--", label="mean posterior std")
        ax.set_xlabel("frame")
        ax.set_ylabel("mm")
        ax.set_yscale("log")
        ax.legend()
        ax.grid(alpha=0.3)
        fig.tight_layout()
        p = figdir / "per_frame.png"
        tmp = figdir / ".per_frame.png"
        fig.savefig(tmp)
        tmp.replace(p)
        written.append(p)
    for p in written:
        print(p)
    return 0


if __name__ == "__main__":
    sys.exit(main())
