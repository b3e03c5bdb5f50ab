"""``itkbiomech diagnose``: a study folder's causes, extended model, gain and report."""

from __future__ import annotations

from ..diagnosis import diagnose
from .common import add_diagnosis_options, diagnosis_settings, output_folder, print_outcome, progress, report_errors

NAME = "diagnose"
HELP = "diagnose a study folder: causes, extended model, gain, report"


def add_arguments(dg) -> None:
    dg.add_argument("study", help="study folder (with study.toml)")
    dg.add_argument("--out", required=True, help="the folder for the summary, the report and its figures")
    add_diagnosis_options(dg)


def run(args) -> int:
    def diagnose_study():
        out = output_folder(args.out, kind="diagnosis", inputs=[args.study])
        d = diagnose(args.study, out, settings=diagnosis_settings(args), scheduler=args.scheduler or "local",
                     progress=progress, n_workers=args.workers, replace=args.force)
        print_outcome(d)
        return 0
    return report_errors(diagnose_study)
