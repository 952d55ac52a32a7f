#!/usr/bin/env python3
"""Calibration of the reported posterior variance on synthetic scans with known noise (issue #5).

    python scripts/calibration.py [--quick] [--objects blob0 ...] [--sigmas 1 ...]
                                  [--resolutions default 2562 ...] [--methods spring ...] [--width 160]

For every object x noise level x resolution x method it simulates 12 all-round depth scans
(``surfkf.simulate.static_sequence``, 160 x 120 px, along-ray Gaussian noise ``sigma``), runs
the fit (``fit_surface``; springs, point-to-plane, slippery springs) or the sequential fusion
(``Fuser.step`` over the frames' points, or ``Fuser.step_depth`` over the depth images with
``fuse-depth``) with DEFAULT settings from the template the CLI would build (``surfkf
fit``: the implicit template; ``surfkf fuse``: :func:`surfkf.fuse_template.fuse_template`, the
implicit template low-pass filtered), normals oriented toward each camera, and compares every vertex's true error --
its signed distance to the ground-truth surface -- with the reported standard deviation along
the normal:

* ``raw``: ``FitResult.normal_variance()`` / ``Fuser.normal_variance()`` as they are;
* ``cal``: :func:`surfkf.calibration.calibrated_normal_variance` (noise scale from the
  residuals, type-II ML, plus the mesh's discretization variance; see docs/uncertainty.md).

Decomposition: the same pipeline on noise-free scans (same cameras, settings and template) gives the
*bias* (deterministic error: discretization and prior pull); ``total - bias`` is the noise part.
Columns: coverage at 1 and 2 reported std (ideal 0.683 / 0.954), RMS of the total / bias /
noise error, median reported std, ``z = std(e_noise / std_raw)`` and ``z_cal`` = the same against
the calibrated noise part (1 when it is calibrated), ``bias_corr`` = correlation of the predicted
bias with the noise-free error, and the calibration's noise scale ``s`` and median discretization std.
Prints a Markdown table; ``--json`` also writes the rows.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

OBJECTS = ("blob0", "blob3", "ellipsoid", "rounded-box")
METHODS = ("spring", "point-to-plane", "slippery", "fuse", "fuse-depth")
#: Image width of the simulated scans (height 3/4 of it); --width.
SCAN = {"width": 160}
TRUTH_LEVEL = 6  # 40962-vertex ground truth: its own chord error (~5 um) is far below the errors


def make_object(name: str):
    """Ground-truth ``(V, F)`` of a named genus-0 test object (about 0.25 m across)."""
    from surfkf.shapes import blob, icosphere

    if name.startswith("blob"):
        seed = int(name[4:] or 0)
        amp = {0: 0.25, 3: 0.35}.get(seed, 0.3)
        return blob(TRUTH_LEVEL, rng=seed, amplitude=amp)
    U, F = icosphere(TRUTH_LEVEL, 1.0)
    if name == "ellipsoid":
        return U * np.array([0.14, 0.10, 0.075]), F
    if name == "rounded-box":
        # superellipsoid |x|^4 + |y|^4 + |z|^4 = 1: flat faces, curved edges (curvature varies 0..)
        r = np.sum(U**4, axis=1) ** -0.25
        return U * r[:, None] * np.array([0.11, 0.09, 0.08]), F
    raise SystemExit(f"unknown object {name!r}; choose from {OBJECTS}")


def simulate(V, F, sigma: float, seed: int):
    from surfkf.simulate import depth_scan_to_points, static_sequence

    from surfkf.simulate import Intrinsics

    seq = static_sequence(V, F, 12, rng=seed, sigma=sigma, intrinsics=Intrinsics.from_fov(SCAN["width"], SCAN["width"] * 3 // 4, 40.0))
    scans = [depth_scan_to_points(fr.scan) for fr in seq.frames]
    origins = np.array([fr.scan.camera.center for fr in seq.frames])
    return [s.points_world for s in scans], origins, seq


def cli_template(kind, P, origins, nominal, resolution):
    """The template the CLI starts from: ``surfkf fit`` (implicit, Taubin-smoothed) or
    ``surfkf fuse`` (:func:`surfkf.fuse_template.fuse_template`), normals toward each sensor."""
    from surfkf.fit import isolated_points
    from surfkf.fuse import FuseSettings
    from surfkf.fuse_template import fuse_template
    from surfkf.normals import oriented_normals
    from surfkf.templates import FIT_POINTS_PER_VERTEX, POINTS_PER_VERTEX, _target_vertices, implicit_or_sphere

    N = np.vstack([oriented_normals(p, origins[k] - p) for k, p in enumerate(P)])
    Q = np.vstack(P)
    if resolution is None:  # fit: its own default density (its smoothing: see one_case)
        per_vertex = POINTS_PER_VERTEX if kind.startswith("fuse") else FIT_POINTS_PER_VERTEX
        resolution = _target_vertices(Q.shape[0], None, per_vertex)
    if kind.startswith("fuse"):
        return fuse_template(Q, N, FuseSettings(), origins=origins, sigma=nominal, resolution=resolution)[1]
    keep = ~isolated_points(Q)
    return implicit_or_sphere("auto", Q[keep], N[keep], resolution=resolution, sigma=nominal)[1]  # as surfkf fit


def run_fit(P, template, nominal, method, smoothing=None):
    from surfkf.fit import fit_surface

    return fit_surface(np.vstack(P), np.concatenate([np.full(len(p), nominal) for p in P]), template,
                       measurement=method, smoothing=smoothing)


def run_fuse(P, template, nominal):
    from surfkf.fuse import Fuser

    fuser = Fuser(template)
    for k, p in enumerate(P):
        fuser.step(p, nominal, float(k))
    return fuser


def run_fuse_depth(seq, template, nominal):
    """``surfkf fuse``'s path for depth frames: projective association (Fuser.step_depth)."""
    from surfkf.fuse import Fuser

    fuser = Fuser(template)
    for k, fr in enumerate(seq.frames):
        fuser.step_depth(fr.scan.depth, fr.scan.camera.intrinsics, fr.scan.camera.pose, nominal, float(k))
    return fuser


