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
import gzip
import logging
import math
import os
import re
import struct
import sys
import zlib
from pathlib import Path

import numpy as np

from ..errors import InputError, MaterialError
from ..itk_adapters import image_grid
from ..mechanics.contact import RigidPlate
from ..mechanics.materials import LAWS, Hyperelastic
from ..metrics.similarity import as_array

__all__ = ["StudyError", "check_image_file", "Tissue", "Plate", "Support", "ChestWall", "Scan", "Study", "read_study", "write_study",
           "read_landmarks", "write_landmarks"]

CONTACT_LAWS = ("frictionless", "frictional", "tied")
CHEST_WALL_CONDITIONS = ("fixed", "tied", "frictionless")
KINDS = ("compression", "reorientation")

log = logging.getLogger(__name__)


class StudyError(InputError):
    """A study folder that cannot be used as it is; the message names the file and the key."""


def _toml_type(v) -> str:
    """The TOML name of a value's type, for messages."""
    if isinstance(v, bool):
        return "a boolean"
    if isinstance(v, (int, float)):
        return "a number"
    if isinstance(v, str):
        return "a string"
    if isinstance(v, dict):
        return "a table"
    if isinstance(v, list):
        return "an array"
    return type(v).__name__


def _number(v, where) -> float:
    """A finite TOML number (an integer or a float; not a boolean, not a string)."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise StudyError(f"{where} must be a number, got {v!r} ({_toml_type(v)})")
    x = float(v)
    if not math.isfinite(x):
        raise StudyError(f"{where} must be a finite number, got {v!r}")
    return x


def _vec(v, where, n=3):
    """``n`` finite TOML numbers (an array)."""
    if not isinstance(v, (list, tuple)) or len(v) != n:
        raise StudyError(f"{where} must be {n} numbers, got {v!r}")
    return tuple(_number(x, f"{where}[{i}]") for i, x in enumerate(v))


def _positive(v, where, allow_none=True):
    if v is None and allow_none:
        return None
    x = _number(v, where)
    if not x > 0:
        raise StudyError(f"{where} must be a positive number, got {v!r}")
    return x


def _bool(v, where) -> bool:
    """A TOML boolean: ``true`` or ``false`` (a string such as "false" is refused, not read as true)."""
    if not isinstance(v, bool):
        raise StudyError(f"{where} must be true or false (a TOML boolean, no quotes), got {v!r} ({_toml_type(v)})")
    return v


def _table(v, where, what="a table") -> dict:
    if not isinstance(v, dict):
        raise StudyError(f"{where} must be {what}, got {v!r} ({_toml_type(v)})")
    return v


#: Names that become file names (targets): letters, digits and ``_ . + -``, not starting with a dot.
NAME_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.+-]*")


def _name(v, where) -> str:
    if not isinstance(v, str) or not NAME_PATTERN.fullmatch(v):
        raise StudyError(f"{where} must be a name of letters, digits and _ . + - (it is used in file names), "
                         f"got {v!r}")
    return v


def _file(v, where, root: Path, allow_outside: bool) -> str:
    """A file name relative to the study folder; it must stay inside it unless ``allow_outside``."""
    if not isinstance(v, str) or not v.strip():
        raise StudyError(f"{where} must name a file (a non-empty string), got {v!r} ({_toml_type(v)})")
    if not allow_outside:
        inside = root.resolve()
        full = (root / v).resolve()
        if Path(v).is_absolute() or (full != inside and inside not in full.parents):
            raise StudyError(f"{where} = {v!r} lies outside the study folder {root}; a study refers to its own "
                             "files (read_study(..., allow_outside_paths=True) allows others)")
    return v


def _keys(table: dict, allowed, where):
    unknown = sorted(set(table) - set(allowed))
    if unknown:
        raise StudyError(f"unknown key(s) {unknown} in {where}; expected some of {sorted(allowed)}")


def _text(path: Path, what: str) -> str:
    """A text file's contents as UTF-8, with an error that names the file and the first bad byte."""
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise StudyError(f"cannot read {what} {path}: {exc}") from None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise StudyError(f"{what} {path} is not UTF-8 text (byte {exc.start}: {data[exc.start:exc.start + 1]!r}); "
                         "save it as UTF-8") from None


