"""Digital twins: study folders whose "measured" images hide a known model error.

:func:`generate_phantom` writes a study folder (``study.toml``, images,
labels, landmarks; see :mod:`.folder`) for the breast phantom in the
compression device of the thesis (chapter 3, "Phantom experiment" in
THESIS_NOTES): a half-ellipsoid 100 mm deep (x, from its flat back at
x = 0), 120 mm wide (y) and 90 mm high (z), cut flat 7 mm above its lower
rim (z = -38 mm), with stiff and soft inclusions and a dense
(fibroglandular-like) region. No wall holds it: in each scan it rests on
the device's lower plate, gravity towards that plate, and the top plate
pivots down about a hinge 280 mm from the body's centre line. Craniocaudal
("cc", the small size's one target, plates normal to z): the body on its
flat side, oiled frictionless plates, its flat back held along x and the
back's central disc along y against rigid motion. Antero-posterior ("ap",
full size too, plates normal to x): the body on its flat back, the
unlubricated plates' measured friction (mu 0.95, stick stiffness
29 kPa/m), no supports. The source scan is the body on its flat side
(the CC lower plate, no top plate), recorded unloaded.
The chest-wall kind (prone to supine) is the same breast, uncut, with an 8 mm
pectoral muscle layer on the wall (label 5, C1 three times the bulk's,
recorded in study.toml); its one target is supine, rolled 20 deg to one
side (a wedge, as in surgery): gravity towards the wall and along -y, no
plates. Its chest wall is the plane x = 0 by default; ``wall="ribs"``
writes a curved rib surface instead (see :func:`generate_phantom`). With
``anatomy="breast-ct"`` the chest-wall kind takes a real breast instead of
the half-ellipsoid: the prone breast CT in ``shared/data/breast_ct_compression``
(adipose, fibroglandular tissue and skin, 0.273 mm voxels), behind the same
muscle layer, with synthetic stiff and soft lesions as landmarks.

The "measured" images come from a truth configuration the diagnosis never
sees: an analytic anatomy rendered at twice the image resolution (partial
volume when averaged down), an MR-like texture, a smooth multiplicative
bias per scan and Rician noise; the truth FE mesh is finer than any model
mesh and is built from the fine labels. The hidden ``effect`` changes the
truth physics only; the recorded set-up in ``study.toml`` is the nominal
one. The truth itself goes to ``DIR/truth/truth.json``, with each
target's exact correspondence (``truth/field_<target>.nii.gz``, see
:func:`truth_field_name`); the diagnosis never reads them (tests and
``itkbiomech register --truth`` compare with them).

Effects (the names of the diagnosis' causes):

==========================  ===========================================================
``none``                    the recorded model is right (up to noise and discretisation)
``global_stiffness``        bulk C1 differs from the recorded prior by a factor 1.6-2.2
                            (chest-wall kind, softer: 1/1.4-1/1.6, see ``_truth_spec``)
``inclusion_stiffness``     stiff inclusions x4-8, soft x0.15-0.3, dense region x3-6
``plate_friction``          the plates recorded frictionless (the oiled CC plates) are frictional,
                            mu 0.6-1.0, stick stiffness CT 100 kPa/m - 1 MPa/m
``plate_pose``              the first (top) plate of each target is yawed 6-10 deg about the axis that
                            is not its hinge (and tilted 0-2 deg about the hinge)
``chest_wall_sliding``      the back slides on the wall: tied, CT 15-50 kPa/m, around the 27 kPa/m
                            measured in volunteers (chest-wall kind only: the compression phantom has no wall)
``unloaded_reference``      the source shape is loaded by its gravity (recorded unloaded)
``anisotropy``              transversely isotropic, stiffer along x (AP), c2/C1 = 2-5
``material_law``            every tissue a one-term Ogden law, exponent 0.9-1.1 x that of the
                            measured silicone EF10_100T (5.5; neo-Hookean is 2), same small-strain C1
==========================  ===========================================================

Effects combine with ``+`` (``"global_stiffness+plate_friction"``). The seed
picks the anatomy (inclusion places and sizes) and the effect's size.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import shutil
import tempfile
from pathlib import Path

import meshio
import numpy as np
from scipy import ndimage

from ..errors import InputError, SolverError
from ..itk_adapters import ImageGrid, image_from_array, read_image_array
from ..mechanics import solve
from ..model import (
    SILICONE_OGDEN_ALPHA,
    baseline_spec,
    build_problem,
    flat_planes,
    model_mesh,
    plate_pose_axes,
    resolve_chest_wall,
    simulate,
    solver_settings,
)
from ..transform import fe_displacement_field, map_points, write_displacement_field
from ..warp import warp_image, warp_labels
from .data import breast_ct_data_dir
from .folder import ChestWall, Plate, Scan, Study, Support, Tissue, read_study, write_landmarks, write_study
from .truth import TRUTH_METHODS, body_tetrahedra, flat_faces, solve_truth

__all__ = ["ANATOMIES", "EFFECTS", "KINDS", "SIZES", "PhantomSpec", "PhantomTruth", "breast_ct_file", "generate_phantom",
           "parse_effects", "recorded_setup", "truth_field_name", "TEXTURE"]

log = logging.getLogger(__name__)

EFFECTS = ("none", "global_stiffness", "inclusion_stiffness", "plate_friction", "plate_pose",
           "chest_wall_sliding", "unloaded_reference", "anisotropy", "material_law")

#: Size presets: image voxel (mm), fine render voxel, truth element edge (mm; the
#: independent truth's tetrahedral lattice edge, ``truth_tet_mm``),
#: inclusions per kind and their radius range (mm), targets and their
#: compression (fraction of the body's width along the plate normal, above
#: its centre line). Small: the thesis' second CC level (32 %). Full: its top
#: CC level (49 %) and its fourth AP level (37 %), the levels of the earlier,
#: wall-held set-up, whose AP equilibrium at 46 % was unstable because of the
#: held back (docs/compression-phantom.md).
SIZES = {
    "small": {"voxel_mm": 2.0, "render_factor": 2, "truth_element_mm": 7.0, "truth_tet_mm": 10.0, "inclusions": 2,
              "inclusion_radius_mm": (5.0, 7.0), "targets": ("cc",), "compression": {"cc": 0.32}},
    "full": {"voxel_mm": 1.0, "render_factor": 2, "truth_element_mm": 4.0, "truth_tet_mm": 7.0, "inclusions": 6,
             "inclusion_radius_mm": (1.5, 5.0), "targets": ("ap", "cc"), "compression": {"ap": 0.37, "cc": 0.49}},
}

#: The thesis' compression levels (fraction of the width along the plate
#: normal), levels 1-5: AP 24-46 %, CC 27-49 % (THESIS_NOTES, chapter 3).
THESIS_LEVELS = {"ap": (0.24, 0.29, 0.34, 0.37, 0.46), "cc": (0.27, 0.32, 0.37, 0.39, 0.49)}

SEMI_AXES_MM = (100.0, 60.0, 45.0)      # depth from the wall (x), half width (y), half height (z)
FOV_MM = ((-10.0, 150.0), (-100.0, 100.0), (-90.0, 70.0))
#: Compression kind: room behind the back, which bulges out round the supports (11.6 mm at CC 49 %).
FOV_DEVICE_MM = ((-20.0, 150.0), (-100.0, 100.0), (-90.0, 70.0))
#: Chest-wall kind: the rib surface x = -(y^2 / 2 Ry + z^2 / 2 Rz) (mm), convex towards
#: the breast, and the field of view that holds the tissue behind x = 0.
RIB_RADII_MM = (150.0, 400.0)
FOV_RIBS_MM = ((-30.0, 150.0), (-100.0, 100.0), (-90.0, 70.0))
RIB_SURFACE_FILE = "chest_wall.vtk"
TISSUES = {1: ("bulk", 1.0), 2: ("stiff", 1.6), 3: ("soft", 0.45), 4: ("dense", 1.3),
           5: ("muscle", 0.7)}   # label: name, MR intensity (muscle: the chest-wall kind only)
#: Phantom kinds and the study kind each writes.
KINDS = {"compression": "compression", "chest-wall": "reorientation"}
PLATE_EFFECTS = ("plate_friction", "plate_pose")
MUSCLE_MM = 8.0                          # pectoral muscle layer on the chest wall (chest-wall kind)
MUSCLE_C1_FACTOR = 3.0                   # its C1 (recorded, known) relative to the bulk
BULK_C1_PA = 1000.0                     # Zerdine-like, thesis C1 = 1.07-1.21 kPa
BREAST_C1_PA = 300.0                    # chest-wall kind: adipose-dominated breast tissue
DENSITY = 1000.0
#: The chest-wall kind's prone source: gravity pulls the breast away from the wall.
SOURCE_GRAVITY = (9.81, 0.0, 0.0)
#: Chest-wall kind: supine, rolled 20 deg about the body axis z (a wedge under
#: one side, as in surgery and ultrasound): towards the wall and to one side.
SUPINE_ROLL_DEG = 20.0
SUPINE_GRAVITY = (-9.81 * float(np.cos(np.deg2rad(SUPINE_ROLL_DEG))),
                  -9.81 * float(np.sin(np.deg2rad(SUPINE_ROLL_DEG))), 0.0)
PLATE_CLEARANCE_MM = 8.0
#: The compression device of the thesis (THESIS_NOTES, "Phantom experiment"): the
#: plates' normal axis per compression (AP along the depth x, the body on its flat
#: back; CC along the height z, the body on its side), gravity towards the lower
#: plate, the top plate pivoting about a hinge 280 mm from the body's centre line
#: (on the back's side in CC, below the body in AP; axis y), AP plates unlubricated
#: (mu 0.95 by the incline test, the stick stiffness the thesis' fitted 29 kPa/m),
#: CC plates oiled (frictionless) with supports against rigid motion: the flat
#: back held along x, its central disc (SUPPORT_RADIUS_MM) along y.
DEVICE_AXIS = {"ap": 0, "cc": 2}
PIVOT_SIDE = {"ap": 2, "cc": 0}
PIVOT_MM = 280.0
DEVICE_CONTACT = {"ap": "frictional", "cc": "frictionless"}
DEVICE_MU = 0.95
DEVICE_CT_PA_PER_M = 2.9e4
SUPPORT_RADIUS_MM = 15.0
#: The compression phantom's flat side (z, mm), the one it lies on in CC: the half-ellipsoid cut 7 mm
#: above its rim, a 54 x 64 mm facet under its centre of mass, as a cast gel phantom stands. On the
#: round side a 7 mm truth mesh rests on one node (Newton found no equilibrium above 1.6e-4 of the load).
#: Why the whole back and not a few nodes: the top plate's normal tilts 7 deg at CC 32 %, and its push
#: along x, held at a 10 mm disc of the flat side, moved the 10, 8 and 6 mm models' predictions apart
#: by 4-8 mm (mean); held at the back's central 25 mm patch, the back bulged 15 mm round it and stiff
#: fibres along z stopped at 93 % of the load; the y position held at one node moved them apart by
#: 1.2-2.2 mm, a disc of it by 0.6-1.0 mm.
DEVICE_SIDE_Z_MM = -38.0
#: The chest-wall kind's sliding wall (Pa/m, log-uniform range of its CT): around the tied-wall stiffness
#: that ``itkbiomech validate prone-supine`` claims on the volunteers' measured prone-to-supine motion
#: (26.7 kPa/m, docs/prone-supine.md; the thesis' two volunteers gave 10-25 kPa/m), a factor of about 1.8
#: either way.
BREAST_WALL_CT_PA_PER_M = (1.5e4, 5.0e4)
#: Where the breast comes from: the analytic half-ellipsoid, or the real
#: prone breast CT of ``shared/data/breast_ct_compression`` (chest-wall kind).
ANATOMIES = ("parametric", "breast-ct")
#: The breast CT's label image (0 background, 1 adipose, 2 fibroglandular,
#: 3 skin; 0.273 mm voxels; its first slice z = 0 on the chest wall).
BREAST_CT_FILE = "UncompressedBreast3_resampled.nrrd"
#: Breast-CT class -> phantom label. Skin joins the bulk: its layer (1.5-1.8 mm
#: deep) is thinner than the small size's 2 mm voxel, and no 5-10 mm model
#: element resolves it. Fibroglandular tissue is the dense label (unknown C1).
CT_CLASSES = {1: 1, 2: 4, 3: 1}
#: Breast-CT anatomy: the field of view around the real breast (93 mm deep
#: behind the 8 mm muscle layer, 123 mm wide, 128 mm high) and its supine spread.
FOV_CT_MM = ((-10.0, 150.0), (-110.0, 110.0), (-100.0, 100.0))
NOISE_SIGMA = 0.03                      # Rician noise sigma relative to the bulk intensity
#: Relative standard deviation of a recorded plate force (a load cell's error).
LOAD_CELL_SD = 0.02


def truth_field_name(target: str) -> str:
    """File name (in ``truth/``) of a target's exact pull-back field: target point -> source point (mm).

    Written by :func:`generate_phantom` with its body mask beside it
    (:func:`~itkbiomech.transform.write_displacement_field`); ``itkbiomech
    register --truth`` judges each registration against it.
    """
    return f"field_{target}.nii.gz"


def parse_effects(effect: str) -> tuple:
    """``"a+b"`` -> ("a", "b"), checked against :data:`EFFECTS`."""
    parts = tuple(p.strip() for p in str(effect).split("+") if p.strip())
    if not parts:
        raise InputError(f"effect must name one of {EFFECTS}, got {effect!r}")
    bad = [p for p in parts if p not in EFFECTS]
    if bad:
        raise InputError(f"unknown effect(s) {bad}; expected {EFFECTS} (combine with '+')")
    if "none" in parts and len(parts) > 1:
        raise InputError("'none' cannot be combined with another effect")
    if len(set(parts)) != len(parts):
        raise InputError(f"effect {effect!r} names an effect twice")
    if {"anisotropy", "material_law"} <= set(parts):
        raise InputError("'anisotropy' and 'material_law' cannot be combined (the fibre terms are neo-Hookean's)")
    return parts


@dataclasses.dataclass(frozen=True)
class PhantomTruth:
    """What the generator hid: the effects and the truth parameters (written to truth/truth.json)."""

    kind: str
    effects: tuple
    seed: int
    size: str
    parameters: dict
    inclusions: list
    anatomy: str = "parametric"

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


# ---------------------------------------------------------------- anatomy
def _place_spheres(rng, n, r_range, centre, what, max_tries):
    """``n`` spheres, stiff and soft by turns, 4 mm apart: ``centre(r)`` proposes a centre (mm) for a
    radius ``r`` drawn from ``r_range``, or None to draw again."""
    incl = []
    tries = 0
    while len(incl) < n:
        tries += 1
        if tries > max_tries:
            raise RuntimeError(f"could not place the {what}")
        r = rng.uniform(*r_range)
        c = centre(r)
        if c is None or any(np.linalg.norm(c - q["centre_mm"]) < r + q["radius_mm"] + 4 for q in incl):
            continue
        label = 2 if len(incl) % 2 == 0 else 3
        incl.append({"name": f"{TISSUES[label][0]}{len(incl) // 2 + 1}", "label": label,
                     "centre_mm": c, "radius_mm": float(r)})
    return incl


def _draw_anatomy(rng, n_incl, r_range, side_z=None):
    """Inclusion spheres and the dense ellipsoid, inside the body, not overlapping, away from the wall
    (and 6 mm above a flat side at ``side_z``)."""
    a = np.array(SEMI_AXES_MM)
    dense_c = np.array([rng.uniform(30, 50), rng.uniform(-15, 15), rng.uniform(-10, 10)])
    dense_r = np.array([rng.uniform(22, 30), rng.uniform(18, 25), rng.uniform(13, 18)])

    def centre(r):
        c = rng.uniform(-1, 1, 3) * a
        c[0] = abs(c[0])
        if c[0] < 15 + r or np.sum((c / (a - r - 6)) ** 2) > 1:
            return None
        if side_z is not None and c[2] - r < side_z + 6:
            return None
        if np.sum(((c - dense_c) / (dense_r + r + 2)) ** 2) <= 1:     # keep inclusions out of the dense region
            return None
        return c

    incl = _place_spheres(rng, 2 * n_incl, r_range, centre, "inclusions", 10000)
    return {"dense_centre_mm": dense_c, "dense_semi_axes_mm": dense_r, "inclusions": incl}


def _grid(voxel_mm, wall="plane", anatomy="parametric", kind="chest-wall"):
    fov = (FOV_CT_MM if anatomy == "breast-ct" else FOV_RIBS_MM if wall == "ribs" else
           FOV_DEVICE_MM if kind == "compression" else FOV_MM)
    lo = np.array([f[0] for f in fov])
    hi = np.array([f[1] for f in fov])
    n = np.round((hi - lo) / voxel_mm).astype(int)
    return ImageGrid(tuple(int(v) for v in n), np.full(3, voxel_mm), lo + 0.5 * voxel_mm, np.eye(3))


def _coords(grid):
    ax = [grid.origin[i] + grid.spacing[i] * np.arange(grid.size[i]) for i in range(3)]
    Z, Y, X = np.meshgrid(ax[2], ax[1], ax[0], indexing="ij")
    return X, Y, Z


def _rib_x(Y, Z):
    """x (mm) of the curved chest wall at (y, z) (chest-wall kind)."""
    return -(Y ** 2 / (2 * RIB_RADII_MM[0]) + Z ** 2 / (2 * RIB_RADII_MM[1]))


def _write_rib_surface(path):
    """The rib surface as triangles (mm), normals towards the breast (+x)."""
    y = np.arange(-120.0, 120.1, 5.0)
    z = np.arange(-110.0, 110.1, 5.0)
    Y, Z = np.meshgrid(y, z, indexing="ij")
    pts = np.stack([_rib_x(Y, Z), Y, Z], axis=-1).reshape(-1, 3)
    idx = np.arange(Y.size).reshape(Y.shape)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[:-1, 1:], idx[1:, 1:]
    # (dP/dy x dP/dz) has a positive x component: (a, b, c) faces +x
    tris = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([b, d, c], -1).reshape(-1, 3)])
    meshio.write(str(path), meshio.Mesh(pts, [("triangle", tris)]))


def _render_labels(anat, grid, muscle_mm=0.0, curved_wall=False, side_z=None):
    """Labels of the analytic anatomy on ``grid``; ``side_z`` (mm) cuts the body flat below that height."""
    a = np.array(SEMI_AXES_MM)
    X, Y, Z = _coords(grid)
    wall = _rib_x(Y, Z) if curved_wall else 0.0
    lab = np.zeros(X.shape, np.uint8)
    inside = ((X / a[0]) ** 2 + (Y / a[1]) ** 2 + (Z / a[2]) ** 2 <= 1) & (X >= wall)
    if side_z is not None:
        inside &= Z >= side_z
    lab[inside] = 1
    dc, dr = anat["dense_centre_mm"], anat["dense_semi_axes_mm"]
    lab[(((X - dc[0]) / dr[0]) ** 2 + ((Y - dc[1]) / dr[1]) ** 2 + ((Z - dc[2]) / dr[2]) ** 2 <= 1) & (lab > 0)] = 4
    if muscle_mm > 0:
        lab[(X < wall + muscle_mm) & (lab > 0)] = 5
    for q in anat["inclusions"]:
        c = q["centre_mm"]
        lab[((X - c[0]) ** 2 + (Y - c[1]) ** 2 + (Z - c[2]) ** 2 <= q["radius_mm"] ** 2) & (lab > 0)] = q["label"]
    return lab


def breast_ct_file(data_dir=None) -> Path:
    """The breast CT's label image: ``data_dir`` (the ``breast_ct_compression``
    folder; default ``$ITKBIOMECH_SHARED_DATA/breast_ct_compression`` or
    ``../shared/data/breast_ct_compression`` beside the checkout), checked to exist."""
    d = Path(data_dir) if data_dir is not None else breast_ct_data_dir()
    f = d / BREAST_CT_FILE
    if not f.is_file():
        raise InputError(f"the breast-CT anatomy needs {BREAST_CT_FILE} (the prone breast CT of "
                         f"shared/data/breast_ct_compression); not found in {d}. Pass its folder (--data) or set "
                         f"$ITKBIOMECH_SHARED_DATA to the folder holding breast_ct_compression/")
    return f


@functools.lru_cache(maxsize=1)
def _breast_ct(path: str):
    """The breast CT's labels cropped to the breast: ``(labels [z, y, x], spacing mm, origin mm of the crop,
    centre mm of the breast in CT x and y)``, checked (integer classes 0-3, identity direction, first
    slice on the chest wall z = 0)."""
    lab, grid = read_image_array(path)
    if lab.ndim != 3 or not np.issubdtype(lab.dtype, np.integer):
        raise InputError(f"{path}: expected a 3-D integer label image, got {lab.dtype} {lab.shape}")
    bad = set(np.unique(lab).tolist()) - {0, *CT_CLASSES}
    if bad:
        raise InputError(f"{path}: expected the classes 0 (background), 1 adipose, 2 fibroglandular, 3 skin; "
                         f"found {sorted(bad)} too")
    h = np.asarray(grid.spacing, float)
    if not np.allclose(grid.direction, np.eye(3)) or not np.allclose(h, h[0]):
        raise InputError(f"{path}: expected identity direction and isotropic voxels, got {grid}")
    if abs(grid.origin[2]) > 0.5 * h[2]:
        raise InputError(f"{path}: its first slice should lie on the chest wall z = 0, it lies at "
                         f"z = {grid.origin[2]:.3g} mm")
    body = lab > 0
    if not body[0].any():
        raise InputError(f"{path}: no tissue on the first slice (the chest wall z = 0)")
    occupied = [np.flatnonzero(body.any(axis=tuple(a for a in range(3) if a != ax))) for ax in range(3)]
    lo = [0] + [int(o.min()) for o in occupied[1:]]           # z from 0: keep the wall slice
    hi = [int(o.max()) for o in occupied]
    crop = np.ascontiguousarray(lab[lo[0]:hi[0] + 1, lo[1]:hi[1] + 1, lo[2]:hi[2] + 1]).astype(np.uint8)
    origin = np.asarray(grid.origin, float) + h * np.array(lo[::-1])          # (x, y, z) mm of crop voxel 0
    centre = origin[:2] + 0.5 * h[:2] * (np.array(crop.shape[::-1][:2]) - 1)
    return crop, float(h[0]), origin, centre


def _render_breast_ct(ct_file, grid, muscle_mm):
    """The breast CT's labels on ``grid``: phantom x = CT z + ``muscle_mm`` (away from the wall), y = CT x,
    z = CT y (CT y is craniocaudal: NiftySim's CC plates are normal to it), centred on the breast in y and z.

    A grid voxel is tissue where at least half of the CT voxels around its
    centre (a box one grid voxel wide) are, and dense where at least half of
    that tissue is fibroglandular. The ``muscle_mm`` layer behind the breast
    is the breast's footprint on the wall (its first CT slice), extruded.
    Returns the labels (z, y, x).
    """
    lab_ct, h, origin, centre = _breast_ct(str(ct_file))
    k = max(1, int(round(float(grid.spacing[0]) / h)))
    X, Y, Z = _coords(grid)
    # fractional CT indices (z, y, x) of every grid voxel's centre
    idx = np.stack([(X - muscle_mm - origin[2]) / h, (Z + centre[1] - origin[1]) / h,
                    (Y + centre[0] - origin[0]) / h])
    # up to half a CT voxel behind the CT's first slice reads that slice; further back (the muscle layer) nothing
    idx[0] = np.where(X - muscle_mm < -0.5 * h, -10.0, np.maximum(idx[0], 0.0))
    frac = {}
    for name, ind in (("body", lab_ct > 0), ("dense", lab_ct == 2)):
        f = ndimage.uniform_filter(ind.astype(np.float32), k, mode="constant")
        frac[name] = ndimage.map_coordinates(f, idx.reshape(3, -1), order=1, cval=0.0).reshape(X.shape)
    foot = ndimage.uniform_filter((lab_ct[0] > 0).astype(np.float32), k, mode="constant")
    foot = ndimage.map_coordinates(foot, idx[1:].reshape(2, -1), order=1, cval=0.0).reshape(X.shape)
    body = ndimage.binary_fill_holes(frac["body"] >= 0.5)
    edge = np.zeros_like(body)
    edge[[0, -1]] = edge[:, [0, -1]] = edge[:, :, [0, -1]] = True
    if (body & edge).any():
        # a larger breast would be cut off silently by the field of view
        raise InputError(f"{ct_file}: the breast does not fit the phantom's field of view {FOV_CT_MM} mm "
                         f"(x from the wall, y and z about the breast's centre)")
    lab = np.zeros(X.shape, np.uint8)
    lab[body] = CT_CLASSES[1]
    lab[body & (frac["dense"] >= 0.5 * np.maximum(frac["body"], 1e-6))] = CT_CLASSES[2]
    lab[(X >= 0) & (X < muscle_mm) & (foot >= 0.5)] = 5
    return lab


def _place_lesions(rng, lab, grid, n_incl, r_range):
    """Stiff and soft spherical lesions (alternating) inside real anatomy: at least r + 6 mm inside the
    skin, r + 10 mm in front of the muscle layer, 4 mm apart; written into ``lab`` (in place)."""
    body = lab > 0
    dist = ndimage.distance_transform_edt(body, sampling=grid.spacing[::-1])
    X, Y, Z = _coords(grid)

    def centre(r):
        cand = np.flatnonzero((dist > r + 6.0) & (X > MUSCLE_MM + 10.0 + r))
        if cand.size == 0:
            return None
        i = cand[rng.integers(cand.size)]
        return np.array([X.flat[i], Y.flat[i], Z.flat[i]])

    incl = _place_spheres(rng, 2 * n_incl, r_range, centre, "lesions in the breast", 1000)
    for q in incl:
        c = q["centre_mm"]
        lab[((X - c[0]) ** 2 + (Y - c[1]) ** 2 + (Z - c[2]) ** 2 <= q["radius_mm"] ** 2) & body] = q["label"]
    return {"inclusions": incl, "anatomy": "breast-ct"}


#: Amplitude of the parenchyma-like texture relative to the tissue intensity (the default phantom's).
TEXTURE = 0.22


def _mr_intensity(lab, grid, rng, texture=TEXTURE):
    """Tissue intensities plus a parenchyma-like texture (correlation 2 mm, relative amplitude ``texture``)."""
    tex = ndimage.gaussian_filter(rng.standard_normal(lab.shape), 2.0 / grid.spacing[::-1], mode="wrap")
    tex /= tex.std()
    base = np.zeros(lab.shape)
    for k, (_, v) in TISSUES.items():
        base[lab == k] = v
    return np.where(lab > 0, base * (1.0 + texture * tex), 0.0)


def _downsample(a, f):
    """Mean over f^3 blocks: the partial-volume effect of a coarser scanner voxel."""
    s = tuple(n // f for n in a.shape)
    a = a[:s[0] * f, :s[1] * f, :s[2] * f]
    return a.reshape(s[0], f, s[1], f, s[2], f).mean(axis=(1, 3, 5))


def _measure(fine, f, rng):
    """Scanner model: partial volume, a smooth bias (+-8 %), Rician noise."""
    img = _downsample(fine, f)
    zz, yy, xx = np.meshgrid(*[np.linspace(-1, 1, n) for n in img.shape], indexing="ij")
    c = rng.uniform(-1, 1, 6) * 0.04
    bias = 1.0 + c[0] * xx + c[1] * yy + c[2] * zz + c[3] * xx * yy + c[4] * (zz ** 2 - 0.33) + c[5] * yy * zz
    s = NOISE_SIGMA
    return np.hypot(img * bias + s * rng.standard_normal(img.shape), s * rng.standard_normal(img.shape))


def _majority_labels(fine_lab, f):
    """Label of the coarse voxel: the most frequent fine label (background if half or more)."""
    s = tuple(n // f for n in fine_lab.shape)
    a = fine_lab[:s[0] * f, :s[1] * f, :s[2] * f].reshape(s[0], f, s[1], f, s[2], f)
    a = a.transpose(0, 2, 4, 1, 3, 5).reshape(*s, f ** 3)
    counts = np.stack([(a == k).sum(-1) for k in range(max(TISSUES) + 1)], axis=-1)
    return np.argmax(counts, axis=-1).astype(np.uint8)


# ---------------------------------------------------------------- physics
def _compression(size, name, level):
    """Compression fraction of target ``name``: the size's default, or the thesis' ``level`` (1-5)."""
    if level is None:
        return SIZES[size]["compression"][name]
    return THESIS_LEVELS[name][int(level) - 1]


def _device_plates(name, comp, lo, hi):
    """A thesis-device compression's plates (mm): the lower plate the body rests on, and the top plate
    that pivots down onto it (the pivot :data:`PIVOT_MM` from the body's centre line, on the back's
    side for CC, below the body for AP), so that above the centre line the gap closes by ``comp`` of
    the body's width along the plate normal."""
    ax = DEVICE_AXIS[name]
    e = np.eye(3)[ax]
    width = hi[ax] - lo[ax]
    centre = 0.5 * (lo + hi)
    lower = centre.copy()
    lower[ax] = lo[ax]
    top = centre.copy()
    top[ax] = hi[ax] + PLATE_CLEARANCE_MM
    # the pivot lies in the top plate's plane, PIVOT_MM from the centre line along the direction
    # away from the hinge; the hinge axis is y in both orientations
    along = np.eye(3)[PIVOT_SIDE[name]]
    pivot = top - PIVOT_MM * along
    drop = comp * width + PLATE_CLEARANCE_MM
    angle = float(np.rad2deg(np.arctan2(drop, PIVOT_MM)))
    axis = np.cross(along, -e)          # right hand: turns the plate's far side down onto the body
    def vec(v):
        return tuple(float(c) + 0.0 for c in v)

    plates = (Plate(vec(top), vec(-e), (0.0, 0.0, 0.0), vec(pivot), vec(axis), angle),
              Plate(vec(lower), vec(e), rests=True))
    return plates


def _device_supports(name, lo, hi):
    """Supports against rigid motion on frictionless plates (CC): the flat back held along its normal
    (x; free to slide in y and z, so no plate closes past it) and its central disc along y; frictional
    plates (AP) need none."""
    if DEVICE_CONTACT[name] == "frictional":
        return ()
    back = (float(lo[0]), 0.0, float(0.5 * (lo[2] + hi[2])))
    return (Support(back, "x", None, (1.0, 0.0, 0.0)), Support(back, "y", SUPPORT_RADIUS_MM, (1.0, 0.0, 0.0)))


def _targets(size, body_extent_mm, kind="compression", level=None):
    """Target scans (mm): the thesis' compression device, or the chest-wall kind's supine scan.

    Compression: the body rests on the lower plate (gravity towards it)
    and the top plate starts ``PLATE_CLEARANCE_MM`` clear of the analytic
    body (no voxel mesh of it, whose blocks may stand out by half an
    element, starts in contact), then pivots down (see
    :func:`_device_plates`). AP: the body on its flat back, frictional
    plates (the thesis' unlubricated plates, mu = 0.95 by its incline test;
    the stick stiffness its fitted 29 kPa/m); CC: the body on its side, oiled
    frictionless plates and the minimal supports (:func:`_device_supports`).
    The chest-wall kind has one target: supine, gravity towards the wall, no plates.
    """
    if kind == "chest-wall":
        return (Scan("supine", "supine.nii.gz", SUPINE_GRAVITY, "supine_labels.nii.gz",
                     landmarks="landmarks_supine.csv"),)
    lo, hi = (np.asarray(v, float) for v in body_extent_mm)
    out = []
    for name in SIZES[size]["targets"]:
        comp = _compression(size, name, level)
        gravity = tuple(float(v) + 0.0 for v in -9.81 * np.eye(3)[DEVICE_AXIS[name]])
        law = DEVICE_CONTACT[name]
        friction = {"mu": DEVICE_MU, "ct_pa_per_m": DEVICE_CT_PA_PER_M} if law == "frictional" else {}
        out.append(Scan(name, f"{name}.nii.gz", gravity, f"{name}_labels.nii.gz", _device_plates(name, comp, lo, hi),
                        law, landmarks=f"landmarks_{name}.csv", supports=_device_supports(name, lo, hi), **friction))
    return tuple(out)


def _device_source(body_extent_mm):
    """The compression phantom's uncompressed scan: on its side on the CC lower plate (gravity -z), held
    by the CC supports; recorded unloaded (the ``unloaded_reference`` effect loads it)."""
    lo, hi = (np.asarray(v, float) for v in body_extent_mm)
    lower = _device_plates("cc", 0.0, lo, hi)[1]
    return Scan("source", "source.nii.gz", tuple(float(v) + 0.0 for v in -9.81 * np.eye(3)[DEVICE_AXIS["cc"]]), "source_labels.nii.gz",
                (lower,), "frictionless", landmarks="landmarks_source.csv", loaded=False,
                supports=_device_supports("cc", lo, hi))


def _truth_spec(effects, rng, study, kind="compression"):
    """The truth model: the recorded one with the hidden effects, sizes drawn from ``rng``."""
    spec = baseline_spec(study)
    params = {}
    for e in effects:
        if e == "global_stiffness":
            sign = rng.choice([-1.0, 1.0])
            lo, hi = (1.6, 2.2)
            if sign < 0 and kind == "chest-wall":
                # the chest-wall kind (prior 300 Pa): softer than x0.6 its
                # supine sag (80 mm on a 100 mm breast) meets a limit point of
                # the load (measured, seed 1's anatomy: x0.46 fails at 81 % of
                # gravity, x0.556 at 97.5 %, x0.625 converges)
                lo, hi = (1.4, 1.6)
            f = float(np.exp(sign * rng.uniform(np.log(lo), np.log(hi))))
            spec = spec.scaled_c1(f)
            params["c1_factor"] = f
            params["c1_bulk_pa"] = spec.c1_of(1)
        elif e == "inclusion_stiffness":
            bulk = spec.c1_of(1)
            f = {2: rng.uniform(4, 8), 3: rng.uniform(0.15, 0.3), 4: rng.uniform(3, 6)}
            spec = spec.with_c1({k: bulk * v for k, v in f.items()})
            params["c1_pa"] = {str(k): bulk * v for k, v in f.items()}
            params["c1_factor_per_label"] = {str(k): float(v) for k, v in f.items()}
        elif e == "plate_friction":
            # CT sets how much of the slip the plates resist. At the thesis'
            # fitted 29 kPa/m the stick spring, not mu, decides: on the small
            # phantom mu 0.8 and 1.5 move the model nodes by the same 0.57 mm
            # (mean) from frictionless, and the whole effect stays under the
            # discretisation floor. 100 kPa/m - 1 MPa/m grips (1.2-2.2 mm).
            mu = float(rng.uniform(0.6, 1.0))
            ct = float(10 ** rng.uniform(5.0, 6.0))
            spec = spec.with_friction(mu, ct)
            params["plate_mu"] = mu
            params["plate_ct_pa_per_m"] = ct
        elif e == "plate_pose":
            for t in study.targets:
                # 6-10 deg: on the old wall-held phantom a 4.5 deg yaw removed
                # 0.26 mm when fitted, under the 10 mm model's discretisation floor
                yaw = float(rng.choice([-1.0, 1.0]) * rng.uniform(6, 10))
                tilt = float(rng.uniform(-2, 2))
                yaw_axis, tilt_axis = plate_pose_axes(t.plates[0])
                rot = np.zeros(3)
                rot[yaw_axis] = yaw
                rot[tilt_axis] = tilt
                spec = spec.with_plate_rotation(t.name, 0, rot)
                params.setdefault("plate_rotation_deg", {})[t.name] = rot.tolist()
        elif e == "chest_wall_sliding":
            lo, hi = BREAST_WALL_CT_PA_PER_M           # the chest-wall kind only (PhantomSpec refuses the other)
            ct = float(10 ** rng.uniform(np.log10(lo), np.log10(hi)))
            spec = spec.with_tied_chest_wall(ct)
            params["chest_wall_ct_pa_per_m"] = ct
        elif e == "unloaded_reference":
            params["source_loaded"] = True
        elif e == "material_law":
            alpha = float(rng.uniform(0.9, 1.1) * SILICONE_OGDEN_ALPHA)
            spec = spec.with_material_law(alpha)
            params["material_law"] = "ogden-1"
            params["ogden_alpha"] = alpha
        elif e == "anisotropy":
            ratio = float(rng.uniform(2, 5))
            spec = spec.with_fibre((1.0, 0.0, 0.0), ratio)
            params["fibre"] = [1.0, 0.0, 0.0]
            params["fibre_ratio"] = ratio
    return spec, params


def _recorded_setup(rng, size, out, name, kind="compression", wall="plane", anatomy="parametric", data_dir=None,
                    level=None):
    """The anatomy (drawn from ``rng``) on the fine render grid and the recorded set-up
    (what study.toml says, independent of any hidden effect)."""
    cfg = SIZES[size]
    h, f = cfg["voxel_mm"], cfg["render_factor"]
    fine = _grid(h / f, wall, anatomy, kind)
    cw = kind == "chest-wall"
    ribs = cw and wall == "ribs"
    if anatomy == "breast-ct":
        lab_fine = _render_breast_ct(breast_ct_file(data_dir), fine, MUSCLE_MM)
        anat = _place_lesions(rng, lab_fine, fine, cfg["inclusions"], cfg["inclusion_radius_mm"])
    else:
        anat = _draw_anatomy(rng, cfg["inclusions"], cfg["inclusion_radius_mm"], None if cw else DEVICE_SIDE_Z_MM)
        lab_fine = _render_labels(anat, fine, MUSCLE_MM if cw else 0.0, curved_wall=ribs,
                                  side_z=None if cw else DEVICE_SIDE_Z_MM)
    body = lab_fine > 0
    X, Y, Z = _coords(fine)
    ext = (np.array([X[body].min(), Y[body].min(), Z[body].min()]) - 0.5 * h / f,
           np.array([X[body].max(), Y[body].max(), Z[body].max()]) + 0.5 * h / f)
    bulk = BREAST_C1_PA if kind == "chest-wall" else BULK_C1_PA
    known = {1: bulk, 5: MUSCLE_C1_FACTOR * bulk}
    tissues = tuple(Tissue(TISSUES[k][0], k, known.get(k), DENSITY) for k in TISSUES
                    if k != 5 or kind == "chest-wall")
    # The compression phantom lies in the device with no wall behind it, its
    # uncompressed scan recorded unloaded; a prone breast is loaded by its own
    # weight, and the chest-wall kind records that, so its baseline unloads it.
    if cw:
        source = Scan("source", "source.nii.gz", SOURCE_GRAVITY, "source_labels.nii.gz",
                      landmarks="landmarks_source.csv", loaded=True)
        recorded = (ChestWall("fixed", surface=RIB_SURFACE_FILE) if ribs
                    else ChestWall("fixed", (0.0, 0.0, 0.0), (1.0, 0.0, 0.0)))
    else:
        source, recorded = _device_source(ext), None
    study = Study(Path(out), name, KINDS[kind], source, _targets(size, ext, kind, level), tissues, recorded)
    if ribs:
        Path(out).mkdir(parents=True, exist_ok=True)
        _write_rib_surface(Path(out) / RIB_SURFACE_FILE)
    return study, anat, lab_fine, fine


def _check_kind_size(kind, size, wall="plane", anatomy="parametric", level=None):
    if level is not None and (kind != "compression" or not isinstance(level, (int, np.integer))
                              or not 1 <= level <= 5):
        raise InputError(f"level must be one of the thesis' compression levels 1-5 (AP "
                         f"{', '.join(f'{100 * v:g}' for v in THESIS_LEVELS['ap'])} %, CC "
                         f"{', '.join(f'{100 * v:g}' for v in THESIS_LEVELS['cc'])} %) of the compression kind; "
                         f"got {level!r} for kind {kind!r}")
    if kind not in KINDS:
        raise InputError(f"phantom kind must be one of {sorted(KINDS)}, got {kind!r}")
    if size not in SIZES:
        raise InputError(f"size must be one of {sorted(SIZES)}, got {size!r}")
    if wall not in ("plane", "ribs") or (wall == "ribs" and kind != "chest-wall"):
        raise InputError(f"wall must be 'plane', or 'ribs' for the chest-wall kind; got {wall!r} for {kind!r}")
    if anatomy not in ANATOMIES:
        raise InputError(f"anatomy must be one of {ANATOMIES}, got {anatomy!r}")
    if anatomy == "breast-ct" and (kind != "chest-wall" or wall != "plane"):
        # the CT breast was imaged with its base on a flat chest wall (z = 0)
        raise InputError(f"the breast-ct anatomy is for the chest-wall kind on its plane wall (the CT's chest "
                         f"wall is the plane z = 0); got kind {kind!r}, wall {wall!r}")


@dataclasses.dataclass(frozen=True)
class PhantomSpec:
    """Which digital phantom to generate: the set-up, the anatomy and the hidden effect.

    Checked when made: a bad combination is refused with an
    :class:`~itkbiomech.errors.InputError` before anything is drawn or written.

    Attributes
    ----------
    kind : {"compression", "chest-wall"}
        The breast phantom in the compression device, or the same breast on
        its chest wall imaged prone (source) and supine (target; study kind
        "reorientation"), with an 8 mm pectoral muscle layer of known C1 on
        the wall. The plate effects need plates and are refused for the
        chest-wall kind.
    effect : str
        One of :data:`EFFECTS`, or several joined by ``+``.
    seed : int
        Picks the anatomy and the effect's size and location.
    size : {"small", "full"}
        See :data:`SIZES`; "small" takes about 1.5 minutes on 2 cores (most
        of it the truth FE solve).
    wall : {"plane", "ribs"}
        The chest wall: the plane x = 0, or (chest-wall kind only) a curved
        rib surface written as ``chest_wall.vtk``, convex towards the breast
        (radii :data:`RIB_RADII_MM`; ``itkbiomech phantom --wall ribs``).
        On the ribs the 10 mm model's predictions depend more on the mesh than
        on the plane: the diagnosis' discretisation floor is 1.7-4.4 mm
        (0.4 mm on the plane), so only large effects are claimed there
        (docs/chest-wall-phantom.md).
    anatomy : {"parametric", "breast-ct"}
        The breast: the analytic half-ellipsoid with its dense region and
        inclusions, or (chest-wall kind, plane wall) the real prone breast
        CT of ``shared/data/breast_ct_compression``: adipose and skin as
        the bulk, fibroglandular tissue as the dense label, its footprint
        extruded into the muscle layer, and synthetic stiff and soft
        lesions (as many as the size's inclusions; the landmarks) placed by
        the seed. Its field of view is :data:`FOV_CT_MM`.
    level : int, optional
        Compression kind: compress every target at the thesis' level 1-5
        (:data:`THESIS_LEVELS`) instead of the size's default (small: AP
        30 %; full: AP 37 %, CC 49 %). At level 5 (AP 46 %) the full size's
        AP equilibrium is unstable (see :data:`SIZES`): the generator then
        warns of an unstable truth.
    data_dir : path, optional
        The ``breast_ct_compression`` folder for ``anatomy="breast-ct"``
        (default: ``$ITKBIOMECH_SHARED_DATA/breast_ct_compression`` or
        ``../shared/data/breast_ct_compression`` beside the checkout).
    texture : float
        Amplitude of the tissue texture relative to the tissue intensity
        (default :data:`TEXTURE`, 0.22; the scanner noise is 0.03). Lower
        values make the body more like the thesis' gel phantom, homogeneous
        but for its inclusions: image-driven registration (the FFD, block
        matching) then sees less of the interior's motion.
    plate_force : bool
        Compression kind: record each target's top plate force, the truth's
        normal force at full load with a load cell's error
        (:data:`LOAD_CELL_SD`), in ``study.toml`` (``force``, ``force_sd``).
        Where plates prescribe the deformation the images barely show the
        tissue's stiffness; the force does.
    truth : {"model", "independent"}
        How the truth is computed (:data:`~itkbiomech.studies.truth.TRUTH_METHODS`):
        ``"model"`` (default) solves it with the model's own mesh generator,
        problem builder and contact on a finer hexahedral mesh (the size's
        ``truth_element_mm``); ``"independent"`` with
        :mod:`itkbiomech.studies.truth`: quadratic tetrahedra on a
        conforming mesh of the rendered body (``truth_tet_mm``), hard plates
        closed to 0.01 mm by augmented-Lagrangian updates, the set-up read
        from the study's records. A set-up bug of the model then shows in
        the diagnosis instead of cancelling out. Plane chest walls only.
    """

    kind: str = "compression"
    effect: str = "none"
    seed: int = 0
    size: str = "small"
    wall: str = "plane"
    anatomy: str = "parametric"
    level: int | None = None
    data_dir: str | Path | None = None
    texture: float = TEXTURE
    plate_force: bool = True
    truth: str = "model"

    def __post_init__(self):
        if self.truth not in TRUTH_METHODS:
            raise InputError(f"truth must be one of {TRUTH_METHODS}, got {self.truth!r}")
        if self.truth == "independent" and self.wall != "plane":
            raise InputError("the independent truth takes a plane chest wall; --wall ribs needs --truth model")
        if isinstance(self.texture, bool) or not isinstance(self.texture, (int, float)) or \
                not 0.0 <= self.texture <= 1.0:
            raise InputError(f"texture must be a relative amplitude from 0 to 1, got {self.texture!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise InputError(f"seed must be a whole number of at least 0, got {self.seed!r}")
        _check_kind_size(self.kind, self.size, self.wall, self.anatomy, self.level)
        if self.anatomy == "breast-ct":
            breast_ct_file(self.data_dir)          # a missing CT is named before the effect is checked
        effects = self.effects
        if self.kind == "chest-wall" and set(effects) & set(PLATE_EFFECTS):
            raise InputError(f"effect {'+'.join(sorted(set(effects) & set(PLATE_EFFECTS)))!r} needs plates; the "
                             "chest-wall phantom (prone to supine) has none. Use --kind compression")
        if self.kind == "compression" and "chest_wall_sliding" in effects:
            raise InputError("effect 'chest_wall_sliding' needs a chest wall; the compression phantom lies in the "
                             "device with no wall behind it (as the thesis' phantom did). Use --kind chest-wall")
        if self.kind == "chest-wall" and "unloaded_reference" in effects:
            raise InputError("effect 'unloaded_reference' cannot be hidden in the chest-wall phantom: its prone "
                             "source is recorded as loaded, so the baseline already computes the unloaded state")

    @property
    def effects(self) -> tuple:
        """The hidden effects, parsed from ``effect``."""
        return parse_effects(self.effect)


def recorded_setup(spec: PhantomSpec = PhantomSpec()):
    """A phantom's recorded set-up without rendering or solving anything.

    Returns ``(study, labels, grid)``: the :class:`~itkbiomech.studies.folder.Study`
    (in memory; its images do not exist, and the chest-wall kind's rib
    surface is written to a temporary folder) and the anatomy's labels on
    the fine render grid (mm), the same ones :func:`generate_phantom` draws
    for this ``seed``. Meant for benchmarks and solver studies on the
    phantom's geometry, chest wall and plates.
    """
    root = tempfile.mkdtemp(prefix="itkbiomech-setup-") if spec.wall == "ribs" else "."
    study, _, lab_fine, fine = _recorded_setup(np.random.default_rng(int(spec.seed)), spec.size, root,
                                               f"phantom-setup-{spec.seed}", spec.kind, spec.wall, spec.anatomy,
                                               spec.data_dir, spec.level)
    return resolve_chest_wall(study), lab_fine, fine


def generate_phantom(out, spec: PhantomSpec = PhantomSpec(), *, progress=None, replace: bool = False):
    """Write a phantom study folder with a hidden effect; returns ``(Study, PhantomTruth)``.

    Parameters
    ----------
    out : path
        Folder to write (created; a previous study in it is refused unless ``replace``).
    spec : PhantomSpec
        The phantom: kind, anatomy, chest wall, size, compression level,
        hidden effect and seed.
    progress : callable(str), optional
        Receives one line per stage.
    replace : bool
        An ``out`` that already holds a study (``study.toml``) is refused
        unless ``replace``: then the whole previous folder is removed first.
    """
    import itk

    if not isinstance(spec, PhantomSpec):
        raise InputError(f"spec must be a PhantomSpec, got {spec!r}")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(f"the output {out} is a file; give a folder for the study")
    if (out / "study.toml").exists():
        if not replace:
            raise InputError(f"{out} already holds a study (study.toml); choose another folder, or replace it "
                             "(--force, replace=True)")
        shutil.rmtree(out)
    kind, size, wall, anatomy, level, data_dir, seed = (spec.kind, spec.size, spec.wall, spec.anatomy, spec.level,
                                                        spec.data_dir, spec.seed)
    effects = spec.effects
    say = progress or (lambda msg: log.info(msg))
    cfg = SIZES[size]
    rng = np.random.default_rng(int(seed))
    out = Path(out)
    (out / "truth").mkdir(parents=True, exist_ok=True)

    h = cfg["voxel_mm"]
    f = cfg["render_factor"]
    grid = _grid(h, wall, anatomy, kind)
    say(f"phantom: {size} {anatomy} ({grid.size[0]}x{grid.size[1]}x{grid.size[2]} voxels of {h} mm), effect "
        f"{'+'.join(effects)}, seed {seed}")
    name = f"phantom-{'breast-ct-' if anatomy == 'breast-ct' else ''}{'+'.join(effects)}-{seed}"
    study, anat, lab_fine, fine = _recorded_setup(rng, size, out, name, kind, wall, anatomy, data_dir, level)
    source = study.source
    intensity_fine = _mr_intensity(lab_fine, fine, rng, spec.texture).astype(np.float32)
    truth_model, params = _truth_spec(effects, rng, study, kind)

    # Truth physics on a fine mesh of the analytic anatomy (the truth reference).

    rstudy = resolve_chest_wall(study)          # the surface file's full path, for the model functions
    independent = spec.truth == "independent"
    if independent:
        edge = cfg["truth_tet_mm"]
        mesh = body_tetrahedra(lab_fine, fine, edge, planes=flat_faces(study))
        say(f"truth mesh (independent): {mesh.n_elements} quadratic tetrahedra ({edge} mm lattice), "
            f"{3 * mesh.n_nodes} DOFs")
    else:
        edge = cfg["truth_element_mm"]
        mesh = model_mesh(lab_fine, fine, edge, rstudy.chest_wall, planes=flat_planes(study))
        say(f"truth mesh: {mesh.n_elements} hexahedra ({edge} mm), {3 * mesh.n_nodes} DOFs")
    ref_img = image_from_array(intensity_fine, fine)
    ref_lab = image_from_array(lab_fine, fine)
    centres = np.array([q["centre_mm"] for q in anat["inclusions"]])
    if "unloaded_reference" in effects or study.source.loaded:
        say("truth: the source shape carries the source gravity")
        if independent:
            x_source = solve_truth(mesh, truth_model, rstudy, source)
        else:
            sol = solve(build_problem(mesh, truth_model, source, rstudy.chest_wall), n_steps=4,
                        settings=solver_settings())
            x_source = sol.positions
    else:
        x_source = mesh.nodes
    fine_src = _warp_fine(mesh, x_source, ref_img, ref_lab, fine)
    src_centres = map_points(mesh, x_source, centres, outside="nearest")
    scans = {"source": (fine_src, src_centres)}
    stability, forces = {}, {}
    for t in study.targets:
        say(f"truth: target {t.name!r} ({len(t.plates)} plates, gravity {t.gravity})")
        details = {}
        try:
            if independent:
                x_t = solve_truth(mesh, dataclasses.replace(truth_model, loaded=False), rstudy, t, details=details)
            else:
                x_t = simulate(mesh, dataclasses.replace(truth_model, loaded=False), rstudy, t, details=details)
        except SolverError as exc:
            # a truth without equilibrium is the generator's failure, not the
            # study's (compression/anisotropy seed 2 stalled at 97.6 % of the load
            # until the fibre term was made strongly elliptic in compression)
            raise SolverError(f"phantom {kind} {'+'.join(effects)} seed {seed}: the truth has no solution for "
                              f"target {t.name!r} on the {edge} mm truth mesh ({exc}); "
                              f"no study was written: choose another seed",
                              last_converged=exc.last_converged, failed_step=exc.failed_step) from exc
        stability[t.name] = details["negative_eigenvalues"]
        forces[t.name] = details["plate_forces_n"]
        if stability[t.name]:
            say(f"warning: the truth's equilibrium for target {t.name!r} is unstable: its tangent has "
                f"{stability[t.name]} negative eigenvalue(s) (a saddle point), so the 'measured' shape is one "
                "that a real body would leave")
        scans[t.name] = (_warp_fine(mesh, x_t, ref_img, ref_lab, fine), map_points(mesh, x_t, centres,
                                                                                    outside="nearest"))
        # the exact correspondence of this target with the source, for judging registrations (never read by
        # the diagnosis): target voxel -> the source point the truth carried there
        write_displacement_field(fe_displacement_field(mesh.with_nodes(x_source), x_t, grid),
                                 out / "truth" / truth_field_name(t.name))

    # "Measure" every scan on the coarse grid.
    for s in (source,) + study.targets:
        (img_f, lab_f), pts = scans[s.name]
        img = _measure(img_f, f, rng).astype(np.float32)
        lab = _majority_labels(lab_f, f)
        itk.imwrite(image_from_array(img, grid), str(out / s.image), compression=True)
        itk.imwrite(image_from_array(lab, grid), str(out / s.labels), compression=True)
        write_landmarks(out / s.landmarks, {q["name"]: p for q, p in zip(anat["inclusions"], pts)})
    if spec.plate_force and kind == "compression":
        # the load cell of each moving plate: the truth's force with its error (drawn after the images)
        study = dataclasses.replace(study, targets=tuple(dataclasses.replace(t, plates=tuple(
            p if p.rests else dataclasses.replace(p, force_n=float(f * (1.0 + LOAD_CELL_SD * rng.standard_normal())),
                                                  force_sd_n=float(LOAD_CELL_SD * f))
            for p, f in zip(t.plates, forces[t.name]))) for t in study.targets))
    write_study(study)
    truth = PhantomTruth(kind, effects, int(seed), size, params,
                         [{**q, "centre_mm": list(map(float, q["centre_mm"]))} for q in anat["inclusions"]],
                         anatomy)
    (out / "truth" / "truth.json").write_text(json.dumps({**truth.to_json(), "truth_spec": truth_model.describe(),
                                                          "truth_method": spec.truth,
                                                          "truth_mesh": {"cell": mesh.cell, "edge_mm": edge,
                                                                         "elements": mesh.n_elements,
                                                                         "nodes": mesh.n_nodes},
                                                          "truth_mesh_elements": mesh.n_elements,
                                                          "texture": spec.texture,
                                                          "truth_negative_eigenvalues": stability,
                                                          "truth_plate_forces_n": forces}, indent=2))
    say(f"wrote {out / 'study.toml'}")

    return read_study(out).validate(), truth


def _warp_fine(mesh, x_def, ref_img, ref_lab, fine):
    """The analytic anatomy carried to the deformed positions, on the fine grid (pull-back, body only)."""
    import itk

    fe = fe_displacement_field(mesh, x_def, fine)
    blank = image_from_array(np.zeros(fine.shape, np.float32), fine)
    img = warp_image(ref_img, fe.transform, reference_image=blank, mask=fe.mask)
    lab = warp_labels(ref_lab, fe.transform, reference_image=blank, mask=fe.mask)
    return itk.array_from_image(img), itk.array_from_image(lab).astype(np.uint8)
