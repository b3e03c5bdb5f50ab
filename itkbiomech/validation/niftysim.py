"""Cross-solver check: NiftySim's plate compression of a real breast, solved statically.

The model in ``shared/data/breast_ct_compression`` (a prone breast-CT
phantom, 95,865 linear tetrahedra, three neo-Hookean tissues with NiftySim's
(mu, kappa), 1,171 chest-wall nodes fixed in z, gravity 4.905 m/s^2 along +y,
two frictionless rigid plates moving 15 mm and 46.6 mm towards each other)
was solved by NiftySim with explicit dynamics. Here the same mesh, materials,
constraints, gravity and plate travel are solved as a static problem by
Newton's method and the nodal positions are compared with NiftySim's.

Status (2026-12-13): work in progress, not yet a verification. The problem
is built and the first load steps converge quadratically, but the static
solve of the full plate travel is too slow on 2 cores (about 9 % of the
travel in 8 minutes: each step needs many Newton iterations as new nodes
come into contact with the moving plates). No CLI command or test uses it
yet; see the closing note of the contact issue for what was learned.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from ..mechanics import NeoHookean, NewtonSettings, Problem, fixed, solve
from ..mechanics.contact import Contact, Frictionless, RigidPlate
from ..mechanics.problem import Gravity
from ..errors import InputError
from ..mesh.generators import quadratic_tetrahedra

MODEL_FILE = "volmesh3-model.xml"
RESULT_FILE = "volmesh3_niftysim.vtk"


def default_data_dir() -> Path:
    """``$ITKBIOMECH_SHARED_DATA/breast_ct_compression`` or ``../shared/data/...`` beside the checkout."""
    env = os.environ.get("ITKBIOMECH_SHARED_DATA")
    base = Path(env) if env else Path(__file__).resolve().parents[3] / "shared" / "data"
    return base / "breast_ct_compression"


def niftysim_problem(model, *, element: str = "tet4", cn: float = 2.0e7,
                     penetration_tolerance: float = 1e-4) -> Problem:
    """The NiftySim model as an itkbiomech :class:`Problem`.

    Parameters
    ----------
    model : NiftySimModel
        From :func:`itkbiomech.mesh.io.read_niftysim_model`.
    element : {"tet4", "tet10"}
        ``"tet4"``: NiftySim's own element (linear tetrahedron, standard
        displacement formulation: like for like). ``"tet10"``: the same
        tetrahedra made quadratic with a constant element pressure (P2/P0,
        locking-free).
    cn : float
        Normal penalty of the plates, Pa/m.
    penetration_tolerance : float
        Augmented-Lagrangian target for the largest penetration, m.
    """
    mesh = model.mesh
    formulation = "standard"
    if element == "tet10":
        mesh = quadratic_tetrahedra(mesh)
        formulation = "mean_dilatation"
    elif element != "tet4":
        raise InputError(f"element must be 'tet4' or 'tet10', got {element!r}")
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
    # plates (NiftySim's damped dynamics does not care). Hold x at the two
    # chest-wall nodes farthest apart in y; no load acts along x, and the
    # comparison reports the reaction these two supports carry.
    base = mesh.node_sets["fixed_z"]
    y = mesh.nodes[base, 1]
    anchors = [int(base[np.argmin(y)]), int(base[np.argmax(y)])]
    cons.append(fixed(anchors, "x"))
    contacts = []
    for k, plate in enumerate(model.plates):
        rp = RigidPlate(tuple(plate.point), tuple(plate.normal), translation=tuple(plate.displacement))
        contacts.append(Contact(rp, Frictionless(cn=cn, onset=1e-5), slave=None, name=f"plate{k}",
                                augmented_tolerance=penetration_tolerance))
    return Problem(mesh, mats, cons, [Gravity(tuple(model.gravity))], formulation=formulation,
                   contacts=contacts)


def anchors_of(problem) -> np.ndarray:
    """The nodes held in x only (the two chest-wall anchors of :func:`niftysim_problem`)."""
    return np.asarray(problem.constraints[-1].nodes)


def run_niftysim_comparison(data_dir=None, *, elements=("tet4",), n_steps: int = 20,
                            progress=None) -> dict:
    """Solve the NiftySim model statically and compare with NiftySim's result.

    Returns
    -------
    dict
        ``{"runs": [{"element", "rms_mm", "p95_mm", "max_mm", "thickness_mm",
        "niftysim_thickness_mm", "max_penetration_mm", "wall_s",
        "newton_iterations", "load_steps", "dofs"}], "niftysim": {...}}``.
    """
    import meshio

    from ..mesh.io import read_niftysim_model

    d = Path(data_dir) if data_dir is not None else default_data_dir()
    if not (d / MODEL_FILE).exists() or not (d / RESULT_FILE).exists():
        raise InputError(f"NiftySim data not found: expected {MODEL_FILE} and {RESULT_FILE} in {d}")
    model = read_niftysim_model(d / MODEL_FILE)
    ref = meshio.read(d / RESULT_FILE)
    u_ref = np.asarray(ref.point_data["displacements"], dtype=float) * 1e-3     # mm -> m
    x_ref = model.mesh.nodes + u_ref
    out = {"niftysim": {"mean_displacement_mm": float(np.linalg.norm(u_ref, axis=1).mean() * 1e3),
                        "max_displacement_mm": float(np.linalg.norm(u_ref, axis=1).max() * 1e3),
                        "thickness_mm": float(np.ptp(x_ref[:, 1]) * 1e3)},
           "runs": []}
    for element in elements:
        if progress:
            progress(f"NiftySim model, {element}: solving ...")
        prob = niftysim_problem(model, element=element)
        t0 = time.perf_counter()
        sol = solve(prob, n_steps=n_steps, settings=NewtonSettings(max_iterations=30),
                    progress=progress is not None)
        wall = time.perf_counter() - t0
        x = sol.positions[: model.mesh.n_nodes]          # corner nodes are the NiftySim nodes
        err = np.linalg.norm(x - x_ref, axis=1) * 1e3
        pen = max(max(0.0, -float(c["gap"].min())) for c in sol.contact.values())
        out["runs"].append({
            "element": element,
            "rms_mm": float(np.sqrt(np.mean(err ** 2))),
            "p95_mm": float(np.percentile(err, 95)),
            "max_mm": float(err.max()),
            "thickness_mm": float(np.ptp(sol.positions[:, 1]) * 1e3),
            "niftysim_thickness_mm": out["niftysim"]["thickness_mm"],
            "max_penetration_mm": pen * 1e3,
            "wall_s": wall,
            "newton_iterations": int(sum(s.iterations for s in sol.steps if s.converged)),
            "load_steps": int(sum(s.converged for s in sol.steps)),
            "failed_steps": int(sum(not s.converged for s in sol.steps)),
            "dofs": 3 * prob.mesh.n_nodes,
            "x_anchor_reaction_N": float(np.abs(sol.reaction_forces[anchors_of(prob), 0]).max()),
            "plate_force_N": float(max(abs(np.sum(sol.contact_forces[c["nodes"], 1])) for c in sol.contact.values())),
        })
    return out
