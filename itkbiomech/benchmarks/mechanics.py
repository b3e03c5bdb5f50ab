"""Mechanics benchmark: assembly and sparse direct solve timings of the FE engine.

This module is the single source of the benchmark: the script
``benchmarks/bench_mechanics.py`` and the CLI ``itkbiomech bench mechanics``
both call :func:`run_mechanics_benchmark`, which returns a JSON-able dict.

Each case is a block of soft tissue (0.1 m x 0.1 m x 0.05 m, neo-Hookean
C1 = 1000 Pa, density 1000 kg/m^3, default kappa = 1e3 C1) meshed with
trilinear hexahedra at about the requested number of DOFs, its ``zmin``
face fixed, loaded by gravity (0, 0, -9.81) m/s^2 and solved by Newton's
method in two load steps with the default (``"auto"``) linear solver. On the
solved state the benchmark then times, separately and as medians over
repeats, one residual-and-tangent assembly and one factor-and-solve of the
reduced (free-DOF) tangent, and compares the solver with scipy's default
``spsolve`` (SuperLU, COLAMD ordering), SuperLU with a METIS ordering and
unsymmetric PARDISO on the same matrix and right-hand side.
"""

from __future__ import annotations

import gc
import time
from datetime import datetime, timezone

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ..mechanics import Gravity, NeoHookean, Problem, fixed, kernels, solve
from ..mechanics.assembly import Assembler
from ..mechanics.linear import LinearSolver, PardisoSolver, make_linear_solver
from ..mesh.generators import box_mesh
from .common import machine_info, median, peak_memory_mb

__all__ = ["run_mechanics_benchmark", "format_mechanics_benchmark", "benchmark_assembly", "benchmark_case",
           "box_shape_for_dofs", "jit_warmup"]

RESIDUAL_TOL = 1e-8


#: Block dimensions (m) and material of the benchmark cases.
BLOCK_SIZE = (0.1, 0.1, 0.05)


C1 = 1000.0


DENSITY = 1000.0


GRAVITY = (0.0, 0.0, -9.81)


def box_shape_for_dofs(target_dofs: int, size=BLOCK_SIZE) -> tuple:
    """Element counts (nx, ny, nz) of a near-cubic-element box closest to ``target_dofs``.

    DOFs count every node (3 per node), the fixed face included.
    """
    size = np.asarray(size, dtype=float)
    ratio = size / size.max()
    best = None
    for nx in range(1, 400):
        base = nx / ratio[0]
        ny = max(1, round(base * ratio[1]))
        for nz in {max(1, int(np.floor(base * ratio[2]))), max(1, int(np.ceil(base * ratio[2])))}:
            dofs = 3 * (nx + 1) * (ny + 1) * (nz + 1)
            key = abs(dofs - target_dofs)
            if best is None or key < best[0]:
                best = (key, (nx, ny, nz))
        if 3 * (nx + 1) * (ny + 1) * 2 > 4 * target_dofs:
            break
    return best[1]


def _rel_residual(A, x, b) -> float:
    return float(np.linalg.norm(A @ x - b) / max(np.linalg.norm(b), 1e-300))


def _time_solver(make, A, b, repeats: int, progress, label: str, once: bool = False) -> dict:
    """First factor+solve (with symbolic analysis) and median of the following ones."""
    out = {"name": None, "first_s": None, "median_s": None, "times_s": [],
           "relative_residual": None, "ok": False, "error": None, "info": {}}
    solver = None
    try:
        solver = make()
        out["name"] = solver.name
        progress(f"    {label}: first factor+solve (includes analysis/ordering) ...")
        t0 = time.perf_counter()
        solver.factorize(A)
        x = solver.solve(b)
        out["first_s"] = time.perf_counter() - t0
        if not once:
            for _ in range(repeats):
                t0 = time.perf_counter()
                solver.factorize(A)
                x = solver.solve(b)
                out["times_s"].append(time.perf_counter() - t0)
            out["median_s"] = median(out["times_s"])
        else:
            out["median_s"] = out["first_s"]
        rr = _rel_residual(A, np.asarray(x).ravel(), b)
        out["relative_residual"] = rr
        out["info"] = solver.info()
        out["ok"] = bool(np.isfinite(rr) and rr < RESIDUAL_TOL)
        progress(f"    {label}: {out['median_s']:.3f} s (first {out['first_s']:.3f} s), "
                 f"relative residual {rr:.2e}{'' if out['ok'] else '  FAILED'}")
    except Exception as exc:  # a failing solver is a result, not a crash
        out["error"] = f"{type(exc).__name__}: {exc}"
        progress(f"    {label}: FAILED ({out['error']})")
    finally:
        if solver is not None:
            solver.close()          # MKL's factors are freed now, not at collection
        del solver
        gc.collect()
    return out


