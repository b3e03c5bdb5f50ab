"""Cross-solver check: NiftySim's plate compression of a real breast, solved statically.

The model in ``shared/data/breast_ct_compression`` (a prone breast-CT
phantom, 95,865 linear tetrahedra, three neo-Hookean tissues with NiftySim's
(mu, kappa), 1,171 chest-wall nodes fixed in z, gravity 4.905 m/s^2 along +y,
two frictionless rigid plates moving 15 mm and 46.6 mm towards each other)
was solved by NiftySim with explicit dynamics. Here the same mesh, materials,
constraints, gravity and plate travel are solved as a static problem by
Newton's method and the nodal positions are compared with NiftySim's.

Three elements are compared:

- ``tet4``, like for like: NiftySim's own mesh and element (linear
  tetrahedra, standard displacement formulation), node by node;
- ``tet4-anp``, locking-free on the same mesh: linear tetrahedra with
  average nodal pressure (NiftySim's T4ANP option), node by node. Solved by
  :func:`~itkbiomech.mechanics.solver.solve_by_nodal_pressure_continuation`
  (the standard element's equilibrium, then the nodal share of the
  volumetric energy raised to 1): its two-ring tangent costs 5x a tet4
  factorisation, and Newton from a distant state wandered;
- ``hex8``, locking-free: a Q1/P0 (mean dilatation) hexahedral mesh of the
  same breast made from the label image (``UncompressedBreast3_resampled.nrrd``)
  by :func:`itkbiomech.model.model_mesh`, with the same
  materials per label, chest wall, gravity and plates. NiftySim's
  displacement is interpolated at its nodes. The P2/P0 tetrahedra on
  NiftySim's mesh (``tet10``) would be about 400k DOF, too many for 2 cores.

Linear tetrahedra lock in near incompressibility (kappa / mu = 500 here),
so the locking-free runs are expected to differ more from NiftySim than the
tet4 run (tet4-anp, float32: 1.58 mm RMS against 0.53 mm);
the difference is reported, not tuned away.

NiftySim's round-off. NiftySim evaluates the coefficients of its
central-difference update ``u+ = A f + B u + C u-`` in single precision
(``tledCentralDifferenceTimeStepperGPU``). Exactly, ``B + C = 1``; in
float32, ``eps = B + C - 1`` is a few 1e-8 at a node or zero (on this mesh
negative at 55 % of the nodes, zero at 38 %, positive at 6.5 %; mean
-3.8e-8), so each step adds ``eps u``: a spring of stiffness ``-eps / A``
(N/m) that pulls a node back to its reference position (median 0.010 N/m,
from -0.08 to 0.12). At NiftySim's displacements these forces are 1.6x the
nodes' weight (median). NiftySim's result is the compression of the model
*with* these springs.
``coefficients="float32"`` replicates it: statically with
:class:`~itkbiomech.mechanics.problem.NodalSpring` loads of that stiffness
(:func:`niftysim_roundoff_springs`; the springs also hold the rigid motions,
so no x supports), and by explicit dynamics with
``ExplicitSettings(coefficients="float32")``. ``coefficients="exact"`` is the
stated model.
"""

from __future__ import annotations

import functools
import time
from pathlib import Path

import meshio
import numpy as np
from scipy.spatial import cKDTree

from ..errors import InputError, SolverError
from ..itk_adapters import ImageGrid, read_image_array
from ..mechanics import (
    NeoHookean,
    NewtonSettings,
    NodalSpring,
    Problem,
    fixed,
    solve,
    solve_by_nodal_pressure_continuation,
)
from ..mechanics.assembly import Assembler
from ..mechanics.contact import Contact, Frictionless, RigidPlate
from ..mechanics.explicit import ExplicitSettings, solve_explicit, update_coefficients
from ..mechanics.linear import make_linear_solver
from ..mechanics.problem import Gravity
from ..mesh.generators import quadratic_tetrahedra
from ..mesh.io import read_niftysim_model, write_mesh
from ..mesh.locate import PointLocator
from ..model import model_mesh
from ..studies.data import breast_ct_data_dir
from ..studies.folder import ChestWall
from ..units import M_TO_MM, MM

__all__ = ["ANALYSES", "COEFFICIENTS", "ELEMENTS", "STARTS", "niftysim_problem",
           "niftysim_hex_problem", "niftysim_roundoff_springs",
           "niftysim_state_check", "equilibrium_check", "run_niftysim_comparison", "format_niftysim_validation"]

MODEL_FILE = "volmesh3-model.xml"
RESULT_FILE = "volmesh3_niftysim.vtk"
LABEL_FILE = "UncompressedBreast3_resampled.nrrd"
ELEMENTS = ("tet4", "tet4-anp", "hex8", "tet10")
ANALYSES = ("static", "explicit")
COEFFICIENTS = ("exact", "float32")
STARTS = ("rest", "niftysim")
# The secant predictor carries the nodes on the plates along (tet4: a
# quarter fewer Newton iterations per step). The load steps before the last
# converge to 1e-4 only (frictionless plates: the final equilibrium does not
# depend on the path): tet4 took 202 Newton iterations in 21 steps instead
# of 230 in 26, and the two final states differ by 4e-7 mm.
SETTINGS = NewtonSettings(max_iterations=20, extrapolate=True, intermediate_rtol=1e-4)


