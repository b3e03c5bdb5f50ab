"""``itkbiomech diagnose``: a study folder's causes, extended model, gain and report."""

from __future__ import annotations

from ..diagnosis import diagnose
from .common import add_diagnosis_options, diagnosis_settings, print_outcome, progress, report_errors

NAME = "diagnose"
HELP = "diagnose a study folder: causes, extended model, gain, report"


def add_arguments(dg) -> None:
    dg.add_argument("study", help="study folder (with study.toml)")
    dg.add_argument("--out", required=True)
    add_diagnosis_options(dg)


def run(args) -> int:
    def diagnose_study():
        d = diagnose(args.study, args.out, settings=diagnosis_settings(args), scheduler=args.scheduler or "local",
                     progress=progress, n_workers=args.workers)
        print_outcome(d)
        return 0
    return report_errors(diagnose_study)
