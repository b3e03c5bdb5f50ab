"""Block-matching, similarity, landmark and statistics verification.

Known synthetic deformations (a sub-voxel translation, a smooth random
field made with ITK's resampler), closed forms (two shifted spheres) and
published reference outputs (R's ``t.test`` on the sleep data, ``aov`` and
``TukeyHSD`` on PlantGrowth).
"""

from __future__ import annotations

import numpy as np
from scipy import integrate, ndimage

from ..itk_adapters import ImageGrid, image_from_array, vector_image_from_array
from ..metrics import block_matching, landmark_measures, ncc2
from ..metrics import statistics as st
from ..metrics.blockmatching import itk_block_matching, itk_safe_points
from ..studies.texture import textured_image
from ..transform import displacement_field_transform
from ..warp import warp_image
from .common import CaseResult, run_flat, timed

__all__ = ["run_blockmatching_verification", "CASES"]


def interior_mask(grid: ImageGrid, margin_mm: float):
    """A uint8 mask image on ``grid``: 1 farther than ``margin_mm`` (mm) from every face of the grid."""
    m = np.zeros(grid.shape, dtype=np.uint8)
    b = np.ceil(margin_mm / grid.spacing[::-1]).astype(int)
    m[b[0]:-b[0], b[1]:-b[1], b[2]:-b[2]] = 1
    return image_from_array(m, grid)


@timed
def known_translation(shift_mm=(0.3, -1.7, 2.45)):
    """A textured volume (1 x 1 x 1.5 mm voxels) and its sub-voxel shift: every valid block within 0.1 voxel."""
    import itk

    grid = ImageGrid((56, 56, 40), np.array([1.0, 1.0, 1.5]), np.zeros(3), np.eye(3))
    moving = textured_image(grid, correlation_mm=2.0, seed=1)
    t = itk.TranslationTransform[itk.D, 3].New()
    t.SetOffset([float(v) for v in shift_mm])
    fixed = warp_image(moving, t, interpolator="bspline")       # fixed(x) = moving(x + shift)
    field = block_matching(fixed, moving, fixed_mask=interior_mask(grid, 6.0))
    err_vox = np.abs(field.vectors[field.valid] - np.asarray(shift_mm)) / grid.spacing
    worst = float(err_vox.max()) if len(field) else float("inf")
    considered = len(field.valid) - field.reasons["outside_image"] - field.reasons["foreground"]
    res = CaseResult.below("known_translation", 0.1, worst, dofs=0, unit="voxel",
                           description="largest |error| of a component over the valid blocks",
                           details={"valid": len(field), "considered": int(considered), "dropped": field.reasons,
                                    "mean_vector_mm": field.vectors[field.valid].mean(axis=0).tolist()})
    res.passed = bool(res.passed and len(field) >= 0.9 * considered)
    return res


def smooth_field_pair(*, shape=(80, 80, 64), spacing_mm: float = 1.5, amplitude_mm: float = 8.0, seed: int = 4):
    """A textured volume and its warp by a smooth random displacement field (ITK resampling).

    The field is three Gaussian-filtered noise volumes (sigma 21 mm, periodic)
    scaled so that the largest component is ``amplitude_mm``; ``fixed(x) =
    moving(x + d(x))`` with cubic B-spline interpolation.

    Returns
    -------
    grid, fixed, moving, d
        ``d`` is (nz, ny, nx, 3) in mm (x, y, z components).
    """
    grid = ImageGrid(tuple(int(v) for v in shape), np.full(3, float(spacing_mm)), np.zeros(3), np.eye(3))
    rng = np.random.default_rng(seed)
    raw = np.stack([ndimage.gaussian_filter(rng.standard_normal(grid.shape), 21.0 / spacing_mm, mode="wrap")
                    for _ in range(3)], axis=-1)
    d = raw * (amplitude_mm / np.abs(raw).max())
    moving = textured_image(grid, correlation_mm=3.0, seed=seed)
    fixed = warp_image(moving, displacement_field_transform(vector_image_from_array(d, grid)),
                       interpolator="bspline")
    return grid, fixed, moving, d


