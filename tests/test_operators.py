"""Tests of surfkf.operators: Kronecker lifting to d-vector node values and per-column solves."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from surfkf.errors import InputError
from surfkf.grid_energy import deformable_energy_grid, grid_interpolation
from surfkf.operators import solve_columns, vector_operator


def small_system(rng):
    """A non-singular scalar system K + H^T diag(c) H on a 6 x 5 grid (eq. 12)."""
    shape = (6, 5)
    K = deformable_energy_grid(shape, {1: 0.5, 2: 1.0}, spacing=(0.3, 0.4))
    P = rng.uniform(0, 1, (20, 2)) * [1.5, 1.6]
    H = grid_interpolation(shape, P, spacing=(0.3, 0.4))
    c = rng.uniform(1.0, 2.0, 20)
    return (K + H.T @ sp.diags(c) @ H).tocsr()


def test_interleaved_layout_is_node_major():
    rng = np.random.default_rng(0)
    K = sp.random(7, 7, density=0.4, random_state=1, format="csr")
    U = rng.normal(size=(7, 3))
    Kv = vector_operator(K, 3)
    assert isinstance(Kv, sp.csr_matrix) and Kv.shape == (21, 21)
    np.testing.assert_allclose(Kv.toarray(), np.kron(K.toarray(), np.eye(3)))
    np.testing.assert_allclose((Kv @ U.ravel()).reshape(7, 3), K @ U, rtol=1e-13, atol=1e-13)
    # entry (i*d + c, k*d + c) is K[i, k]; different coordinates never mix
    A = Kv.toarray()
    assert A[2 * 3 + 1, 4 * 3 + 1] == K[2, 4] and A[2 * 3 + 1, 4 * 3 + 2] == 0.0


def test_blocked_layout_is_coordinate_major():
    rng = np.random.default_rng(1)
    K = sp.random(5, 5, density=0.5, random_state=2, format="csr")
    U = rng.normal(size=(5, 2))
    Kb = vector_operator(K, 2, layout="blocked")
    np.testing.assert_allclose(Kb.toarray(), np.kron(np.eye(2), K.toarray()))
    np.testing.assert_allclose((Kb @ U.T.ravel()).reshape(2, 5).T, K @ U, rtol=1e-13, atol=1e-13)
    # a dense input works and d = 1 is the matrix itself
    np.testing.assert_allclose(vector_operator(K.toarray(), 1).toarray(), K.toarray())


def test_isotropic_system_decouples_into_column_solves():
    rng = np.random.default_rng(2)
    A = small_system(rng)
    B = rng.normal(size=(A.shape[0], 3))
    X = solve_columns(A, B)
    x_full = spla.spsolve(vector_operator(A, 3).tocsc(), B.ravel())
    np.testing.assert_allclose(X, x_full.reshape(-1, 3), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(A @ X, B, rtol=1e-10, atol=1e-10)
    # a user-supplied solver is called once per column; a 1-D right-hand side stays 1-D
    calls = []
    lu = spla.splu(A.tocsc())

    def solve(b):
        calls.append(b.shape)
        return lu.solve(b)

    X2 = solve_columns(A, B, solve=solve)
    assert calls == [(A.shape[0],)] * 3
    np.testing.assert_allclose(X2, X, rtol=1e-12)
    x1 = solve_columns(A, B[:, 0])
    assert x1.shape == (A.shape[0],)
    np.testing.assert_allclose(x1, X[:, 0], rtol=1e-12)


def test_inputs_are_not_mutated():
    rng = np.random.default_rng(3)
    A = small_system(rng)
    B = rng.normal(size=(A.shape[0], 2))
    A0, B0 = A.copy(), B.copy()
    vector_operator(A, 2)
    solve_columns(A, B)
    np.testing.assert_array_equal(B, B0)
    assert abs(A - A0).max() == 0.0


@pytest.mark.parametrize("call,match", [
    (lambda: vector_operator(sp.random(3, 4, density=0.5, random_state=0), 2), r"square matrix, got shape \(3, 4\)"),
    (lambda: vector_operator(sp.identity(3), 0), "d: expected an int >= 1, got 0"),
    (lambda: vector_operator(sp.identity(3), 2.0), "d: expected an int"),
    (lambda: vector_operator(sp.identity(3), True), "d: expected an int"),
    (lambda: vector_operator(sp.identity(3), 2, layout="node"), "layout: expected 'interleaved' or 'blocked', got 'node'"),
    (lambda: vector_operator(np.array([[np.nan]]), 2), "NaN"),
    (lambda: vector_operator("K", 2), "K: expected a sparse or dense matrix"),
    (lambda: solve_columns(sp.identity(3), np.ones((4, 2))), r"B: expected shape \(3,\) or \(3, d\), got \(4, 2\)"),
    (lambda: solve_columns(sp.identity(3), np.array([1.0, np.inf, 0.0])), "B: contains NaN"),
    (lambda: solve_columns(sp.identity(3), np.ones(3), solve=3), "solve: expected a callable"),
])
def test_rejects_bad_input(call, match):
    with pytest.raises(InputError, match=match):
        call()
