"""Command line: ``itkbiomech {demo,phantom,diagnose,verify,validate,bench} ...`` (also ``python -m itkbiomech``)."""

from __future__ import annotations

import argparse
import json
import logging
import sys


def _json(obj) -> str:
    """Strict JSON: NaN and infinity (a case that produced no number) become null."""
    def clean(v):
        if isinstance(v, float) and not (v == v and abs(v) != float("inf")):
            return None
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [clean(x) for x in v]
        return v
    return json.dumps(clean(obj), indent=2, allow_nan=False)


def _progress(msg):
    print(msg, file=sys.stderr, flush=True)


SUITES = ("mechanics", "contact", "transforms", "blockmatching", "drr")
BENCH_SUITES = ("mechanics", "contact", "transforms", "blockmatching", "drr")


def _run_verify(suite: str, as_json: bool, cases=None) -> int:
    from .verification import format_table
    if suite == "mechanics":
        from .verification.mechanics import run_mechanics_verification
        results = run_mechanics_verification(cases, progress=None if as_json else _progress)
    elif suite == "contact":
        from .verification.contact import run_contact_verification
        results = run_contact_verification(cases, progress=None if as_json else _progress)
    elif suite == "transforms":
        from .verification.transforms import run_transforms_verification
        results = run_transforms_verification(cases, progress=None if as_json else _progress)
    elif suite == "blockmatching":
        from .verification.blockmatching import run_blockmatching_verification
        results = run_blockmatching_verification(cases, progress=None if as_json else _progress)
    elif suite == "drr":
        from .verification.drr import run_drr_verification
        results = run_drr_verification(cases, progress=None if as_json else _progress)
    else:  # pragma: no cover - argparse restricts the choices
        raise SystemExit(f"unknown suite {suite!r}")
    if as_json:
        print(_json([r.as_dict() for r in results]))
    else:
        print(format_table(results))
    return 0 if all(r.passed for r in results) else 1


def cmd_verify(args) -> int:
    return _run_verify(args.suite, args.json, args.case or None)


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


def cmd_validate(args) -> int:
    from .validation.niftysim import run_niftysim_comparison

    elements = tuple(args.element) if args.element else ("tet4", "tet4-anp")
    # the explicit run always starts from rest: a start from NiftySim's state
    # is static only
    analyses = (tuple(args.analysis) if args.analysis
                else ("static",) if args.start == "niftysim" else ("static", "explicit"))
    coefficients = tuple(args.coefficients) if args.coefficients else ("exact", "float32")

    def run():
        out = run_niftysim_comparison(args.data, elements=elements, analyses=analyses,
                                      coefficients=coefficients, hex_element_mm=args.hex_mm, start=args.start,
                                      progress=_progress, solve_progress=not args.json, mesh_dir=args.meshes)
        _emit(args, out, format_niftysim_validation)
        # every run is reported; a failed one makes the exit status 1
        return 1 if any(r.get("status") == "failed" for r in out["runs"]) else 0

    return _report_errors(run)


def _emit(args, out, formatter) -> int:
    text = _json(out)
    if args.out:
        with open(args.out, "w") as fh:
            fh.write(text + "\n")
    print(text if args.json else formatter(out))
    return 0


def cmd_bench(args) -> int:
    if args.case and args.suite != "contact":
        print(f"error: --case picks cases of the contact suite, not of {args.suite!r}", file=sys.stderr)
        return 2
    if args.suite == "blockmatching":
        from .bench_blockmatching import format_blockmatching_benchmark, run_blockmatching_benchmark
        return _emit(args, run_blockmatching_benchmark(quick=args.quick, progress=_progress),
                     format_blockmatching_benchmark)
    if args.suite == "drr":
        from .bench_drr import format_drr_benchmark, run_drr_benchmark
        return _emit(args, run_drr_benchmark(quick=args.quick, progress=_progress), format_drr_benchmark)
    if args.suite == "transforms":
        from .bench_transforms import format_transforms_benchmark, run_transforms_benchmark
        return _emit(args, run_transforms_benchmark(quick=args.quick, progress=_progress),
                     format_transforms_benchmark)
    if args.suite == "contact":
        from .bench import CONTACT_CASES, format_contact_benchmark, run_contact_benchmark
        return _emit(args, run_contact_benchmark(n=16 if args.quick else 32, progress=_progress,
                                                 phantom_repeats=1 if args.quick else 3,
                                                 niftysim=not args.quick,
                                                 cases=tuple(args.case) if args.case else CONTACT_CASES),
                     format_contact_benchmark)
    from .bench import run_mechanics_benchmark
    kwargs = {}
    if args.quick:
        kwargs.update(dofs_targets=(5_000, 25_000), repeats=2)
    if args.no_baseline:
        kwargs["baseline"] = False
    from .bench import format_mechanics_benchmark
    return _emit(args, run_mechanics_benchmark(progress=_progress, **kwargs), format_mechanics_benchmark)


