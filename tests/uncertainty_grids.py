"""Small grid priors with their square-root factors for the uncertainty tests.

``K = G^T G`` with ``G`` the stacked first (membrane) or second (thin plate) differences, so the
tests know an exact factor for perturbation sampling without depending on other modules.
"""

import numpy as np
import scipy.sparse as sp


def d1(n, periodic=False):
    if periodic:
        return (sp.eye(n, k=1) - sp.eye(n) + sp.eye(n, k=1 - n)).tocsr()
    return sp.diags([-np.ones(n - 1), np.ones(n - 1)], [0, 1], shape=(n - 1, n)).tocsr()


def d2(n, periodic=False):
    if periodic:
        return (sp.eye(n, k=-1) + sp.eye(n, k=1) - 2 * sp.eye(n) + sp.eye(n, k=n - 1) + sp.eye(n, k=1 - n)).tocsr()
    return sp.diags([np.ones(n - 2), -2 * np.ones(n - 2), np.ones(n - 2)], [0, 1, 2], shape=(n - 2, n)).tocsr()


def membrane(ny, nx, periodic=False):
    """``(K, G)`` of the membrane on a row-major ny x nx grid (unit spacing and weight)."""
    G = sp.vstack([sp.kron(sp.eye(ny), d1(nx, periodic)), sp.kron(d1(ny, periodic), sp.eye(nx))]).tocsr()
    return (G.T @ G).tocsr(), G


def thin_plate(ny, nx, periodic=False):
    """``(K, G)`` of the thin plate: u_xx^2 + 2 u_xy^2 + u_yy^2."""
    G = sp.vstack(
        [
            sp.kron(sp.eye(ny), d2(nx, periodic)),
            np.sqrt(2.0) * sp.kron(d1(ny, periodic), d1(nx, periodic)),
            sp.kron(d2(ny, periodic), sp.eye(nx)),
        ]
    ).tocsr()
    return (G.T @ G).tocsr(), G


def point_data(n, idx):
    """Measurement matrix picking nodes ``idx`` (one row each)."""
    idx = np.asarray(idx)
    return sp.csr_matrix((np.ones(idx.size), (np.arange(idx.size), idx)), shape=(idx.size, n))


def sparse_problem(prior, N, frac, sigma, seed, periodic=False):
    """``(A, K, G, H, Rinv)`` for a prior on an N x N grid with a random fraction of nodes observed."""
    rng = np.random.default_rng(seed)
    K, G = prior(N, N, periodic)
    n = N * N
    H = point_data(n, np.sort(rng.choice(n, int(round(frac * n)), replace=False)))
    Rinv = np.full(H.shape[0], 1.0 / sigma**2)
    A = (K + H.T @ sp.diags(Rinv) @ H).tocsr()
    return A, K, G, H, Rinv


def affine_basis(ny, nx):
    yy, xx = np.mgrid[0:ny, 0:nx]
    return np.column_stack([np.ones(ny * nx), xx.ravel(), yy.ravel()]).astype(float)
