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

The arithmetic is done in the sensor frame, where the camera sits at the origin: the corners
``X_j = R^T (V_j - c)`` and offset directions ``R^T N_j`` are rotated once per call (n vertices)
instead of every sample there and every row back (a rotation keeps dot and cross products, so
the rows are the world frame's to rounding).  With the interpolated depth selected rather than
branched on, 8.6-8.8 -> 7.2 ms per call at 40k vertices and 2.2 -> 1.8 ms at 10k (the
benchmark's frames, interleaved in one process).  Per triangle
``(X_0, X_1, X_2)`` with unit normal ``n`` (``2 area = |e1 x e2|``) and per sample
``X = sum_j b_j X_j``:

    u = fx X_x / X_z + cx,  v = fy X_y / X_z + cy          (pinhole projection)
    q = D(u, v) ray - X                                      (measured point minus sample)
    r = n . q,   H_s,j = b_j (n . R^T N_j)                   (eqs. 30-31)
    pixels = 2 area fx fy (-n . X) / (2 k X_z^3)             (the sample's share of the triangle)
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
    n = V.shape[0]
    X = np.empty((n, 3))  # the corners in the sensor frame, R^T (V - c)
    M = np.empty((n, 3))  # the offset directions, R^T N
    for i in range(n):
        dx, dy, dz = V[i, 0] - c[0], V[i, 1] - c[1], V[i, 2] - c[2]
        ax, ay, az = Nd[i, 0], Nd[i, 1], Nd[i, 2]
        for a in range(3):
            X[i, a] = R[0, a] * dx + R[1, a] * dy + R[2, a] * dz
            M[i, a] = R[0, a] * ax + R[1, a] * ay + R[2, a] * az
    # pass 1: the triangles facing the sensor (back faces and grazing ones: the view ray to the
    # centroid against the normal); the row buffers are sized by them, not by all triangles
    front = np.empty(t, np.int64)
    n_front = 0
    mc2 = min_cos * min_cos
    for f in range(t):
        i0, i1, i2 = F[f, 0], F[f, 1], F[f, 2]
        nx, ny, nz, _ = _doubled_normal(X, i0, i1, i2)
        vx = (X[i0, 0] + X[i1, 0] + X[i2, 0]) * (1.0 / 3.0)  # the ray to the centroid
        vy = (X[i0, 1] + X[i1, 1] + X[i2, 1]) * (1.0 / 3.0)
        vz = (X[i0, 2] + X[i1, 2] + X[i2, 2]) * (1.0 / 3.0)
        # cos = -(n . v) / (|n| |v|) > min_cos >= 0, squared (no root, no division); a
        # degenerate triangle (n = 0) fails a > 0
        a = -(nx * vx + ny * vy + nz * vz)
        if a > 0.0 and a * a > mc2 * (nx * nx + ny * ny + nz * nz) * (vx * vx + vy * vy + vz * vz):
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
    ifx, ify = 1.0 / fx, 1.0 / fy
    pix0 = 0.5 / k * fx * fy
    m = 0
    n_cand = 0
    for jf in range(n_front):  # pass 2: their samples
        f = front[jf]
        i0, i1, i2 = F[f, 0], F[f, 1], F[f, 2]
        nx, ny, nz, dbl = _doubled_normal(X, i0, i1, i2)
        fnx, fny, fnz = nx / dbl, ny / dbl, nz / dbl
        fd0 = M[i0, 0] * fnx + M[i0, 1] * fny + M[i0, 2] * fnz
        fd1 = M[i1, 0] * fnx + M[i1, 1] * fny + M[i1, 2] * fnz
        fd2 = M[i2, 0] * fnx + M[i2, 1] * fny + M[i2, 2] * fnz
        # the corners once per triangle, not once per sample
        v0x, v0y, v0z = X[i0, 0], X[i0, 1], X[i0, 2]
        v1x, v1y, v1z = X[i1, 0], X[i1, 1], X[i1, 2]
        v2x, v2y, v2z = X[i2, 0], X[i2, 1], X[i2, 2]
        for j in range(k):
            b0, b1, b2 = pattern[j, 0], pattern[j, 1], pattern[j, 2]
            X2 = v0z * b0 + v1z * b1 + v2z * b2
            if not X2 > 0.0:
                continue
            X0 = v0x * b0 + v1x * b1 + v2x * b2
            X1 = v0y * b0 + v1y * b1 + v2y * b2
            inv = 1.0 / X2
            u = fx * X0 * inv + cx
            v = fy * X1 * inv + cy
            if not (u >= -0.5 and u < w - 0.5 and v >= -0.5 and v < h - 0.5):
                continue
            n_cand += 1
            ui = min(max(int(np.rint(u)), 0), w - 1)
            vi = min(max(int(np.rint(v)), 0), h - 1)
            d = D[vi, ui]
            px, py = (ui - cx) * ifx, (vi - cy) * ify  # the nearest pixel's ray (at depth 1)
            if bilinear:
                u0 = min(max(int(math.floor(u)), 0), w - 2)
                v0 = min(max(int(math.floor(v)), 0), h - 2)
                fu = min(max(u - u0, 0.0), 1.0)
                fv = min(max(v - v0, 0.0), 1.0)
                d00, d01, d10, d11 = D[v0, u0], D[v0, u0 + 1], D[v0 + 1, u0], D[v0 + 1, u0 + 1]
                lo = min(min(d00, d01), min(d10, d11))
                hi = max(max(d00, d01), max(d10, d11))
                top = d00 + fu * (d01 - d00)
                # four returns on one surface: interpolate, on the sample's own ray.  Selected,
                # not branched on: which one applies is data, a branch the CPU cannot predict
                exact = (lo > 0.0) & (hi - lo <= gate)
                d = top + fv * (d10 + fu * (d11 - d10) - top) if exact else d
                px = X0 * inv if exact else px
                py = X1 * inv if exact else py
            if not d > 0.0:
                continue
            q0, q1, q2 = d * px - X0, d * py - X1, d - X2  # p - s, sensor frame
            if q0 * q0 + q1 * q1 + q2 * q2 > g2:
                continue
            face[m] = f
            if points:
                sample[m] = j
                sx = V[i0, 0] * b0 + V[i1, 0] * b1 + V[i2, 0] * b2
                sy = V[i0, 1] * b0 + V[i1, 1] * b1 + V[i2, 1] * b2
                sz = V[i0, 2] * b0 + V[i1, 2] * b1 + V[i2, 2] * b2
                S[m, 0], S[m, 1], S[m, 2] = sx, sy, sz
                P[m, 0] = sx + R[0, 0] * q0 + R[0, 1] * q1 + R[0, 2] * q2  # + R q
                P[m, 1] = sy + R[1, 0] * q0 + R[1, 1] * q1 + R[1, 2] * q2
                P[m, 2] = sz + R[2, 0] * q0 + R[2, 1] * q1 + R[2, 2] * q2
            sig[m] = sig_img[vi, ui] if per_image else sigma
            pixels[m] = -pix0 * dbl * (fnx * X0 + fny * X1 + fnz * X2) * inv * inv * inv
            r[m] = fnx * q0 + fny * q1 + fnz * q2
            hv[m, 0], hv[m, 1], hv[m, 2] = b0 * fd0, b1 * fd1, b2 * fd2
            cols[m, 0], cols[m, 1], cols[m, 2] = i0, i1, i2
            m += 1
    mp = m if points else 0
    return n_cand, face[:m], sample[:mp], S[:mp], P[:mp], sig[:m], pixels[:m], r[:m], hv[:m], cols[:m]
