"""Perspective projection of a tetrahedral mesh: exact path lengths and line integrals of nodal fields.

No voxels: every detector ray is clipped against every tetrahedron whose
projected bounding box holds the pixel centre. Inside a linear tetrahedron
the barycentric coordinates are affine in the ray parameter, so the chord
is the interval where all four are non-negative, and the integral of a
nodal (piecewise-linear) field along the chord is the chord length times
the field at its midpoint (exact).

This is the projector for meshes that come with a field per node (the
glandular fraction of a breast mesh built from a dual-energy mammogram),
where voxelising first would add a second interpolation and a staircase
at the skin line.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from ..errors import InputError
from .geometry import ProjectionGeometry

__all__ = ["project_tetrahedra", "tetra_barycentric_maps"]

#: Shift of the source (mm) that breaks ties between a pixel ray and a mesh face containing it.
_JITTER_MM = 1e-4 * np.array([0.5377, 0.3095, 0.7852])


@njit(parallel=True, cache=True)
def _barycentric(X, T, B, det, size):  # pragma: no cover - compiled
    for e in prange(T.shape[0]):
        i0, i1, i2, i3 = T[e, 0], T[e, 1], T[e, 2], T[e, 3]
        ax, ay, az = X[i1, 0] - X[i0, 0], X[i1, 1] - X[i0, 1], X[i1, 2] - X[i0, 2]
        bx, by, bz = X[i2, 0] - X[i0, 0], X[i2, 1] - X[i0, 1], X[i2, 2] - X[i0, 2]
        cx, cy, cz = X[i3, 0] - X[i0, 0], X[i3, 1] - X[i0, 1], X[i3, 2] - X[i0, 2]
        size[e] = max(abs(ax), abs(ay), abs(az), abs(bx), abs(by), abs(bz), abs(cx), abs(cy), abs(cz))
        # J = [a b c] (columns); the rows of its inverse are b x c, c x a, a x b over det
        r = np.empty((3, 3))
        r[0, 0], r[0, 1], r[0, 2] = by * cz - bz * cy, bz * cx - bx * cz, bx * cy - by * cx
        r[1, 0], r[1, 1], r[1, 2] = cy * az - cz * ay, cz * ax - cx * az, cx * ay - cy * ax
        r[2, 0], r[2, 1], r[2, 2] = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
        d = ax * r[0, 0] + ay * r[0, 1] + az * r[0, 2]
        det[e] = d
        if d == 0.0:
            continue
        for k in range(3):
            s = 0.0
            for j in range(3):
                B[e, k + 1, j] = r[k, j] / d
                s += B[e, k + 1, j] * X[i0, j]
            B[e, k + 1, 3] = -s
        for j in range(4):
            B[e, 0, j] = (1.0 if j == 3 else 0.0) - B[e, 1, j] - B[e, 2, j] - B[e, 3, j]


def tetra_barycentric_maps(nodes_mm: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Affine maps ``lambda = B[:, :, :3] x + B[:, :, 3]`` to the 4 barycentric coordinates, (n_tets, 4, 4).

    Raises
    ------
    InputError
        For a degenerate (zero-volume) tetrahedron, which has no such map.
    """
    X = np.ascontiguousarray(nodes_mm, dtype=np.float64)
    T = np.ascontiguousarray(tets, dtype=np.int64)
    B = np.zeros((len(T), 4, 4))
    det = np.zeros(len(T))
    size = np.zeros(len(T))
    _barycentric(X, T, B, det, size)
    # 6 x volume against the cube of the element's size: a relative test, whatever the unit
    bad = np.flatnonzero(np.abs(det) <= 1e-12 * size ** 3)
    if bad.size:
        raise InputError(f"{bad.size} tetrahedra have zero volume (first: element {int(bad[0])}); "
                         "a projection needs proper elements")
    return B


@njit(parallel=True, cache=True)
def _project(B, values, bbox, band_tets, band_start, source, origin, du_vec, dv_vec, nrows, ncols, band_rows):
    # pragma: no cover - compiled
    L = np.zeros((nrows, ncols))
    V = np.zeros((nrows, ncols))
    nb = band_start.shape[0] - 1
    for b in prange(nb):
        r_lo = b * band_rows
        r_hi = min(nrows, r_lo + band_rows)
        alpha = np.empty(4)          # per band, not per element: no allocation in the inner loops
        beta = np.empty(4)
        Be = np.empty((4, 3))
        ve = np.empty(4)
        for q in range(band_start[b], band_start[b + 1]):
            e = band_tets[q]
            i0 = max(int(np.ceil(bbox[e, 0])), r_lo)
            i1 = min(int(np.floor(bbox[e, 1])), r_hi - 1)
            j0 = max(int(np.ceil(bbox[e, 2])), 0)
            j1 = min(int(np.floor(bbox[e, 3])), ncols - 1)
            for k in range(4):
                Be[k, 0], Be[k, 1], Be[k, 2] = B[e, k, 0], B[e, k, 1], B[e, k, 2]
                alpha[k] = Be[k, 0] * source[0] + Be[k, 1] * source[1] + Be[k, 2] * source[2] + B[e, k, 3]
                ve[k] = values[e, k]
            for i in range(i0, i1 + 1):
                for j in range(j0, j1 + 1):
                    # the ray from the source to pixel (i, j): x(t) = s + t d, t in [0, 1]
                    d0 = origin[0] + i * dv_vec[0] + j * du_vec[0] - source[0]
                    d1 = origin[1] + i * dv_vec[1] + j * du_vec[1] - source[1]
                    d2 = origin[2] + i * dv_vec[2] + j * du_vec[2] - source[2]
                    t0 = -1e300
                    t1 = 1e300
                    for k in range(4):
                        bk = Be[k, 0] * d0 + Be[k, 1] * d1 + Be[k, 2] * d2
                        beta[k] = bk
                        if bk > 0.0:
                            t0 = max(t0, -alpha[k] / bk)
                        elif bk < 0.0:
                            t1 = min(t1, -alpha[k] / bk)
                        elif alpha[k] < 0.0:
                            t1 = -1e300
                    if t1 <= t0:
                        continue
                    dl = (t1 - t0) * np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
                    tm = 0.5 * (t0 + t1)
                    vm = 0.0
                    for k in range(4):
                        vm += (alpha[k] + tm * beta[k]) * ve[k]
                    L[i, j] += dl
                    V[i, j] += dl * vm
    return L, V


