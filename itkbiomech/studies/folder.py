"""Study folders: ``study.toml`` plus images, read and validated with clear errors.

A study describes an object imaged in two or more set-ups: the source scan
and its tissue labels, the physical parameters known for each tissue, the
gravity and plates of every scan, the chest wall if any, and optional X-ray
images and landmarks. Positions are in mm in the source image's physical
space, stiffness in Pa, contact stiffness in Pa/m, density in kg/m^3,
gravity in m/s^2, attenuation in 1/m. Nothing in it is specific to the
generators: anyone can assemble one from their own data. The format is
documented in the README ("Study folders").

:func:`read_study` checks the file's structure (unknown keys are errors:
they are usually typos), :meth:`Study.validate` the data (files present,
grids, labels covered by tissue entries, targets overlapping the source).
:func:`write_study` writes a folder from the same objects.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import sys
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..itk_adapters import image_grid
from ..metrics.similarity import as_array

__all__ = ["StudyError", "Tissue", "Plate", "ChestWall", "Scan", "Study", "read_study", "write_study",
           "read_landmarks", "write_landmarks"]

CONTACT_LAWS = ("frictionless", "frictional", "tied")
CHEST_WALL_CONDITIONS = ("fixed", "tied", "frictionless")
KINDS = ("compression", "reorientation")


class StudyError(InputError):
    """A study folder that cannot be used as it is; the message names the file and the key."""


def _vec(v, where, n=3):
    try:
        a = np.asarray(v, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise StudyError(f"{where} must be {n} numbers, got {v!r}") from None
    if a.shape != (n,) or not np.all(np.isfinite(a)):
        raise StudyError(f"{where} must be {n} finite numbers, got {v!r}")
    return tuple(float(x) for x in a)


def _positive(v, where, allow_none=True):
    if v is None and allow_none:
        return None
    try:
        x = float(v)
    except (TypeError, ValueError):
        raise StudyError(f"{where} must be a positive number, got {v!r}") from None
    if not (math.isfinite(x) and x > 0):
        raise StudyError(f"{where} must be a positive number, got {v!r}")
    return x


def _keys(table: dict, allowed, where):
    unknown = sorted(set(table) - set(allowed))
    if unknown:
        raise StudyError(f"unknown key(s) {unknown} in {where}; expected some of {sorted(allowed)}")


@dataclasses.dataclass(frozen=True)
class Tissue:
    """Prior physical parameters of one label (None: unknown, to be estimated)."""

    name: str
    label: int
    c1_pa: float | None = None
    density: float | None = None
    mu_per_m: float | None = None


@dataclasses.dataclass(frozen=True)
class Plate:
    """A compression plate of one scan (mm, degrees); see :class:`~itkbiomech.mechanics.contact.RigidPlate`."""

    point_mm: tuple
    normal: tuple
    travel_mm: tuple = (0.0, 0.0, 0.0)
    pivot_mm: tuple | None = None
    axis: tuple | None = None
    rotation_deg: float = 0.0


@dataclasses.dataclass(frozen=True)
class ChestWall:
    """The recorded chest-wall assumption: a plane or a surface file, and its condition."""

    condition: str = "fixed"
    point_mm: tuple | None = None
    normal: tuple | None = None
    surface: str | None = None
    ct_pa_per_m: float | None = None


@dataclasses.dataclass(frozen=True)
class Scan:
    """One imaged set-up: the image (and optional labels, X-ray, landmarks), gravity and plates."""

    name: str
    image: str
    gravity: tuple = (0.0, 0.0, 0.0)
    labels: str | None = None
    plates: tuple = ()
    contact: str | None = None
    xray: str | None = None
    landmarks: str | None = None
    loaded: bool = True


@dataclasses.dataclass(frozen=True)
class Study:
    """A study folder's description (paths relative to ``root``)."""

    root: Path
    name: str
    kind: str
    source: Scan
    targets: tuple
    tissues: tuple = ()
    chest_wall: ChestWall | None = None

    def path(self, relative: str) -> Path:
        return self.root / relative

    def tissue_of(self, label: int) -> Tissue:
        for t in self.tissues:
            if t.label == int(label):
                return t
        raise StudyError(f"label {label} has no [tissues] entry in {self.root / 'study.toml'}")

    def target(self, name: str) -> Scan:
        for t in self.targets:
            if t.name == name:
                return t
        raise StudyError(f"no target named {name!r}; targets: {[t.name for t in self.targets]}")

    def read_image(self, relative: str):
        """An image of the study as an ``itk.Image`` (float32 for scans, as stored for labels)."""
        import itk

        p = self.path(relative)
        if not p.is_file():
            raise StudyError(f"missing file {p} (named in {self.root / 'study.toml'})")
        try:
            return itk.imread(str(p))
        except Exception as exc:            # ITK raises RuntimeError with its own text
            raise StudyError(f"cannot read {p}: {exc}") from None

    def landmarks(self, scan: Scan) -> dict:
        """The scan's landmarks, name -> (x, y, z) mm ({} when it has none)."""
        return read_landmarks(self.path(scan.landmarks)) if scan.landmarks else {}

    def validate(self, *, check_images: bool = True) -> "Study":
        """Check the data: files present, grids, labels covered by tissues, targets overlapping the source.

        Returns the study itself so that ``read_study(d).validate()`` chains.
        """
        scans = (self.source,) + tuple(self.targets)
        for s in scans:
            for rel in (s.image, s.labels, s.xray, s.landmarks):
                if rel is not None and not self.path(rel).is_file():
                    raise StudyError(f"missing file {self.path(rel)} (scan {s.name!r} in "
                                     f"{self.root / 'study.toml'})")
        if self.chest_wall is not None and self.chest_wall.surface is not None:
            if not self.path(self.chest_wall.surface).is_file():
                raise StudyError(f"missing file {self.path(self.chest_wall.surface)} ([chest_wall] surface)")
        for s in scans:
            if s.landmarks:
                self.landmarks(s)
        if not check_images:
            return self
        src = self.read_image(self.source.image)
        g = image_grid(src)
        lab = self.read_image(self.source.labels)
        if not image_grid(lab).same_as(g):
            raise StudyError(f"{self.source.labels} does not lie on the grid of {self.source.image} "
                             "(size, spacing, origin, direction)")
        present = sorted(int(v) for v in np.unique(np.rint(as_array(lab, self.source.labels))) if v != 0)
        if not present:
            raise StudyError(f"{self.source.labels} has no non-zero label")
        known = {t.label for t in self.tissues}
        missing = [v for v in present if v not in known]
        if missing:
            raise StudyError(f"labels {missing} of {self.source.labels} have no [tissues] entry "
                             f"(known: {sorted(known)})")
        lo, hi = g.bounds()
        for t in self.targets:
            gt = image_grid(self.read_image(t.image))
            tlo, thi = gt.bounds()
            if np.any(thi < lo) or np.any(tlo > hi):
                raise StudyError(f"target {t.name!r} ({t.image}) does not overlap the source image in physical "
                                 f"space: source {np.round(lo, 1).tolist()}..{np.round(hi, 1).tolist()} mm, target "
                                 f"{np.round(tlo, 1).tolist()}..{np.round(thi, 1).tolist()} mm")
            if t.labels is not None and not image_grid(self.read_image(t.labels)).same_as(gt):
                raise StudyError(f"{t.labels} does not lie on the grid of {t.image} (target {t.name!r})")
        return self


