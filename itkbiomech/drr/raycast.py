"""Ray casting kernels (numba, no ITK): exact path lengths per label and line integrals.

Rays are handled in the continuous index space of the volume (voxel ``i``
spans ``[i - 1/2, i + 1/2]``), where an affine image-to-world map keeps the
ray parameter: a segment of parameter length ``da`` is ``da * |x1 - x0|`` mm
long in the world, whatever the spacing and direction.

* :func:`label_path_lengths`: Siddon's exact radiological path, traversed
  incrementally (Jacobs et al. 1998): every voxel boundary crossed in turn,
  every label accumulated in one pass.
* :func:`line_integrals`: the integral of a trilinearly interpolated
  intensity (held constant over the outer half voxel) along each ray within
  the voxel box: one sample per voxel plane of the dominant axis (default,
  as ITK's ray caster) or the midpoint rule.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from ..errors import InputError

__all__ = ["label_path_lengths", "line_integrals", "rays_to_index", "shear_warp_line_integrals"]


def _ray_major_layout(vol, q0, q1):
    """Reorder the volume so that the rays' dominant axis is contiguous in memory.

    Rays that are nearly parallel to one axis step a whole slice per sample
    when that axis is the slowest in memory (cache-miss bound); with it the
    fastest, consecutive samples share cache lines. The kernels index
    ``vol[q2, q1, q0]``, so the dominant axis becomes ``q0``.
    """
    d = int(np.argmax(np.abs(q1 - q0[None, :]).mean(axis=0)))
    p = [d] + [a for a in range(3) if a != d]
    v = np.ascontiguousarray(np.transpose(vol, (2 - p[2], 2 - p[1], 2 - p[0])))
    return v, np.ascontiguousarray(q0[p]), np.ascontiguousarray(q1[:, p])


def rays_to_index(grid, source_mm, targets_mm):
    """Source and ray targets in continuous index coordinates (x, y, z order) of ``grid``.

    Returns ``(q0 (3,), q1 (m, 3), length_mm (m,))``.
    """
    src = np.asarray(source_mm, dtype=float).reshape(3)
    tgt = np.asarray(targets_mm, dtype=float).reshape(-1, 3)
    q0 = grid.physical_to_index(src[None, :])[0]
    q1 = grid.physical_to_index(tgt)
    return q0, q1, np.linalg.norm(tgt - src, axis=1)


@njit(cache=True)
def _clip(q0, dq, lo, hi):
    """Parameter interval of q0 + a dq inside the box [lo, hi]^3, intersected with [0, 1]."""
    a0 = 0.0
    a1 = 1.0
    for k in range(3):
        if dq[k] == 0.0:
            if q0[k] < lo[k] or q0[k] > hi[k]:
                return 1.0, 0.0
        else:
            t1 = (lo[k] - q0[k]) / dq[k]
            t2 = (hi[k] - q0[k]) / dq[k]
            if t1 > t2:
                t1, t2 = t2, t1
            a0 = max(a0, t1)
            a1 = min(a1, t2)
    return a0, a1


@njit(parallel=True, cache=True)
def _siddon(labels, lut, ncols, q0, q1, length):  # pragma: no cover - compiled
    m = q1.shape[0]
    nz, ny, nx = labels.shape
    out = np.zeros((m, ncols))
    n = np.array([nx, ny, nz], dtype=np.int64)
    lo = np.array([-0.5, -0.5, -0.5])
    hi = np.array([nx - 0.5, ny - 0.5, nz - 0.5])
    for r in prange(m):
        dq = q1[r] - q0
        a0, a1 = _clip(q0, dq, lo, hi)
        if not a1 > a0:
            continue
        L = length[r]
        idx = np.empty(3, dtype=np.int64)
        step = np.empty(3, dtype=np.int64)
        anext = np.empty(3)
        da = np.empty(3)
        # The voxel of the first segment: its midpoint is inside whatever
        # boundary the ray entered through.
        amid = a0 + 1e-9 * (a1 - a0)
        for k in range(3):
            qk = q0[k] + amid * dq[k]
            i = int(np.floor(qk + 0.5))
            idx[k] = min(max(i, 0), n[k] - 1)
            if dq[k] > 0:
                step[k] = 1
                anext[k] = (idx[k] + 0.5 - q0[k]) / dq[k]
                da[k] = 1.0 / dq[k]
            elif dq[k] < 0:
                step[k] = -1
                anext[k] = (idx[k] - 0.5 - q0[k]) / dq[k]
                da[k] = -1.0 / dq[k]
            else:
                step[k] = 0
                anext[k] = np.inf
                da[k] = np.inf
        a = a0
        while a < a1:
            k = 0
            if anext[1] < anext[k]:
                k = 1
            if anext[2] < anext[k]:
                k = 2
            an = min(anext[k], a1)
            c = lut[labels[idx[2], idx[1], idx[0]]]
            if c >= 0:
                out[r, c] += (an - a) * L
            a = an
            idx[k] += step[k]
            anext[k] += da[k]
            if idx[k] < 0 or idx[k] >= n[k]:
                break
    return out


def label_path_lengths(labels: np.ndarray, grid, source_mm, targets_mm, label_values) -> np.ndarray:
    """Exact path length (mm) through each label along rays from a source to targets.

    Parameters
    ----------
    labels : ndarray (nz, ny, nx) of int
        Label volume (numpy order) on ``grid``.
    grid : itkbiomech.itk_adapters.ImageGrid
    source_mm : (3,)
        Ray origin (world mm).
    targets_mm : (m, 3)
        Ray ends (world mm), e.g. detector pixel centres; only the segment
        from the source to each target is traced.
    label_values : sequence of int
        Labels to measure (others, e.g. background 0, are ignored).

    Returns
    -------
    ndarray (m, len(label_values))
        Path lengths in mm.
    """
    lab = np.asarray(labels)
    if lab.ndim != 3 or lab.shape != grid.shape:
        raise InputError(f"labels must be a 3-D array of the grid's shape {grid.shape}, got {lab.shape}")
    if not np.issubdtype(lab.dtype, np.integer):
        if not np.all(lab == np.rint(lab)):
            raise InputError("labels must be integers")
        lab = lab.astype(np.int64)
    if lab.min() < 0:
        raise InputError("labels must be non-negative")
    vals = [int(v) for v in label_values]
    lut = np.full(int(max(lab.max(), max(vals, default=0))) + 1, -1, dtype=np.int64)
    for i, v in enumerate(vals):
        if v < 0:
            raise InputError(f"label values must be non-negative, got {v}")
        lut[v] = i
    q0, q1, L = rays_to_index(grid, source_mm, targets_mm)
    lab, q0, q1 = _ray_major_layout(lab, q0, q1)
    return _siddon(lab, lut, len(vals), q0, q1, L)


@njit(cache=True)
def _trilinear(vol, x, y, z):
    nz, ny, nx = vol.shape
    # Constant extension over the outer half voxel (rays are clipped to the
    # voxel box [-1/2, n - 1/2]).
    x = min(max(x, 0.0), nx - 1.0)
    y = min(max(y, 0.0), ny - 1.0)
    z = min(max(z, 0.0), nz - 1.0)
    i = min(max(int(np.floor(x)), 0), nx - 2)
    j = min(max(int(np.floor(y)), 0), ny - 2)
    k = min(max(int(np.floor(z)), 0), nz - 2)
    fx, fy, fz = x - i, y - j, z - k
    c00 = vol[k, j, i] * (1 - fx) + vol[k, j, i + 1] * fx
    c10 = vol[k, j + 1, i] * (1 - fx) + vol[k, j + 1, i + 1] * fx
    c01 = vol[k + 1, j, i] * (1 - fx) + vol[k + 1, j, i + 1] * fx
    c11 = vol[k + 1, j + 1, i] * (1 - fx) + vol[k + 1, j + 1, i + 1] * fx
    return (c00 * (1 - fy) + c10 * fy) * (1 - fz) + (c01 * (1 - fy) + c11 * fy) * fz


@njit(parallel=True, cache=True)
def _integrate(vol, q0, q1, length, step_mm):  # pragma: no cover - compiled
    m = q1.shape[0]
    nz, ny, nx = vol.shape
    out = np.zeros(m)
    lo = np.full(3, -0.5)
    hi = np.array([nx - 0.5, ny - 0.5, nz - 0.5])
    for r in prange(m):
        dq = q1[r] - q0
        a0, a1 = _clip(q0, dq, lo, hi)
        if not a1 > a0:
            continue
        L = length[r]
        seg = (a1 - a0) * L
        ns = max(int(np.ceil(seg / step_mm)), 1)
        h = (a1 - a0) / ns
        acc = 0.0
        for s in range(ns):
            a = a0 + (s + 0.5) * h
            acc += _trilinear(vol, q0[0] + a * dq[0], q0[1] + a * dq[1], q0[2] + a * dq[2])
        out[r] = acc * h * L
    return out


@njit(parallel=True, cache=True)
def _integrate_planes(vol, q0, q1, length):  # pragma: no cover - compiled
    """One bilinear sample per plane of q0 (the contiguous, dominant axis) along each ray."""
    m = q1.shape[0]
    n2, n1, n0 = vol.shape
    out = np.zeros(m)
    lo = np.full(3, -0.5)
    hi = np.array([n0 - 0.5, n1 - 0.5, n2 - 0.5])
    for r in prange(m):
        d0 = q1[r, 0] - q0[0]
        dq = q1[r] - q0
        a0, a1 = _clip(q0, dq, lo, hi)
        if not a1 > a0:
            continue
        if abs(d0) < abs(dq[1]) or abs(d0) < abs(dq[2]):
            # A ray whose own dominant axis is another one (far off the
            # beam): sample the planes of that axis, trilinearly.
            k = 1 if abs(dq[1]) >= abs(dq[2]) else 2
            c0 = q0[k] + a0 * dq[k]
            c1 = q0[k] + a1 * dq[k]
            acc = 0.0
            for p in range(max(int(np.ceil(min(c0, c1) - 1e-9)), 0),
                           min(int(np.floor(max(c0, c1) + 1e-9)), vol.shape[2 - k] - 1) + 1):
                a = (p - q0[k]) / dq[k]
                acc += _trilinear(vol, q0[0] + a * dq[0], q0[1] + a * dq[1], q0[2] + a * dq[2])
            out[r] = acc * length[r] / abs(dq[k])
            continue
        c0 = q0[0] + a0 * d0
        c1 = q0[0] + a1 * d0
        p_lo = max(int(np.ceil(min(c0, c1) - 1e-9)), 0)
        p_hi = min(int(np.floor(max(c0, c1) + 1e-9)), n0 - 1)
        if p_hi < p_lo:
            continue
        # Positions on the other axes at the first plane, and per plane.
        s1 = dq[1] / d0
        s2 = dq[2] / d0
        y = q0[1] + (p_lo - q0[0]) * s1
        z = q0[2] + (p_lo - q0[0]) * s2
        acc = 0.0
        for p in range(p_lo, p_hi + 1):
            yc = min(max(y, 0.0), n1 - 1.0)
            zc = min(max(z, 0.0), n2 - 1.0)
            j = min(int(yc), n1 - 2)
            k = min(int(zc), n2 - 2)
            fy = yc - j
            fz = zc - k
            v00 = vol[k, j, p]
            v10 = vol[k, j + 1, p]
            v01 = vol[k + 1, j, p]
            v11 = vol[k + 1, j + 1, p]
            acc += (v00 + fy * (v10 - v00)) * (1.0 - fz) + (v01 + fy * (v11 - v01)) * fz
            y += s1
            z += s2
        # Each plane stands for one voxel of the dominant axis: a parameter
        # step of 1 / |dq_0|.
        out[r] = acc * length[r] / abs(d0)
    return out


def line_integrals(volume: np.ndarray, grid, source_mm, targets_mm, *, step_mm: float | None = None) -> np.ndarray:
    """Integral of the trilinearly interpolated ``volume`` along rays (intensity x mm).

    Parameters
    ----------
    volume : ndarray (nz, ny, nx)
    grid : ImageGrid
    source_mm, targets_mm
        As in :func:`label_path_lengths`.
    step_mm : float, optional
        Without it (default), one sample per voxel plane crossed along the
        ray's dominant axis, interpolated within the plane, times the step
        between planes: the sampling of ITK's ``RayCastInterpolateImageFunction``
        and of most DRR codes (fast; a sum over planes). With it, the midpoint
        rule with that step (e.g. a quarter voxel: closer to the exact
        integral of the trilinear interpolant).
    """
    vol = np.asarray(volume)
    # float32 (as ITK's images) halves the memory traffic; sums are float64.
    vol = vol.astype(np.float32 if vol.dtype == np.float32 else np.float64, copy=False)
    if vol.ndim != 3 or vol.shape != grid.shape:
        raise InputError(f"volume must be a 3-D array of the grid's shape {grid.shape}, got {vol.shape}")
    if min(vol.shape) < 2:
        raise InputError("volume needs at least 2 voxels per axis for trilinear interpolation")
    if not np.all(np.isfinite(vol)):
        raise InputError("volume contains non-finite values")
    q0, q1, L = rays_to_index(grid, source_mm, targets_mm)
    vol, q0, q1 = _ray_major_layout(vol, q0, q1)
    if step_mm is None:
        return _integrate_planes(vol, q0, q1, L)
    h = float(step_mm)
    if not (np.isfinite(h) and h > 0):
        raise InputError(f"step_mm must be positive, got {step_mm!r}")
    return _integrate(vol, q0, q1, L, h)


@njit(parallel=True, fastmath=True, cache=True)
def _separable_planes(V, ja, fa, wa, kb, gb, wb, band):  # pragma: no cover - compiled
    """Plane sums for a detector parallel to the volume planes and aligned with its axes.

    ``V`` is (planes, rows b, columns a). For plane ``p`` every detector
    column ``i`` samples volume column ``ja[p, i] + fa[p, i]`` and every row
    ``j`` volume row ``kb[p, j] + gb[p, j]``, so the bilinear interpolation
    separates: the plane's rows are first interpolated to the detector
    columns, then combined per detector row (contiguous, vectorised).
    ``wa``/``wb`` are 1 inside the voxel box and 0 outside.
    """
    n_p = V.shape[0]
    nu = ja.shape[1]
    nv = kb.shape[1]
    nbands = (nv + band - 1) // band
    out = np.zeros((nv, nu))
    for bnd in prange(nbands):
        j0 = bnd * band
        j1 = min(nv, j0 + band)
        acc = np.zeros((j1 - j0, nu))
        for p in range(n_p):
            kmin = min(kb[p, j0], kb[p, j1 - 1])
            kmax = max(kb[p, j0], kb[p, j1 - 1]) + 1
            rows = np.empty((kmax - kmin + 1, nu))
            for kk in range(kmax - kmin + 1):
                k = kmin + kk
                for i in range(nu):
                    j = ja[p, i]
                    rows[kk, i] = wa[p, i] * (V[p, k, j] + fa[p, i] * (V[p, k, j + 1] - V[p, k, j]))
            for jj in range(j1 - j0):
                w = wb[p, j0 + jj]
                if w == 0.0:
                    continue
                k = kb[p, j0 + jj] - kmin
                g = gb[p, j0 + jj]
                for i in range(nu):
                    acc[jj, i] += rows[k, i] + g * (rows[k + 1, i] - rows[k, i])
        out[j0:j1, :] = acc
    return out


def _axis_positions(qs, A, step, n_plane, n_axis, d, a, count):
    """Index and weight along axis ``a`` of detector samples ``A + i step`` projected on each plane of ``d``."""
    p = np.arange(n_plane, dtype=float)[:, None]
    t = (p - qs[d]) / (A[d] - qs[d])
    pos = qs[a] + t * (A[a] + np.arange(count)[None, :] * step[a] - qs[a])
    inside = ((pos >= -0.5) & (pos <= n_axis - 0.5)).astype(np.float64)
    c = np.clip(pos, 0.0, n_axis - 1.0)
    idx = np.minimum(c.astype(np.int64), n_axis - 2)
    return idx, c - idx, inside


def _detector_index(grid, source_mm, pixel00_mm, du_mm, dv_mm):
    """World source, pixel (0, 0) and steps, and the same in ``grid``'s continuous index space."""
    src = np.asarray(source_mm, dtype=float)
    P0, U, W = (np.asarray(v, dtype=float) for v in (pixel00_mm, du_mm, dv_mm))
    M = np.linalg.inv(grid.index_to_physical)
    qs = grid.physical_to_index(src[None, :])[0]
    A = grid.physical_to_index(P0[None, :])[0]
    return src, P0, U, W, qs, A, M @ U, M @ W              # the last two: index steps per column / row


