"""``itkbiomech bench SUITE``: speed benchmarks, each with its baseline measured in the same run."""

from __future__ import annotations

import importlib
import sys

from ..benchmarks.contact import CONTACT_CASES
from .common import emit, progress, report_errors

NAME = "bench"
HELP = "speed benchmarks (JSON with a baseline in the same run)"


def _mechanics(args) -> dict:
    kwargs = {}
    if args.quick:
        kwargs.update(dofs_targets=(5_000, 25_000), repeats=2)
    if args.no_baseline:
        kwargs["baseline"] = False
    return kwargs


def _contact(args) -> dict:
    return {"n": 16 if args.quick else 32, "phantom_repeats": 1 if args.quick else 3, "niftysim": not args.quick,
            "cases": tuple(args.case) if args.case else CONTACT_CASES}


def _quick(args) -> dict:
    return {"quick": args.quick}


def _diagnosis(args) -> dict:
    return {"quick": args.quick, "previous": not args.no_baseline}


#: suite -> (module, runner, formatter, keyword arguments from the command line)
SUITES = {
    "mechanics": ("itkbiomech.benchmarks.mechanics", "run_mechanics_benchmark", "format_mechanics_benchmark",
                  _mechanics),
    "contact": ("itkbiomech.benchmarks.contact", "run_contact_benchmark", "format_contact_benchmark", _contact),
    "transforms": ("itkbiomech.benchmarks.transforms", "run_transforms_benchmark", "format_transforms_benchmark",
                   _quick),
    "blockmatching": ("itkbiomech.benchmarks.blockmatching", "run_blockmatching_benchmark",
                      "format_blockmatching_benchmark", _quick),
    "drr": ("itkbiomech.benchmarks.drr", "run_drr_benchmark", "format_drr_benchmark", _quick),
    "specimen": ("itkbiomech.benchmarks.specimen", "run_specimen_benchmark", "format_specimen_benchmark", _quick),
    "diagnosis": ("itkbiomech.benchmarks.diagnosis", "run_diagnosis_benchmark", "format_diagnosis_benchmark",
                  _diagnosis),
    "unloading": ("itkbiomech.benchmarks.unloading", "run_unloading_benchmark", "format_unloading_benchmark",
                  _quick),
}


def add_arguments(b) -> None:
    b.add_argument("suite", choices=tuple(SUITES))
    b.add_argument("--json", action="store_true", help="print only JSON")
    b.add_argument("--quick", action="store_true", help="small sizes only")
    b.add_argument("--no-baseline", action="store_true",
                   help="skip the baseline (mechanics: scipy's SuperLU; diagnosis: the finite-difference Jacobians)")
    b.add_argument("--out", help="also write the JSON to this file")
    b.add_argument("--case", action="append", choices=CONTACT_CASES,
                   help="contact suite only: run only this case (repeatable; default all). niftysim needs the "
                        "shared data and is skipped with --quick; niftysim-replica runs only its float32 "
                        "replica, with double and with single-precision factors")


def run(args) -> int:
    if args.case and args.suite != "contact":
        print(f"error: --case picks cases of the contact suite, not of {args.suite!r}", file=sys.stderr)
        return 2
    module, runner, formatter, options = SUITES[args.suite]
    mod = importlib.import_module(module)
    return report_errors(lambda: emit(args, getattr(mod, runner)(progress=progress, **options(args)),
                                      getattr(mod, formatter)))
