"""Assembly of residual and tangent into a CSR pattern built once per mesh."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from ..errors import MeshError
from ..mesh.core import Mesh
from . import kernels


class Assembler:
    """Precomputed element geometry, colouring and CSR pattern of one mesh.

    Parameters
    ----------
    mesh : Mesh
        Reference configuration (m).
    c1, kappa : ndarray, shape (n_elements, n_gauss)
        Material constants per Gauss point (Pa).
    mean_dilatation : bool
        One dilatation and pressure per element (Q1/P0), the locking-free
        choice for hexahedra; False gives the standard displacement element.
    c2 : ndarray, shape (n_elements, n_gauss), optional
        Fibre stiffness (Pa) of the transversely isotropic term; default 0.
    fibre : ndarray, shape (n_elements, n_gauss, 3), optional
        Unit fibre direction per Gauss point (reference configuration).
    """

    def __init__(self, mesh: Mesh, c1: np.ndarray, kappa: np.ndarray, *, mean_dilatation: bool = True,
                 c2: np.ndarray | None = None, fibre: np.ndarray | None = None):
        self.mesh = mesh
        ct = mesh.cell_type
        self.mean_dilatation = bool(mean_dilatation)
        conn = mesh.elements
        X = mesh.nodes
        N = ct.shape(ct.gauss_points)                         # (g, n)
        dNdxi = ct.shape_gradients(ct.gauss_points)           # (g, n, 3)
        Jac = np.einsum("eni,gnj->egij", X[conn], dNdxi)      # dX/dxi
        detJ = np.linalg.det(Jac)
        if np.any(detJ <= 0):
            bad = np.flatnonzero((detJ <= 0).any(axis=1))
            raise MeshError(
                f"reference mesh: {bad.size} elements are inverted or degenerate "
                f"(non-positive Jacobian), e.g. elements {bad[:10].tolist()}")
        invJ = np.linalg.inv(Jac)
        # dN/dX = dN/dxi . dxi/dX
        self.dNdX = np.ascontiguousarray(np.einsum("gnk,egkj->egnj", dNdxi, invJ))
        self.w0 = np.ascontiguousarray(detJ * ct.gauss_weights[None, :])
        self.N = N
        self.c1 = np.ascontiguousarray(c1, dtype=np.float64)
        self.kappa = np.ascontiguousarray(kappa, dtype=np.float64)
        shape = (mesh.n_elements, ct.n_gauss)
        if self.c1.shape != shape or self.kappa.shape != shape:
            raise ValueError(f"c1 and kappa must have shape {shape}")
        self.c2 = np.zeros(shape) if c2 is None else np.ascontiguousarray(c2, dtype=np.float64)
        if fibre is None:
            fibre = np.zeros(shape + (3,))
            fibre[..., 0] = 1.0
        self.fibre = np.ascontiguousarray(fibre, dtype=np.float64)
        if self.c2.shape != shape or self.fibre.shape != shape + (3,):
            raise ValueError(f"c2 must have shape {shape} and fibre {shape + (3,)}")
        colors, status = kernels.color_elements(conn, mesh.n_nodes)
        if status != 0:
            raise MeshError("element colouring needs more than 63 colours; the mesh "
                            "connectivity is unusual (a node shared by very many elements)")
        self.order = np.argsort(colors, kind="stable").astype(np.int64)
        counts = np.bincount(colors)
        self.color_ptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        # node graph
        nn = ct.n_nodes
        rows = np.repeat(conn, nn, axis=1).ravel()
        cols = np.tile(conn, (1, nn)).ravel()
        g = sp.csr_matrix((np.ones(rows.size, dtype=np.int8), (rows, cols)),
                          shape=(mesh.n_nodes, mesh.n_nodes))
        g.sum_duplicates()
        g.sort_indices()
        self.node_rowptr = g.indptr.astype(np.int64)
        self.node_cols = g.indices.astype(np.int64)
        self.blk = kernels.block_indices(conn, self.node_rowptr, self.node_cols)
        indptr, indices = kernels.dof_csr_from_node_csr(self.node_rowptr, self.node_cols)
        self.indptr = indptr
        self.indices = indices
        self.n_dof = 3 * mesh.n_nodes
        self.nnz = int(indptr[-1])
        self._diag = None

    def diagonal_block_positions(self) -> np.ndarray:
        """CSR data positions of each node's 3x3 diagonal block, shape (n_nodes, 3, 3)."""
        if self._diag is None:
            n = self.mesh.n_nodes
            start = self.node_rowptr[:-1]
            deg = np.diff(self.node_rowptr)
            j = np.empty(n, dtype=np.int64)
            for a in range(n):   # one search per node, once per mesh
                j[a] = np.searchsorted(self.node_cols[start[a]:start[a] + deg[a]], a)
            base = 9 * start + 3 * j
            i = np.arange(3)
            self._diag = (base[:, None, None] + 3 * i[None, :, None] * deg[:, None, None]
                          + i[None, None, :])
        return self._diag

    # ----------------------------------------------------------------- loads
    def body_force_vector(self, density: np.ndarray, acceleration) -> np.ndarray:
        """Consistent nodal forces (N) of the dead body force rho * a.

        ``density`` (n_elements, n_gauss) in kg/m^3, ``acceleration`` (3,) m/s^2.
        """
        a = np.asarray(acceleration, dtype=float)
        # f_a = sum_gp rho N_a w0 * a
        m = np.einsum("eg,gn->en", density * self.w0, self.N)
        f = np.zeros((self.mesh.n_nodes, 3))
        np.add.at(f, self.mesh.elements.ravel(), m.ravel()[:, None] * a[None, :])
        return f.ravel()

    def lumped_mass(self, density: np.ndarray) -> np.ndarray:
        """Row-sum lumped nodal masses (kg)."""
        m = np.einsum("eg,gn->en", density * self.w0, self.N)
        out = np.zeros(self.mesh.n_nodes)
        np.add.at(out, self.mesh.elements.ravel(), m.ravel())
        return out

    # ------------------------------------------------------------- assembly
    def assemble(self, x: np.ndarray, *, tangent: bool = True):
        """Internal forces, tangent and strain energy at current coordinates ``x``.

        Returns
        -------
        rint : ndarray (3 n_nodes,)
            Internal nodal forces, N.
        K : scipy.sparse.csr_matrix or None
            Consistent tangent dRint/dx, N/m (shares this assembler's pattern).
        energy : float
            Total strain energy, J.
        inverted : ndarray of int
            Elements with a non-positive det F (empty when all are valid).
        """
        x = np.ascontiguousarray(x, dtype=np.float64).reshape(-1, 3)
        rint = np.zeros(self.n_dof)
        kdata = np.zeros(self.nnz if tangent else 1)
        energy = np.zeros(self.mesh.n_elements)
        inverted = np.zeros(self.mesh.n_elements, dtype=np.int8)
        kernels.assemble_neo_hookean(
            x, self.mesh.elements, self.dNdX, self.w0, self.c1, self.kappa, self.c2, self.fibre,
            self.mean_dilatation, self.order, self.color_ptr, self.blk, self.node_rowptr,
            tangent, rint, kdata, energy, inverted)
        bad = np.flatnonzero(inverted)
        K = None
        if tangent and bad.size == 0:
            K = sp.csr_matrix((kdata, self.indices, self.indptr), shape=(self.n_dof, self.n_dof))
            K.has_sorted_indices = True
        return rint, K, float(energy.sum()) if bad.size == 0 else np.inf, bad