def detector_line_integrals(volume: np.ndarray, grid, source_mm, pixel00_mm, du_mm, dv_mm, shape, *,
                            tol: float = 1e-9):
    """Plane-sum line integrals onto a regular detector, separable when the geometry allows.

    When the detector is parallel to a family of voxel planes and its rows
    and columns run along the other two voxel axes (the volume resampled
    into the beam frame, the usual craniocaudal set-up), each plane's
    bilinear samples separate into a column and a row interpolation, which
    vectorise: the same sums as :func:`line_integrals` (one sample per
    plane of the dominant axis) at a fraction of the cost. Otherwise this is
    :func:`line_integrals` on every pixel centre.

    Parameters
    ----------
    pixel00_mm : (3,)
        World position of pixel (0, 0).
    du_mm, dv_mm : (3,)
        World step from one column / row to the next.
    shape : (nv, nu)
    """
    vol = np.asarray(volume)
    vol = vol.astype(np.float32 if vol.dtype == np.float32 else np.float64, copy=False)
    nv, nu = (int(v) for v in shape)
    src, P0, U, W, qs, A, B, C = _detector_index(grid, source_mm, pixel00_mm, du_mm, dv_mm)
    scale = np.abs(np.concatenate([B, C])).max()
    d = int(np.argmax(np.abs(A - qs)))
    a_axes = [k for k in range(3) if abs(B[k]) > tol * scale]
    b_axes = [k for k in range(3) if abs(C[k]) > tol * scale]
    separable = (len(a_axes) == 1 and len(b_axes) == 1 and a_axes[0] != b_axes[0]
                 and d not in (a_axes[0], b_axes[0]) and min(vol.shape) >= 2 and np.all(np.isfinite(vol)))
    if not separable:
        uu, vv = np.meshgrid(np.arange(nu), np.arange(nv))
        targets = P0 + uu.reshape(-1, 1) * U + vv.reshape(-1, 1) * W
        return line_integrals(vol, grid, src, targets).reshape(nv, nu)
    a, b = a_axes[0], b_axes[0]
    n = np.asarray(grid.size)
    V = np.ascontiguousarray(np.transpose(vol, (2 - d, 2 - b, 2 - a)))
    ja, fa, wa = _axis_positions(qs, A, B, n[d], n[a], d, a, nu)
    kb, gb, wb = _axis_positions(qs, A, C, n[d], n[b], d, b, nv)
    sums = _separable_planes(V, ja, fa, wa, kb, gb, wb, 64)
    # |P0 + i U + j W - src|^2 expanded: no (nv, nu, 3) temporary.
    r0 = P0 - src
    i = np.arange(nu, dtype=float)[None, :]
    j = np.arange(nv, dtype=float)[:, None]
    sq = (r0 @ r0 + 2 * i * (r0 @ U) + 2 * j * (r0 @ W) + i * i * (U @ U) + j * j * (W @ W) + 2 * i * j * (U @ W))
    return sums * np.sqrt(sq) / abs(A[d] - qs[d])


