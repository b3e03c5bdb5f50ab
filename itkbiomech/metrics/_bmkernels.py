"""numba kernels of block matching: direct NCC surfaces and sub-voxel refinement.

Small blocks (the last levels: 5 mm blocks at 1 mm voxels, search radius 2)
are cheaper to correlate directly than by FFT, and a per-block
Levenberg-Marquardt loop in compiled code avoids the temporaries of the
batched numpy version. Axis order is numpy's (z, y, x) throughout; shifts are
in voxels.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange


@njit(parallel=True, cache=True)
def ncc_surfaces_direct(fixed, moving, starts, wstart, n, S):  # pragma: no cover - compiled
    """NCC of each fixed block at every integer shift of its moving window.

    Parameters
    ----------
    fixed, moving : ndarray (nz, ny, nx) float64
    starts : ndarray (b, 3) int64
        Lowest corner of each fixed block.
    wstart : ndarray (b, 3) int64
        Lowest corner of each moving search window (shift 0 of the surface).
    n, S : ndarray (3,) int64
        Block size and number of shifts per axis.

    Returns
    -------
    ndarray (b, S0, S1, S2)
        NCC, -1 where the moving block is constant.
    """
    b = starts.shape[0]
    out = np.empty((b, S[0], S[1], S[2]))
    N = n[0] * n[1] * n[2]
    for i in prange(b):
        z0, y0, x0 = starts[i, 0], starts[i, 1], starts[i, 2]
        t = np.empty((n[0], n[1], n[2]))
        mean = 0.0
        for k in range(n[0]):
            for j in range(n[1]):
                for m in range(n[2]):
                    v = fixed[z0 + k, y0 + j, x0 + m]
                    t[k, j, m] = v
                    mean += v
        mean /= N
        tt = 0.0
        for k in range(n[0]):
            for j in range(n[1]):
                for m in range(n[2]):
                    t[k, j, m] -= mean
                    tt += t[k, j, m] * t[k, j, m]
        wz, wy, wx = wstart[i, 0], wstart[i, 1], wstart[i, 2]
        for a in range(S[0]):
            for c in range(S[1]):
                for e in range(S[2]):
                    num = 0.0
                    s1 = 0.0
                    s2 = 0.0
                    for k in range(n[0]):
                        for j in range(n[1]):
                            for m in range(n[2]):
                                w = moving[wz + a + k, wy + c + j, wx + e + m]
                                num += t[k, j, m] * w
                                s1 += w
                                s2 += w * w
                    var = s2 - s1 * s1 / N
                    den = np.sqrt(max(var, 0.0) * tt)
                    out[i, a, c, e] = num / den if den > 1e-12 * max(tt, 1e-300) else -1.0
    return out


@njit(cache=True)
def _weights(f, w, dw):
    """Cubic B-spline weights (and d/df) of the coefficients at floor-1 .. floor+2."""
    f2 = f * f
    f3 = f2 * f
    w[0] = (1 - f) ** 3 / 6.0
    w[1] = (3 * f3 - 6 * f2 + 4) / 6.0
    w[2] = (-3 * f3 + 3 * f2 + 3 * f + 1) / 6.0
    w[3] = f3 / 6.0
    dw[0] = -0.5 * (1 - f) ** 2
    dw[1] = 1.5 * f2 - 2 * f
    dw[2] = -1.5 * f2 + f + 0.5
    dw[3] = 0.5 * f2


@njit(cache=True)
def _solve3(A, b, x):
    """x = A^-1 b for a 3x3 matrix by Cramer's rule; False if (nearly) singular."""
    c00 = A[1, 1] * A[2, 2] - A[1, 2] * A[2, 1]
    c01 = A[1, 2] * A[2, 0] - A[1, 0] * A[2, 2]
    c02 = A[1, 0] * A[2, 1] - A[1, 1] * A[2, 0]
    det = A[0, 0] * c00 + A[0, 1] * c01 + A[0, 2] * c02
    scale = abs(A[0, 0]) + abs(A[1, 1]) + abs(A[2, 2])
    if not (abs(det) > 1e-14 * scale ** 3):
        return False
    inv = 1.0 / det
    x[0] = inv * (b[0] * c00 + b[1] * (A[0, 2] * A[2, 1] - A[0, 1] * A[2, 2])
                  + b[2] * (A[0, 1] * A[1, 2] - A[0, 2] * A[1, 1]))
    x[1] = inv * (b[0] * c01 + b[1] * (A[0, 0] * A[2, 2] - A[0, 2] * A[2, 0])
                  + b[2] * (A[0, 2] * A[1, 0] - A[0, 0] * A[1, 2]))
    x[2] = inv * (b[0] * c02 + b[1] * (A[0, 1] * A[2, 0] - A[0, 0] * A[2, 1])
                  + b[2] * (A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0]))
    return True


