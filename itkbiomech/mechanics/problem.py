"""A mechanics problem: mesh, materials, constraints and loads (SI units).

The vocabulary follows FEBio's input sections: a mesh with named node sets and
surfaces, materials per tissue label, boundary conditions (fixed and prescribed
displacements per component), loads (gravity, nodal forces, surface
tractions; nodal springs to the reference), the dead loads ramped linearly with the load factor of the load steps.
Problems are immutable; ``with_*`` methods return new problems.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from ..errors import InputError, MaterialError
from ..mesh.core import Mesh
from .assembly import FORMULATIONS
from .contact import Contact
from .loading import LoadHistory, check_ramp
from .materials import Hyperelastic, NeoHookean, material_energy_terms

_COMPONENTS = {"x": 0, "y": 1, "z": 2}


def _parse_components(components) -> tuple:
    if isinstance(components, str):
        try:
            out = tuple(_COMPONENTS[c] for c in components)
        except KeyError:
            raise InputError(f"components {components!r} must be made of 'x', 'y', 'z'") from None
    else:
        out = tuple(int(c) for c in components)
    if not out or any(c not in (0, 1, 2) for c in out) or len(set(out)) != len(out):
        raise InputError(f"components must be distinct axes among x, y, z (0, 1, 2), got {components!r}")
    return out


@dataclass(frozen=True)
class Displacement:
    """Prescribed displacement of some components of some nodes.

    Parameters
    ----------
    nodes : int array or str
        Node indices, or the name of a node set of the mesh.
    components : str or sequence of int
        Which components (``"xyz"``, ``"z"``, ``(0, 2)``).
    values : float or array, shape (n_nodes, n_components)
        Displacement in m at load factor 1 (0 for a fixed support). Ramped
        linearly with the load factor.
    """

    nodes: object
    components: object = "xyz"
    values: object = 0.0
    ramp: tuple = (0.0, 1.0)


def fixed(nodes, components="xyz") -> Displacement:
    """Zero displacement of ``components`` at ``nodes`` (a support)."""
    return Displacement(nodes, components, 0.0)


def prescribed(nodes, displacement, components="xyz") -> Displacement:
    """Displacement (m, at load factor 1) imposed on ``nodes``."""
    return Displacement(nodes, components, displacement)


@dataclass(frozen=True)
class Gravity:
    """Dead body force of gravity.

    Parameters
    ----------
    acceleration : (3,) array
        Gravitational acceleration in m/s^2 in the mesh's frame (for
        example ``(0, 0, -9.81)``), full value at load factor 1.
    """

    acceleration: tuple
    ramp: tuple = (0.0, 1.0)


@dataclass(frozen=True)
class NodalForce:
    """Dead nodal forces (N at load factor 1) on ``nodes`` (indices or a set name)."""

    nodes: object
    force: object
    ramp: tuple = (0.0, 1.0)


@dataclass(frozen=True)
class NodalSpring:
    """Linear springs that tie nodes to their reference positions.

    Each listed node feels ``f = -k (x - X)`` (isotropic), at every load
    factor (at the reference it carries nothing, so there is no ramp): an
    elastic foundation. The solver adds it to the internal forces and its
    stiffness to the tangent's diagonal.

    Parameters
    ----------
    nodes : indices or node set name
    stiffness : float or (n,) array
        N/m per node. Negative values are allowed (a destabilising spring,
        such as the round-off term of single-precision central differences
        at some nodes; see
        :func:`itkbiomech.validation.niftysim.niftysim_roundoff_springs`);
        the total tangent must still be positive definite at equilibrium.
    """

    nodes: object
    stiffness: object


@dataclass(frozen=True)
class SurfaceTraction:
    """Dead traction (Pa, force per reference area, at load factor 1) on faces.

    ``faces`` is face connectivity or a surface name of the mesh.
    """

    faces: object
    traction: tuple
    ramp: tuple = (0.0, 1.0)


@dataclass(frozen=True)
class Problem:
    """A quasi-static large-deformation elasticity problem.

    Parameters
    ----------
    mesh : Mesh
        Reference (stress-free) configuration, m.
    materials : NeoHookean or mapping of label -> NeoHookean
        One material for all, or one per tissue label. Gauss points mix
        the tissue values by their tissue fractions (the thesis' rule).
    constraints : sequence of Displacement
    loads : sequence of Gravity, NodalForce, SurfaceTraction
    contacts : sequence of Contact
        Penalty contact pairs with rigid plates (see :mod:`.contact`).
    formulation : {"mean_dilatation", "standard", "average_nodal_pressure"}
        ``"mean_dilatation"`` (Q1/P0 three-field, locking-free hexahedra;
        default), ``"standard"`` displacement elements (locks for nearly
        incompressible hexahedra and linear tetrahedra; kept to show it and
        for like-for-like comparisons with explicit codes such as NiftySim)
        or ``"average_nodal_pressure"`` (locking-free linear tetrahedra,
        static solves only; see :class:`.assembly.Assembler`).
    nodal_pressure_weight : float
        ``"average_nodal_pressure"`` only: the fraction of the volumetric
        energy carried by the nodes (1, the default, is ANP; in between, a
        blend with the standard tetrahedron, for continuation).
    """

    mesh: Mesh
    materials: object
    constraints: Sequence[Displacement] = ()
    loads: Sequence[object] = ()
    formulation: str = "mean_dilatation"
    contacts: Sequence[object] = ()
    nodal_pressure_weight: float = 1.0

    def __post_init__(self):
        if self.formulation not in FORMULATIONS:
            raise InputError(
                f"formulation {self.formulation!r} is not known; expected one of {FORMULATIONS}")
        if not 0.0 <= float(self.nodal_pressure_weight) <= 1.0:
            raise InputError(f"nodal_pressure_weight must lie in [0, 1], got {self.nodal_pressure_weight!r}")
        object.__setattr__(self, "constraints", tuple(self.constraints))
        object.__setattr__(self, "loads", tuple(self.loads))
        object.__setattr__(self, "contacts", tuple(self.contacts))
        for c in self.contacts:
            if not isinstance(c, Contact):
                raise InputError(f"contacts must be Contact objects, got {c!r}")
        for c in self.constraints:
            if not isinstance(c, Displacement):
                raise InputError(f"constraints must be Displacement objects (fixed/prescribed), got {c!r}")
        for ld in self.loads:
            if not isinstance(ld, (Gravity, NodalForce, SurfaceTraction, NodalSpring)):
                raise InputError(f"loads must be Gravity, NodalForce, SurfaceTraction or NodalSpring, "
                                 f"got {ld!r}")
        self.material_map()  # validate early

    # ------------------------------------------------------------ builders
    def with_constraints(self, *constraints) -> "Problem":
        return dataclasses.replace(self, constraints=self.constraints + tuple(constraints))

    def with_loads(self, *loads) -> "Problem":
        return dataclasses.replace(self, loads=self.loads + tuple(loads))

    def with_contact(self, *contacts) -> "Problem":
        """A new problem with contact pairs added."""
        return dataclasses.replace(self, contacts=self.contacts + tuple(contacts))

    def with_mesh(self, mesh: Mesh) -> "Problem":
        """Same problem on a mesh with the same topology (e.g. another reference shape)."""
        return dataclasses.replace(self, mesh=mesh)

    def with_materials(self, materials) -> "Problem":
        return dataclasses.replace(self, materials=materials)

    # ------------------------------------------------------------ resolved
    def material_map(self) -> dict:
        mats = self.materials
        labels = self.mesh.tissue_labels
        if isinstance(mats, NeoHookean):
            return {lab: mats for lab in labels}
        if not isinstance(mats, Mapping):
            raise MaterialError(f"materials must be a NeoHookean or a mapping label -> NeoHookean, got {mats!r}")
        missing = [lab for lab in labels if lab not in mats]
        if missing:
            raise MaterialError(
                f"no material for tissue labels {missing}; materials are given for {sorted(mats)}")
        for lab, m in mats.items():
            if not isinstance(m, NeoHookean):
                raise MaterialError(f"material for label {lab} must be a NeoHookean, got {m!r}")
        return {lab: mats[lab] for lab in labels}

    def gauss_point_properties(self):
        """C1 (Pa), kappa (Pa), density (kg/m^3) per Gauss point, each (n_el, n_gauss)."""
        mm = self.material_map()
        fr = self.mesh.tissue_fractions()
        c1 = np.array([mm[l].c1 for l in self.mesh.tissue_labels])
        ka = np.array([mm[l].kappa for l in self.mesh.tissue_labels])
        rho = np.array([mm[l].density for l in self.mesh.tissue_labels])
        return fr @ c1, fr @ ka, fr @ rho

    def gauss_point_laws(self):
        """The isochoric laws per Gauss point, or None where every material is neo-Hookean.

        Each Gauss point's energy is the tissue-fraction weighted sum of its
        tissues' laws (the thesis' mixing rule, here of energies): polynomial
        coefficients add, and each tissue's Ogden and exponential terms are
        kept as terms of their own, scaled by its fraction.

        Returns
        -------
        tuple (poly, og_mu, og_alpha, ex_c, ex_k) or None
            ``poly`` (n_el, n_gauss, 6) in Pa; the others (n_el, n_gauss, m)
            and (n_el, n_gauss, k); see :class:`.assembly.Assembler`.
        """
        mm = self.material_map()
        labels = self.mesh.tissue_labels
        if not any(isinstance(mm[l], Hyperelastic) and mm[l].law != "neo-hookean" for l in labels):
            return None
        fr = self.mesh.tissue_fractions()
        terms = [material_energy_terms(mm[l]) for l in labels]
        poly = np.einsum("egl,lk->egk", fr, np.array([t[0] for t in terms]))
        shape = fr.shape[:2]
        og = [(i, m, a) for i, t in enumerate(terms) for m, a in t[1]]
        ex = [(i, c, k) for i, t in enumerate(terms) for c, k in t[2]]
        og_mu = np.stack([fr[..., i] * m for i, m, _ in og], axis=-1) if og else np.zeros(shape + (0,))
        og_al = np.stack([np.full(shape, a) for _, _, a in og], axis=-1) if og else np.zeros(shape + (0,))
        ex_c = np.stack([fr[..., i] * c for i, c, _ in ex], axis=-1) if ex else np.zeros(shape + (0,))
        ex_k = np.stack([np.full(shape, k) for _, _, k in ex], axis=-1) if ex else np.zeros(shape + (0,))
        return poly, og_mu, og_al, ex_c, ex_k

    def gauss_point_fibres(self):
        """Fibre stiffness c2 (Pa) and unit fibre direction per Gauss point, or (None, None).

        c2 mixes by tissue fraction; the direction is the principal direction
        of the c2-weighted mean structure tensor a (x) a (fibres have no sign).
        """
        mm = self.material_map()
        c2 = np.array([getattr(mm[l], "c2", 0.0) for l in self.mesh.tissue_labels])
        if not np.any(c2 > 0):
            return None, None
        a = np.array([getattr(mm[l], "fibre", (1.0, 0.0, 0.0)) for l in self.mesh.tissue_labels])
        fr = self.mesh.tissue_fractions()
        # a fibre direction has no sign: mix the structure tensors a (x) a and
        # take the principal direction
        A = np.einsum("egl,l,li,lj->egij", fr, c2, a, a)
        _, vecs = np.linalg.eigh(A)
        return fr @ c2, np.ascontiguousarray(vecs[..., :, -1])

    def node_indices(self, nodes) -> np.ndarray:
        if isinstance(nodes, str):
            return self.mesh.node_set(nodes)
        idx = np.asarray(nodes, dtype=np.int64).ravel()
        if idx.size and (idx.min() < 0 or idx.max() >= self.mesh.n_nodes):
            raise InputError(f"node indices must be within 0..{self.mesh.n_nodes - 1}")
        return idx

    def nodal_springs(self):
        """The :class:`NodalSpring` loads as DOF indices and stiffnesses (N/m), summed per DOF."""
        k = np.zeros(3 * self.mesh.n_nodes)
        for ld in self.loads:
            if not isinstance(ld, NodalSpring):
                continue
            nodes = self.node_indices(ld.nodes)
            kk = np.broadcast_to(np.asarray(ld.stiffness, dtype=float), (len(nodes),)) \
                if np.ndim(ld.stiffness) <= 1 else None
            if kk is None or not np.all(np.isfinite(kk)):
                raise InputError(f"NodalSpring.stiffness must be finite N/m, one value or one per node "
                                 f"({len(nodes)}), got shape {np.shape(ld.stiffness)}")
            np.add.at(k.reshape(-1, 3), nodes, kk[:, None])
        dofs = np.flatnonzero(k)
        return dofs, k[dofs]

    def dirichlet(self):
        """Constrained DOF indices and their values (m) at load factor 1.

        Later constraints on the same DOF override earlier ones.
        """
        dofs, hist = self.dirichlet_history()
        return dofs, hist.at(1.0)

    def dirichlet_history(self):
        """Constrained DOF indices and a :class:`LoadHistory` of their values (m)."""
        vals = {}
        ramps = {}
        for c in self.constraints:
            check_ramp(c.ramp, "Displacement")
            nodes = self.node_indices(c.nodes)
            comps = _parse_components(c.components)
            v = np.asarray(c.values, dtype=float)
            try:     # a scalar, one row for all nodes, or one row per node
                v = np.broadcast_to(v, (len(nodes), len(comps)))
            except ValueError:
                raise InputError(
                    f"prescribed displacement values must broadcast to ({len(nodes)}, {len(comps)}) "
                    f"(nodes x components), got shape {v.shape}") from None
            if not np.all(np.isfinite(v)):
                raise InputError("prescribed displacement values contain NaN or infinity")
            for j, comp in enumerate(comps):
                for n, val in zip(3 * nodes + comp, v[:, j]):
                    vals[int(n)] = float(val)
                    ramps[int(n)] = tuple(c.ramp)
        dofs = np.array(sorted(vals), dtype=np.int64)
        hist = LoadHistory(len(dofs))
        for r in sorted(set(ramps.values())):
            v = np.array([vals[d] if ramps[d] == r else 0.0 for d in dofs])
            hist.add(v, r)
        return dofs, hist

    def external_force(self, assembler, density) -> np.ndarray:
        """Dead external force vector (N) at load factor 1."""
        return self.external_force_history(assembler, density).at(1.0)

    def external_force_history(self, assembler, density) -> "LoadHistory":
        """Dead external forces (N) with their ramps over the load factor."""
        hist = LoadHistory(3 * self.mesh.n_nodes)
        for ld in self.loads:
            if isinstance(ld, NodalSpring):
                continue                # not a dead load: see nodal_springs
            check_ramp(ld.ramp, type(ld).__name__)
            f = np.zeros(3 * self.mesh.n_nodes)
            if isinstance(ld, Gravity):
                g = np.asarray(ld.acceleration, dtype=float)
                if g.shape != (3,) or not np.all(np.isfinite(g)):
                    raise InputError(f"Gravity acceleration must be 3 finite numbers in m/s^2, got {ld.acceleration!r}")
                f += assembler.body_force_vector(density, g)
            elif isinstance(ld, NodalForce):
                nodes = self.node_indices(ld.nodes)
                F = np.broadcast_to(np.asarray(ld.force, dtype=float), (len(nodes), 3))
                if not np.all(np.isfinite(F)):
                    raise InputError("NodalForce.force contains NaN or infinity")
                np.add.at(f.reshape(-1, 3), nodes, F)
            elif isinstance(ld, SurfaceTraction):
                faces = self.mesh.surface(ld.faces) if isinstance(ld.faces, str) else np.asarray(ld.faces)
                t = np.asarray(ld.traction, dtype=float)
                if t.shape != (3,) or not np.all(np.isfinite(t)):
                    raise InputError(f"SurfaceTraction.traction must be 3 finite numbers in Pa, got {ld.traction!r}")
                f += surface_traction_vector(self.mesh.nodes, faces, t,
                                             mid_nodes=_edge_mid_nodes(self.mesh))
            hist.add(f, ld.ramp)
        return hist


def _edge_mid_nodes(mesh: Mesh):
    """Map (sorted corner pair) -> mid-edge node for quadratic tetrahedra, else None."""
    if mesh.cell != "tetra10":
        return None
    edges = np.array([(0, 1), (1, 2), (0, 2), (0, 3), (1, 3), (2, 3)])
    ends = np.sort(mesh.elements[:, edges].reshape(-1, 2), axis=1)
    mids = mesh.elements[:, 4:].ravel()
    return {(int(a), int(b)): int(m) for (a, b), m in zip(ends, mids)}


def surface_traction_vector(nodes: np.ndarray, faces: np.ndarray, traction: np.ndarray,
                            mid_nodes: dict | None = None) -> np.ndarray:
    """Consistent nodal forces (N) of a uniform dead traction (Pa) on quad or triangle faces.

    With ``mid_nodes`` (corner pair -> mid-edge node, for quadratic
    tetrahedra) the triangles are six-node faces, whose consistent load puts
    a third of the face force on each mid-edge node and none on the corners.
    """
    f = np.zeros((len(nodes), 3))
    faces = np.asarray(faces, dtype=np.int64)
    if mid_nodes is not None and faces.shape[1] == 3:
        xf = nodes[faces]
        A = 0.5 * np.linalg.norm(np.cross(xf[:, 1] - xf[:, 0], xf[:, 2] - xf[:, 0]), axis=1)
        for tri, a in zip(faces, A):
            for i, j in ((0, 1), (1, 2), (0, 2)):
                key = (min(tri[i], tri[j]), max(tri[i], tri[j]))
                try:
                    f[mid_nodes[key]] += traction * a / 3.0
                except KeyError:
                    raise InputError(f"face {tri.tolist()} is not a face of the quadratic mesh") from None
        return f.ravel()
    if faces.shape[1] == 4:
        g = 1 / np.sqrt(3)
        pts = [(-g, -g), (g, -g), (g, g), (-g, g)]
        for (s, t) in pts:
            N = 0.25 * np.array([(1 - s) * (1 - t), (1 + s) * (1 - t), (1 + s) * (1 + t), (1 - s) * (1 + t)])
            dNs = 0.25 * np.array([-(1 - t), (1 - t), (1 + t), -(1 + t)])
            dNt = 0.25 * np.array([-(1 - s), -(1 + s), (1 + s), (1 - s)])
            xf = nodes[faces]                                   # (F, 4, 3)
            a = np.einsum("n,fni->fi", dNs, xf)
            b = np.einsum("n,fni->fi", dNt, xf)
            dA = np.linalg.norm(np.cross(a, b), axis=1)
            np.add.at(f, faces.ravel(), (dA[:, None] * N[None, :]).ravel()[:, None] * traction[None, :])
    elif faces.shape[1] == 3:
        xf = nodes[faces]
        A = 0.5 * np.linalg.norm(np.cross(xf[:, 1] - xf[:, 0], xf[:, 2] - xf[:, 0]), axis=1)
        np.add.at(f, faces.ravel(), np.repeat(A / 3.0, 3)[:, None] * traction[None, :])
    else:
        raise InputError(f"faces must have 3 or 4 nodes, got {faces.shape[1]}")
    return f.ravel()
