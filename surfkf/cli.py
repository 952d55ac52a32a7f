"""Command-line interface: a thin shell over the Python API.

Every failure the user can cause (missing or corrupt files, bad manifests, NaN poses, bad
options) ends with one line ``surfkf: error: ...`` on stderr and exit code 2; an interrupted run
exits with 130 after writing what it promised (checkpoints); an unexpected internal error prints
one line and exits with 70 (set ``SURFKF_DEBUG=1`` to see the traceback).  Outputs are written
atomically, so a failed run never damages earlier results.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import sys
import time
from pathlib import Path

from .errors import InputError, Interrupted, SurfkfError
from .threads import single_blas_thread

__all__ = ["main", "build_parser"]

EXIT_USAGE = 2
EXIT_INTERRUPTED = 130
EXIT_INTERNAL = 70


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (v > 0 and v < float("inf")):
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text!r}")
    return v


def _nonneg_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (v >= 0 and v < float("inf")):
        raise argparse.ArgumentTypeError(f"expected a finite number >= 0, got {text!r}")
    return v


def _outliers(text: str):
    if text in ("auto", "off"):
        return text
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected auto, off or a fraction in (0, 1), got {text!r}") from None
    if not 0 < v < 1:
        raise argparse.ArgumentTypeError(f"expected a fraction in (0, 1), got {text!r}")
    return v


def _memory(text: str):
    if text in ("rest", "sticky"):
        return text
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected rest, sticky or a blend in [0, 1], got {text!r}") from None
    if not 0 <= v <= 1:
        raise argparse.ArgumentTypeError(f"expected a blend in [0, 1], got {text!r}")
    return v


def _resolution(text: str) -> float:
    v = _positive_float(text)
    if v >= 1 and v != int(v):
        raise argparse.ArgumentTypeError(f"expected a vertex count (integer >= 1) or a spacing in metres (< 1), got {text!r}")
    return int(v) if v >= 1 else v


def _smoothing(text: str):
    if text == "auto":
        return text
    try:
        return _positive_float(text)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"expected a length in metres (> 0) or 'auto', got {text!r}") from None


def _add_model_options(p: argparse.ArgumentParser, command: str = "fuse") -> None:
    p.add_argument("--template", default="auto",
                   help="auto (all-round data: the closed level set of an implicit fit to the oriented points; "
                        "one-sided data: a plane patch), implicit, sphere, plane, or a mesh file (vertex order "
                        "kept) [default: auto]")
    p.add_argument("--resolution", type=_resolution, default=None,
                   help="template vertex count (>= 1) or vertex spacing in metres (< 1) "
                        f"[default: follows the data density, ~{24 if command == 'fit' else 8} points per vertex]")
    p.add_argument("--prior", choices=("thin-plate", "membrane"), default="thin-plate",
                   help="smoothness energy (Appendix A) [default: thin-plate]")
    if command == "fit":
        p.add_argument("--smoothing", type=_smoothing, default=None,
                       help="smoothing length in metres (the prior weight is set so that it balances the data at "
                            "this wavelength), or auto: chosen from the data by Stein's unbiased risk estimate "
                            "around the default (more accurate on dense all-round scans; its variance is not yet "
                            "calibrated) [default: for a template the command builds at the default resolution, "
                            "the mean edge of a mesh with ~8 points per vertex, else the template's mean edge "
                            "length]")
    else:
        p.add_argument("--smoothing", type=_positive_float, default=None,
                       help="smoothing length in metres: the prior weight is set so that it balances the data at "
                            "this wavelength [default: the template's mean edge length]")
    p.add_argument("--sigma", type=_positive_float, default=None,
                   help="range noise standard deviation in metres [default: the manifest's, else 0.001]")
    p.add_argument("--measurement", choices=("spring", "slippery", "point-to-plane"), default=None,
                   help="data attachment: fixed springs at the closest point, slippery springs (Appendix B, "
                        "eq. 37; fit only) or their point-to-plane limit [default: spring for fit, "
                        "point-to-plane for fuse]")
    p.add_argument("--outliers", type=_outliers, default="auto",
                   help="contaminated-Gaussian sensor (eq. 35): auto (epsilon estimated), off, or a fixed "
                        "outlier fraction [default: auto]")
    p.add_argument("--quiet", action="store_true", help="no progress output")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="surfkf",
        description="Physically-based Bayesian surface reconstruction and Kalman fusion of range scans "
                    "(Szeliski & Terzopoulos).",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    pf = sub.add_parser("fit", help="fit one surface to point clouds already in one world frame",
                        description="Fit a template surface to point clouds (MAP estimate, eq. 12) and write "
                                    "it as a binary PLY with a per-vertex 'variance' property.")
    pf.add_argument("inputs", nargs="+", metavar="INPUT",
                    help="point files (.ply .pcd .xyz .txt .npy .npz), folders of them, a JSON manifest, "
                         "or a Stanford .conf file")
    pf.add_argument("-o", "--output", required=True, metavar="OUT.ply", help="output mesh")
    pf.add_argument("--report", metavar="REPORT.json", default=None, help="also write fit statistics as JSON")
    pf.add_argument("--max-iterations", type=int, default=60)
    pf.add_argument("--association", choices=("projective", "closest"), default="projective",
                    help="projective: once the fit has adapted, points of frames whose sensor position is known "
                         "attach where their rays cross the surface (unbiased for along-ray noise); closest: "
                         "closest points only [default: projective]")
    pf.add_argument("--no-variance", action="store_true", help="skip the per-vertex variance")
    kind = pf.add_mutually_exclusive_group()
    kind.add_argument("--posterior-variance", action="store_true",
                    help="write the Bayesian posterior diag(A^-1) along the normal as 'variance' instead of the "
                         "default calibrated per-vertex mean squared error (noise part at the noise scale estimated "
                         "from the residuals, plus the discretization offset and the prior's pull; "
                         "surfkf.calibration, docs/uncertainty.md)")
    # The calibrated variance became the default; the old opt-in flag is still accepted.
    kind.add_argument("--calibrated-variance", action="store_true", help=argparse.SUPPRESS)
    _add_model_options(pf, "fit")
    pf.set_defaults(func=_cmd_fit)

    try:
        from .fuse_cli import add_fuse_parser, add_sample_parser
    except ImportError:  # pragma: no cover - during development only
        pass
    else:
        add_fuse_parser(sub, _add_model_options)
        add_sample_parser(sub)
    return parser


class Progress:
    """A one-line progress display with rate and ETA; silent when quiet or not on a terminal."""

    def __init__(self, total: int, label: str, quiet: bool = False, stream=None):
        self.total = max(int(total), 1)
        self.label = label
        self.stream = stream or sys.stderr
        self.enabled = not quiet and hasattr(self.stream, "isatty") and self.stream.isatty()
        self.t0 = time.perf_counter()
        self.done = 0

    def update(self, done: int, extra: str = "") -> None:
        self.done = done
        if not self.enabled:
            return
        el = time.perf_counter() - self.t0
        rate = done / el if el > 0 else 0.0
        eta = (self.total - done) / rate if rate > 0 else float("nan")
        width = 28
        fill = int(width * done / self.total)
        bar = "#" * fill + "-" * (width - fill)
        self.stream.write(f"\r{self.label} [{bar}] {done}/{self.total} {rate:5.2f}/s ETA {eta:5.0f}s {extra}   ")
        self.stream.flush()

    def close(self) -> None:
        if self.enabled:
            self.stream.write("\n")
            self.stream.flush()


def _log(args, msg: str) -> None:
    if not getattr(args, "quiet", False):
        print(msg, file=sys.stderr)


def _implicit_or_auto_template(kind, clouds, frames, origins, resolution, sigma=None):
    """``auto``/``implicit`` templates for fit: normals oriented per scan (toward its sensor)."""
    import numpy as np

    from .fuse_cli import PREVIEW_POINTS
    from .implicit import dense_samples
    from .normals import scan_normals, subsample_scans
    from .templates import (FIT_POINTS_PER_VERTEX, TEMPLATE_MIN_POINTS, TEMPLATE_POINTS_PER_VERTEX, _target_vertices,
                            implicit_or_sphere, template_kind)

    P = np.vstack(clouds)
    kind_in = kind
    kind = template_kind(kind, P, origins, True)
    if kind != "implicit":
        return kind
    # The template needs no more points than fuse's preview, nor than TEMPLATE_POINTS_PER_VERTEX per
    # vertex (but TEMPLATE_MIN_POINTS for coarse ones); normals are per scan, so subsample per scan.
    if resolution is None:  # the resolution follows all the data, not the subsample
        resolution = _target_vertices(P.shape[0], None, FIT_POINTS_PER_VERTEX)
    cap = PREVIEW_POINTS
    if float(resolution) >= 1.0:  # a vertex count
        cap = min(cap, max(int(TEMPLATE_POINTS_PER_VERTEX * float(resolution)), TEMPLATE_MIN_POINTS))
    scans = subsample_scans(list(zip(clouds, frames)), cap)
    P = np.vstack([p for p, _ in scans])
    N = np.vstack(scan_normals(scans))
    keep, areas = dense_samples(P)  # stray returns would add blobs to the implicit field
    _, T, problem = implicit_or_sphere(kind_in, P[keep], N[keep], resolution=resolution, sigma=sigma, areas=areas)
    if problem:
        print(f"surfkf: warning: the implicit template failed ({problem}); using a sphere", file=sys.stderr)
    return T


def _cmd_fit(args) -> int:
    import numpy as np

    from .fit import fit_surface
    from .fuse_cli import frame_points
    from .io import load_sequence, write_json, write_mesh_ply

    out = Path(args.output)
    if not out.parent.exists():
        raise InputError(f"{out}: output folder {out.parent} does not exist")
    seq = load_sequence(args.inputs, default_sigma=args.sigma)
    clouds, sigmas, origins, frames = [], [], [], []
    dropped = 0
    for fr in seq:
        Pw, nd = frame_points(fr)
        dropped += nd
        if Pw.shape[0] == 0:
            continue
        clouds.append(Pw)
        frames.append(fr)
        s = args.sigma if args.sigma is not None else (fr.sigma if fr.sigma is not None else 0.001)
        sigmas.append(np.full(Pw.shape[0], s))
        if fr.sensor_position is not None:
            origins.append(fr.sensor_position)
    if not clouds:
        raise InputError("no points in any input: nothing to fit")
    if dropped:
        print(f"surfkf: warning: dropped {dropped} points with NaN/inf coordinates", file=sys.stderr)
    P = np.vstack(clouds)
    s = np.concatenate(sigmas)
    _log(args, f"surfkf fit: {P.shape[0]} points from {len(clouds)} scan(s)")
    t0 = time.perf_counter()
    template = args.template
    if template in ("auto", "implicit"):
        template = _implicit_or_auto_template(template, clouds, frames, np.array(origins) if origins else None,
                                              args.resolution, float(np.median(s)))
    from .normals import sensor_directions

    smoothing = args.smoothing
    if smoothing is None and args.resolution is None and not isinstance(template, str):
        from .prior import default_smoothing

        smoothing = default_smoothing(template, P.shape[0])  # as fit_surface's own default template
    res = fit_surface(
        P, s, template, resolution=args.resolution, prior=args.prior, smoothing=smoothing,
        measurement=args.measurement or "spring", outliers=args.outliers,
        origins=np.array(origins) if origins else None,
        toward=sensor_directions(zip(clouds, frames)) if args.association == "projective" else None,
        max_iterations=args.max_iterations,
        callback=None if args.quiet else (lambda i, m, st: _log(
            args, f"  iteration {i}: residual RMS {st['residual_rms'] * 1e3:.3f} mm, step {st['step_rms'] * 1e3:.3f} mm")),
    )
    props = {}
    calibration = None
    if not (args.posterior_variance or args.no_variance):
        from .calibration import CALIBRATION_ERRORS, calibrated_fit_variance

        try:
            cal = calibrated_fit_variance(res, P)
        except CALIBRATION_ERRORS as e:  # e.g. a system the sparse factorization cannot take
            print(f"surfkf: warning: calibrated variance failed ({e}); writing the posterior variance", file=sys.stderr)
        else:
            props["variance"] = cal.variance
            calibration = dict(noise_scale=float(cal.noise_scale), data_parameters=float(cal.gamma))
    if not args.no_variance and "variance" not in props:
        props["variance"] = res.normal_variance()
    write_mesh_ply(out, res.V, res.F, props or None)
    seconds = time.perf_counter() - t0
    _log(args, f"surfkf fit: wrote {out} ({res.mesh.n_vertices} vertices) in {seconds:.1f} s")
    if args.report:
        write_json(args.report, dict(
            command="fit", inputs=[str(i) for i in args.inputs], n_points=int(P.shape[0]),
            n_dropped_nonfinite=int(dropped), settings=dict(res.settings, association=args.association),
            converged=res.converged,
            energy=res.energy, iterations=res.iterations, seconds=seconds,
            variance="off" if args.no_variance else ("calibrated" if calibration else "posterior"),
            calibration=calibration,
        ))
    return 0


def _raise_interrupted(signum, _frame):
    raise Interrupted(signum)


@contextlib.contextmanager
def _interrupts_raise():
    """SIGINT and SIGTERM raise :class:`~surfkf.errors.Interrupted` while the command runs.

    A signal the caller ignores (``SIG_IGN``: a background job, ``trap '' INT``) stays ignored.
    """
    old = {}
    try:
        for s in (signal.SIGINT, signal.SIGTERM):
            if signal.getsignal(s) is not signal.SIG_IGN:
                old[s] = signal.signal(s, _raise_interrupted)
    except ValueError:  # not the main thread: leave the handlers alone
        pass
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def _lighter_open3d() -> None:
    """Keep ``import open3d`` from importing the parts surfkf never uses.

    open3d 0.19's ``__init__`` ends with ``import open3d.ml``, whose datasets import
    scikit-learn (1.1 s of the 2.1 s import), and its visualization package imports the plotly
    viewer and with it dash (0.6 s); every command paid for both.  Placeholder modules in their
    place (only in this process, only if open3d is not loaded yet) skip them; everything surfkf
    calls (geometry, t.geometry, pipelines, io) is untouched.  Only for the console script
    (``main()`` without ``argv``): an embedding process keeps its open3d whole.
    """
    import types

    if "open3d" in sys.modules:
        return

    def unavailable(*_args, **_kwargs):
        raise RuntimeError("open3d's plotly viewer is not loaded by the surfkf command line")

    sys.modules.setdefault("open3d.ml", types.ModuleType("open3d.ml", "Open3D-ML, not loaded by surfkf"))
    plotly = types.ModuleType("open3d.visualization.draw_plotly", "not loaded by surfkf")
    plotly.draw_plotly = plotly.draw_plotly_server = unavailable
    sys.modules.setdefault("open3d.visualization.draw_plotly", plotly)


def main(argv=None) -> int:
    """Entry point of the ``surfkf`` console script; returns the exit code."""
    if argv is None:  # the console script or ``python -m surfkf``: this process is ours
        _lighter_open3d()
    parser = build_parser()
    args = parser.parse_args(argv)
    debug = os.environ.get("SURFKF_DEBUG") == "1"
    try:
        with _interrupts_raise(), single_blas_thread():  # see surfkf.threads
            return int(args.func(args) or 0)
    except (Interrupted, KeyboardInterrupt):
        print("surfkf: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except SurfkfError as exc:
        if debug:
            raise
        print(f"surfkf: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except MemoryError:
        print("surfkf: error: out of memory (try a lower --resolution)", file=sys.stderr)
        return EXIT_USAGE
    except OSError as exc:  # disk full, permissions: the user's to fix, not a bug
        if debug:
            raise
        print(f"surfkf: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except Exception as exc:  # noqa: BLE001 - last resort: one line, no traceback
        if debug:
            raise
        print(f"surfkf: internal error: {type(exc).__name__}: {exc} (set SURFKF_DEBUG=1 for a traceback)",
              file=sys.stderr)
        return EXIT_INTERNAL


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
