"""Surface smoothing of voxel meshes: Taubin lambda/mu on the outer surface.

A mesh built from a label image has the voxel staircase on its surface. The
Taubin filter (Taubin 1995) alternates a shrinking Laplacian step ``lam > 0``
with an inflating step ``mu < -lam``, a low-pass filter that removes the
staircase (high frequencies) without the shrinkage of plain Laplacian
smoothing. Only outer-surface nodes take part, with neighbours along surface
face edges; afterwards a few Jacobi sweeps move interior nodes toward the mean
of their element-edge neighbours so the elements under the surface follow it
instead of being crushed.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from ..errors import InputError, MeshError
from .core import Mesh

__all__ = ["smooth_surface", "snap_to_surface"]


def _edge_adjacency(faces: np.ndarray, n: int) -> sp.csr_matrix:
    """Symmetric 0/1 adjacency of the nodes joined by an edge of ``faces`` (cyclic)."""
    a = faces.ravel()
    b = np.roll(faces, -1, axis=1).ravel()
    rows = np.concatenate([a, b])
    cols = np.concatenate([b, a])
    adj = sp.csr_matrix((np.ones(rows.size), (rows, cols)), shape=(n, n))
    adj.sum_duplicates()
    adj.data[:] = 1.0
    return adj


def _fixed_indices(mesh: Mesh, fixed_nodes) -> np.ndarray:
    if fixed_nodes is None:
        return np.zeros(0, dtype=np.int64)
    if isinstance(fixed_nodes, str):
        return mesh.node_set(fixed_nodes)
    items = list(fixed_nodes) if not isinstance(fixed_nodes, np.ndarray) else None
    if items is not None and items and all(isinstance(x, str) for x in items):
        return np.unique(np.concatenate([mesh.node_set(x) for x in items]))
    idx = np.asarray(fixed_nodes)
    if idx.size == 0:
        return np.zeros(0, dtype=np.int64)
    if not np.issubdtype(idx.dtype, np.integer):
        raise InputError(
            f"fixed_nodes must be node indices or node-set name(s), got dtype {idx.dtype}")
    idx = idx.ravel().astype(np.int64)
    if idx.min() < 0 or idx.max() >= mesh.n_nodes:
        raise InputError(f"fixed_nodes refers to nodes outside 0..{mesh.n_nodes - 1}")
    return np.unique(idx)


def _outer_surface(mesh: Mesh, fixed_nodes):
    """The outer surface's faces and nodes, the fixed-node mask, and the free interior nodes.

    The surface is ``mesh.surfaces["boundary"]`` when present, else
    :meth:`Mesh.boundary_faces`.
    """
    faces = mesh.surfaces.get("boundary")
    if faces is None or faces.size == 0:
        faces = mesh.boundary_faces()
    fixed = np.zeros(mesh.n_nodes, dtype=bool)
    fixed[_fixed_indices(mesh, fixed_nodes)] = True
    surf_nodes = np.unique(faces)
    on_surface = np.zeros(mesh.n_nodes, dtype=bool)
    on_surface[surf_nodes] = True
    in_elements = np.zeros(mesh.n_nodes, dtype=bool)
    in_elements[mesh.elements.ravel()] = True
    return faces, surf_nodes, fixed, np.flatnonzero(~on_surface & ~fixed & in_elements)


def _interior_relaxation(mesh: Mesh, interior_free: np.ndarray):
    """``relax(x, sweeps)``: Jacobi sweeps moving each free interior node to the mean of
    its element-edge neighbours, so the elements under a moved surface follow it."""
    cell_edges = mesh.cell_type.faces
    vol_adj = _edge_adjacency(mesh.elements[:, cell_edges].reshape(-1, cell_edges.shape[1]), mesh.n_nodes)
    rows = vol_adj[interior_free]
    w = 1.0 / np.asarray(vol_adj.sum(axis=1)).ravel()[interior_free][:, None]

    def relax(x, sweeps):
        if interior_free.size:
            for _ in range(int(sweeps)):
                x[interior_free] = rows @ x * w
        return x

    return relax


def _smoothed_nodes(x0, surf_adj, surf_nodes, surf_free, relax, iterations, lam, mu, relax_interior):
    x = x0.copy()
    xs = x[surf_nodes]
    deg = np.asarray(surf_adj.sum(axis=1)).ravel()
    inv_deg = np.divide(1.0, deg, out=np.zeros_like(deg), where=deg > 0)[:, None]
    for _ in range(iterations):
        for step in (lam, mu):
            lap = surf_adj @ xs * inv_deg - xs
            xs[surf_free] += step * lap[surf_free]
    x[surf_nodes] = xs
    return relax(x, relax_interior)


def smooth_surface(mesh: Mesh, iterations: int = 10, lam: float = 0.5, mu: float = -0.53, *,
                   fixed_nodes=None, relax_interior: int = 2, max_retries: int = 3) -> Mesh:
    """Taubin lambda/mu smoothing of a mesh's outer surface.

    Parameters
    ----------
    mesh : Mesh
        A hexahedral or linear tetrahedral mesh (coordinates in m). Its
        surface ``"boundary"`` is used as the outer surface when present,
        otherwise :meth:`Mesh.boundary_faces`.
    iterations : int
        Number of (lam, mu) step pairs.
    lam, mu : float
        Taubin factors, ``0 < lam < 1`` and ``-1 < mu <= -lam`` (``mu = -lam``
        or below keeps the volume, ``|mu|`` slightly above ``lam`` is usual).
    fixed_nodes : int array, str or sequence of str, optional
        Nodes that do not move, as indices or node-set names.
    relax_interior : int
        Jacobi sweeps that move each free interior node to the mean of its
        element-edge neighbours after the surface has been smoothed.
    max_retries : int
        If an element inverts, smoothing is redone from the original
        coordinates with half the iterations and half the step factors, at
        most this many times.

    Returns
    -------
    Mesh
        The same mesh with new node coordinates (m); node sets, surfaces and
        tissue data unchanged.

    Raises
    ------
    MeshError
        If the input mesh is already inverted, or smoothing inverts an
        element even after the retries.
    """
    if mesh.cell not in ("hexahedron", "tetra"):
        raise InputError(f"smooth_surface supports hexahedron and tetra meshes, got mesh.cell={mesh.cell!r}")
    if isinstance(iterations, bool) or not isinstance(iterations, (int, np.integer)) or iterations < 0:
        raise InputError(f"iterations must be a non-negative integer, got {iterations!r}")
    if not 0.0 < lam < 1.0:
        raise InputError(f"lam must be in (0, 1), got {lam!r}")
    if not -1.0 < mu <= -lam:
        raise InputError(f"mu must be in (-1, -lam] = (-1, {-lam}], got {mu!r}")
    if isinstance(relax_interior, bool) or not isinstance(relax_interior, (int, np.integer)) \
            or relax_interior < 0:
        raise InputError(f"relax_interior must be a non-negative integer, got {relax_interior!r}")
    if iterations == 0:
        return mesh

    faces, surf_nodes, fixed, interior_free = _outer_surface(mesh, fixed_nodes)
    local = np.full(mesh.n_nodes, -1, dtype=np.int64)
    local[surf_nodes] = np.arange(surf_nodes.size)
    surf_adj = _edge_adjacency(local[faces], surf_nodes.size)
    surf_free = ~fixed[surf_nodes]
    relax = _interior_relaxation(mesh, interior_free)

    n, scale = int(iterations), 1.0
    last = None
    for attempt in range(max_retries + 1):
        x = _smoothed_nodes(mesh.nodes, surf_adj, surf_nodes, surf_free, relax,
                            n, scale * lam, scale * mu, int(relax_interior))
        try:
            mesh.check_elements(x, what="smoothed mesh")
        except MeshError as err:
            if attempt == 0:
                # An input that is already inverted is not smoothing's fault.
                mesh.check_elements(what="smooth_surface input mesh")
            last = (n, scale * lam, scale * mu, err)
            n, scale = max(1, n // 2), scale / 2
            continue
        return mesh.with_nodes(x)
    n, l_, m_, err = last
    raise MeshError(
        f"smooth_surface inverts elements even with iterations={n}, lam={l_:.3g}, mu={m_:.3g} "
        f"after {max_retries} retries ({err}); use a larger block or fewer iterations")


def snap_to_surface(mesh: Mesh, signed_distance, *, fixed_nodes=None, iterations: int = 3,
                    relax_interior: int = 2, max_retries: int = 3) -> Mesh:
    """Move the outer-surface nodes onto the zero level of a signed distance.

    A voxel-block mesh stands out of, or falls short of, the imaged body
    by up to half a block (a 10 mm block mesh of a 90 mm high body was 81 mm
    high); smoothing removes the staircase but not that offset. Each free
    surface node moves by ``-d n`` (``d`` the signed distance, ``n`` its unit
    gradient), repeated ``iterations`` times, and the interior nodes follow
    by Jacobi sweeps as in :func:`smooth_surface`.

    Parameters
    ----------
    mesh : Mesh
        Coordinates in m.
    signed_distance : callable
        ``signed_distance(points) -> (d, grad)`` for points (k, 3) in m:
        distance in m, negative inside, and its gradient (k, 3).
    fixed_nodes : int array or node-set name(s), optional
        Nodes that stay (a chest wall).
    iterations, relax_interior : int
    max_retries : int
        When an element inverts, the move is halved and redone, at most
        this many times.

    Returns
    -------
    Mesh

    Raises
    ------
    MeshError
        If every retry inverts an element.
    """
    _, surf, fixed, interior_free = _outer_surface(mesh, fixed_nodes)
    movable = surf[~fixed[surf]]
    relax = _interior_relaxation(mesh, interior_free)
    fraction = 1.0
    err = None
    for _ in range(max_retries + 1):
        x = mesh.nodes.copy()
        for _ in range(int(iterations)):
            d, g = signed_distance(x[movable])
            gn = np.linalg.norm(g, axis=1, keepdims=True)
            step = np.where(gn > 0, d[:, None] * g / np.where(gn > 0, gn, 1.0), 0.0)
            x[movable] -= fraction * step
        relax(x, relax_interior)
        try:
            mesh.check_elements(x, what="snapped mesh")
            return mesh.with_nodes(x)
        except MeshError as exc:
            err = exc
            fraction *= 0.5
    raise MeshError(f"snapping the surface to the body inverts elements even at {fraction * 2:.3g} of the move "
                    f"({err}); use a smaller block")