def estimate(kind, P, template, nominal, seq=None, smoothing=None):
    if kind.startswith("fuse"):
        fu = run_fuse_depth(seq, template, nominal) if kind == "fuse-depth" else run_fuse(P, template, nominal)
        return fu, fu.vertices(), fu.template.F
    res = run_fit(P, template, nominal, kind, smoothing)
    return res, res.V, res.F


def calibrated(kind, est, P, nominal):
    from surfkf import calibration

    pts = np.vstack(P)
    if kind.startswith("fuse"):
        return calibration.calibrated_fuser_variance(est, [(p, nominal) for p in P])
    return calibration.calibrated_fit_variance(est, pts)


def one_case(obj, sigma, resolution, kind, seed, with_cal=True):
    from surfkf.metrics import signed_distances
    from surfkf.uncertainty import coverage

    Vt, Ft = make_object(obj)
    P, origins, seq = simulate(Vt, Ft, sigma, seed)
    P0, _, seq0 = simulate(Vt, Ft, 0.0, seed)
    t0 = time.perf_counter()
    T = cli_template(kind, P, origins, sigma, resolution)
    smoothing = None
    if resolution is None and not kind.startswith("fuse"):  # as `surfkf fit` with its own template
        from surfkf.prior import default_smoothing

        smoothing = default_smoothing(T, sum(map(len, P)))
    est, V, F = estimate(kind, P, T, sigma, seq, smoothing)
    seconds = time.perf_counter() - t0
    var = est.normal_variance()
    # the noise-free reference starts from the same template: its error is the bias of the pipeline
    _, V0, _ = estimate(kind, P0, T, sigma, seq0, smoothing)
    e = signed_distances(V, Vt, Ft)
    e0 = signed_distances(V0, Vt, Ft) if V0.shape == V.shape else np.zeros_like(e)
    std = np.sqrt(np.maximum(var, 1e-30))
    row = dict(object=obj, sigma_mm=sigma * 1e3, n=int(V.shape[0]), method=kind, seed=seed,
               points=int(sum(map(len, P))), seconds=round(seconds, 2),
               raw1=coverage(e, std, 1.0), raw2=coverage(e, std, 2.0),
               rms_mm=float(np.sqrt(np.mean(e**2)) * 1e3), bias_mm=float(np.sqrt(np.mean(e0**2)) * 1e3),
               mean_bias_mm=float(np.mean(e0) * 1e3),
               noise_mm=float(np.sqrt(np.mean((e - e0) ** 2)) * 1e3), std_mm=float(np.median(std) * 1e3),
               z_noise=float(np.std((e - e0) / std)))
    if with_cal:
        cal = calibrated(kind, est, P, sigma)
        cstd = np.sqrt(cal.variance)
        row.update(cal1=coverage(e, cstd, 1.0), cal2=coverage(e, cstd, 2.0), scale=cal.noise_scale,
                   z_cal=float(np.std((e - e0) / np.sqrt(np.maximum(cal.noise, 1e-30)))),
                   bias_corr=float(np.corrcoef(e0, cal.bias)[0, 1]) if np.std(cal.bias) > 0 else float("nan"),
                   disc_mm=float(np.median(np.sqrt(cal.discretization)) * 1e3),
                   cal_std_mm=float(np.median(cstd) * 1e3))
    return row