def _separable_sums(V, qs, A, B, C, d, a, b, n, nu, nv):
    """Separable plane sums of ``V`` (planes d, rows b, columns a) for a detector along axes a and b."""
    ja, fa, wa = _axis_positions(qs, A, B, n[d], n[a], d, a, nu)
    kb, gb, wb = _axis_positions(qs, A, C, n[d], n[b], d, b, nv)
    return _separable_planes(V, ja, fa, wa, kb, gb, wb, 64)


#: The intermediate image's pitch in voxels when the oversampling is chosen automatically: a mask's
#: projection has voxel-sized steps, and a bilinear warp of four samples per voxel keeps them (a smooth
#: volume needs fewer).
SHEAR_WARP_PITCH_VOXELS = 0.25


@njit(parallel=True, cache=True)
def _warp_bilinear(inter, geo, nv, nu):  # pragma: no cover - compiled
    """Each detector pixel's ray on the intermediate plane, the intermediate image interpolated there.

    ``geo``: the pixel's index-space position is A + u B + v C; per axis (d, a, b) the entries
    (A, B, C) in turn, then the source's (d, a, b), the plane's index c, the intermediate image's
    origin (a, b) and pitch.
    """
    Ad, Bd, Cd, Aa, Ba, Ca, Ab, Bb, Cb, sd, sa, sb, c, lo_a, lo_b, pitch = (
        geo[0], geo[1], geo[2], geo[3], geo[4], geo[5], geo[6], geo[7], geo[8], geo[9], geo[10], geo[11],
        geo[12], geo[13], geo[14], geo[15])
    nb, na = inter.shape
    out = np.zeros((nv, nu))
    for v in prange(nv):
        for u in range(nu):
            qd = Ad + u * Bd + v * Cd
            t = (c - sd) / (qd - sd)
            x = (sa + t * (Aa + u * Ba + v * Ca - sa) - lo_a) / pitch
            y = (sb + t * (Ab + u * Bb + v * Cb - sb) - lo_b) / pitch
            if x < 0.0 or y < 0.0 or x > na - 1.0 or y > nb - 1.0:
                continue
            i = min(int(x), na - 2)
            j = min(int(y), nb - 2)
            fx = x - i
            fy = y - j
            out[v, u] = ((inter[j, i] * (1.0 - fx) + inter[j, i + 1] * fx) * (1.0 - fy)
                         + (inter[j + 1, i] * (1.0 - fx) + inter[j + 1, i + 1] * fx) * fy)
    return out


