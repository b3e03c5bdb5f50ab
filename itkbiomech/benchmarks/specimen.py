"""Speed of the specimen-test model: FE compressions of the cylinder, beside the homogeneous fit.

The diagnosis of a compression test fits every law with the closed-form
homogeneous stress and pays FE solves only for the plates' friction; this
suite measures both in one process: one FE compression of the eighth
cylinder to 66 % strain per friction condition and mesh, and the
least-squares fits of the closed forms to a series curve.
"""

from __future__ import annotations

import time

import numpy as np

from ..mechanics import Hyperelastic
from ..specimen.data import series_curve
from ..specimen.fit import LAW_VARIANTS, TestModel, fit_model
from ..specimen.model import BONDED_MU, Cylinder, FESettings, compress
from ..specimen.synthetic import synthetic_tests
from .common import machine_info, median

#: An Ogden solid about as stiff and as stiffening as the silicone EF10_100T (Pa).
MATERIAL = Hyperelastic(law="ogden", parameters=(600.0, 5.5))
CYLINDER = Cylinder(50.0, 30.0)


def run_specimen_benchmark(quick: bool = False, progress=None) -> dict:
    """FE compressions (frictionless, mu = 0.3, bonded) on two meshes, and the closed-form fits.

    Returns ``{"machine", "cases": [{"name", "dofs", "wall_s", "newton_iterations", "reached_strain"}],
    "homogeneous_fit": {"laws", "wall_s_per_fit", "wall_s_all_laws"}, "ratio_fe_to_fit"}``.
    """
    say = progress or (lambda m: None)
    meshes = {"10x6": FESettings(n_radial=10, n_height=6)} if quick else {
        "10x6": FESettings(n_radial=10, n_height=6), "20x12": FESettings(n_radial=20, n_height=12)}
    cases = []
    for mesh_name, fe in meshes.items():
        for label, mu in (("frictionless", 0.0), ("mu0.3", 0.3), ("bonded", BONDED_MU)):
            say(f"FE compression {label} on {mesh_name}")
            c = compress(CYLINDER, MATERIAL, 19.8, mu=mu, settings=fe)
            cases.append({"name": f"fe_{label}_{mesh_name}", "dofs": c.dofs, "wall_s": c.wall_s,
                          "newton_iterations": c.newton_iterations,
                          "reached_strain": float(c.compression_mm[-1] / CYLINDER.height_mm)})
    say("closed-form fits")
    tests = synthetic_tests(CYLINDER, MATERIAL, 0.5, n_tests=3, seed=0)
    grid = np.arange(0, 51) * 0.01
    curve = series_curve(tests["A"], grid)
    per_law = {}
    for v in LAW_VARIANTS:
        times = []
        for _ in range(1 if quick else 3):
            t0 = time.perf_counter()
            fit_model(curve, TestModel(v, ()), variant=v)
            times.append(time.perf_counter() - t0)
        per_law[v] = median(times)
    fit_all = float(sum(per_law.values()))
    fe_typical = median([c["wall_s"] for c in cases if c["name"].startswith("fe_mu0.3")])
    return {"machine": machine_info(), "cases": cases,
            "homogeneous_fit": {"wall_s_per_fit": per_law, "wall_s_all_laws": fit_all},
            "ratio_fe_to_fit": fe_typical / max(fit_all, 1e-12)}


def format_specimen_benchmark(out: dict) -> str:
    lines = [f"{'case':24s} {'DOFs':>7s} {'wall s':>8s} {'Newton':>7s} {'strain':>7s}"]
    for c in out["cases"]:
        lines.append(f"{c['name']:24s} {c['dofs']:7d} {c['wall_s']:8.2f} {c['newton_iterations']:7d} "
                     f"{c['reached_strain']:7.3f}")
    h = out["homogeneous_fit"]
    lines.append(f"closed-form fits of all {len(h['wall_s_per_fit'])} laws: {h['wall_s_all_laws']:.2f} s "
                 f"(one mu = 0.3 FE compression / all fits: {out['ratio_fe_to_fit']:.0f}x)")
    return "\n".join(lines)