@functools.lru_cache(maxsize=1)
def linear_solver_name() -> str:
    """The static runs' linear solver: PARDISO with float32 factors refined to
    double accuracy where MKL loads, else the default. The float32 replica
    from rest took 203 s against 393 s with double factors (same process,
    ``bench contact --case niftysim-replica``), with the same 113 Newton
    iterations and states 1.2e-12 mm apart; tet4-anp from NiftySim's state
    404 s against 770 s, the same state."""
    try:
        make_linear_solver("pardiso-single")
    except Exception:                       # MKL missing: SuperLU
        return "auto"
    return "pardiso-single"


def niftysim_problem(model, *, element: str = "tet4", cn: float = 2.0e7,
                     penetration_tolerance: float | None = None, x_supports: bool = True) -> Problem:
    """The NiftySim model as an itkbiomech :class:`Problem`.

    Parameters
    ----------
    model : NiftySimModel
        From :func:`itkbiomech.mesh.io.read_niftysim_model`.
    element : {"tet4", "tet4-anp", "tet10"}
        ``"tet4"``: NiftySim's own element (linear tetrahedron, standard
        displacement formulation: like for like). ``"tet4-anp"``: NiftySim's
        mesh with the locking-free average-nodal-pressure tetrahedron
        (NiftySim's T4ANP; same nodes, so no interpolation). ``"tet10"``: the same
        tetrahedra made quadratic with a constant element pressure (P2/P0,
        locking-free).
    cn : float
        Normal penalty of the plates, Pa/m.
    penetration_tolerance : float, optional
        Augmented-Lagrangian target for the largest penetration, m. None
        (default): plain penalty, the penetration is reported. With updates
        at every load step (0.1 mm) Newton stalled near half the plate
        travel where the contact patch edges release nodes that still carry
        multipliers; deferred to the last step, the updates did not converge.
    x_supports : bool
        Hold x at two chest-wall nodes (below) for the static solve; False
        gives NiftySim's constraints exactly (explicit dynamics, where
        nothing needs to stop the rigid motion along x).
    """
    mesh = model.mesh
    formulation = "standard"
    if element == "tet10":
        mesh = quadratic_tetrahedra(mesh)
        formulation = "mean_dilatation"
    elif element == "tet4-anp":
        formulation = "average_nodal_pressure"
    elif element != "tet4":
        raise InputError(f"element must be 'tet4', 'tet4-anp' or 'tet10', got {element!r}")
    mats = {i + 1: NeoHookean.from_niftysim(m.mu, m.kappa, density=model.density)
            for i, m in enumerate(model.materials)}
    cons = []
    for c in model.constraints:
        nodes = c.nodes
        if element == "tet10":
            nodes = mesh.node_sets[f"fixed_{'xyz'[c.dof]}"]
        cons.append(fixed(nodes, (c.dof,)))
    # NiftySim fixes the chest wall in z only. Statically, translation along x
    # and rotation about z are then held by nothing but the two frictionless
    # plates. Hold x at the two chest-wall nodes farthest apart in y; the
    # comparison removes the mean x offset and reports the force the two
    # supports carry. Known defect: they carry a couple (0.36 N against a
    # plate force of 2.9 N) that keeps the body from the rotation about z it
    # takes in NiftySim (these two nodes move +20.8 and -10.1 mm in x
    # there); a single x gauge, which carries no force, did not converge in
    # the first load step (the plates alone barely hold the rotation then).
    if x_supports:
        cons.append(fixed(_x_anchors(mesh, mesh.node_sets["fixed_z"]), "x"))
    return Problem(mesh, mats, cons, [Gravity(tuple(model.gravity))], formulation=formulation,
                   contacts=_plates(model, cn, penetration_tolerance))


def _plates(model, cn, penetration_tolerance):
    contacts = []
    for k, plate in enumerate(model.plates):
        rp = RigidPlate(tuple(plate.point), tuple(plate.normal), translation=tuple(plate.displacement))
        contacts.append(Contact(rp, Frictionless(cn=cn, onset=1e-5), slave=None, name=f"plate{k}",
                                augmented_tolerance=penetration_tolerance))
    return contacts


def _on_the_plates(problem, x):
    """``x`` (m) with the points behind a plate of ``problem`` at its final pose put on it.

    NiftySim's nodes end on the plates; points of another mesh interpolated
    or extrapolated from them can end behind one (hex8 at 3.3 mm: up to 1.5
    mm, 378 nodes), where the penalty's force (CN = 20 MPa/m) would throw
    Newton's first iterations far off.
    """
    x = np.array(x, dtype=float)
    for contact in problem.contacts:
        closest, _, gap, over = contact.master.project(x, 1.0)
        behind = (gap < 0) & over
        x[behind] = closest[behind]
    return x


def _x_anchors(mesh, base):
    """The two chest-wall nodes farthest apart in y (held in x; see :func:`niftysim_problem`)."""
    y = mesh.nodes[base, 1]
    return [int(base[np.argmin(y)]), int(base[np.argmax(y)])]


