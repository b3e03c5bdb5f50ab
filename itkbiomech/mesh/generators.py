"""Structured hexahedral meshes for benchmarks, verification and examples."""

from __future__ import annotations

import numpy as np

from ..errors import MeshError
from .core import Mesh


def _grid_connectivity(nx: int, ny: int, nz: int) -> np.ndarray:
    """Hexahedra of an (nx, ny, nz)-cell structured grid, nodes indexed i + (nx+1)(j + (ny+1)k)."""
    i, j, k = np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij")
    i, j, k = (a.transpose(2, 1, 0).ravel() for a in (i, j, k))   # x fastest
    sx, sy = 1, nx + 1
    sz = (nx + 1) * (ny + 1)
    n0 = i * sx + j * sy + k * sz
    return np.stack([n0, n0 + sx, n0 + sx + sy, n0 + sy,
                     n0 + sz, n0 + sz + sx, n0 + sz + sx + sy, n0 + sz + sy], axis=1)


def box_mesh(shape, size, origin=(0.0, 0.0, 0.0)) -> Mesh:
    """A box of ``nx x ny x nz`` trilinear hexahedra.

    Parameters
    ----------
    shape : (int, int, int)
        Number of elements along x, y, z.
    size : (float, float, float)
        Edge lengths in m.
    origin : (float, float, float)
        Minimum corner in m.

    Returns
    -------
    Mesh
        With node sets ``xmin, xmax, ymin, ymax, zmin, zmax`` and the
        matching outward surfaces.
    """
    nx, ny, nz = (int(s) for s in shape)
    if min(nx, ny, nz) < 1:
        raise MeshError(f"box_mesh shape must be positive, got {shape}")
    size = np.asarray(size, dtype=float)
    if size.shape != (3,) or np.any(size <= 0):
        raise MeshError(f"box_mesh size must be three positive lengths in m, got {size}")
    ax = [np.linspace(0, size[d], n + 1) + origin[d] for d, n in enumerate((nx, ny, nz))]
    z, y, x = np.meshgrid(ax[2], ax[1], ax[0], indexing="ij")
    nodes = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)
    mesh = Mesh(nodes, _grid_connectivity(nx, ny, nz), "hexahedron")
    return _with_box_sets(mesh)


def _with_box_sets(mesh: Mesh) -> Mesh:
    lo, hi = mesh.nodes.min(axis=0), mesh.nodes.max(axis=0)
    sets, surfs = {}, {}
    for d, axis in enumerate("xyz"):
        for side, val in (("min", lo[d]), ("max", hi[d])):
            normal = np.eye(3)[d]
            point = normal * val
            name = f"{axis}{side}"
            sets[name] = mesh.select_nodes_on_plane(point, normal)
            surfs[name] = mesh.select_faces_on_plane(point, normal)
    return mesh.replace(node_sets=sets, surfaces=surfs)


def quad_slab_mesh(corners, shape, thickness: float) -> Mesh:
    """A one-element-thick slab over a bilinearly mapped quadrilateral.

    Used for plane-strain problems such as Cook's membrane.

    Parameters
    ----------
    corners : array (4, 2)
        Quadrilateral corners in m, counter-clockwise.
    shape : (int, int)
        Elements along the first (corner 0 -> 1) and second (0 -> 3) directions.
    thickness : float
        Slab thickness along z in m (one element).
    """
    c = np.asarray(corners, dtype=float)
    nu, nv = (int(s) for s in shape)
    u, v = np.meshgrid(np.linspace(0, 1, nu + 1), np.linspace(0, 1, nv + 1), indexing="xy")
    xy = ((1 - u) * (1 - v))[..., None] * c[0] + (u * (1 - v))[..., None] * c[1] \
        + (u * v)[..., None] * c[2] + ((1 - u) * v)[..., None] * c[3]
    xy = xy.reshape(-1, 2)
    nodes = np.concatenate([np.column_stack([xy, np.zeros(len(xy))]),
                            np.column_stack([xy, np.full(len(xy), thickness)])])
    mesh = Mesh(nodes, _grid_connectivity(nu, nv, 1), "hexahedron")
    mesh.check_elements(what="quad_slab_mesh")
    return mesh


