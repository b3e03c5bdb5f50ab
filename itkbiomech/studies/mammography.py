"""MRI to mammogram: FE compression of a labelled breast, pseudo X-ray, pose estimation (thesis chapter 6).

A breast (half-ellipsoid on the chest wall, x anterior, z up) with tissue
labels is compressed between two frictionless plates normal to z (the beam
axis of a craniocaudal view) under gravity; the breast's *roll* about its
antero-posterior axis relative to the plates is an unknown boundary
condition that changes the deformation, its *yaw* about the beam axis is a
rigid in-plane rotation of the projection. The deformed labels (FE pull-back
field, :func:`~itkbiomech.warp.warp_labels`) are projected with exact path
lengths and Beer-Lambert into a "for presentation" pseudo mammogram.

Pose estimation follows the thesis: translation from the nipple landmark,
yaw by NCC-driven rigid rotation about the nipple, roll by a sweep that
re-runs the FE compression for each value; a stiffness sweep at the best
roll gives the second sensitivity curve (thesis figure 6.9).

Units: the mesh in m (the mechanics' unit), images and detector in mm.
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np
from scipy import optimize

from ..drr.align import masked_ncc, resample_on_detector
from ..drr.geometry import ProjectionGeometry, VolumePose, rotation_matrix
from ..drr.project import projected_mask, pseudo_xray
from ..drr.xray import attenuation_from_tissues, for_presentation
from ..errors import InputError
from ..itk_adapters import ImageGrid, image_from_array
from ..mechanics import Contact, Frictionless, Gravity, NeoHookean, Problem, RigidPlate, fixed, solve
from ..mesh import hemisphere_mesh
from ..metrics.landmarks import mask_measures
from ..transform import fe_displacement_field
from ..units import M_TO_MM, MM
from ..warp import warp_labels

__all__ = ["BreastPhantom", "CompressionView", "simulate_view", "view_geometry", "estimate_pose",
           "sensitivity_figure", "clinical_target"]

log = logging.getLogger(__name__)

TISSUES = {1: "adipose", 2: "glandular", 3: "carcinoma"}


@dataclasses.dataclass(frozen=True)
class BreastPhantom:
    """A labelled half-ellipsoidal breast on a flat chest wall (mm).

    The chest wall is the plane x = 0, the nipple at ``(depth, 0, 0)``;
    ``width`` and ``height`` are full extents along y and z. A glandular
    ellipsoid sits behind the nipple, a spherical carcinoma (label 3) at
    ``tumour_mm`` with ``tumour_radius_mm``.
    """

    depth_mm: float = 60.0
    width_mm: float = 140.0
    height_mm: float = 110.0
    tumour_mm: tuple = (30.0, 22.0, 18.0)
    tumour_radius_mm: float = 8.0
    voxel_mm: float = 1.5
    mesh_n: int = 8

    def semi_axes_mm(self) -> np.ndarray:
        return np.array([self.depth_mm, 0.5 * self.width_mm, 0.5 * self.height_mm])

    def label_array(self):
        """Labels (nz, ny, nx) and the breast-frame grid (origin, spacing) they lie on."""
        a = self.semi_axes_mm()
        h = float(self.voxel_mm)
        lo = np.array([0.0, -a[1], -a[2]]) - 2 * h
        n = np.ceil((np.array([a[0], a[1], a[2]]) * np.array([1, 2, 2]) + 4 * h) / h).astype(int)
        x = lo[0] + h * (np.arange(n[0]) + 0.5)
        y = lo[1] + h * (np.arange(n[1]) + 0.5)
        z = lo[2] + h * (np.arange(n[2]) + 0.5)
        Z, Y, X = np.meshgrid(z, y, x, indexing="ij")
        r = (X / a[0]) ** 2 + (Y / a[1]) ** 2 + (Z / a[2]) ** 2
        lab = np.zeros(Z.shape, np.uint8)
        lab[(r <= 1) & (X >= 0)] = 1
        g = ((X - 0.45 * a[0]) / (0.4 * a[0])) ** 2 + (Y / (0.45 * a[1])) ** 2 + (Z / (0.4 * a[2])) ** 2
        lab[(g <= 1) & (lab == 1)] = 2
        t = np.asarray(self.tumour_mm, dtype=float)
        lab[((X - t[0]) ** 2 + (Y - t[1]) ** 2 + (Z - t[2]) ** 2 <= self.tumour_radius_mm ** 2) & (lab > 0)] = 3
        return lab, lo + 0.5 * h, np.full(3, h)

    def mesh(self):
        """Hexahedral half-ellipsoid (m): node set ``base`` on the chest wall, surface ``dome``."""
        m = hemisphere_mesh(1.0, self.mesh_n, dome="up")
        # hemisphere: base z = 0, dome +z  ->  breast: base x = 0, dome +x
        return m.with_nodes(m.nodes[:, [2, 0, 1]] * self.semi_axes_mm() * MM)


@dataclasses.dataclass(frozen=True)
class CompressionView:
    """A craniocaudal set-up: plates normal to z, the beam along -z onto a detector below.

    Parameters
    ----------
    roll_deg : float
        Rotation of the breast about its antero-posterior (x) axis relative
        to the plates, through the chest-wall centre.
    compression : float
        Plate separation as a fraction of the phantom's height (its extent
        along z before the roll); the plates close symmetrically about z = 0.
    c1_pa : float
        Neo-Hookean C1 of all tissues (Pa).
    pixel_mm : float
        Detector pixel pitch.
    """

    roll_deg: float = 0.0
    compression: float = 0.5
    c1_pa: float = 400.0
    pixel_mm: float = 0.5
    contact_stiffness: float = 2e7      # Pa/m, penalty of the frictionless plates
    n_steps: int = 10


def _rotation_x(deg):
    return rotation_matrix((1.0, 0.0, 0.0), deg)


def simulate_view(phantom: BreastPhantom, view: CompressionView, *, pose=None, noise: float = 0.0, seed: int = 0,
                  progress=None) -> dict:
    """FE-compress the phantom at ``view.roll_deg``, warp its labels, make the pseudo mammogram.

    ``pose`` (a :class:`~itkbiomech.drr.geometry.VolumePose`) places the
    compressed breast in the beam (e.g. a yaw about the nipple: the
    "clinical" view); ``noise`` adds Gaussian noise of that fraction of the
    image range.

    Returns
    -------
    dict
        ``image`` (presentation pseudo mammogram, (nv, nu)), ``geometry``,
        ``labels`` (deformed label image on the beam-aligned grid),
        ``nipple_mm`` (deformed nipple, world mm), ``solution``.
    """
    if not 0.2 <= view.compression < 1.0:
        raise InputError(f"compression must be a fraction in [0.2, 1), got {view.compression!r}")
    R = _rotation_x(view.roll_deg)
    ref = phantom.mesh()
    mesh = ref.with_nodes(ref.nodes @ R.T)
    P = mesh.nodes
    half_gap = 0.5e-3 * view.compression * phantom.height_mm       # plates at z = +-half_gap (m)
    law = Frictionless(cn=view.contact_stiffness, onset=1e-6)
    zmin, zmax = P[:, 2].min(), P[:, 2].max()
    contacts = [Contact(RigidPlate((0, 0, zmax), (0, 0, -1.0), translation=(0, 0, half_gap - zmax)), law,
                        slave="dome", name="top"),
                Contact(RigidPlate((0, 0, zmin), (0, 0, 1.0), translation=(0, 0, -half_gap - zmin)), law,
                        slave="dome", name="bottom")]
    # The chest wall slides in its plane (the breast is pulled between the
    # plates); one centre node and one side node remove the rigid motions.
    base = mesh.node_set("base")
    xb = P[base]
    centre = base[np.argmin(np.linalg.norm(xb[:, 1:], axis=1))]
    side = base[np.argmax(xb[:, 1] - np.abs(xb[:, 2]))]
    bcs = [fixed(base, "x"), fixed([centre], "yz"), fixed([side], "z")]
    prob = Problem(mesh, NeoHookean(c1=float(view.c1_pa), density=1000.0), bcs, [Gravity((0.0, 0.0, -9.81))],
                   contacts=contacts)
    if progress:
        progress(f"FE compression: roll {view.roll_deg:.1f} deg, C1 {view.c1_pa:.0f} Pa, "
                 f"{mesh.n_nodes * 3} DOFs")
    sol = solve(prob, n_steps=view.n_steps)
    # Labels in the rolled breast frame (an ITK direction), pulled back onto
    # a beam-aligned grid around the compressed breast.
    lab, origin, spacing = phantom.label_array()
    labels_ref = image_from_array(lab, ImageGrid(lab.shape[::-1], spacing, R @ origin, R))
    x_mm = sol.positions * M_TO_MM
    h = float(phantom.voxel_mm)
    lo = x_mm.min(axis=0) - 2 * h
    hi = x_mm.max(axis=0) + 2 * h
    n = np.ceil((hi - lo) / h).astype(int) + 1
    beam_grid = ImageGrid(tuple(int(v) for v in n), np.full(3, h), lo, np.eye(3))
    fe = fe_displacement_field(mesh, sol, beam_grid)
    deformed = warp_labels(labels_ref, fe.transform, reference_image=image_from_array(
        np.zeros(beam_grid.shape, np.uint8), beam_grid), mask=fe.mask)
    geom = view_geometry(phantom, view)
    mu = attenuation_from_tissues(TISSUES)
    image = for_presentation(pseudo_xray(deformed, geom, mu, pose=pose), geom.pixel_spacing_mm)
    if noise:
        image = image + noise * np.ptp(image) * np.random.default_rng(seed).standard_normal(image.shape)
    nipple = x_mm[int(np.argmax(ref.nodes[:, 0]))]
    if pose is not None:
        nipple = pose.apply(nipple[None, :])[0]
    return {"image": image, "geometry": geom, "labels": deformed, "nipple_mm": nipple, "pose": pose,
            "solution": sol, "view": view}


def view_geometry(phantom: BreastPhantom, view: CompressionView):
    """The craniocaudal detector of a view: fixed by the phantom and the plate gap, not by the solution.

    The source 600 mm above the isocentre (mid-gap, over the middle of the
    breast's depth), the beam along -z, the detector just below the bottom
    plate and the deformed grid; columns along x (towards the nipple), rows
    along -y.
    """
    half_gap = 0.5 * view.compression * phantom.height_mm
    sod = 600.0
    margin = 3.0 * phantom.voxel_mm + 1.0
    sdd = sod + half_gap + margin
    extent = np.array([1.5 * phantom.depth_mm + 20.0, 1.3 * phantom.width_mm + 20.0]) * sdd / sod
    size = np.ceil(extent / view.pixel_mm).astype(int)
    return ProjectionGeometry(sdd, sod, (int(size[0]), int(size[1])), (view.pixel_mm, view.pixel_mm),
                              isocentre_mm=(0.6 * phantom.depth_mm, 0.0, 0.0), beam_axis=(0.0, 0.0, -1.0),
                              detector_u=(1.0, 0.0, 0.0))


def _rigid_about(uv_centre, angle_deg, t):
    """2-D map x -> R (x - c) + c + t as (tu, tv, angle) about (0, 0): R x + (c - R c + t)."""
    a = np.deg2rad(angle_deg)
    Rm = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    c = np.asarray(uv_centre, dtype=float)
    off = c - Rm @ c + np.asarray(t, dtype=float)
    return off[0], off[1], angle_deg


def _align_yaw(target, model, geom, nipple_target_uv, nipple_model_uv, max_yaw_deg=45.0):
    """Yaw by NCC about the nipple, translation from the nipple landmark.

    Finds the map ``T`` (model coordinates of target points) with the model
    nipple mapped onto the target nipple: ``T(x) = R(-yaw) (x - n_t) + n_m``.
    Returns (yaw_deg, params of T about (0, 0), NCC).
    """
    nt, nm = np.asarray(nipple_target_uv), np.asarray(nipple_model_uv)
    m = np.ones(target.shape, bool)

    def params(yaw):
        # x -> R(-yaw)(x - nt) + nm
        return _rigid_about(nt, -yaw, nm - nt)

    def cost(yaw):
        return -masked_ncc(target, resample_on_detector(model, geom, params(yaw)), m)

    grid = np.arange(-max_yaw_deg, max_yaw_deg + 1e-9, 5.0)
    vals = [cost(y) for y in grid]
    y0 = grid[int(np.argmin(vals))]
    res = optimize.minimize_scalar(cost, bounds=(y0 - 5.0, y0 + 5.0), method="bounded",
                                   options={"xatol": 0.01})
    return float(res.x), params(float(res.x)), float(-res.fun)


def _detector_uv(geom, point_mm):
    return geom.project_points(np.asarray(point_mm, dtype=float)[None, :])[0]


def _tumour_smad(model_view, params, target_mask, geom):
    """SMAD (mm) of the model's projected tumour, moved by the 2-D map, against the target's."""
    mm = projected_mask(model_view["labels"], geom, 3).astype(float)
    moved = resample_on_detector(mm, geom, params) > 0.5
    if not moved.any():
        return float("nan")
    return mask_measures(moved, target_mask, geom.pixel_spacing_mm[::-1])["smad_mm"]


def estimate_pose(phantom: BreastPhantom, target: dict, *, rolls=(-40, -30, -20, -10, 0, 10, 20),
                  c1_values=(90.0, 200.0, 500.0), base_view: CompressionView = CompressionView(),
                  progress=None) -> dict:
    """The thesis' pose estimation against a target mammogram.

    Parameters
    ----------
    target : dict
        ``image`` (nv, nu) on ``geometry`` (the model's detector: same pitch,
        same size), ``nipple_uv`` (detector mm of the nipple landmark) and,
        for the SMAD curve, ``tumour_mask`` (bool (nv, nu)).
    rolls : sequence of float
        Roll sweep (deg); every value re-runs the FE compression.
    c1_values : sequence of float
        Stiffness sweep (Pa) at the best roll.

    Returns
    -------
    dict
        ``roll_curve`` and ``c1_curve`` (lists of {roll|c1, yaw_deg, ncc,
        smad_mm}), ``best`` (the row of the best NCC), ``initial`` (roll 0,
        yaw 0, nipple-aligned: the visual set-up).
    """
    T = np.asarray(target["image"], dtype=float)
    mask = target.get("tumour_mask")

    def evaluate(view, with_yaw=True):
        sim = simulate_view(phantom, view, progress=progress)
        geom = sim["geometry"]
        if sim["image"].shape != T.shape:
            raise InputError(f"the model's detector {sim['image'].shape} differs from the target's {T.shape}; "
                             "make the target with the same phantom extent and pixel pitch")
        nm = _detector_uv(geom, sim["nipple_mm"])
        if with_yaw:
            yaw, params, ncc = _align_yaw(T, sim["image"], geom, target["nipple_uv"], nm)
        else:
            yaw, params = 0.0, _rigid_about(target["nipple_uv"], 0.0, nm - np.asarray(target["nipple_uv"]))
            ncc = masked_ncc(T, resample_on_detector(sim["image"], geom, params), np.ones(T.shape, bool))
        smad = _tumour_smad(sim, params, mask, geom) if mask is not None else float("nan")
        return {"yaw_deg": yaw, "ncc": ncc, "smad_mm": smad}

    initial = {"roll_deg": 0.0, **evaluate(dataclasses.replace(base_view, roll_deg=0.0), with_yaw=False)}
    roll_curve = []
    for r in rolls:
        row = {"roll_deg": float(r), **evaluate(dataclasses.replace(base_view, roll_deg=float(r)))}
        roll_curve.append(row)
        if progress:
            progress(f"  roll {r:+.0f} deg: yaw {row['yaw_deg']:.2f} deg, NCC {row['ncc']:.4f}, "
                     f"tumour SMAD {row['smad_mm']:.2f} mm")
    best = max(roll_curve, key=lambda row: row["ncc"])
    c1_curve = []
    for c1 in c1_values:
        row = {"c1_pa": float(c1), **evaluate(dataclasses.replace(base_view, roll_deg=best["roll_deg"], c1_pa=c1))}
        c1_curve.append(row)
        if progress:
            progress(f"  C1 {c1:.0f} Pa: NCC {row['ncc']:.4f}, tumour SMAD {row['smad_mm']:.2f} mm")
    return {"initial": initial, "roll_curve": roll_curve, "best": best, "c1_curve": c1_curve}


def sensitivity_figure(result: dict, path, *, truth: dict | None = None):
    """NCC and tumour SMAD against roll and against C1 (thesis figure 6.9) as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(12, 4.5), constrained_layout=True)
    for a, key, curve, label in ((ax[0], "roll_deg", result["roll_curve"], "roll (deg)"),
                                 (ax[1], "c1_pa", result["c1_curve"], "C1 (Pa)")):
        x = [row[key] for row in curve]
        a.plot(x, [row["smad_mm"] for row in curve], "o-", color="tab:red", label="tumour SMAD")
        a.set_xlabel(label)
        a.set_ylabel("tumour SMAD (mm)", color="tab:red")
        b = a.twinx()
        b.plot(x, [row["ncc"] for row in curve], "s--", color="tab:blue", label="NCC")
        b.set_ylabel("NCC", color="tab:blue")
        if truth and key in truth:
            a.axvline(truth[key], color="k", lw=0.8, ls=":")
    ax[0].set_title("roll sweep (yaw by NCC about the nipple at each roll)")
    ax[1].set_title(f"stiffness sweep at roll {result['best']['roll_deg']:.0f} deg")
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def clinical_target(phantom: BreastPhantom, view: CompressionView, *, yaw_deg: float, offset_mm=(0.0, 0.0),
                    noise: float = 0.02, progress=None) -> dict:
    """A "clinical" pseudo mammogram at an unknown roll (in ``view``) and yaw about the nipple.

    Returns the dict :func:`estimate_pose` takes (``image``, ``nipple_uv``,
    ``tumour_mask``) plus the truth (``roll_deg``, ``yaw_deg``).
    """
    plain = simulate_view(phantom, view, progress=progress)
    geom = plain["geometry"]
    t = float(offset_mm[0]) * geom.u + float(offset_mm[1]) * geom.v
    # The detector's rotation sense: u towards v is a positive rotation about w.
    pose = VolumePose(rotation_matrix(geom.w, yaw_deg), t, plain["nipple_mm"])
    mu = attenuation_from_tissues(TISSUES)
    image = for_presentation(pseudo_xray(plain["labels"], geom, mu, pose=pose), geom.pixel_spacing_mm)
    image = image + noise * np.ptp(image) * np.random.default_rng(1).standard_normal(image.shape)
    nipple = pose.apply(plain["nipple_mm"][None, :])[0]
    return {"image": image, "geometry": geom, "nipple_uv": _detector_uv(geom, nipple),
            "tumour_mask": projected_mask(plain["labels"], geom, 3, pose=pose), "roll_deg": view.roll_deg,
            "yaw_deg": float(yaw_deg), "c1_pa": view.c1_pa}