#: Plausible ranges (SI): a value outside is refused as absurd; inside but outside the second range, a warning.
PLAUSIBLE = {
    "gravity": ((0.0, 100.0), (9.0, 10.5), "m/s^2 (Earth's is 9.81)"),
    "c1": ((10.0, 1e9), (50.0, 1e6), "Pa (soft tissue and silicone phantoms: 50 Pa - 1 MPa)"),
    "density": ((100.0, 2e4), (800.0, 1500.0), "kg/m^3 (soft tissue: about 900-1100)"),
    "ct": ((1.0, 1e12), (1e2, 1e9), "Pa/m"),
    "mu": ((0.0, 1e4), (1.0, 1e3), "1/m (breast tissue at mammography energies: 50-110)"),
}


def _plausible(x, kind: str, where: str) -> None:
    """Refuse an absurd physical value and warn of an implausible one (``x`` > 0 or, for gravity, its norm)."""
    (lo, hi), (wlo, whi), unit = PLAUSIBLE[kind]
    if x is None or (kind == "gravity" and x == 0.0):
        return
    if not lo <= x <= hi:
        raise StudyError(f"{where} = {x:g} is not a physical value: expected {lo:g} to {hi:g} {unit}")
    if not wlo <= x <= whi:
        log.warning("%s = %g lies outside the usual range %g to %g %s", where, x, wlo, whi, unit)


#: The largest image (voxels) a study may name; ``$ITKBIOMECH_MAX_VOXELS`` raises it.
MAX_VOXELS = 2 ** 30


def _nifti_offset(head: bytes) -> int:
    """Where a NIfTI-1 or NIfTI-2 file's pixels start (its vox_offset), from the first bytes of its header."""
    for order in "<>":
        size = struct.unpack(order + "i", head[:4])[0] if len(head) >= 4 else 0
        if size == 348 and len(head) >= 112:
            return int(struct.unpack(order + "f", head[108:112])[0])
        if size == 540 and len(head) >= 176:
            return int(struct.unpack(order + "q", head[168:176])[0])
    return 352


def _stored_bytes(p: Path) -> int | None:
    """Bytes of pixel data the file holds, where that can be told cheaply; None otherwise.

    A gzip stream (``.gz``) is read to its end (a cut stream raises); an
    uncompressed NIfTI, a raw-encoded NRRD and an uncompressed MetaImage with
    local data hold the pixels after their header.
    """
    name = p.name.lower()
    if name.endswith(".gz"):
        n, head = 0, b""
        try:
            with gzip.open(p, "rb") as fh:
                while chunk := fh.read(1 << 22):
                    head = head or chunk[:4096]
                    n += len(chunk)
        except (EOFError, OSError, zlib.error) as exc:
            raise StudyError(f"{p} is truncated or corrupt ({exc})") from None
        return n - _nifti_offset(head) if name.endswith(".nii.gz") else None
    size = p.stat().st_size
    with p.open("rb") as fh:
        head = fh.read(4096)
    if name.endswith(".nii"):
        return size - _nifti_offset(head)
    if name.endswith(".nrrd") and b"encoding: raw" in head and b"data file" not in head:
        return size - (head.find(b"\n\n") + 2)
    if name.endswith(".mha") and b"ElementDataFile = LOCAL" in head and b"CompressedData = True" not in head:
        return size - (head.find(b"ElementDataFile = LOCAL") + len(b"ElementDataFile = LOCAL\n"))
    return None


#: Files already checked in this process: (path, size, mtime, limit) -> (size, spacing). Every
#: read of a study image is checked, and a gzip stream is decompressed for it, so each file
#: version is checked once.
_CHECKED: dict = {}


