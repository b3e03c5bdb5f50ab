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
import os
import platform
import resource
import statistics
import sys
import time
from datetime import datetime, timezone

import numpy as np
import scipy.sparse as sp

from .errors import InputError

RESIDUAL_TOL = 1e-8

#: Block dimensions (m) and material of the benchmark cases.
BLOCK_SIZE = (0.1, 0.1, 0.05)
C1 = 1000.0
DENSITY = 1000.0
GRAVITY = (0.0, 0.0, -9.81)


# ----------------------------------------------------------------- helpers
def _version(dist: str):
    try:
        from importlib.metadata import version
        return version(dist)
    except Exception:
        return None


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _memory_gib():
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemTotal:"):
                    return round(int(line.split()[1]) / 1024 ** 2, 1)
    except OSError:
        pass
    try:
        return round(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 1024 ** 3, 1)
    except (ValueError, OSError, AttributeError):
        return None


def machine_info() -> dict:
    """CPU, memory, library versions and thread settings of this process."""
    import numba
    import scipy

    try:
        affinity = len(os.sched_getaffinity(0))
    except AttributeError:
        affinity = None
    env_names = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS",
                 "NUMBA_NUM_THREADS", "MKL_THREADING_LAYER", "OPENBLAS_CORETYPE",
                 "NUMBA_THREADING_LAYER")
    try:
        numba_threads = int(numba.get_num_threads())
    except Exception:
        numba_threads = None
    return {
        "cpu_model": _cpu_model(),
        "cores": os.cpu_count(),
        "cores_available": affinity,
        "memory_gib": _memory_gib(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "numba": numba.__version__,
        "numba_threads": numba_threads,
        "pypardiso": _version("pypardiso"),
        "mkl": _version("mkl"),
        "pymetis": _version("pymetis"),
        "thread_env": {k: os.environ[k] for k in env_names if k in os.environ},
    }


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


def _median(xs):
    return float(statistics.median(xs)) if xs else None


def median_time(fn, repeats: int):
    """Run ``fn`` ``repeats`` times: (median seconds, all times, the last result)."""
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return float(statistics.median(times)), times, out


def _rel_residual(A, x, b) -> float:
    return float(np.linalg.norm(A @ x - b) / max(np.linalg.norm(b), 1e-300))


def _peak_memory_mb() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    # Linux reports KiB, macOS bytes
    return round(r / (1024.0 ** 2) if sys.platform == "darwin" else r / 1024.0, 1)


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
            for i in range(repeats):
                t0 = time.perf_counter()
                solver.factorize(A)
                x = solver.solve(b)
                out["times_s"].append(time.perf_counter() - t0)
            out["median_s"] = _median(out["times_s"])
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
    from .mechanics import kernels
    from .mechanics.assembly import Assembler
    from .mesh.generators import box_mesh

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
    from .mechanics.assembly import Assembler
    from .mesh.generators import box_mesh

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
    for i in range(repeats):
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
        "residual_and_tangent_s": _median(t_tan),
        "residual_only_s": _median(t_res),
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
    import scipy.sparse.linalg as spla

    from .mechanics import Gravity, NeoHookean, Problem, fixed, solve
    from .mechanics.assembly import Assembler
    from .mechanics.linear import LinearSolver, PardisoSolver, make_linear_solver
    from .mesh.generators import box_mesh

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
        "assembly_s": _median(t_asm),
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
    case["peak_memory_mb"] = _peak_memory_mb()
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
        result["assembly_100k"]["peak_memory_mb"] = _peak_memory_mb()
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


# ----------------------------------------------------------------------------- contact
def _plate_as_surface(z, normal_z, half, translation):
    """A square plate as two triangles (a RigidSurface), for the search-overhead comparison."""
    from .mechanics.surface import RigidSurface
    v = np.array([[-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]])
    t = np.array([[0, 1, 2], [0, 2, 3]]) if normal_z > 0 else np.array([[0, 2, 1], [0, 3, 2]])
    return RigidSurface(v, t, translation=translation)


def benchmark_plate_compression(n: int, *, master: str = "plate", progress=print) -> dict:
    """50 % compression of a quarter hemisphere (R = 50 mm) between frictionless plates."""
    from .mechanics import NeoHookean, NewtonSettings, Problem, fixed, solve
    from .mechanics.contact import Contact, Frictionless, RigidPlate
    from .mesh.generators import hemisphere_mesh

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
    progress(f"contact: 50% plate compression, {3 * mesh.n_nodes} DOF, master = {master} ...")
    t0 = time.perf_counter()
    sol = solve(prob, n_steps=10, settings=NewtonSettings(max_iterations=30))
    wall = time.perf_counter() - t0
    steps = [s for s in sol.steps if s.converged]
    return {
        "case": "hemisphere_plate_compression_50", "master": master, "dofs": 3 * mesh.n_nodes,
        "elements": mesh.n_elements, "wall_s": wall, "load_steps": len(steps),
        "failed_steps": int(sum(not s.converged for s in sol.steps)),
        "newton_iterations": int(sum(s.iterations for s in sol.steps)),
        "augmentations": int(sum(s.augmentations for s in sol.steps)),
        "assembly_s": float(sum(s.assembly_s for s in sol.steps)),
        "linear_solve_s": float(sum(s.solve_s for s in sol.steps)),
        "contact_search_s": float(sol.contact_seconds),
        "slave_nodes": int(sum(len(c["nodes"]) for c in sol.contact.values())),
        "max_penetration_over_travel": float(max(max(0.0, -c["gap"].min()) for c in sol.contact.values()) / travel),
        "peak_memory_mb": _peak_memory_mb(),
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
    import dataclasses

    from .model import baseline_spec, build_problem, model_mesh, solver_settings
    from .mechanics import solve
    from .studies.phantoms import recorded_setup

    study, labels, grid = recorded_setup(seed=0, size="small")
    mesh = model_mesh(labels, grid, element_mm, study.chest_wall)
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
    med = {k: _median([r[k] for r in runs]) for k in runs[0]}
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
    import dataclasses

    from .mechanics import NewtonSettings, solve
    from .mesh.io import read_niftysim_model
    from .validation import niftysim as nsim

    bad = [r for r in rows if r not in NIFTYSIM_ROWS]
    if bad or not rows:
        raise InputError(f"rows must be a non-empty selection of {NIFTYSIM_ROWS}, got {list(rows)}")
    d = nsim.default_data_dir()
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
            out[f"max_position_difference_{key}_mm"] = float(np.abs(a["positions"] - b["positions"]).max() * 1e3)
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
    from .mechanics import Gravity, NeoHookean, Problem, fixed
    from .mechanics.explicit import ExplicitSettings, critical_time_step, solve_explicit
    from .mesh.generators import box_mesh, tetrahedralize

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
        out[f"{name}_ms_per_step"] = _median(times)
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
        plate = benchmark_plate_compression(n, master="plate", progress=progress)
        surf = benchmark_plate_compression(n, master="surface", progress=progress)
        out.update(cases=[plate, surf], ratio_surface_over_plate_wall=surf["wall_s"] / plate["wall_s"],
                   ratio_surface_over_plate_contact_s=(surf["contact_search_s"]
                                                       / max(plate["contact_search_s"], 1e-12)))
    if "phantom" in cases:
        base = benchmark_phantom_compression(indefinite_shift=0.0, repeats=phantom_repeats, progress=progress)
        shifted = benchmark_phantom_compression(repeats=phantom_repeats, progress=progress)
        # the shift changes the path, not the equilibrium
        same = float(np.abs(base.pop("positions") - shifted.pop("positions")).max() * 1e3)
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
        lines.append(f"{'master':<8} {'dofs':>7} {'wall s':>8} {'steps':>5} {'newton':>6} {'assembly s':>10} "
                     f"{'solve s':>8} {'contact s':>9} {'pen/travel':>10}")
    for c in result["cases"]:
        lines.append(f"{c['master']:<8} {c['dofs']:>7} {c['wall_s']:>8.1f} {c['load_steps']:>5} "
                     f"{c['newton_iterations']:>6} {c['assembly_s']:>10.1f} {c['linear_solve_s']:>8.1f} "
                     f"{c['contact_search_s']:>9.2f} {c['max_penetration_over_travel']:>10.2e}")
    if result["cases"]:
        lines.append(f"surface / plate: wall x{result['ratio_surface_over_plate_wall']:.2f}, "
                     f"contact time x{result['ratio_surface_over_plate_contact_s']:.1f}")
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
