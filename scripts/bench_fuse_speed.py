#!/usr/bin/env python3
"""Per-frame cost and accuracy of sequential fusion (issue #4) against open3d TSDF fusion.

    python scripts/bench_fuse_speed.py            # blob, 12 views 640x480, templates ~10k and ~40k vertices
    python scripts/bench_fuse_speed.py --quick    # 6 views, a ~2.5k-vertex template

The same simulated 640x480 depth frames (blob of ``surfkf.shapes``, range noise ``--sigma``,
``--outliers`` gross outliers along the rays) are fused by

* ``step``: :meth:`surfkf.fuse.Fuser.step` on the back-projected world points (closest points);
* ``step_depth``: :meth:`surfkf.fuse.Fuser.step_depth` (projective data association);
* ``tsdf``: open3d ``VoxelBlockGrid`` (``scripts/bench_peers.tsdf_fuse``) with the voxel edge
  equal to the template's mean edge length; its seconds are integration plus marching cubes, so
  its per-frame time includes its share of one mesh extraction.

The template is the one ``surfkf fuse`` starts from with its defaults
(:func:`surfkf.fuse_template.fuse_template` on the first frames: the implicit level-set
template, low-pass filtered; ``--template sphere3``: a sphere fitted to the first three frames,
this benchmark's template before); building it is not timed (TSDF's volume allocation is not
either), nor is the ``Fuser`` construction (the prior and the solver's multigrid hierarchy,
both functions of the template), which the notes report beside the per-frame time, with the
per-frame time it would give if spread over the frames.  Accuracy: :func:`surfkf.metrics.compare_meshes`
against the ground truth (chamfer = mean of accuracy and completeness, F-score at 1 mm).
Per-frame seconds are wall-clock means over the frames of the better of two runs for every
method (the first run warms up: open3d's allocations; surfkf's compiled kernels, loaded from
numba's cache, and scipy's imports); the ratio is to TSDF's per-frame time.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_peers import tsdf_fuse  # noqa: E402


def make_data(n_views: int, sigma: float, outliers: float, seed: int):
    from surfkf.shapes import blob
    from surfkf.simulate import Intrinsics, static_sequence

    V, F = blob(6)
    K = Intrinsics.from_fov(640, 480, 40.0)
    seq = static_sequence(V, F, n_views=n_views, intrinsics=K, sigma=sigma, outlier_fraction=outliers, rng=seed)
    return V, F, K, seq


def make_template(seq, resolution: int, sigma: float, settings, kind: str = "cli"):
    """The template ``surfkf fuse`` would start from, or (``kind='sphere3'``) a sphere fitted to the first 3 frames.

    ``cli``: :func:`surfkf.fuse_template.fuse_template` on the CLI's preview (the first
    ``PREVIEW_FRAMES`` frames, at most ``PREVIEW_POINTS`` points, normals toward each camera).
    """
    from surfkf.fit import fit_surface
    from surfkf.fuse_cli import PREVIEW_FRAMES, PREVIEW_POINTS
    from surfkf.fuse_template import fuse_template
    from surfkf.normals import oriented_normals, subsample_scans
    from surfkf.simulate import depth_scan_to_points
    from surfkf.templates import sphere_template

    if kind == "sphere3":
        P0 = np.vstack([depth_scan_to_points(f.scan).points_world for f in seq.frames[:3]])
        P0 = P0[np.random.default_rng(0).choice(len(P0), min(len(P0), 100_000), replace=False)]
        return fit_surface(P0, sigma, sphere_template(P0, resolution=resolution), max_iterations=40).mesh
    scans = [(depth_scan_to_points(f.scan).points_world, f.camera.pose[:3, 3]) for f in seq.frames[:PREVIEW_FRAMES]]
    scans = subsample_scans(scans, PREVIEW_POINTS)
    P0 = np.vstack([P for P, _ in scans])
    N0 = np.vstack([oriented_normals(P, c - P) for P, c in scans])
    origins = np.array([c for _, c in scans])
    _, template, _ = fuse_template(P0, N0, settings, resolution=resolution, origins=origins, sigma=sigma)
    return template


def run_fuser(template, seq, sigma: float, mode: str, settings, depth_options):
    from surfkf.fuse import Fuser
    from surfkf.simulate import backproject_depth

    t0 = time.perf_counter()
    fu = Fuser(template, settings)
    setup = time.perf_counter() - t0
    seconds, lin = [], []
    for fr in seq.frames:
        K = fr.camera.intrinsics
        t0 = time.perf_counter()
        if mode == "step":
            P, _ = backproject_depth(fr.scan.depth, K)
            st = fu.step(fr.camera.sensor_to_world(P), sigma, fr.time)
        else:
            st = fu.step_depth(fr.scan.depth, K, fr.camera.pose, sigma, fr.time, **depth_options)
        seconds.append(time.perf_counter() - t0)
        lin.append(st.linearizations)
    return fu.vertices(), np.array(seconds), np.array(lin), setup


def score(Vr, Fr, V, F, n_samples):
    from surfkf.metrics import compare_meshes

    m = compare_meshes(Vr, Fr, V, F, n_samples=n_samples)
    return m["chamfer"], m["fscore"][list(m["thresholds"]).index(1e-3)] if "thresholds" in m else m["fscore"][1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="6 views and one ~2.5k-vertex template")
    ap.add_argument("--resolutions", type=int, nargs="+", default=None, help="template vertex counts [10000 40000]")
    ap.add_argument("--views", type=int, default=None, help="frames [12; 6 with --quick]")
    ap.add_argument("--sigma", type=float, default=0.001, help="range noise in metres [0.001]")
    ap.add_argument("--outliers", type=float, default=0.05, help="outlier fraction [0.05]")
    ap.add_argument("--rtol", type=float, default=None, help="FuseSettings.rtol [its default]")
    ap.add_argument("--iterations", type=int, default=None, help="FuseSettings.iterations [its default]")
    ap.add_argument("--samples-per-face", type=int, default=None, help="step_depth samples per triangle")
    ap.add_argument("--no-bilinear", action="store_true", help="step_depth: nearest-pixel depth lookup")
    ap.add_argument("--skip-step", action="store_true", help="leave out the (slow) point path")
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--template", choices=("cli", "sphere3"), default="cli",
                    help="cli: what surfkf fuse starts from [default]; sphere3: a sphere fitted to 3 frames")
    args = ap.parse_args(argv)

    from surfkf.fuse import FuseSettings

    res = args.resolutions or ([2500] if args.quick else [10000, 40000])
    views = args.views or (6 if args.quick else 12)
    n_samples = 50_000 if args.quick else 200_000
    kw = {k: v for k, v in dict(rtol=args.rtol, iterations=args.iterations).items() if v is not None}
    settings = FuseSettings(**kw)
    depth_options = dict(bilinear=not args.no_bilinear)
    if args.samples_per_face:
        depth_options["samples_per_face"] = args.samples_per_face
    V, F, K, seq = make_data(views, args.sigma, args.outliers, args.seed)
    depths = [f.scan.depth for f in seq.frames]
    poses = [f.camera.pose for f in seq.frames]
    import open3d  # noqa: F401  (import cost outside every timing)

    rows = []
    for r in res:
        tm = make_template(seq, r, args.sigma, settings, args.template)
        voxel = tm.mean_edge_length
        # TSDF: best of two runs (the first one warms open3d up)
        t_tsdf = np.inf
        for _ in range(2):
            Vt, Ft, s = tsdf_fuse(depths, K.K, poses, voxel)
            t_tsdf = min(t_tsdf, s / views)
        ch, f1 = score(Vt, Ft, V, F, n_samples)
        rows.append(("tsdf", tm.n_vertices, f"voxel {voxel * 1e3:.2f} mm", t_tsdf, 1.0, ch, f1, ""))
        for mode in ("step", "step_depth"):
            if mode == "step" and args.skip_step:
                continue
            # best of two runs, as TSDF: the first one loads the compiled kernels (numba) and warms scipy
            runs = [run_fuser(tm, seq, args.sigma, mode, settings, depth_options) for _ in range(2)]
            Vr, sec, lin, setup = min(runs, key=lambda run: run[1].sum())
            ch, f1 = score(Vr, tm.F, V, F, n_samples)
            with_setup = (setup + sec.sum()) / views
            rows.append((mode, tm.n_vertices, f"edge {voxel * 1e3:.2f} mm", sec.mean(), sec.mean() / t_tsdf, ch, f1,
                         f"median frame {np.median(sec):.3f} s = {np.median(sec) / t_tsdf:.2f}x TSDF, first frame "
                         f"(sets the filter up) {sec[0]:.3f} s ({runs[0][1][0]:.3f} s in the first run), "
                         f"{lin.mean():.2f} lin/frame; Fuser setup (prior, multigrid hierarchy; not in s / frame) "
                         f"{setup:.3f} s, with it {with_setup:.3f} s / frame = {with_setup / t_tsdf:.2f}x TSDF"))
    print(f"\nblob(6), {views} views 640x480, sigma {args.sigma * 1e3:g} mm, {args.outliers:.0%} outliers; "
          f"settings {kw or 'defaults'}; step_depth {depth_options}\n")
    print("| method | vertices | spacing | s / frame | x TSDF | chamfer (mm) | F@1mm | notes |")
    print("|---|---|---|---|---|---|---|---|")
    for m, n, sp_, s, ratio, ch, f1, note in rows:
        print(f"| {m} | {n} | {sp_} | {s:.3f} | {ratio:.2f} | {ch * 1e3:.3f} | {f1:.3f} | {note} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
