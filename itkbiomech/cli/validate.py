"""``itkbiomech validate CASE``: validation on real data (NiftySim's breast compression, silicone compression tests,
prone-to-supine landmarks in volunteers, a real mammogram)."""

from __future__ import annotations

from ..validation.niftysim import format_niftysim_validation, run_niftysim_comparison
from .common import emit, output_folder, positive_mm, progress, report_errors

NAME = "validate"
HELP = ("validation on real data (niftysim: NiftySim's breast compression; silicone: measured compression tests; "
        "prone-supine: measured landmark motion in volunteers; digibreast: a measured CC mammogram and its "
        "breast mesh)")


def add_arguments(va) -> None:
    va.add_argument("case", choices=("niftysim", "silicone", "prone-supine", "digibreast"))
    va.add_argument("--data", help="niftysim: the breast_ct_compression folder; silicone: the folder of phantom "
                                   "folders (<phantom>/<phantom>_A1.csv ...); prone-supine: the landmark table or "
                                   "its folder (landmarks.csv); digibreast: the folder with DigiBreast.mat and "
                                   "DigiBreast_source.mat. Default ../shared/data/<folder> "
                                   "beside the checkout, or under $ITKBIOMECH_SHARED_DATA")
    va.add_argument("--phantom", action="append",
                    help="silicone: only this phantom folder (repeatable; default all)")
    va.add_argument("--reports", help="silicone: write each phantom's report (summary.json, report.md, figures, "
                                      "FE checks) to REPORTS/<phantom>")
    va.add_argument("--force", action="store_true", help="silicone: replace previous reports in --reports")
    va.add_argument("--report", help="prone-supine, digibreast: write the report (summary.json, report.md, figures) "
                                     "here; prone-supine keeps the twin's response grid there too, and a rerun "
                                     "with the same inputs reads it back instead of solving")
    va.add_argument("--element-mm", type=positive_mm, default=15.0,
                    help="prone-supine: element edge of the twin at its median depth, mm (default 15)")
    va.add_argument("--no-checks", action="store_true",
                    help="prone-supine: skip the direct FE checks of the grid's interpolation and of the mesh; "
                         "digibreast: skip the projector check")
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
    va.add_argument("--hex-mm", type=positive_mm, default=3.3, help="element edge of the hex8 mesh, mm (default 3.3)")
    va.add_argument("--meshes", help="write niftysim_<element>[_explicit][_float32].vtu (displacements and the "
                                     "difference, mm) to this folder")
    va.add_argument("--json", action="store_true", help="print only JSON")
    va.add_argument("--out", help="also write the JSON to this file")


def run(args) -> int:
    if args.case == "silicone":
        return _silicone(args)
    if args.case == "prone-supine":
        return _prone_supine(args)
    if args.case == "digibreast":
        return _digibreast(args)
    elements = tuple(args.element) if args.element else ("tet4", "tet4-anp")
    # the explicit run always starts from rest: a start from NiftySim's state
    # is static only
    analyses = (tuple(args.analysis) if args.analysis
                else ("static",) if args.start == "niftysim" else ("static", "explicit"))
    coefficients = tuple(args.coefficients) if args.coefficients else ("exact", "float32")

    def validate():
        out = run_niftysim_comparison(args.data, elements=elements, analyses=analyses,
                                      coefficients=coefficients, hex_element_mm=args.hex_mm, start=args.start,
                                      progress=progress, solve_progress=not args.json, mesh_dir=args.meshes)
        emit(args, out, format_niftysim_validation)
        # every run is reported; a failed one makes the exit status 1
        return 1 if any(r.get("status") == "failed" for r in out["runs"]) else 0

    return report_errors(validate)


def _silicone(args) -> int:
    from ..validation.silicone import format_silicone_validation, run_silicone_validation

    def validate():
        reports = output_folder(args.reports, kind="reports") if args.reports else None
        out = run_silicone_validation(args.data, phantoms=args.phantom, reports=reports, replace=args.force,
                                      progress=progress)
        return emit(args, out, format_silicone_validation)

    return report_errors(validate)


def _prone_supine(args) -> int:
    from ..population.twin import TwinSettings
    from ..validation.prone_supine import format_prone_supine_validation, run_prone_supine_validation

    def validate():
        out = run_prone_supine_validation(args.data, out=args.report, progress=progress, checks=not args.no_checks,
                                          twin_settings=TwinSettings(element_mm=args.element_mm))
        return emit(args, out, format_prone_supine_validation)

    return report_errors(validate)


def _digibreast(args) -> int:
    from ..validation.digibreast import digibreast_data_dir, format_digibreast_validation, run_digibreast_validation

    def validate():
        data = args.data or digibreast_data_dir()
        report = output_folder(args.report, kind="report", inputs=(data,)) if args.report else None
        out = run_digibreast_validation(args.data, out=report, progress=progress, checks=not args.no_checks)
        return emit(args, out, format_digibreast_validation)

    return report_errors(validate)