@njit(cache=True)
def _eig_ratio3(H):
    """Smallest over largest eigenvalue of a symmetric positive semi-definite 3x3 matrix.

    Closed form (trigonometric solution of the characteristic cubic).
    """
    p1 = H[0, 1] ** 2 + H[0, 2] ** 2 + H[1, 2] ** 2
    q = (H[0, 0] + H[1, 1] + H[2, 2]) / 3.0
    if q <= 0.0:
        return 0.0
    p2 = (H[0, 0] - q) ** 2 + (H[1, 1] - q) ** 2 + (H[2, 2] - q) ** 2 + 2.0 * p1
    p = np.sqrt(p2 / 6.0)
    if p <= 1e-15 * q:
        return 1.0                                   # a multiple of the identity
    b00, b11, b22 = (H[0, 0] - q) / p, (H[1, 1] - q) / p, (H[2, 2] - q) / p
    b01, b02, b12 = H[0, 1] / p, H[0, 2] / p, H[1, 2] / p
    r = 0.5 * (b00 * (b11 * b22 - b12 * b12) - b01 * (b01 * b22 - b12 * b02) + b02 * (b01 * b12 - b11 * b02))
    r = min(max(r, -1.0), 1.0)
    phi = np.arccos(r) / 3.0
    e_max = q + 2.0 * p * np.cos(phi)
    e_min = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
    return max(e_min, 0.0) / e_max if e_max > 0 else 0.0


@njit(cache=True)
def _evaluate(t, tm, ts, coeffs, base, d, n, A0, A1, B00, B01, B10, W, G, H, rhs, w, dw):
    """Cost, normal matrix and right-hand side of the gain/offset-invariant block residual.

    Samples the moving block and its exact spline gradient by separable
    4-tap passes on the padded coefficients (2 voxels of padding), then
    projects the gradient onto the complement of the block's mean and of the
    block itself (the NCC's invariance to gain and offset).
    """
    nz, ny, nx = n[0], n[1], n[2]
    z0 = y0 = x0 = 0
    for a in range(3):
        org = base[a] + d[a]
        fl = np.floor(org)
        _weights(org - fl, w[a], dw[a])
        lo = min(max(int(fl) - 1 + 2, 0), coeffs.shape[a] - n[a] - 3)
        if a == 0:
            z0 = lo
        elif a == 1:
            y0 = lo
        else:
            x0 = lo
    for k in range(nz):
        for j in range(ny + 3):
            for m in range(nx + 3):
                s0 = 0.0
                s1 = 0.0
                for q in range(4):
                    c = coeffs[z0 + k + q, y0 + j, x0 + m]
                    s0 += w[0, q] * c
                    s1 += dw[0, q] * c
                A0[k, j, m] = s0
                A1[k, j, m] = s1
    for k in range(nz):
        for j in range(ny):
            for m in range(nx + 3):
                s00 = 0.0
                s01 = 0.0
                s10 = 0.0
                for q in range(4):
                    s00 += w[1, q] * A0[k, j + q, m]
                    s01 += dw[1, q] * A0[k, j + q, m]
                    s10 += w[1, q] * A1[k, j + q, m]
                B00[k, j, m] = s00
                B01[k, j, m] = s01
                B10[k, j, m] = s10
    N = nz * ny * nx
    wmean = 0.0
    gm0 = 0.0
    gm1 = 0.0
    gm2 = 0.0
    for k in range(nz):
        for j in range(ny):
            for m in range(nx):
                v = 0.0
                gx = 0.0
                gy = 0.0
                gz = 0.0
                for q in range(4):
                    v += w[2, q] * B00[k, j, m + q]
                    gx += dw[2, q] * B00[k, j, m + q]
                    gy += w[2, q] * B01[k, j, m + q]
                    gz += w[2, q] * B10[k, j, m + q]
                W[k, j, m] = v
                G[0, k, j, m] = gz
                G[1, k, j, m] = gy
                G[2, k, j, m] = gx
                wmean += v
                gm0 += gz
                gm1 += gy
                gm2 += gx
    wmean /= N
    gm0 /= N
    gm1 /= N
    gm2 /= N
    ww = 0.0
    gw0 = 0.0
    gw1 = 0.0
    gw2 = 0.0
    for k in range(nz):
        for j in range(ny):
            for m in range(nx):
                v = W[k, j, m] - wmean
                W[k, j, m] = v
                ww += v * v
                G[0, k, j, m] -= gm0
                G[1, k, j, m] -= gm1
                G[2, k, j, m] -= gm2
                gw0 += G[0, k, j, m] * v
                gw1 += G[1, k, j, m] * v
                gw2 += G[2, k, j, m] * v
    ww = max(ww, 1e-300)
    sig = np.sqrt(ww / N)
    scale = ts / sig
    gw0 /= ww
    gw1 /= ww
    gw2 /= ww
    h00 = h01 = h02 = h11 = h12 = h22 = 0.0
    r0 = r1 = r2 = 0.0
    cost = 0.0
    for k in range(nz):
        for j in range(ny):
            for m in range(nx):
                v = W[k, j, m]
                r = t[k, j, m] - (v * scale + tm)
                cost += r * r
                j0 = scale * (G[0, k, j, m] - gw0 * v)
                j1 = scale * (G[1, k, j, m] - gw1 * v)
                j2 = scale * (G[2, k, j, m] - gw2 * v)
                r0 += j0 * r
                r1 += j1 * r
                r2 += j2 * r
                h00 += j0 * j0
                h01 += j0 * j1
                h02 += j0 * j2
                h11 += j1 * j1
                h12 += j1 * j2
                h22 += j2 * j2
    rhs[0], rhs[1], rhs[2] = r0, r1, r2
    H[0, 0], H[0, 1], H[0, 2] = h00, h01, h02
    H[1, 0], H[1, 1], H[1, 2] = h01, h11, h12
    H[2, 0], H[2, 1], H[2, 2] = h02, h12, h22
    return cost