def sphere_octant_shell_mesh(inner_radius: float, outer_radius: float,
                             n_tangential: int, n_radial: int, *, grading: float = 1.0) -> Mesh:
    """One eighth (x, y, z >= 0) of a thick spherical shell in hexahedra.

    The octant of the sphere is the radial projection of the three faces of
    the unit cube that meet at (1, 1, 1); each face gives an
    ``n_tangential x n_tangential`` patch, extruded radially in ``n_radial``
    layers (geometric ``grading`` of the layer thickness).

    Returns
    -------
    Mesh
        Node sets ``inner``, ``outer``, ``x0``, ``y0``, ``z0`` (symmetry planes).
    """
    n, m = int(n_tangential), int(n_radial)
    if n < 1 or m < 1 or not (0 < inner_radius < outer_radius):
        raise MeshError("sphere_octant_shell_mesh needs 0 < inner < outer radius and n >= 1")
    # Equiangular spacing on each cube face gives more even element sizes.
    s = np.tan(np.linspace(0.0, np.pi / 4, n + 1)) / np.tan(np.pi / 4)
    t = grading ** np.arange(m)
    r = inner_radius + (outer_radius - inner_radius) * np.concatenate([[0], np.cumsum(t) / t.sum()])
    coords, conn = [], []
    key_to_index = {}

    def node(p):
        k = tuple(np.round(p, 12))
        if k not in key_to_index:
            key_to_index[k] = len(coords)
            coords.append(p)
        return key_to_index[k]

    for face in range(3):
        def cube_point(a, b, face=face):
            p = np.empty(3)
            p[face] = 1.0
            p[(face + 1) % 3] = s[a]
            p[(face + 2) % 3] = s[b]
            return p / np.linalg.norm(p)
        for a in range(n):
            for b in range(n):
                quad = [cube_point(a, b), cube_point(a + 1, b), cube_point(a + 1, b + 1), cube_point(a, b + 1)]
                for k in range(m):
                    ids = [node(q * r[k]) for q in quad] + [node(q * r[k + 1]) for q in quad]
                    conn.append(ids)
    nodes = np.array(coords)
    conn = np.array(conn)
    mesh = Mesh(nodes, conn, "hexahedron")
    detj = mesh.gauss_jacobians()
    flip = detj.mean(axis=1) < 0
    conn[flip] = conn[flip][:, [0, 3, 2, 1, 4, 7, 6, 5]]
    mesh = Mesh(nodes, conn, "hexahedron")
    mesh.check_elements(what="sphere_octant_shell_mesh")
    rad = np.linalg.norm(nodes, axis=1)
    tol = 1e-9 * outer_radius
    sets = {
        "inner": np.flatnonzero(np.abs(rad - inner_radius) < tol),
        "outer": np.flatnonzero(np.abs(rad - outer_radius) < tol),
        "x0": np.flatnonzero(np.abs(nodes[:, 0]) < tol),
        "y0": np.flatnonzero(np.abs(nodes[:, 1]) < tol),
        "z0": np.flatnonzero(np.abs(nodes[:, 2]) < tol),
    }
    return mesh.replace(node_sets=sets)