def niftysim_hex_problem(model, labels, grid, *, element_mm: float = 3.3, cn: float = 2.0e7,
                         penetration_tolerance: float | None = None, x_supports: bool = True) -> Problem:
    """The NiftySim set-up on a locking-free hexahedral mesh of the label image.

    Parameters
    ----------
    model : NiftySimModel
        Materials (label L takes the model's material L), gravity and plates.
    labels : ndarray of int (nz, ny, nx)
        The breast-CT label image (0 background, 1 adipose, 2
        fibroglandular, 3 skin); its first z slice lies on the chest wall.
    grid : ImageGrid
        The label image's grid (mm); identity direction.
    element_mm : float
        Element edge, mm. The labels are first sampled down to about a
        third of it (nearest voxel at the block centre), which keeps the
        surface snapping cheap.
    cn, penetration_tolerance, x_supports
        As in :func:`niftysim_problem`.

    Notes
    -----
    The chest wall is NiftySim's plane z = 0: the mesh's nodes on it are
    held in z (two of them in x, as in :func:`niftysim_problem`). The
    smoothed and snapped surface may stand up to a fraction of a voxel
    beyond the plates, which touch NiftySim's mesh at the start; such nodes
    are put on the plate planes.
    """
    lab = np.asarray(labels)
    if lab.ndim != 3 or not np.issubdtype(lab.dtype, np.integer):
        raise InputError(f"labels must be a 3-D integer array (nz, ny, nx), got {lab.dtype} {lab.shape}")
    if not np.allclose(grid.direction, np.eye(3)):
        raise InputError("the label image of the NiftySim breast must have identity direction")
    if not element_mm > 0:
        raise InputError(f"element_mm must be positive, got {element_mm!r}")
    h = np.asarray(grid.spacing, float)
    stride = max(1, int(round(element_mm / 3.0 / float(h.min()))))
    off = stride // 2
    coarse = np.ascontiguousarray(lab[off::stride, off::stride, off::stride])
    # the coarse voxel (0, 0, 0) covers the fine voxels 0 .. stride-1 of each
    # axis, so the coarse image starts where the fine one does
    origin = np.asarray(grid.origin, float) + (0.5 * (stride - 1)) * h
    cgrid = ImageGrid(coarse.shape[::-1], h * stride, origin, np.eye(3))
    wall_z = float(origin[2] - 0.5 * h[2] * stride)
    if abs(wall_z - 0.0) > 0.5 * float(h[2]):
        raise InputError(f"the label image should start at the chest wall z = 0 mm, its first slice "
                         f"starts at z = {wall_z:.3g} mm")
    mesh = model_mesh(coarse, cgrid, element_mm,
                      ChestWall(condition="fixed", point_mm=(0.0, 0.0, wall_z), normal=(0.0, 0.0, 1.0)))
    tissue = set(int(v) for v in mesh.tissue_labels)
    if not tissue <= set(range(1, len(model.materials) + 1)):
        raise InputError(f"labels {sorted(tissue)} of the image have no NiftySim material "
                         f"(the model has {len(model.materials)})")
    # nodes beyond the plate planes go onto them
    nodes = mesh.nodes.copy()
    for plate in model.plates:
        n = np.asarray(plate.normal, float)
        d = (nodes - np.asarray(plate.point, float)) @ n
        nodes -= np.minimum(d, 0.0)[:, None] * n[None, :]
    mesh = mesh.with_nodes(nodes)
    mesh.check_elements(what="hexahedral mesh of the NiftySim breast")
    base = np.flatnonzero(np.abs(mesh.nodes[:, 2] - wall_z * MM) < 1e-9)
    if base.size < 3:
        raise InputError("the hexahedral mesh has no nodes on the chest wall z = 0")
    mats = {L: NeoHookean.from_niftysim(model.materials[L - 1].mu, model.materials[L - 1].kappa,
                                        density=model.density) for L in sorted(tissue)}
    cons = [fixed(base, "z")] + ([fixed(_x_anchors(mesh, base), "x")] if x_supports else [])
    return Problem(mesh, mats, cons, [Gravity(tuple(model.gravity))], formulation="mean_dilatation",
                   contacts=_plates(model, cn, penetration_tolerance))


def anchors_of(problem) -> np.ndarray:
    """The nodes held in x (the two chest-wall supports of :func:`niftysim_problem`); empty if none."""
    if len(problem.constraints) < 2:
        return np.zeros(0, dtype=np.int64)
    return np.asarray(problem.constraints[-1].nodes)


def niftysim_roundoff_springs(model, problem, masses=None):
    """The springs that NiftySim's float32 update coefficients add, as a :class:`NodalSpring`.

    With ``A, B, C`` evaluated in single precision as NiftySim does
    (:func:`itkbiomech.mechanics.explicit.update_coefficients`), a state at
    rest satisfies ``u = A f + (B + C) u``, i.e. ``f_ext - f_int = -eps u / A``
    with ``eps = B + C - 1``: each node carries a spring of stiffness
    ``-eps / A`` (N/m) to its reference position. ``problem`` supplies the
    lumped masses (its mesh, densities) unless ``masses`` (kg per node)
    are given; ``model`` the time step and damping.
    Returns ``(NodalSpring, eps)``.
    """
    M = masses
    if M is None:
        c1, kappa, rho = problem.gauss_point_properties()
        M = Assembler(problem.mesh, c1, kappa).lumped_mass(rho)
    A, B, C = update_coefficients(M, model.time_step, model.damping, "float32")
    eps = B + C - 1.0
    return NodalSpring(np.arange(problem.mesh.n_nodes), -eps / A), eps




