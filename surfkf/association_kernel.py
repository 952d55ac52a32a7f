"""Compiled inner loop of the projective data association (:mod:`surfkf.projective`).

Two passes over the triangles: cull the back faces (which sizes the row buffers), then place
each front triangle's samples, project them, read the depth (bilinear where the four
neighbours agree), gate, and write the row.
Written as a loop because the vectorized form is a chain of ~40 whole-array passes and
gathers over ``(3, F k)`` arrays: 14 ms against 1.6 ms per call on a 10k-vertex surface in a
640x480 frame (25k rows, the same rows to rounding; ``tests/test_projective.py`` checks the
rows against the vectorized reference in ``tests/association_reference.py``).

numba compiles the loop on first use and caches the machine code (:func:`surfkf.jit.compiled`):
3.4 s once per installation for this loop and :mod:`surfkf.normal_equations`, then 0.45 s per
process (numba's import and loading the cache).

The arithmetic, per triangle ``(A0, A1, A2)`` with unit normal ``n`` (``2 area = |e1 x e2|``)
and per sample ``s = sum_j b_j A_j`` at sensor-frame position ``X = R^T (s - c)``:

    u = fx X_x / X_z + cx,  v = fy X_y / X_z + cy          (pinhole projection)
    p - s = R (D(u, v) ray - X)                              (measured point, world frame)
    r = n . (p - s),   H_s,j = b_j (n . N_j)                 (eqs. 30-31)
    pixels = 2 area fx fy (n . (c - s)) / (2 k X_z^3)        (the sample's share of the triangle)
"""

from __future__ import annotations

import math

import numpy as np
from .jit import compiled


@compiled
def _doubled_normal(V, i0, i1, i2):
    """``(e1 x e2, |e1 x e2|)`` of triangle ``(i0, i1, i2)``: its normal times twice its area.

    Both passes call it: recomputing is cheaper than keeping it per triangle (measured: a
    stored copy made the association 0.7-1.6 ms slower at 10k-40k vertices).
    """
    e1x, e1y, e1z = V[i1, 0] - V[i0, 0], V[i1, 1] - V[i0, 1], V[i1, 2] - V[i0, 2]
    e2x, e2y, e2z = V[i2, 0] - V[i0, 0], V[i2, 1] - V[i0, 1], V[i2, 2] - V[i0, 2]
    nx, ny, nz = e1y * e2z - e1z * e2y, e1z * e2x - e1x * e2z, e1x * e2y - e1y * e2x
    return nx, ny, nz, math.sqrt(nx * nx + ny * ny + nz * nz)