def check_image_file(path) -> tuple:
    """Check an image file from its header before its pixels are read.

    Refused: a format ITK cannot read, an image that is not 3-D, a size
    above :data:`MAX_VOXELS` (``$ITKBIOMECH_MAX_VOXELS``), and a file that
    holds fewer pixel bytes than its header promises (ITK would read a cut
    ``.nii.gz`` and fill the rest with zeros).

    Returns
    -------
    (size, spacing) : tuple of 3-tuples
        Voxels per axis (x, y, z) and the spacing (mm) from the header.
    """
    p = Path(path)
    limit = int(float(os.environ.get("ITKBIOMECH_MAX_VOXELS", MAX_VOXELS)))
    st = p.stat()
    key = (str(p.resolve()), st.st_size, st.st_mtime_ns, limit)
    if key not in _CHECKED:
        _CHECKED[key] = _check_image_file(p, limit)
    return _CHECKED[key]


def _check_image_file(p: Path, limit: int) -> tuple:
    import itk

    io = itk.ImageIOFactory.CreateImageIO(str(p), itk.CommonEnums.IOFileMode_ReadMode)
    if io is None:
        raise StudyError(f"cannot read {p}: not an image format ITK knows (use .nii.gz, .nrrd or .mha)")
    io.SetFileName(str(p))
    try:
        io.ReadImageInformation()
    except Exception as exc:                # ITK raises RuntimeError with its own text
        raise StudyError(f"cannot read the header of {p}: {exc}") from None
    dims = tuple(int(io.GetDimensions(i)) for i in range(io.GetNumberOfDimensions()))
    if len(dims) != 3:
        raise StudyError(f"{p} is a {len(dims)}-D image of size {list(dims)}; the scans and labels of a study are "
                         "3-D")
    n = math.prod(dims)
    if n > limit:
        gib = n * io.GetComponentSize() * io.GetNumberOfComponents() / 2 ** 30
        raise StudyError(f"{p}: its header claims {list(dims)} voxels ({n:.3g}, {gib:.3g} GiB), above the limit of "
                         f"{limit:.3g} voxels; set ITKBIOMECH_MAX_VOXELS to raise it")
    stored = _stored_bytes(p)
    expected = int(io.GetImageSizeInBytes())
    if stored is not None and stored < expected:
        raise StudyError(f"{p} is truncated: its header promises {expected} bytes of pixels ({list(dims)} voxels), "
                         f"the file holds {max(stored, 0)}")
    return dims, tuple(float(io.GetSpacing(i)) for i in range(3))


@dataclasses.dataclass(frozen=True)
class Tissue:
    """Prior physical parameters of one label (None: unknown, to be estimated)."""

    name: str
    label: int
    c1_pa: float | None = None
    density: float | None = None
    mu_per_m: float | None = None
    law: str | None = None              # a key of mechanics.LAWS; None: neo-Hookean
    parameters: tuple | None = None     # the law's parameters (Pa for the stress-like ones)


@dataclasses.dataclass(frozen=True)
class Plate:
    """A compression plate of one scan (mm, degrees); see :class:`~itkbiomech.mechanics.contact.RigidPlate`."""

    point_mm: tuple
    normal: tuple
    travel_mm: tuple = (0.0, 0.0, 0.0)
    pivot_mm: tuple | None = None
    axis: tuple | None = None
    rotation_deg: float = 0.0
    #: The body lies on this plate (it stays in place): the model moves it along
    #: its normal to touch the mesh, whose faces a voxel mesh places to half an
    #: element only, so that the body is supported from the first iteration.
    rests: bool = False
    #: The measured normal force (N) of the plate on the body at full load (a load cell) and its
    #: standard deviation (N; default 5 % of it): with plates that prescribe the deformation the
    #: images barely show how stiff the tissue is, the force does.
    force_n: float | None = None
    force_sd_n: float | None = None


