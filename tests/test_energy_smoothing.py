"""Energy-minimizing prolongation smoothing compiled (surfkf.energy_smoothing) and lent to pyamg (surfkf.pyamg_lend)."""

import numpy as np
import pytest
import scipy.sparse as sp

from surfkf.energy_smoothing import cg_prolongation_smoothing, pyamg_energy_smoothing
from surfkf.pyamg_lend import lend, original


def _thin_plate(n=24):
    from surfkf.grid_energy import thin_plate_energy_grid

    K = thin_plate_energy_grid((n, n)).tocsr()
    x, y = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n), indexing="ij")
    B = np.column_stack([np.ones(n * n), x.ravel(), y.ravel()])
    return (K + sp.identity(n * n) * 1e-3).tocsr(), B


def _membrane(n=30):
    from surfkf.grid_energy import membrane_energy_grid

    return (membrane_energy_grid((n, n)) + sp.identity(n * n) * 1e-2).tocsr(), np.ones((n * n, 1))


KW = dict(smooth=("energy", {"prefilter": {"theta": 0.05}}), strength=("symmetric", {"theta": 0.0}), max_coarse=20)


def _spy_calls(A, B):
    """pyamg's own smoothing of every level of a setup: its inputs and outputs."""
    import pyamg
    import pyamg.aggregation.smooth as smooth

    calls = []

    def spy(A_, T, B_, BtBinv, pattern, maxiter, tol, weighting="local", Cpt_params=None):
        out = original(smooth, "cg_prolongation_smoothing")(A_, T.copy(), B_, BtBinv, pattern, maxiter, tol,
                                                               weighting, Cpt_params)
        calls.append(((A_, T, B_, BtBinv, pattern, maxiter, tol, weighting, Cpt_params), out.copy()))
        return out

    with lend(smooth, "cg_prolongation_smoothing", spy):
        pyamg.smoothed_aggregation_solver(A, B=B, **KW)
    return calls


@pytest.mark.parametrize("problem", [_thin_plate, _membrane])
def test_the_same_smoothed_prolongator_as_pyamgs_on_every_level(problem):
    calls = _spy_calls(*problem())
    assert len(calls) >= 2  # the finest level's scalar blocks and the coarser (k, k) ones
    if problem is _thin_plate:
        assert any(args[1].blocksize == (3, 3) for args, _ in calls)
    for args, ref in calls:
        out = cg_prolongation_smoothing(*args)
        out.eliminate_zeros()
        ref.eliminate_zeros()
        D = (out.tocsr() - ref.tocsr()).toarray()
        assert np.abs(D).max() <= 1e-10 * np.abs(ref.toarray()).max()
        assert type(out) is type(args[1])


def test_the_smoothing_minimizes_energy_and_keeps_the_near_null_space():
    (A_, T, B, BtBinv, pattern, maxiter, tol, w, cpt), _ = _spy_calls(*_thin_plate())[0]
    P = cg_prolongation_smoothing(A_, T, B, BtBinv, pattern, maxiter, tol, w, cpt).tocsr()
    T = T.tocsr()
    assert np.allclose(P @ B, T @ B, atol=1e-10)  # T B = B_fine is kept
    A = A_.tocsr()
    energy = lambda M: float((M.T @ A @ M).diagonal().sum())  # sum of the columns' A-energies
    assert energy(P) < 0.5 * energy(T)
    S = pattern.tocsr()
    outside = P.multiply(sp.csr_matrix((np.ones(S.nnz), S.indices, S.indptr), shape=S.shape)) - P
    assert abs(outside).max() == 0.0  # nothing outside the pattern


def test_other_cases_go_to_pyamgs_function():
    (A_, T, B, BtBinv, pattern, maxiter, tol, _, cpt), _ = _spy_calls(*_thin_plate())[0]
    import pyamg.aggregation.smooth as smooth

    ref = smooth.cg_prolongation_smoothing(A_, T.copy(), B, BtBinv, pattern, maxiter, tol, "diagonal", cpt)
    out = cg_prolongation_smoothing(A_, T.copy(), B, BtBinv, pattern, maxiter, tol, "diagonal", cpt)
    assert abs(out.tocsr() - ref.tocsr()).max() == 0.0


def test_a_setup_with_it_is_pyamgs_and_the_function_is_restored():
    import pyamg
    import pyamg.aggregation.smooth as smooth

    A, B = _thin_plate()
    pyamgs = smooth.cg_prolongation_smoothing
    ref = pyamg.smoothed_aggregation_solver(A, B=B, **KW)
    with pyamg_energy_smoothing():
        assert smooth.cg_prolongation_smoothing is cg_prolongation_smoothing
        assert original(smooth, "cg_prolongation_smoothing") is pyamgs
        fast = pyamg.smoothed_aggregation_solver(A, B=B, **KW)
    assert smooth.cg_prolongation_smoothing is pyamgs
    assert len(ref.levels) == len(fast.levels)
    for lr, lf in zip(ref.levels[:-1], fast.levels[:-1]):
        assert np.abs((lr.P - lf.P).toarray()).max() <= 1e-10 * np.abs(lr.P.toarray()).max()
    with pytest.raises(RuntimeError, match="boom"):
        with pyamg_energy_smoothing():
            raise RuntimeError("boom")
    assert smooth.cg_prolongation_smoothing is pyamgs


def test_nested_lends_restore_in_order():
    import types

    m = types.ModuleType("surfkf_test_module")
    m.f = "pyamg's"
    with lend(m, "f", "first"):
        with lend(m, "f", "second"):
            assert m.f == "second" and original(m, "f") == "pyamg's"
        assert m.f == "first"
    assert m.f == "pyamg's" and original(m, "f") == "pyamg's"
