"""Measured compression tests: reading the files, checking them, and the series curves.

Two layouts are read:

* the silicone database's files (``../shared/data/silicone_phantoms``): a
  metadata header (sample name, ``Cylinder Diameter: 50mm;``,
  ``Cylinder Height: 30mm;`` ...), then a CSV table whose columns name
  their units (``Compression (mm)``, ``Load (N)``, ``Engineering Stress
  (kPa)`` ...);
* any CSV with a header line, given the names of its displacement and force
  columns (units in brackets in the names, or given), and the specimen's
  dimensions.

Compression and force are stored positive (mm, N), whatever sign the file
uses. Every check names the file and the value that failed it.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from .model import Cylinder

#: Length and force units the columns may use, in mm and N.
LENGTH_UNITS = {"mm": 1.0, "m": 1e3, "cm": 10.0, "um": 1e-3, "µm": 1e-3}
FORCE_UNITS = {"N": 1.0, "kN": 1e3, "mN": 1e-3}
STRESS_UNITS = {"kPa": 1.0, "Pa": 1e-3, "MPa": 1e3, "N/mm^2": 1e3, "N/mm2": 1e3}

#: Fewest samples a curve may have.
MIN_SAMPLES = 10

#: A decrease of the compression larger than this fraction of its range is
#: an unloading (or a corrupt row), not jitter of the crosshead reading.
MONOTONIC_TOLERANCE = 1e-3

_UNIT = re.compile(r"[\(\[]\s*([^\)\]]+?)\s*[\)\]]")
_META = re.compile(r"^\s*(?P<key>[^:]+?)\s*:\s*(?P<value>[-+0-9.eE]+)\s*(?P<unit>[a-zA-Zµ]*)\s*;?\s*$")
_FILE = re.compile(r"^(?P<phantom>.+)_(?P<series>[A-Za-z])(?P<index>\d+)\.csv$")


@dataclass(frozen=True)
class CompressionTest:
    """One measured compression test of a cylindrical specimen.

    Attributes
    ----------
    name : str
        The test's name (the file's stem).
    series : str
        The series (casting) it belongs to, e.g. ``"A"``.
    specimen : Cylinder
    compression_mm, force_n : ndarray
        Plate travel (mm, >= 0, non-decreasing) and compressive force (N).
    source : str
        The file it was read from.
    """

    name: str
    series: str
    specimen: Cylinder
    compression_mm: np.ndarray
    force_n: np.ndarray
    source: str = ""

    @property
    def strain(self) -> np.ndarray:
        """Engineering compressive strain (compression / height), >= 0."""
        return self.compression_mm / self.specimen.height_mm

    @property
    def stress_kpa(self) -> np.ndarray:
        """Nominal compressive stress (force / reference area), kPa, >= 0."""
        return self.force_n / self.specimen.area_mm2 * 1e3


def _unit_of(column: str, table: dict, what: str, path) -> float:
    m = _UNIT.search(column)
    if m is None:
        raise InputError(f"{path}: column {column!r} names no unit; name it like '{what} (mm)' or give the unit")
    unit = m.group(1).strip()
    if unit not in table:
        raise InputError(f"{path}: column {column!r} has unit {unit!r}; expected one of {sorted(table)}")
    return table[unit]


def _find_column(columns, wanted: str | None, candidates, what: str, path) -> int:
    if wanted is not None:
        matches = [i for i, c in enumerate(columns) if c == wanted or re.split(r"[\(\[]", c)[0].strip() == wanted]
        if not matches:
            raise InputError(f"{path}: no column {wanted!r} for the {what}; the columns are {columns}")
        return matches[0]
    for i, c in enumerate(columns):
        if re.split(r"[\(\[]", c)[0].strip().lower() in candidates:
            return i
    raise InputError(f"{path}: no {what} column (looked for {sorted(candidates)}); the columns are {columns}. "
                     f"Name it with displacement_column= / force_column=")


def read_test(path, *, displacement_column: str | None = None, force_column: str | None = None,
              displacement_unit: str | None = None, force_unit: str | None = None,
              diameter_mm: float | None = None, height_mm: float | None = None,
              series: str | None = None, name: str | None = None) -> CompressionTest:
    """Read one compression test from a CSV file.

    Parameters
    ----------
    path : str or Path
    displacement_column, force_column : str, optional
        Column names (default: ``Compression``/``Displacement``/``Extension``
        and ``Load``/``Force``).
    displacement_unit, force_unit : str, optional
        Units, where the column names carry none (:data:`LENGTH_UNITS`,
        :data:`FORCE_UNITS`).
    diameter_mm, height_mm : float, optional
        The specimen, where the header does not give it (or to override it).
    series, name : str, optional
        Default: from a file name ``<phantom>_<series><k>.csv``, and its stem.

    Raises
    ------
    InputError
        Missing file, columns or dimensions; units that are unknown or
        disagree with the file's own derived columns (mixed units); empty,
        non-finite or non-monotonic curves.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"compression test {path} does not exist")
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except UnicodeDecodeError as err:
        raise InputError(f"{path} is not UTF-8 text ({err})") from None
    meta = {}
    header_row = None
    for i, line in enumerate(lines):
        if line.count(",") >= 1 and not _META.match(line):
            header_row = i
            break
        m = _META.match(line)
        if m:
            meta[m.group("key").strip().lower()] = (float(m.group("value")), m.group("unit"))
    if header_row is None:
        raise InputError(f"{path}: no CSV header line (comma-separated column names) found")
    columns = [c.strip() for c in lines[header_row].split(",")]
    rows = [ln for ln in lines[header_row + 1:] if ln.strip()]
    if len(rows) < MIN_SAMPLES:
        raise InputError(f"{path}: {len(rows)} data rows; a curve needs at least {MIN_SAMPLES}")
    try:
        data = np.array([[float(v) for v in ln.split(",")] for ln in rows])
    except ValueError:
        bad = next(k for k, ln in enumerate(rows) if not _is_numeric_row(ln))
        raise InputError(f"{path}: row {header_row + 2 + bad} is not numbers: {rows[bad][:80]!r}") from None
    if data.ndim != 2 or data.shape[1] != len(columns):
        raise InputError(f"{path}: rows do not have the {len(columns)} columns of the header {columns}")
    if not np.all(np.isfinite(data)):
        k = int(np.argwhere(~np.isfinite(data))[0, 0])
        raise InputError(f"{path}: row {header_row + 2 + k} holds a non-finite value")
    ic = _find_column(columns, displacement_column, {"compression", "displacement", "extension", "travel"},
                      "displacement", path)
    iforce = _find_column(columns, force_column, {"load", "force"}, "force", path)
    to_mm = LENGTH_UNITS[displacement_unit] if displacement_unit in LENGTH_UNITS else None
    if displacement_unit is not None and to_mm is None:
        raise InputError(f"displacement_unit {displacement_unit!r} is not one of {sorted(LENGTH_UNITS)}")
    to_n = FORCE_UNITS[force_unit] if force_unit in FORCE_UNITS else None
    if force_unit is not None and to_n is None:
        raise InputError(f"force_unit {force_unit!r} is not one of {sorted(FORCE_UNITS)}")
    to_mm = to_mm or _unit_of(columns[ic], LENGTH_UNITS, "Compression", path)
    to_n = to_n or _unit_of(columns[iforce], FORCE_UNITS, "Load", path)
    specimen = Cylinder(diameter_mm if diameter_mm is not None else _dimension(meta, "diameter", path),
                        height_mm if height_mm is not None else _dimension(meta, "height", path))
    c = data[:, ic] * to_mm
    f = data[:, iforce] * to_n
    # the database stores compression as positive travel and negative strain; some
    # machines record both negative: take the sign that makes the travel grow
    if c[-1] < c[0]:
        c = -c
    if np.median(f[len(f) // 2:]) < 0:
        f = -f
    c = c - c[0]
    span = c.max()
    if not span > 0:
        raise InputError(f"{path}: the compression never grows (range {span:g} mm)")
    drop = np.maximum.accumulate(c) - c
    if drop.max() > MONOTONIC_TOLERANCE * span:
        k = int(np.argmax(drop > MONOTONIC_TOLERANCE * span))
        raise InputError(f"{path}: the compression decreases by {drop.max():.4g} mm (row {header_row + 2 + k}); "
                         f"a loading curve must not decrease by more than {MONOTONIC_TOLERANCE:g} of its range "
                         f"(cut the unloading part)")
    if span >= specimen.height_mm:
        raise InputError(f"{path}: the compression reaches {span:.4g} mm, not less than the specimen's height "
                         f"{specimen.height_mm:g} mm: the specimen does not fit between the plates")
    _check_derived(columns, data, c, f, specimen, path)
    if name is None:
        name = path.stem
    if series is None:
        m = _FILE.match(path.name)
        series = m.group("series").upper() if m else "A"
    return CompressionTest(name, series, specimen, c, f, str(path))


def _is_numeric_row(line: str) -> bool:
    try:
        [float(v) for v in line.split(",")]
    except ValueError:
        return False
    return True


def _dimension(meta: dict, key: str, path) -> float:
    for k, (v, unit) in meta.items():
        if key in k:
            unit = unit or "mm"
            if unit not in LENGTH_UNITS:
                raise InputError(f"{path}: header {k!r} has unit {unit!r}; expected one of {sorted(LENGTH_UNITS)}")
            return v * LENGTH_UNITS[unit]
    raise InputError(f"{path}: the header gives no cylinder {key}; give {key}_mm=")


def _check_derived(columns, data, c, f, specimen: Cylinder, path) -> None:
    """Strain and stress columns, where present, must agree with travel / height and force / area."""
    late = slice(len(c) // 4, None)           # away from the noisy first samples
    for i, col in enumerate(columns):
        base = col.lower()
        if "engineering" in base and "strain" in base:
            ratio = np.median(np.abs(data[late, i]) / (c[late] / specimen.height_mm))
            what = "travel / height"
        elif "engineering" in base and "stress" in base:
            m = _UNIT.search(col)
            unit = m.group(1).strip() if m else "kPa"
            if unit not in STRESS_UNITS:
                raise InputError(f"{path}: column {col!r} has unit {unit!r}; expected one of {sorted(STRESS_UNITS)}")
            stress = np.abs(data[late, i]) * STRESS_UNITS[unit]
            ratio = np.median(stress / (f[late] / specimen.area_mm2 * 1e3))
            what = "force / area"
        else:
            continue
        if not math.isclose(ratio, 1.0, rel_tol=0.02):
            raise InputError(f"{path}: column {col!r} is {ratio:.4g} x the {what} of the compression and load "
                             f"columns with the header's specimen (D = {specimen.diameter_mm:g} mm, "
                             f"H = {specimen.height_mm:g} mm): mixed units or a wrong specimen size")


def read_phantom(folder) -> dict:
    """All tests of one phantom folder laid out as the database is.

    Returns ``{series: [CompressionTest, ...]}`` for the files
    ``<phantom>_<series><k>.csv`` (sorted by k).
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"phantom folder {folder} does not exist")
    out: dict = {}
    files = sorted(folder.glob("*.csv"))
    for p in files:
        m = _FILE.match(p.name)
        if m is None:
            continue
        out.setdefault(m.group("series").upper(), []).append((int(m.group("index")), read_test(p)))
    if not out:
        raise InputError(f"{folder} holds no test files named <phantom>_<series><k>.csv "
                         f"(found {[p.name for p in files][:5]})")
    return {s: [t for _, t in sorted(v, key=lambda kv: kv[0])] for s, v in sorted(out.items())}


@dataclass(frozen=True)
class SeriesCurve:
    """The mean stress-strain curve of a series on a common strain grid.

    Attributes
    ----------
    series : str
    strain : ndarray
        Engineering compressive strain samples (>= 0).
    stress_kpa, spread_kpa : ndarray
        Mean nominal stress of the series' tests and their standard deviation.
    n_tests : int
    specimen : Cylinder
    """

    series: str
    strain: np.ndarray
    stress_kpa: np.ndarray
    spread_kpa: np.ndarray
    n_tests: int
    specimen: Cylinder

    @property
    def stretch(self) -> np.ndarray:
        return 1.0 - self.strain

    @property
    def compression_mm(self) -> np.ndarray:
        return self.strain * self.specimen.height_mm


def series_curve(tests, strain_grid: np.ndarray) -> SeriesCurve:
    """Mean curve of ``tests`` (one series) at ``strain_grid``, within every test's range."""
    tests = list(tests)
    if not tests:
        raise InputError("a series needs at least one test")
    spec = tests[0].specimen
    for t in tests[1:]:
        if abs(t.specimen.diameter_mm - spec.diameter_mm) > 1e-9 or abs(t.specimen.height_mm - spec.height_mm) > 1e-9:
            raise InputError(f"series {tests[0].series}: {t.source} has specimen {t.specimen}, "
                             f"{tests[0].source} has {spec}; a series curve needs one specimen size")
    top = min(t.strain.max() for t in tests)
    grid = np.asarray(strain_grid, dtype=float)
    if grid.max() > top * (1 + 1e-9):
        raise InputError(f"series {tests[0].series}: strain grid reaches {grid.max():.4g}, beyond the shortest "
                         f"test's {top:.4g}")
    curves = np.array([np.interp(grid, *_increasing(t.strain, t.stress_kpa)) for t in tests])
    spread = curves.std(axis=0, ddof=1) if len(tests) > 1 else np.zeros(len(grid))
    return SeriesCurve(tests[0].series, grid, curves.mean(axis=0), spread, len(tests), spec)


def _increasing(x, y):
    """Samples with strictly increasing x (the first of repeated readings kept)."""
    keep = np.concatenate([[True], np.diff(np.maximum.accumulate(x)) > 0])
    return np.maximum.accumulate(x)[keep], y[keep]