@dataclasses.dataclass(frozen=True)
class Support:
    """Surface nodes of the mesh held against rigid motion in one scan.

    Supports of a body on frictionless plates (the thesis' oiled
    craniocaudal compressions: "a few nodes fixed to stop the phantom
    sliding off"). Without a ``normal``: the surface nodes within
    ``radius_mm`` of ``point_mm`` (0: the node nearest it). With a
    ``normal``: a flat face of the body, the surface nodes on the plane
    through the point (the model mesh keeps that plane flat), within
    ``radius_mm`` of the point (None: the whole face).
    ``components`` names the held displacement components ("x", "yz", "xyz").
    """

    point_mm: tuple
    components: str = "xyz"
    radius_mm: float | None = 0.0
    normal: tuple | None = None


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
    supports: tuple = ()
    #: A frictional scan's measured Coulomb coefficient and stick stiffness
    #: (Pa/m; default the model's prior, :attr:`~itkbiomech.model.ModelSpec.plate_ct`).
    mu: float | None = None
    ct_pa_per_m: float | None = None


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
        check_image_file(p)
        try:
            return itk.imread(str(p))
        except Exception as exc:            # ITK raises RuntimeError with its own text
            raise StudyError(f"cannot read {p}: {exc}") from None

    def read_scan(self, scan: Scan) -> tuple:
        """A scan's image (``itk.Image[F, 3]``), its labels (``itk.Image`` or None) and its body mask.

        The mask (bool array, numpy order) is the labels' non-zero voxels;
        without labels, the voxels above 30 % of the image's 99th
        percentile. An empty mask is refused.
        """
        import itk

        img = self.read_image(scan.image)
        img = itk.cast_image_filter(img, ttype=(type(img), itk.Image[itk.F, 3]))
        labels = None
        if scan.labels:
            labels = self.read_image(scan.labels)
            mask = itk.array_from_image(labels) > 0
        else:
            a = itk.array_from_image(img)
            mask = a > 0.3 * np.percentile(a, 99)
        if not mask.any():
            raise StudyError(f"scan {scan.name!r}: the body mask is empty ({scan.labels or scan.image})")
        return img, labels, mask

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
        source_names = set(self.landmarks(self.source))
        for s in self.targets:
            names = set(self.landmarks(s))
            if source_names and names and not names & source_names:
                raise StudyError(f"the landmarks of target {s.name!r} ({s.landmarks}) share no name with the "
                                 f"source's ({self.source.landmarks}): landmarks pair by name (source "
                                 f"{sorted(source_names)[:5]}, target {sorted(names)[:5]})")
        for s in self.targets:
            _check_plates_do_not_cross(s)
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
        body = g.index_to_physical_points(np.argwhere(np.rint(as_array(lab, self.source.labels)) > 0)[:, ::-1])
        for t in self.targets:
            _check_plates_reach(t, body)
        return self


def _plate(p, pw: str) -> Plate:
    p = _table(p, pw)
    _keys(p, {"point", "normal", "travel", "pivot", "axis", "rotation_deg", "rests", "force", "force_sd"}, pw)
    for k in ("point", "normal"):
        if k not in p:
            raise StudyError(f"{pw} needs {k!r}")
    normal = _vec(p["normal"], f"{pw}.normal")
    if np.linalg.norm(normal) == 0:
        raise StudyError(f"{pw}.normal must not be zero")
    rot = _number(p.get("rotation_deg", 0.0), f"{pw}.rotation_deg")
    if not -90.0 < rot < 90.0:
        raise StudyError(f"{pw}.rotation_deg must lie between -90 and 90 degrees, got {rot:g}")
    if rot and ("pivot" not in p or "axis" not in p):
        raise StudyError(f"{pw}: rotation_deg needs a pivot and an axis")
    axis = _vec(p["axis"], f"{pw}.axis") if "axis" in p else None
    if axis is not None and np.linalg.norm(axis) == 0:
        raise StudyError(f"{pw}.axis must not be zero")
    travel = _vec(p.get("travel", [0, 0, 0]), f"{pw}.travel")
    rests = _bool(p.get("rests", False), f"{pw}.rests")
    if rests and (rot or np.any(np.asarray(travel) != 0)):
        raise StudyError(f"{pw}: a plate the body rests on (rests = true) stays in place; it cannot have a travel "
                         f"or a rotation (got travel {list(travel)}, rotation_deg {rot:g})")
    force = _positive(p.get("force"), f"{pw}.force (N)")
    force_sd = _positive(p.get("force_sd"), f"{pw}.force_sd (N)")
    if force_sd is not None and force is None:
        raise StudyError(f"{pw}: force_sd needs the measured force (force, N)")
    if force is not None and force > 1e4:
        raise StudyError(f"{pw}.force = {force:g} N is not a plate force on soft tissue (at most 10 kN)")
    return Plate(_vec(p["point"], f"{pw}.point"), normal, travel,
                 _vec(p["pivot"], f"{pw}.pivot") if "pivot" in p else None, axis, rot, rests, force, force_sd)


