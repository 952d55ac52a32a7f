"""``surfkf fuse`` and ``surfkf sample``: command-line shells over :mod:`surfkf.fuse` and sampling.

Outputs of ``fuse`` (all written atomically: temp file in the same folder, then rename):

* ``OUTDIR/surface.ply``: binary PLY, vertex ``x y z variance`` (calibrated mean squared error of
  the position along the vertex normal, :mod:`surfkf.calibration`, squared metres; the posterior
  variance with ``--posterior-variance`` or non-sticky memory), faces ``vertex_indices``;
* ``OUTDIR/frames/NNNNNN.ply`` after every frame with ``--save-frames`` (NNNNNN: 0-based position);
* ``OUTDIR/report.json``: settings and per-frame statistics;
* ``OUTDIR/checkpoint.npz``: the filter state every few frames/seconds, for ``--resume``.
"""

from __future__ import annotations

import hashlib
import json
import sys
import time
from pathlib import Path

import numpy as np

from .errors import InputError, Interrupted, ResumeError
from .fuse_template import TEMPLATE_PRIOR_SMOOTHING, fuse_template

__all__ = ["add_fuse_parser", "add_sample_parser", "frame_points", "run_fuse"]

CHECKPOINT = "checkpoint.npz"
PREVIEW_FRAMES = 10
PREVIEW_POINTS = 200_000


def add_fuse_parser(sub, add_model_options) -> None:
    from .cli import _memory, _nonneg_float, _positive_float
    from .fuse import FuseSettings

    d = FuseSettings()
    p = sub.add_parser(
        "fuse", help="fuse a sequence of range scans with the physically-based Kalman filter",
        description="Fuse point-cloud or depth-image frames into one surface that improves with every frame "
                    "(information-form Kalman filter, paper sec. 4). Writes OUTDIR/surface.ply (with per-vertex "
                    "'variance'), OUTDIR/report.json and a checkpoint for --resume.",
    )
    p.add_argument("inputs", nargs="+", metavar="INPUT",
                   help="point files (.ply .pcd .xyz .txt .npy .npz), a folder of them (natural order), a JSON "
                        "manifest, or a Stanford .conf file")
    p.add_argument("-o", "--output", required=True, metavar="OUTDIR", help="output folder (created if needed)")
    add_model_options(p)
    p.add_argument("--memory", default="sticky", type=_memory,
                   help="where smoothness lives: sticky (the surface keeps what it has seen), rest (it relaxes to "
                        "the template when data vanish) or a blend in [0, 1] (1 = sticky); for a deforming object "
                        "0.5 tracks best (docs/deforming.md) [default: sticky]")
    from .fuse import STATIC_PROCESS_NOISE

    p.add_argument("--process-noise", type=_nonneg_float, default=None, metavar="M_PER_SQRT_S",
                   help="how fast the object may change: standard deviation of its random change per sqrt(second), "
                        f"metres [default: {STATIC_PROCESS_NOISE:g} with --memory sticky (a static object), "
                        "3 x the sensor sigma with rest or a blend (a deforming object); rule of thumb: the largest "
                        "expected speed of the surface along its normal x sqrt(1 s), and at least 3 sigma]")
    p.add_argument("--relax-time", type=_positive_float, default=d.relax_time, metavar="SECONDS",
                   help="time constant of the relaxation to the rest shape in rest/blend mode; with frames 1 s apart "
                        f"50 empty frames relax the smoothest deformation by exp(-50/T) [default: {d.relax_time:g} s]")
    p.add_argument("--iterations", type=int, default=d.iterations,
                   help=f"maximum linearizations per frame (iterated EKF) [default: {d.iterations}]")
    p.add_argument("--association", choices=("projective", "closest"), default="projective",
                   help="projective: depth frames project the surface into the image (cost proportional to the "
                        "surface), and points of frames with a known sensor attach where their rays cross the "
                        "surface; closest: every point (depth frames back-projected) attaches to its closest surface "
                        "point [default: projective]")
    p.add_argument("--template-smoothing", type=_nonneg_float, default=TEMPLATE_PRIOR_SMOOTHING, metavar="LENGTHS",
                   help="low-pass the implicit (or pre-fitted sphere/plane) template by a thin-plate prior at this many "
                        "smoothing lengths before fusing "
                        "(0: off; less keeps fine detail of clean real scans, more averages noisy ones) "
                        f"[default: {TEMPLATE_PRIOR_SMOOTHING:g}]")
    p.add_argument("--save-frames", action="store_true", help="write OUTDIR/frames/NNNNNN.ply after every frame")
    p.add_argument("--resume", action="store_true",
                   help="continue an interrupted run from OUTDIR/checkpoint.npz (same inputs and settings)")
    p.add_argument("--checkpoint-every", type=int, default=5, metavar="FRAMES",
                   help="write a checkpoint every FRAMES frames (and at least every 30 s) [default: 5]")
    p.add_argument("--variance", choices=("auto", "exact", "probe", "off"), default="auto",
                   help="posterior variance method for the outputs [default: auto]")
    p.add_argument("--posterior-variance", action="store_true",
                   help="write surface.ply's 'variance' as the posterior diag(S^-1) along the normal instead of the "
                        "calibrated per-vertex mean squared error (noise level from the residuals of all frames, "
                        "re-read at the end; the estimate's noise under the filter's own information; "
                        "discretization offset; docs/uncertainty.md). The calibrated variance is the default with "
                        "--memory sticky; rest/blend memory and --save-frames outputs always carry the posterior "
                        "(computed by --variance's method)")
    p.set_defaults(func=run_fuse)


