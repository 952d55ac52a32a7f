#!/usr/bin/env python
"""Benchmark the MAP solve (eqs. 12-13): assembly, multigrid setup and solve against direct solvers.

For membrane and thin-plate priors on square grids and on icospheres, the script builds the MAP
system ``A = lam K + H^T R^-1 H`` of random sparse springs (25 % as many spring points as nodes,
bilinear interpolation on grids, barycentric on meshes, stiffness ``1/sigma^2``) and times

* assembly: the prior stiffness ``K`` (once per geometry) and one scan's data term
  (``H`` and :func:`surfkf.solve.map_system`);
* :class:`surfkf.solve.MapSolver` (``method='auto'``): setup, a cold solve from zero, and the
  *per-scan* situation -- same sparsity, a new data term (new spring points and noise), the
  hierarchy reused through :meth:`MapSolver.update` and the previous solution as warm start;
* scipy's sparse direct solver (``splu``, what ``spsolve`` and :class:`DirectSolver` use):
  factor + solve;
* CHOLMOD (scikit-sparse, optional): symbolic analysis once, then numeric refactorization + solve
  per scan -- the direct solver's own per-scan situation;
* pyamg's defaults (``smoothed_aggregation_solver(A)`` without ``B``, ``ruge_stuben_solver(A)``)
  and the alternative MapSolver method, as CG preconditioners, for the iteration counts behind
  the choice of multigrid.

Times are wall-clock seconds, the best of the repeated scans (the machine is shared: the best
is the least disturbed).  "SpMV-eq" is a solve time divided by the time of one ``A @ x``.
Memory: the multigrid hierarchy's own arrays (everything but the caller's ``A``) and, for the
smaller cases, the tracemalloc peak of setup + first solve and of one update + solve; for
CHOLMOD the growth of the process's resident memory when the factor is made.

Smoothing is set by a length ``ell`` in units of the node spacing ``h = sqrt(area / N)``: the
prior weight is ``lam = w rho ell^(2 q)`` (``q`` = 1 membrane, 2 thin plate, ``w = 1/sigma^2``,
``rho`` = spring points per unit area), the scale below which the prior dominates the springs.
``moderate``: ``ell = 2 h`` (about 3 springs under the smoothing disc); ``strong``: ``ell = 16 h``
(about 200).

Usage::

    python scripts/bench_solver.py --quick                      # small sizes, < 1 minute
    python scripts/bench_solver.py --json bench.json            # everything (tens of minutes)
    python scripts/bench_solver.py --sizes 512,40k --energies thin_plate

``--sizes`` takes grid sides (``512`` = 512 x 512 nodes) and icosphere sizes (``40k``: the
icosphere with the nearest vertex count, 10k 40k 160k 640k = subdivisions 5..8).
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import json
import math
import os
import platform
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from surfkf.grid_energy import grid_coordinates, grid_interpolation, membrane_energy_grid, thin_plate_energy_grid  # noqa: E402
from surfkf.mesh_energy import membrane_energy, thin_plate_energy  # noqa: E402
from surfkf.solve import MapSolver, map_system  # noqa: E402
from surfkf.surface import barycentric_matrix  # noqa: E402
from surfkf.templates import icosphere  # noqa: E402

ORDER = {"membrane": 1, "thin_plate": 2}
SMOOTHING = {"moderate": 2.0, "strong": 16.0}  # ell / h
FULL_SIZES = "64,128,256,512,1024,2048,10k,40k,160k,640k"
QUICK_SIZES = "64,128,256,10k,40k"
SIGMA = 0.01
OBSERVED = 0.25  # spring points per node


# ------------------------------------------------------------------------------------------------
# problems
# ------------------------------------------------------------------------------------------------


def parse_size(tok: str):
    """``'512'`` -> ('grid', 512); ``'40k'`` -> ('sphere', subdivisions with the nearest count)."""
    tok = tok.strip().lower()
    if tok.endswith("k"):
        want = float(tok[:-1]) * 1000
        sub = min(range(0, 10), key=lambda s: abs(math.log((10 * 4**s + 2) / want)))
        return "sphere", sub
    return "grid", int(tok)


def size_label(domain: str, size: int) -> str:
    return f"grid {size}^2" if domain == "grid" else f"sphere {10 * 4**size + 2}"


def n_unknowns(domain: str, size: int) -> int:
    return size * size if domain == "grid" else 10 * 4**size + 2


class Problem:
    """Geometry, prior and a reproducible sequence of scans (new spring points and noise each).

    Every scan's matrix is stored on one fixed sparsity pattern (``K``'s pattern plus every
    coupling a spring can make: the four nodes of any grid cell, the edges of any triangle),
    with explicit zeros where this scan has no spring: CHOLMOD's numeric refactorization needs
    the pattern of the analysed matrix, and the multigrid gets the same matrix.
    """

    def __init__(self, domain: str, size: int, energy: str, smoothing: str, seed: int = 0, lumped_updates: bool = True):
        self.domain, self.size, self.energy, self.smoothing = domain, size, energy, smoothing
        # per-scan updates take the first coarse operator from K + diag(lumped data)
        # (MapSolver fixed/lumped); False: the full Galerkin triple product every scan
        self.lumped_updates = bool(lumped_updates)
        self.order = ORDER[energy]
        self.seed = seed
        t = time.perf_counter()
        if domain == "grid":
            n = size
            self.h_grid = 1.0 / (n - 1)
            fn = membrane_energy_grid if self.order == 1 else thin_plate_energy_grid
            K0 = fn((n, n), spacing=self.h_grid)
            self.area = 1.0
        else:
            self.V, self.F = icosphere(size)
            K0 = (membrane_energy if self.order == 1 else thin_plate_energy)(self.V, self.F)
            self.area = 4.0 * np.pi
        self.t_prior = time.perf_counter() - t
        self.N = K0.shape[0]
        self.m = int(round(OBSERVED * self.N))
        self.w = 1.0 / SIGMA**2
        h = math.sqrt(self.area / self.N)
        ell = SMOOTHING[smoothing] * h
        self.lam = self.w * (self.m / self.area) * ell ** (2 * self.order)
        self.K = (K0 * self.lam).tocsr()
        del K0
        if domain == "grid":
            self.coordinates = grid_coordinates((size, size), self.h_grid)
            c = (np.arange(size - 1) + 0.5) * self.h_grid
            cx, cy = np.meshgrid(c, c, indexing="ij")
            G = grid_interpolation((size, size), np.column_stack([cx.ravel(), cy.ravel()]), spacing=self.h_grid)
            S = abs(self.K) + G.T @ G
            del G
        else:
            self.coordinates = self.V
            F = self.F
            e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
            E = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(self.N, self.N))
            S = abs(self.K) + E + E.T + sp.eye(self.N)
            dblA = np.linalg.norm(np.cross(self.V[F[:, 1]] - self.V[F[:, 0]], self.V[F[:, 2]] - self.V[F[:, 0]]), axis=1)
            self._face_p = dblA / dblA.sum()
        S = sp.csr_matrix(S)
        S.sum_duplicates()
        S.sort_indices()
        self.pattern = S
        # S's pattern carrying 1 + the position of each entry: an elementwise product with a
        # matrix's pattern looks up where its entries go (a linear-time merge per row).
        self._where = sp.csr_matrix((np.arange(1, S.nnz + 1, dtype=np.float64), S.indices, S.indptr), shape=S.shape)

    def scan(self, k: int):
        """Scan ``k``: ``(A, b, seconds to assemble the data term)``; the same for equal ``k``."""
        rng = np.random.default_rng([self.seed, k])
        m = self.m
        t = time.perf_counter()
        if self.domain == "grid":
            pts = rng.random((m, 2))
            H = grid_interpolation((self.size, self.size), pts, spacing=self.h_grid)
            truth = np.sin(3 * pts[:, 0]) * np.cos(2 * pts[:, 1])
        else:
            face = rng.choice(self.F.shape[0], size=m, p=self._face_p)
            r1, r2 = np.sqrt(rng.random(m)), rng.random(m)
            bary = np.column_stack([1 - r1, r1 * (1 - r2), r1 * r2])
            H = barycentric_matrix(self.F, face, bary, self.N)
            P = np.einsum("mk,mkx->mx", bary, self.V[self.F[face]])
            truth = P[:, 2] + 0.3 * P[:, 0] * P[:, 1]
        d = truth + SIGMA * rng.standard_normal(m)
        A, b = map_system(self.K, H, np.full(m, self.w), d)
        # the data term lumped for the coarse levels (MapSolver.update(lumped=)): row sums of
        # |H|^T R^-1 |H|, two products with H
        aH = abs(H)
        self.lumped = np.asarray(aH.T @ (self.w * (aH @ np.ones(H.shape[1])))).ravel()
        t_data = time.perf_counter() - t
        return self._on_pattern(A), b, t_data

    def _on_pattern(self, A) -> sp.csr_matrix:
        A = sp.csr_matrix(A)
        A.sum_duplicates()  # canonical: sorted, so the product below lists A's entries in order
        ones = sp.csr_matrix((np.ones(A.nnz), A.indices, A.indptr), shape=A.shape)
        where = sp.csr_matrix(self._where.multiply(ones))
        if where.nnz != A.nnz:
            raise RuntimeError("scan matrix outside the fixed pattern")
        S = self.pattern
        data = np.zeros(S.nnz)
        data[where.data.astype(np.int64) - 1] = A.data
        return sp.csr_matrix((data, S.indices.copy(), S.indptr.copy()), shape=S.shape)


# ------------------------------------------------------------------------------------------------
# measurement helpers
# ------------------------------------------------------------------------------------------------


def timed(fn, *args, **kwargs):
    """``(wall seconds, CPU seconds of this process, fn(...))``."""
    c, t = time.process_time(), time.perf_counter()
    out = fn(*args, **kwargs)
    return time.perf_counter() - t, time.process_time() - c, out


def spmv_seconds(A, reps: int = 10) -> tuple[float, float]:
    """Best wall and CPU seconds of one ``A @ x``."""
    x = np.random.default_rng(0).standard_normal(A.shape[0])
    A @ x
    wall = cpu = math.inf
    for _ in range(3):
        w, c, _ = timed(lambda: [A @ x for _ in range(reps)])
        wall, cpu = min(wall, w / reps), min(cpu, c / reps)
    return wall, cpu


def hierarchy_nbytes(solver: MapSolver) -> int:
    """Bytes of the arrays a MapSolver hierarchy holds, the caller's fine matrix excluded.

    Levels, coarse solver, near-null space, the coarse-operator map of per-scan updates and
    the V-cycle's float32 copies; memory shared by several of them counts once.
    """
    if solver.ml is None:
        return 0

    def key(a):  # the memory, not the array object: views of one buffer count once
        return a.__array_interface__["data"][0], a.nbytes

    seen = {key(a) for a in _arrays(solver.ml.levels[0].A)}  # the caller's
    total = 0

    def add(obj):
        nonlocal total
        for a in _arrays(obj):
            if key(a) not in seen:
                seen.add(key(a))
                total += a.nbytes

    for lvl in solver.ml.levels:
        for val in vars(lvl).values():
            add(val)
    for val in vars(solver.ml.coarse_solver).values():
        add(val)
        if hasattr(val, "perm_c"):  # splu objects
            add(val.L)
            add(val.U)
    add(solver._B)
    if solver._galerkin is not None:
        for val in vars(solver._galerkin).values():
            add(val)
    cycle = getattr(solver, "_cycle", None)
    for mats in getattr(cycle, "_levels", ()):
        for M in mats:
            add(M)
    if cycle is not None:  # the coarsest level's factor (pyamg's own coarse solver stays unused)
        if cycle._dense is not None:
            add(cycle._dense[0])
        else:
            add(cycle._lu.L)
            add(cycle._lu.U)
    return total


def _arrays(obj) -> list:
    if sp.issparse(obj):
        if obj.format in ("csr", "csc", "bsr"):
            return [obj.data, obj.indices, obj.indptr]
        if obj.format == "coo":
            return [obj.data, obj.row, obj.col]
        return _arrays(obj.tocsr())
    if isinstance(obj, np.ndarray):
        return [obj]
    return []


def _proc_kib(path: str, key: str, default: int) -> int:
    """Bytes of a ``key: N kB`` line of a /proc file (``default`` where /proc is absent)."""
    try:
        with open(path) as f:
            for line in f:
                if line.startswith(key):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return default


def rss_bytes() -> int:
    return _proc_kib("/proc/self/status", "VmRSS:", 0)


def mem_available() -> int:
    return _proc_kib("/proc/meminfo", "MemAvailable:", 1 << 62)


def blas_threads(prefix: str, n: int):
    """Limit one BLAS library's threads (by threadpoolctl prefix); a no-op without threadpoolctl.

    numpy's OpenBLAS serves only CG's dot products here, and with two threads on a shared machine
    a 10k-element dot product was seen to take 14 ms (a thread waiting for a busy core): the
    multigrid runs with numpy's BLAS on one thread.  CHOLMOD (Debian's OpenBLAS, prefix
    ``libopenblas``) is timed with both one and two threads, and the better time is reported.
    """
    try:
        from threadpoolctl import threadpool_limits  # noqa: PLC0415 - optional
    except ImportError:
        return contextlib.nullcontext()
    return threadpool_limits(limits={prefix: n})


NUMPY_BLAS = "libscipy_openblas"
CHOLMOD_BLAS = "libopenblas"


def relres(A, x, b) -> float:
    return float(np.linalg.norm(b - A @ x) / np.linalg.norm(b))


def make_solver(A, prob: Problem, variant: str = "auto", rtol: float = 1e-8, maxiter: int = 300) -> MapSolver:
    if variant == "auto":
        return MapSolver(A, method="auto", order=prob.order, coordinates=prob.coordinates, rtol=rtol, maxiter=maxiter,
                         fixed=prob.K if prob.lumped_updates else None)
    if variant == "rs":
        return MapSolver(A, method="rs", rtol=rtol, maxiter=maxiter)
    if variant == "sa":  # the near-null space the prior's order calls for
        if prob.order == 1:
            return MapSolver(A, method="sa", near_null_space=np.ones(A.shape[0]), rtol=rtol, maxiter=maxiter)
        return MapSolver(A, method="sa", coordinates=prob.coordinates, rtol=rtol, maxiter=maxiter)
    raise ValueError(variant)


# ------------------------------------------------------------------------------------------------
# benchmarks of one case
# ------------------------------------------------------------------------------------------------


def bench_amg(prob: Problem, scans: int, rtol: float, variant: str = "auto") -> dict:
    """MapSolver: setup, cold solve, then ``scans`` x (new data term, update, warm solve)."""
    A, b, t_data = prob.scan(0)
    out = dict(nnz=int(A.nnz))
    out["t_spmv"], out["cpu_spmv"] = spmv_seconds(A)
    out["t_setup"], out["cpu_setup"], solver = timed(make_solver, A, prob, variant, rtol)
    out["method"] = solver.method
    out["levels"] = len(solver.ml.levels) if solver.ml is not None else 0
    out["operator_complexity"] = float(solver.ml.operator_complexity()) if solver.ml is not None else None
    out["t_cold"], out["cpu_cold"], (x, info) = timed(solver.solve, b)
    out["it_cold"], out["conv_cold"], out["res_cold"] = info.iterations, bool(info.converged), relres(A, x, b)
    per = []
    for k in range(1, scans + 1):
        A, b, t_data = prob.scan(k)
        lumped = prob.lumped if (prob.lumped_updates and variant == "auto") else None
        tu, cu, _ = timed(lambda: solver.update(A, lumped=lumped))
        ts, cs, (x, info) = timed(solver.solve, b, x0=x)
        per.append(dict(t_update=tu, cpu_update=cu, t_solve=ts, cpu_solve=cs, it=info.iterations,
                        conv=bool(info.converged), res=relres(A, x, b), t_data=t_data))
    best = min(per, key=lambda r: r["t_update"] + r["t_solve"])
    out.update(
        t_update=best["t_update"], t_solve=best["t_solve"], t_scan=best["t_update"] + best["t_solve"],
        cpu_update=min(r["cpu_update"] for r in per), cpu_solve=min(r["cpu_solve"] for r in per),
        cpu_scan=min(r["cpu_update"] + r["cpu_solve"] for r in per),
        it_scan=[r["it"] for r in per], conv_scan=all(r["conv"] for r in per), res_scan=max(r["res"] for r in per),
        t_data=min(r["t_data"] for r in per), scans=per,
    )
    out["bytes_hierarchy"] = hierarchy_nbytes(solver)
    return out


def trace_amg(prob: Problem, rtol: float) -> dict:
    """tracemalloc peaks (bytes) of setup + first solve, and of one update + warm solve."""
    A, b, _ = prob.scan(0)
    A2, b2, _ = prob.scan(1)
    gc.collect()
    tracemalloc.start()
    solver = make_solver(A, prob, "auto", rtol)
    x, _ = solver.solve(b)
    peak_setup = tracemalloc.get_traced_memory()[1]
    tracemalloc.reset_peak()
    base = tracemalloc.get_traced_memory()[0]
    solver.update(A2)
    solver.solve(b2, x0=x)
    peak_scan = tracemalloc.get_traced_memory()[1] - base
    tracemalloc.stop()
    return dict(peak_setup=int(peak_setup), peak_scan=int(peak_scan))


def cholmod_module():
    try:
        from sksparse import cholmod  # noqa: PLC0415 - optional dependency

        return cholmod
    except Exception:  # noqa: BLE001 - any import failure means "not available"
        return None


def bench_cholmod(prob: Problem, scans: int) -> dict:
    """CHOLMOD: analyze once, then numeric refactorization + solve per scan (1 and 2 BLAS threads)."""
    cholmod = cholmod_module()
    if cholmod is None:
        return dict(status="n/a (scikit-sparse not installed)")
    A, b, _ = prob.scan(0)
    Ac = A.tocsc()
    gc.collect()
    rss0 = rss_bytes()
    t_an, _, f = timed(cholmod.analyze, Ac)
    t_first, _, x = timed(lambda: (f.cholesky_inplace(Ac), f(b))[1])
    rss1 = rss_bytes()
    per = []
    for k in range(1, max(scans, 2) + 1):  # at least one scan with each thread count
        A, b, _ = prob.scan(k)
        Ac = A.tocsc()
        threads = 2 if k % 2 else 1  # scans alternate two and one BLAS threads
        with blas_threads(CHOLMOD_BLAS, threads):
            t, c, x = timed(lambda: (f.cholesky_inplace(Ac), f(b))[1])
        per.append(dict(t=t, cpu=c, threads=threads, res=relres(A, x, b)))
    best = min(per, key=lambda r: r["t"])
    one = [r for r in per if r["threads"] == 1]
    return dict(
        status="ok", t_analyze=t_an, t_first=t_first, t_refactor_solve=best["t"], threads_best=best["threads"],
        cpu_refactor_solve_1thread=min(r["cpu"] for r in one) if one else None,
        res=max(r["res"] for r in per), bytes_factor=max(rss1 - rss0, 0), scans=per,
    )


def bench_splu(prob: Problem) -> dict:
    A, b, _ = prob.scan(0)

    def go():
        lu = spla.splu(A.tocsc())
        return lu, lu.solve(b)

    t, c, (lu, x) = timed(go)
    return dict(status="ok", t_factor_solve=t, cpu_factor_solve=c, res=relres(A, x, b),
                bytes_factor=int(12 * (lu.L.nnz + lu.U.nnz)))


def bench_pyamg_default(prob: Problem, kind: str, rtol: float, maxiter: int = 300) -> dict:
    """pyamg used directly as a CG preconditioner (its own smoothers, BSR levels, pinv coarse solve).

    ``kind``: ``'sa'`` / ``'rs'`` pyamg's defaults; ``'sa+B'``: MapSolver's smoothed aggregation
    settings (near-null space, energy prolongation smoothing) left as pyamg builds them.
    """
    import pyamg

    from surfkf.solve import SA_MAX_COARSE  # noqa: PLC0415

    A, b, _ = prob.scan(0)
    if kind == "sa":
        build = pyamg.smoothed_aggregation_solver
    elif kind == "rs":
        build = pyamg.ruge_stuben_solver
    else:
        X = None if prob.order == 1 else prob.coordinates
        B = MapSolver._near_null(A.shape[0], X, None)

        def build(A):
            return pyamg.smoothed_aggregation_solver(A, B=B, smooth="energy", strength=("symmetric", {"theta": 0.0}),
                                                     max_coarse=SA_MAX_COARSE)
    t_setup, cpu_setup, ml = timed(build, A)
    res = []
    t_solve, cpu_solve, x = timed(ml.solve, b, tol=rtol, maxiter=maxiter, accel="cg", residuals=res)
    r = relres(A, x, b)
    return dict(t_setup=t_setup, cpu_setup=cpu_setup, t_cold=t_solve, cpu_cold=cpu_solve, it_cold=len(res) - 1,
                conv_cold=bool(r <= 10 * rtol), res_cold=r, operator_complexity=float(ml.operator_complexity()))


def run_case(domain, size, energy, smoothing, args) -> dict:
    prob = Problem(domain, size, energy, smoothing, seed=args.seed, lumped_updates=not args.no_lumped)
    N = prob.N
    row = dict(domain=domain, size=size, label=size_label(domain, size), N=N, energy=energy, smoothing=smoothing,
               ell_over_h=SMOOTHING[smoothing], lam=prob.lam, t_prior=prob.t_prior, springs=prob.m)
    scans = args.scans if N <= 1_100_000 else max(1, min(args.scans, 2))
    with blas_threads(NUMPY_BLAS, 1):
        row["amg"] = bench_amg(prob, scans, args.rtol)
        gc.collect()
        if N <= args.trace_max_n:
            row["trace"] = trace_amg(prob, args.rtol)
            gc.collect()
    if args.no_direct or N > args.cholmod_max_n:
        row["cholmod"] = dict(status="skipped")
    else:
        need = 12 * (8 if prob.order == 2 else 4) * N * math.log2(N)  # generous nested-dissection fill model
        if need > 0.7 * mem_available():
            row["cholmod"] = dict(status=f"skipped (needs ~{need / 2**30:.0f} GiB)")
        else:
            row["cholmod"] = bench_cholmod(prob, scans)
        gc.collect()
    if args.no_direct or N > args.splu_max_n:
        row["splu"] = dict(status="skipped")
    else:
        row["splu"] = bench_splu(prob)
        gc.collect()
    if N <= args.compare_max_n:
        other = "sa" if row["amg"]["method"] == "rs" else "rs"
        with blas_threads(NUMPY_BLAS, 1):
            row["compare"] = {
                "pyamg SA + MapSolver B, energy (BSR levels, block GS)": bench_pyamg_default(prob, "sa+B", args.rtol),
                "pyamg SA default": bench_pyamg_default(prob, "sa", args.rtol),
                "pyamg RS default": bench_pyamg_default(prob, "rs", args.rtol),
                f"MapSolver {other}": bench_amg(prob, 1, args.rtol, variant=other),
            }
    return row


# ------------------------------------------------------------------------------------------------
# output
# ------------------------------------------------------------------------------------------------


def _s(x, nd=3):
    if x is None:
        return "n/a"
    if x >= 100:
        return f"{x:.0f}"
    if x >= 10:
        return f"{x:.1f}"
    return f"{x:.{nd}f}" if x < 1 else f"{x:.2f}"


def _its(its):
    lo, hi = min(its), max(its)
    return f"{lo}" if lo == hi else f"{lo}-{hi}"


def _conv(flag):
    return "" if flag else "*"


def _table(head: list[str], body: list[list[str]]) -> str:
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] * len(head)) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in body]
    return "\n".join(lines)


def _case(r) -> list[str]:
    return [r["label"], f"{r['N']:,}", r["energy"], r["smoothing"]]


def amg_table(rows) -> str:
    """MapSolver (method='auto'): assembly, setup, cold solve, per-scan update + warm solve."""
    head = ["case", "N", "energy", "smoothing", "method", "K asm s", "data asm s", "SpMV ms", "setup s", "cold it",
            "cold s", "update s", "scan it", "solve s", "solve SpMV-eq", "update+solve s", "update+solve CPU s"]
    body = []
    for r in rows:
        a = r["amg"]
        body.append(_case(r) + [
            a["method"], _s(r["t_prior"]), _s(a["t_data"]), f"{a['t_spmv'] * 1e3:.2f}", _s(a["t_setup"]),
            f"{a['it_cold']}{_conv(a['conv_cold'])}", _s(a["t_cold"]), _s(a["t_update"]),
            f"{_its(a['it_scan'])}{_conv(a['conv_scan'])}", _s(a["t_solve"]), f"{a['t_solve'] / a['t_spmv']:.0f}",
            _s(a["t_scan"]), _s(a["cpu_scan"]),
        ])
    return _table(head, body)


def direct_table(rows) -> str:
    """Per scan: multigrid update + warm solve against CHOLMOD refactor + solve (and splu)."""
    head = ["case", "N", "energy", "smoothing", "AMG update+solve s", "CHOLMOD analyze s", "CHOLMOD refactor+solve s",
            "AMG / CHOLMOD", "AMG CPU / CHOLMOD 1-thread CPU", "splu factor+solve s"]
    body = []
    for r in rows:
        a, c, u = r["amg"], r["cholmod"], r["splu"]
        cs = c.get("t_refactor_solve")
        c1 = c.get("cpu_refactor_solve_1thread")
        body.append(_case(r) + [
            _s(a["t_scan"]),
            _s(c["t_analyze"]) if cs else _na(c),
            f"{_s(cs)} ({c['threads_best']} thr)" if cs else _na(c),
            f"{a['t_scan'] / cs:.2f}" if cs else "n/a",
            f"{a['cpu_scan'] / c1:.2f}" if c1 else "n/a",
            _s(u["t_factor_solve"]) if "t_factor_solve" in u else _na(u),
        ])
    return _table(head, body)


def _na(d):
    st = d.get("status", "n/a")
    return "n/a" if st.startswith("n/a") else st


def memory_table(rows) -> str:
    head = ["case", "N", "energy", "smoothing", "levels", "op. complexity", "hierarchy B/unknown",
            "setup peak B/unknown", "update+solve peak B/unknown", "CHOLMOD factor B/unknown", "splu factor B/unknown"]
    body = []
    for r in rows:
        a, t, c, u = r["amg"], r.get("trace", {}), r["cholmod"], r["splu"]
        N = r["N"]
        f = lambda v: f"{v / N:.0f}" if v else "-"  # noqa: E731
        body.append(_case(r) + [
            str(a["levels"]), f"{a['operator_complexity']:.2f}", f"{a['bytes_hierarchy'] / N:.0f}",
            f(t.get("peak_setup")), f(t.get("peak_scan")), f(c.get("bytes_factor")), f(u.get("bytes_factor")),
        ])
    return _table(head, body)


def compare_table(rows) -> str:
    head = ["case", "energy", "smoothing", "solver", "op. complexity", "setup s", "cold it", "cold s", "cold SpMV-eq",
            "cold CPU s", "scan update+solve s", "scan CPU s"]
    body = []
    for r in rows:
        if "compare" not in r:
            continue
        a = r["amg"]
        for name, e in [(f"MapSolver auto ({a['method']})", a)] + list(r["compare"].items()):
            body.append([
                r["label"], r["energy"], r["smoothing"], name, f"{e['operator_complexity']:.2f}", _s(e["t_setup"]),
                f"{e['it_cold']}{_conv(e['conv_cold'])}", _s(e["t_cold"]), f"{e['t_cold'] / a['t_spmv']:.0f}",
                _s(e["cpu_cold"]), _s(e["t_scan"]) if "t_scan" in e else "-", _s(e["cpu_scan"]) if "cpu_scan" in e else "-",
            ])
    return _table(head, body)


def environment() -> dict:
    import pyamg
    import scipy

    env = dict(python=platform.python_version(), numpy=np.__version__, scipy=scipy.__version__, pyamg=pyamg.__version__,
               cpus=os.cpu_count(), machine=platform.machine())
    ch = cholmod_module()
    env["scikit_sparse"] = getattr(sys.modules.get("sksparse"), "__version__", "installed") if ch else "not installed"
    try:
        env["loadavg_start"] = os.getloadavg()
    except OSError:
        pass
    try:
        from threadpoolctl import threadpool_info  # noqa: PLC0415 - optional, only to report BLAS

        env["blas"] = [f"{d.get('internal_api')} {d.get('version')} ({d.get('num_threads')} threads) {Path(d['filepath']).name}"
                       for d in threadpool_info() if d.get("user_api") == "blas"]
    except Exception:  # noqa: BLE001
        pass
    return env


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sizes", default=None, help=f"comma list, grid sides and icosphere sizes (default {FULL_SIZES})")
    p.add_argument("--quick", action="store_true", help=f"small sizes only ({QUICK_SIZES}), 2 scans; < 1 minute")
    p.add_argument("--json", type=Path, default=None, help="also write all measurements to this JSON file")
    p.add_argument("--energies", default="membrane,thin_plate")
    p.add_argument("--smoothing", default="moderate,strong")
    p.add_argument("--scans", type=int, default=3, help="per-scan repetitions (best is reported; 2 above 1M unknowns)")
    p.add_argument("--rtol", type=float, default=1e-8)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-lumped", action="store_true",
                   help="per-scan update recomputes every Galerkin product (no MapSolver fixed/lumped)")
    p.add_argument("--no-direct", action="store_true", help="skip CHOLMOD and splu")
    p.add_argument("--cholmod-max-n", type=int, default=5_000_000)
    p.add_argument("--splu-max-n", type=int, default=262_144)
    p.add_argument("--compare-max-n", type=int, default=262_144, help="largest N for the pyamg-defaults comparison")
    p.add_argument("--trace-max-n", type=int, default=262_144, help="largest N for the tracemalloc pass")
    args = p.parse_args(argv)
    if args.sizes is None:
        args.sizes = QUICK_SIZES if args.quick else FULL_SIZES
    if args.quick:
        args.scans = min(args.scans, 2)
        args.compare_max_n = min(args.compare_max_n, 16_384)
        args.trace_max_n = min(args.trace_max_n, 16_384)
        args.splu_max_n = min(args.splu_max_n, 16_384)
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    sizes = [parse_size(t) for t in args.sizes.split(",") if t.strip()]
    energies = [e.strip() for e in args.energies.split(",")]
    smoothings = [s.strip() for s in args.smoothing.split(",")]
    for e in energies:
        if e not in ORDER:
            raise SystemExit(f"--energies: unknown {e!r} (membrane, thin_plate)")
    for s in smoothings:
        if s not in SMOOTHING:
            raise SystemExit(f"--smoothing: unknown {s!r} (moderate, strong)")
    env = environment()
    cmd = "python scripts/bench_solver.py " + " ".join(sys.argv[1:] if argv is None else argv)
    print(f"# {cmd}", file=sys.stderr)
    print(f"# {env}", file=sys.stderr)
    rows = []
    t0 = time.perf_counter()
    for domain, size in sizes:
        for energy in energies:
            for smoothing in smoothings:
                label = f"{size_label(domain, size)} {energy} {smoothing}"
                t = time.perf_counter()
                try:
                    row = run_case(domain, size, energy, smoothing, args)
                except MemoryError:
                    print(f"# {label}: out of memory, skipped", file=sys.stderr)
                    continue
                rows.append(row)
                a, c = row["amg"], row["cholmod"]
                print(f"# {label}: AMG scan {a['t_scan']:.3f}s ({_its(a['it_scan'])} it), "
                      f"CHOLMOD {c.get('t_refactor_solve', c.get('status'))}  [{time.perf_counter() - t:.0f}s]",
                      file=sys.stderr, flush=True)
                if args.json:  # keep partial results of long runs
                    _write_json(args.json, cmd, env, rows)
                gc.collect()
    try:
        env["loadavg_end"] = os.getloadavg()
    except OSError:
        pass
    env["total_seconds"] = time.perf_counter() - t0
    print(f"Command: `{cmd}`  ")
    print(f"Environment: {env}\n")
    print("Times in seconds (best of the scans), rtol = %g, one right-hand side. `*`: not converged in 300 iterations.\n" % args.rtol)
    print("Multigrid (MapSolver, method='auto')\n")
    print(amg_table(rows))
    print("\nPer scan: multigrid against direct solvers\n")
    print(direct_table(rows))
    print("\nMemory\n")
    print(memory_table(rows))
    if any("compare" in r for r in rows):
        print("\nMultigrid choices (cold solve from zero, CG, maxiter 300)\n")
        print(compare_table(rows))
    if args.json:
        _write_json(args.json, cmd, env, rows)
    return 0


def _write_json(path: Path, cmd, env, rows):
    def clean(o):
        if isinstance(o, dict):
            return {k: clean(v) for k, v in o.items()}
        if isinstance(o, (list, tuple)):
            return [clean(v) for v in o]
        if isinstance(o, (np.floating, np.integer)):
            return o.item()
        return o

    path.write_text(json.dumps(clean(dict(command=cmd, environment=env, rows=rows)), indent=1))


if __name__ == "__main__":
    sys.exit(main())