def _scan(table: dict, where: str, *, source: bool) -> Scan:
    allowed = {"name", "image", "gravity", "labels", "plates", "contact", "xray", "landmarks", "loaded"}
    _keys(table, allowed, where)
    if "image" not in table:
        raise StudyError(f"{where} needs an image")
    name = str(table.get("name", "source" if source else ""))
    if not name:
        raise StudyError(f"{where} needs a name")
    plates = []
    for i, p in enumerate(table.get("plates", ())):
        pw = f"{where}.plates[{i}]"
        if not isinstance(p, dict):
            raise StudyError(f"{pw} must be a table")
        _keys(p, {"point", "normal", "travel", "pivot", "axis", "rotation_deg"}, pw)
        for k in ("point", "normal"):
            if k not in p:
                raise StudyError(f"{pw} needs {k!r}")
        normal = _vec(p["normal"], f"{pw}.normal")
        if np.linalg.norm(normal) == 0:
            raise StudyError(f"{pw}.normal must not be zero")
        rot = float(p.get("rotation_deg", 0.0))
        if rot and ("pivot" not in p or "axis" not in p):
            raise StudyError(f"{pw}: rotation_deg needs a pivot and an axis")
        plates.append(Plate(_vec(p["point"], f"{pw}.point"), normal, _vec(p.get("travel", (0, 0, 0)), f"{pw}.travel"),
                            _vec(p["pivot"], f"{pw}.pivot") if "pivot" in p else None,
                            _vec(p["axis"], f"{pw}.axis") if "axis" in p else None, rot))
    contact = table.get("contact")
    if contact is not None and contact not in CONTACT_LAWS:
        raise StudyError(f"{where}.contact must be one of {CONTACT_LAWS}, got {contact!r}")
    return Scan(name, str(table["image"]), _vec(table.get("gravity", (0, 0, 0)), f"{where}.gravity"),
                table.get("labels"), tuple(plates), contact, table.get("xray"), table.get("landmarks"),
                bool(table.get("loaded", True)))


