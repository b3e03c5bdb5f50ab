"""DRR benchmark: numba ray casting against ITK's ray caster on the same geometry.

``itkbiomech bench drr`` calls :func:`run_drr_benchmark`. A 256^3 volume
(1 mm; a smooth random texture inside an ellipsoid, and a 4-tissue label
volume of the same shape) is projected onto a 1024 x 1024 detector
(0.3 mm pixels, SDD 1000 mm, SOD 750 mm, the volume slightly rotated).
Timed in the same process, for a beam-aligned volume (the grid the
pipeline warps the FE labels onto: separable plane sums) and for the volume
rotated by 8 degrees (the general ray kernel): the intensity DRR of
:func:`project_intensity` (one sample per voxel plane, as ITK) and ITK's
``RayCastInterpolateImageFunction`` through ``ResampleImageFilter`` (its own
threads); the rotated volume also by shear-warp (``method="warp"``) and
resampled into the beam frame (``method="resample"``); the per-tissue path
lengths of :func:`project_labels`, exact (Siddon, all labels in one pass)
and as ITK samples each tissue's mask (``method="planes"``), against ITK's
ray caster run once per mask, for both poses.
Medians over ``repeats`` (ITK: ``itk_repeats``, default 1); a first call of each on a
16 x 16 detector (numba compilation, ITK's lazy module loading) is a warm-up.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from ..drr.geometry import ProjectionGeometry, VolumePose, rotation_matrix
from ..drr.project import itk_ray_cast_drr, project_intensity, project_labels
from ..itk_adapters import ImageGrid, image_from_array
from .common import machine_info, median_time

__all__ = ["run_drr_benchmark", "format_drr_benchmark"]


def run_drr_benchmark(*, size: int = 256, detector: int = 1024, quick: bool = False, repeats: int = 3,
                      itk_repeats: int = 1, progress=print) -> dict:
    """Time the intensity and label DRRs and ITK's ray caster; JSON-ready dict.

    ITK's ray caster runs ``itk_repeats`` times (default once: minutes at
    full size, so its own noise is small against its length).
    """
    if quick:
        size, detector, repeats = 96, 256, 1
    h = 256.0 / size                                   # the same physical volume at every size
    grid = ImageGrid((size,) * 3, np.full(3, h), np.full(3, -128.0 + 0.5 * h), np.eye(3))
    progress(f"DRR bench: {size}^3 volume, {detector}^2 detector")
    rng = np.random.default_rng(0)
    P = grid.physical_points()
    r = np.linalg.norm(P / np.array([110.0, 95.0, 80.0]), axis=-1)
    vol = (ndimage.gaussian_filter(rng.random(grid.shape).astype(np.float32), 2.0) * (r < 1)).astype(np.float32)
    labels = np.zeros(grid.shape, np.uint8)
    labels[r < 1] = 1
    labels[(r < 1) & (vol > np.percentile(vol[r < 1], 60))] = 2
    labels[np.linalg.norm((P - [30.0, -20.0, 10.0]) / 12.0, axis=-1) < 1] = 3
    labels[np.linalg.norm((P - [-40.0, 25.0, -15.0]) / 9.0, axis=-1) < 1] = 4
    img, lab = image_from_array(vol, grid), image_from_array(labels, grid)
    del P, r
    # The volume between source and detector (a 256 mm cube needs room).
    geom = ProjectionGeometry(1000.0, 750.0, (detector, detector), (0.3 * 1024 / detector,) * 2)
    pose = VolumePose(rotation_matrix((1.0, 0.3, 0.2), 8.0), np.array([2.0, -1.0, 0.0]), np.zeros(3))
    g_small = ProjectionGeometry(1000.0, 750.0, (16, 16), (10.0, 10.0))
    project_intensity(img, g_small, pose=pose)         # compile
    project_labels(lab, g_small, pose=pose)
    itk_ray_cast_drr(img, g_small, pose=pose)          # ITK loads its ray-casting module lazily
    rotated = pose
    aligned = VolumePose(np.eye(3), np.array([2.0, -1.0, 0.0]), np.zeros(3))
    ours_s, ours_runs, ours = median_time(lambda: project_intensity(img, geom, pose=aligned), repeats)
    progress(f"  ours, intensity, beam-aligned volume (separable planes): {ours_s:.2f} s")
    rot_s, rot_runs, ours_rot = median_time(lambda: project_intensity(img, geom, pose=rotated), repeats)
    progress(f"  ours, intensity, rotated volume (ray kernel): {rot_s:.2f} s")
    project_intensity(img, g_small, pose=rotated, method="resample")     # compile
    res_s, res_runs, ours_res = median_time(lambda: project_intensity(img, geom, pose=rotated, method="resample"),
                                        repeats)
    progress(f"  ours, intensity, rotated volume resampled into the beam frame: {res_s:.2f} s")
    project_intensity(img, g_small, pose=rotated, method="warp")          # compile
    warp_s, warp_runs, ours_warp = median_time(lambda: project_intensity(img, geom, pose=rotated, method="warp"),
                                               repeats)
    progress(f"  ours, intensity, rotated volume, shear-warp: {warp_s:.2f} s")
    lab_s, lab_runs, (L, names) = median_time(lambda: project_labels(lab, geom, pose=aligned), repeats)
    progress(f"  ours, labels ({len(names)} tissues, exact path lengths): {lab_s:.2f} s")
    project_labels(lab, g_small, pose=rotated, method="planes")
    tis_s, tis_runs, (Lp, _) = median_time(lambda: project_labels(lab, geom, pose=aligned, method="planes"),
                                           repeats)
    progress(f"  ours, labels ({len(names)} tissue masks, ITK's sampling), beam-aligned: {tis_s:.2f} s")
    tis_rot_s, tis_rot_runs, (Lpr, _) = median_time(
        lambda: project_labels(lab, geom, pose=rotated, method="planes"), repeats)
    progress(f"  ours, labels ({len(names)} tissue masks, ITK's sampling), rotated (shear-warp): {tis_rot_s:.2f} s")
    itk_s, itk_runs, ref = median_time(lambda: itk_ray_cast_drr(img, geom, pose=aligned), itk_repeats)
    progress(f"  itk RayCastInterpolateImageFunction, aligned: {itk_s:.2f} s")
    itk_rot_s, itk_rot_runs, ref_rot = median_time(lambda: itk_ray_cast_drr(img, geom, pose=rotated), itk_repeats)
    progress(f"  itk RayCastInterpolateImageFunction, rotated: {itk_rot_s:.2f} s")

    # ITK's ray caster once per tissue mask: the thesis' per-tissue path lengths
    masks = [image_from_array((labels == v).astype(np.float32), grid) for v in names]
    itk_tis = {}
    for key, pz in (("aligned", aligned), ("rotated", rotated)):
        t_s, _, refs = median_time(lambda pz=pz: [itk_ray_cast_drr(mk, geom, pose=pz) for mk in masks], itk_repeats)
        itk_tis[key] = (t_s, np.stack(refs, axis=-1))
        progress(f"  itk RayCastInterpolateImageFunction, {len(masks)} tissue masks, {key}: {t_s:.2f} s")

    def rel_rms(a, b):
        m = b > 0.05 * b.max()
        return float(np.sqrt(np.mean((a[m] - b[m]) ** 2)) / np.sqrt(np.mean(b[m] ** 2)))

    def rel_rms_tissues(a, b):
        return max(rel_rms(a[..., k], b[..., k]) for k in range(b.shape[-1]))

    return {
        "benchmark": "drr",
        "machine": machine_info(),
        "volume_voxels": [size] * 3,
        "voxel_mm": h,
        "detector_pixels": [detector, detector],
        "pixel_mm": geom.pixel_spacing_mm[0],
        "rays": detector * detector,
        "pose": "beam-aligned volume (translation only), the FE-warped grid of the pipeline",
        "ours_s": ours_s,
        "ours_runs_s": ours_runs,
        "itk_s": itk_s,
        "itk_runs_s": itk_runs,
        "ratio": itk_s / ours_s,
        "rel_rms_vs_itk": rel_rms(ours, ref),
        "rotated_pose_deg": 8.0,
        "ours_rotated_s": rot_s,
        "ours_rotated_runs_s": rot_runs,
        "itk_rotated_s": itk_rot_s,
        "ratio_rotated": itk_rot_s / rot_s,
        "rel_rms_vs_itk_rotated": rel_rms(ours_rot, ref_rot),
        "ours_rotated_resample_s": res_s,
        "ours_rotated_resample_runs_s": res_runs,
        "ratio_rotated_resample": itk_rot_s / res_s,
        "rel_rms_vs_itk_rotated_resample": rel_rms(ours_res, ref_rot),
        "ours_rotated_warp_s": warp_s,
        "ours_rotated_warp_runs_s": warp_runs,
        "ratio_rotated_warp": itk_rot_s / warp_s,
        "rel_rms_vs_itk_rotated_warp": rel_rms(ours_warp, ref_rot),
        "ours_tissues_s": tis_s,
        "ours_tissues_runs_s": tis_runs,
        "itk_tissues_s": itk_tis["aligned"][0],
        "ratio_tissues": itk_tis["aligned"][0] / tis_s,
        "rel_rms_vs_itk_tissues": rel_rms_tissues(Lp, itk_tis["aligned"][1]),
        "ours_tissues_rotated_s": tis_rot_s,
        "ours_tissues_rotated_runs_s": tis_rot_runs,
        "itk_tissues_rotated_s": itk_tis["rotated"][0],
        "ratio_tissues_rotated": itk_tis["rotated"][0] / tis_rot_s,
        "rel_rms_vs_itk_tissues_rotated": rel_rms_tissues(Lpr, itk_tis["rotated"][1]),
        "ours_labels_s": lab_s,
        "ours_labels_runs_s": lab_runs,
        "labels": names,
        "max_path_mm": float(L.sum(axis=-1).max()),
    }


def format_drr_benchmark(r: dict) -> str:
    return "\n".join([
        f"DRR, {r['volume_voxels'][0]}^3 volume ({r['voxel_mm']:.2f} mm) -> {r['detector_pixels'][0]}^2 detector",
        f"  beam-aligned volume: ours {r['ours_s']:.2f} s, itk {r['itk_s']:.2f} s, ratio {r['ratio']:.1f}, "
        f"relative RMS {r['rel_rms_vs_itk']:.1e}",
        f"  rotated volume ({r['rotated_pose_deg']} deg): ours {r['ours_rotated_s']:.2f} s, "
        f"itk {r['itk_rotated_s']:.2f} s, ratio {r['ratio_rotated']:.1f}, relative RMS {r['rel_rms_vs_itk_rotated']:.1e}",
        f"  rotated, resampled into the beam frame: ours {r['ours_rotated_resample_s']:.2f} s, ratio "
        f"{r['ratio_rotated_resample']:.1f}, relative RMS {r['rel_rms_vs_itk_rotated_resample']:.1e}",
        f"  rotated, shear-warp: ours {r['ours_rotated_warp_s']:.2f} s, ratio {r['ratio_rotated_warp']:.1f}, "
        f"relative RMS {r['rel_rms_vs_itk_rotated_warp']:.1e}",
        f"  {len(r['labels'])} tissue masks, beam-aligned: ours {r['ours_tissues_s']:.2f} s, itk "
        f"{r['itk_tissues_s']:.2f} s, ratio {r['ratio_tissues']:.1f}, worst relative RMS "
        f"{r['rel_rms_vs_itk_tissues']:.1e}",
        f"  {len(r['labels'])} tissue masks, rotated (shear-warp): ours "
        f"{r['ours_tissues_rotated_s']:.2f} s, itk {r['itk_tissues_rotated_s']:.2f} s, ratio "
        f"{r['ratio_tissues_rotated']:.1f}, worst relative RMS {r['rel_rms_vs_itk_tissues_rotated']:.1e}",
        f"  {len(r['labels'])} tissue path lengths (Siddon, exact): {r['ours_labels_s']:.2f} s"])
