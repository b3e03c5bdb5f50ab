"""Reference cells: node ordering, faces, shape functions and quadrature.

Node orderings follow VTK (and therefore meshio and pyvista), so meshes read
from files need no reordering.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class CellType:
    """A reference element.

    Attributes
    ----------
    name : str
        meshio cell type name.
    n_nodes : int
        Nodes per element.
    faces : ndarray of int, shape (n_faces, n_face_nodes)
        Local node indices of each face, ordered so that the right-hand normal
        points out of the element.
    face_type : str
        meshio name of the face cell type.
    gauss_points : ndarray, shape (n_gp, 3)
        Quadrature points in reference coordinates.
    gauss_weights : ndarray, shape (n_gp,)
        Quadrature weights (sum = reference volume).
    locking_free : bool
        Whether the element, with the mean-dilatation pressure, is free of
        volumetric locking for nearly incompressible materials.
    face_mid_nodes : ndarray of int, optional
        Mid-edge nodes of each face (quadratic elements), in face order.
    """

    name: str
    n_nodes: int
    faces: np.ndarray
    face_type: str
    gauss_points: np.ndarray
    gauss_weights: np.ndarray
    locking_free: bool
    face_mid_nodes: np.ndarray | None = None

    @property
    def n_gauss(self) -> int:
        return len(self.gauss_weights)

    def shape(self, xi: np.ndarray) -> np.ndarray:
        """Shape functions at reference points ``xi`` (n, 3) -> (n, n_nodes)."""
        return _SHAPE[self.name](np.atleast_2d(xi))[0]

    def shape_gradients(self, xi: np.ndarray) -> np.ndarray:
        """dN/dxi at reference points ``xi`` (n, 3) -> (n, n_nodes, 3)."""
        return _SHAPE[self.name](np.atleast_2d(xi))[1]


_HEX_CORNERS = np.array(
    [[-1, -1, -1], [1, -1, -1], [1, 1, -1], [-1, 1, -1],
     [-1, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1]], dtype=float)


def _hex8(xi):
    c = _HEX_CORNERS
    t = 1.0 + xi[:, None, :] * c[None, :, :]          # (n, 8, 3)
    n = 0.125 * t.prod(axis=2)
    d = np.empty(t.shape)
    d[..., 0] = 0.125 * c[:, 0] * t[..., 1] * t[..., 2]
    d[..., 1] = 0.125 * c[:, 1] * t[..., 0] * t[..., 2]
    d[..., 2] = 0.125 * c[:, 2] * t[..., 0] * t[..., 1]
    return n, d


def _tet4(xi):
    r, s, t = xi[:, 0], xi[:, 1], xi[:, 2]
    n = np.stack([1 - r - s - t, r, s, t], axis=1)
    d = np.broadcast_to(
        np.array([[-1.0, -1, -1], [1, 0, 0], [0, 1, 0], [0, 0, 1]]), (len(xi), 4, 3)
    ).copy()
    return n, d


def _tet10(xi):
    r, s, t = xi[:, 0], xi[:, 1], xi[:, 2]
    L = np.stack([1 - r - s - t, r, s, t], axis=1)              # barycentric
    dL = np.array([[-1.0, -1, -1], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    edges = [(0, 1), (1, 2), (0, 2), (0, 3), (1, 3), (2, 3)]    # VTK order
    n = np.empty((len(xi), 10))
    d = np.empty((len(xi), 10, 3))
    for a in range(4):
        n[:, a] = L[:, a] * (2 * L[:, a] - 1)
        d[:, a, :] = (4 * L[:, a] - 1)[:, None] * dL[a]
    for k, (a, b) in enumerate(edges):
        n[:, 4 + k] = 4 * L[:, a] * L[:, b]
        d[:, 4 + k, :] = 4 * (L[:, a, None] * dL[b] + L[:, b, None] * dL[a])
    return n, d


_SHAPE = {"hexahedron": _hex8, "tetra": _tet4, "tetra10": _tet10}

_g = 1.0 / np.sqrt(3.0)
HEX8 = CellType(
    name="hexahedron",
    n_nodes=8,
    faces=np.array([[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4],
                    [2, 3, 7, 6], [0, 4, 7, 3], [1, 2, 6, 5]]),
    face_type="quad",
    # Tensor order: x fastest, so gauss point index = i + 2 j + 4 k.
    gauss_points=np.array([[x, y, z] for z in (-_g, _g) for y in (-_g, _g) for x in (-_g, _g)]),
    gauss_weights=np.ones(8),
    locking_free=True,
)

TET4 = CellType(
    name="tetra",
    n_nodes=4,
    faces=np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]]),
    face_type="triangle",
    gauss_points=np.array([[0.25, 0.25, 0.25]]),
    gauss_weights=np.array([1.0 / 6.0]),
    # One pressure per element equals one displacement gradient per element:
    # the linear tetrahedron locks for nearly incompressible materials.
    locking_free=False,
)

_a, _b = 0.5854101966249685, 0.1381966011250105
TET10 = CellType(
    name="tetra10",
    n_nodes=10,
    # Corner nodes only (used for boundary detection and contact faces).
    faces=np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]]),
    face_type="triangle",
    face_mid_nodes=np.array([[6, 5, 4], [4, 8, 7], [5, 9, 8], [7, 9, 6]]),
    gauss_points=np.array([[_b, _b, _b], [_a, _b, _b], [_b, _a, _b], [_b, _b, _a]]),
    gauss_weights=np.full(4, 1.0 / 24.0),
    # Quadratic displacement with a constant element pressure (P2/P0):
    # Cook's membrane converges to 6.89 mm at 16 x 16 (x 6 tets) where the
    # standard quadratic tetrahedron gives 6.78 mm and P1 locks.
    locking_free=True,
)

CELL_TYPES = {c.name: c for c in (HEX8, TET4, TET10)}


def cell_type(name: str) -> CellType:
    """Look up a :class:`CellType` by meshio name."""
    try:
        return CELL_TYPES[name]
    except KeyError:
        raise ValueError(
            f"cell type {name!r} is not supported; expected one of {sorted(CELL_TYPES)}"
        ) from None
