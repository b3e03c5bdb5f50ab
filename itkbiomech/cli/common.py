"""What the commands share: strict JSON, progress on stderr, the error-to-exit-code rule, diagnosis options."""

from __future__ import annotations

import argparse
import math
import sys
import traceback
from pathlib import Path

from ..diagnosis import DiagnosisSettings
from ..errors import InputError, RegistrationError, SolverError
from ..results import strict_json

__all__ = ["EXIT_OK", "EXIT_DEFECT", "EXIT_BAD_INPUT", "EXIT_SIMULATION_FAILED", "to_json", "progress",
           "report_errors", "emit", "add_diagnosis_options", "diagnosis_settings", "print_outcome", "count",
           "positive_mm", "output_folder"]

#: Exit status: done.
EXIT_OK = 0
#: Exit status: a defect of itkbiomech (a traceback is printed; please report it).
EXIT_DEFECT = 1
#: Exit status: bad input (a study, an option or a file that cannot be used), with its message.
EXIT_BAD_INPUT = 2
#: Exit status: a simulation that failed (a Newton solve that did not converge), with the value or step, or an
#: elastix registration that failed, with the end of its log.
EXIT_SIMULATION_FAILED = 3


def to_json(obj) -> str:
    """Strict JSON: NaN and infinity (a case that produced no number) become null."""
    return strict_json(obj, indent=2)


def progress(msg) -> None:
    """A progress line on stderr, so that stdout stays the result (a table or JSON)."""
    print(msg, file=sys.stderr, flush=True)


def report_errors(fn) -> int:
    """Run ``fn`` and turn its failure into an exit status with a message.

    Bad input (a study folder, option or file that cannot be used) ends with
    its message and :data:`EXIT_BAD_INPUT`; a simulation that fails (a
    Newton solve that does not converge) or an elastix registration that
    fails, with its message and :data:`EXIT_SIMULATION_FAILED`; anything else is a defect: its
    traceback and :data:`EXIT_DEFECT`.
    """
    try:
        return fn()
    except InputError as exc:
        print(f"itkbiomech: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except SolverError as exc:
        print(f"itkbiomech: simulation failed: {exc}", file=sys.stderr)
        return EXIT_SIMULATION_FAILED
    except RegistrationError as exc:
        print(f"itkbiomech: registration failed: {exc}", file=sys.stderr)
        return EXIT_SIMULATION_FAILED
    except (KeyboardInterrupt, SystemExit):
        raise
    except Exception:
        traceback.print_exc()
        print("itkbiomech: internal error: this is a defect of itkbiomech, not of your input; please report it "
              "with the command line and the traceback above", file=sys.stderr)
        return EXIT_DEFECT


def count(minimum: int):
    """An argparse type: an integer of at least ``minimum``."""
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
        if v < minimum:
            raise argparse.ArgumentTypeError(f"must be at least {minimum}, got {v}")
        return v
    return parse


def positive_mm(text: str) -> float:
    """An argparse type: a finite length in mm above 0 and at most 1000."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a length in mm, got {text!r}") from None
    if not (math.isfinite(v) and 0 < v <= 1000):
        raise argparse.ArgumentTypeError(f"must be a length in mm above 0 and at most 1000, got {text}")
    return v


def output_folder(out, *, kind: str, inputs=()) -> Path:
    """Check ``--out`` before any work starts; returns it as a Path (created).

    Refused: an empty name, a path that is a file, an input folder or a
    folder inside one, and a folder that cannot be written. A previous
    result in it is the library's to refuse or replace (``replace=``).
    """
    if out is None or not str(out).strip():
        raise InputError(f"--out must name a folder for the {kind}, got {str(out)!r}")
    p = Path(out)
    if p.exists() and not p.is_dir():
        raise InputError(f"--out {p} is a file; give a folder for the {kind}")
    for src in inputs:
        s = Path(src).resolve()
        if p.resolve() == s or s in p.resolve().parents:
            raise InputError(f"--out {p} lies in the input folder {src}; write the {kind} elsewhere")
    try:
        p.mkdir(parents=True, exist_ok=True)
        probe = p / ".itkbiomech-write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as exc:
        raise InputError(f"--out {p} cannot be written: {exc}") from None
    return p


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
    q.add_argument("--workers", type=count(1), default=2, help="workers of the local cluster (default 2)")
    q.add_argument("--element-mm", type=positive_mm, help="model element edge, mm (default 5 voxels)")
    q.add_argument("--no-mesh-check", action="store_true", help="skip the NCC mesh convergence check")
    q.add_argument("--max-causes", type=count(1), help="rungs of the model ladder (default 3; the small demo 1)")
    q.add_argument("--fit-evaluations", type=count(1),
                   help="objective evaluations of each least-squares fit (default 6)")
    q.add_argument("--jacobian", choices=("tangent", "finite-difference"), default="tangent",
                   help="the fits' Jacobians: from the converged tangent (default) or by FE re-solves")
    q.add_argument("--screening", choices=("linearised", "fits"), default="linearised",
                   help="fit only the candidates whose tangent predicts a material gain (default), or fit all")
    q.add_argument("--force", action="store_true", help="replace a previous result in --out")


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
        kw["fit_evaluations"] = args.fit_evaluations
    if getattr(args, "jacobian", None):
        kw["jacobian"] = args.jacobian
    if getattr(args, "screening", None):
        kw["screening"] = args.screening
    return DiagnosisSettings(**kw)


def unexplained_line(un) -> str:
    """One line for ``summary["unexplained"]``: the error left, the floors, and whether a finer mesh could tell."""
    why = ("within the model mesh's extrapolated error, a finer model would tell" if un["verdict"] == "mesh"
           else "a model error that no candidate removes")
    return (f"the {un['model']} model misses by {un['mean_mm']:.2f} mm against {un['floor_mm']:.2f} mm of noise and "
            f"discretisation floors ({why}; extrapolated mesh error {un['mesh_error_mm']:.2f} mm); see the report")


def print_outcome(d) -> None:
    """The lines a diagnosis ends with: where the report is, the claimed causes, the gain."""
    s = d.summary
    print(f"report: {d.out / 'report.html'} (summary.json, report.md beside it)")
    un = s.get("unexplained")
    if not d.claimed:
        if un is None or un["explained"]:
            print("no cause claimed: the recorded model explains the data up to the noise and discretisation "
                  f"floors ({un['floor_mm'] if un else s['noise_floor_mm']:.2f} mm)")
        else:
            print("no cause claimed, but the data are not explained: " + unexplained_line(un))
    elif un is not None and not un["explained"]:
        print("left unexplained: " + unexplained_line(un))
    for c in s["causes"]:
        if c["claimed"]:
            print(f"cause: {c['effect']} ({c['parameters']}): {c['evidence']}")
    g = s["gain"].get("block_matching")
    if g:
        print(f"gain: block matching {g['baseline_mean_mm']:.2f} -> {g['model_mean_mm']:.2f} mm (p = {g['p']:.2g}, "
              f"n = {g['n']})")