@njit(parallel=True, cache=True)
def refine_lm(fixed, starts, coeffs, base, d0, n, iterations, tol, min_eigen_ratio):  # pragma: no cover
    """Levenberg-Marquardt sub-voxel shifts of blocks (see ``_refine_subvoxel``).

    Parameters
    ----------
    fixed : ndarray (nz, ny, nx) float64
    starts : ndarray (b, 3) int64
        Lowest corners of the fixed blocks.
    coeffs : ndarray
        Cubic B-spline coefficients of the moving image, padded by 2 voxels.
    base : ndarray (b, 3) float64
        Integer peak positions (moving voxel of each block's first voxel).
    d0 : ndarray (b, 3) float64
        Starting sub-voxel shifts.

    Returns
    -------
    d : ndarray (b, 3)
    well : ndarray of bool (b,)
        Converged and well conditioned.
    ncc : ndarray (b,)
        NCC at the refined shift.
    """
    b = starts.shape[0]
    nz, ny, nx = n[0], n[1], n[2]
    N = nz * ny * nx
    d_out = np.empty((b, 3))
    well = np.zeros(b, dtype=np.bool_)
    ncc = np.empty(b)
    for i in prange(b):
        t = np.empty((nz, ny, nx))
        tm = 0.0
        for k in range(nz):
            for j in range(ny):
                for m in range(nx):
                    t[k, j, m] = fixed[starts[i, 0] + k, starts[i, 1] + j, starts[i, 2] + m]
                    tm += t[k, j, m]
        tm /= N
        var = 0.0
        for k in range(nz):
            for j in range(ny):
                for m in range(nx):
                    var += (t[k, j, m] - tm) ** 2
        ts = np.sqrt(var / N)
        A0 = np.empty((nz, ny + 3, nx + 3))
        A1 = np.empty((nz, ny + 3, nx + 3))
        B00 = np.empty((nz, ny, nx + 3))
        B01 = np.empty((nz, ny, nx + 3))
        B10 = np.empty((nz, ny, nx + 3))
        W = np.empty((nz, ny, nx))
        G = np.empty((3, nz, ny, nx))
        H = np.empty((3, 3))
        rhs = np.empty(3)
        H2 = np.empty((3, 3))
        rhs2 = np.empty(3)
        A = np.empty((3, 3))
        step = np.empty(3)
        wts = np.empty((3, 4))
        dwts = np.empty((3, 4))
        d = d0[i].copy()
        trial = np.empty(3)
        cost = _evaluate(t, tm, ts, coeffs, base[i], d, n, A0, A1, B00, B01, B10, W, G, H, rhs, wts, dwts)
        lam = 1e-3
        last = np.inf
        for _ in range(iterations):
            if last <= tol:
                break
            for a in range(3):
                for c in range(3):
                    A[a, c] = H[a, c] * (1.0 + lam) if a == c else H[a, c]
            if not _solve3(A, rhs, step):
                break
            smax = 0.0
            for a in range(3):
                trial[a] = min(max(d[a] + step[a], -1.5), 1.5)
                smax = max(smax, abs(step[a]))
            c2 = _evaluate(t, tm, ts, coeffs, base[i], trial, n, A0, A1, B00, B01, B10, W, G, H2, rhs2, wts, dwts)
            if c2 <= cost:
                cost = c2
                d[:] = trial
                H[:, :] = H2
                rhs[:] = rhs2
                last = smax
                lam = max(lam / 3.0, 1e-7)
            else:
                lam *= 8.0
                if smax < tol:          # rejected at round-off: converged
                    last = 0.0
        # The aperture problem: nearly one-dimensional structure cannot fix
        # the shift along its weak direction.
        well[i] = (last <= tol) and (_eig_ratio3(H) > min_eigen_ratio)
        d_out[i] = d
        ncc[i] = 1.0 - cost / (2.0 * N * max(ts * ts, 1e-300))
    return d_out, well, ncc
