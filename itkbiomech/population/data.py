"""Measured prone-to-supine landmark motion: reading the table and checking it.

The table is the one in ``../shared/data/prone_supine_landmarks``
(``landmarks.csv``): one row per landmark, with the volunteer, the breast
(``LB``/``RB``), the clock position, the prone and supine distances to the
nipple, the rib cage and the skin (mm), the sternum and nipple positions and
the landmark positions in prone (rigidly aligned on the rib cage) and in
supine (mm). Any CSV with the same column names reads the same way.

The frame is the one the rib-cage alignment gives: x towards the
volunteer's left, y posterior (from the nipples towards the spine), z
superior (towards the head): measured, the left nipples lie at x > 0 and
move +y from prone to supine, the superior sternum lies at the top. The
reader checks that orientation on the data and refuses a table that
contradicts it.
"""

from __future__ import annotations

import csv
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError

__all__ = ["LandmarkSet", "read_landmarks", "landmarks_file", "COLUMNS"]

#: The columns the reader needs (name in the file -> what it is).
COLUMNS = {
    "VL_ID": "volunteer",
    "Landmark name": "landmark name",
    "Landmark type": "landmark type",
    "landmark side (prone)": "breast (LB or RB)",
    "Time (prone)": "clock position in prone (h:mm, as seen facing the volunteer)",
    "Quadrant (prone)": "quadrant in prone (UO, UI, LO, LI or central)",
    "Distance to nipple (prone) [mm]": "prone distance to the nipple",
    "Distance to rib cage (prone) [mm]": "prone distance to the rib cage",
    "Distance to skin (prone) [mm]": "prone distance to the skin",
    "Distance to rib cage (supine) [mm]": "supine distance to the rib cage",
    "Distance to skin (supine) [mm]": "supine distance to the skin",
}
_XYZ = {
    "prone": "landmark ave prone transformed {}",
    "supine": "landmark ave supine {}",
    "sternum_prone": "sternum superior prone transformed {}",
    "sternum_supine": "sternum superior supine {}",
    "left_nipple_prone": "left nipple prone transformed {}",
    "right_nipple_prone": "right nipple prone transformed {}",
    "left_nipple_supine": "left nipple supine {}",
    "right_nipple_supine": "right nipple supine {}",
}
_VECTOR = "Landmark displacement vector v{}"
_OPTIONAL = {"BMI": "bmi", "ribcage error mean": "alignment_error_mm"}
#: Largest disagreement (mm) between the file's displacement vectors and supine - prone.
VECTOR_TOLERANCE_MM = 0.5
_CLOCK = re.compile(r"^\s*(\d{1,2})(?::(\d{1,2}))?\s*$")
QUADRANTS = ("UO", "UI", "LO", "LI", "central")


@dataclass(frozen=True)
class LandmarkSet:
    """Landmarks of several volunteers, prone and supine, in the rib-cage frame (mm).

    Attributes
    ----------
    volunteer, name, kind, side, quadrant : ndarray of str, shape (n,)
        ``side`` is ``"L"`` or ``"R"`` (the breast).
    clock_hours : ndarray (n,)
        Clock position in prone, hours (0-12, 12 at the top, as seen facing
        the volunteer: 3:00 is the volunteer's left); NaN for a landmark
        recorded as ``central`` (behind the nipple).
    prone_rib_mm, prone_skin_mm, prone_nipple_mm, supine_rib_mm, supine_skin_mm : ndarray (n,)
        Distances (mm) to the rib cage, the skin and the nipple.
    prone_mm, supine_mm : ndarray (n, 3)
        Landmark positions (mm).
    sternum_prone_mm : ndarray (n, 3)
        The superior sternum in prone (mm), per row.
    nipple_prone_mm, nipple_supine_mm : ndarray (n, 3)
        The nipple of the landmark's breast, prone and supine (mm).
    bmi, alignment_error_mm : ndarray (n,)
        NaN where the table has no such column.
    source : str
    """

    volunteer: np.ndarray
    name: np.ndarray
    kind: np.ndarray
    side: np.ndarray
    quadrant: np.ndarray
    clock_hours: np.ndarray
    prone_rib_mm: np.ndarray
    prone_skin_mm: np.ndarray
    prone_nipple_mm: np.ndarray
    supine_rib_mm: np.ndarray
    supine_skin_mm: np.ndarray
    prone_mm: np.ndarray
    supine_mm: np.ndarray
    sternum_prone_mm: np.ndarray
    nipple_prone_mm: np.ndarray
    nipple_supine_mm: np.ndarray
    bmi: np.ndarray
    alignment_error_mm: np.ndarray
    source: str = ""

    def __len__(self) -> int:
        return int(self.volunteer.size)

    @property
    def displacement_mm(self) -> np.ndarray:
        """Measured prone-to-supine displacement vectors (mm), shape (n, 3)."""
        return self.supine_mm - self.prone_mm

    @property
    def volunteers(self) -> list:
        """The volunteers, in the table's order."""
        return list(dict.fromkeys(self.volunteer.tolist()))

    def subset(self, mask) -> "LandmarkSet":
        """The landmarks where ``mask`` (bool (n,) or indices) holds."""
        m = np.asarray(mask)
        kw = {f: (getattr(self, f)[m] if isinstance(getattr(self, f), np.ndarray) else getattr(self, f))
              for f in self.__dataclass_fields__}
        return LandmarkSet(**kw)


