"""The FE mesh of a study: hexahedra of the source labels, their back on the chest wall.

Units: label grids in mm; meshes in m.
"""

from __future__ import annotations

import logging
from collections.abc import Callable

import numpy as np
from scipy import ndimage

from ..errors import InputError, MeshError
from ..mesh import Mesh, hex_mesh_from_labels
from ..mesh.smoothing import smooth_surface, snap_to_surface
from ..units import M_TO_MM, MM
from .chest_wall import wall_master, wall_signed_distance_mm

__all__ = ["model_mesh", "flat_planes", "body_signed_distance", "block_edge_mm"]

log = logging.getLogger(__name__)


def body_signed_distance(labels, grid, *, smoothing_voxels: float = 1.0) -> Callable:
    """Signed distance (m, negative inside) to the body (labels > 0) and its gradient, as a callable.

    ``evaluate(points_m)`` takes points (k, 3) in m and returns the distances
    (k,) in m and their gradients (k, 3).

    From Euclidean distance transforms of the mask and its complement on
    the label grid (the boundary half a voxel from the voxel centres),
    Gaussian-smoothed by ``smoothing_voxels`` so that the voxel staircase
    does not pull nodes into its steps; trilinear interpolation between
    voxel centres.
    """
    body = np.asarray(labels) > 0
    h = np.asarray(grid.spacing, float)
    samp = h[::-1]                                           # numpy axes (z, y, x)
    half = 0.5 * float(h.min())
    d_out = ndimage.distance_transform_edt(~body, sampling=samp)
    d_in = ndimage.distance_transform_edt(body, sampling=samp)
    sdf = np.where(body, half - d_in, d_out - half)
    if smoothing_voxels > 0:
        sdf = ndimage.gaussian_filter(sdf, smoothing_voxels, mode="nearest")
    grads = np.gradient(sdf)                                 # per index step, numpy axes
    M = np.linalg.inv(np.asarray(grid.direction, float) @ np.diag(h))   # physical mm -> index (x, y, z)
    origin = np.asarray(grid.origin, float)

    def evaluate(points_m):
        idx = (np.asarray(points_m, float) * M_TO_MM - origin) @ M.T          # (k, 3) index x, y, z
        coords = idx[:, ::-1].T
        d = ndimage.map_coordinates(sdf, coords, order=1, mode="nearest")
        gi = np.stack([ndimage.map_coordinates(grads[2 - a], coords, order=1, mode="nearest")
                       for a in range(3)], axis=1)                        # d/d index x, y, z
        return d * MM, gi @ M                                           # chain rule: d/dp = M^T d/di

    return evaluate


def _block_voxels(element_mm, spacing):
    """Voxels per block edge (along the finest axis) of a mesh with element edge about ``element_mm``."""
    return max(1, int(round(element_mm / float(np.min(spacing)))))


def block_edge_mm(element_mm, grid) -> float:
    """The element edge (mm, along the finest image axis) that :func:`model_mesh` builds for ``element_mm``."""
    return _block_voxels(element_mm, grid.spacing) * float(np.min(grid.spacing))


