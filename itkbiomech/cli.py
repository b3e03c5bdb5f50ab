"""Command line: ``itkbiomech {demo,verify,bench} ...`` (also ``python -m itkbiomech``)."""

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


def _emit(args, out, formatter) -> int:
    text = _json(out)
    if args.out:
        with open(args.out, "w") as fh:
            fh.write(text + "\n")
    print(text if args.json else formatter(out))
    return 0


def cmd_bench(args) -> int:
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
        from .bench import format_contact_benchmark, run_contact_benchmark
        return _emit(args, run_contact_benchmark(n=16 if args.quick else 32, progress=_progress),
                     format_contact_benchmark)
    from .bench import run_mechanics_benchmark
    kwargs = {}
    if args.quick:
        kwargs.update(dofs_targets=(5_000, 25_000), repeats=2)
    if args.no_baseline:
        kwargs["baseline"] = False
    from .bench import format_mechanics_benchmark
    return _emit(args, run_mechanics_benchmark(progress=_progress, **kwargs), format_mechanics_benchmark)


def cmd_demo(args) -> int:
    print("itkbiomech demo: the study runner is not built yet, so the demo runs the mechanics "
          "verification suite (analytic and published benchmarks of the finite-element engine).",
          flush=True)
    return _run_verify("mechanics", args.json)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="itkbiomech", description=__doc__)
    p.add_argument("-v", "--verbose", action="count", default=0,
                   help="log each load step (-v) or every Newton iteration with its residual (-vv)")
    sub = p.add_subparsers(dest="command", required=True)

    d = sub.add_parser("demo", help="run the main job on the embedded digital phantom "
                                    "(for now: the mechanics verification)")
    d.add_argument("--json", action="store_true", help="print JSON instead of a table")
    d.set_defaults(func=cmd_demo)

    v = sub.add_parser("verify", help="verification against analytic and published results")
    v.add_argument("suite", choices=SUITES)
    v.add_argument("--json", action="store_true", help="print a JSON list of cases")
    v.add_argument("--case", action="append", help="run only this case (repeatable)")
    v.set_defaults(func=cmd_verify)

    b = sub.add_parser("bench", help="speed benchmarks (JSON with a baseline in the same run)")
    b.add_argument("suite", choices=BENCH_SUITES)
    b.add_argument("--json", action="store_true", help="print only JSON")
    b.add_argument("--quick", action="store_true", help="small sizes only")
    b.add_argument("--no-baseline", action="store_true", help="skip the slow scipy SuperLU baseline")
    b.add_argument("--out", help="also write the JSON to this file")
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
