#!/usr/bin/env python3
"""Benchmark of posterior-variance methods against the exact diag(A^-1).

Problems: N x N grids, membrane or thin-plate prior (unit weight and spacing), a random 5 % of the
nodes observed with sigma = 0.1.  For every size the script times one MAP solve (multigrid setup +
solve to rtol 1e-8, the reference cost), the exact selected inversion (``selinv``), the block
Rao-Blackwellized Monte-Carlo estimate (``'samples'``, reusing the MAP solver's hierarchy),
distance-k colouring probing (``'probe'``) and the paper's column solves (timed on 32 columns and
extrapolated to all n), and reports the mean relative error per vertex against the exact variance
and the error each estimate states.

Run one size at a time on a shared machine, e.g.::

    python scripts/bench_variance.py --sizes 100 224 316 500 --priors membrane thin_plate
    python scripts/bench_variance.py --sizes 1000 --priors membrane --skip probe columns
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import scipy.sparse as sp

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from surfkf.solve import MapSolver  # noqa: E402
from surfkf.variance import posterior_variance, selinv_available  # noqa: E402


def _d1(n):
    return sp.diags([-np.ones(n - 1), np.ones(n - 1)], [0, 1], shape=(n - 1, n)).tocsr()


def _d2(n):
    return sp.diags([np.ones(n - 2), -2 * np.ones(n - 2), np.ones(n - 2)], [0, 1, 2], shape=(n - 2, n)).tocsr()


def grid_prior(N, prior):
    """``(K, G)`` with ``K = G^T G`` on an open N x N grid."""
    I = sp.eye(N)
    if prior == "membrane":
        G = sp.vstack([sp.kron(I, _d1(N)), sp.kron(_d1(N), I)])
    else:
        G = sp.vstack([sp.kron(I, _d2(N)), np.sqrt(2.0) * sp.kron(_d1(N), _d1(N)), sp.kron(_d2(N), I)])
    G = G.tocsr()
    return (G.T @ G).tocsr(), G


def problem(N, prior, seed=0, frac=0.05, sigma=0.1):
    rng = np.random.default_rng(seed)
    K, G = grid_prior(N, prior)
    n = N * N
    idx = np.sort(rng.choice(n, int(frac * n), replace=False))
    H = sp.csr_matrix((np.ones(idx.size), (np.arange(idx.size), idx)), shape=(idx.size, n))
    Rinv = np.full(idx.size, sigma**-2)
    A = (K + H.T @ sp.diags(Rinv) @ H).tocsr()
    b = H.T @ (Rinv * rng.standard_normal(idx.size))
    yy, xx = np.mgrid[0:N, 0:N]
    X = np.column_stack([xx.ravel(), yy.ravel()]).astype(float)
    return A, b, G, H, Rinv, X


def run(N, prior, skip, n_samples, patch_size):
    A, b, G, H, Rinv, X = problem(N, prior)
    n = A.shape[0]
    rows = []
    t = time.perf_counter()
    solver = MapSolver(A, method="rs" if prior == "membrane" else "sa", order=1 if prior == "membrane" else 2, coordinates=X)
    _, info = solver.solve(b)
    t_map = time.perf_counter() - t
    rows.append(dict(method="MAP solve (reference)", seconds=t_map, note=f"{solver.method}, {info.iterations} CG its"))
    exact = None
    if "exact" not in skip and selinv_available():
        r = posterior_variance(A, method="exact")
        exact = r.variance
        rows.append(dict(method="exact (selinv)", seconds=r.seconds, mre=0.0, stated=0.0))
    if "samples" not in skip:
        r = posterior_variance(
            A, method="samples", n_samples=n_samples, patch_size=patch_size, rng=1, solver=solver, prior_factor=G, H=H, Rinv=Rinv
        )
        d = r.details
        rows.append(
            dict(
                method=f"samples ({n_samples}, block RBMC)",
                seconds=r.seconds,
                mre=None if exact is None else float(np.mean(np.abs(r.variance - exact) / exact)),
                stated=r.relative_error,
                note=f"solves {d['seconds_solves']:.2f}s, patches {d['seconds_patches']:.2f}s, "
                f"patch {d['mean_patch_size']:.0f}/{d['max_patch_size']}, exact part {d['conditional_fraction']:.0%}",
            )
        )
    if "probe" not in skip:
        r = posterior_variance(A, method="probe", n_probes=32, rng=1, solver=solver)
        rows.append(
            dict(
                method="probe (<= 32 colours)",
                seconds=r.seconds,
                mre=None if exact is None else float(np.mean(np.abs(r.variance - exact) / exact)),
                stated=r.relative_error,
                note=f"distance {r.details['distance']}, {r.details['n_colours']} colours + 16 check columns",
            )
        )
    if "columns" not in skip:
        idx = np.random.default_rng(2).choice(n, 32, replace=False)
        r = posterior_variance(A, method="columns", indices=idx, solver=solver, rtol=1e-8)
        err = None if exact is None else float(np.mean(np.abs(r.variance - exact[idx]) / exact[idx]))
        rows.append(dict(method="columns (all n, extrapolated)", seconds=r.seconds * n / idx.size, mre=err, stated=r.relative_error, note="32 columns timed"))
    for row in rows:
        row.update(prior=prior, n=n, ratio=row["seconds"] / t_map)
    return rows


def fmt(v, spec):
    return "-" if v is None else format(v, spec)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[100, 224, 316, 500], help="grid side N (n = N^2)")
    ap.add_argument("--priors", nargs="+", default=["membrane", "thin_plate"], choices=["membrane", "thin_plate"])
    ap.add_argument("--skip", nargs="*", default=[], choices=["exact", "samples", "probe", "columns"])
    ap.add_argument("--n-samples", type=int, default=16)
    ap.add_argument("--patch-size", type=int, default=96)
    ap.add_argument("--json", type=Path, help="also write the rows as JSON")
    args = ap.parse_args(argv)
    if not selinv_available():
        print("note: selinv is not installed: no exact reference, errors are not measured", file=sys.stderr)
    all_rows = []
    print("| prior | n | method | seconds | x MAP | mean rel. error | stated | notes |")
    print("|---|---|---|---|---|---|---|---|")
    for N in args.sizes:
        for prior in args.priors:
            for row in run(N, prior, set(args.skip), args.n_samples, args.patch_size):
                all_rows.append(row)
                print(
                    f"| {row['prior']} | {row['n']} | {row['method']} | {row['seconds']:.2f} | {row['ratio']:.1f} | "
                    f"{fmt(row.get('mre'), '.3f')} | {fmt(row.get('stated'), '.3f')} | {row.get('note', '')} |",
                    flush=True,
                )
    if args.json:
        args.json.write_text(json.dumps(all_rows, indent=1))


if __name__ == "__main__":
    main()