def model_mesh(labels, grid, element_mm: float, chest_wall=None, *, planes=(), smoothing_iterations: int = 5,
               snap: bool = True) -> Mesh:
    """Hexahedral FE mesh (m) of a label array on ``grid`` with element edge about ``element_mm``.

    With a chest-wall plane normal to an image axis the voxel blocks start
    at the plane, so that the body's back face is flat and lies on it; with
    a chest-wall surface file the back nodes move onto the surface. Taubin
    smoothing of the outer surface and the snapping onto the labels' signed
    distance keep the wall nodes in place. ``planes`` are kept flat the same
    way: the plates a body rests on (:func:`flat_planes`).

    Parameters
    ----------
    labels : ndarray (nz, ny, nx)
    grid : ImageGrid
        The labels' grid (mm); its direction must be the identity when a
        chest wall or a plane is given.
    element_mm : float
    chest_wall : ChestWall, optional
    planes : sequence of (point_mm, normal)
        More planes to keep flat, each normal to a different image axis
        (and to another than the chest wall's), the normal along +axis into the body.
    """
    lab = np.asarray(labels)
    h = np.asarray(grid.spacing, float)
    block = _block_voxels(element_mm, h)
    origin = np.asarray(grid.origin, float).copy()
    flat = [(tuple(chest_wall.point_mm), tuple(chest_wall.normal), "the chest-wall plane")] \
        if chest_wall is not None and chest_wall.point_mm is not None else []
    flat += [(tuple(p), tuple(n), "the resting plane") for p, n in planes]
    walls = []
    for point, normal, what in flat:
        n = np.asarray(normal, float)
        n = n / np.linalg.norm(n)
        ax = int(np.argmax(np.abs(n)))
        if np.count_nonzero(np.abs(n) > 1e-9) != 1 or not np.allclose(grid.direction, np.eye(3)):
            raise InputError(f"{what} must be normal to an image axis of an image with identity "
                             f"direction (normal {normal})")
        if n[ax] < 0:
            raise InputError(f"{what}'s normal must point along +axis into the body (flip the image axis)")
        if any(a == ax for a, _ in walls):
            raise InputError(f"two planes to keep flat are normal to image axis {'xyz'[ax]}")
        npax = 2 - ax                                           # numpy axis of image axis ax
        edge = origin[ax] - 0.5 * h[ax]
        i0 = int(round((point[ax] - edge) / h[ax]))
        if i0 < 0 or i0 > lab.shape[npax]:
            raise InputError(f"{what} at {point} lies outside the label image")
        behind = np.take(lab, np.arange(0, i0), axis=npax)
        if np.any(behind > 0):
            raise InputError(f"the label image has {int(np.count_nonzero(behind))} tissue voxels behind {what} "
                             f"at {point} mm")
        lab = np.ascontiguousarray(np.take(lab, np.arange(i0, lab.shape[npax]), axis=npax))
        origin[ax] += i0 * h[ax]
        walls.append((ax, float(point[ax]) * MM))
    tissue = tuple(int(v) for v in np.unique(lab) if v != 0)
    mesh = hex_mesh_from_labels(lab, h, origin, np.eye(3) if walls else grid.direction, block=block,
                                tissue_labels=tissue)
    fixed_nodes = None
    if walls:
        fixed_nodes = np.flatnonzero(np.any([np.abs(mesh.nodes[:, a] - c) < 1e-9 for a, c in walls], axis=0))
    if chest_wall is not None and chest_wall.surface is not None:
        mesh, fixed_nodes = _onto_wall_surface(mesh, chest_wall, block * float(h.min()))
    if smoothing_iterations:
        mesh = smooth_surface(mesh, smoothing_iterations, fixed_nodes=fixed_nodes)
    if snap:
        mesh = snap_to_surface(mesh, body_signed_distance(labels, grid), fixed_nodes=fixed_nodes)
    if chest_wall is not None and chest_wall.surface is not None:
        mesh = _close_to_wall_onto_it(mesh, chest_wall, fixed_nodes, block * float(h.min()))
    return mesh


def flat_planes(study) -> tuple:
    """The planes (point mm, normal) that a study's model mesh keeps flat (:func:`model_mesh`), one per
    normal: those of the plates the body rests on (:attr:`~itkbiomech.studies.folder.Plate.rests`) and
    of the planar supports (:class:`~itkbiomech.studies.folder.Support` with a normal), in any scan."""
    out = {}
    for s in (study.source,) + tuple(study.targets):
        planes = [(p.point_mm, p.normal) for p in s.plates if p.rests]
        planes += [(p.point_mm, p.normal) for p in getattr(s, "supports", ()) if p.normal is not None]
        for point, normal in planes:
            out.setdefault(tuple(np.round(np.asarray(normal, float), 12)), (tuple(point), tuple(normal)))
    return tuple(out.values())