COLUMNS = [("object", "{}"), ("sigma_mm", "{:g}"), ("n", "{}"), ("method", "{}"), ("seed", "{}"),
           ("raw1", "{:.3f}"), ("raw2", "{:.3f}"), ("cal1", "{:.3f}"), ("cal2", "{:.3f}"),
           ("rms_mm", "{:.3f}"), ("bias_mm", "{:.3f}"), ("mean_bias_mm", "{:+.3f}"), ("noise_mm", "{:.3f}"),
           ("std_mm", "{:.3f}"), ("z_noise", "{:.2f}"), ("z_cal", "{:.2f}"), ("bias_corr", "{:.2f}"),
           ("scale", "{:.2f}"), ("disc_mm", "{:.3f}"),
           ("cal_std_mm", "{:.3f}"), ("seconds", "{:.1f}")]


def table(rows) -> str:
    cols = [c for c in COLUMNS if any(c[0] in r for r in rows)]
    out = ["| " + " | ".join(c for c, _ in cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        out.append("| " + " | ".join(f.format(r[c]) if c in r else "-" for c, f in cols) + " |")
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="one object, 1 mm, default resolution, spring + fuse")
    ap.add_argument("--objects", nargs="+", default=list(OBJECTS))
    ap.add_argument("--sigmas", nargs="+", type=float, default=[0.5, 1.0, 2.0], help="millimetres")
    ap.add_argument("--resolutions", nargs="+", default=["default", "2562", "10242"])
    ap.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    ap.add_argument("--seeds", nargs="+", type=int, default=[1])
    ap.add_argument("--raw-only", action="store_true", help="skip the calibrated variance")
    ap.add_argument("--width", type=int, default=SCAN["width"],
                    help=f"image width of the scans, height 3/4 of it [{SCAN['width']}]")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    SCAN["width"] = int(args.width)
    if args.quick:
        args.objects, args.sigmas, args.resolutions, args.methods = ["blob0"], [1.0], ["default"], ["spring", "fuse"]
    rows = []
    header = False
    for obj in args.objects:
        for s in args.sigmas:
            for res in args.resolutions:
                for kind in args.methods:
                    for seed in args.seeds:
                        r = None if res == "default" else int(res)
                        rows.append(one_case(obj, s * 1e-3, r, kind, seed, with_cal=not args.raw_only))
                        lines = table(rows[-1:]).splitlines()
                        print("\n".join(lines if not header else lines[-1:]), flush=True)
                        header = True
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
