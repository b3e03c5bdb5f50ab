"""``itkbiomech register``: the thesis' registration ladder (FEM, FFD, FEM+FFD) on a study, as files other tools load."""

from __future__ import annotations

from pathlib import Path

from ..ladder import METHODS, MODELS, LadderSettings, register_study
from ..ladder.report import ladder_table
from ..studies.folder import read_study
from .common import count, output_folder, positive_mm, progress, report_errors

NAME = "register"
HELP = "register a study's source to its targets by FEM, FFD and FEM+FFD: transforms, measures, report"


def add_arguments(q) -> None:
    q.add_argument("study", help="study folder (with study.toml)")
    q.add_argument("--out", required=True, help="the folder for the transforms, summary.json and the report")
    q.add_argument("--methods", default=",".join(METHODS),
                   help=f"comma-separated, some of {', '.join(METHODS)} (fem+ffd is hybrid); default all")
    q.add_argument("--model", default=None,
                   help=f"the FE model(s), comma-separated, some of {', '.join(MODELS)}: the study's recorded model, "
                        "the final model of --diagnosis (default: baseline, or baseline,diagnosed with --diagnosis)")
    q.add_argument("--diagnosis", help="the --out folder of `itkbiomech diagnose` on this study")
    q.add_argument("--truth", help="a folder with each target's exact pull-back field (a phantom's truth/ folder): "
                                   "every method is also measured against it")
    q.add_argument("--element-mm", type=positive_mm, help="model element edge, mm (default the diagnosis', "
                                                          "else 5 voxels)")
    q.add_argument("--block-mm", type=positive_mm, help="block-matching block edge, mm (default the diagnosis', "
                                                        "else 5 voxels)")
    q.add_argument("--ffd-iterations", type=count(1),
                   help="iterations of every elastix stage (default the parameter files': 300 for the B-spline)")
    q.add_argument("--allow-outside-paths", action="store_true",
                   help="let study.toml name files outside the study folder (refused by default)")
    q.add_argument("--force", action="store_true", help="replace a previous result in --out")


def run(args) -> int:
    def register():
        inputs = [args.study] + ([args.diagnosis] if args.diagnosis else [])
        out = output_folder(args.out, kind="registrations", inputs=inputs)
        models = args.model or ("baseline,diagnosed" if args.diagnosis else "baseline")
        settings = LadderSettings(methods=args.methods, models=models, element_mm=args.element_mm,
                                  block_mm=args.block_mm, ffd_iterations=args.ffd_iterations)
        study = read_study(args.study, allow_outside_paths=args.allow_outside_paths)
        s = register_study(study, out, settings=settings, diagnosis=args.diagnosis, truth=args.truth,
                           progress=progress, replace=args.force)
        print(ladder_table(s))
        for t in s["targets"]:
            for h in t["hybrid_vs_fem"]:
                print(f"target {t['target']!r}: {h['hybrid']} is worse than {h['fem']} in "
                      f"{', '.join(h['worse_in']) or 'no region'}")
        for w in s["warnings"]:
            print(f"warning: {w}")
        print(f"report: {Path(out) / 'report.md'} (summary.json and the transforms beside it)")
        return 0
    return report_errors(register)