def frame_points(frame):
    """World-frame points of a frame and the number of non-finite points dropped from it."""
    ps = frame.read()
    P = ps.points @ frame.pose[:3, :3].T + frame.pose[:3, 3]
    return P, int(ps.n_dropped_nonfinite)


def _settings_from_args(args):
    from .fuse import FuseSettings

    meas = args.measurement or "point-to-plane"
    return FuseSettings(
        prior=args.prior, smoothing=args.smoothing, measurement=meas, outliers=args.outliers,
        memory=args.memory, process_noise=args.process_noise, relax_time=args.relax_time,
        iterations=args.iterations,
    ).validate()


def _preview(seq, with_normals: bool = True):
    """Points of the first frames (subsampled), sensor origins and outward normals (or None).

    Places and sizes the template; the normals (each scan's oriented toward its sensor, see
    :func:`surfkf.normals.scan_normals`) let ``auto`` build the implicit template.
    """
    from .normals import scan_normals, subsample_scans

    scans, origins = [], []
    for fr in seq[:PREVIEW_FRAMES]:
        P, _ = frame_points(fr)
        if P.shape[0]:
            scans.append((P, fr))
            if fr.sensor_position is not None:
                origins.append(fr.sensor_position)
    if not scans:
        raise InputError(f"none of the first {min(len(seq), PREVIEW_FRAMES)} frames has points: cannot place a template")
    scans = subsample_scans(scans, PREVIEW_POINTS)
    P = np.vstack([p for p, _ in scans])
    N = np.vstack(scan_normals(scans)) if with_normals and P.shape[0] >= 32 else None
    return P, (np.array(origins) if origins else None), N


def _fingerprint(seq, settings, args) -> str:
    h = hashlib.sha256()
    h.update(seq.fingerprint().encode())
    h.update(json.dumps(settings.to_dict(), sort_keys=True, default=str).encode())
    h.update(json.dumps(dict(template=str(args.template), resolution=args.resolution, sigma=args.sigma,
                             association=getattr(args, "association", "projective"),
                             template_smoothing=getattr(args, "template_smoothing", TEMPLATE_PRIOR_SMOOTHING)),
                        sort_keys=True).encode())
    return h.hexdigest()


def _write_surface(path: Path, fuser, variance_method: str, variance=None) -> None:
    """The fuser's surface with ``variance`` (default: its posterior by ``variance_method``, or none)."""
    from .io import write_mesh_ply

    if variance is None and variance_method != "off":
        variance = fuser.normal_variance(method=variance_method)
    write_mesh_ply(path, fuser.vertices(), fuser.template.F, None if variance is None else {"variance": variance})


class _WorldFrames:
    """The sequence's frames as world-frame ``(points, sigma)``, read from disk on every pass."""

    def __init__(self, seq, sigma, default_sigma):
        self.seq, self.sigma, self.default_sigma = seq, sigma, default_sigma

    def __iter__(self):
        for fr in self.seq:
            P, _ = frame_points(fr)
            P = P[np.isfinite(P).all(axis=1)]
            s = self.sigma if self.sigma is not None else (fr.sigma if fr.sigma is not None else self.default_sigma)
            if P.shape[0]:
                yield P, s