def _niftysim_displacement_at(model, u_ref, points):
    """NiftySim's displacement (m) interpolated at reference points (m).

    Linear interpolation in NiftySim's tetrahedra. Points outside its mesh
    (the hex surface stands off the tet surface by a fraction of a voxel)
    are extrapolated linearly from one tetrahedron at the nearest NiftySim
    node: the one in which the point's smallest barycentric coordinate is
    largest (taking the nearest node's displacement instead left 73 hex8
    elements inverted in NiftySim's state). Returns the displacements and
    the number of points outside.
    """
    mesh = model.mesh
    loc = PointLocator(mesh, tol=1e-6)
    elem, xi = loc.locate(points)
    u = loc.interpolate(u_ref, elem, xi)
    out = np.flatnonzero(elem < 0)
    if out.size:
        _, near = cKDTree(mesh.nodes).query(points[out])
        tets = mesh.elements[:, :4]
        # the tetrahedra around each node (CSR)
        order = np.argsort(tets.ravel(), kind="stable")
        ptr = np.searchsorted(tets.ravel()[order], np.arange(mesh.n_nodes + 1))
        for i, n in zip(out, near):
            cand = order[ptr[n]:ptr[n + 1]] // 4
            xe = mesh.nodes[tets[cand]]                           # (c, 4, 3)
            J = np.transpose(xe[:, 1:] - xe[:, :1], (0, 2, 1))    # (c, 3, 3)
            lam = np.linalg.solve(J, (points[i] - xe[:, 0])[..., None])[..., 0]
            bary = np.column_stack([1.0 - lam.sum(axis=1), lam])
            best = int(np.argmax(bary.min(axis=1)))
            u[i] = bary[best] @ u_ref[tets[cand[best]]]
    return u, int(out.size)


def equilibrium_check(problem, positions, plates=(), *, block: float = 0.04) -> dict:
    """How far a configuration is from static equilibrium under a problem's loads.

    The internal forces of ``problem`` (its element formulation and
    materials) at ``positions`` are compared with its loads at full value.
    Only interior nodes count (no contact, support or surface load acts on
    them), so the supports need not be known. A static solution gives zero;
    a body in motion is out of balance by its inertia, m a.

    Parameters
    ----------
    problem : Problem
        With its loads (gravity, nodal forces) at load factor 1.
    positions : ndarray (n_nodes, 3)
        The configuration to check, m.
    plates : sequence of (point, normal)
        Rigid planes at their final pose (m; normal into the body): the force
        each carries is read off the imbalance of the nodes lying on it
        (within 0.1 um).
    block : float
        Edge of the cubes (m) over which imbalances are summed for the
        region-scale measure.

    Returns
    -------
    dict
        ``residual_to_load_median``: median over interior nodes of
        |f_int - f_ext| / |f_ext|; ``residual_to_load_block``: the same for
        the sums over ``block``-sized cubes of interior nodes (the
        imbalance of whole regions, not element-scale noise);
        ``acceleration_median_m_s2``: median |f_int - f_ext| / m over
        interior nodes; ``plate_forces_N``; ``load_N``: |sum f_ext|.
    """
    mesh = problem.mesh
    x = np.asarray(positions, dtype=float)
    if x.shape != mesh.nodes.shape or not np.all(np.isfinite(x)):
        raise InputError(f"positions must be a finite array of shape {mesh.nodes.shape}, got {x.shape}")
    c1, kappa, rho = problem.gauss_point_properties()
    asm = Assembler(mesh, c1, kappa, formulation=problem.formulation,
                    nodal_weight=problem.nodal_pressure_weight)
    f = problem.external_force_history(asm, rho).at(1.0).reshape(-1, 3)
    r = asm.assemble(x.ravel(), tangent=False)[0].reshape(-1, 3) - f
    dofs, k = problem.nodal_springs()            # springs act as internal forces
    r.reshape(-1)[dofs] += k * (x.reshape(-1)[dofs] - mesh.nodes.reshape(-1)[dofs])
    inner = np.ones(mesh.n_nodes, dtype=bool)
    inner[np.unique(mesh.boundary_faces())] = False
    loaded = inner & (np.linalg.norm(f, axis=1) > 0)
    if not loaded.any():
        raise InputError("equilibrium_check needs a body load (gravity) on interior nodes")
    ratio = np.linalg.norm(r[loaded], axis=1) / np.linalg.norm(f[loaded], axis=1)
    _, cube = np.unique(np.floor(x[loaded] / block).astype(np.int64), axis=0, return_inverse=True)
    cube = cube.ravel()
    R = np.zeros((cube.max() + 1, 3))
    G = np.zeros_like(R)
    np.add.at(R, cube, r[loaded])
    np.add.at(G, cube, f[loaded])
    forces = []
    for point, normal in plates:
        n = np.asarray(normal, dtype=float) / np.linalg.norm(normal)
        on = np.abs((x - np.asarray(point, dtype=float)) @ n) < 1e-7
        forces.append(float(np.sum(r[on] @ n)))
    m = asm.lumped_mass(rho)
    return {"residual_to_load_median": float(np.median(ratio)),
            "residual_to_load_block": float(np.median(np.linalg.norm(R, axis=1) / np.linalg.norm(G, axis=1))),
            "block_m": float(block),
            "acceleration_median_m_s2": float(np.median(np.linalg.norm(r[loaded], axis=1) / m[loaded])),
            "plate_forces_N": forces, "load_N": float(np.linalg.norm(f.sum(axis=0)))}


