"""``itkbiomech diagnose``: a study folder's causes, extended model, gain and report."""

from __future__ import annotations

from ..diagnosis import diagnose
from ..studies.folder import read_study
from .common import add_diagnosis_options, diagnosis_settings, output_folder, print_outcome, progress, report_errors

NAME = "diagnose"
HELP = "diagnose a study folder: causes, extended model, gain, report"


def add_arguments(dg) -> None:
    dg.add_argument("study", help="study folder (with study.toml)")
    dg.add_argument("--out", required=True, help="the folder for the summary, the report and its figures")
    dg.add_argument("--allow-outside-paths", action="store_true",
                    help="let study.toml name files outside the study folder (refused by default)")
    add_diagnosis_options(dg)


def run(args) -> int:
    def diagnose_study():
        out = output_folder(args.out, kind="diagnosis", inputs=[args.study])
        study = read_study(args.study, allow_outside_paths=args.allow_outside_paths)
        d = diagnose(study, out, settings=diagnosis_settings(args), scheduler=args.scheduler or "local",
                     progress=progress, n_workers=args.workers, replace=args.force)
        print_outcome(d)
        return 0
    return report_errors(diagnose_study)