def _support(p, pw: str) -> Support:
    p = _table(p, pw)
    _keys(p, {"point", "components", "radius", "normal"}, pw)
    if "point" not in p:
        raise StudyError(f"{pw} needs 'point' (mm)")
    comp = p.get("components", "xyz")
    if not isinstance(comp, str) or not comp or set(comp) - set("xyz") or len(set(comp)) != len(comp):
        raise StudyError(f"{pw}.components must name displacement components once each, like \"x\", \"yz\" or "
                         f"\"xyz\"; got {comp!r}")
    normal = _vec(p["normal"], f"{pw}.normal") if "normal" in p else None
    if normal is not None and np.count_nonzero(np.abs(normal) > 0) != 1:
        raise StudyError(f"{pw}.normal must be along an image axis (the face is kept flat in the mesh), got "
                         f"{list(normal)}")
    if normal is None and "radius" not in p:
        radius = 0.0
    else:
        radius = _number(p["radius"], f"{pw}.radius") if "radius" in p else None
    if radius is not None and radius < 0:
        raise StudyError(f"{pw}.radius must be at least 0 mm, got {radius:g}")
    return Support(_vec(p["point"], f"{pw}.point"), "".join(sorted(comp)), radius, normal)


def plate_at_full_load(plate: Plate) -> tuple:
    """The plate's contact face at full load: ``(point, unit normal)`` in mm, rotated about its pivot, then moved.

    The mechanics' own plate motion (:meth:`~itkbiomech.mechanics.contact.RigidPlate.pose`), which
    is linear in the length unit, so it runs on the study's mm.
    """
    kw = {}
    if plate.rotation_deg:
        kw = {"pivot": plate.pivot_mm, "axis": plate.axis, "rotation": float(np.deg2rad(plate.rotation_deg))}
    point, normal, *_ = RigidPlate(plate.point_mm, plate.normal, translation=plate.travel_mm, **kw).pose(1.0)
    return point, normal


def _check_plates_do_not_cross(scan: Scan) -> None:
    """Two plates facing each other must still face each other at full load (a positive gap)."""
    faces = [plate_at_full_load(p) for p in scan.plates]
    for i, (xi, ni) in enumerate(faces):
        for j, (xj, nj) in enumerate(faces[i + 1:], start=i + 1):
            if ni @ nj < -0.5:
                gap = float((xj - xi) @ ni)
                if gap <= 0:
                    raise StudyError(f"plates {i} and {j} of target {scan.name!r} cross at full load (their "
                                     f"final gap is {gap:.1f} mm): check their points, normals and travel")