@compiled
def associate_rows(V, F, Nd, D, fx, fy, cx, cy, R, c, sig_img, sigma, gate, pattern, bilinear, min_cos, points):
    """Rows of :func:`surfkf.projective.projective_association` (inputs validated by the caller).

    Parameters
    ----------
    V : (n, 3) float64
    F : (t, 3) int64
    Nd : (n, 3) float64
        Offset directions of the state.
    D : (h, w) float64
        Depth image (0 = no return).
    fx, fy, cx, cy : float
    R : (3, 3) float64
        Sensor-to-world rotation.
    c : (3,) float64
        Sensor centre (world).
    sig_img : (h, w) float64 or (0, 0) float64
        Noise image, read at the nearest pixel; empty: ``sigma`` everywhere.
    sigma, gate, min_cos : float
    pattern : (k, 3) float64
        Barycentric samples per triangle.
    bilinear : bool
    points : bool
        Whether to return ``sample``, ``S`` and ``P`` (empty otherwise: the filter needs only
        ``H``, ``r`` and the weights, and writing them was 1/6 of the loop at 40k vertices).

    Returns
    -------
    n_candidates : int
        Samples in front of the sensor, inside the image, on triangles facing it.
    face, sample : (m,) int64
        Triangle and pattern row of each associated sample.
    S, P : (m, 3) float64
        Samples and measured points (world).
    sig, pixels, r : (m,) float64
    hv : (m, 3) float64
        ``H``'s values on the triangle's corners.
    cols : (m, 3) int32
        The corners (``H``'s column indices, in the index type scipy keeps for them).
    """
    t = F.shape[0]
    k = pattern.shape[0]
    h, w = D.shape
    # pass 1: the triangles facing the sensor (back faces and grazing ones: the view ray to the
    # centroid against the normal); the row buffers are sized by them, not by all triangles
    front = np.empty(t, np.int64)
    n_front = 0
    for f in range(t):
        i0, i1, i2 = F[f, 0], F[f, 1], F[f, 2]
        nx, ny, nz, dbl = _doubled_normal(V, i0, i1, i2)
        if not dbl > 0.0:
            continue
        vx = (V[i0, 0] + V[i1, 0] + V[i2, 0]) * (1.0 / 3.0) - c[0]
        vy = (V[i0, 1] + V[i1, 1] + V[i2, 1]) * (1.0 / 3.0) - c[1]
        vz = (V[i0, 2] + V[i1, 2] + V[i2, 2]) * (1.0 / 3.0) - c[2]
        if -(nx * vx + ny * vy + nz * vz) / max(dbl * math.sqrt(vx * vx + vy * vy + vz * vz), 1e-300) > min_cos:
            front[n_front] = f
            n_front += 1
    cap = n_front * k
    face = np.empty(cap, np.int64)
    kept = cap if points else 0
    sample = np.empty(kept, np.int64)
    S = np.empty((kept, 3))
    P = np.empty((kept, 3))
    sig = np.empty(cap)
    pixels = np.empty(cap)
    r = np.empty(cap)
    hv = np.empty((cap, 3))
    cols = np.empty((cap, 3), np.int32)
    per_image = sig_img.shape[0] > 0
    bilinear = bilinear and h >= 2 and w >= 2  # a 1-pixel-wide image has no 2x2 neighbourhood
    g2 = gate * gate
    pix0 = 0.5 / k * fx * fy
    m = 0
    n_cand = 0
    for jf in range(n_front):  # pass 2: their samples
        f = front[jf]
        i0, i1, i2 = F[f, 0], F[f, 1], F[f, 2]
        nx, ny, nz, dbl = _doubled_normal(V, i0, i1, i2)
        fnx, fny, fnz = nx / dbl, ny / dbl, nz / dbl
        fd0 = Nd[i0, 0] * fnx + Nd[i0, 1] * fny + Nd[i0, 2] * fnz
        fd1 = Nd[i1, 0] * fnx + Nd[i1, 1] * fny + Nd[i1, 2] * fnz
        fd2 = Nd[i2, 0] * fnx + Nd[i2, 1] * fny + Nd[i2, 2] * fnz
        # the corners once per triangle, not once per sample
        v0x, v0y, v0z = V[i0, 0], V[i0, 1], V[i0, 2]
        v1x, v1y, v1z = V[i1, 0], V[i1, 1], V[i1, 2]
        v2x, v2y, v2z = V[i2, 0], V[i2, 1], V[i2, 2]
        for j in range(k):
            b0, b1, b2 = pattern[j, 0], pattern[j, 1], pattern[j, 2]
            sx = v0x * b0 + v1x * b1 + v2x * b2
            sy = v0y * b0 + v1y * b1 + v2y * b2
            sz = v0z * b0 + v1z * b1 + v2z * b2
            dx, dy, dz = sx - c[0], sy - c[1], sz - c[2]
            X0 = R[0, 0] * dx + R[1, 0] * dy + R[2, 0] * dz  # R^T (s - c)
            X1 = R[0, 1] * dx + R[1, 1] * dy + R[2, 1] * dz
            X2 = R[0, 2] * dx + R[1, 2] * dy + R[2, 2] * dz
            if not X2 > 0.0:
                continue
            inv = 1.0 / X2
            u = fx * X0 * inv + cx
            v = fy * X1 * inv + cy
            if not (u >= -0.5 and u < w - 0.5 and v >= -0.5 and v < h - 0.5):
                continue
            n_cand += 1
            ui = min(max(int(np.rint(u)), 0), w - 1)
            vi = min(max(int(np.rint(v)), 0), h - 1)
            d = D[vi, ui]
            exact = False
            if bilinear:
                u0 = min(max(int(math.floor(u)), 0), w - 2)
                v0 = min(max(int(math.floor(v)), 0), h - 2)
                fu = min(max(u - u0, 0.0), 1.0)
                fv = min(max(v - v0, 0.0), 1.0)
                d00, d01, d10, d11 = D[v0, u0], D[v0, u0 + 1], D[v0 + 1, u0], D[v0 + 1, u0 + 1]
                lo = min(min(d00, d01), min(d10, d11))
                hi = max(max(d00, d01), max(d10, d11))
                if lo > 0.0 and hi - lo <= gate:  # four returns on one surface: interpolate
                    top = d00 + fu * (d01 - d00)
                    d = top + fv * (d10 + fu * (d11 - d10) - top)
                    exact = True
            if not d > 0.0:
                continue
            if exact:  # on the sample's own ray
                q0, q1, q2 = d * X0 * inv - X0, d * X1 * inv - X1, d - X2
            else:  # the nearest pixel's ray
                q0, q1, q2 = d * (ui - cx) / fx - X0, d * (vi - cy) / fy - X1, d - X2
            gx = R[0, 0] * q0 + R[0, 1] * q1 + R[0, 2] * q2  # p - s in the world frame
            gy = R[1, 0] * q0 + R[1, 1] * q1 + R[1, 2] * q2
            gz = R[2, 0] * q0 + R[2, 1] * q1 + R[2, 2] * q2
            if gx * gx + gy * gy + gz * gz > g2:
                continue
            face[m] = f
            if points:
                sample[m] = j
                S[m, 0], S[m, 1], S[m, 2] = sx, sy, sz
                P[m, 0], P[m, 1], P[m, 2] = sx + gx, sy + gy, sz + gz
            sig[m] = sig_img[vi, ui] if per_image else sigma
            pixels[m] = pix0 * dbl * (fnx * (c[0] - sx) + fny * (c[1] - sy) + fnz * (c[2] - sz)) * inv * inv * inv
            r[m] = fnx * gx + fny * gy + fnz * gz
            hv[m, 0], hv[m, 1], hv[m, 2] = b0 * fd0, b1 * fd1, b2 * fd2
            cols[m, 0], cols[m, 1], cols[m, 2] = i0, i1, i2
            m += 1
    mp = m if points else 0
    return n_cand, face[:m], sample[:mp], S[:mp], P[:mp], sig[:m], pixels[:m], r[:m], hv[:m], cols[:m]