def _mild_deformation(X: np.ndarray) -> np.ndarray:
    """A smooth, non-inverting deformed configuration (a few per cent strain)."""
    lo, hi = X.min(axis=0), X.max(axis=0)
    L = hi - lo
    s = (X - lo) / L
    u = np.empty_like(X)
    u[:, 0] = 0.02 * L[0] * np.sin(np.pi * s[:, 1]) * s[:, 2]
    u[:, 1] = 0.02 * L[1] * np.sin(np.pi * s[:, 0]) * s[:, 2]
    u[:, 2] = -0.03 * L[2] * s[:, 2] * (1.0 + 0.5 * np.sin(np.pi * s[:, 0]) * np.sin(np.pi * s[:, 1]))
    return X + u


# --------------------------------------------------------------- sections
def jit_warmup(progress=print) -> dict:
    """First assembly call of the process, on a tiny mesh: numba JIT compilation or cache load."""
    disp = kernels.assemble_neo_hookean
    compiled_before = bool(getattr(disp, "signatures", []))
    mesh = box_mesh((2, 2, 2), (0.01, 0.01, 0.01))
    ne, ng = mesh.n_elements, mesh.cell_type.n_gauss
    t0 = time.perf_counter()
    asm = Assembler(mesh, np.full((ne, ng), C1), np.full((ne, ng), 1e3 * C1))
    asm.assemble(_mild_deformation(mesh.nodes).ravel(), tangent=True)
    asm.assemble(_mild_deformation(mesh.nodes).ravel(), tangent=False)
    dt = time.perf_counter() - t0
    try:
        hits = int(sum(disp.stats.cache_hits.values()))
        misses = int(sum(disp.stats.cache_misses.values()))
    except Exception:
        hits = misses = None
    how = ("already compiled" if compiled_before else
           "loaded from numba's on-disk cache" if hits else "JIT-compiled")
    progress(f"numba kernels: first calls {dt:.2f} s ({how})")
    return {"first_call_s": dt, "already_compiled": compiled_before,
            "numba_cache_hits": hits, "numba_cache_misses": misses, "how": how}


def benchmark_assembly(n_elements: int = 100_000, *, repeats: int = 3, progress=print,
                       jit: dict | None = None) -> dict:
    """Time residual+tangent and residual-only assembly on a ~``n_elements`` box.

    ``first_call_s`` is the first assembly on this mesh (first touch of its
    arrays); ``jit`` (from :func:`jit_warmup`) holds the process's very first
    call, which includes numba compilation or cache loading.
    """
    if jit is None:
        jit = jit_warmup(progress)
    n = max(1, round(n_elements ** (1 / 3)))
    # near-cube n x m x m with m chosen to get closest to the target
    cands = [(a, b, b) for a in range(max(1, n - 2), n + 3) for b in range(max(1, n - 2), n + 3)]
    shape = min(cands, key=lambda s: (abs(s[0] * s[1] * s[2] - n_elements), -s[0]))
    h = 0.002  # 2 mm elements
    mesh = box_mesh(shape, tuple(h * s for s in shape))
    ne, ng = mesh.n_elements, mesh.cell_type.n_gauss
    progress(f"assembly: box {shape[0]}x{shape[1]}x{shape[2]} = {ne} elements, "
             f"{3 * mesh.n_nodes} DOFs")
    c1 = np.full((ne, ng), C1)
    kappa = np.full((ne, ng), 1e3 * C1)
    t0 = time.perf_counter()
    asm = Assembler(mesh, c1, kappa)
    setup_s = time.perf_counter() - t0
    x = _mild_deformation(mesh.nodes).ravel()
    t0 = time.perf_counter()
    r, K, W, bad = asm.assemble(x, tangent=True)
    first_s = time.perf_counter() - t0
    if bad.size:
        raise RuntimeError(f"assembly benchmark state inverts {bad.size} elements")
    progress(f"  Assembler setup {setup_s:.2f} s, first call {first_s:.3f} s")
    nnz = int(K.nnz)
    del r, K
    t_tan, t_res = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        asm.assemble(x, tangent=True)
        t_tan.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        asm.assemble(x, tangent=False)
        t_res.append(time.perf_counter() - t0)
    out = {
        "elements": int(ne),
        "shape": list(shape),
        "dofs": int(3 * mesh.n_nodes),
        "tangent_nnz": nnz,
        "setup_s": setup_s,
        "first_call_s": first_s,
        "process_first_call_s": jit["first_call_s"],
        "process_first_call_how": jit["how"],
        "residual_and_tangent_s": median(t_tan),
        "residual_only_s": median(t_res),
        "residual_and_tangent_times_s": t_tan,
        "residual_only_times_s": t_res,
    }
    progress(f"  residual+tangent {out['residual_and_tangent_s']:.3f} s, "
             f"residual only {out['residual_only_s']:.3f} s (median of {repeats})")
    del asm
    gc.collect()
    return out


