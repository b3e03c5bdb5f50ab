#!/usr/bin/env python
"""Mechanics benchmark: assembly and sparse direct solver timings.

Thin wrapper around :func:`itkbiomech.benchmarks.mechanics.run_mechanics_benchmark` (the
same function behind ``itkbiomech bench mechanics``). Progress goes to
stderr; ``--json`` prints only the JSON result on stdout.

    python benchmarks/bench_mechanics.py                       # full run, table
    python benchmarks/bench_mechanics.py --quick               # 5k and 25k DOFs
    python benchmarks/bench_mechanics.py --out benchmarks/results_mechanics.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys

try:
    from itkbiomech.benchmarks.mechanics import format_table, run_mechanics_benchmark
except ImportError:  # run from a source checkout without installing
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    from itkbiomech.benchmarks.mechanics import format_table, run_mechanics_benchmark


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", action="store_true", help="print only the JSON result on stdout")
    ap.add_argument("--quick", action="store_true",
                    help="small run: targets 5k and 25k DOFs, 2 repeats (baselines still run)")
    ap.add_argument("--no-baseline", action="store_true",
                    help="skip the slow scipy spsolve and SuperLU-METIS baselines (recorded as null)")
    ap.add_argument("--out", metavar="FILE", help="also write the JSON result to FILE")
    ap.add_argument("--dofs", type=int, nargs="+", metavar="N", help="DOF targets (overrides --quick's)")
    ap.add_argument("--repeats", type=int, help="repeats behind each median (default 3, 2 with --quick)")
    args = ap.parse_args(argv)

    targets = (5_000, 25_000) if args.quick else (25_000, 60_000, 115_000)
    if args.dofs:
        targets = tuple(args.dofs)
    repeats = args.repeats or (2 if args.quick else 3)

    def progress(msg):
        print(msg, file=sys.stderr, flush=True)

    result = run_mechanics_benchmark(targets, baseline=not args.no_baseline, repeats=repeats,
                                     progress=progress)
    text = json.dumps(result, indent=2)
    if args.out:
        with open(args.out, "w") as fh:
            fh.write(text + "\n")
        progress(f"wrote {args.out}")
    if args.json:
        print(text)
    else:
        print(format_table(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