def niftysim_state_check(model, u_ref) -> dict:
    """How far NiftySim's final state is from a static equilibrium of its own model.

    :func:`equilibrium_check` with the like-for-like model (linear
    tetrahedra, NiftySim's neo-Hookean, gravity) at NiftySim's nodal
    positions, and its plates at their final pose; plus the resolution of
    NiftySim's single-precision time stepping there:
    ``float32_acceleration_resolution_median_m_s2`` (median over nodes of
    half the float32 spacing of the displacement in mm, over dt^2: a smaller
    acceleration is rounded away in a step) and
    ``nodes_below_float32_gravity_resolution`` (the fraction of nodes at
    which the gravity acceleration alone is below it); and under
    ``with_roundoff_springs`` the same balance with the springs of NiftySim's
    float32 update coefficients (:func:`niftysim_roundoff_springs`) added,
    with their median size relative to the weight
    (``spring_force_to_load_median``).
    """
    prob = niftysim_problem(model, x_supports=False)
    plates = [c.master.pose(1.0)[:2] for c in prob.contacts]
    out = equilibrium_check(prob, prob.mesh.nodes + u_ref, plates)
    # NiftySim keeps displacements in float32 (mm). A central-difference step
    # adds a dt^2 to u; an acceleration below half the float32 spacing of u
    # over dt^2 is rounded away and never moves the node.
    spacing_mm = np.spacing(np.abs(u_ref * M_TO_MM).astype(np.float32)).max(axis=1).astype(float)
    a_min = spacing_mm * MM / (2.0 * model.time_step ** 2)
    g = float(np.linalg.norm(model.gravity))
    out["float32_acceleration_resolution_median_m_s2"] = float(np.median(a_min))
    out["nodes_below_float32_gravity_resolution"] = float(np.mean(a_min > g))

    c1, kappa, rho = prob.gauss_point_properties()
    asm = Assembler(prob.mesh, c1, kappa)      # one assembler for the masses and the weights
    springs, eps = niftysim_roundoff_springs(model, prob, masses=asm.lumped_mass(rho))
    sp_check = equilibrium_check(prob.with_loads(springs), prob.mesh.nodes + u_ref, plates)
    weight = np.linalg.norm(prob.external_force_history(asm, rho).at(1.0).reshape(-1, 3), axis=1)
    fs = np.abs(springs.stiffness) * np.linalg.norm(u_ref, axis=1)
    sp_check["spring_force_to_load_median"] = float(np.median(fs[weight > 0] / weight[weight > 0]))
    sp_check["eps_mean"] = float(eps.mean())
    sp_check["eps_negative_fraction"] = float(np.mean(eps < 0))
    out["with_roundoff_springs"] = sp_check
    return out



def _distances(x, x_n, offset_x=True):
    """RMS, 95th percentile, max and mean of |x - x_n| (mm), after the mean x offset if asked."""
    offset = float(np.mean(x[:, 0] - x_n[:, 0])) if offset_x else 0.0
    raw = np.linalg.norm(x - x_n, axis=1) * M_TO_MM
    err = np.linalg.norm(x - np.array([offset, 0.0, 0.0]) - x_n, axis=1) * M_TO_MM
    return {"rms_mm": float(np.sqrt(np.mean(err ** 2))), "p95_mm": float(np.percentile(err, 95)),
                 "max_mm": float(err.max()), "mean_mm": float(err.mean()), "x_offset_mm": offset * M_TO_MM,
                 "rms_without_offset_removal_mm": float(np.sqrt(np.mean(raw ** 2))), "compared_nodes": int(len(err))}