def shear_warp_line_integrals(volume: np.ndarray, grid, source_mm, pixel00_mm, du_mm, dv_mm, shape, *,
                              oversample: float | None = None, label_values=None) -> np.ndarray:
    """Plane-sum line integrals onto any detector: separable sums onto a plane of voxels, then a 2-D warp.

    The factorisation of shear-warp rendering (Lacroute and Levoy 1994) for a
    point source: every ray from the source crosses the voxel planes of the
    beam's dominant axis, and on an intermediate image lying in one such
    plane (the far face of the voxel box), with its rows and columns along
    the volume's other two axes, the plane sums separate as in
    :func:`detector_line_integrals` (the same samples as ITK's ray caster,
    one bilinear sample per voxel plane, for the intermediate image's rays).
    Each detector pixel's ray meets the intermediate plane at one point; the
    integral along it is the intermediate image interpolated there
    (bilinear). The second interpolation is 2-D, of a smooth projection, and
    its error falls with ``oversample`` (intermediate pixels per detector
    pixel along each axis, at the plane's magnification).

    Parameters
    ----------
    pixel00_mm, du_mm, dv_mm, shape
        As in :func:`detector_line_integrals`.
    oversample : float, optional
        Intermediate pixels per detector pixel and axis (1: about the
        detector's pixel count). Default: at least 1, and enough for
        :data:`SHEAR_WARP_PITCH_VOXELS` voxels per intermediate pixel.
    label_values : sequence of int, optional
        ``volume`` holds labels: the line integral of each label's mask (its
        path length as ITK's ray caster samples it), one geometry for all.

    Returns
    -------
    ndarray (nv, nu), or (nv, nu, k) with ``label_values``
    """
    vol = np.asarray(volume)
    if label_values is None:
        vol = vol.astype(np.float32 if vol.dtype == np.float32 else np.float64, copy=False)
    if vol.ndim != 3 or vol.shape != grid.shape or min(vol.shape) < 2:
        raise InputError(f"volume must be a 3-D array of the grid's shape {grid.shape} (>= 2 voxels per axis)")
    if not np.all(np.isfinite(vol)):
        raise InputError("volume contains non-finite values")
    if oversample is not None and not (np.isfinite(oversample) and oversample > 0):
        raise InputError(f"oversample must be positive, got {oversample!r}")
    nv, nu = (int(v) for v in shape)
    src, P0, U, W, qs, A, B, C = _detector_index(grid, source_mm, pixel00_mm, du_mm, dv_mm)
    n = np.asarray(grid.size)
    centre = A + 0.5 * (nu - 1) * B + 0.5 * (nv - 1) * C
    d = int(np.argmax(np.abs(centre - qs)))
    a, b = [k for k in range(3) if k != d]
    # the intermediate plane: the voxel box's face on the far side from the source
    c = n[d] - 0.5 if centre[d] > qs[d] else -0.5
    if (c - qs[d]) * (centre[d] - qs[d]) <= 0 or not (qs[d] < -0.5 or qs[d] > n[d] - 0.5):
        raise InputError("the source lies within the volume's slab along the beam: no shear-warp factorisation")

    def on_plane(Q):
        t = (c - qs[d]) / (Q[..., d] - qs[d])
        return qs[None, :] + t[:, None] * (Q - qs[None, :])

    corners = np.array([A, A + (nu - 1) * B, A + (nv - 1) * C, A + (nu - 1) * B + (nv - 1) * C])
    X = on_plane(corners)
    t_c = (c - qs[d]) / (centre[d] - qs[d])
    pitch = t_c * 0.5 * (np.linalg.norm(B) + np.linalg.norm(C))
    if oversample is None:
        oversample = max(1.0, pitch / SHEAR_WARP_PITCH_VOXELS)
    pitch /= float(oversample)
    # The intermediate image covers the detector's rays where they meet the plane, also beyond the voxel
    # box's face: a ray that leaves through a side face meets the plane outside it.
    lo = X[:, [a, b]].min(axis=0) - 2 * pitch
    hi = X[:, [a, b]].max(axis=0) + 2 * pitch
    na, nb = (int(np.ceil(v)) + 1 for v in (hi - lo) / pitch)
    Av = np.zeros(3)
    Av[d], Av[a], Av[b] = c, lo[0], lo[1]
    Bv, Cv = np.zeros(3), np.zeros(3)
    Bv[a], Cv[b] = pitch, pitch
    # the line integral = the plane sum x the ray's length per unit index along d (world mm):
    # |r0 + i U + j W| expanded, with r0, U, W the world vectors of the intermediate grid
    Hw = grid.index_to_physical
    r0, Uw, Ww = Hw @ (Av - qs), Hw @ Bv, Hw @ Cv
    i = np.arange(na, dtype=float)[None, :]
    j = np.arange(nb, dtype=float)[:, None]
    scale = np.sqrt(r0 @ r0 + 2 * i * (r0 @ Uw) + 2 * j * (r0 @ Ww) + i * i * (Uw @ Uw) + j * j * (Ww @ Ww)
                    + 2 * i * j * (Uw @ Ww)) / abs(c - qs[d])
    geo = np.array([A[d], B[d], C[d], A[a], B[a], C[a], A[b], B[b], C[b], qs[d], qs[a], qs[b], c, lo[0], lo[1],
                    pitch])

    def project(V):
        inter = _separable_sums(V, qs, Av, Bv, Cv, d, a, b, n, na, nb) * scale
        return _warp_bilinear(inter, geo, nv, nu)

    order = (2 - d, 2 - b, 2 - a)
    if label_values is None:
        return project(np.ascontiguousarray(np.transpose(vol, order)))
    lab = np.ascontiguousarray(np.transpose(vol, order))            # the labels moved once, then each mask
    return np.stack([project((lab == v).astype(np.float32)) for v in label_values], axis=-1)


