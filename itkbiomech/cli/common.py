"""What the commands share: strict JSON, progress on stderr, the error-to-exit-code rule, diagnosis options."""

from __future__ import annotations

import json
import sys

from ..diagnosis import DiagnosisSettings
from ..errors import InputError, SolverError

__all__ = ["to_json", "progress", "report_errors", "emit", "add_diagnosis_options", "diagnosis_settings",
           "print_outcome"]


def to_json(obj) -> str:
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


def progress(msg) -> None:
    """A progress line on stderr, so that stdout stays the result (a table or JSON)."""
    print(msg, file=sys.stderr, flush=True)


def report_errors(fn) -> int:
    """Run ``fn``; bad input (a study folder that cannot be used) ends with its message, not a traceback
    (exit 2); so does a simulation that fails (a Newton solve that does not converge: exit 1)."""
    try:
        return fn()
    except InputError as exc:
        print(f"itkbiomech: error: {exc}", file=sys.stderr)
        return 2
    except SolverError as exc:
        print(f"itkbiomech: simulation failed: {exc}", file=sys.stderr)
        return 1


def emit(args, out: dict, formatter) -> int:
    """Print a result as JSON (``--json``) or as ``formatter``'s table; ``--out FILE`` also writes the JSON."""
    text = to_json(out)
    if args.out:
        with open(args.out, "w") as fh:
            fh.write(text + "\n")
    print(text if args.json else formatter(out))
    return 0


def add_diagnosis_options(q) -> None:
    """The options of a diagnosis run (``diagnose`` and ``demo``)."""
    q.add_argument("--scheduler", help="Dask scheduler address (default: a local cluster)")
    q.add_argument("--workers", type=int, default=2, help="workers of the local cluster (default 2)")
    q.add_argument("--element-mm", type=float, help="model element edge (default 5 voxels)")
    q.add_argument("--no-mesh-check", action="store_true", help="skip the NCC mesh convergence check")
    q.add_argument("--max-causes", type=int, help="rungs of the model ladder (default 3; the small demo 1)")
    q.add_argument("--fit-evaluations", type=int,
                   help="objective evaluations of each least-squares fit (default 6)")


def diagnosis_settings(args):
    """:class:`~itkbiomech.diagnosis.DiagnosisSettings` from the diagnosis options (defaults where not given)."""
    kw = {}
    if getattr(args, "element_mm", None):
        kw["element_mm"] = args.element_mm
    if getattr(args, "no_mesh_check", False):
        kw["mesh_check"] = False
    if getattr(args, "max_causes", None):
        kw["max_causes"] = args.max_causes
    if getattr(args, "fit_evaluations", None) is not None:
        if args.fit_evaluations < 1:
            raise InputError(f"--fit-evaluations must be at least 1, got {args.fit_evaluations}")
        kw["fit_evaluations"] = args.fit_evaluations
    return DiagnosisSettings(**kw)


def print_outcome(d) -> None:
    """The lines a diagnosis ends with: where the report is, the claimed causes, the gain."""
    s = d.summary
    print(f"report: {d.out / 'report.html'} (summary.json, report.md beside it)")
    if not d.claimed:
        print("no cause claimed: the recorded model explains the data up to the noise floor "
              f"({s['noise_floor_mm']:.2f} mm)")
    for c in s["causes"]:
        if c["claimed"]:
            print(f"cause: {c['effect']} ({c['parameters']}): {c['evidence']}")
    g = s["gain"].get("block_matching")
    if g:
        print(f"gain: block matching {g['baseline_mean_mm']:.2f} -> {g['model_mean_mm']:.2f} mm (p = {g['p']:.2g}, "
              f"n = {g['n']})")