def run_niftysim_comparison(data_dir=None, *, elements=("tet4", "tet4-anp"), analyses=("static", "explicit"),
                            coefficients=COEFFICIENTS, n_steps: int = 20, hex_element_mm: float = 3.3,
                            start: str = "rest", progress=None, solve_progress: bool = False,
                            mesh_dir=None) -> dict:
    """Solve the NiftySim model and compare with NiftySim's result.

    Parameters
    ----------
    data_dir : path, optional
        The ``breast_ct_compression`` folder (default :func:`~itkbiomech.studies.data.breast_ct_data_dir`).
    elements : sequence of {"tet4", "tet4-anp", "hex8", "tet10"}
        The static runs (see the module docstring).
    analyses : sequence of {"static", "explicit"}
        ``"static"``: Newton's method on each element of ``elements``;
        ``"explicit"``: NiftySim's own scheme (central differences, its time
        step, damping and load curves, kinematic plate contact) on its mesh
        and element, by :func:`itkbiomech.mechanics.explicit.solve_explicit`.
    coefficients : sequence of {"exact", "float32"}
        ``"exact"``: the stated model. ``"float32"``: with the springs of
        NiftySim's single-precision update coefficients (module docstring):
        a static run per element (on the hex8 mesh, the springs NiftySim's
        scheme would put on its nodes) and, with "explicit", an explicit
        run on NiftySim's mesh.
    n_steps : int
        Initial number of load steps of the static runs (the solver adapts them).
    hex_element_mm : float
        Element edge of the hex8 mesh, mm.
    start : {"rest", "niftysim"}
        Where the static runs start. ``"rest"`` (default): the unloaded
        mesh, loads and plates ramped over the load steps (the full
        comparison). ``"niftysim"``: NiftySim's final state (interpolated at
        the nodes of another mesh), full load in one step: Newton finds the
        equilibrium of the model nearest NiftySim's state (tet4, float32:
        8 Newton iterations and 20 s, against 113 and 317 s from rest, RMS
        0.53 mm to NiftySim either way). Nodes that end behind a plate are
        put on it. Constrained DOFs keep their initial displacement (the x
        supports of an exact run stay where NiftySim put them). The exact
        tet4 run and the hex8 runs did not converge from there (docs/niftysim.md).
        Static runs only.
    progress : callable(str), optional
        Receives a line per stage.
    solve_progress : bool
        Show the solver's progress bar.
    mesh_dir : path, optional
        Write ``niftysim_<element>[_explicit].vtu`` there per run (reference
        mesh, mm, with point data ``displacement_mm``,
        ``niftysim_displacement_mm`` and ``difference_mm``).

    Returns
    -------
    dict
        ``{"runs": [{"element", "analysis", "coefficients", "status", "rms_mm", "p95_mm",
        "max_mm", "thickness_mm", "max_penetration_mm", "wall_s",
        "newton_iterations", ...}], "niftysim": {..., "state_check": {...}}}``.
        Distances in mm; exact static runs after removing the mean x offset
        (``x_offset_mm``: the static problem holds x at two support nodes
        only), the other runs as they are. Thickness is the extent along the
        plate normal (y). A run that fails has ``status = "failed"`` and
        ``error``; the others are still made.
    """
    bad = [e for e in elements if e not in ELEMENTS]
    if bad or (not elements and "static" in analyses):
        raise InputError(f"elements must be a non-empty selection of {ELEMENTS}, got {list(elements)}")
    bad = [a for a in analyses if a not in ANALYSES]
    if bad or not analyses:
        raise InputError(f"analyses must be a non-empty selection of {ANALYSES}, got {list(analyses)}")
    bad = [c for c in coefficients if c not in COEFFICIENTS]
    if bad or not coefficients:
        raise InputError(f"coefficients must be a non-empty selection of {COEFFICIENTS}, got "
                         f"{list(coefficients)}")
    if start not in STARTS:
        raise InputError(f"start must be one of {STARTS}, got {start!r}")
    if start == "niftysim" and "explicit" in analyses:
        raise InputError("start='niftysim' applies to static runs only: the explicit run integrates "
                         "NiftySim's load history from rest (analyses=('static',))")
    d = Path(data_dir) if data_dir is not None else breast_ct_data_dir()
    need = [MODEL_FILE, RESULT_FILE] + ([LABEL_FILE] if "hex8" in elements and "static" in analyses else [])
    missing = [f for f in need if not (d / f).is_file()]
    if missing:
        raise InputError(f"NiftySim data not found: {', '.join(missing)} missing in {d}")
    say = progress or (lambda msg: None)
    model = read_niftysim_model(d / MODEL_FILE)
    ref = meshio.read(d / RESULT_FILE)
    u_ref = np.asarray(ref.point_data["displacements"], dtype=float) * MM     # mm -> m
    if u_ref.shape != model.mesh.nodes.shape:
        raise InputError(f"{d / RESULT_FILE}: {u_ref.shape[0]} displacements for the model's "
                         f"{model.mesh.n_nodes} nodes")
    x_ref = model.mesh.nodes + u_ref
    check = niftysim_state_check(model, u_ref)
    say(f"NiftySim's final state: interior nodes out of balance by {check['residual_to_load_median']:.0f}x "
        f"their weight (median; 40 mm cubes {check['residual_to_load_block']:.1f}x), plates carrying "
        + ", ".join(f"{f:.1f}" for f in check["plate_forces_N"]) + f" N against a weight of "
        f"{check['load_N']:.2f} N")
    out = {"niftysim": {"mean_displacement_mm": float(np.linalg.norm(u_ref, axis=1).mean() * M_TO_MM),
                        "max_displacement_mm": float(np.linalg.norm(u_ref, axis=1).max() * M_TO_MM),
                        "thickness_mm": float(np.ptp(x_ref[:, 1]) * M_TO_MM),
                        "nodes": int(model.mesh.n_nodes), "elements": int(model.mesh.n_elements),
                        "time_step_s": model.time_step, "total_time_s": model.total_time,
                        "mass_damping_per_s": model.damping, "state_check": check},
           "runs": []}
    plan = []
    if "static" in analyses:
        plan += [(e, "static", "exact") for e in elements if "exact" in coefficients]
        plan += [(e, "static", "float32") for e in elements if "float32" in coefficients]
    if "explicit" in analyses:
        plan += [("tet4", "explicit", c) for c in COEFFICIENTS if c in coefficients]
    for element, analysis, coef in plan:
        try:
            if analysis == "static":
                run, x, x_n, mesh = _static_run(model, d, element, u_ref, x_ref, n_steps, hex_element_mm,
                                                say, solve_progress, coef, start)
            else:
                run, x, x_n, mesh = _explicit_run(model, x_ref, say, solve_progress, coef)
        except SolverError as err:
            say(f"{element} {analysis} ({coef}): failed: {err}")
            out["runs"].append({"element": element, "analysis": analysis, "coefficients": coef,
                                "status": "failed", "error": str(err)})
            continue
        run["niftysim_thickness_mm"] = out["niftysim"]["thickness_mm"]
        if mesh_dir is not None:
            Path(mesh_dir).mkdir(parents=True, exist_ok=True)
            n = len(x)
            name = (f"niftysim_{element}" + ("_explicit" if analysis == "explicit" else "")
                    + ("_float32" if coef == "float32" else "") + ".vtu")
            write_mesh(Path(mesh_dir) / name, mesh,
                       point_data={"displacement_mm": (x - mesh.nodes[:n]) * M_TO_MM,
                                   "niftysim_displacement_mm": (x_n - mesh.nodes[:n]) * M_TO_MM,
                                   "difference_mm": (x - x_n) * M_TO_MM})
        say(f"{element} {analysis} ({coef}): RMS {run['rms_mm']:.2f} mm, 95th percentile {run['p95_mm']:.2f} mm, max "
            f"{run['max_mm']:.2f} mm from NiftySim; thickness {run['thickness_mm']:.1f} mm (NiftySim "
            f"{run['niftysim_thickness_mm']:.1f}); {run['wall_s']:.0f} s")
        out["runs"].append(run)
    return out


