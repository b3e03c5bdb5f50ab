"""Rigid triangulated surfaces (rib cage, chest wall) as contact masters.

Closest-point search is exact: a k-d tree of triangle centroids gives a
first distance bound ``d``, then every triangle whose centroid lies within
``d + r_max`` (``r_max`` the largest centroid-to-vertex distance) is tested
with the exact point-triangle distance, so large sliding (tens of mm across
many triangles) never picks a wrong facet.
"""

from __future__ import annotations

from dataclasses import dataclass

import meshio
import numpy as np
from numba import njit
from scipy.spatial import cKDTree

from ..errors import InputError
from ..units import length_scale
from .loading import ramp_factor


@njit(cache=True)
def _closest_on_triangle(p, a, b, c):
    """Closest point of triangle abc to p (Ericson, Real-Time Collision Detection 5.1.5)."""
    ab = b - a
    ac = c - a
    ap = p - a
    d1 = ab @ ap
    d2 = ac @ ap
    if d1 <= 0.0 and d2 <= 0.0:
        return a
    bp = p - b
    d3 = ab @ bp
    d4 = ac @ bp
    if d3 >= 0.0 and d4 <= d3:
        return b
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        return a + d1 / (d1 - d3) * ab
    cp = p - c
    d5 = ab @ cp
    d6 = ac @ cp
    if d6 >= 0.0 and d5 <= d6:
        return c
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        return a + d2 / (d2 - d6) * ac
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
        return b + (d4 - d3) / ((d4 - d3) + (d5 - d6)) * (c - b)
    denom = 1.0 / (va + vb + vc)
    return a + ab * (vb * denom) + ac * (vc * denom)


@njit(cache=True)
def closest_points(points, verts, tris, cand_ptr, cand):
    """For each point, the closest point over its candidate triangles and that triangle."""
    m = points.shape[0]
    out = np.empty((m, 3))
    which = np.empty(m, dtype=np.int64)
    for i in range(m):
        best = np.inf
        for q in range(cand_ptr[i], cand_ptr[i + 1]):
            t = cand[q]
            x = _closest_on_triangle(points[i], verts[tris[t, 0]], verts[tris[t, 1]], verts[tris[t, 2]])
            d = 0.0
            for k in range(3):
                d += (points[i, k] - x[k]) ** 2
            if d < best:
                best = d
                out[i] = x
                which[i] = t
    return out, which


@dataclass(frozen=True, eq=False)
class RigidSurface:
    """A rigid triangulated surface, optionally translating with the load factor.

    Parameters
    ----------
    vertices : (n, 3) array
        Vertex coordinates in m.
    triangles : (t, 3) int array
        Consistently oriented triangles; the right-hand normal points to the
        side where the body is (``flip=True`` reverses them).
    translation : (3,) array
        Rigid translation at load factor 1, m.
    ramp : (float, float)
        Load-factor interval of the motion.
    flip : bool
        Reverse the orientation of every triangle.
    """

    vertices: np.ndarray
    triangles: np.ndarray
    translation: tuple = (0.0, 0.0, 0.0)
    ramp: tuple = (0.0, 1.0)
    flip: bool = False

    def __post_init__(self):
        v = np.ascontiguousarray(self.vertices, dtype=np.float64)
        t = np.ascontiguousarray(self.triangles, dtype=np.int64)
        if v.ndim != 2 or v.shape[1] != 3 or not np.all(np.isfinite(v)):
            raise InputError(f"RigidSurface.vertices must be a finite (n, 3) array in m, got shape {v.shape}")
        if t.ndim != 2 or t.shape[1] != 3 or t.size == 0 or t.min() < 0 or t.max() >= len(v):
            raise InputError("RigidSurface.triangles must be a non-empty (t, 3) array of vertex indices")
        if self.flip:
            t = t[:, [0, 2, 1]].copy()
        e1 = v[t[:, 1]] - v[t[:, 0]]
        e2 = v[t[:, 2]] - v[t[:, 0]]
        nrm = np.cross(e1, e2)
        area2 = np.linalg.norm(nrm, axis=1)
        if np.any(area2 <= 1e-14 * max(np.abs(v).max(), 1e-300) ** 2):
            raise InputError(f"RigidSurface has {int(np.sum(area2 <= 0))} degenerate (zero-area) triangles")
        _check_orientation(t)
        cen = v[t].mean(axis=1)
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "triangles", t)
        object.__setattr__(self, "_normals", nrm / area2[:, None])
        object.__setattr__(self, "_tree", cKDTree(cen))
        object.__setattr__(self, "_rmax", float(np.linalg.norm(v[t] - cen[:, None, :], axis=2).max()))
        object.__setattr__(self, "translation", tuple(float(x) for x in self.translation))

    @classmethod
    def from_file(cls, path, *, length_unit: str = "mm", **kwargs) -> "RigidSurface":
        """Read a triangulated surface (any format meshio reads), converting to m."""

        try:
            m = meshio.read(path)
        except Exception as exc:
            raise InputError(f"cannot read rigid surface {path!s}: {exc}") from exc
        tris = [c.data for c in m.cells if c.type == "triangle"]
        if not tris:
            raise InputError(f"rigid surface {path!s} has no triangles (cell types: "
                             f"{sorted({c.type for c in m.cells})})")
        return cls(np.asarray(m.points, dtype=float) * length_scale(length_unit), np.concatenate(tris), **kwargs)

    def _offset(self, lam):
        return ramp_factor(self.ramp, lam) * np.asarray(self.translation)

    def project(self, xs, lam):
        """Closest points (k, 3), facet normals (k, 3), signed gaps (k,) in m, inside mask."""
        off = self._offset(lam)
        p = np.ascontiguousarray(np.asarray(xs, dtype=float) - off)
        k = min(4, len(self.triangles))
        d0, _ = self._tree.query(p, k=k)
        d0 = d0[:, None] if k == 1 else d0
        bound = d0[:, 0] + 2.0 * self._rmax      # any facet closer than this has its centroid inside
        lists = self._tree.query_ball_point(p, bound)
        ptr = np.zeros(len(p) + 1, dtype=np.int64)
        ptr[1:] = np.cumsum([len(l) for l in lists])
        cand = np.fromiter((i for l in lists for i in l), dtype=np.int64, count=int(ptr[-1]))
        cp, tri = closest_points(p, self.vertices, self.triangles, ptr, cand)
        n = self._normals[tri]
        g = np.einsum("ij,ij->i", p - cp, n)
        return cp + off, n, g, np.ones(len(p), dtype=bool)

    def rotation_matrix(self, lam):
        """Surfaces only translate: the identity."""
        return np.eye(3)

    def to_world(self, points_ref, lam):
        return np.asarray(points_ref) + self._offset(lam)

    def to_reference(self, points, lam):
        return np.asarray(points) - self._offset(lam)


def _check_orientation(tris: np.ndarray) -> None:
    """Raise if two triangles traverse a shared edge in the same direction."""
    e = np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]])
    _, counts = np.unique(e, axis=0, return_counts=True)
    bad = int(np.sum(counts > 1))
    if bad:
        raise InputError(
            f"RigidSurface normals are inconsistent: {bad} edges are traversed in the same direction "
            f"by two triangles (reorient the surface so that all normals face the body)")