def benchmark_case(target_dofs: int, *, baseline: bool = True, repeats: int = 3, progress=print) -> dict:
    """Solve the gravity-loaded block at ~``target_dofs`` DOFs and time its parts."""
    shape = box_shape_for_dofs(target_dofs)
    mesh = box_mesh(shape, BLOCK_SIZE)
    problem = Problem(mesh, NeoHookean(c1=C1, density=DENSITY), [fixed("zmin")], [Gravity(GRAVITY)])
    n_dof = 3 * mesh.n_nodes
    progress(f"case {target_dofs} DOFs: box {shape[0]}x{shape[1]}x{shape[2]} = {mesh.n_elements} "
             f"elements, {n_dof} DOFs")

    # ---- the Newton solve itself
    progress("  Newton solve (2 load steps, linear_solver='auto') ...")
    t0 = time.perf_counter()
    sol = solve(problem, n_steps=2, linear_solver="auto")
    newton_s = time.perf_counter() - t0
    steps = list(sol.steps)
    iters = [int(i) for i in sol.newton_iterations]   # converged load steps
    n_it = sum(s.iterations for s in steps)
    progress(f"  Newton: {newton_s:.2f} s, iterations per step {iters}, solver {sol.linear_solver}, "
             f"max |u| {np.abs(sol.displacement).max():.3e} m")

    # ---- assembly on the solved state
    c1, kappa, rho = problem.gauss_point_properties()
    asm = Assembler(mesh, c1, kappa, formulation=problem.formulation)
    x = sol.positions.ravel()
    asm.assemble(x, tangent=True)  # warm-up (already compiled by the solve)
    progress(f"  assembly x{repeats} ...")
    t_asm = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        _, K, _, bad = asm.assemble(x, tangent=True)
        t_asm.append(time.perf_counter() - t0)

    # ---- reduced free-DOF system: tangent at the solved state, rhs = gravity load
    cdofs, _ = problem.dirichlet()
    free = np.ones(n_dof, dtype=bool)
    free[cdofs] = False
    fidx = np.flatnonzero(free)
    A = sp.csr_matrix(K[fidx][:, fidx])
    A.sort_indices()
    b = np.ascontiguousarray(problem.external_force(asm, rho)[fidx])
    del K, asm
    asym = float(abs(A - A.T).max() / abs(A).max())
    progress(f"  reduced system: {A.shape[0]} free DOFs, nnz {A.nnz}, |A-A^T|max/|A|max {asym:.1e}")

    chosen = _time_solver(lambda: make_linear_solver("auto"), A, b, repeats, progress, "auto")
    unsym = _time_solver(lambda: PardisoSolver(symmetric=False), A, b, repeats, progress,
                         "pardiso unsymmetric")
    if baseline:
        metis = _time_solver(lambda: make_linear_solver("superlu-metis"), A, b, repeats, progress,
                             "superlu-metis (once)", once=True)

        class _SpSolve(LinearSolver):  # scipy's default: spsolve -> SuperLU with COLAMD
            name = "scipy spsolve (SuperLU, COLAMD)"

            def factorize(self, M):
                self._M = M

            def solve(self, rhs):
                return spla.spsolve(self._M, rhs)

        progress("    scipy spsolve baseline: this can take minutes at ~100k DOFs")
        base = _time_solver(_SpSolve, A, b, repeats, progress, "spsolve baseline (once)", once=True)
    else:
        metis = base = None

    solve_s = chosen["median_s"]
    base_s = base["median_s"] if base and base["ok"] else None
    ratio = base_s / solve_s if base_s and solve_s else None
    metis_s = metis["median_s"] if metis and metis["ok"] else None
    if ratio is not None:
        progress(f"  baseline/solver = {base_s:.2f} s / {solve_s:.3f} s = {ratio:.1f}x")
    case = {
        "dofs": int(n_dof),
        "free_dofs": int(A.shape[0]),
        "elements": int(mesh.n_elements),
        "shape": list(shape),
        "reduced_nnz": int(A.nnz),
        "tangent_asymmetry": asym,
        "assembly_s": median(t_asm),
        "assembly_times_s": t_asm,
        "solve_s": solve_s,
        "solve_first_s": chosen["first_s"],
        "solve_times_s": chosen["times_s"],
        "solve_relative_residual": chosen["relative_residual"],
        "linear_solver": chosen["name"],
        "solver_info": chosen["info"],
        "newton_iterations": iters,
        "newton_converged": bool(sol.converged),
        "newton_failed_steps": sum(not s.converged for s in steps),
        "newton_total_s": newton_s,
        "newton_assembly_s_per_iteration": sum(s.assembly_s for s in steps) / max(n_it, 1),
        "newton_solve_s_per_iteration": sum(s.solve_s for s in steps) / max(n_it, 1),
        "newton_residual_norms": [list(map(float, s.residual_norms)) for s in steps],
        "max_displacement_m": float(np.abs(sol.displacement).max()),
        "baseline_superlu_solve_s": base_s,
        "baseline_superlu_relative_residual": base["relative_residual"] if base else None,
        "baseline_superlu_error": base["error"] if base else None,
        "ratio_baseline_over_solver": ratio,
        "superlu_metis_solve_s": metis_s,
        "superlu_metis_relative_residual": metis["relative_residual"] if metis else None,
        "superlu_metis_error": metis["error"] if metis else None,
        "ratio_superlu_metis_over_solver": metis_s / solve_s if metis_s and solve_s else None,
        "pardiso_unsymmetric_solve_s": unsym["median_s"] if unsym["ok"] else None,
        "pardiso_unsymmetric_first_s": unsym["first_s"],
        "pardiso_unsymmetric_relative_residual": unsym["relative_residual"],
        "pardiso_unsymmetric_error": unsym["error"],
        "peak_memory_mb": None,
    }
    del A, b, sol
    gc.collect()
    case["peak_memory_mb"] = peak_memory_mb()
    progress(f"  peak memory (process so far) {case['peak_memory_mb']:.0f} MB")
    return case