def _static_run(model, d, element, u_ref, x_ref, n_steps, hex_element_mm, say, solve_progress,
                coefficients="exact", start="rest"):
    t_build = time.perf_counter()
    if element == "hex8":
        say(f"hex8: meshing {LABEL_FILE} at {hex_element_mm:g} mm ...")
        labels, grid = read_image_array(d / LABEL_FILE)
        prob = niftysim_hex_problem(model, labels, grid, element_mm=hex_element_mm,
                                    x_supports=coefficients == "exact")
        del labels
        if coefficients == "float32":
            # the springs NiftySim's scheme would put on this mesh's nodes
            prob = prob.with_loads(niftysim_roundoff_springs(model, prob)[0])
    elif coefficients == "float32":
        # NiftySim's round-off springs hold the rigid motions: no x supports
        prob = niftysim_problem(model, element=element, x_supports=False)
        springs, _ = niftysim_roundoff_springs(model, prob)
        prob = prob.with_loads(springs)
    else:
        prob = niftysim_problem(model, element=element)
    outside = 0
    u_n = u_ref
    if element == "hex8" or (element == "tet10" and start == "niftysim"):
        # hex8 nodes (and the tet10 edge nodes) lie between NiftySim's nodes
        u_n, outside = _niftysim_displacement_at(model, u_ref, prob.mesh.nodes)
    build_s = time.perf_counter() - t_build
    initial = None
    if start == "niftysim":
        # full load in one step from NiftySim's state: its nearest equilibrium
        initial, n_steps = _on_the_plates(prob, prob.mesh.nodes + u_n), 1
    say(f"{element}: {prob.mesh.n_elements} elements, {3 * prob.mesh.n_nodes} DOF; solving "
        f"the plate compression statically from {'NiftySim' if initial is not None else 'rest'} ...")
    t0 = time.perf_counter()
    if prob.formulation == "average_nodal_pressure":
        # through the standard element's equilibrium (its one-ring tangent is
        # 5x cheaper to factorise), then the nodal share of the volumetric
        # energy raised to 1 at the full load
        sol = solve_by_nodal_pressure_continuation(prob, n_steps=n_steps, settings=SETTINGS,
                                                   initial_positions=initial, progress=say,
                                                   linear_solver=linear_solver_name())
    else:
        sol = solve(prob, n_steps=n_steps, settings=SETTINGS, progress=solve_progress,
                    initial_positions=initial, linear_solver=linear_solver_name())
    wall = time.perf_counter() - t0
    if element == "hex8":
        x_n = prob.mesh.nodes + u_n
        x = sol.positions
        mesh = prob.mesh
    else:
        x_n = x_ref
        x = sol.positions[: model.mesh.n_nodes]      # the corner nodes are NiftySim's nodes
        mesh = model.mesh
    dist = _distances(x, x_n, offset_x=coefficients == "exact")
    pen = max(max(0.0, -float(c["gap"].min())) for c in sol.contact.values())
    forces = [float(np.sum(c["normal_force"])) for c in sol.contact.values()]
    anchors = anchors_of(prob)
    return {"element": element, "analysis": "static", "coefficients": coefficients, "start": start,
            "status": "converged",
            **dist,
            "thickness_mm": float(np.ptp(sol.positions[:, 1]) * M_TO_MM),
            "max_penetration_mm": pen * M_TO_MM, "wall_s": wall, "build_s": build_s,
            "newton_iterations": int(sum(s.iterations for s in sol.steps if s.converged)),
            "load_steps": int(sum(s.converged for s in sol.steps)),
            "failed_steps": int(sum(not s.converged for s in sol.steps)),
            "contact_search_s": float(sol.contact_seconds), "dofs": 3 * prob.mesh.n_nodes,
            "nodes_outside_niftysim_mesh": outside,
            "x_anchor_reaction_N": (float(np.abs(sol.reaction_forces[anchors, 0]).max()) if anchors.size
                                    else 0.0),
            # each plate's own normal force (the plates share their slave
            # nodes: the total contact force summed over them is the net)
            "plate_forces_N": forces, "plate_force_N": max(forces)}, x, x_n, mesh