def _check_plates_reach(scan: Scan, body_mm: np.ndarray) -> None:
    """Each plate must reach the body (source labels, mm) at full load, give or take the sag under gravity.

    A plate whose final face stays farther from the body than a quarter of
    the body's depth along its normal (at least 20 mm) never touches it:
    usually a sign error in its normal or its travel.
    """
    if not len(body_mm):
        return
    for i, p in enumerate(scan.plates):
        if p.rests:
            continue            # the model places it on the body
        x, n = plate_at_full_load(p)
        depth = body_mm @ n
        gap = float(depth.min() - x @ n)
        allowed = max(20.0, 0.25 * float(np.ptp(depth)))
        if gap > allowed:
            raise StudyError(f"plate {i} of target {scan.name!r} never reaches the body: at full load its face stays "
                             f"{gap:.1f} mm from the source labels (more than {allowed:.0f} mm); check its normal "
                             "(from the plate into the body) and its travel")
        if gap > 0:
            log.warning("plate %d of target %r stops %.1f mm short of the source labels at full load; it touches the "
                        "body only if the body moves towards it", i, scan.name, gap)


def _scan(table, where: str, *, source: bool, root: Path, allow_outside: bool = False) -> Scan:
    table = _table(table, where)
    allowed = {"name", "image", "gravity", "labels", "plates", "contact", "xray", "landmarks", "loaded", "supports",
               "mu", "ct"}
    _keys(table, allowed, where)
    if "image" not in table:
        raise StudyError(f"{where} needs an image")
    if source:
        name = "source" if "name" not in table else _name(table["name"], f"{where}.name")
    else:
        if "name" not in table:
            raise StudyError(f"{where} needs a name")
        name = _name(table["name"], f"{where}.name")
    plates = table.get("plates", [])
    if not isinstance(plates, list):
        raise StudyError(f"{where}.plates must be an array of tables: write [[targets.plates]] (two brackets) "
                         f"for each plate, got {_toml_type(plates)}")
    plates = [_plate(p, f"{where}.plates[{i}]") for i, p in enumerate(plates)]
    contact = table.get("contact")
    if contact is not None and contact not in CONTACT_LAWS:
        raise StudyError(f"{where}.contact must be one of {CONTACT_LAWS}, got {contact!r}")
    mu = _number(table["mu"], f"{where}.mu") if "mu" in table else None
    ct = _positive(table.get("ct"), f"{where}.ct (Pa/m)")
    if (mu is not None or ct is not None) and contact != "frictional":
        raise StudyError(f"{where}: mu and ct describe frictional plates; set contact = \"frictional\" (got "
                         f"contact {contact!r})")
    if mu is not None and not 0.0 <= mu <= 5.0:
        raise StudyError(f"{where}.mu must be a Coulomb coefficient from 0 to 5, got {mu:g}")
    _plausible(ct, "ct", f"{where}.ct")
    supports = table.get("supports", [])
    if not isinstance(supports, list):
        raise StudyError(f"{where}.supports must be an array of tables ([[targets.supports]], two brackets), got "
                         f"{_toml_type(supports)}")
    supports = tuple(_support(p, f"{where}.supports[{i}]") for i, p in enumerate(supports))
    gravity = _vec(table.get("gravity", [0, 0, 0]), f"{where}.gravity")
    _plausible(float(np.linalg.norm(gravity)), "gravity", f"|{where}.gravity|")

    def file(key):
        return _file(table[key], f"{where}.{key}", root, allow_outside) if key in table else None

    return Scan(name, file("image"), gravity, file("labels"), tuple(plates), contact, file("xray"),
                file("landmarks"), _bool(table.get("loaded", True), f"{where}.loaded"), supports, mu, ct)


