"""Vectorized (numpy) projective association: the slow reference of the compiled loop.

The implementation ``surfkf.projective`` used before the loop was compiled
(:mod:`surfkf.association_kernel`); kept here so the tests can check the kernel's rows against
an independent formulation of the same arithmetic.
"""

import numpy as np
import scipy.sparse as sp

from surfkf.projective import _lookup, _project


def reference_association(V, F, Nd, D, K, T, sigma, gate, pattern, bilinear, min_cos):
    """``(n_candidates, face, bary, samples, points, sigma, pixels, r, H)`` of the association."""
    k = pattern.shape[0]
    n = V.shape[0]
    c = T[:3, 3]
    VT = np.ascontiguousarray(V.T)
    A0, A1, A2 = VT[:, F[:, 0]], VT[:, F[:, 1]], VT[:, F[:, 2]]  # (3, t) corners
    nrm = np.cross(A1 - A0, A2 - A0, axis=0)
    dbl = np.linalg.norm(nrm, axis=0)
    view = (A0 + A1 + A2) / 3.0 - c[:, None]
    cosf = -np.einsum("it,it->t", nrm, view) / np.maximum(dbl * np.linalg.norm(view, axis=0), 1e-300)
    front = np.flatnonzero((cosf > min_cos) & (dbl > 0))
    fn = nrm[:, front] / dbl[front]
    S = (A0[:, front, None] * pattern[:, 0] + A1[:, front, None] * pattern[:, 1]
         + A2[:, front, None] * pattern[:, 2]).reshape(3, -1)
    u, v, Xs, inv = _project(S, K, T)
    z = Xs[2]
    idx = np.flatnonzero((z > 0) & (u >= -0.5) & (u < K.width - 0.5) & (v >= -0.5) & (v < K.height - 0.5))
    n_cand = int(idx.size)
    d, exact, ui, vi = _lookup(D, u[idx], v[idx], bilinear, gate)
    Xi = Xs[:, idx]
    ray = np.where(exact, Xi * inv[idx], np.stack([(ui - K.cx) / K.fx, (vi - K.cy) / K.fy, np.ones(idx.size)]))
    diff = T[:3, :3] @ (d * ray - Xi)  # p - s in the world frame
    keep = (d > 0) & (np.einsum("it,it->t", diff, diff) <= gate * gate)
    idx, diff, ui, vi = idx[keep], diff[:, keep], ui[keep], vi[keep]
    lf = idx // k
    face = front[lf]
    bary = pattern[idx % k]
    Si = S[:, idx]
    sig = np.full(idx.size, sigma) if np.ndim(sigma) == 0 else sigma[vi, ui]
    nf = fn[:, lf]
    pixels = (0.5 / k * K.fx * K.fy) * dbl[face] * np.einsum("it,it->t", nf, c[:, None] - Si) / z[idx] ** 3
    Ff = F[face]
    vals = bary * np.stack([np.einsum("ti,ti->t", Nd[Ff[:, j]], nf.T) for j in range(3)], axis=1)
    m = idx.size
    H = sp.csr_matrix((vals.ravel(), Ff.ravel(), np.arange(0, 3 * m + 1, 3)), shape=(m, n))
    r = np.einsum("it,it->t", nf, diff)
    return n_cand, face, bary, Si.T, (Si + diff).T, sig, pixels, r, H
