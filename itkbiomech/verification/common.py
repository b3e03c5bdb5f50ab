"""Result record and table formatting shared by the verification suites."""

from __future__ import annotations

import functools
import math
import time
from dataclasses import asdict, dataclass, field

from ..errors import InputError


@dataclass
class CaseResult:
    """One verification case.

    ``reference`` is a published or closed-form value, never the code's own
    earlier output; ``rel_error = |computed - reference| / |reference|``
    (for a zero reference, ``computed`` is itself the error measure and
    ``rel_error = computed``).
    """

    name: str
    reference: float
    computed: float
    rel_error: float
    dofs: int
    passed: bool
    unit: str = ""
    tolerance: float = 0.0
    description: str = ""
    seconds: float = 0.0
    details: dict = field(default_factory=dict)

    @classmethod
    def compare(cls, name, reference, computed, *, tolerance, dofs, unit="", description="", seconds=0.0,
                details=None):
        if reference == 0:
            rel = abs(computed)
        else:
            rel = abs(computed - reference) / abs(reference)
        ok = bool(math.isfinite(rel) and rel <= tolerance)
        return cls(name, float(reference), float(computed), float(rel), int(dofs), ok,
                   unit, float(tolerance), description, float(seconds), dict(details or {}))

    @classmethod
    def below(cls, name, bound, computed, *, dofs, unit="", description="", seconds=0.0, details=None):
        """A case that passes when ``computed < bound`` (an ordering or a ceiling).

        ``reference`` holds the bound and ``rel_error`` the ratio computed / bound.
        """
        ratio = computed / bound if bound else float("inf")
        ok = bool(math.isfinite(computed) and computed < bound)
        return cls(name, float(bound), float(computed), float(ratio), int(dofs), ok, unit, 1.0,
                   description, float(seconds), dict(details or {}))

    def as_dict(self) -> dict:
        d = asdict(self)
        d["passed"] = bool(d["passed"])
        for k in ("reference", "computed", "rel_error", "tolerance", "seconds"):
            d[k] = float(d[k])
        d["dofs"] = int(d["dofs"])
        return d


def format_table(results) -> str:
    """Human-readable table of :class:`CaseResult` rows."""
    head = f"{'case':<34} {'reference':>12} {'computed':>12} {'unit':<6} {'rel.err':>9} {'tol':>7} {'dofs':>7}  result"
    lines = [head, "-" * len(head)]
    for r in results:
        lines.append(
            f"{r.name:<34} {r.reference:>12.6g} {r.computed:>12.6g} {r.unit:<6} {r.rel_error:>9.2e} "
            f"{r.tolerance:>7.0e} {r.dofs:>7d}  {'PASS' if r.passed else 'FAIL'}")
    n_ok = sum(r.passed for r in results)
    lines.append(f"{n_ok} passed, {len(results) - n_ok} failed")
    return "\n".join(lines)


def run_cases(cases: dict, names=None, *, suite: str, progress=None):
    """Run the named cases of a suite (all by default) and return their CaseResults."""
    names = list(cases) if names is None else list(names)
    unknown = [n for n in names if n not in cases]
    if unknown:
        raise InputError(f"unknown {suite} verification cases {unknown}; known: {list(cases)}")
    out = []
    for name in names:
        if progress:
            progress(f"running {name} ...")
        out.append(cases[name]())
    return out


def timed(fn):
    """Decorator: set ``seconds`` on the CaseResult (or each of a list) a case returns."""
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        t0 = time.perf_counter()
        res = fn(*args, **kwargs)
        for r in (res if isinstance(res, list) else [res]):
            r.seconds = time.perf_counter() - t0
        return res
    return wrapper


def run_flat(cases: dict, names=None, *, suite: str, progress=None) -> list:
    """:func:`run_cases` with the lists of multi-result cases flattened."""
    out = []
    for r in run_cases(cases, names, suite=suite, progress=progress):
        out.extend(r if isinstance(r, list) else [r])
    return out
