"""Pseudo X-ray verification: closed-form path lengths, ITK's ray caster, Beer-Lambert, pose recovery."""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from ..drr.align import align_pose
from ..drr.geometry import ProjectionGeometry, VolumePose, rotation_matrix
from ..drr.project import itk_ray_cast_drr, project_intensity, project_labels, pseudo_xray
from ..drr.xray import attenuation_from_tissues, for_presentation
from ..itk_adapters import ImageGrid, image_from_array
from ..units import MM
from .common import CaseResult, run_flat, timed

__all__ = ["run_drr_verification", "CASES", "phantom_labels"]


def _ellipsoid_chords(src, targets, centre, axes):
    """Closed-form chord length (mm) of segments src -> targets through an ellipsoid."""
    d = targets - src
    a = ((d / axes) ** 2).sum(axis=1)
    b = 2.0 * (((src - centre) / axes) * (d / axes)).sum(axis=1)
    c = (((src - centre) / axes) ** 2).sum() - 1.0
    disc = b * b - 4.0 * a * c
    return np.where(disc > 0, np.sqrt(np.maximum(disc, 0.0)) / a, 0.0) * np.linalg.norm(d, axis=1)


def _box_chords(src, targets, lo, hi):
    d = targets - src
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (lo - src) / d, (hi - src) / d
    a0 = np.nanmax(np.minimum(t1, t2), axis=1)
    a1 = np.nanmin(np.maximum(t1, t2), axis=1)
    return np.clip(np.minimum(a1, 1.0) - np.maximum(a0, 0.0), 0.0, None) * np.linalg.norm(d, axis=1)


@timed
def analytic_ellipsoid():
    """Path lengths through a voxelised ellipsoid and box (oblique beam, rotated pose) against the closed forms.

    The box's faces lie on voxel boundaries, so its path lengths are exact
    (1e-9 relative). The ellipsoid's voxel staircase makes each ray's length
    differ from the smooth chord by up to a voxel per crossing: the mean
    relative error (rays with more than half the longest chord, away from the
    silhouette) must stay below 0.5 % and the RMS error must halve with the
    voxel size (first-order convergence to the closed form).
    """
    geom = ProjectionGeometry(650.0, 500.0, (100, 90), (0.9, 0.9), beam_axis=(0.15, -0.1, 1.0))
    pose = VolumePose(rotation_matrix((1.0, 2.0, 0.5), 15.0), np.array([1.0, 2.0, 0.0]), np.zeros(3))
    centre, axes = np.array([1.0, -2.0, 0.5]), np.array([25.0, 20.0, 15.0])
    src = pose.inverse_apply(geom.source[None, :])[0]
    tgt = pose.inverse_apply(geom.pixel_centres().reshape(-1, 3))
    rms, mean, box_err = [], [], 0.0
    for h in (0.5, 0.25):
        n = (int(round(64 / h)), int(round(64 / h)), int(round(40 / h)))
        grid = ImageGrid(n, np.full(3, h), np.array([-32.0, -32.0, -20.0]) + 0.5 * h, np.eye(3))
        P = grid.physical_points()
        lab = (np.linalg.norm((P - centre) / axes, axis=-1) <= 1).astype(np.uint8)
        # A box on voxel boundaries (label 2) outside the ellipsoid, in the corner of the volume.
        lo, hi = np.array([-32.0, -32.0, -20.0]) + np.array([2.0, 2.0, 1.0]), np.array([-20.0, -24.0, -12.0])
        inb = np.all((P > lo) & (P < hi), axis=-1)
        lab[inb & (lab == 0)] = 2
        L, _ = project_labels(image_from_array(lab, grid), geom, pose=pose, labels=[1, 2])
        L = L.reshape(-1, 2)
        ref = _ellipsoid_chords(src, tgt, centre, axes)
        keep = ref > 0.5 * ref.max()
        rel = (L[keep, 0] - ref[keep]) / ref[keep]
        rms.append(float(np.sqrt(np.mean(rel ** 2))))
        mean.append(float(rel.mean()))
        # The voxelised box equals the ideal box (faces on voxel boundaries);
        # rays grazing the ellipsoid's box overlap are excluded by construction.
        rb = _box_chords(src, tgt, lo, hi)
        hit = rb > 1.0
        box_err = max(box_err, float(np.max(np.abs(L[hit, 1] - rb[hit]) / rb[hit])) if hit.any() else np.inf)
    order = rms[0] / rms[1]
    out = [CaseResult.below("analytic_ellipsoid_mean", 0.005, abs(mean[1]), dofs=0,
                            description="mean relative path-length error, 0.25 mm voxels",
                            details={"rms_relative": rms, "mean_relative": mean, "voxel_mm": [0.5, 0.25],
                                     "rms_ratio": order}),
           CaseResult.compare("analytic_ellipsoid_order", 2.0, order, tolerance=0.15, dofs=0,
                              description="RMS error ratio at 0.5 / 0.25 mm voxels (first order)"),
           CaseResult.below("analytic_box", 1e-9, box_err, dofs=0, description="largest relative error, box")]
    return out


