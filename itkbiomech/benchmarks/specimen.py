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

from ..mechanics import Hyperelastic, NeoHookean, Problem
from ..mechanics.assembly import Assembler
from ..mesh.generators import box_mesh
from ..specimen.data import series_curve
from ..specimen.fit import LAW_VARIANTS, TestModel, fit_model
from ..specimen.model import BONDED_MU, Cylinder, FESettings, compress
from ..specimen.synthetic import synthetic_tests
from .common import machine_info, median

#: An Ogden solid about as stiff and as stiffening as the silicone EF10_100T (Pa).
MATERIAL = Hyperelastic(law="ogden", parameters=(600.0, 5.5))
CYLINDER = Cylinder(50.0, 30.0)


def kernel_cost(repeats: int = 15) -> dict:
    """Assembly with tangent (median, s) of the neo-Hookean kernel and of the principal-stretch
    kernel with the neo-Hookean, Yeoh-3 and Ogden-2 laws, on one 24,375-DOF box, in one process."""
    mesh = box_mesh((24, 24, 12), (1.0, 1.0, 0.5))
    x = mesh.nodes * 1.01 + 0.001 * np.sin(7.0 * mesh.nodes)
    out = {"dofs": 3 * mesh.n_nodes}
    for name, mat, general in (("neo-hookean kernel", NeoHookean(c1=1e3), False),
                               ("neo-hookean, principal stretches", Hyperelastic(law="neo-hookean",
                                                                                 parameters=(1e3,)), True),
                               ("yeoh-3, principal stretches", Hyperelastic(law="yeoh", parameters=(500.0, 40.0, 20.0)),
                                True),
                               ("ogden-2, principal stretches", Hyperelastic(law="ogden", parameters=(
                                   600.0, 5.5, -50.0, -2.0)), True)):
        prob = Problem(mesh, mat)
        c1, kappa, _ = prob.gauss_point_properties()
        terms = prob.gauss_point_laws()
        if general and terms is None:          # the neo-Hookean law through the general kernel
            shape = c1.shape
            poly = np.zeros(shape + (6,))
            poly[..., 0] = c1
            empty = np.zeros(shape + (0,))
            terms = (poly, empty, empty, empty, empty)
        asm = Assembler(mesh, c1, kappa, law_terms=terms)
        asm.assemble(x)                          # compile and warm up
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            asm.assemble(x)
            times.append(time.perf_counter() - t0)
        out[name] = median(times)
    base = out["neo-hookean kernel"]
    out["ratios"] = {k: v / base for k, v in out.items() if isinstance(v, float)}
    return out


def run_specimen_benchmark(quick: bool = False, progress=None) -> dict:
    """FE compressions (frictionless, mu = 0.3, bonded) on two meshes, and the closed-form fits.

    Returns ``{"machine", "cases": [{"name", "dofs", "wall_s", "newton_iterations", "reached_strain"}],
    "kernels": :func:`kernel_cost`, "homogeneous_fit": {"wall_s_per_fit", "wall_s_all_laws"},
    "ratio_fe_to_fit"}``.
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
    say("assembly kernels")
    kernels = kernel_cost(5 if quick else 15)
    return {"machine": machine_info(), "cases": cases, "kernels": kernels,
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
    k = out["kernels"]
    lines.append(f"assembly with tangent, {k['dofs']} DOFs: " + ", ".join(
        f"{name} {k[name] * 1e3:.1f} ms (x{r:.2f})" for name, r in k["ratios"].items()))
    return "\n".join(lines)