def _calibrated_variance(fuser, seq, args, default_sigma):
    """:func:`surfkf.calibration.calibrated_fuser_variance` over every frame (re-read one at a time)."""
    from .calibration import calibrated_fuser_variance

    return calibrated_fuser_variance(fuser, _WorldFrames(seq, args.sigma, default_sigma))


def run_fuse(args) -> int:
    """``surfkf fuse``: returns the exit code (130 after an interrupt, with a checkpoint written)."""
    from .cli import _interrupts_raise

    with _interrupts_raise():  # SIGINT/SIGTERM -> Interrupted, also when called without main()
        return _run_fuse(args)


def _run_fuse(args) -> int:
    from .cli import Progress, _log
    from .fuse import Fuser
    from .io import load_checkpoint, load_sequence, save_checkpoint, write_json
    from .normals import sensors_known
    from .surface import TriMesh

    settings = _settings_from_args(args)
    # The calibration replays a filter that keeps all data: sticky memory only.
    calibrated = not getattr(args, "posterior_variance", False) and args.variance != "off" \
        and settings.memory == "sticky"
    if args.checkpoint_every < 1:
        raise InputError(f"--checkpoint-every: expected >= 1, got {args.checkpoint_every}")
    seq = load_sequence(args.inputs, default_sigma=args.sigma)
    if len(seq) == 0:
        raise InputError("the input holds no frames")
    outdir = Path(args.output)
    if outdir.exists() and not outdir.is_dir():
        raise InputError(f"{outdir}: exists and is not a folder")
    fp = _fingerprint(seq, settings, args)
    ckpt = outdir / CHECKPOINT
    rows: list = []
    dropped_total = 0
    template_seconds = 0.0
    template_kind_used = "checkpoint"
    t_start = time.perf_counter()
    if args.resume:
        if not ckpt.exists():
            raise ResumeError(f"{ckpt}: no checkpoint to resume from (run without --resume first)")
        arrays, meta = load_checkpoint(ckpt)
        if meta.get("fingerprint") != fp:
            raise ResumeError(f"{ckpt}: was written for different inputs or settings; refusing to resume "
                              "(run without --resume to start over)")
        template = TriMesh(arrays.pop("template_V"), arrays.pop("template_F"))
        fuser = Fuser(template, settings)
        fuser.load_state(arrays)
        rows = list(meta.get("frames", []))
        template_kind_used = str(meta.get("template_kind", "checkpoint"))
        dropped_total = int(meta.get("n_dropped_nonfinite", 0))
        _log(args, f"surfkf fuse: resuming after frame {fuser.frames_done - 1} of {len(seq)}")
    else:
        outdir.mkdir(parents=True, exist_ok=True)
        t_tmpl = time.perf_counter()
        P0, origins, N0 = _preview(seq, with_normals=args.template in ("auto", "implicit"))
        s0 = args.sigma if args.sigma is not None else (seq[0].sigma or 0.001)
        template_kind_used, template, notes = fuse_template(
            P0, N0, settings, template=args.template, resolution=args.resolution, origins=origins, sigma=s0,
            template_smoothing=args.template_smoothing)
        for note in notes:
            print(f"surfkf: warning: {note}", file=sys.stderr)
        fuser = Fuser(template, settings)
        template_seconds = time.perf_counter() - t_tmpl
    if args.save_frames:
        (outdir / "frames").mkdir(parents=True, exist_ok=True)

    def checkpoint():
        arrays = fuser.state_arrays()
        arrays.update(template_V=fuser.template.V, template_F=fuser.template.F)
        save_checkpoint(ckpt, arrays, dict(fingerprint=fp, frames=rows, n_dropped_nonfinite=dropped_total,
                                           template_kind=template_kind_used))

    bar = Progress(len(seq), "fusing", quiet=args.quiet)
    last_ckpt = time.perf_counter()
    default_sigma = args.sigma if args.sigma is not None else 0.001
    # Points attach along their sensor's rays where the frame says where the sensor was: a
    # position inside the template's (1-99 %) box is none (world-frame points, identity pose).
    # Decided from the template, so a resumed run decides alike.
    box = np.quantile(fuser.template.V, [0.01, 0.99], axis=0)

    def ray_directions(fr, P):
        if args.association != "projective" or P.shape[0] == 0 or not sensors_known([(P, fr)], box)[0]:
            return None
        return fr.toward_sensor(P)

    warned = False
    try:
        for i in range(fuser.frames_done, len(seq)):
            fr = seq[i]
            sigma = args.sigma if args.sigma is not None else (fr.sigma if fr.sigma is not None else default_sigma)
            if fr.kind == "depth" and args.association == "projective":
                # Project the surface into the image instead of searching neighbours: work
                # proportional to the surface, not the frame's pixels (PNG depth is finite).
                st = fuser.step_depth(fr.depth_image(), fr.intrinsics, fr.pose, sigma, fr.time, index=i)
                nd = 0
            else:
                P, nd = frame_points(fr)
                st = fuser.step(P, sigma, fr.time, index=i, toward=ray_directions(fr, P))
            if nd:
                dropped_total += nd
                if not warned:
                    print(f"surfkf: warning: {fr.source}: dropped {nd} points with NaN/inf coordinates "
                          "(counted in report.json; further drops are not reported here)", file=sys.stderr)
                    warned = True
            row = dict(st.__dict__)
            row["n_dropped_nonfinite"] = nd
            rows.append(row)
            if args.save_frames:
                _write_surface(outdir / "frames" / f"{i:06d}.ply", fuser, args.variance)
            bar.update(i + 1, f"res {st.residual_rms * 1e3:.2f} mm" if st.points_in else "no data")
            if (i + 1) % args.checkpoint_every == 0 or time.perf_counter() - last_ckpt > 30:
                checkpoint()
                last_ckpt = time.perf_counter()
    except (KeyboardInterrupt, Interrupted):
        bar.close()
        checkpoint()
        print(f"surfkf: interrupted after frame {fuser.frames_done - 1}; checkpoint written, continue with "
              "--resume", file=sys.stderr)
        return 130
    bar.close()
    checkpoint()  # every frame is in: an interrupt during the variance loses nothing (--resume writes it)
    calibration, variance = None, None
    if calibrated:
        from .calibration import CALIBRATION_ERRORS

        try:
            cal = _calibrated_variance(fuser, seq, args, default_sigma)
        except CALIBRATION_ERRORS as e:  # e.g. a system the sparse factorization cannot take
            print(f"surfkf: warning: calibrated variance failed ({e}); writing the posterior variance", file=sys.stderr)
            calibrated = False
        else:
            calibration = dict(noise_scale=float(cal.noise_scale), data_parameters=float(cal.gamma))
            variance = cal.variance
    _write_surface(outdir / "surface.ply", fuser, args.variance, variance)
    write_json(outdir / "report.json", dict(
        command="fuse", inputs=[str(x) for x in args.inputs], n_frames=len(seq),
        n_vertices=fuser.template.n_vertices, template=str(args.template), template_kind=template_kind_used,
        settings=settings.to_dict(),
        prior_weight=fuser.lam, smoothing=fuser.smoothing, n_dropped_nonfinite=dropped_total,
        variance="off" if args.variance == "off" else ("calibrated" if calibrated else "posterior"),
        calibration=calibration,
        seconds=time.perf_counter() - t_start, template_seconds=template_seconds, frames=rows,
    ))
    _log(args, f"surfkf fuse: {len(seq)} frames -> {outdir / 'surface.ply'} ({fuser.template.n_vertices} vertices)")
    return 0


def add_sample_parser(sub) -> None:
    from .cli import _resolution
    p = sub.add_parser(
        "sample", help="draw random surfaces from the prior or the posterior of a fit",
        description="Fit (or take) a surface and write random surfaces from the Gibbs prior (eq. 18) or the "
                    "posterior (Appendix C), plus the +-k sigma confidence envelope.",
    )
    p.add_argument("inputs", nargs="*", metavar="INPUT", help="point data for a posterior (as for fit)")
    p.add_argument("-o", "--output", required=True, metavar="OUTDIR")
    p.add_argument("--template", default="auto")
    p.add_argument("--resolution", type=_resolution, default=None)
    p.add_argument("--prior", choices=("thin-plate", "membrane"), default="thin-plate")
    p.add_argument("--smoothing", type=float, default=None)
    p.add_argument("--sigma", type=float, default=None)
    p.add_argument("--kind", choices=("posterior", "prior"), default="posterior")
    p.add_argument("-n", "--samples", type=int, default=4)
    p.add_argument("--envelope", type=float, default=2.0, metavar="K", help="write +-K sigma surfaces [default: 2]")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_cmd_sample)


def _cmd_sample(args) -> int:
    from .sample_cli import run_sample

    return run_sample(args)