NOTES = (
    "Each case: box 0.1 x 0.1 x 0.05 m of hexahedra (Q1/P0 mean dilatation), neo-Hookean C1 = 1000 Pa, "
    "kappa = 1e6 Pa, density 1000 kg/m^3, zmin face fixed, gravity (0, 0, -9.81) m/s^2, "
    "solve(problem, n_steps=2, linear_solver='auto'). dofs counts all nodes (3 per node); the "
    "linear systems have free_dofs unknowns. assembly_s: median of `repeats` residual+tangent "
    "assemblies on the solved state. solve_s: median numeric factorisation + solve of the reduced "
    "tangent (right-hand side = gravity load) with the chosen solver, the symbolic analysis "
    "excluded (it is done once per pattern; solve_first_s includes it). baseline_superlu_solve_s: "
    "scipy.sparse.linalg.spsolve (SuperLU, COLAMD) on the same system, run once; superlu_metis_solve_s: "
    "SuperLU with METIS nested dissection, run once including the ordering; "
    "pardiso_unsymmetric_solve_s: PARDISO mtype 11, median like solve_s. A solver counts only "
    "when its relative residual |Ax-b|/|b| < 1e-8 (null otherwise, with the error recorded). "
    "newton_iterations: Newton iterations per converged load step. peak_memory_mb: ru_maxrss of the "
    "process after the case (monotone over the run, so it covers earlier cases too). assembly_100k "
    "(run last): medians of `repeats` calls after a first call on that mesh (first_call_s); the "
    "process's very first assembly, which includes numba JIT compilation or loading numba's on-disk "
    "cache, is timed on a tiny mesh before the cases (process_first_call_s, numba_first_call)."
)