def _settings(args):
    from .diagnosis import DiagnosisSettings
    from .errors import InputError

    kw = {}
    if getattr(args, "element_mm", None):
        kw["element_mm"] = args.element_mm
    if getattr(args, "no_mesh_check", False):
        kw["mesh_check"] = False
    if getattr(args, "max_causes", None):
        kw["max_causes"] = args.max_causes
    if getattr(args, "fit_evaluations", None) is not None:
        if args.fit_evaluations < 1:
            raise InputError(f"--fit-evaluations must be at least 1, got {args.fit_evaluations}")
        kw["fit_evaluations"] = args.fit_evaluations
    return DiagnosisSettings(**kw)


def _report_errors(fn):
    """Bad input (a study folder that cannot be used) ends with its message, not a traceback
    (exit 2); so does a simulation that fails (a Newton solve that does not converge: exit 1)."""
    from .errors import InputError, SolverError

    try:
        return fn()
    except InputError as exc:
        print(f"itkbiomech: error: {exc}", file=sys.stderr)
        return 2
    except SolverError as exc:
        print(f"itkbiomech: simulation failed: {exc}", file=sys.stderr)
        return 1


def cmd_phantom(args) -> int:
    from .studies.phantoms import generate_phantom

    def run():
        study, truth = generate_phantom(args.out, kind=args.kind, effect=args.effect, seed=args.seed, size=args.size,
                                        wall=args.wall, anatomy=args.anatomy, data_dir=args.data, progress=_progress,
                                        level=args.level)
        print(f"study folder written to {args.out} (truth in {args.out}/truth/truth.json)")
        return 0
    return _report_errors(run)


def cmd_diagnose(args) -> int:
    from .diagnosis import diagnose

    def run():
        d = diagnose(args.study, args.out, settings=_settings(args), scheduler=args.scheduler or "local",
                     progress=_progress, n_workers=args.workers)
        _print_outcome(d)
        return 0
    return _report_errors(run)


def _print_outcome(d):
    s = d.summary
    print(f"report: {d.out / 'report.html'} (summary.json, report.md beside it)")
    if not d.claimed:
        print("no cause claimed: the recorded model explains the data up to the noise floor "
              f"({s['noise_floor_mm']:.2f} mm)")
    for c in s["causes"]:
        if c["claimed"]:
            print(f"cause: {c['effect']} ({c['parameters']}): {c['evidence']}")
    g = s["gain"].get("block_matching")
    if g:
        print(f"gain: block matching {g['baseline_mean_mm']:.2f} -> {g['model_mean_mm']:.2f} mm (p = {g['p']:.2g}, "
              f"n = {g['n']})")