def read_study(folder, *, allow_outside_paths: bool = False) -> Study:
    """Read ``folder/study.toml``; structural errors raise :class:`StudyError` naming the key.

    Every key is checked for its TOML type (paths are strings, booleans are
    TOML booleans, numbers are numbers), physical values for plausibility
    (absurd ones are refused, unusual ones logged as warnings), and the
    files a study names must lie inside its folder unless
    ``allow_outside_paths``.
    """
    if sys.version_info >= (3, 11):
        import tomllib
    else:                                   # pragma: no cover - Python 3.10
        import tomli as tomllib

    root = Path(folder)
    f = root / "study.toml"
    if not f.is_file():
        raise StudyError(f"no study.toml in {root}")
    try:
        data = tomllib.loads(_text(f, "study file"))
    except tomllib.TOMLDecodeError as exc:
        raise StudyError(f"{f} is not valid TOML: {exc}") from None
    _keys(data, {"study", "source", "tissues", "chest_wall", "targets"}, str(f))
    st = _table(data.get("study", {}), "[study]")
    _keys(st, {"name", "kind"}, "[study]")
    if "name" not in st:
        raise StudyError(f"[study] in {f} needs a name")
    if not isinstance(st["name"], str) or not st["name"].strip():
        raise StudyError(f"[study].name must be a non-empty string, got {st['name']!r}")
    kind = st.get("kind", "compression")
    if kind not in KINDS:
        raise StudyError(f"[study].kind must be one of {KINDS}, got {kind!r}")
    if "source" not in data:
        raise StudyError(f"{f} needs a [source] table")
    source = _scan(data["source"], "[source]", source=True, root=root, allow_outside=allow_outside_paths)
    if source.labels is None:
        raise StudyError("[source] needs labels (the tissue label image the model is built from)")
    tissues = []
    for name, t in _table(data.get("tissues", {}), "[tissues]", "a table of tissue tables ([tissues.NAME])").items():
        w = f"[tissues.{name}]"
        t = _table(t, w)
        _keys(t, {"label", "c1", "density", "mu", "law", "parameters"}, w)
        if "label" not in t or isinstance(t["label"], bool) or not isinstance(t["label"], int) or t["label"] <= 0:
            raise StudyError(f"{w} needs a positive integer label, got {t.get('label')!r}")
        c1 = _positive(t.get("c1"), f"{w}.c1 (Pa)")
        law, params = _tissue_law(t, w)
        if law is not None:
            derived = Hyperelastic(law=law, parameters=params).c1
            if c1 is not None and not math.isclose(c1, derived, rel_tol=1e-6):
                raise StudyError(f"{w}.c1 = {c1:g} Pa disagrees with its law: {law} {list(params)} has C1 = mu0 / 2 "
                                 f"= {derived:g} Pa (leave c1 out: the law gives it)")
            c1 = derived
        tissue = Tissue(name, int(t["label"]), c1, _positive(t.get("density"), f"{w}.density (kg/m^3)"),
                        _positive(t.get("mu"), f"{w}.mu (1/m)"), law, params)
        _plausible(tissue.c1_pa, "c1", f"{w}.c1")
        _plausible(tissue.density, "density", f"{w}.density")
        _plausible(tissue.mu_per_m, "mu", f"{w}.mu")
        tissues.append(tissue)
    labels = [t.label for t in tissues]
    if len(set(labels)) != len(labels):
        raise StudyError(f"[tissues] use a label twice: {sorted(labels)}")
    cw = None
    if "chest_wall" in data:
        c = _table(data["chest_wall"], "[chest_wall]")
        _keys(c, {"plane", "surface", "condition", "ct"}, "[chest_wall]")
        cond = c.get("condition", "fixed")
        if cond not in CHEST_WALL_CONDITIONS:
            raise StudyError(f"[chest_wall].condition must be one of {CHEST_WALL_CONDITIONS}, got {cond!r}")
        if ("plane" in c) == ("surface" in c):
            raise StudyError("[chest_wall] needs exactly one of plane = {point, normal} or surface = FILE")
        point = normal = surface = None
        if "plane" in c:
            plane = _table(c["plane"], "[chest_wall].plane", "a table { point = [x, y, z], normal = [x, y, z] }")
            _keys(plane, {"point", "normal"}, "[chest_wall].plane")
            point = _vec(plane.get("point"), "[chest_wall].plane.point")
            normal = _vec(plane.get("normal"), "[chest_wall].plane.normal")
            if np.linalg.norm(normal) == 0:
                raise StudyError("[chest_wall].plane.normal must not be zero")
        else:
            surface = _file(c["surface"], "[chest_wall].surface", root, allow_outside_paths)
        ct = _positive(c.get("ct"), "[chest_wall].ct (Pa/m)")
        _plausible(ct, "ct", "[chest_wall].ct")
        cw = ChestWall(cond, point, normal, surface, ct)
    targets = data.get("targets", [])
    if isinstance(targets, dict):
        raise StudyError(f"{f}: [targets] must be an array of tables: write [[targets]] (two brackets) for each "
                         "target")
    if not isinstance(targets, list):
        raise StudyError(f"{f}: targets must be an array of tables ([[targets]]), got {_toml_type(targets)}")
    targets = [_scan(t, f"[[targets]] #{i + 1}", source=False, root=root, allow_outside=allow_outside_paths)
               for i, t in enumerate(targets)]
    if not targets:
        raise StudyError(f"{f} needs at least one [[targets]] entry")
    names = [t.name for t in targets]
    if len(set(names)) != len(names) or "source" in names:
        raise StudyError(f"target names must be unique and not 'source', got {names}")
    return Study(root, st["name"], kind, source, tuple(targets), tuple(tissues), cw)