def landmarks_file(path) -> Path:
    """The table: ``path`` itself when it names a file, else ``path / landmarks.csv``."""
    p = Path(path)
    return p / "landmarks.csv" if p.is_dir() or not p.suffix else p


def _clock(text: str, where: str) -> float:
    """Hours (0-12) of an ``h:mm`` clock position; NaN for ``central`` (behind the nipple)."""
    if (text or "").strip().lower() == "central":
        return math.nan
    m = _CLOCK.match(text or "")
    if not m:
        raise InputError(f"{where}: clock position {text!r} is not h:mm (e.g. 8:30)")
    h, mi = int(m.group(1)), int(m.group(2) or 0)
    if not (0 <= h <= 12 and 0 <= mi < 60):
        raise InputError(f"{where}: clock position {text!r} is outside 0:00-12:59")
    return (h % 12) + mi / 60.0


def _number(text, where: str, what: str, *, required: bool = True) -> float:
    try:
        v = float(text)
    except (TypeError, ValueError):
        v = math.nan
    if required and not math.isfinite(v):
        raise InputError(f"{where}: {what} is {text!r}, expected a number")
    return v


def read_landmarks(path, *, min_volunteers: int = 2, min_landmarks: int = 3) -> LandmarkSet:
    """Read and check a prone-to-supine landmark table.

    Parameters
    ----------
    path : path-like
        The CSV file, or the folder holding ``landmarks.csv`` (the shared
        data set: ``../shared/data/prone_supine_landmarks``).
    min_volunteers, min_landmarks : int
        Fewest volunteers and landmarks the table must hold (a line of
        displacement against depth, and a split by volunteer, need them).

    Raises
    ------
    InputError
        The file is missing; a column is missing; a landmark has no rib-cage
        distance (or another required number); a side, quadrant or clock
        value is unknown; the file's displacement vectors disagree with
        supine - prone; the axes contradict the rib-cage frame; too few
        landmarks or volunteers. The message names the file, the row and the
        volunteer.
    """
    f = landmarks_file(path)
    if not f.is_file():
        raise InputError(f"prone-to-supine landmarks: {f} does not exist (expected landmarks.csv; see "
                         "shared/data/README.md, prone_supine_landmarks/)")
    with open(f, newline="", encoding="utf-8-sig") as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        raise InputError(f"{f}: no landmark rows")
    header = set(rows[0])
    need = list(COLUMNS) + [c.format(a) for c in _XYZ.values() for a in "xyz"]
    missing = [c for c in need if c not in header]
    if missing:
        raise InputError(f"{f}: missing column(s) {missing}")
    cols = {k: [] for k in ("volunteer", "name", "kind", "side", "quadrant", "clock_hours", "prone_rib_mm",
                            "prone_skin_mm", "prone_nipple_mm", "supine_rib_mm", "supine_skin_mm", "bmi",
                            "alignment_error_mm")}
    xyz = {k: [] for k in _XYZ}
    vectors = []
    for i, r in enumerate(rows):
        where = f"{f}, row {i + 2} (volunteer {r['VL_ID']}, {r['Landmark name']})"
        side = (r["landmark side (prone)"] or "").strip().upper()
        if side not in ("LB", "RB"):
            raise InputError(f"{where}: breast side {r['landmark side (prone)']!r}, expected LB or RB")
        quad = (r["Quadrant (prone)"] or "").strip()
        if quad not in QUADRANTS:
            raise InputError(f"{where}: quadrant {quad!r}, expected one of {QUADRANTS}")
        cols["volunteer"].append(str(r["VL_ID"]).strip())
        cols["name"].append(r["Landmark name"].strip())
        cols["kind"].append(r["Landmark type"].strip())
        cols["side"].append(side[0])
        cols["quadrant"].append(quad)
        cols["clock_hours"].append(_clock(r["Time (prone)"], where))
        for key, col in (("prone_rib_mm", "Distance to rib cage (prone) [mm]"),
                         ("prone_skin_mm", "Distance to skin (prone) [mm]"),
                         ("prone_nipple_mm", "Distance to nipple (prone) [mm]"),
                         ("supine_rib_mm", "Distance to rib cage (supine) [mm]"),
                         ("supine_skin_mm", "Distance to skin (supine) [mm]")):
            v = _number(r[col], where, col)
            if v < 0:
                raise InputError(f"{where}: {col} is {v}, expected a distance >= 0 mm")
            cols[key].append(v)
        for col, key in _OPTIONAL.items():
            cols[key].append(_number(r.get(col), where, col, required=False))
        for key, pattern in _XYZ.items():
            xyz[key].append([_number(r[pattern.format(a)], where, pattern.format(a)) for a in "xyz"])
        if all(_VECTOR.format(a) in header for a in "xyz"):
            vectors.append([_number(r[_VECTOR.format(a)], where, _VECTOR.format(a)) for a in "xyz"])
    arr = {k: np.asarray(v) for k, v in cols.items()}
    pos = {k: np.asarray(v, float) for k, v in xyz.items()}
    left = arr["side"] == "L"
    nip_p = np.where(left[:, None], pos["left_nipple_prone"], pos["right_nipple_prone"])
    nip_s = np.where(left[:, None], pos["left_nipple_supine"], pos["right_nipple_supine"])
    out = LandmarkSet(volunteer=arr["volunteer"], name=arr["name"], kind=arr["kind"], side=arr["side"],
                      quadrant=arr["quadrant"], clock_hours=arr["clock_hours"].astype(float),
                      prone_rib_mm=arr["prone_rib_mm"].astype(float), prone_skin_mm=arr["prone_skin_mm"].astype(float),
                      prone_nipple_mm=arr["prone_nipple_mm"].astype(float),
                      supine_rib_mm=arr["supine_rib_mm"].astype(float),
                      supine_skin_mm=arr["supine_skin_mm"].astype(float), prone_mm=pos["prone"],
                      supine_mm=pos["supine"], sternum_prone_mm=pos["sternum_prone"], nipple_prone_mm=nip_p,
                      nipple_supine_mm=nip_s, bmi=arr["bmi"].astype(float),
                      alignment_error_mm=arr["alignment_error_mm"].astype(float), source=str(f))
    if vectors:
        bad = np.linalg.norm(np.asarray(vectors) - out.displacement_mm, axis=1) > VECTOR_TOLERANCE_MM
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise InputError(f"{f}, row {i + 2}: the displacement vector columns disagree with supine - prone "
                             f"positions by more than {VECTOR_TOLERANCE_MM} mm ({int(bad.sum())} rows)")
    _check_frame(out, f)
    nv = len(out.volunteers)
    if nv < min_volunteers or len(out) < min_landmarks:
        raise InputError(f"{f}: {len(out)} landmarks of {nv} volunteers; the population study needs at least "
                         f"{min_landmarks} landmarks of {min_volunteers} volunteers (a line of displacement "
                         "against depth, and volunteers held out of the fit)")
    return out


def _check_frame(d: LandmarkSet, f) -> None:
    """Refuse a table whose axes are not the rib-cage frame (x left, y posterior, z superior)."""
    left = d.side == "L"
    checks = []
    if left.any() and (~left).any():
        checks.append(("left breasts' nipples lie at larger x than right ones' (x towards the left)",
                       np.median(d.nipple_prone_mm[left, 0]) > np.median(d.nipple_prone_mm[~left, 0])))
    checks.append(("the nipples move +y (posterior) from prone to supine",
                   np.median(d.nipple_supine_mm[:, 1] - d.nipple_prone_mm[:, 1]) > 0))
    checks.append(("the superior sternum lies above (z) the nipples",
                   np.median(d.sternum_prone_mm[:, 2] - d.nipple_prone_mm[:, 2]) > 0))
    wrong = [what for what, ok in checks if not ok]
    if wrong:
        raise InputError(f"{f}: the positions are not in the rib-cage frame (x left, y posterior, z superior): "
                         f"expected {'; '.join(wrong)}")
