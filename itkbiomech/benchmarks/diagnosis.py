"""Speed of the diagnosis loop: the tangent's Jacobians beside the finite-difference ones, in one process.

Each case generates its digital phantom once, then diagnoses it twice in
this process with the same settings: with the fits' Jacobians from the
converged tangent and the linearised screening
(``DiagnosisSettings(jacobian="tangent", screening="linearised")``, the
defaults), and with forward differences of FE re-solves and a full fit of
every fitted candidate (``jacobian="finite-difference", screening="fits"``)
and the previous Newton iteration of every FE solve (``PREVIOUS_NEWTON``: the
geometric pressure in the tangent, the earlier step growth), the method
before. Both run in process (``scheduler="sync"``), so that neither
pays a cluster's start-up and the two walls compare the loop's work. The
counts (FE solves, back-substitutions, Newton iterations) are those of the
screening and fitting rounds; the baseline, its floors and the final
measurement are the same in both.
"""

from __future__ import annotations

import dataclasses
import tempfile
import time
from pathlib import Path

from ..diagnosis import DiagnosisSettings, diagnose
from ..errors import InputError
from ..model.solve import newton_overrides
from ..studies.phantoms import PhantomSpec, breast_ct_file, generate_phantom
from .common import machine_info, peak_memory_mb
from .contact import PREVIOUS_NEWTON

#: name -> (:class:`PhantomSpec` fields, diagnosis settings, what it stands for); the first is the
#: default ``itkbiomech demo``. The specs are made when a case runs (the breast CT's checks the shared data).
CASES = {
    "demo": (dict(kind="compression", effect="plate_pose", seed=3, truth="independent"),
             DiagnosisSettings(max_causes=1), "itkbiomech demo (compression phantom, small, one rung)"),
    "chest-wall-demo": (dict(kind="chest-wall", effect="chest_wall_sliding", seed=3),
                        DiagnosisSettings(max_causes=1), "itkbiomech demo --kind chest-wall"),
    "breast-ct": (dict(kind="chest-wall", effect="global_stiffness", seed=3, anatomy="breast-ct"),
                  DiagnosisSettings(max_causes=1), "the real breast CT on its chest wall, prone to supine, C1 hidden"),
}

#: The cases ``--quick`` runs.
QUICK = ("demo",)


def _loop_counts(summary: dict) -> dict:
    rounds = summary.get("rounds", [])
    claimed = [c for c in summary.get("causes", []) if c.get("claimed")]
    return {"fe_solves": sum(r.get("fe_solves", 0) for r in rounds),
            "back_substitutions": sum(r.get("back_substitutions", 0) for r in rounds),
            "newton_iterations": sum(r.get("newton_iterations", 0) for r in rounds),
            "loop_s": round(sum(r.get("seconds", 0.0) for r in rounds), 2),
            "claimed": [c["effect"] for c in claimed],
            "estimates": {c["effect"]: c["parameters"] for c in claimed},
            "intervals": {c["effect"]: {k: u["interval"] for k, u in (c.get("uncertainty") or {}).items()}
                          for c in claimed}}


def run_case(name: str, folder: Path, *, previous: bool = True, progress=None) -> dict:
    """One case: phantom, then the diagnosis with the tangent's Jacobians and (``previous``) with finite differences."""
    say = progress or (lambda m: None)
    spec, settings, what = CASES[name]
    study = folder / name / "study"
    t0 = time.perf_counter()
    generate_phantom(study, PhantomSpec(**spec), replace=True)
    out = {"name": name, "what": what, "phantom_s": round(time.perf_counter() - t0, 1)}
    runs = [("", "tangent", "linearised", {})]
    if previous:
        runs.append(("previous_", "finite-difference", "fits", PREVIOUS_NEWTON))
    for prefix, jac, screening, newton in runs:
        say(f"{name}: diagnosis with {jac} Jacobians, {screening} screening"
            + (", the previous Newton iteration" if newton else ""))
        t0 = time.perf_counter()
        with newton_overrides(**newton):
            d = diagnose(study, folder / name / f"diagnosis-{jac}", settings=dataclasses.replace(
                settings, jacobian=jac, screening=screening), scheduler="sync", replace=True)
        wall = time.perf_counter() - t0
        counts = _loop_counts(d.summary)
        out[prefix + "wall_s"] = round(wall, 1)
        for k, v in counts.items():
            out[prefix + k] = v
    if previous:
        out["ratio_wall"] = round(out["previous_wall_s"] / out["wall_s"], 2)
        out["ratio_loop"] = round(out["previous_loop_s"] / max(out["loop_s"], 1e-9), 2)
        out["ratio_fe_solves"] = round(out["previous_fe_solves"] / max(out["fe_solves"], 1), 2)
    return out


def run_diagnosis_benchmark(quick: bool = False, previous: bool = True, progress=None) -> dict:
    """The cases of :data:`CASES` (``quick``: :data:`QUICK`); the breast CT's is skipped without the shared data.

    Returns ``{"machine", "cases": [{"name", "wall_s", "fe_solves", "back_substitutions",
    "newton_iterations", "claimed", "previous_wall_s", "previous_fe_solves", "previous_claimed", ...}],
    "skipped", "peak_memory_mb"}``.
    """
    names = list(QUICK if quick else CASES)
    skipped = []
    if "breast-ct" in names:
        try:
            breast_ct_file()
        except InputError as exc:
            names.remove("breast-ct")
            skipped.append({"name": "breast-ct", "why": str(exc)})
    cases = []
    with tempfile.TemporaryDirectory(prefix="itkbiomech-bench-diagnosis-") as tmp:
        for name in names:
            cases.append(run_case(name, Path(tmp), previous=previous, progress=progress))
    return {"machine": machine_info(), "cases": cases, "skipped": skipped, "peak_memory_mb": peak_memory_mb()}


def format_diagnosis_benchmark(result: dict) -> str:
    """A table of the cases: wall, loop and counts with the tangent's Jacobians and the previous method."""
    lines = [f"{'case':<17} {'wall s':>8} {'prev s':>8} {'ratio':>6} {'loop s':>7} {'prev':>7} {'solves':>7} "
             f"{'prev':>5} {'back':>5} {'Newton':>7} {'prev':>6}  claimed (previous)"]
    for c in result["cases"]:
        lines.append(f"{c['name']:<17} {c['wall_s']:>8.1f} {c.get('previous_wall_s', float('nan')):>8.1f} "
                     f"{c.get('ratio_wall', float('nan')):>6.2f} {c['loop_s']:>7.1f} "
                     f"{c.get('previous_loop_s', float('nan')):>7.1f} {c['fe_solves']:>7d} "
                     f"{c.get('previous_fe_solves', -1):>5d} {c['back_substitutions']:>5d} "
                     f"{c['newton_iterations']:>7d} {c.get('previous_newton_iterations', -1):>6d}  "
                     f"{','.join(c['claimed']) or '-'} ({','.join(c.get('previous_claimed', [])) or '-'})")
    for s in result.get("skipped", []):
        lines.append(f"{s['name']}: skipped ({s['why']})")
    return "\n".join(lines)
