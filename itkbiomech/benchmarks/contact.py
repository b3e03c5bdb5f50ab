"""Contact benchmark: plate and surface compression, the compression phantom, NiftySim's breast, explicit dynamics.

The CLI ``itkbiomech bench contact [--case NAME]`` calls
:func:`run_contact_benchmark`, which returns a JSON-able dict; each case runs
its baseline in the same process (a rigid plate against the same plane as a
triangulated surface, the solver defaults against the validation settings,
double against single-precision factors, the gathering against the
scattering explicit kernel).
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from ..errors import InputError
from ..mechanics import Gravity, NeoHookean, NewtonSettings, Problem, fixed, solve
from ..mechanics.contact import Contact, Frictionless, RigidPlate
from ..mechanics.explicit import ExplicitSettings, critical_time_step, solve_explicit
from ..mechanics.surface import RigidSurface
from ..mesh.generators import box_mesh, hemisphere_mesh, tetrahedralize
from ..mesh.io import read_niftysim_model
from ..model import baseline_spec, build_problem, flat_planes, model_mesh, solver_settings
from ..studies.data import breast_ct_data_dir
from ..studies.phantoms import PhantomSpec, recorded_setup
from ..units import M_TO_MM
from ..validation import niftysim as nsim
from .common import machine_info, median, peak_memory_mb

__all__ = ["CONTACT_CASES", "NIFTYSIM_ROWS", "run_contact_benchmark", "format_contact_benchmark",
           "benchmark_plate_compression", "benchmark_phantom_compression", "benchmark_niftysim",
           "benchmark_explicit"]

# ----------------------------------------------------------------------------- contact
def _plate_as_surface(z, normal_z, half, translation):
    """A square plate as two triangles (a RigidSurface), for the search-overhead comparison."""
    v = np.array([[-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]])
    t = np.array([[0, 1, 2], [0, 2, 3]]) if normal_z > 0 else np.array([[0, 2, 1], [0, 3, 2]])
    return RigidSurface(v, t, translation=translation)


#: The Newton iteration before the mixed-pressure tangent and the step control
#: (issue 28): the geometric pressure in the tangent, increments grown by 1.5
#: only after at most 4 iterations, each step started from the last converged state,
#: increments down to 1e-6 of the load.
PREVIOUS_NEWTON = dict(mixed_pressure=False, optimal_iterations=None, extrapolate=False, min_increment=1e-6)


def benchmark_plate_compression(n: int, *, master: str = "plate", previous: bool = False,
                                progress=print) -> dict:
    """50 % compression of a quarter hemisphere (R = 50 mm) between frictionless plates.

    ``previous``: with the Newton iteration of :data:`PREVIOUS_NEWTON` (the baseline).
    """
    R = 0.05
    travel = 0.5 * R
    mesh = hemisphere_mesh(R, n, dome="up", quadrant=True)
    # CN = 100 MPa/m keeps the penetration below 1 % of the travel without
    # augmented-Lagrangian passes (2.7x faster than CN = 10 MPa/m augmented)
    law = Frictionless(cn=1e8, onset=1e-5)
    if master == "plate":
        top_m = RigidPlate((0, 0, R), (0, 0, -1), translation=(0, 0, -travel))
        bot_m = RigidPlate((0, 0, 0), (0, 0, 1))
    else:
        top_m = _plate_as_surface(R, -1, 2 * R, (0, 0, -travel))
        bot_m = _plate_as_surface(0.0, 1, 2 * R, (0, 0, 0))
    prob = Problem(mesh, NeoHookean(c1=1e3), [fixed("x0", "x"), fixed("y0", "y")],
                   contacts=[Contact(top_m, law, slave="dome", name="top"),
                             Contact(bot_m, law, slave="base", name="bottom")])
    label = master + (" (previous Newton)" if previous else "")
    progress(f"contact: 50% plate compression, {3 * mesh.n_nodes} DOF, master = {label} ...")
    st = NewtonSettings(max_iterations=30, **(PREVIOUS_NEWTON if previous else {}))
    t0 = time.perf_counter()
    sol = solve(prob, n_steps=10, settings=st)
    wall = time.perf_counter() - t0
    steps = [s for s in sol.steps if s.converged]
    return {
        "case": "hemisphere_plate_compression_50", "master": master, "previous_newton": bool(previous),
        "dofs": 3 * mesh.n_nodes,
        "elements": mesh.n_elements, "wall_s": wall, "load_steps": len(steps),
        "failed_steps": int(sum(not s.converged for s in sol.steps)),
        "newton_iterations": int(sum(s.iterations for s in sol.steps)),
        "corrections": int(sum(s.corrections for s in sol.steps)),
        "factorizations": int(sum(s.factorizations for s in sol.steps)),
        "shifted_factorizations": int(sum(s.shifted_iterations for s in sol.steps)),
        "positions": sol.positions,
        "augmentations": int(sum(s.augmentations for s in sol.steps)),
        "assembly_s": float(sum(s.assembly_s for s in sol.steps)),
        "linear_solve_s": float(sum(s.solve_s for s in sol.steps)),
        "contact_search_s": float(sol.contact_seconds),
        "slave_nodes": int(sum(len(c["nodes"]) for c in sol.contact.values())),
        "max_penetration_over_travel": float(max(max(0.0, -c["gap"].min()) for c in sol.contact.values()) / travel),
        "peak_memory_mb": peak_memory_mb(),
    }


def benchmark_phantom_compression(element_mm: float = 10.0, *, indefinite_shift: float | None = None,
                                  repeats: int = 3, progress=print) -> dict:
    """The compression phantom's recorded AP set-up (seed 0, small), cold solve, as the diagnosis solves it.

    ``indefinite_shift`` = 0 turns off the shift of indefinite tangents
    (:class:`~itkbiomech.mechanics.NewtonSettings`), the baseline; None keeps
    the diagnosis' settings. Wall time and Newton counts are medians over
    ``repeats`` solves (the first, which compiles nothing new but warms
    caches, is included).
    """
    study, labels, grid = recorded_setup(PhantomSpec(seed=0, size="small"))
    mesh = model_mesh(labels, grid, element_mm, study.chest_wall, planes=flat_planes(study))
    prob = build_problem(mesh, baseline_spec(study), study.targets[0], study.chest_wall)
    settings = solver_settings()
    if indefinite_shift is not None:
        settings = dataclasses.replace(settings, indefinite_shift=float(indefinite_shift))
    progress(f"contact: phantom AP compression, {3 * mesh.n_nodes} DOF, indefinite_shift = "
             f"{settings.indefinite_shift:g} ...")
    runs = []
    for _ in range(int(repeats)):
        t0 = time.perf_counter()
        sol = solve(prob, n_steps=6, settings=settings)
        wall = time.perf_counter() - t0
        runs.append({"wall_s": wall, "newton_iterations": int(sum(s.iterations for s in sol.steps)),
                     "iterations_incl_failed": int(sum(len(s.residual_norms) for s in sol.steps)),
                     "load_steps": int(sum(s.converged for s in sol.steps)),
                     "failed_steps": int(sum(not s.converged for s in sol.steps)),
                     "shifted_factorisations": int(sum(s.shifted_iterations for s in sol.steps))})
    med = {k: median([r[k] for r in runs]) for k in runs[0]}
    return {"case": "phantom_ap_compression_30", "dofs": 3 * mesh.n_nodes, "elements": mesh.n_elements,
            "element_mm": element_mm, "indefinite_shift": settings.indefinite_shift, "repeats": len(runs),
            **med, "wall_s_all": [r["wall_s"] for r in runs], "positions": sol.positions}


NIFTYSIM_ROWS = ("baseline_defaults", "validation_settings", "float32_replica", "float32_replica_single")


def benchmark_niftysim(*, progress=print, rows=NIFTYSIM_ROWS) -> dict | None:
    """NiftySim's breast compression (tet4, 52,785 DOF) solved statically from
    rest: the stated model with the solver defaults (the baseline, same
    process) and with the validation's settings (secant predictor, loose
    intermediate steps), and the like-for-like replica (the springs of
    NiftySim's float32 update coefficients, no x supports) with the
    validation's settings: the run that reproduces NiftySim's result, with
    double-precision PARDISO factors (``float32_replica``, the baseline of
    the last row) and with float32 factors refined to double accuracy
    (``float32_replica_single``, what ``validate niftysim`` uses). ``rows``
    picks a subset.

    None when the shared data folder is absent.
    """
    bad = [r for r in rows if r not in NIFTYSIM_ROWS]
    if bad or not rows:
        raise InputError(f"rows must be a non-empty selection of {NIFTYSIM_ROWS}, got {list(rows)}")
    d = breast_ct_data_dir()
    if not (d / nsim.MODEL_FILE).is_file():
        progress(f"contact: NiftySim case skipped ({d / nsim.MODEL_FILE} not found)")
        return None
    model = read_niftysim_model(d / nsim.MODEL_FILE)
    prob = nsim.niftysim_problem(model)
    replica = nsim.niftysim_problem(model, x_supports=False)
    replica = replica.with_loads(nsim.niftysim_roundoff_springs(model, replica)[0])
    plan = {"baseline_defaults": (prob, dataclasses.replace(NewtonSettings(), max_iterations=30), "auto"),
            "validation_settings": (prob, nsim.SETTINGS, "auto"),
            "float32_replica": (replica, nsim.SETTINGS, "auto"),
            "float32_replica_single": (replica, nsim.SETTINGS, "pardiso-single")}
    runs = {}
    for name in rows:
        pr, st, linear = plan[name]
        progress(f"contact: NiftySim breast compression, {3 * pr.mesh.n_nodes} DOF, {name} ...")
        t0 = time.perf_counter()
        sol = solve(pr, n_steps=20, settings=st, linear_solver=linear)
        wall = time.perf_counter() - t0
        runs[name] = {"wall_s": wall, "load_steps": int(sum(s.converged for s in sol.steps)),
                      "failed_steps": int(sum(not s.converged for s in sol.steps)),
                      "newton_iterations": int(sum(len(s.residual_norms) for s in sol.steps)),
                      "factorisations": int(sum(s.factorizations for s in sol.steps)),
                      "factorisations_shifted": int(sum(s.shifted_iterations for s in sol.steps)),
                      "assembly_s": float(sum(s.assembly_s for s in sol.steps)),
                      "linear_solve_s": float(sum(s.solve_s for s in sol.steps)),
                      "linear_solver": sol.linear_solver,
                      "contact_search_s": float(sol.contact_seconds), "positions": sol.positions}
    out = {"case": "niftysim_breast_compression_tet4", "dofs": 3 * prob.mesh.n_nodes}
    for base, new, key in (("baseline_defaults", "validation_settings", "baseline_over_validation"),
                           ("float32_replica", "float32_replica_single", "double_over_single_factors")):
        if base in runs and new in runs:
            a, b = runs[base], runs[new]
            out[f"ratio_{key}_wall"] = a["wall_s"] / b["wall_s"]
            out[f"max_position_difference_{key}_mm"] = float(np.abs(a["positions"] - b["positions"]).max() * M_TO_MM)
    if "ratio_baseline_over_validation_wall" in out:     # the key of the earlier result files
        out["max_position_difference_mm"] = out["max_position_difference_baseline_over_validation_mm"]
    for r in runs.values():
        r.pop("positions")
    return {**out, **runs}


def benchmark_explicit(mesh=None, *, steps: int = 300, repeats: int = 3, progress=print) -> dict:
    """Explicit central-difference step time of three linear-tetrahedron
    kernels, same process: element forces gathered per node in the mesh's
    own node order (baseline), the same in reverse Cuthill-McKee order, and
    element forces summed straight into the nodes by element colour in RCM
    order. RCM with gathering is the default (measured on NiftySim's mesh:
    the colour-by-colour kernel is 0.91x as fast).

    The default mesh is a 50 mm tetrahedral block with its nodes shuffled
    (the order of a mesh generator that does not sort them, like NiftySim's
    breast mesh); gravity, fixed base, C1 = 750 Pa, kappa = 743 kPa.
    """
    if mesh is None:
        m = tetrahedralize(box_mesh((24, 24, 24), (0.05, 0.05, 0.05)))
        order = np.random.default_rng(0).permutation(m.n_nodes)
        inv = np.empty_like(order)
        inv[order] = np.arange(m.n_nodes)
        mesh = m.replace(nodes=m.nodes[order], elements=inv[m.elements],
                         node_sets={k: inv[v] for k, v in m.node_sets.items()}, surfaces={})
    prob = Problem(mesh, NeoHookean(c1=750.0, kappa=743e3), [fixed("zmin")], [Gravity((0.0, 0.0, -4.9))],
                   formulation="standard")
    c1, kappa, rho = prob.gauss_point_properties()
    dt = 0.8 * critical_time_step(mesh, c1, kappa, rho)
    st = ExplicitSettings(time_step=dt, total_time=1e6 * dt, mass_damping=0.065)
    out = {"case": "explicit_tet4", "elements": int(mesh.n_elements), "nodes": int(mesh.n_nodes), "steps": steps}
    pos = {}
    variants = {"input_order": ("input", "gather"), "rcm_order": ("rcm", "gather"),
                "rcm_colored": ("rcm", "colored")}
    for name, (order, kernel) in variants.items():
        solve_explicit(prob, st, stop_time=10 * dt, node_order=order, tet4_kernel=kernel)   # compile, warm caches
        times = []
        for _ in range(repeats):
            sol = solve_explicit(prob, st, stop_time=steps * dt, node_order=order, tet4_kernel=kernel)
            times.append(sol.wall_s / sol.steps * 1e3)
        pos[name] = sol.positions
        out[f"{name}_ms_per_step"] = median(times)
        progress(f"contact: explicit tet4, {mesh.n_elements} elements, {order} order, {kernel} kernel: "
                 f"{out[f'{name}_ms_per_step']:.2f} ms/step (median of {repeats})")
    out["ratio_input_over_rcm"] = out["input_order_ms_per_step"] / out["rcm_order_ms_per_step"]
    out["ratio_gather_over_colored"] = out["rcm_order_ms_per_step"] / out["rcm_colored_ms_per_step"]
    out["ratio_input_over_colored"] = out["input_order_ms_per_step"] / out["rcm_colored_ms_per_step"]
    out["max_position_difference_m"] = float(max(np.abs(p - pos["input_order"]).max() for p in pos.values()))
    return out


CONTACT_CASES = ("plates", "phantom", "niftysim", "niftysim-replica", "explicit")


def run_contact_benchmark(n: int = 32, *, progress=print, phantom_repeats: int = 3,
                          niftysim: bool = True, cases=CONTACT_CASES) -> dict:
    """Contact speed: the same compression with analytic plates and with the
    plates as triangulated surfaces (closest-point search), side by side
    (``"plates"``); the compression phantom's cold solve with and without
    the shift of indefinite tangents, side by side (``"phantom"``);
    NiftySim's breast compression (``"niftysim"``, when the shared data is
    there and ``niftysim``) with the solver defaults, with the validation's
    settings and as the float32 replica with double and single-precision
    factors (``"niftysim-replica"``: the two replica rows only); and the
    explicit kernels (``"explicit"``). ``cases`` picks a subset; the others
    are null."""
    bad = [c for c in cases if c not in CONTACT_CASES]
    if bad or not cases:
        raise InputError(f"cases must be a non-empty selection of {CONTACT_CASES}, got {list(cases)}")
    out = {"machine": machine_info(), "cases": [], "niftysim": None, "explicit": None, "phantom": None}
    if "plates" in cases:
        prev = benchmark_plate_compression(n, master="plate", previous=True, progress=progress)
        plate = benchmark_plate_compression(n, master="plate", progress=progress)
        surf = benchmark_plate_compression(n, master="surface", progress=progress)
        out.update(ratio_previous_over_plate_wall=prev["wall_s"] / plate["wall_s"],
                   ratio_previous_over_plate_factorizations=prev["factorizations"] / plate["factorizations"],
                   max_position_difference_previous_mm=float(np.abs(prev["positions"] - plate["positions"]).max()
                                                            * M_TO_MM))
        for c in (prev, plate, surf):
            c.pop("positions")
        out.update(cases=[plate, surf, prev], ratio_surface_over_plate_wall=surf["wall_s"] / plate["wall_s"],
                   ratio_surface_over_plate_contact_s=(surf["contact_search_s"]
                                                       / max(plate["contact_search_s"], 1e-12)))
    if "phantom" in cases:
        base = benchmark_phantom_compression(indefinite_shift=0.0, repeats=phantom_repeats, progress=progress)
        shifted = benchmark_phantom_compression(repeats=phantom_repeats, progress=progress)
        # the shift changes the path, not the equilibrium
        same = float(np.abs(base.pop("positions") - shifted.pop("positions")).max() * M_TO_MM)
        out["phantom"] = {"baseline_no_shift": base, "shifted": shifted,
                          "ratio_baseline_over_shifted_wall": base["wall_s"] / shifted["wall_s"],
                          "max_position_difference_mm": same}
    if "niftysim" in cases and niftysim:
        out["niftysim"] = benchmark_niftysim(progress=progress)
    elif "niftysim-replica" in cases and niftysim:
        # the float32 replica only, double factors (baseline) and float32 factors
        out["niftysim"] = benchmark_niftysim(progress=progress, rows=("float32_replica", "float32_replica_single"))
    if "explicit" in cases:
        out["explicit"] = benchmark_explicit(progress=progress)
    return {**out,
            "notes": ("Quarter hemisphere R = 50 mm (hexahedra, Q1/P0), C1 = 1 kPa, squeezed to 50 % of its "
                      "height between frictionless plates (CN = 100 MPa/m, smooth onset 0.01 mm, no augmentation); "
                      "contact_search_s is the wall time inside contact evaluation (search + forces + "
                      "tangent blocks). phantom: the compression phantom (seed 0, small) on its 10 mm model "
                      "mesh, fixed chest wall, gravity, frictionless AP plates closing 30 %, Newton rtol 1e-5, "
                      "6 initial load steps; baseline without the Levenberg-Marquardt shift of indefinite "
                      "tangents, medians over the repeats. niftysim: NiftySim's breast model (volmesh3, linear "
                      "tetrahedra, frictionless plates, CN = 20 MPa/m, plain penalty), 20 initial "
                      "load steps, Newton rtol 1e-8; newton_iterations count failed tries too; float32_replica "
                      "adds the springs of NiftySim's float32 update coefficients and drops the x supports; "
                      "float32_replica_single factorises in float32 (PARDISO iparm[27] = 1) and refines each "
                      "solve in double to 1e-10. explicit: "
                      "central-difference steps of a shuffled 83k-tetrahedron block: element forces gathered per "
                      "node in the input order and in reverse Cuthill-McKee order, and summed into the nodes "
                      "colour by colour in RCM order; medians over 3 runs of 300 steps.")}


def format_contact_benchmark(result: dict) -> str:
    lines = []
    if result["cases"]:
        lines.append(f"{'master':<17} {'dofs':>7} {'wall s':>8} {'steps':>5} {'newton':>6} {'factor.':>7} "
                     f"{'shifted':>7} {'assembly s':>10} {'solve s':>8} {'contact s':>9} {'pen/travel':>10}")
    for c in result["cases"]:
        name = c["master"] + (" (previous)" if c.get("previous_newton") else "")
        lines.append(f"{name:<17} {c['dofs']:>7} {c['wall_s']:>8.1f} {c['load_steps']:>5} "
                     f"{c['newton_iterations']:>6} {c.get('factorizations', -1):>7} "
                     f"{c.get('shifted_factorizations', -1):>7} {c['assembly_s']:>10.1f} "
                     f"{c['linear_solve_s']:>8.1f} "
                     f"{c['contact_search_s']:>9.2f} {c['max_penetration_over_travel']:>10.2e}")
    if result["cases"]:
        lines.append(f"surface / plate: wall x{result['ratio_surface_over_plate_wall']:.2f}, "
                     f"contact time x{result['ratio_surface_over_plate_contact_s']:.1f}")
    if result.get("ratio_previous_over_plate_wall") is not None:
        lines.append(f"previous Newton / plate: wall x{result['ratio_previous_over_plate_wall']:.2f}, "
                     f"factorisations x{result['ratio_previous_over_plate_factorizations']:.2f}; equilibria "
                     f"{result['max_position_difference_previous_mm']:.1e} mm apart")
    ph = result.get("phantom")
    if ph:
        for key in ("baseline_no_shift", "shifted"):
            c = ph[key]
            lines.append(f"phantom {key:<17} {c['dofs']:>6} DOF: wall {c['wall_s']:.1f} s (median of {c['repeats']}), "
                         f"Newton {c['newton_iterations']:g} converged / {c['iterations_incl_failed']:g} in all, "
                         f"failed steps {c['failed_steps']:g}, shifted factorisations {c['shifted_factorisations']:g}")
        lines.append(f"phantom: no shift / shift wall x{ph['ratio_baseline_over_shifted_wall']:.2f}; "
                     f"largest position difference {ph['max_position_difference_mm']:.2e} mm")
    ex = result.get("explicit")
    if ex:
        lines.append(f"explicit tet4 {ex['elements']} elements: {ex['input_order_ms_per_step']:.2f} ms/step in "
                     f"input order, {ex['rcm_order_ms_per_step']:.2f} in RCM order (x{ex['ratio_input_over_rcm']:.2f})"
                     + (f", {ex['rcm_colored_ms_per_step']:.2f} colour by colour "
                        f"(x{ex['ratio_gather_over_colored']:.2f} over RCM gather)"
                        if "rcm_colored_ms_per_step" in ex else ""))
    ns = result.get("niftysim")
    if ns:
        for key in NIFTYSIM_ROWS:
            if key not in ns:
                continue                  # not run, or a result file from before that row
            c = ns[key]
            lines.append(f"NiftySim {key:<22} {ns['dofs']:>6} DOF: wall {c['wall_s']:.0f} s, {c['load_steps']} "
                         f"steps ({c['failed_steps']} failed), Newton {c['newton_iterations']}, solve "
                         f"{c['linear_solve_s']:.0f} s, contact {c['contact_search_s']:.1f} s")
        if "ratio_baseline_over_validation_wall" in ns:
            lines.append(f"NiftySim: defaults / validation wall x{ns['ratio_baseline_over_validation_wall']:.2f}; "
                         f"largest position difference {ns['max_position_difference_mm']:.2e} mm")
        if "ratio_double_over_single_factors_wall" in ns:
            lines.append(f"NiftySim replica: double / single-precision factors wall "
                         f"x{ns['ratio_double_over_single_factors_wall']:.2f}; largest position difference "
                         f"{ns['max_position_difference_double_over_single_factors_mm']:.2e} mm")
    return "\n".join(lines)