def read_study(folder) -> Study:
    """Read ``folder/study.toml``; structural errors raise :class:`StudyError` naming the key."""
    if sys.version_info >= (3, 11):
        import tomllib
    else:                                   # pragma: no cover - Python 3.10
        import tomli as tomllib

    root = Path(folder)
    f = root / "study.toml"
    if not f.is_file():
        raise StudyError(f"no study.toml in {root}")
    try:
        data = tomllib.loads(f.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise StudyError(f"{f} is not valid TOML: {exc}") from None
    _keys(data, {"study", "source", "tissues", "chest_wall", "targets"}, str(f))
    st = data.get("study", {})
    _keys(st, {"name", "kind"}, "[study]")
    if "name" not in st:
        raise StudyError(f"[study] in {f} needs a name")
    kind = st.get("kind", "compression")
    if kind not in KINDS:
        raise StudyError(f"[study].kind must be one of {KINDS}, got {kind!r}")
    if "source" not in data:
        raise StudyError(f"{f} needs a [source] table")
    source = _scan(data["source"], "[source]", source=True)
    if source.labels is None:
        raise StudyError("[source] needs labels (the tissue label image the model is built from)")
    tissues = []
    for name, t in data.get("tissues", {}).items():
        w = f"[tissues.{name}]"
        if not isinstance(t, dict):
            raise StudyError(f"{w} must be a table")
        _keys(t, {"label", "c1", "density", "mu"}, w)
        if "label" not in t or not isinstance(t["label"], int) or t["label"] <= 0:
            raise StudyError(f"{w} needs a positive integer label, got {t.get('label')!r}")
        tissues.append(Tissue(name, int(t["label"]), _positive(t.get("c1"), f"{w}.c1 (Pa)"),
                              _positive(t.get("density"), f"{w}.density (kg/m^3)"),
                              _positive(t.get("mu"), f"{w}.mu (1/m)")))
    labels = [t.label for t in tissues]
    if len(set(labels)) != len(labels):
        raise StudyError(f"[tissues] use a label twice: {sorted(labels)}")
    cw = None
    if "chest_wall" in data:
        c = data["chest_wall"]
        _keys(c, {"plane", "surface", "condition", "ct"}, "[chest_wall]")
        cond = c.get("condition", "fixed")
        if cond not in CHEST_WALL_CONDITIONS:
            raise StudyError(f"[chest_wall].condition must be one of {CHEST_WALL_CONDITIONS}, got {cond!r}")
        if ("plane" in c) == ("surface" in c):
            raise StudyError("[chest_wall] needs exactly one of plane = {point, normal} or surface = FILE")
        point = normal = None
        if "plane" in c:
            _keys(c["plane"], {"point", "normal"}, "[chest_wall].plane")
            point = _vec(c["plane"].get("point"), "[chest_wall].plane.point")
            normal = _vec(c["plane"].get("normal"), "[chest_wall].plane.normal")
        cw = ChestWall(cond, point, normal, c.get("surface"), _positive(c.get("ct"), "[chest_wall].ct (Pa/m)"))
    targets = [_scan(t, f"[[targets]] #{i + 1}", source=False) for i, t in enumerate(data.get("targets", ()))]
    if not targets:
        raise StudyError(f"{f} needs at least one [[targets]] entry")
    names = [t.name for t in targets]
    if len(set(names)) != len(names) or "source" in names:
        raise StudyError(f"target names must be unique and not 'source', got {names}")
    return Study(root, str(st["name"]), kind, source, tuple(targets), tuple(tissues), cw)


def read_landmarks(path) -> dict:
    """Landmarks from a CSV with columns name, x, y, z (mm); a header row is required."""
    p = Path(path)
    try:
        rows = list(csv.DictReader(p.read_text().splitlines()))
    except OSError as exc:
        raise StudyError(f"cannot read landmarks {p}: {exc}") from None
    if not rows or set(rows[0]) != {"name", "x", "y", "z"}:
        raise StudyError(f"{p} must have the header name,x,y,z and at least one row")
    out = {}
    for i, r in enumerate(rows):
        if r["name"] in out:
            raise StudyError(f"{p}: landmark {r['name']!r} appears twice")
        out[r["name"]] = _vec([r["x"], r["y"], r["z"]], f"{p} row {i + 2}")
    return out


def write_landmarks(path, landmarks: dict) -> Path:
    """Write landmarks ``{name: (x, y, z) mm}`` as the study format's CSV (``name,x,y,z``, 6 significant digits)."""
    p = Path(path)
    with p.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["name", "x", "y", "z"])
        for k, v in landmarks.items():
            w.writerow([k, *(f"{float(x):.6g}" for x in v)])
    return p


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        return repr(float(v))
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items() if x is not None) + " }"
    if isinstance(v, (list, tuple, np.ndarray)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def _scan_table(s: Scan) -> dict:
    t = {"name": s.name, "image": s.image, "gravity": list(s.gravity), "labels": s.labels, "xray": s.xray,
         "landmarks": s.landmarks, "contact": s.contact}
    if not s.loaded:
        t["loaded"] = False
    if s.plates:
        t["plates"] = [{"point": list(p.point_mm), "normal": list(p.normal), "travel": list(p.travel_mm),
                        "pivot": list(p.pivot_mm) if p.pivot_mm else None,
                        "axis": list(p.axis) if p.axis else None,
                        "rotation_deg": p.rotation_deg or None} for p in s.plates]
    return {k: v for k, v in t.items() if v is not None}


def write_study(study: Study) -> Path:
    """Write ``study.root/study.toml`` for a :class:`Study` (the images are the caller's to write)."""
    lines = ["# study.toml: positions in mm in the source image's physical space, stiffness in Pa,",
             "# contact stiffness in Pa/m, density in kg/m^3, gravity in m/s^2, attenuation in 1/m",
             "[study]", f"name = {_toml_value(study.name)}", f"kind = {_toml_value(study.kind)}", "", "[source]"]
    src = _scan_table(study.source)
    src.pop("name", None)
    lines += [f"{k} = {_toml_value(v)}" for k, v in src.items()]
    for t in study.tissues:
        lines += ["", f"[tissues.{t.name}]", f"label = {t.label}"]
        for key, v in (("c1", t.c1_pa), ("density", t.density), ("mu", t.mu_per_m)):
            if v is not None:
                lines.append(f"{key} = {_toml_value(v)}")
    if study.chest_wall is not None:
        c = study.chest_wall
        lines += ["", "[chest_wall]", f"condition = {_toml_value(c.condition)}"]
        if c.surface is not None:
            lines.append(f"surface = {_toml_value(c.surface)}")
        else:
            lines.append(f"plane = {_toml_value({'point': list(c.point_mm), 'normal': list(c.normal)})}")
        if c.ct_pa_per_m is not None:
            lines.append(f"ct = {_toml_value(c.ct_pa_per_m)}")
    for t in study.targets:
        lines += ["", "[[targets]]"] + [f"{k} = {_toml_value(v)}" for k, v in _scan_table(t).items()]
    study.root.mkdir(parents=True, exist_ok=True)
    f = study.root / "study.toml"
    f.write_text("\n".join(lines) + "\n")
    return f