@njit(parallel=True, cache=True)
def _resample_affine(vol, A, b, shape):  # pragma: no cover - compiled
    """out[k, j, i] = trilinear vol at q = A (i, j, k) + b (index space; 0 outside the voxel box)."""
    nz, ny, nx = vol.shape
    out = np.zeros((shape[0], shape[1], shape[2]), dtype=vol.dtype)
    for k in prange(shape[0]):
        for j in range(shape[1]):
            for i in range(shape[2]):
                x = A[0, 0] * i + A[0, 1] * j + A[0, 2] * k + b[0]
                y = A[1, 0] * i + A[1, 1] * j + A[1, 2] * k + b[1]
                z = A[2, 0] * i + A[2, 1] * j + A[2, 2] * k + b[2]
                if x < -0.5 or y < -0.5 or z < -0.5 or x > nx - 0.5 or y > ny - 0.5 or z > nz - 0.5:
                    continue
                out[k, j, i] = _trilinear(vol, x, y, z)
    return out


def resample_to_frame(volume: np.ndarray, grid, to_volume_index, out_shape) -> np.ndarray:
    """Trilinear resampling onto another grid given the affine map of its indices to ``grid``'s.

    ``to_volume_index = (A, b)`` maps an output index (i, j, k) to the
    continuous index of ``volume``: ``A @ (i, j, k) + b``. Zero outside the
    volume's voxel box, the interpolant of :func:`line_integrals` inside.
    """
    vol = np.asarray(volume)
    vol = np.ascontiguousarray(vol.astype(np.float32 if vol.dtype == np.float32 else np.float64, copy=False))
    A, b = (np.asarray(v, dtype=float) for v in to_volume_index)
    return _resample_affine(vol, np.ascontiguousarray(A), np.ascontiguousarray(b),
                            np.asarray(out_shape, dtype=np.int64))