def _smooth_volume(grid, seed=0):
    rng = np.random.default_rng(seed)
    P = grid.physical_points()
    half = 0.5 * np.asarray(grid.size) * grid.spacing
    inside = np.linalg.norm((P - grid.origin - half) / (0.8 * half), axis=-1) < 1
    vol = ndimage.gaussian_filter(rng.random(grid.shape), 2.0) * inside
    return ndimage.gaussian_filter(vol, 1.0)


@timed
def itk_agreement():
    """The intensity DRR against ITK's RayCastInterpolateImageFunction: relative RMS < 0.5 %."""
    grid = ImageGrid((64, 60, 50), np.array([1.0, 1.1, 1.2]), np.array([-32.0, -33.0, -30.0]), np.eye(3))
    img = image_from_array(_smooth_volume(grid).astype(np.float32), grid)
    geom = ProjectionGeometry(700.0, 500.0, (96, 80), (1.0, 1.0), isocentre_mm=(0.0, -3.0, 0.0))
    out = []
    rotated = VolumePose(rotation_matrix((0.2, 1.0, 0.1), 12.0), np.array([2.0, -3.0, 1.0]), np.zeros(3))
    for name, pose, method in (("identity", None, "auto"), ("rotated", rotated, "auto"),
                               ("rotated_warp", rotated, "warp")):
        ours = project_intensity(img, geom, pose=pose, method=method)
        ref = itk_ray_cast_drr(img, geom, pose=pose)
        m = ref > 0.05 * ref.max()
        rel = float(np.sqrt(np.mean((ours[m] - ref[m]) ** 2)) / np.sqrt(np.mean(ref[m] ** 2)))
        out.append(CaseResult.below(f"itk_agreement_{name}", 0.005, rel, dofs=0,
                                    description="relative RMS difference from ITK's ray caster"
                                                + (" (shear-warp)" if method == "warp" else ""),
                                    details={"pixels": int(m.sum()), "max_itk": float(ref.max())}))
    return out


@timed
def beer_lambert():
    """Two tissue slabs: I / I0 = exp(-(mu1 L1 + mu2 L2)) with L = thickness / cos(angle) on every ray."""
    grid = ImageGrid((120, 120, 40), np.array([1.0, 1.0, 0.5]), np.array([-59.5, -59.5, -9.75]), np.eye(3))
    P = grid.physical_points()
    lab = np.where(P[..., 2] < 0.0, 1, 2).astype(np.uint8)       # 10 mm of each, z in (-10, 0) and (0, 10)
    mu = {1: 79.0, 2: 104.0}
    geom = ProjectionGeometry(660.0, 600.0, (60, 60), (1.2, 1.2))
    I = pseudo_xray(image_from_array(lab, grid), geom, mu)
    d = geom.pixel_centres().reshape(-1, 3) - geom.source
    cos = d[:, 2] / np.linalg.norm(d, axis=1)
    # Rays leaving the slab through its sides are excluded (|u|, |v| small enough).
    ref = np.exp(-(79.0 * 10.0 + 104.0 * 10.0) * MM / cos).reshape(I.shape)
    return CaseResult.below("beer_lambert", 1e-9, float(np.max(np.abs(I / ref - 1.0))), dofs=0,
                            description="largest relative difference from the closed form over the detector",
                            details={"transmission_centre": float(I.max()), "pixels": int(I.size)})


def phantom_labels(spacing_mm: float = 1.0):
    """The thesis' phantom in miniature: an ellipsoidal bulk (1) with a solid (2) and a cystic (3) inclusion."""
    h = float(spacing_mm)
    n = (int(round(100 / h)), int(round(90 / h)), int(round(50 / h)))
    grid = ImageGrid(n, np.full(3, h), np.array([-50.0, -45.0, -25.0]) + 0.5 * h, np.eye(3))
    P = grid.physical_points()
    lab = np.zeros(grid.shape, np.uint8)
    lab[np.linalg.norm(P / np.array([45.0, 40.0, 22.0]), axis=-1) < 1] = 1
    lab[np.linalg.norm((P - [12.0, -8.0, 2.0]) / np.array([6.0, 5.0, 5.0]), axis=-1) < 1] = 2
    lab[np.linalg.norm((P - [-15.0, 10.0, -3.0]) / np.array([8.0, 8.0, 6.0]), axis=-1) < 1] = 3
    return image_from_array(lab, grid)


