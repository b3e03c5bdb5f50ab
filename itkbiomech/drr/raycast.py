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

__all__ = ["label_path_lengths", "line_integrals", "rays_to_index"]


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
    return _siddon(np.ascontiguousarray(lab), lut, len(vals), q0, q1, L)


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
    m = q1.shape[0]
    nz, ny, nx = vol.shape
    n = np.array([nx, ny, nz], dtype=np.int64)
    out = np.zeros(m)
    lo = np.full(3, -0.5)
    hi = np.array([nx - 0.5, ny - 0.5, nz - 0.5])
    for r in prange(m):
        dq = q1[r] - q0
        a0, a1 = _clip(q0, dq, lo, hi)
        if not a1 > a0:
            continue
        # The dominant axis: one sample where the ray crosses each of its
        # voxel-centre planes, bilinear in the plane (trilinear there).
        k = 0
        if abs(dq[1]) > abs(dq[k]):
            k = 1
        if abs(dq[2]) > abs(dq[k]):
            k = 2
        c0 = q0[k] + a0 * dq[k]
        c1 = q0[k] + a1 * dq[k]
        lo_p = int(np.ceil(min(c0, c1) - 1e-9))
        hi_p = int(np.floor(max(c0, c1) + 1e-9))
        lo_p = max(lo_p, 0)
        hi_p = min(hi_p, n[k] - 1)
        acc = 0.0
        for p in range(lo_p, hi_p + 1):
            a = (p - q0[k]) / dq[k]
            acc += _trilinear(vol, q0[0] + a * dq[0], q0[1] + a * dq[1], q0[2] + a * dq[2])
        # Each plane stands for one voxel of the dominant axis: a parameter
        # step of 1 / |dq_k|.
        out[r] = acc * length[r] / abs(dq[k])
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
    vol = np.ascontiguousarray(volume, dtype=np.float64)
    if vol.ndim != 3 or vol.shape != grid.shape:
        raise InputError(f"volume must be a 3-D array of the grid's shape {grid.shape}, got {vol.shape}")
    if min(vol.shape) < 2:
        raise InputError("volume needs at least 2 voxels per axis for trilinear interpolation")
    if not np.all(np.isfinite(vol)):
        raise InputError("volume contains non-finite values")
    q0, q1, L = rays_to_index(grid, source_mm, targets_mm)
    if step_mm is None:
        return _integrate_planes(vol, q0, q1, L)
    h = float(step_mm)
    if not (np.isfinite(h) and h > 0):
        raise InputError(f"step_mm must be positive, got {step_mm!r}")
    return _integrate(vol, q0, q1, L, h)
