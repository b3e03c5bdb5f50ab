"""The :class:`Mesh`: nodes, elements, tissue weights, named node sets and surfaces.

Coordinates are in metres (SI), like the rest of the mechanics; readers and
the image-to-mesh adapter convert from millimetres.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Callable, Mapping

import numpy as np

from ..errors import MeshError
from .cells import CellType, cell_type


@dataclass(frozen=True)
class Mesh:
    """An unstructured finite-element mesh of one cell type.

    Parameters
    ----------
    nodes : ndarray, shape (n_nodes, 3)
        Reference nodal coordinates in m.
    elements : ndarray of int, shape (n_elements, n_nodes_per_element)
        Connectivity in VTK node order.
    cell : str
        meshio cell type: ``"hexahedron"``, ``"tetra"`` or ``"tetra10"``.
    element_labels : ndarray of int, shape (n_elements,), optional
        Majority tissue label of each element (default all 1).
    tissue_labels : tuple of int, optional
        The labels that ``gauss_fractions`` refers to, in order.
    gauss_fractions : ndarray, shape (n_elements, n_gauss, n_labels), optional
        Tissue fraction of each label at each Gauss point (rows sum to 1).
        When absent, each Gauss point is entirely its element's label.
    node_sets : mapping of str to int array
        Named node sets (e.g. ``"chest_wall"``).
    surfaces : mapping of str to int array, shape (n_faces, n_face_nodes)
        Named boundary surfaces as face connectivity, outward oriented.
    """

    nodes: np.ndarray
    elements: np.ndarray
    cell: str = "hexahedron"
    element_labels: np.ndarray | None = None
    tissue_labels: tuple = ()
    gauss_fractions: np.ndarray | None = None
    node_sets: Mapping[str, np.ndarray] = field(default_factory=dict)
    surfaces: Mapping[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self):
        nodes = np.ascontiguousarray(self.nodes, dtype=np.float64)
        elements = np.ascontiguousarray(self.elements, dtype=np.int64)
        ct = cell_type(self.cell)
        if nodes.ndim != 2 or nodes.shape[1] != 3:
            raise MeshError(f"Mesh.nodes must have shape (n_nodes, 3), got {nodes.shape}")
        if len(nodes) == 0 or elements.size == 0:
            raise MeshError("Mesh is empty: it needs at least one node and one element")
        if not np.all(np.isfinite(nodes)):
            bad = np.flatnonzero(~np.isfinite(nodes).all(axis=1))
            raise MeshError(f"Mesh.nodes has non-finite coordinates at nodes {bad[:10].tolist()}")
        if elements.ndim != 2 or elements.shape[1] != ct.n_nodes:
            raise MeshError(
                f"Mesh.elements for cell {self.cell!r} must have shape (n, {ct.n_nodes}), "
                f"got {elements.shape}")
        if elements.min() < 0 or elements.max() >= len(nodes):
            raise MeshError(
                f"Mesh.elements refers to nodes outside 0..{len(nodes) - 1} "
                f"(found {elements.min()}..{elements.max()})")
        labels = (np.ones(len(elements), dtype=np.int64) if self.element_labels is None
                  else np.asarray(self.element_labels, dtype=np.int64))
        if labels.shape != (len(elements),):
            raise MeshError(f"Mesh.element_labels must have shape ({len(elements)},), got {labels.shape}")
        tissue = tuple(int(t) for t in (self.tissue_labels or np.unique(labels)))
        stray = sorted(set(np.unique(labels).tolist()) - set(tissue))
        if stray:
            raise MeshError(
                f"Mesh.element_labels has labels {stray} that are not in tissue_labels {list(tissue)}")
        fr = self.gauss_fractions
        if fr is not None:
            fr = np.asarray(fr, dtype=np.float64)
            if fr.shape != (len(elements), ct.n_gauss, len(tissue)):
                raise MeshError(
                    f"Mesh.gauss_fractions must have shape ({len(elements)}, {ct.n_gauss}, "
                    f"{len(tissue)}), got {fr.shape}")
        object.__setattr__(self, "nodes", nodes)
        object.__setattr__(self, "elements", elements)
        object.__setattr__(self, "element_labels", labels)
        object.__setattr__(self, "tissue_labels", tissue)
        object.__setattr__(self, "gauss_fractions", fr)
        object.__setattr__(self, "node_sets",
                           {k: np.asarray(v, dtype=np.int64) for k, v in self.node_sets.items()})
        object.__setattr__(self, "surfaces",
                           {k: np.asarray(v, dtype=np.int64) for k, v in self.surfaces.items()})

    # ------------------------------------------------------------------ basics
    @property
    def cell_type(self) -> CellType:
        return cell_type(self.cell)

    @property
    def n_nodes(self) -> int:
        return len(self.nodes)

    @property
    def n_elements(self) -> int:
        return len(self.elements)

    def replace(self, **changes) -> "Mesh":
        """A copy with some fields replaced (the mesh itself is immutable)."""
        return dataclasses.replace(self, **changes)

    def with_nodes(self, nodes: np.ndarray) -> "Mesh":
        """The same mesh with new reference coordinates (m)."""
        return self.replace(nodes=nodes)

    def with_node_set(self, name: str, nodes) -> "Mesh":
        """A copy with the named node set added or replaced."""
        nodes = np.unique(np.asarray(nodes, dtype=np.int64))
        if nodes.size and (nodes.min() < 0 or nodes.max() >= self.n_nodes):
            raise MeshError(f"node set {name!r} refers to nodes outside the mesh")
        return self.replace(node_sets={**self.node_sets, name: nodes})

    def with_surface(self, name: str, faces) -> "Mesh":
        """A copy with the named surface (face connectivity) added or replaced."""
        return self.replace(surfaces={**self.surfaces, name: np.asarray(faces, dtype=np.int64)})

    def node_set(self, name: str) -> np.ndarray:
        try:
            return self.node_sets[name]
        except KeyError:
            raise MeshError(
                f"node set {name!r} is not defined; the mesh has {sorted(self.node_sets)}") from None

    def surface(self, name: str) -> np.ndarray:
        try:
            return self.surfaces[name]
        except KeyError:
            raise MeshError(
                f"surface {name!r} is not defined; the mesh has {sorted(self.surfaces)}") from None

    def tissue_fractions(self) -> np.ndarray:
        """Tissue fractions per Gauss point, shape (n_elements, n_gauss, n_labels)."""
        if self.gauss_fractions is not None:
            return self.gauss_fractions
        index = {t: i for i, t in enumerate(self.tissue_labels)}
        fr = np.zeros((self.n_elements, self.cell_type.n_gauss, len(self.tissue_labels)))
        cols = np.array([index[int(l)] for l in self.element_labels])
        fr[np.arange(self.n_elements), :, cols] = 1.0
        return fr

    # -------------------------------------------------------------- boundary
    def boundary_faces(self, elements: np.ndarray | None = None) -> np.ndarray:
        """Faces that belong to exactly one element (outward oriented).

        Parameters
        ----------
        elements : int array, optional
            Restrict to the boundary of this subset of elements.

        Returns
        -------
        ndarray of int, shape (n_faces, n_face_nodes)
        """
        conn = self.elements if elements is None else self.elements[np.asarray(elements)]
        faces = self.cell_type.faces
        allf = conn[:, faces].reshape(-1, faces.shape[1])
        key = np.sort(allf, axis=1)
        _, inv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
        return allf[counts[inv.ravel()] == 1]

    def boundary_nodes(self) -> np.ndarray:
        """All nodes on the boundary, mid-edge nodes of quadratic elements included."""
        ct = self.cell_type
        if ct.face_mid_nodes is None:
            return np.unique(self.boundary_faces())
        faces = np.concatenate([ct.faces, ct.face_mid_nodes], axis=1)
        allf = self.elements[:, faces].reshape(-1, faces.shape[1])
        key = np.sort(allf[:, :ct.faces.shape[1]], axis=1)
        _, inv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
        return np.unique(allf[counts[inv.ravel()] == 1])

    def label_interface_faces(self, label_a: int, label_b: int) -> np.ndarray:
        """Faces shared by an element of ``label_a`` and one of ``label_b``,
        oriented outward from the ``label_a`` side."""
        faces = self.cell_type.faces
        ea = np.flatnonzero(self.element_labels == label_a)
        eb = np.flatnonzero(self.element_labels == label_b)
        fa = self.elements[ea][:, faces].reshape(-1, faces.shape[1])
        fb = self.elements[eb][:, faces].reshape(-1, faces.shape[1])
        kb = {tuple(r) for r in np.sort(fb, axis=1)}
        keep = np.array([tuple(r) in kb for r in np.sort(fa, axis=1)], dtype=bool)
        return fa[keep] if len(fa) else fa

    # -------------------------------------------------------------- selection
    def select_nodes(self, predicate: Callable[[np.ndarray], np.ndarray],
                     *, boundary_only: bool = False) -> np.ndarray:
        """Indices of nodes whose coordinates (m) satisfy ``predicate``.

        ``predicate`` receives the (n, 3) array of coordinates and returns a
        boolean array of length n.
        """
        cand = self.boundary_nodes() if boundary_only else np.arange(self.n_nodes)
        mask = np.asarray(predicate(self.nodes[cand]), dtype=bool)
        if mask.shape != (len(cand),):
            raise MeshError(
                f"node predicate must return a boolean array of shape ({len(cand)},), got {mask.shape}")
        return cand[mask]

    def select_nodes_on_plane(self, point, normal, *, tol: float | None = None,
                              boundary_only: bool = False) -> np.ndarray:
        """Nodes within ``tol`` (m) of the plane through ``point`` with ``normal``.

        ``tol`` defaults to 1e-6 of the mesh's bounding-box diagonal.
        """
        point = np.asarray(point, dtype=float)
        normal = np.asarray(normal, dtype=float)
        nn = np.linalg.norm(normal)
        if point.shape != (3,) or normal.shape != (3,) or nn == 0:
            raise MeshError("plane needs a point (3,) and a non-zero normal (3,)")
        if tol is None:
            tol = 1e-6 * self.bounding_box_diagonal()
        return self.select_nodes(lambda x: np.abs((x - point) @ (normal / nn)) <= tol,
                                 boundary_only=boundary_only)

    def select_nodes_by_label(self, label: int) -> np.ndarray:
        """Nodes of the elements carrying tissue ``label``."""
        if label not in set(self.element_labels.tolist()):
            raise MeshError(f"label {label} is not in the mesh; labels are {sorted(set(self.element_labels.tolist()))}")
        return np.unique(self.elements[self.element_labels == label])

    def select_faces(self, predicate: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
        """Boundary faces whose centroids (m) satisfy ``predicate``."""
        faces = self.boundary_faces()
        cent = self.nodes[faces].mean(axis=1)
        return faces[np.asarray(predicate(cent), dtype=bool)]

    def select_faces_on_plane(self, point, normal, *, tol: float | None = None) -> np.ndarray:
        """Boundary faces whose nodes all lie within ``tol`` (m) of a plane."""
        nodes = set(self.select_nodes_on_plane(point, normal, tol=tol, boundary_only=True).tolist())
        faces = self.boundary_faces()
        keep = np.array([all(int(n) in nodes for n in f) for f in faces], dtype=bool)
        return faces[keep]

    def bounding_box_diagonal(self) -> float:
        return float(np.linalg.norm(self.nodes.max(axis=0) - self.nodes.min(axis=0)))

    # -------------------------------------------------------------- geometry
    def gauss_jacobians(self, nodes: np.ndarray | None = None) -> np.ndarray:
        """det(dx/dxi) at every Gauss point, shape (n_elements, n_gauss)."""
        x = self.nodes if nodes is None else np.asarray(nodes, dtype=float)
        ct = self.cell_type
        dN = ct.shape_gradients(ct.gauss_points)                 # (g, n, 3)
        J = np.einsum("eni,gnj->egij", x[self.elements], dN)
        return np.linalg.det(J)

    def element_volumes(self, nodes: np.ndarray | None = None) -> np.ndarray:
        """Element volumes in m^3 (reference, or for the given coordinates)."""
        return self.gauss_jacobians(nodes) @ self.cell_type.gauss_weights

    def inverted_elements(self, nodes: np.ndarray | None = None) -> np.ndarray:
        """Indices of the elements inverted or degenerate (a non-positive Jacobian at a Gauss point)."""
        detj = self.gauss_jacobians(nodes)
        scale = np.abs(detj).max() if detj.size else 1.0
        return np.flatnonzero((detj <= 1e-12 * scale).any(axis=1))

    def check_elements(self, nodes: np.ndarray | None = None, *, what: str = "mesh") -> None:
        """Raise :class:`MeshError` if any element is inverted or degenerate."""
        bad = self.inverted_elements(nodes)
        if bad.size:
            raise MeshError(
                f"{what}: {bad.size} of {self.n_elements} elements are inverted or degenerate "
                f"(non-positive Jacobian at a Gauss point), e.g. elements {bad[:10].tolist()}")

    def __repr__(self):
        return (f"Mesh({self.cell}, {self.n_nodes} nodes, {self.n_elements} elements, "
                f"labels {list(self.tissue_labels)}, node sets {sorted(self.node_sets)}, "
                f"surfaces {sorted(self.surfaces)})")