def read_landmarks(path) -> dict:
    """Landmarks from a CSV with columns name, x, y, z (mm); a header row is required."""
    p = Path(path)
    rows = list(csv.DictReader(_text(p, "landmarks file").splitlines()))
    if not rows or set(rows[0]) != {"name", "x", "y", "z"}:
        raise StudyError(f"{p} must have the header name,x,y,z and at least one row")
    out = {}
    for i, r in enumerate(rows):
        if r["name"] in out:
            raise StudyError(f"{p}: landmark {r['name']!r} appears twice")
        try:
            xyz = tuple(float(r[k]) for k in "xyz")
        except (TypeError, ValueError):
            raise StudyError(f"{p} row {i + 2}: x, y, z must be numbers (mm), got {[r[k] for k in 'xyz']}") from None
        if not all(math.isfinite(v) for v in xyz):
            raise StudyError(f"{p} row {i + 2}: x, y, z must be finite, got {xyz}")
        out[r["name"]] = xyz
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
         "landmarks": s.landmarks, "contact": s.contact, "mu": s.mu, "ct": s.ct_pa_per_m}
    if not s.loaded:
        t["loaded"] = False
    if s.plates:
        t["plates"] = [{"point": list(p.point_mm), "normal": list(p.normal), "travel": list(p.travel_mm),
                        "pivot": list(p.pivot_mm) if p.pivot_mm else None,
                        "axis": list(p.axis) if p.axis else None,
                        "rotation_deg": p.rotation_deg or None, "rests": p.rests or None, "force": p.force_n,
                        "force_sd": p.force_sd_n} for p in s.plates]
    if s.supports:
        t["supports"] = [{"point": list(p.point_mm), "components": p.components, "radius": p.radius_mm,
                          "normal": None if p.normal is None else list(p.normal)} for p in s.supports]
    return {k: v for k, v in t.items() if v is not None}


def _tissue_law(t: dict, where: str):
    """A tissue's ``law`` and ``parameters`` (checked as a material), or (None, None)."""
    if "law" not in t and "parameters" not in t:
        return None, None
    law = t.get("law")
    if not isinstance(law, str) or law not in LAWS:
        raise StudyError(f"{where}.law must be one of {sorted(LAWS)}, got {law!r}")
    p = t.get("parameters")
    if not isinstance(p, list) or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in p):
        raise StudyError(f"{where}.parameters must be a list of numbers ({LAWS[law]}; Pa), got {p!r}")
    try:
        Hyperelastic(law=law, parameters=tuple(p))
    except MaterialError as exc:
        raise StudyError(f"{where}: {exc}") from None
    return law, tuple(float(v) for v in p)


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
        for key, v in (("c1", None if t.law else t.c1_pa), ("density", t.density), ("mu", t.mu_per_m),
                       ("law", t.law), ("parameters", None if t.parameters is None else list(t.parameters))):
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
