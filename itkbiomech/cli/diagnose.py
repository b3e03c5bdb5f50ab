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
    from ..specimen.study import study_kind

    def diagnose_specimen():
        from ..specimen.diagnosis import diagnose_tests
        from ..specimen.report import write_specimen_report
        from ..specimen.study import read_specimen_study

        out = output_folder(args.out, kind="diagnosis", inputs=[args.study])
        study = read_specimen_study(args.study, allow_outside_paths=args.allow_outside_paths)
        d = diagnose_tests(study.tests, name=study.name, settings=study.settings, progress=progress)
        write_specimen_report(d, out, replace=args.force, command=f"itkbiomech diagnose {args.study}")
        claimed = ", ".join(c["name"] for c in d.claimed) or "nothing"
        print(f"{study.name}: claimed {claimed}; held-out RMS {d.baseline.heldout_rms_kpa:.3f} -> "
              f"{d.final.heldout_rms_kpa:.3f} kPa (p = {d.p_value:.2g}); report in {out / 'report.md'}")
        return 0

    def diagnose_study():
        if study_kind(args.study) == "specimen":
            return diagnose_specimen()
        out = output_folder(args.out, kind="diagnosis", inputs=[args.study])
        study = read_study(args.study, allow_outside_paths=args.allow_outside_paths)
        d = diagnose(study, out, settings=diagnosis_settings(args), scheduler=args.scheduler or "local",
                     progress=progress, n_workers=args.workers, replace=args.force)
        print_outcome(d)
        return 0
    return report_errors(diagnose_study)