def _close_to_wall_onto_it(mesh, chest_wall, wall_nodes, block_mm, fraction=0.3):
    """Move boundary nodes that the smoothing and snapping left near a curved wall onto it.

    Where the skin meets a curved wall, the snapping onto the labels' surface
    can leave nodes of the back rim a millimetre in front of the wall (or
    behind it) without making them wall nodes: they are neither held nor in
    contact. The unloaded state then moves them behind the wall, where the
    first element layer is a sliver: on the chest-wall phantom's rib surface
    (7 mm mesh, tied wall) the fixed-point iteration stalled at 0.9 mm, with
    the worst nodes 3.4 mm behind the wall. Boundary nodes closer than
    ``fraction`` of a block move onto the wall (and so become wall nodes)
    unless that inverts an element.
    """
    d = wall_signed_distance_mm(chest_wall, mesh.nodes * M_TO_MM)
    b = np.unique(mesh.boundary_faces())
    near = b[(d[b] <= fraction * block_mm) & (np.abs(d[b]) > 1e-6) & ~np.isin(b, wall_nodes)]
    if near.size == 0:
        return mesh
    cp, _, _, _ = wall_master(chest_wall).project(mesh.nodes[near], 0.0)
    x, keep, ok = _move_unless_inverting(mesh, near, cp)
    if not ok:
        return mesh
    log.info("model mesh: %d boundary nodes within %.1f mm of the chest-wall surface moved onto it",
             int(keep.sum()), fraction * block_mm)
    return mesh.with_nodes(x)


def _move_unless_inverting(mesh, nodes, targets, tries=5):
    """Move ``nodes`` to ``targets`` (m), leaving out those whose move inverts an element.

    Returns ``(x, keep, ok)``: the new nodal positions, which of ``nodes``
    moved, and whether the result inverts nothing (after ``tries`` rounds of
    leaving out the nodes of inverted elements).
    """
    keep = np.ones(len(nodes), bool)
    for _ in range(tries):
        x = mesh.nodes.copy()
        x[nodes[keep]] = targets[keep]
        bad = mesh.inverted_elements(x)
        if bad.size == 0:
            return x, keep, True
        keep &= ~np.isin(nodes, mesh.elements[bad])
    return x, keep, False


def _onto_wall_surface(mesh, chest_wall, block_mm):
    """Put the back of a block mesh onto a curved chest-wall surface.

    The voxel blocks at the back stand off the surface by up to a block;
    boundary nodes within 0.75 of a block of it move to their closest points
    on it and become the wall nodes (held by the smoothing and the snapping
    that follow).
    """
    d = wall_signed_distance_mm(chest_wall, mesh.nodes * M_TO_MM)
    inside = np.median(d)
    if inside < 0:
        raise InputError(f"the chest-wall surface {chest_wall.surface}: its triangle normals face away from the "
                         "body (the body lies on their back side); reverse the triangles' orientation")
    b = np.unique(mesh.boundary_faces())
    wall = b[d[b] <= 0.75 * block_mm]
    if wall.size < 3:
        raise InputError(f"the chest-wall surface {chest_wall.surface} is not within {0.75 * block_mm:g} mm of "
                         f"the body's surface (closest boundary node {d[b].min():.1f} mm away)")
    cp, _, _, _ = wall_master(chest_wall).project(mesh.nodes[wall], 0.0)
    # a back node whose move would invert an element stays where it is (and
    # off the wall): a block corner the curved surface cuts through
    x, keep, ok = _move_unless_inverting(mesh, wall, cp)
    if ok:
        return mesh.with_nodes(x), wall[keep]
    try:
        mesh.check_elements(x, what="mesh with its back on the chest-wall surface")
    except MeshError as exc:
        raise MeshError(f"{exc}; the chest-wall surface cuts the back elements: use a smaller element size") from None
    return mesh.with_nodes(x), wall[keep]