@timed
def known_smooth_field():
    """A smooth random displacement field (up to 8 mm): mean vector error < 0.3 voxel, bias < 0.05 voxel."""
    grid, fixed, moving, d = smooth_field_pair()
    field = block_matching(fixed, moving, fixed_mask=interior_mask(grid, 12.0))
    c = field.centres[field.valid]
    idx = grid.physical_to_index(c)[:, ::-1].T
    truth = np.stack([ndimage.map_coordinates(d[..., k], idx, order=1) for k in range(3)], axis=1)
    err = field.vectors[field.valid] - truth
    vox = float(grid.spacing[0])
    mean_err = float(np.linalg.norm(err, axis=1).mean()) / vox
    bias = np.abs(err.mean(axis=0)) / vox
    res = CaseResult.below("known_smooth_field", 0.3, mean_err, dofs=0, unit="voxel",
                           description="mean |error| over valid blocks (bias < 0.05 voxel per component)",
                           details={"bias_voxels": bias.tolist(), "valid": len(field), "dropped": field.reasons,
                                    "max_true_mm": float(np.linalg.norm(d, axis=-1).max())})
    res.passed = bool(res.passed and np.all(bias < 0.05))
    return res


@timed
def itk_agreement(shifts=((1, -2, 3), (-3, 1, 0))):
    """At integer shifts (anisotropic voxels), the same displacements as itk.BlockMatchingImageFilter."""
    import itk

    grid = ImageGrid((48, 44, 40), np.array([1.0, 1.2, 1.5]), np.array([3.0, -2.0, 1.0]), np.eye(3))
    moving = textured_image(grid, correlation_mm=2.0, seed=3)
    M = itk.array_from_image(moving).astype(np.float64)
    diffs, ours_err, itk_err, points = [], [], [], 0
    for sx, sy, sz in shifts:
        # F(x) = M(x - s), so fixed(x) = moving(x + d) with d = -s; the
        # wrapped-around faces are outside the mask.
        fixed = image_from_array(np.roll(M, (sz, sy, sx), axis=(0, 1, 2)), grid)
        truth = -np.array([sx, sy, sz]) * grid.spacing
        field = block_matching(fixed, moving, fixed_mask=interior_mask(grid, 5.0))
        radius = int(np.abs([sx, sy, sz]).max()) + 1
        keep = field.valid & itk_safe_points(fixed, field.centres, 2, radius)
        pts = field.centres[keep]
        d_itk, _, _ = itk_block_matching(fixed, moving, pts, block_radius=2, search_radius=radius)
        ours = field.vectors[keep]
        diffs.append(np.max(np.abs(ours - d_itk) / grid.spacing))
        ours_err.append(np.max(np.abs(ours - truth) / grid.spacing))
        itk_err.append(np.max(np.abs(d_itk - truth) / grid.spacing))
        points += len(pts)
    res = CaseResult.below("itk_agreement", 0.01, float(max(diffs)), dofs=0, unit="voxel",
                           description="largest component difference from itk.BlockMatchingImageFilter",
                           details={"shifts_voxels": [list(v) for v in shifts], "points": int(points),
                                    "ours_vs_truth_voxels": float(max(ours_err)),
                                    "itk_vs_truth_voxels": float(max(itk_err))})
    res.passed = bool(res.passed and points >= 200)
    return res


@timed
def ncc2_meaning():
    """NCC^2 of an image with itself is 1; with independent noise about 0 (< 0.005)."""
    grid = ImageGrid((64, 64, 64), np.ones(3), np.zeros(3), np.eye(3))
    img = textured_image(grid, correlation_mm=2.0, seed=2)
    noise = np.random.default_rng(9).standard_normal(grid.shape)
    same = ncc2(img, img)
    indep = ncc2(img, noise)
    return [CaseResult.compare("ncc2_self", 1.0, same, tolerance=1e-12, dofs=0),
            CaseResult.below("ncc2_noise", 0.005, indep, dofs=0, description="NCC^2 with independent noise")]


def _sphere_smad(R, d):
    """Mean distance from the surface of one sphere to the other's (same R, centres d apart)."""
    f = lambda c: abs(np.sqrt(R * R + d * d - 2 * R * d * c) - R)          # noqa: E731
    return 0.5 * integrate.quad(f, -1.0, 1.0, points=[d / (2 * R)] if d < 2 * R else None)[0]