def hemisphere_mesh(radius: float, n: int, *, dome: str = "down", quadrant: bool = False) -> Mesh:
    """A solid hemisphere with its flat base at z = 0, in hexahedra.

    Built from a cube grid mapped to the ball ("spherified cube") and cut at
    its equator, so elements stay well shaped. Node set ``base`` is the flat
    face at z = 0; node sets ``x0``/``y0`` hold the nodes on the planes x = 0
    and y = 0 (symmetry planes of a quadrant).

    Parameters
    ----------
    radius : float
        Radius in m.
    n : int
        Elements across the diameter (made even).
    dome : {"down", "up"}
        Whether the body lies below (z <= 0, a pendant breast) or above the base.
    quadrant : bool
        Keep only the quarter x >= 0, y >= 0 (for symmetric problems).
    """
    n = int(n) + int(n) % 2
    g = np.linspace(-1.0, 1.0, n + 1)
    gz = np.linspace(-1.0, 0.0, n // 2 + 1)
    z, y, x = np.meshgrid(gz, g, g, indexing="ij")
    p = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)
    # Map the cube [-1,1]^3 to the unit ball shell by shell: the cube surface of
    # inf-norm r goes to the sphere of radius r by the smooth "spherified
    # cube" map s_x sqrt(1 - s_y^2/2 - s_z^2/2 + s_y^2 s_z^2/3), so elements keep
    # about the same size from the centre to the surface.
    r = np.abs(p).max(axis=1, keepdims=True)
    sq = np.divide(p, r, out=np.zeros_like(p), where=r > 0) ** 2
    fac = np.sqrt(1.0 - (sq[:, [1, 2, 0]] + sq[:, [2, 0, 1]]) / 2.0 + sq[:, [1, 2, 0]] * sq[:, [2, 0, 1]] / 3.0)
    q = p * fac
    nodes = q * radius
    conn = _grid_connectivity(n, n, n // 2)
    if quadrant:
        cen = nodes[conn].mean(axis=1)
        conn = conn[(cen[:, 0] > 0) & (cen[:, 1] > 0)]
        used, conn = np.unique(conn, return_inverse=True)
        conn = conn.reshape(-1, 8)
        nodes = nodes[used]
        nodes[np.abs(nodes[:, 0]) < 1e-12 * radius, 0] = 0.0
        nodes[np.abs(nodes[:, 1]) < 1e-12 * radius, 1] = 0.0
    if dome == "up":
        nodes = nodes * np.array([1.0, 1.0, -1.0])
        conn = conn[:, [4, 5, 6, 7, 0, 1, 2, 3]]     # mirrored: keep positive Jacobians
    elif dome != "down":
        raise MeshError(f"dome must be 'down' or 'up', got {dome!r}")
    mesh = Mesh(nodes, conn, "hexahedron")
    mesh.check_elements(what="hemisphere_mesh")
    base = mesh.select_nodes_on_plane([0, 0, 0], [0, 0, 1])
    sets = {"base": base,
            "x0": mesh.select_nodes_on_plane([0, 0, 0], [1, 0, 0]),
            "y0": mesh.select_nodes_on_plane([0, 0, 0], [0, 1, 0])}
    bnd = mesh.boundary_faces()
    on_sym = np.zeros(len(bnd), dtype=bool)
    for d in range(3):
        on_sym |= np.all(np.abs(mesh.nodes[bnd][:, :, d]) < 1e-9 * radius, axis=1)
    dome_faces = bnd[~on_sym]
    return mesh.replace(node_sets=sets,
                        surfaces={"base": mesh.select_faces_on_plane([0, 0, 0], [0, 0, 1]),
                                  "dome": dome_faces})


# Kuhn (Freudenthal) split of a hexahedron into six tetrahedra sharing the
# 0-6 diagonal; conforming between neighbours of a structured grid.
_KUHN = np.array([[0, 1, 2, 6], [0, 2, 3, 6], [0, 3, 7, 6], [0, 7, 4, 6], [0, 4, 5, 6], [0, 5, 1, 6]])


def tetrahedralize(mesh: Mesh) -> Mesh:
    """Split each hexahedron of a structured hex mesh into six linear tetrahedra.

    Node sets are kept; element labels are inherited; surfaces are dropped.
    """
    if mesh.cell != "hexahedron":
        raise MeshError(f"tetrahedralize needs a hexahedral mesh, got {mesh.cell!r}")
    conn = mesh.elements[:, _KUHN].reshape(-1, 4)
    x = mesh.nodes
    vol = np.einsum("ij,ij->i", np.cross(x[conn[:, 1]] - x[conn[:, 0]], x[conn[:, 2]] - x[conn[:, 0]]),
                    x[conn[:, 3]] - x[conn[:, 0]])
    flip = vol < 0
    conn[flip] = conn[flip][:, [0, 2, 1, 3]]
    return Mesh(x, conn, "tetra", element_labels=np.repeat(mesh.element_labels, 6),
                node_sets=mesh.node_sets)


def quadratic_tetrahedra(mesh: Mesh) -> Mesh:
    """Add straight mid-edge nodes to a linear tetrahedral mesh (tetra -> tetra10)."""
    if mesh.cell != "tetra":
        raise MeshError(f"quadratic_tetrahedra needs a linear tetrahedral mesh, got {mesh.cell!r}")
    edges = np.array([(0, 1), (1, 2), (0, 2), (0, 3), (1, 3), (2, 3)])
    e = mesh.elements[:, edges]                                   # (E, 6, 2)
    key = np.sort(e.reshape(-1, 2), axis=1)
    uniq, inv = np.unique(key, axis=0, return_inverse=True)
    mid = 0.5 * (mesh.nodes[uniq[:, 0]] + mesh.nodes[uniq[:, 1]])
    nodes = np.concatenate([mesh.nodes, mid])
    conn = np.concatenate([mesh.elements, mesh.n_nodes + inv.reshape(-1, 6)], axis=1)
    # a mid-edge node joins a node set when both ends of its edge are in it
    sets = {}
    for name, ids in mesh.node_sets.items():
        member = np.zeros(mesh.n_nodes, dtype=bool)
        member[ids] = True
        mids = mesh.n_nodes + np.flatnonzero(member[uniq[:, 0]] & member[uniq[:, 1]])
        sets[name] = np.concatenate([ids, mids])
    return Mesh(nodes, conn, "tetra10", element_labels=mesh.element_labels, node_sets=sets)


def _merge_quads(points: np.ndarray, quads: np.ndarray, tol: float):
    """Merge coincident 2-D points and orient every quad counter-clockwise."""
    key = np.round(points / tol).astype(np.int64)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    pts = points[first]
    q = inverse.ravel()[quads]
    p = pts[q]
    area = 0.5 * np.sum(p[:, :, 0] * np.roll(p[:, :, 1], -1, axis=1) - np.roll(p[:, :, 0], -1, axis=1) * p[:, :, 1],
                        axis=1)
    q[area < 0] = q[area < 0][:, ::-1]
    return pts, q


def _patch_quads(nu: int, nv: int, offset: int) -> np.ndarray:
    i, j = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
    n0 = offset + i * (nv + 1) + j
    return np.stack([n0.ravel(), (n0 + nv + 1).ravel(), (n0 + nv + 2).ravel(), (n0 + 1).ravel()], axis=1)


def cylinder_mesh(radius: float, height: float, n_radial: int, n_height: int, *, sector: str = "quarter",
                  z0: float = 0.0) -> Mesh:
    """A circular cylinder of hexahedra (axis z, base at ``z0``), on an O-grid.

    The cross-section is a square core of half the radius surrounded by a
    ring of elements that follow the circle, so no element degenerates at
    the axis or the rim. The section is scaled radially (by 1 + 0.3 % at
    ``n_radial = 8``) so that its area is the circle's, which straight
    element edges would otherwise cut.

    Parameters
    ----------
    radius, height : float
        In m.
    n_radial : int
        Elements from the axis to the rim (>= 2).
    n_height : int
        Element layers along the axis.
    sector : {"quarter", "full"}
        The quarter x >= 0, y >= 0 (for problems symmetric about x = 0 and
        y = 0) or the whole cylinder.
    z0 : float
        Height of the base, m.

    Returns
    -------
    Mesh
        Node sets and surfaces ``top`` (z = z0 + height), ``bottom``
        (z = z0) and ``side`` (the curved face); node sets ``x0`` and ``y0``
        (the symmetry planes) for a quarter.
    """
    radius, height = float(radius), float(height)
    if not (radius > 0 and height > 0):
        raise MeshError(f"cylinder_mesh radius and height must be > 0 (m), got {radius!r}, {height!r}")
    n_radial, n_height = int(n_radial), int(n_height)
    if n_radial < 2 or n_height < 1:
        raise MeshError(f"cylinder_mesh needs n_radial >= 2 and n_height >= 1, got {n_radial}, {n_height}")
    if sector not in ("quarter", "full"):
        raise MeshError(f"sector must be 'quarter' or 'full', got {sector!r}")
    n_core = max(1, n_radial // 2)                  # core elements per side
    n_ring = n_radial - n_core                      # elements across the ring
    a = radius * n_core / n_radial                  # core half-size: elements of about equal width
    u = np.linspace(0.0, 1.0, n_core + 1)
    cx, cy = np.meshgrid(u * a, u * a, indexing="ij")
    pts = [np.stack([cx.ravel(), cy.ravel()], axis=1)]
    quads = [_patch_quads(n_core, n_core, 0)]
    s, t = np.meshgrid(u, np.linspace(0.0, 1.0, n_ring + 1), indexing="ij")
    th = 0.25 * np.pi * s
    right = np.stack([(1 - t) * a + t * radius * np.cos(th), (1 - t) * a * s + t * radius * np.sin(th)], axis=-1)
    for patch in (right, right[..., ::-1]):          # the second ring patch is the first mirrored in x = y
        offset = sum(len(p) for p in pts)
        pts.append(patch.reshape(-1, 2))
        quads.append(_patch_quads(n_core, n_ring, offset))
    tol = 1e-9 * radius
    p2, q2 = _merge_quads(np.concatenate(pts), np.concatenate(quads), tol)
    if sector == "full":
        for axis in (0, 1):
            m = p2.copy()
            m[:, axis] *= -1.0
            p2, q2 = _merge_quads(np.concatenate([p2, m]), np.concatenate([q2, q2 + len(p2)]), tol)
    # straight element edges cut the circle's area by ~(pi/4n)^2 / 3; scaling the
    # section radially restores the true area, so that a force (stress x area) is right
    area = 0.5 * np.abs(np.sum(p2[q2][:, :, 0] * np.roll(p2[q2][:, :, 1], -1, axis=1)
                               - np.roll(p2[q2][:, :, 0], -1, axis=1) * p2[q2][:, :, 1], axis=1)).sum()
    p2 = p2 * np.sqrt(np.pi * radius ** 2 / (4.0 if sector == "quarter" else 1.0) / area)
    radius_rim = np.hypot(p2[:, 0], p2[:, 1]).max()
    zs = z0 + np.linspace(0.0, height, n_height + 1)
    nodes = np.concatenate([np.column_stack([p2, np.full(len(p2), z)]) for z in zs])
    n2 = len(p2)
    conn = np.concatenate([np.concatenate([q2 + k * n2, q2 + (k + 1) * n2], axis=1) for k in range(n_height)])
    mesh = Mesh(nodes, conn, "hexahedron")
    mesh.check_elements(what="cylinder_mesh")
    r = np.hypot(nodes[:, 0], nodes[:, 1])
    on_side = r > radius_rim * (1 - 1e-9)
    bnd = mesh.boundary_faces()
    sets = {"top": mesh.select_nodes_on_plane([0, 0, z0 + height], [0, 0, 1]),
            "bottom": mesh.select_nodes_on_plane([0, 0, z0], [0, 0, 1]),
            "side": np.flatnonzero(on_side)}
    surfaces = {"top": mesh.select_faces_on_plane([0, 0, z0 + height], [0, 0, 1]),
                "bottom": mesh.select_faces_on_plane([0, 0, z0], [0, 0, 1]),
                "side": bnd[np.all(on_side[bnd], axis=1)]}
    if sector == "quarter":
        sets["x0"] = mesh.select_nodes_on_plane([0, 0, 0], [1, 0, 0])
        sets["y0"] = mesh.select_nodes_on_plane([0, 0, 0], [0, 1, 0])
    return mesh.replace(node_sets=sets, surfaces=surfaces)
