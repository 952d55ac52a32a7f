"""``surfkf sample``: random surfaces from the prior (eq. 18) or the posterior of a fit (App. C).

Writes ``OUTDIR/sample_NNN.ply`` (each a random surface: the MAP or template surface moved along its
normals by a draw of the offsets), ``OUTDIR/mean.ply`` (with ``variance``),
``OUTDIR/envelope_minus.ply`` / ``envelope_plus.ply`` (the +-k sigma confidence envelope, Fig. 4)
and ``OUTDIR/std.png`` (the surface coloured by its standard deviation), all atomically.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .errors import InputError

__all__ = ["run_sample"]


def _points(args):
    from .fuse_cli import frame_points
    from .io import load_sequence

    seq = load_sequence(args.inputs, default_sigma=args.sigma)
    clouds, sigmas = [], []
    for fr in seq:
        P, _ = frame_points(fr)
        if P.shape[0]:
            clouds.append(P)
            s = args.sigma if args.sigma is not None else (fr.sigma or 0.001)
            sigmas.append(np.full(P.shape[0], s))
    if not clouds:
        raise InputError("no points in any input: nothing to sample a posterior from")
    return np.vstack(clouds), np.concatenate(sigmas)


def run_sample(args) -> int:
    from .cli import _log
    from .fit import fit_surface
    from .io import write_mesh_ply
    from .prior import prior_stiffness, smoothness_weight
    from .sampling import sample_posterior, sample_prior
    from .templates import sphere_template
    from .uncertainty import confidence_envelope, posterior_variance, render_std_png

    if args.samples < 1:
        raise InputError(f"--samples: expected >= 1, got {args.samples}")
    if not args.envelope > 0:
        raise InputError(f"--envelope: expected a positive number of sigmas, got {args.envelope}")
    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(args.seed)
    if args.kind == "posterior":
        if not args.inputs:
            raise InputError("a posterior needs INPUT data (or use --kind prior)")
        P, s = _points(args)
        res = fit_surface(P, s, args.template, resolution=args.resolution, prior=args.prior,
                          smoothing=args.smoothing)
        mesh, A = res.mesh, res.system
        var = posterior_variance(A, method="auto", rng=rng).variance
        # Offsets ~ N(0, A^-1) along the normals of the MAP surface (eq. 39, LDL^T route).
        D = sample_posterior(A, np.zeros(mesh.n_vertices), args.samples, rng=rng, method="cholesky")
    else:
        if args.inputs:
            P, _ = _points(args)
            mesh = sphere_template(P, args.resolution) if args.template in ("auto", "sphere") else None
        else:
            V0 = np.random.default_rng(0).standard_normal((4, 3))  # placeholder cloud: a 0.1 m sphere
            mesh = sphere_template(0.1 * V0 / np.linalg.norm(V0, axis=1, keepdims=True), args.resolution or 2562)
        if mesh is None:
            raise InputError("--kind prior supports the sphere template")
        # The Gibbs prior p(u) ~ exp(-1/2 lam u^T K u) of the offsets (eq. 18), with the smoothing
        # length as the correlation scale; lam from a unit data density of 1/sigma^2 per area.
        sigma = args.sigma or 0.001
        ell = args.smoothing or mesh.mean_edge_length
        lam = smoothness_weight(1.0 / sigma**2 / mesh.vertex_areas.mean(), ell, args.prior)
        K = prior_stiffness(mesh, args.prior) * lam
        D = sample_prior(K, args.samples, rng=rng)
        var = np.var(D, axis=0) if D.shape[0] > 1 else np.zeros(mesh.n_vertices)
    D = np.asarray(D).T  # (n_samples, n) -> one column per sample
    N = mesh.vertex_normals
    for j in range(D.shape[1]):
        write_mesh_ply(out / f"sample_{j:03d}.ply", mesh.V + D[:, j, None] * N, mesh.F)
    write_mesh_ply(out / "mean.ply", mesh.V, mesh.F, {"variance": var})
    lo, hi = confidence_envelope(mesh.V, N, var, k=args.envelope)
    write_mesh_ply(out / "envelope_minus.ply", lo, mesh.F)
    write_mesh_ply(out / "envelope_plus.ply", hi, mesh.F)
    render_std_png(out / "std.png", mesh.V, mesh.F, np.sqrt(var), title=f"{args.kind} standard deviation (m)")
    _log(args, f"surfkf sample: {D.shape[1]} {args.kind} samples, envelope +-{args.envelope:g} sigma -> {out}")
    return 0