def cmd_demo(args) -> int:
    """The main job: a phantom study with a hidden effect, its diagnosis and the report."""
    from pathlib import Path

    from .diagnosis import diagnose
    from .studies.phantoms import generate_phantom

    out = Path(args.out)
    study_dir = out / "study"
    what = {"compression": "compression phantom", "chest-wall": "prone-to-supine phantom"}.get(args.kind, args.kind)
    if args.anatomy == "breast-ct":
        what += " of the real breast CT"
    print(f"itkbiomech demo: a {args.size} {what} with a hidden effect (seed {args.seed}); the "
          "diagnosis does not know which. Study in", study_dir, flush=True)

    if args.size == "small" and not args.max_causes:
        # one rung keeps the default demo inside 10 minutes on 2 cores; the
        # full size (and `diagnose`) climb the ladder while the gain holds
        args.max_causes = 1

    def run():
        generate_phantom(study_dir, kind=args.kind, effect=args.effect, seed=args.seed, size=args.size,
                         anatomy=args.anatomy, data_dir=args.data, progress=_progress, level=args.level)
        d = diagnose(study_dir, out / "diagnosis", settings=_settings(args), scheduler=args.scheduler or "local",
                     progress=_progress, n_workers=args.workers)
        _print_outcome(d)
        import json as _j

        truth = _j.loads((study_dir / "truth" / "truth.json").read_text())
        print(f"hidden effect (from {study_dir / 'truth' / 'truth.json'}): {'+'.join(truth['effects'])} "
              f"{truth['parameters']}")
        return 0
    return _report_errors(run)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="itkbiomech", description=__doc__)
    p.add_argument("-v", "--verbose", action="count", default=0,
                   help="log each load step (-v) or every Newton iteration with its residual (-vv)")
    sub = p.add_subparsers(dest="command", required=True)

    def diag_options(q):
        q.add_argument("--scheduler", help="Dask scheduler address (default: a local cluster)")
        q.add_argument("--workers", type=int, default=2, help="workers of the local cluster (default 2)")
        q.add_argument("--element-mm", type=float, help="model element edge (default 5 voxels)")
        q.add_argument("--no-mesh-check", action="store_true", help="skip the NCC mesh convergence check")
        q.add_argument("--max-causes", type=int, help="rungs of the model ladder (default 3; the small demo 1)")
        q.add_argument("--fit-evaluations", type=int,
                       help="objective evaluations of each least-squares fit (default 6)")

    from .studies.phantoms import ANATOMIES, EFFECTS, SIZES

    def phantom_options(q):
        q.add_argument("--kind", default="compression",
                       help="compression (the phantom in the compression device) or chest-wall (prone to supine)")
        q.add_argument("--anatomy", choices=ANATOMIES, default="parametric",
                       help="the breast: the analytic half-ellipsoid (default) or, for the chest-wall kind, the "
                            "real prone breast CT of shared/data/breast_ct_compression")
        q.add_argument("--level", type=int, choices=range(1, 6), metavar="1-5",
                       help="compression kind: every target at the thesis' compression level 1-5 (AP 24, 29, 34, "
                            "37, 46 %%; CC 27, 32, 37, 39, 49 %%) instead of the size's default (small: AP 30 %%; "
                            "full: AP 37 %%, CC 49 %%)")
        q.add_argument("--data", help="the breast_ct_compression folder for --anatomy breast-ct (default "
                                      "../shared/data/breast_ct_compression beside the checkout, or "
                                      "$ITKBIOMECH_SHARED_DATA/breast_ct_compression)")

    d = sub.add_parser("demo", help="the main job: generate a phantom study with a hidden effect, diagnose it, "
                                    "write the report")
    d.add_argument("--out", default="itkbiomech-demo", help="output folder (default ./itkbiomech-demo)")
    d.add_argument("--size", choices=sorted(SIZES), default="small")
    d.add_argument("--effect", default="chest_wall_sliding",
                   help=f"the hidden effect: one of {', '.join(EFFECTS)} or several joined by '+'")
    d.add_argument("--seed", type=int, default=3, help="picks the anatomy and the effect size (default 3)")
    phantom_options(d)
    diag_options(d)
    d.set_defaults(func=cmd_demo)

    ph = sub.add_parser("phantom", help="write a digital-phantom study folder with a hidden effect")
    phantom_options(ph)
    ph.add_argument("--effect", default="none", help=f"one of {', '.join(EFFECTS)}, or several joined by '+'")
    ph.add_argument("--seed", type=int, default=0, help="picks the anatomy and the effect's size and location")
    ph.add_argument("--size", choices=sorted(SIZES), default="small")
    ph.add_argument("--wall", default="plane",
                    help="chest-wall kind: the plane x = 0 (default) or 'ribs', a curved rib surface "
                         "written as chest_wall.vtk")
    ph.add_argument("--out", required=True)
    ph.set_defaults(func=cmd_phantom)

    dg = sub.add_parser("diagnose", help="diagnose a study folder: causes, extended model, gain, report")
    dg.add_argument("study", help="study folder (with study.toml)")
    dg.add_argument("--out", required=True)
    diag_options(dg)
    dg.set_defaults(func=cmd_diagnose)

    v = sub.add_parser("verify", help="verification against analytic and published results")
    v.add_argument("suite", choices=SUITES)
    v.add_argument("--json", action="store_true", help="print a JSON list of cases")
    v.add_argument("--case", action="append", help="run only this case (repeatable)")
    v.set_defaults(func=cmd_verify)

    va = sub.add_parser("validate", help="cross-solver validation on real data (NiftySim's breast compression)")
    va.add_argument("case", choices=("niftysim",))
    va.add_argument("--data", help="the breast_ct_compression folder (default ../shared/data/breast_ct_compression "
                                   "beside the checkout, or $ITKBIOMECH_SHARED_DATA/breast_ct_compression)")
    va.add_argument("--element", action="append", choices=("tet4", "tet4-anp", "hex8", "tet10"),
                    help="tet4: NiftySim's mesh and element (like for like); tet4-anp: NiftySim's mesh with the "
                         "locking-free average-nodal-pressure tetrahedron; hex8: locking-free Q1/P0 mesh of the "
                         "label image; tet10: P2/P0 on NiftySim's mesh (about 400k DOF). Repeatable; default "
                         "tet4 and tet4-anp")
    va.add_argument("--analysis", action="append", choices=("static", "explicit"),
                    help="static: Newton's method on each --element; explicit: NiftySim's own scheme (central "
                         "differences with its time step, damping and load curves, kinematic plates) on its "
                         "tet4 mesh. Repeatable; default both")
    va.add_argument("--coefficients", action="append", choices=("exact", "float32"),
                    help="exact: the stated model; float32: with the springs that NiftySim's single-precision "
                         "update coefficients add (B + C - 1 != 0), statically on each --element and "
                         "explicitly on its tet4 mesh. Repeatable; default both")
    va.add_argument("--start", choices=("rest", "niftysim"), default="rest",
                    help="rest: the static runs ramp the loads and plates from the unloaded mesh (default); "
                         "niftysim: they start at NiftySim's final state with the full load, and Newton finds "
                         "the model's equilibrium nearest it (a check of a minute; static runs only, the "
                         "default --analysis becomes static)")
    va.add_argument("--hex-mm", type=float, default=3.3, help="element edge of the hex8 mesh, mm (default 3.3)")
    va.add_argument("--meshes", help="write niftysim_<element>[_explicit][_float32].vtu (displacements and the "
                                     "difference, mm) to this folder")
    va.add_argument("--json", action="store_true", help="print only JSON")
    va.add_argument("--out", help="also write the JSON to this file")
    va.set_defaults(func=cmd_validate)

    b = sub.add_parser("bench", help="speed benchmarks (JSON with a baseline in the same run)")
    b.add_argument("suite", choices=BENCH_SUITES)
    b.add_argument("--json", action="store_true", help="print only JSON")
    b.add_argument("--quick", action="store_true", help="small sizes only")
    b.add_argument("--no-baseline", action="store_true", help="skip the slow scipy SuperLU baseline")
    b.add_argument("--out", help="also write the JSON to this file")
    b.add_argument("--case", action="append",
                   choices=("plates", "phantom", "niftysim", "niftysim-replica", "explicit"),
                   help="contact suite only: run only this case (repeatable; default all). niftysim needs the "
                        "shared data and is skipped with --quick; niftysim-replica runs only its float32 "
                        "replica, with double and with single-precision factors")
    b.set_defaults(func=cmd_bench)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    level = {0: logging.WARNING, 1: logging.INFO}.get(args.verbose, logging.DEBUG)
    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s", stream=sys.stderr)
    logging.getLogger("itkbiomech").setLevel(level)
    return int(args.func(args) or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
