"""Assembly of residual and tangent into a CSR pattern built once per mesh."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from ..errors import InputError, MeshError
from ..mesh.core import Mesh
from . import kernels

#: Element formulations: ``"mean_dilatation"`` (Q1/P0), ``"standard"``
#: displacement elements, ``"average_nodal_pressure"`` (ANP linear tetrahedra).
FORMULATIONS = ("mean_dilatation", "standard", "average_nodal_pressure")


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
    formulation : {"mean_dilatation", "standard", "average_nodal_pressure"}, optional
        Overrides ``mean_dilatation`` when given. ``"average_nodal_pressure"``
        (linear tetrahedra only; Bonet & Burton 1998, NiftySim's T4ANP) keeps
        the isochoric part per element and carries the volumetric energy by
        the nodes, ``kappa_a/2 (J_a - 1)^2`` with ``J_a`` the ratio of the
        current to the reference volume of the elements around node a
        (each counted 1/4): one volume constraint per node instead of about
        five, which removes the locking of linear tetrahedra. Its tangent
        couples the nodes of neighbouring elements' neighbours, so the
        pattern is the node graph's two-ring (4.5x the non-zeros on NiftySim's breast mesh).
    law_terms : tuple of ndarray, optional
        The isochoric law per Gauss point for laws other than neo-Hookean
        (:meth:`~itkbiomech.mechanics.problem.Problem.gauss_point_laws`):
        ``poly`` (n_el, n_gauss, 6), Ogden ``mu, alpha`` (n_el, n_gauss, m)
        and exponential ``c, k`` (n_el, n_gauss, k); ``c1`` then only scales
        tolerances. Not combined with fibres.
    nodal_weight : float
        ANP only: the fraction w of the volumetric energy carried by the
        nodes, the rest, (1 - w) kappa/2 (J_e - 1)^2, by the elements as in
        the standard tetrahedron. 1 (default) is ANP; values in between give
        a continuation path from an equilibrium of the standard element.
    """

    def __init__(self, mesh: Mesh, c1: np.ndarray, kappa: np.ndarray, *, mean_dilatation: bool = True,
                 c2: np.ndarray | None = None, fibre: np.ndarray | None = None,
                 formulation: str | None = None, nodal_weight: float = 1.0, law_terms=None):
        self.mesh = mesh
        ct = mesh.cell_type
        if formulation is not None:
            if formulation not in FORMULATIONS:
                raise InputError(f"formulation {formulation!r} is not known; expected one of {FORMULATIONS}")
            mean_dilatation = formulation == "mean_dilatation"
        self.nodal_pressure = formulation == "average_nodal_pressure"
        if self.nodal_pressure and (mesh.cell != "tetra" or mesh.elements.shape[1] != 4):
            raise InputError(f"formulation 'average_nodal_pressure' is for linear tetrahedra (tet4); "
                             f"this mesh has {mesh.cell!r} cells with {mesh.elements.shape[1]} nodes")
        self.mean_dilatation = bool(mean_dilatation)
        self.nodal_weight = float(nodal_weight)
        if not 0.0 <= self.nodal_weight <= 1.0:
            raise InputError(f"nodal_weight must lie in [0, 1], got {nodal_weight!r}")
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
        self.law_terms = None
        if law_terms is not None:
            if np.any(self.c2 > 0):
                raise InputError("fibres (TransverselyIsotropic) and laws other than neo-Hookean "
                                 "(Hyperelastic) cannot be combined in one problem")
            terms = tuple(np.ascontiguousarray(t, dtype=np.float64) for t in law_terms)
            want = ((6,), None, None, None, None)
            if len(terms) != 5 or any(t.shape[:2] != shape for t in terms) or terms[0].shape[2:] != want[0] \
                    or terms[1].shape != terms[2].shape or terms[3].shape != terms[4].shape:
                raise ValueError(f"law_terms must be (poly (n_el, n_gauss, 6), ogden mu and alpha "
                                 f"(n_el, n_gauss, m), exponential c and k (n_el, n_gauss, k)) for {shape}")
            self.law_terms = terms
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
        if self.nodal_pressure:
            g = self._setup_nodal_pressure(g)                         # the two-ring pattern
        self.node_rowptr = g.indptr.astype(np.int64)
        self.node_cols = g.indices.astype(np.int64)
        self.blk = kernels.block_indices(conn, self.node_rowptr, self.node_cols)
        indptr, indices = kernels.dof_csr_from_node_csr(self.node_rowptr, self.node_cols)
        self.indptr = indptr
        self.indices = indices
        self.n_dof = 3 * mesh.n_nodes
        self.nnz = int(indptr[-1])
        # one pressure per element: mean dilatation, or a one-point element
        # in the standard formulation (the linear tetrahedron), where
        # kappa (J - 1) is the element's pressure
        self.element_pressure = (self.mean_dilatation or ct.n_gauss == 1) and not self.nodal_pressure
        self._vol_buffers = None      # element_volumes' outputs, made at the first linearised_pressure
        self._diag = None

    def _setup_nodal_pressure(self, ring: sp.csr_matrix) -> sp.csr_matrix:
        """Node patches, incidences, nodal volumes and bulk moduli of the ANP part.

        Returns the two-ring node graph, the pattern of the ANP tangent.
        """
        mesh = self.mesh
        conn = mesh.elements
        nn = conn.shape[1]
        n = mesh.n_nodes
        self.ring_ptr = ring.indptr.astype(np.int64)
        self.ring_cols = ring.indices.astype(np.int64)
        # node -> element incidences, and where each element node sits in the node's patch
        flat = conn.ravel()
        inc = np.argsort(flat, kind="stable")
        self.ne_el = (inc // nn).astype(np.int64)
        local = inc % nn
        self.ne_ptr = np.concatenate([[0], np.cumsum(np.bincount(flat, minlength=n))]).astype(np.int64)
        blk1 = kernels.block_indices(conn, self.ring_ptr, self.ring_cols)
        node_of_inc = flat[inc]
        self.ne_pos = np.ascontiguousarray(
            (blk1[self.ne_el, local, :] - self.ring_ptr[node_of_inc][:, None]).astype(np.int64))
        v_e = self.w0.sum(axis=1)
        kappa_e = (self.kappa * self.w0).sum(axis=1) / v_e
        self.node_volume = np.bincount(flat, weights=np.repeat(v_e / nn, nn), minlength=n)
        if np.any(self.node_volume <= 0):
            raise MeshError(f"{int(np.sum(self.node_volume <= 0))} nodes belong to no element; "
                            f"the average nodal pressure needs every node in an element")
        # volume-weighted bulk modulus of the elements around each node, Pa
        self.node_kappa = self.nodal_weight * np.bincount(
            flat, weights=np.repeat(kappa_e * v_e / nn, nn), minlength=n) / self.node_volume
        two_ring = (ring.astype(np.int32) @ ring.astype(np.int32)).tocsr()
        two_ring.sort_indices()
        colors = kernels.color_graph(two_ring.indptr.astype(np.int64), two_ring.indices.astype(np.int64))
        self.node_order = np.argsort(colors, kind="stable").astype(np.int64)
        self.node_color_ptr = np.concatenate([[0], np.cumsum(np.bincount(colors))]).astype(np.int64)
        self._kappa_elements = (1.0 - self.nodal_weight) * self.kappa   # the standard element's share
        return two_ring

    def _assemble_nodal_pressure(self, x, tangent, rint, kdata) -> float:
        """Add the ANP volumetric forces and tangent; return its strain energy (J)."""
        conn = self.mesh.elements
        ne, nn = conn.shape
        ng = self.w0.shape[1]
        vol = np.empty(ne)
        Gv = np.empty((ne, nn, 3))
        g = np.empty((ne, ng, nn, 3))
        jw = np.empty((ne, ng))
        kernels.element_volumes(x, conn, self.dNdX, self.w0, vol, Gv, g, jw)
        J = np.bincount(conn.ravel(), weights=np.repeat(vol / nn, nn),
                        minlength=self.mesh.n_nodes) / self.node_volume
        p = self.node_kappa * (J - 1.0)
        kernels.nodal_pressure_elements(conn, Gv, g, jw, p, self.order, self.color_ptr, self.blk,
                                        self.node_rowptr, tangent, rint, kdata)
        if tangent:
            kernels.nodal_pressure_rank_one(Gv, self.node_kappa / self.node_volume, self.ne_ptr, self.ne_el,
                                            self.ne_pos, self.ring_ptr, self.ring_cols, self.node_order,
                                            self.node_color_ptr, self.node_rowptr, self.node_cols, kdata)
        return float(np.sum(0.5 * self.node_kappa * self.node_volume * (J - 1.0) ** 2))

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

    def linearised_pressure(self, x: np.ndarray, dx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Element pressures at ``x`` and linearised along ``dx`` (``element_pressure`` only).

        Returns ``(p, p_lin)`` (n_elements,), Pa: ``p = kappa_e (v_e / V_e - 1)``
        and ``p_lin = p + kappa_e G_e . dx / V_e`` with ``G_e = dv_e/dx``, the
        pressure a mixed (u, p) Newton iteration (element pressure an unknown,
        condensed per element) assigns to ``x + dx``. Its tangent equals mean
        dilatation's except for the initial-stress terms, where ``p_lin``
        replaces the pressure of the new geometry: that one carries the volume
        error quadratic in ``dx`` times the bulk modulus, which away from
        equilibrium makes a compressed, nearly incompressible body's tangent
        indefinite. Both iterations have the same residual, so the same
        equilibria.
        """
        p, Gv = self._element_pressure(x)
        rate = np.einsum("eai,eai->e", Gv, np.asarray(dx, dtype=np.float64).reshape(-1, 3)[self.mesh.elements])
        return p, p + self._bulk_e * rate / self._vol0

    def element_pressures(self, x: np.ndarray) -> np.ndarray:
        """The geometric element pressures ``kappa_e (v_e / V_e - 1)`` at ``x`` (n_elements,), Pa."""
        return self._element_pressure(x)[0]

    def _element_pressure(self, x):
        if not self.element_pressure:
            raise InputError("linearised_pressure needs one pressure per element (mean dilatation, or a "
                             "one-point element such as the linear tetrahedron)")
        conn = self.mesh.elements
        if self._vol_buffers is None:
            ne, ng, nn = conn.shape[0], self.dNdX.shape[1], self.dNdX.shape[2]
            self._vol_buffers = (np.empty(ne), np.empty((ne, nn, 3)), np.empty((ne, ng, nn, 3)), np.empty((ne, ng)))
            self._vol0 = self.w0.sum(axis=1)
            self._bulk_e = (self.kappa * self.w0).sum(axis=1) / self._vol0
        vol, Gv, g, jw = self._vol_buffers
        kernels.element_volumes(np.ascontiguousarray(x, dtype=np.float64).reshape(-1, 3), conn, self.dNdX,
                                self.w0, vol, Gv, g, jw)
        return self._bulk_e * (vol / self._vol0 - 1.0), Gv

    # ------------------------------------------------------------- assembly
    def assemble(self, x: np.ndarray, *, tangent: bool = True, pressure: np.ndarray | None = None):
        """Internal forces, tangent and strain energy at current coordinates ``x``.

        ``pressure`` (n_elements,), Pa, optional (``element_pressure`` only): the
        element pressures the tangent's pressure terms use instead of
        ``kappa (v_e / V_e - 1)``, the tangent of a mixed (u, p) Newton
        iteration (:meth:`linearised_pressure`); forces and energy are
        unchanged.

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
        # ANP: the element kernel gives the isochoric (and fibre) part, and
        # the elements' share 1 - nodal_weight of the volumetric energy
        kappa = self._kappa_elements if self.nodal_pressure else self.kappa
        if pressure is None or not self.element_pressure:
            p_tangent = np.zeros(0)
        else:
            p_tangent = np.ascontiguousarray(pressure, dtype=np.float64)
            if p_tangent.shape != (self.mesh.n_elements,):
                raise ValueError(f"pressure must have shape ({self.mesh.n_elements},), got {p_tangent.shape}")
        if self.law_terms is None:
            kernels.assemble_neo_hookean(
                x, self.mesh.elements, self.dNdX, self.w0, self.c1, kappa, self.c2, self.fibre,
                self.mean_dilatation, self.order, self.color_ptr, self.blk, self.node_rowptr,
                tangent, rint, kdata, energy, inverted, p_tangent)
        else:
            kernels.assemble_hyperelastic(
                x, self.mesh.elements, self.dNdX, self.w0, *self.law_terms, kappa,
                self.mean_dilatation, self.order, self.color_ptr, self.blk, self.node_rowptr,
                tangent, rint, kdata, energy, inverted, p_tangent)
        bad = np.flatnonzero(inverted)
        if self.nodal_pressure and bad.size == 0:
            energy[0] += self._assemble_nodal_pressure(x, tangent, rint, kdata)
        K = None
        if tangent and bad.size == 0:
            K = sp.csr_matrix((kdata, self.indices, self.indptr), shape=(self.n_dof, self.n_dof))
            K.has_sorted_indices = True
        return rint, K, float(energy.sum()) if bad.size == 0 else np.inf, bad