def run_mechanics_benchmark(dofs_targets=(25_000, 60_000, 115_000), *, baseline: bool = True,
                            repeats: int = 3, assembly_elements: int = 100_000,
                            progress=print) -> dict:
    """Run the mechanics benchmark and return a JSON-able dict.

    Parameters
    ----------
    dofs_targets : sequence of int
        Approximate DOF counts (3 per node, fixed nodes included) of the cases.
    baseline : bool
        Also time scipy's default ``spsolve`` (SuperLU/COLAMD) and SuperLU with
        METIS once per case (slow: minutes at ~100k DOFs). False records null.
    repeats : int
        Repeats behind each median.
    assembly_elements : int
        Element count of the stand-alone assembly benchmark (0 skips it).
    progress : callable or None
        Receives one line of text per measurement step.

    Returns
    -------
    dict
        ``machine``, ``linear_solver``, ``cases``, ``assembly_100k``, ``notes``
        and the run's settings.
    """
    progress = progress or (lambda *_: None)
    repeats = max(1, int(repeats))
    t_start = time.perf_counter()
    started = datetime.now(timezone.utc).astimezone().isoformat(timespec="seconds")
    result = {
        "machine": machine_info(),
        "date": started,
        "settings": {"dofs_targets": [int(t) for t in dofs_targets], "baseline": bool(baseline),
                     "repeats": repeats, "assembly_elements": int(assembly_elements),
                     "residual_tolerance": RESIDUAL_TOL},
        "linear_solver": None,
        "cases": [],
        "assembly_100k": None,
        "notes": NOTES,
    }
    # The process's first assembly (numba JIT or cache load) on a tiny mesh, so that it
    # neither pollutes the case timings nor raises the peak memory of the small cases;
    # the large assembly benchmark runs last for the same reason.
    jit = jit_warmup(progress)
    result["numba_first_call"] = jit
    for target in dofs_targets:
        case = benchmark_case(int(target), baseline=baseline, repeats=repeats, progress=progress)
        result["cases"].append(case)
        result["linear_solver"] = result["linear_solver"] or case["linear_solver"]
    if assembly_elements:
        result["assembly_100k"] = benchmark_assembly(assembly_elements, repeats=repeats,
                                                     progress=progress, jit=jit)
        result["assembly_100k"]["peak_memory_mb"] = peak_memory_mb()
    result["total_s"] = time.perf_counter() - t_start
    return result


def format_table(result: dict) -> str:
    """Human-readable summary of :func:`run_mechanics_benchmark`'s result."""
    def f(v, fmt):
        return "-" if v is None else format(v, fmt)

    m = result["machine"]
    lines = [f"machine: {m['cpu_model']}, {m['cores']} cores, {m['memory_gib']} GiB; python {m['python']}, "
             f"numpy {m['numpy']}, scipy {m['scipy']}, numba {m['numba']}, pypardiso {m['pypardiso']}, "
             f"mkl {m['mkl']}",
             f"linear solver: {result['linear_solver']}", ""]
    hdr = (f"{'dofs':>8} {'elems':>7} {'asm_s':>7} {'solve_s':>8} {'first_s':>8} {'spsolve_s':>9} "
           f"{'ratio':>7} {'metis_s':>8} {'unsym_s':>8} {'newton it':>10} {'peak_MB':>8}")
    lines += [hdr, "-" * len(hdr)]
    for c in result["cases"]:
        lines.append(
            f"{c['dofs']:>8} {c['elements']:>7} {f(c['assembly_s'], '.3f'):>7} {f(c['solve_s'], '.3f'):>8} "
            f"{f(c['solve_first_s'], '.3f'):>8} {f(c['baseline_superlu_solve_s'], '.2f'):>9} "
            f"{f(c['ratio_baseline_over_solver'], '.1f'):>7} {f(c['superlu_metis_solve_s'], '.2f'):>8} "
            f"{f(c['pardiso_unsymmetric_solve_s'], '.3f'):>8} "
            f"{','.join(map(str, c['newton_iterations'])):>10} {f(c['peak_memory_mb'], '.0f'):>8}")
        for key, label in (("baseline_superlu_error", "spsolve"), ("superlu_metis_error", "superlu-metis"),
                           ("pardiso_unsymmetric_error", "pardiso unsymmetric")):
            if c.get(key):
                lines.append(f"{'':>8} {label} failed: {c[key]}")
    a = result.get("assembly_100k")
    if a:
        lines += ["", f"assembly on {a['elements']} elements ({a['dofs']} DOFs): residual+tangent "
                  f"{a['residual_and_tangent_s']:.3f} s, residual only {a['residual_only_s']:.3f} s "
                  f"(medians), first call on that mesh {a['first_call_s']:.2f} s; process's first "
                  f"assembly {a['process_first_call_s']:.2f} s ({a['process_first_call_how']})"]
    return "\n".join(lines)


#: Name used by the CLI (``itkbiomech bench mechanics``).
format_mechanics_benchmark = format_table

