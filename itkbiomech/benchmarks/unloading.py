"""Unloading benchmark: the unloaded state's fixed point, Anderson mixing against Aitken's relaxation.

Each case is the chest-wall phantom's prone breast (``recorded_setup``,
seed 3) on the 10 mm model mesh, its chest wall fixed, at the phantom's C1
(300 Pa) times a factor. Its prone shape is solved forward from the analytic
anatomy, and the unloaded state of that shape is computed back from it with
each acceleration (:data:`~itkbiomech.mechanics.inverse.ACCELERATIONS`) in
the same process: the anatomy it must recover is known exactly. Reported per
acceleration: fixed-point iterations (forward solves), Newton iterations,
seconds, the final maximum misfit of the forward shape (mm) and the
recovered reference's error against the anatomy (mm, max and mean).
"""

from __future__ import annotations

import time
from datetime import datetime, timezone

import numpy as np

from ..errors import SolverError
from ..mechanics import solve
from ..mechanics.inverse import ACCELERATIONS, unloaded_reference
from ..model import baseline_spec, build_problem, flat_planes, model_mesh, solver_settings
from ..studies.phantoms import PhantomSpec, recorded_setup
from ..units import M_TO_MM
from .common import machine_info

__all__ = ["run_unloading_benchmark", "format_unloading_benchmark"]

#: C1 factors of the cases (x 300 Pa): the phantom's breast, a softer one whose prone sag doubles, and one at 100 Pa
#: (66 mm of sag) whose first forward solve from the imaged shape fails (the gravity continuation starts it).
C1_FACTORS = (1.0, 0.55, 1.0 / 3.0)
ELEMENT_MM = 10.0
TOLERANCE_MM = 0.02
MAX_ITERATIONS = 30


def _case(factor: float, progress) -> dict:
    study, labels, grid = recorded_setup(PhantomSpec(kind="chest-wall", seed=3))
    spec = baseline_spec(study).scaled_c1(factor)
    mesh = model_mesh(labels, grid, ELEMENT_MM, study.chest_wall, planes=flat_planes(study))
    problem = build_problem(mesh, spec, study.source, study.chest_wall)
    prone = solve(problem, n_steps=6, settings=solver_settings())
    sag = np.linalg.norm(prone.positions - mesh.nodes, axis=1) * M_TO_MM
    imaged = problem.with_mesh(mesh.with_nodes(prone.positions))
    out = {"c1_factor": factor, "c1_pa": spec.c1_of(1), "dofs": 3 * mesh.n_nodes,
           "prone_sag_max_mm": float(sag.max()), "methods": {}}
    for acc in ACCELERATIONS:
        progress(f"unloading: C1 x{factor:g}, {acc}")
        t0 = time.perf_counter()
        try:
            state = unloaded_reference(imaged, tolerance=TOLERANCE_MM / M_TO_MM, max_iterations=MAX_ITERATIONS,
                                       n_steps=3, settings=solver_settings(), acceleration=acc)
        except SolverError as exc:
            state = exc.last_converged
            if state is None:
                out["methods"][acc] = {"converged": False, "error": str(exc)}
                continue
        err = np.linalg.norm(state.mesh.nodes - mesh.nodes, axis=1) * M_TO_MM
        out["methods"][acc] = {
            # forward solves, those of a gravity continuation's first stage included
            "converged": bool(state.converged),
            "iterations": int(sum(h.get("forward_solves", 1) for h in state.history)),
            "newton_iterations": int(sum(h.get("newton_iterations", 0) for h in state.history)),
            "seconds": time.perf_counter() - t0, "max_misfit_mm": float(state.max_error * M_TO_MM),
            "reference_error_max_mm": float(err.max()), "reference_error_mean_mm": float(err.mean())}
    a, b = (out["methods"].get(k, {}) for k in ACCELERATIONS)
    if a.get("seconds") and b.get("seconds"):
        out["ratio_seconds"] = b["seconds"] / a["seconds"]
        out["ratio_iterations"] = b["iterations"] / a["iterations"]
    return out


def run_unloading_benchmark(*, quick: bool = False, progress=print) -> dict:
    """Every case (``quick``: the phantom's C1 only); JSON-able."""
    factors = C1_FACTORS[:1] if quick else C1_FACTORS
    return {"benchmark": "unloading", "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "machine": machine_info(), "element_mm": ELEMENT_MM, "tolerance_mm": TOLERANCE_MM,
            "baseline": "aitken", "cases": [_case(f, progress) for f in factors]}


def format_unloading_benchmark(r: dict) -> str:
    lines = [f"unloaded state of the chest-wall phantom's prone breast ({r['element_mm']:g} mm model, "
             f"to {r['tolerance_mm']:g} mm)"]
    for c in r["cases"]:
        lines.append(f"  C1 {c['c1_pa']:.0f} Pa ({c['dofs']} DOFs, prone sag up to {c['prone_sag_max_mm']:.1f} mm)")
        for k, m in c["methods"].items():
            if "iterations" not in m:
                lines.append(f"    {k}: failed ({m.get('error')})")
                continue
            lines.append(f"    {k}: {m['iterations']} forward solves ({m['newton_iterations']} Newton), "
                         f"{m['seconds']:.1f} s, misfit {m['max_misfit_mm']:.3f} mm, reference error max "
                         f"{m['reference_error_max_mm']:.3f} mm" + ("" if m["converged"] else ", not converged"))
        if "ratio_seconds" in c:
            lines.append(f"    aitken / anderson: {c['ratio_iterations']:.2f} x the solves, "
                         f"{c['ratio_seconds']:.2f} x the time")
    return "\n".join(lines)
