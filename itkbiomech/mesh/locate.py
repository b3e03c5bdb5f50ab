"""Point location in a (deformed) mesh: the exact inverse of the element map.

Turning an FE solution into an image transform needs, for every point ``p`` of
an image grid, the element that contains ``p`` and the natural coordinates
``xi`` with ``x(xi) = sum_a N_a(xi) x_a = p``. With those, any nodal quantity
(a reference position, a displacement) is interpolated with the element's own
shape functions, so the field is the FE interpolation itself, not a
nearest-node or scattered-data guess.

Two kernels share one inversion routine:

* :func:`rasterize_nodal_field` walks the elements and, for each, the grid
  points inside its bounding box (in continuous index space). Each grid
  point is tested only by the few elements whose box covers it, so no search
  structure is needed; this is the fast path for dense fields.
* :class:`PointLocator` bins element bounding boxes on a uniform grid and
  answers scattered queries (landmarks, surface points, centroids).

The inversion is Newton's method on ``x(xi) = p`` (exact in one step for the
linear tetrahedron); a point is inside when its natural coordinates lie in
the reference cell within ``tol``. Everything here is plain numpy/numba with
no ITK, so it works in any unit system; :mod:`itkbiomech.transform` calls it
in millimetres / image index space.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from ..errors import InputError
from .core import Mesh

__all__ = ["PointLocator", "interpolate_at", "rasterize_nodal_field", "CELL_KIND"]

# Cell kinds known to the kernels.
CELL_KIND = {"hexahedron": 0, "tetra": 1, "tetra10": 2}

_MAX_NEWTON = 30
# Natural coordinates this far outside the reference cell mean Newton is
# heading away from an element that does not contain the point.
_XI_DIVERGED = 4.0


@njit(cache=True, inline="always")
def _shape(kind, xi, N, dN):
    """Shape functions N (n,) and their natural derivatives dN (n, 3) at xi."""
    r, s, t = xi[0], xi[1], xi[2]
    if kind == 0:
        # VTK hexahedron corners, natural coordinates in [-1, 1]^3.
        for a in range(8):
            cr = -1.0 if (a == 0 or a == 3 or a == 4 or a == 7) else 1.0
            cs = -1.0 if (a == 0 or a == 1 or a == 4 or a == 5) else 1.0
            ct = -1.0 if a < 4 else 1.0
            tr = 1.0 + cr * r
            ts = 1.0 + cs * s
            tt = 1.0 + ct * t
            N[a] = 0.125 * tr * ts * tt
            dN[a, 0] = 0.125 * cr * ts * tt
            dN[a, 1] = 0.125 * cs * tr * tt
            dN[a, 2] = 0.125 * ct * tr * ts
    else:
        L0 = 1.0 - r - s - t
        if kind == 1:
            N[0] = L0
            N[1] = r
            N[2] = s
            N[3] = t
            for c in range(3):
                dN[0, c] = -1.0
                dN[1, c] = 0.0
                dN[2, c] = 0.0
                dN[3, c] = 0.0
            dN[1, 0] = 1.0
            dN[2, 1] = 1.0
            dN[3, 2] = 1.0
        else:
            L = (L0, r, s, t)
            # dL_a/dxi: L0 -> (-1,-1,-1), L1 -> e_r, L2 -> e_s, L3 -> e_t
            for a in range(4):
                N[a] = L[a] * (2.0 * L[a] - 1.0)
                g = 4.0 * L[a] - 1.0
                for c in range(3):
                    dLa = -1.0 if a == 0 else (1.0 if c == a - 1 else 0.0)
                    dN[a, c] = g * dLa
            # VTK tetra10 edge order: (0,1) (1,2) (0,2) (0,3) (1,3) (2,3)
            ea = (0, 1, 0, 0, 1, 2)
            eb = (1, 2, 2, 3, 3, 3)
            for k in range(6):
                a = ea[k]
                b = eb[k]
                N[4 + k] = 4.0 * L[a] * L[b]
                for c in range(3):
                    dLa = -1.0 if a == 0 else (1.0 if c == a - 1 else 0.0)
                    dLb = -1.0 if b == 0 else (1.0 if c == b - 1 else 0.0)
                    dN[4 + k, c] = 4.0 * (L[a] * dLb + L[b] * dLa)


@njit(cache=True, inline="always")
def _inside(kind, xi, tol):
    if kind == 0:
        return abs(xi[0]) <= 1.0 + tol and abs(xi[1]) <= 1.0 + tol and abs(xi[2]) <= 1.0 + tol
    return (xi[0] >= -tol and xi[1] >= -tol and xi[2] >= -tol
            and xi[0] + xi[1] + xi[2] <= 1.0 + tol)


@njit(cache=True)
def _invert(kind, xe, p, xi, N, dN, tol):
    """Solve x(xi) = p by Newton from the xi passed in; return True if inside.

    ``xe`` (n, 3) are the element's nodal coordinates; ``xi`` is updated in
    place. Newton stops on a step below 1e-12 (natural units) or when xi
    leaves a generous box around the cell (the point is outside).
    """
    converged = False
    for _ in range(_MAX_NEWTON):
        _shape(kind, xi, N, dN)
        r0 = p[0]
        r1 = p[1]
        r2 = p[2]
        j00 = j01 = j02 = j10 = j11 = j12 = j20 = j21 = j22 = 0.0
        for a in range(xe.shape[0]):
            x0 = xe[a, 0]
            x1 = xe[a, 1]
            x2 = xe[a, 2]
            r0 -= N[a] * x0
            r1 -= N[a] * x1
            r2 -= N[a] * x2
            j00 += x0 * dN[a, 0]
            j01 += x0 * dN[a, 1]
            j02 += x0 * dN[a, 2]
            j10 += x1 * dN[a, 0]
            j11 += x1 * dN[a, 1]
            j12 += x1 * dN[a, 2]
            j20 += x2 * dN[a, 0]
            j21 += x2 * dN[a, 1]
            j22 += x2 * dN[a, 2]
        c00 = j11 * j22 - j12 * j21
        c01 = j02 * j21 - j01 * j22
        c02 = j01 * j12 - j02 * j11
        det = j00 * c00 + j10 * c01 + j20 * c02
        if det == 0.0 or not np.isfinite(det):
            return False
        c10 = j12 * j20 - j10 * j22
        c11 = j00 * j22 - j02 * j20
        c12 = j02 * j10 - j00 * j12
        c20 = j10 * j21 - j11 * j20
        c21 = j01 * j20 - j00 * j21
        c22 = j00 * j11 - j01 * j10
        d0 = (c00 * r0 + c01 * r1 + c02 * r2) / det
        d1 = (c10 * r0 + c11 * r1 + c12 * r2) / det
        d2 = (c20 * r0 + c21 * r1 + c22 * r2) / det
        xi[0] += d0
        xi[1] += d1
        xi[2] += d2
        if abs(xi[0]) > _XI_DIVERGED or abs(xi[1]) > _XI_DIVERGED or abs(xi[2]) > _XI_DIVERGED:
            return False
        if abs(d0) + abs(d1) + abs(d2) < 1e-12 or kind == 1:
            # (The affine map of the linear tetrahedron is inverted in one step.)
            converged = True
            break
    # An unconverged iterate that happens to sit in the cell is no answer.
    return converged and _inside(kind, xi, tol)


@njit(cache=True, inline="always")
def _centre(kind, xi):
    c = 0.0 if kind == 0 else 0.25
    xi[0] = c
    xi[1] = c
    xi[2] = c


@njit(cache=True)
def _straight_tet_barycentric_min(xe, p):
    """Smallest barycentric coordinate of p in the straight tet of corners 0-3."""
    a0 = xe[1, 0] - xe[0, 0]
    a1 = xe[1, 1] - xe[0, 1]
    a2 = xe[1, 2] - xe[0, 2]
    b0 = xe[2, 0] - xe[0, 0]
    b1 = xe[2, 1] - xe[0, 1]
    b2 = xe[2, 2] - xe[0, 2]
    c0 = xe[3, 0] - xe[0, 0]
    c1 = xe[3, 1] - xe[0, 1]
    c2 = xe[3, 2] - xe[0, 2]
    r0 = p[0] - xe[0, 0]
    r1 = p[1] - xe[0, 1]
    r2 = p[2] - xe[0, 2]
    det = a0 * (b1 * c2 - b2 * c1) - b0 * (a1 * c2 - a2 * c1) + c0 * (a1 * b2 - a2 * b1)
    if det == 0.0:
        return -1.0
    l1 = (r0 * (b1 * c2 - b2 * c1) - b0 * (r1 * c2 - r2 * c1) + c0 * (r1 * b2 - r2 * b1)) / det
    l2 = (a0 * (r1 * c2 - r2 * c1) - r0 * (a1 * c2 - a2 * c1) + c0 * (a1 * r2 - a2 * r1)) / det
    l3 = (a0 * (b1 * r2 - b2 * r1) - b0 * (a1 * r2 - a2 * r1) + r0 * (a1 * b2 - a2 * b1)) / det
    return min(1.0 - l1 - l2 - l3, min(l1, min(l2, l3)))


@njit(cache=True)
def _invert_robust(kind, xe, p, xi, N, dN, tol, warm):
    """Newton inversion with fall-back starting points; True if p is inside.

    A warm start (the neighbouring grid point's xi) is tried first, then the
    cell centre. A strongly curved quadratic tetrahedron can send Newton
    from the centre to a root outside the cell although p is inside, so for
    tetra10 near its straight-sided tet four more starts (towards each
    corner) follow.
    """
    if warm:
        if _invert(kind, xe, p, xi, N, dN, tol):
            return True
    _centre(kind, xi)
    if _invert(kind, xe, p, xi, N, dN, tol):
        return True
    if kind == 2 and _straight_tet_barycentric_min(xe, p) > -0.25:
        for a in range(4):
            xi[0] = 0.1
            xi[1] = 0.1
            xi[2] = 0.1
            if a > 0:
                xi[a - 1] = 0.7
            if _invert(kind, xe, p, xi, N, dN, tol):
                return True
    return False


@njit(cache=True, inline="always")
def _element_box(kind, xe, c):
    """Bounds of the element along axis c.

    For the quadratic tetrahedron the curved element can bulge past its
    nodes; it lies in the convex hull of its Bernstein control points (the
    corners and ``2 m - (a + b) / 2`` for each edge), so those bound it.
    """
    mn = xe[0, c]
    mx = xe[0, c]
    ncorner = 4 if kind == 2 else xe.shape[0]
    for a in range(1, ncorner):
        mn = min(mn, xe[a, c])
        mx = max(mx, xe[a, c])
    if kind == 2:
        ea = (0, 1, 0, 0, 1, 2)
        eb = (1, 2, 2, 3, 3, 3)
        for k in range(6):
            v = 2.0 * xe[4 + k, c] - 0.5 * (xe[ea[k], c] + xe[eb[k], c])
            mn = min(mn, v)
            mx = max(mx, v)
    return mn, mx


@njit(cache=True, parallel=True)
def _rasterize(kind, elements, coords, values, nx, ny, nz, out, owner, tol):
    """For each element, every grid point in its box: invert, interpolate.

    ``coords`` are nodal positions in continuous index space (x, y, z); grid
    point (i, j, k) sits at (i, j, k). ``out[k, j, i, :]`` gets the
    interpolated ``values`` and ``owner[k, j, i]`` the element index. Points
    on shared faces are written by either neighbour with the same value (the
    FE interpolation is continuous), so the parallel writes are benign.
    """
    ne, nn = elements.shape
    nv = values.shape[1]
    for e in prange(ne):
        xe = np.empty((nn, 3))
        for a in range(nn):
            for c in range(3):
                xe[a, c] = coords[elements[e, a], c]
        lo = np.empty(3, dtype=np.int64)
        hi = np.empty(3, dtype=np.int64)
        lim = (nx, ny, nz)
        skip = False
        for c in range(3):
            mn, mx = _element_box(kind, xe, c)
            lo[c] = max(int(np.ceil(mn - 1e-9)), 0)
            hi[c] = min(int(np.floor(mx + 1e-9)), lim[c] - 1)
            if lo[c] > hi[c]:
                skip = True
        if skip:
            continue
        N = np.empty(nn)
        dN = np.empty((nn, 3))
        xi = np.empty(3)
        p = np.empty(3)
        _centre(kind, xi)
        warm = False
        for k in range(lo[2], hi[2] + 1):
            for j in range(lo[1], hi[1] + 1):
                for i in range(lo[0], hi[0] + 1):
                    if owner[k, j, i] >= 0:
                        continue
                    p[0] = i
                    p[1] = j
                    p[2] = k
                    # Warm start from the neighbouring grid point's xi.
                    ok = _invert_robust(kind, xe, p, xi, N, dN, tol, warm)
                    if ok:
                        _shape(kind, xi, N, dN)
                        for c in range(nv):
                            acc = 0.0
                            for a in range(nn):
                                acc += N[a] * values[elements[e, a], c]
                            out[k, j, i, c] = acc
                        owner[k, j, i] = e
                    warm = ok


def _check_inputs(mesh: Mesh, coords, values):
    if not isinstance(mesh, Mesh):
        raise InputError(f"mesh must be an itkbiomech Mesh, got {type(mesh).__name__}")
    coords = np.ascontiguousarray(coords, dtype=np.float64)
    if coords.shape != (mesh.n_nodes, 3):
        raise InputError(f"positions must have shape ({mesh.n_nodes}, 3) (one row per mesh node), "
                         f"got {coords.shape}")
    values = np.ascontiguousarray(values, dtype=np.float64)
    if values.ndim == 1:
        values = values[:, None]
    if values.ndim != 2 or values.shape[0] != mesh.n_nodes:
        raise InputError(f"values must have one row per mesh node ({mesh.n_nodes}), got shape {values.shape}")
    for name, a in (("positions", coords), ("values", values)):
        if not np.all(np.isfinite(a)):
            raise InputError(f"{name} contain {np.count_nonzero(~np.isfinite(a))} non-finite entries")
    return coords, values


def rasterize_nodal_field(mesh: Mesh, index_coords, values, grid_shape, *, tol: float = 1e-7):
    """Interpolate nodal values onto a regular grid, element by element.

    Parameters
    ----------
    mesh : Mesh
        Connectivity and cell type (its own nodes are not used).
    index_coords : ndarray, shape (n_nodes, 3)
        Nodal positions in continuous grid-index space, (i, j, k) order: grid
        point ``[k, j, i]`` sits at ``(i, j, k)``. For an image this is
        ``inverse(direction @ diag(spacing)) @ (x - origin)``.
    values : ndarray, shape (n_nodes,) or (n_nodes, m)
        Nodal quantity to interpolate (any units).
    grid_shape : tuple of int
        (nz, ny, nx), numpy order.
    tol : float
        Tolerance on the natural coordinates for "inside".

    Returns
    -------
    field : ndarray, shape (nz, ny, nx, m)
        The FE interpolation of ``values`` at grid points inside the mesh,
        zero elsewhere.
    owner : ndarray of int32, shape (nz, ny, nx)
        Element containing each grid point, -1 outside the mesh.
    """
    coords, vals = _check_inputs(mesh, index_coords, values)
    nz, ny, nx = (int(n) for n in grid_shape)
    out = np.zeros((nz, ny, nx, vals.shape[1]))
    owner = np.full((nz, ny, nx), -1, dtype=np.int32)
    _rasterize(CELL_KIND[mesh.cell], mesh.elements, coords, vals, nx, ny, nz, out, owner, float(tol))
    return out, owner


@njit(cache=True)
def _bin_elements(kind, elements, coords, lo, inv_h, dims):
    """CSR lists of the elements whose bounding box overlaps each bin."""
    ne, nn = elements.shape
    nbins = dims[0] * dims[1] * dims[2]
    counts = np.zeros(nbins + 1, dtype=np.int64)
    box = np.empty((ne, 6), dtype=np.int64)
    xe = np.empty((nn, 3))
    for e in range(ne):
        for a in range(nn):
            for c in range(3):
                xe[a, c] = coords[elements[e, a], c]
        for c in range(3):
            mn, mx = _element_box(kind, xe, c)
            # Pad the box so that points on a face (inside by the natural-
            # coordinate tolerance) still find the element from either bin.
            pad = 1e-6 * (mx - mn) + 1e-12
            b0 = int(np.floor((mn - pad - lo[c]) * inv_h[c]))
            b1 = int(np.floor((mx + pad - lo[c]) * inv_h[c]))
            box[e, c] = min(max(b0, 0), dims[c] - 1)
            box[e, 3 + c] = min(max(b1, 0), dims[c] - 1)
        for bz in range(box[e, 2], box[e, 5] + 1):
            for by in range(box[e, 1], box[e, 4] + 1):
                for bx in range(box[e, 0], box[e, 3] + 1):
                    counts[1 + bx + dims[0] * (by + dims[1] * bz)] += 1
    ptr = np.cumsum(counts)
    items = np.empty(ptr[-1], dtype=np.int64)
    fill = ptr[:-1].copy()
    for e in range(ne):
        for bz in range(box[e, 2], box[e, 5] + 1):
            for by in range(box[e, 1], box[e, 4] + 1):
                for bx in range(box[e, 0], box[e, 3] + 1):
                    b = bx + dims[0] * (by + dims[1] * bz)
                    items[fill[b]] = e
                    fill[b] += 1
    return ptr, items


@njit(cache=True, parallel=True)
def _locate(kind, elements, coords, ptr, items, lo, inv_h, dims, points, tol, elem_out, xi_out):
    nn = elements.shape[1]
    for q in prange(points.shape[0]):
        elem_out[q] = -1
        b = np.empty(3, dtype=np.int64)
        outside = False
        for c in range(3):
            f = (points[q, c] - lo[c]) * inv_h[c]
            if f < 0.0 or f >= dims[c]:
                outside = True
            b[c] = int(f)
        if outside:
            continue
        bin_ = b[0] + dims[0] * (b[1] + dims[1] * b[2])
        xe = np.empty((nn, 3))
        N = np.empty(nn)
        dN = np.empty((nn, 3))
        xi = np.empty(3)
        for m in range(ptr[bin_], ptr[bin_ + 1]):
            e = items[m]
            for a in range(nn):
                for c in range(3):
                    xe[a, c] = coords[elements[e, a], c]
            if _invert_robust(kind, xe, points[q], xi, N, dN, tol, False):
                elem_out[q] = e
                xi_out[q, 0] = xi[0]
                xi_out[q, 1] = xi[1]
                xi_out[q, 2] = xi[2]
                break


@njit(cache=True, parallel=True)
def _interpolate(kind, elements, values, elem, xi, out):
    nn = elements.shape[1]
    for q in prange(elem.shape[0]):
        e = elem[q]
        if e < 0:
            continue
        N = np.empty(nn)
        dN = np.empty((nn, 3))
        _shape(kind, xi[q], N, dN)
        for c in range(values.shape[1]):
            acc = 0.0
            for a in range(nn):
                acc += N[a] * values[elements[e, a], c]
            out[q, c] = acc


def interpolate_at(mesh: Mesh, values, element, xi) -> np.ndarray:
    """FE interpolation of nodal ``values`` at points already located (``element``, natural ``xi``).

    Located points do not need the search structure of a
    :class:`PointLocator`: interpolating new nodal values at the same
    points (another deformed configuration) is only this.
    """
    _, vals = _check_inputs(mesh, mesh.nodes, values)
    out = np.zeros((len(element), vals.shape[1]))
    _interpolate(CELL_KIND[mesh.cell], mesh.elements, vals, np.asarray(element, dtype=np.int64),
                 np.ascontiguousarray(xi, dtype=np.float64), out)
    return out


class PointLocator:
    """Find the element and natural coordinates of scattered points.

    Parameters
    ----------
    mesh : Mesh
        Connectivity and cell type.
    positions : ndarray, shape (n_nodes, 3), optional
        Nodal positions of the configuration to search (default
        ``mesh.nodes``), in any length unit; queries use the same unit.
    tol : float
        Tolerance on natural coordinates for "inside".

    Notes
    -----
    Element bounding boxes are binned on a uniform grid of about one element
    per bin, so a query tests only the handful of elements whose box covers
    its bin.
    """

    def __init__(self, mesh: Mesh, positions=None, *, tol: float = 1e-7):
        coords = mesh.nodes if positions is None else positions
        self.mesh = mesh
        self.positions, _ = _check_inputs(mesh, coords, np.zeros(mesh.n_nodes))
        self.tol = float(tol)
        self._kind = CELL_KIND[mesh.cell]
        used = self.positions[np.unique(mesh.elements)]
        if self._kind == 2:
            # Curved elements may bulge past their nodes, not past their
            # Bernstein control points.
            e = mesh.elements
            ctrl = [2.0 * self.positions[e[:, 4 + k]] - 0.5 * (self.positions[e[:, a]] + self.positions[e[:, b]])
                    for k, (a, b) in enumerate(((0, 1), (1, 2), (0, 2), (0, 3), (1, 3), (2, 3)))]
            used = np.vstack([used] + ctrl)
        lo = used.min(axis=0)
        hi = used.max(axis=0)
        extent = np.maximum(hi - lo, 1e-12 * max(1.0, np.abs(hi).max()))
        # About one element per bin.
        h = (np.prod(extent) / mesh.n_elements) ** (1.0 / 3.0)
        dims = np.clip(np.ceil(extent / h).astype(np.int64), 1, 512)
        self._lo = lo - 1e-9 * extent
        self._inv_h = dims / (extent * (1 + 2e-9))
        self._dims = dims
        self._ptr, self._items = _bin_elements(self._kind, mesh.elements, self.positions, self._lo, self._inv_h, dims)

    def locate(self, points):
        """Element index (-1 outside) and natural coordinates of each point.

        Parameters
        ----------
        points : ndarray, shape (n, 3)

        Returns
        -------
        element : ndarray of int64, shape (n,)
        xi : ndarray, shape (n, 3)
        """
        pts = np.ascontiguousarray(np.atleast_2d(points), dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise InputError(f"points must have shape (n, 3), got {np.shape(points)}")
        if not np.all(np.isfinite(pts)):
            raise InputError("points contain non-finite coordinates")
        elem = np.empty(len(pts), dtype=np.int64)
        xi = np.zeros((len(pts), 3))
        _locate(self._kind, self.mesh.elements, self.positions, self._ptr, self._items, self._lo,
                self._inv_h, self._dims, pts, self.tol, elem, xi)
        return elem, xi

    def interpolate(self, values, element, xi):
        """FE interpolation of nodal ``values`` at located points (zero where element < 0)."""
        return interpolate_at(self.mesh, values, element, xi)
