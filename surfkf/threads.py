"""One BLAS thread for the sparse work.

surfkf's solves are sparse mat-vecs, Gauss-Seidel sweeps and vector operations on ``n`` values,
with a few dense BLAS calls among them (dot products, norms, small factorizations).  OpenBLAS
threads started for those few calls then spin and take the CPU from the single-threaded rest
(and from open3d's own worker threads): on 2 cores a norm of a 13k-vector inside CG took
1.2 ms instead of 4 us, a 40k-vertex depth frame lost 25 %, ``surfkf fit`` on the benchmark
scans 0.6 s of 4.9 s (``scripts/bench.py``); multithreaded LAPACK on the 100x100 patch matrices of
the exact variance was up to 50x slower on a busy machine.  threadpoolctl restores the setting
on exit.
"""

from __future__ import annotations

from functools import wraps

from threadpoolctl import threadpool_limits

__all__ = ["single_blas_thread", "blas_single_threaded"]


def single_blas_thread():
    """Context manager limiting BLAS (OpenBLAS, MKL, BLIS) to one thread; restores it on exit."""
    return threadpool_limits(limits=1, user_api="blas")


def blas_single_threaded(func):
    """Decorator: run ``func`` under :func:`single_blas_thread` (for public entry points whose
    whole work is sparse, e.g. :func:`surfkf.fit.fit_surface`)."""

    @wraps(func)
    def wrapper(*args, **kwargs):
        with single_blas_thread():
            return func(*args, **kwargs)

    return wrapper