@timed
def pose_recovery(offset_mm=(3.0, -2.0), angle_deg=4.0):
    """A pseudo X-ray at a known pose (in-plane offset, rotation about the beam) registered back: 0.5 mm, 0.5 deg."""
    labels = phantom_labels()
    mu = attenuation_from_tissues({1: "bulk", 2: "solid", 3: "cyst"})
    geom = ProjectionGeometry(660.0, 600.0, (120, 110), (1.0, 1.0))

    def project(pose):
        return for_presentation(pseudo_xray(labels, geom, mu, pose=pose), geom.pixel_spacing_mm)

    true = VolumePose(rotation_matrix(geom.w, angle_deg), offset_mm[0] * geom.u + offset_mm[1] * geom.v, np.zeros(3))
    res = align_pose(project, project(true), geom)
    dR = res.pose.rotation @ true.rotation.T
    ang = float(np.rad2deg(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))))
    # Translation error: where the pose puts the inclusions and the phantom centre.
    pts = np.array([[0.0, 0.0, 0.0], [12.0, -8.0, 2.0], [-15.0, 10.0, -3.0]])
    err = float(np.linalg.norm(res.pose.apply(pts) - true.apply(pts), axis=1).max())
    det = {"iterations": len(res.history), "converged": res.converged, "history": res.history}
    out = [CaseResult.below("pose_recovery_mm", 0.5, err, dofs=0, unit="mm",
                            description="largest point error of the recovered pose", details=det),
           CaseResult.below("pose_recovery_deg", 0.5, ang, dofs=0, unit="deg",
                            description="rotation error of the recovered pose")]
    for r in out:
        r.passed = bool(r.passed and res.converged)
    return out


@timed
def tetra_box():
    """The tetrahedral mesh projector against the closed-form chords of a box and a linear field's integrals.

    A 70 x 50 x 30 mm box of 630 tetrahedra, an oblique beam; the field is
    linear, so its integral along a chord is the chord times the value at
    its midpoint. Exact up to the 0.1 micrometre shift of the source that
    breaks ties with faces: largest errors below 1e-3 mm.
    """
    from ..drr.tetra import project_tetrahedra
    from ..mesh import box_mesh
    from ..mesh.generators import tetrahedralize

    m = tetrahedralize(box_mesh((7, 5, 3), (0.07, 0.05, 0.03)))
    X = m.nodes * 1000.0 - np.array([35.0, 25.0, 15.0])
    geom = ProjectionGeometry(600.0, 550.0, (90, 70), (1.0, 1.0), beam_axis=(0.1, 0.05, 1.0))
    a = np.array([0.01, -0.02, 0.005])
    L, V = project_tetrahedra(X, m.elements, geom, values=0.3 + X @ a)
    P = geom.pixel_centres().reshape(-1, 3)
    chord = _box_chords(geom.source, P, X.min(0), X.max(0))
    d = P - geom.source
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (X.min(0) - geom.source) / d, (X.max(0) - geom.source) / d
    mid = geom.source + 0.5 * (np.nanmax(np.minimum(t1, t2), axis=1) + np.nanmin(np.maximum(t1, t2), axis=1))[:, None] * d
    integral = chord * (0.3 + mid @ a)
    return [CaseResult.below("tetra_box_chords", 1e-3, float(np.abs(L.ravel() - chord).max()), dofs=0,
                             description="largest chord error (mm) of the tetrahedral projector",
                             details={"rays_hit": int((chord > 0).sum())}),
            CaseResult.below("tetra_box_field", 1e-3, float(np.abs(V.ravel() - integral).max()), dofs=0,
                             description="largest error of a linear nodal field's line integral")]


CASES = {
    "analytic_ellipsoid": analytic_ellipsoid,
    "tetra_box": tetra_box,
    "itk_agreement": itk_agreement,
    "beer_lambert": beer_lambert,
    "pose_recovery": pose_recovery,
}


def run_drr_verification(names=None, *, progress=None):
    """Run the DRR verification cases; returns a flat list of CaseResults."""
    return run_flat(CASES, names, suite="drr", progress=progress)