@timed
def landmarks_analytic(R=10.0, shift=(3.0, 1.5, -2.0)):
    """CENT, SMAD and DICE of two shifted spheres against closed forms (half a voxel / 2 %)."""
    sp = np.array([0.5, 0.5, 0.75])
    grid = ImageGrid((80, 80, 56), sp, np.array([-20.0, -20.0, -20.0]), np.eye(3))
    P = grid.physical_points()
    s = np.asarray(shift)
    a = (np.linalg.norm(P, axis=-1) <= R).astype(np.uint8) * 3
    b = (np.linalg.norm(P - s, axis=-1) <= R).astype(np.uint8) * 3
    m = landmark_measures(image_from_array(a, grid), image_from_array(b, grid))[3]
    d = float(np.linalg.norm(s))
    dice_ref = np.pi * (4 * R + d) * (2 * R - d) ** 2 / 12.0 / (4.0 / 3.0 * np.pi * R ** 3)
    half = 0.5 * float(sp.max())
    return [
        CaseResult.compare("landmarks_cent", d, m["cent_mm"], tolerance=half / d, dofs=0, unit="mm"),
        CaseResult.compare("landmarks_smad", _sphere_smad(R, d), m["smad_mm"], tolerance=half / _sphere_smad(R, d),
                           dofs=0, unit="mm"),
        CaseResult.compare("landmarks_dice", dice_ref, m["dice"], tolerance=0.02, dofs=0),
    ]


# R 4.x: t.test(extra ~ group, data = sleep, paired = TRUE): t = -4.0621, df = 9, p = 0.002833
SLEEP_1 = [0.7, -1.6, -0.2, -1.2, -0.1, 3.4, 3.7, 0.8, 0.0, 2.0]
SLEEP_2 = [1.9, 0.8, 1.1, 0.1, -0.1, 4.4, 5.5, 1.6, 4.6, 3.4]
# R: summary(aov(weight ~ group, PlantGrowth)): F = 4.846 on 2 and 27 df, p = 0.0159;
# TukeyHSD: trt1-ctrl p = 0.3909, trt2-ctrl p = 0.1980, trt2-trt1 p = 0.0120
PLANT = {
    "ctrl": [4.17, 5.58, 5.18, 6.11, 4.50, 4.61, 5.17, 4.53, 5.33, 5.14],
    "trt1": [4.81, 4.17, 4.41, 3.59, 5.87, 3.83, 6.03, 4.89, 4.32, 4.69],
    "trt2": [6.31, 5.12, 5.54, 5.50, 5.37, 5.29, 4.92, 6.15, 5.80, 5.26],
}


@timed
def stats_reference():
    """The statistics wrappers against R's published outputs (sleep, PlantGrowth)."""
    t = st.paired_t(SLEEP_1, SLEEP_2)
    a = st.one_way_anova(*PLANT.values())
    tk = st.tukey_hsd(PLANT)
    return [
        CaseResult.compare("stats_paired_t", -4.0621, t["t"], tolerance=1e-4, dofs=0),
        CaseResult.compare("stats_paired_p", 0.002833, t["p"], tolerance=1e-3, dofs=0),
        CaseResult.compare("stats_anova_F", 4.846, a["F"], tolerance=1e-3, dofs=0),
        CaseResult.compare("stats_anova_p", 0.01591, a["p"], tolerance=2e-3, dofs=0),
        CaseResult.compare("stats_tukey_trt2_trt1", 0.0120, tk["trt1 vs trt2"], tolerance=0.02, dofs=0),
        CaseResult.compare("stats_tukey_trt1_ctrl", 0.3909, tk["ctrl vs trt1"], tolerance=0.01, dofs=0),
    ]


CASES = {
    "known_translation": known_translation,
    "known_smooth_field": known_smooth_field,
    "itk_agreement": itk_agreement,
    "ncc2_meaning": ncc2_meaning,
    "landmarks_analytic": landmarks_analytic,
    "stats_reference": stats_reference,
}


def run_blockmatching_verification(names=None, *, progress=None):
    """Run the block-matching verification cases; returns a flat list of CaseResults."""
    return run_flat(CASES, names, suite="blockmatching", progress=progress)
