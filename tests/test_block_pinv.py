"""Block pseudo-inverses for pyamg's energy smoothing (surfkf.block_pinv)."""

import numpy as np
import pytest
import scipy.sparse as sp

from surfkf.block_pinv import block_pinv, pyamg_block_pinv
from surfkf.errors import InputError

TOL = 1e6 * np.finfo(np.float64).eps  # pyamg's cutoff for float64 blocks


def _blocks(n, k, rng):
    B = rng.normal(size=(n, k + 2, k))
    a = np.einsum("nri,nrj->nij", B, B)
    a[0] = 0.0  # zero block (a node whose pattern misses the near-null space)
    v = rng.normal(size=k)
    a[1] = np.outer(v, v)  # rank one
    a[2] = np.diag(np.r_[1.0, np.full(k - 1, 1e-12)])  # below the cutoff
    a[3] = rng.normal(size=(k, k))  # unsymmetric
    return np.ascontiguousarray(a)


@pytest.mark.parametrize("k", [2, 3, 4, 5])
def test_the_moore_penrose_inverse_with_the_relative_cutoff(k):
    rng = np.random.default_rng(k)
    a = _blocks(500, k, rng)
    ref = np.linalg.pinv(a, rcond=TOL)
    out = a.copy()
    block_pinv(out, TOL)
    scale = np.abs(ref).max(axis=(1, 2)) + 1e-300
    assert (np.abs(out - ref).max(axis=(1, 2)) <= 1e-9 * scale).all()
    assert np.abs(out[0]).max() == 0.0
    # Penrose conditions on the rank-deficient block
    A, X = a[1], out[1]
    assert np.allclose(A @ X @ A, A, atol=1e-12) and np.allclose(X @ A @ X, X, atol=1e-12)
    # the definite blocks are exact inverses
    assert np.allclose(np.einsum("nij,njk->nik", a[4:], out[4:]), np.eye(k), atol=1e-8)


def test_agrees_with_pyamgs_own_routine():
    from pyamg.util.linalg import pinv_array

    a = _blocks(300, 3, np.random.default_rng(0))
    ref = a.copy()
    pinv_array(ref)
    out = a.copy()
    block_pinv(out, TOL)
    assert np.abs(out - ref).max() <= 1e-10 * np.abs(ref).max()


def test_validation():
    a = np.eye(3)[None].repeat(2, axis=0)
    with pytest.raises(InputError, match=r"\(n, k, k\)"):
        block_pinv(np.eye(3), TOL)
    with pytest.raises(InputError, match="float64"):
        block_pinv(a.astype(np.float32), TOL)
    with pytest.raises(InputError, match="C-contiguous"):
        block_pinv(np.asfortranarray(np.ones((2, 3, 3))), TOL)
    with pytest.raises(InputError, match="tol"):
        block_pinv(a.copy(), 0.0)
    block_pinv(np.zeros((0, 3, 3)), TOL)  # nothing to do


def _thin_plate(n=24):
    from surfkf.grid_energy import thin_plate_energy_grid

    K = thin_plate_energy_grid((n, n)).tocsr()
    x, y = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n), indexing="ij")
    B = np.column_stack([np.ones(n * n), x.ravel(), y.ravel()])
    return (K + sp.identity(n * n) * 1e-3).tocsr(), B


def test_pyamg_setup_is_the_same_and_its_routine_is_restored():
    import pyamg
    import pyamg.util.linalg as pl

    A, B = _thin_plate()
    original = pl.pinv_array
    kw = dict(B=B, smooth=("energy", {}), strength=("symmetric", {"theta": 0.0}), max_coarse=20)
    ref = pyamg.smoothed_aggregation_solver(A, **kw)
    with pyamg_block_pinv():
        assert pl.pinv_array is not original
        fast = pyamg.smoothed_aggregation_solver(A, **kw)
    assert pl.pinv_array is original
    for lr, lf in zip(ref.levels[:-1], fast.levels[:-1]):
        D = (lr.P - lf.P).toarray()
        assert np.abs(D).max() <= 1e-10 * np.abs(lr.P.toarray()).max()
    with pytest.raises(RuntimeError, match="boom"):
        with pyamg_block_pinv():
            raise RuntimeError("boom")
    assert pl.pinv_array is original


def test_other_blocks_go_to_pyamgs_routine():
    import pyamg.util.linalg as pl

    a32 = np.ascontiguousarray(_blocks(20, 3, np.random.default_rng(1))[4:].astype(np.float32))
    ref = a32.copy()
    pl.pinv_array(ref)
    with pyamg_block_pinv():
        out = a32.copy()
        pl.pinv_array(out)
    assert np.array_equal(out, ref)
