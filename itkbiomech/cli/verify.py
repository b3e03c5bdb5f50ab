"""``itkbiomech verify SUITE``: the verification cases against closed forms, published values and ITK."""

from __future__ import annotations

import importlib

from ..verification import format_table
from .common import progress, report_errors, to_json

NAME = "verify"
HELP = "verification against analytic and published results"

#: suite -> (module, runner): each runner takes the case names (None for all) and ``progress=``.
SUITES = {
    "mechanics": ("itkbiomech.verification.mechanics", "run_mechanics_verification"),
    "contact": ("itkbiomech.verification.contact", "run_contact_verification"),
    "sensitivity": ("itkbiomech.verification.sensitivity", "run_sensitivity_verification"),
    "transforms": ("itkbiomech.verification.transforms", "run_transforms_verification"),
    "blockmatching": ("itkbiomech.verification.blockmatching", "run_blockmatching_verification"),
    "drr": ("itkbiomech.verification.drr", "run_drr_verification"),
}


def add_arguments(v) -> None:
    v.add_argument("suite", choices=tuple(SUITES))
    v.add_argument("--json", action="store_true", help="print a JSON list of cases")
    v.add_argument("--case", action="append", help="run only this case (repeatable)")


def run_suite(suite: str, as_json: bool, cases=None) -> int:
    """Run one suite's cases (all, or the named ones); exit status 0 when every case passed."""
    module, runner = SUITES[suite]
    results = getattr(importlib.import_module(module), runner)(cases, progress=None if as_json else progress)
    if as_json:
        print(to_json([r.as_dict() for r in results]))
    else:
        print(format_table(results))
    return 0 if all(r.passed for r in results) else 1


def run(args) -> int:
    return report_errors(lambda: run_suite(args.suite, args.json, args.case or None))