def project_tetrahedra(nodes_mm, tets, geometry: ProjectionGeometry, *, values=None,
                       band_rows: int = 8) -> tuple:
    """Path length through a tetrahedral mesh and the line integral of a nodal field, per detector pixel.

    Parameters
    ----------
    nodes_mm : array (n, 3)
        Node positions in the world (beam) frame, mm.
    tets : int array (m, 4)
        Linear tetrahedra (0-based node indices).
    geometry : ProjectionGeometry
        Source and detector.
    values : array (n,), optional
        A nodal field (for example the glandular fraction); linear in each tetrahedron.
    band_rows : int
        Detector rows per parallel task.

    Returns
    -------
    (path_mm, integral) : ndarrays (rows, columns)
        Chord length of every pixel's ray inside the mesh (mm), and
        ``int values dl`` along it (value x mm; zeros if ``values`` is None).

    Raises
    ------
    InputError
        Bad shapes, non-finite input, degenerate elements, nodes behind the
        source, or a mesh that no ray meets.
    """
    X = np.asarray(nodes_mm, dtype=float)
    T = np.asarray(tets)
    if X.ndim != 2 or X.shape[1] != 3 or not np.all(np.isfinite(X)):
        raise InputError(f"nodes_mm must be a finite (n, 3) array, got shape {X.shape}")
    if T.ndim != 2 or T.shape[1] != 4 or T.size == 0:
        raise InputError(f"tets must be an (m, 4) array of node indices, got shape {T.shape}")
    if not np.issubdtype(T.dtype, np.integer) or T.min() < 0 or T.max() >= len(X):
        raise InputError(f"tets must hold node indices in [0, {len(X)}), got range [{T.min()}, {T.max()}]")
    T = T.astype(np.int64)
    v = np.zeros(len(X)) if values is None else np.asarray(values, dtype=float).reshape(-1)
    if v.shape != (len(X),) or not np.all(np.isfinite(v)):
        raise InputError(f"values must be a finite field with one value per node ({len(X)}), got shape {v.shape}")
    B = tetra_barycentric_maps(X, T)
    ncols, nrows = geometry.detector_pixels
    du, dv = geometry.pixel_spacing_mm
    uv = geometry.project_points(X)                           # raises for nodes behind the source
    u0, v0 = geometry.detector_origin_2d()
    col = (uv[:, 0] - u0) / du
    row = (uv[:, 1] - v0) / dv
    bbox = np.stack([row[T].min(1), row[T].max(1), col[T].min(1), col[T].max(1)], axis=1)
    hit = (bbox[:, 1] >= 0) & (bbox[:, 0] <= nrows - 1) & (bbox[:, 3] >= 0) & (bbox[:, 2] <= ncols - 1)
    if not hit.any():
        raise InputError("the mesh misses the detector: no element projects onto a pixel")
    band_rows = max(1, int(band_rows))
    nb = (nrows + band_rows - 1) // band_rows
    lo = np.clip(np.ceil(bbox[:, 0]), 0, nrows - 1).astype(np.int64) // band_rows
    hi = np.clip(np.floor(bbox[:, 1]), 0, nrows - 1).astype(np.int64) // band_rows
    ids = np.flatnonzero(hit & (np.floor(bbox[:, 1]) >= np.ceil(bbox[:, 0])))
    counts = hi[ids] - lo[ids] + 1
    band = np.repeat(lo[ids], counts) + (np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts))
    tet_of = np.repeat(ids, counts)
    order = np.argsort(band, kind="stable")
    band_start = np.searchsorted(band[order], np.arange(nb + 1))
    centre00 = geometry.detector_centre + u0 * geometry.u + v0 * geometry.v - (
        geometry.detector_offset_mm[0] * geometry.u + geometry.detector_offset_mm[1] * geometry.v)
    # A ray that lies in a face shared by two elements would count in both (or neither): shift the
    # source by 0.1 micrometre in a generic direction, so that no pixel ray is coplanar with a face.
    source = geometry.source + _JITTER_MM
    L, V = _project(B, v[T], bbox, tet_of[order].astype(np.int64), band_start.astype(np.int64),
                    source, centre00, du * geometry.u, dv * geometry.v, nrows, ncols, band_rows)
    if not np.any(L > 0):
        raise InputError("the mesh misses the detector: no ray passes through an element")
    return L, V
