"""Lift scalar (per-node) operators to ``d``-vector node values, and solve per coordinate.

A deformable model maps parameters to ``R^d`` (``v = (v_1, ..., v_d)``, Appendix A), and the
deformation energy of eq. (32) is a sum over the ``d`` coordinates of the same scalar energy.  So
with node values stored as ``U : (n, d)``, the stiffness acting on the flattened state is a
Kronecker product of the scalar ``K : (n, n)`` with ``I_d``:

* ``layout="interleaved"`` (node-major, index ``i * d + c``, what ``U.ravel()`` gives in C order):
  ``kron(K, I_d)``;
* ``layout="blocked"`` (coordinate-major, index ``c * n + i``, ``U.T.ravel()``): ``kron(I_d, K)``.

Isotropic data terms decouple.  When the data term also acts on every coordinate alike -- spring
data with scalar stiffness per point, ``R^{-1} = diag(c) (x) I_d`` and ``H (x) I_d`` as in eqs.
(4), (10) -- the whole system of eq. (12) is ``(A (x) I_d) x = b`` with the scalar ``A = K + H^T
diag(c) H``.  It splits into ``d`` independent scalar systems ``A X[:, c] = B[:, c]``: one
factorization (or multigrid hierarchy) of the ``n x n`` matrix serves all columns, which is
cheaper than factoring the ``dn x dn`` Kronecker matrix.  :func:`solve_columns` does exactly that.
Only anisotropic terms (e.g. slippery springs that constrain along a normal, or full 3x3 point
covariances) couple the coordinates and need :func:`vector_operator`.
"""

from __future__ import annotations

from numbers import Integral

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .errors import InputError

__all__ = ["vector_operator", "solve_columns"]


def _as_square_csr(A, name: str) -> sp.csr_matrix:
    if sp.issparse(A):
        M = sp.csr_matrix(A, dtype=np.float64, copy=True)
    else:
        try:
            M = sp.csr_matrix(np.asarray(A, dtype=np.float64))
        except (TypeError, ValueError) as exc:
            raise InputError(f"{name}: expected a sparse or dense matrix, got {type(A).__name__} ({exc})") from None
    if M.ndim != 2 or M.shape[0] != M.shape[1]:
        raise InputError(f"{name}: expected a square matrix, got shape {M.shape}")
    if M.nnz and not np.isfinite(M.data).all():
        raise InputError(f"{name}: contains NaN or inf")
    return M


def vector_operator(K, d: int, layout: str = "interleaved") -> sp.csr_matrix:
    """Apply the scalar operator ``K`` to each of ``d`` coordinates of vector node values.

    Parameters
    ----------
    K : (n, n) sparse matrix or array_like, float64
        Scalar per-node operator (stiffness, mass, ``H^T R^{-1} H``...).
    d : int
        Number of coordinates per node (``d >= 1``; 3 for surfaces in space).
    layout : {"interleaved", "blocked"}
        ``"interleaved"``: state index ``i * d + c`` (node-major, ``U.ravel()`` of ``U : (n, d)``),
        returns ``kron(K, I_d)``.  ``"blocked"``: state index ``c * n + i`` (``U.T.ravel()``),
        returns ``kron(I_d, K)``.

    Returns
    -------
    (n d, n d) scipy.sparse.csr_matrix of float64
        With ``interleaved``, ``(result @ U.ravel()).reshape(n, d) == K @ U``.

    References
    ----------
    Szeliski & Terzopoulos, Appendix A (``v : Omega -> R^d``, eq. (33) holds for each ``u_i``).
    """
    M = _as_square_csr(K, "K")
    if not isinstance(d, Integral) or isinstance(d, bool) or d < 1:
        raise InputError(f"d: expected an int >= 1, got {d!r}")
    eye = sp.identity(int(d), dtype=np.float64, format="csr")
    if layout == "interleaved":
        return sp.kron(M, eye, format="csr")
    if layout == "blocked":
        return sp.kron(eye, M, format="csr")
    raise InputError(f"layout: expected 'interleaved' or 'blocked', got {layout!r}")


def solve_columns(A, B, solve=None) -> np.ndarray:
    """Solve ``A X = B`` column by column with one factorization of the scalar matrix ``A``.

    Equivalent to solving ``vector_operator(A, d) @ X.ravel() = B.ravel()`` for isotropic
    (coordinate-decoupled) systems, at the cost of one ``n x n`` factorization instead of one
    ``nd x nd`` factorization.

    Parameters
    ----------
    A : (n, n) sparse matrix or array_like, float64
        Scalar system matrix, e.g. ``K + H^T diag(c) H`` of eq. (12); must be non-singular.
    B : (n,) or (n, d) float64
        Right-hand side(s), one column per coordinate.
    solve : callable, optional
        ``solve(b : (n,) float64) -> (n,) float64`` reused for every column (e.g. a multigrid
        solver's solve).  Default: a sparse LU factorization of ``A`` computed once.

    Returns
    -------
    X : same shape as ``B``, float64
        New array.

    References
    ----------
    Szeliski & Terzopoulos, eq. (12).
    """
    M = _as_square_csr(A, "A")
    try:
        Bm = np.array(B, dtype=np.float64, copy=True)
    except (TypeError, ValueError) as exc:
        raise InputError(f"B: expected a numeric array, got {type(B).__name__} ({exc})") from None
    vector = Bm.ndim == 1
    if vector:
        Bm = Bm[:, None]
    if Bm.ndim != 2 or Bm.shape[0] != M.shape[0]:
        raise InputError(f"B: expected shape ({M.shape[0]},) or ({M.shape[0]}, d), got {np.shape(B)}")
    if not np.isfinite(Bm).all():
        raise InputError("B: contains NaN or inf")
    if solve is None:
        solve = spla.factorized(M.tocsc())
    elif not callable(solve):
        raise InputError(f"solve: expected a callable b -> x or None, got {type(solve).__name__}")
    X = np.column_stack([np.asarray(solve(Bm[:, c]), dtype=np.float64).reshape(-1) for c in range(Bm.shape[1])])
    return X[:, 0] if vector else X
