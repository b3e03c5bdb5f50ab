"""Specimen-test study folders: ``study.toml`` of kind ``"specimen"``.

A study of a mechanical test names the specimen, the plates, the measured
curves and the priors::

    [study]
    name = "EF10_100T"
    kind = "specimen"

    [specimen]
    shape = "cylinder"
    diameter_mm = 50.0
    height_mm = 30.0

    [plates]
    gap_mm = 30.0                  # optional: the plates' separation at the start
    friction_grid = [0.3, 10.0]    # optional: the plate_friction candidate's coefficients

    [priors]                       # optional
    laws = ["yeoh-3", "ogden-2"]   # the material_law candidate's laws (default all)
    effects = ["material_law", "plate_friction"]
    small_strain = 0.10            # the baseline's fit range

    [[tests]]
    file = "EF10_100T_A1.csv"      # the database's files as they are, or any CSV ...
    series = "A"                   # the casting (default: from the file name)
    displacement_column = "Compression (mm)"   # optional, for other CSV files
    force_column = "Load (N)"

``itkbiomech diagnose STUDY --out DIR`` reads it with :func:`read_specimen_study`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

from ..errors import InputError
from .data import read_test
from .diagnosis import EFFECTS, SpecimenSettings
from .fit import LAW_VARIANTS
from .model import Cylinder


@dataclass(frozen=True)
class SpecimenStudy:
    """A read specimen study: its name, specimen, tests by series and diagnosis settings."""

    root: Path
    name: str
    specimen: Cylinder
    tests: dict
    settings: SpecimenSettings


def study_kind(folder) -> str | None:
    """The ``[study].kind`` of a folder's ``study.toml`` (None where there is none)."""
    f = Path(folder) / "study.toml"
    if not f.is_file():
        return None
    data = _load(f)
    st = data.get("study", {})
    return st.get("kind") if isinstance(st, dict) else None


def _load(f: Path) -> dict:
    try:
        import tomllib
    except ModuleNotFoundError:                  # pragma: no cover - Python 3.10
        import tomli as tomllib
    try:
        return tomllib.loads(f.read_text(encoding="utf-8"))
    except UnicodeDecodeError as exc:
        raise InputError(f"{f} is not UTF-8 text ({exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{f} is not valid TOML: {exc}") from None


def _keys(table: dict, allowed: set, where: str) -> None:
    extra = sorted(set(table) - allowed)
    if extra:
        raise InputError(f"{where}: unknown keys {extra}; allowed are {sorted(allowed)}")


def _number(table: dict, key: str, where: str, *, default=None, positive: bool = True) -> float | None:
    if key not in table:
        if default is None:
            raise InputError(f"{where} needs {key}")
        return default
    v = table[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or (positive and v <= 0):
        raise InputError(f"{where}.{key} must be a {'positive ' if positive else ''}number, got {v!r}")
    return float(v)


def read_specimen_study(folder, *, allow_outside_paths: bool = False) -> SpecimenStudy:
    """Read and check a specimen study folder (see the module docstring).

    Raises
    ------
    InputError
        Unknown keys, wrong types, a specimen that does not fit between the
        plates, missing or bad test files (named), fewer than two series.
    """
    root = Path(folder)
    f = root / "study.toml"
    if not f.is_file():
        raise InputError(f"no study.toml in {root}")
    data = _load(f)
    _keys(data, {"study", "specimen", "plates", "priors", "tests"}, str(f))
    st = data.get("study", {})
    _keys(st, {"name", "kind"}, "[study]")
    if st.get("kind") != "specimen":
        raise InputError(f"{f}: [study].kind must be 'specimen' for a specimen study, got {st.get('kind')!r}")
    name = st.get("name")
    if not isinstance(name, str) or not name.strip():
        raise InputError(f"[study].name must be a non-empty string, got {name!r}")
    sp = data.get("specimen")
    if not isinstance(sp, dict):
        raise InputError(f"{f} needs a [specimen] table (shape, diameter_mm, height_mm)")
    _keys(sp, {"shape", "diameter_mm", "height_mm"}, "[specimen]")
    if sp.get("shape", "cylinder") != "cylinder":
        raise InputError(f"[specimen].shape must be 'cylinder' (the only specimen modelled), got {sp.get('shape')!r}")
    specimen = Cylinder(_number(sp, "diameter_mm", "[specimen]"), _number(sp, "height_mm", "[specimen]"))
    plates = data.get("plates", {})
    if not isinstance(plates, dict):
        raise InputError("[plates] must be a table")
    _keys(plates, {"gap_mm", "friction_grid"}, "[plates]")
    gap = _number(plates, "gap_mm", "[plates]", default=specimen.height_mm)
    if gap < specimen.height_mm - 1e-9:
        raise InputError(f"[plates].gap_mm = {gap:g} is less than the specimen's height {specimen.height_mm:g} mm: "
                         f"the specimen does not fit between the plates")
    kw = {}
    if "friction_grid" in plates:
        grid = plates["friction_grid"]
        if not isinstance(grid, list) or not grid or any(isinstance(v, bool) or not isinstance(v, (int, float))
                                                        for v in grid):
            raise InputError(f"[plates].friction_grid must be a list of numbers, got {grid!r}")
        kw["friction_grid"] = tuple(float(v) for v in grid)
    pr = data.get("priors", {})
    if not isinstance(pr, dict):
        raise InputError("[priors] must be a table")
    _keys(pr, {"laws", "effects", "small_strain"}, "[priors]")
    for key, allowed in (("laws", tuple(LAW_VARIANTS)), ("effects", EFFECTS)):
        if key in pr:
            v = pr[key]
            if not isinstance(v, list) or not v or any(x not in allowed for x in v):
                raise InputError(f"[priors].{key} must be a non-empty list of {list(allowed)}, got {v!r}")
            kw[key] = tuple(v)
    if "small_strain" in pr:
        kw["small_strain"] = _number(pr, "small_strain", "[priors]")
    settings = SpecimenSettings(**kw)
    rows = data.get("tests")
    if not isinstance(rows, list) or not rows:
        raise InputError(f"{f} needs [[tests]] entries (file = ...)")
    tests: dict = {}
    for i, t in enumerate(rows, start=1):
        where = f"[[tests]] #{i}"
        if not isinstance(t, dict):
            raise InputError(f"{where} must be a table")
        _keys(t, {"file", "series", "displacement_column", "force_column", "displacement_unit", "force_unit"},
              where)
        if not isinstance(t.get("file"), str):
            raise InputError(f"{where} needs file = \"...\"")
        p = (root / t["file"]).resolve()
        if not allow_outside_paths and root.resolve() not in p.parents:
            raise InputError(f"{where}: {t['file']!r} lies outside the study folder (allow it with "
                             f"--allow-outside-paths)")
        test = read_test(p, displacement_column=t.get("displacement_column"), force_column=t.get("force_column"),
                         displacement_unit=t.get("displacement_unit"), force_unit=t.get("force_unit"),
                         diameter_mm=specimen.diameter_mm, height_mm=specimen.height_mm,
                         series=t.get("series"))
        tests.setdefault(test.series, []).append(test)
    if len(tests) < 2:
        raise InputError(f"{f}: the tests form {len(tests)} series ({sorted(tests)}); the held-out gain needs two "
                         f"(give each test its series = \"A\" / \"B\")")
    return SpecimenStudy(root, name.strip(), specimen, tests, dataclasses.replace(settings))
