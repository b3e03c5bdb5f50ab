"""The chest wall of a study as the mechanics sees it: a rigid master (plane or surface) and its mesh nodes.

Units: the study's chest wall in mm; meshes and contact masters in m.
"""

from __future__ import annotations

import functools

import numpy as np

from ..errors import InputError
from ..mechanics import RigidPlate
from ..mechanics.surface import RigidSurface
from ..units import M_TO_MM, MM

__all__ = ["wall_master", "wall_signed_distance_mm", "chest_wall_nodes", "chest_wall_faces"]


@functools.lru_cache(maxsize=8)
def _wall_surface(path: str):
    return RigidSurface.from_file(path, length_unit="mm")


def wall_master(chest_wall) -> RigidPlate | RigidSurface:
    """The chest wall as a rigid contact master (m): a RigidPlate for a plane, a RigidSurface for a file.

    A surface file is in mm; its triangles' normals must face the body
    (checked by :func:`model_mesh`).
    """
    if chest_wall.surface is not None:
        return _wall_surface(str(chest_wall.surface))
    n = np.asarray(chest_wall.normal, float)
    return RigidPlate(tuple(np.asarray(chest_wall.point_mm, float) * MM), tuple(n / np.linalg.norm(n)))


def wall_signed_distance_mm(chest_wall, points_mm) -> np.ndarray:
    """Distance (mm) of points (k, 3) in mm to the chest wall (plane or surface), positive on the body's side."""
    p = np.asarray(points_mm, float).reshape(-1, 3)
    if chest_wall.surface is None:
        n = np.asarray(chest_wall.normal, float)
        return (p - np.asarray(chest_wall.point_mm, float)) @ (n / np.linalg.norm(n))
    cp, n, g, _ = wall_master(chest_wall).project(p * MM, 0.0)
    return np.sign(g) * np.linalg.norm(p * MM - cp, axis=1) * M_TO_MM


def chest_wall_nodes(mesh, chest_wall, *, tolerance_mm: float = 0.5) -> np.ndarray:
    """Indices of the mesh nodes (m) on the chest wall, plane or surface, within ``tolerance_mm`` (mm).

    Refuses a wall that touches fewer than 3 nodes (it must lie on the body's back).
    """
    if chest_wall is None:
        return np.zeros(0, dtype=np.int64)
    dist = wall_signed_distance_mm(chest_wall, mesh.nodes * M_TO_MM)
    nodes = np.flatnonzero(np.abs(dist) <= tolerance_mm)
    if nodes.size < 3:
        what = (f"surface {chest_wall.surface}" if chest_wall.surface is not None else
                f"plane (point {chest_wall.point_mm}, normal {chest_wall.normal})")
        raise InputError(f"the chest-wall {what} touches {nodes.size} mesh nodes; it must lie on the body's back")
    return nodes


def chest_wall_faces(mesh, chest_wall) -> np.ndarray:
    """Boundary faces (quadrilaterals, node indices) lying on the chest wall: the slave surface of a tied wall."""
    on = np.zeros(mesh.n_nodes, bool)
    on[chest_wall_nodes(mesh, chest_wall)] = True
    faces = mesh.boundary_faces()
    return faces[on[faces].all(axis=1)]