def _explicit_run(model, x_ref, say, solve_progress, coefficients="exact"):
    """NiftySim's scheme on its mesh: central differences from rest to TotalTime."""
    prob = niftysim_problem(model, x_supports=False)
    shape = {"RAMP": "ramp", "POLY345": "smooth", "STEP": "step"}.get(model.gravity_load_shape.upper())
    if shape is None:
        raise InputError(f"gravity LoadShape {model.gravity_load_shape!r} is not supported "
                         f"(RAMP, POLY345 or STEP)")
    # NiftySim moves its plates by the POLY345 amplitude of the time ratio
    st = ExplicitSettings(time_step=model.time_step, total_time=model.total_time,
                          mass_damping=model.damping, load_curve=shape, plate_curve="smooth",
                          history_every=max(1, int(round(0.01 / model.time_step))),
                          coefficients=coefficients)
    say(f"tet4 explicit ({coefficients} coefficients): {st.n_steps} central-difference steps of "
        f"{st.time_step:g} s (mass damping {st.mass_damping:g} 1/s) ...")
    sol = solve_explicit(prob, st, progress=solve_progress)
    x = sol.positions
    dist = _distances(x, x_ref, offset_x=False)
    # kinematic plates: the largest gap below zero (0 up to round-off)
    pen = max(max(0.0, -float(c.master.project(x, 1.0)[2].min())) for c in prob.contacts)
    ke = sol.history["kinetic_energy"]
    return {"element": "tet4", "analysis": "explicit", "coefficients": coefficients, "start": "rest",
            "status": "converged",
            **dist,
            "thickness_mm": float(np.ptp(x[:, 1]) * M_TO_MM),
            "max_penetration_mm": pen * M_TO_MM,
            "wall_s": sol.wall_s, "newton_iterations": 0, "time_steps": sol.steps,
            "time_step_s": sol.time_step, "critical_time_step_s": sol.critical_time_step,
            "kinetic_energy_end_J": float(ke[-1]), "kinetic_energy_max_J": float(ke.max()),
            "plate_forces_N": [float(f) for f in sol.plate_forces], "dofs": 3 * prob.mesh.n_nodes,
            "nodes_outside_niftysim_mesh": 0}, x, x_ref, model.mesh


def format_niftysim_validation(out) -> str:
    """The runs of ``validate niftysim`` as a table (distances to NiftySim's nodal positions)."""
    ns = out["niftysim"]
    ck = ns["state_check"]
    lines = [f"NiftySim: {ns['nodes']} nodes, mean displacement {ns['mean_displacement_mm']:.1f} mm, "
             f"max {ns['max_displacement_mm']:.1f} mm, thickness {ns['thickness_mm']:.1f} mm",
             f"NiftySim's final state under its own model: interior nodes out of balance by "
             f"{ck['residual_to_load_median']:.0f}x their weight (median), 40 mm regions by "
             f"{ck['residual_to_load_block']:.1f}x; plates carry "
             + " and ".join(f"{f:.1f}" for f in ck["plate_forces_N"]) + f" N, the weight is {ck['load_N']:.2f} N"]
    sc = ck.get("with_roundoff_springs")
    if sc:
        lines.append(f"with the springs of NiftySim's float32 update coefficients "
                     f"({sc['spring_force_to_load_median']:.1f}x the weight, median): 40 mm regions out of "
                     f"balance by {sc['residual_to_load_block']:.1f}x")
    lines.append(f"{'element':8s} {'analysis':8s} {'coef':7s} {'from':8s} {'DOF':>7s} {'RMS mm':>7s} {'p95 mm':>7s} {'max mm':>7s} "
                 f"{'thick mm':>8s} {'pen mm':>7s} {'wall s':>7s} {'Newton':>6s} {'plates N':>12s}")
    for r in out["runs"]:
        coef = r.get("coefficients", "exact")
        if r.get("status") == "failed":
            lines.append(f"{r['element']:8s} {r['analysis']:8s} {coef:7s} {r.get('start', 'rest'):8s} "
                         f"failed: {r['error']}")
            continue
        plates = "/".join(f"{f:.1f}" for f in r.get("plate_forces_N", []))
        lines.append(f"{r['element']:8s} {r['analysis']:8s} {coef:7s} {r.get('start', 'rest'):8s} "
                     f"{r['dofs']:7d} {r['rms_mm']:7.2f} "
                     f"{r['p95_mm']:7.2f} "
                     f"{r['max_mm']:7.2f} {r['thickness_mm']:8.1f} {r['max_penetration_mm']:7.3f} "
                     f"{r['wall_s']:7.0f} {r['newton_iterations']:6d} {plates:>12s}")
    return "\n".join(lines)
