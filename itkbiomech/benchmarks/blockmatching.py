"""Block-matching benchmark against ``itk.BlockMatchingImageFilter``.

``itkbiomech bench blockmatching`` calls :func:`run_blockmatching_benchmark`.

A textured MR-like volume (256^3 at 1 mm by default) and its warp by a
smooth random displacement field of up to 8 mm (ITK B-spline resampling),
matched with 5 mm final blocks inside a 12 mm interior margin. In the same
process, ITK's filter runs on the same block centres with the same block
radius (5 voxels: radius 2) and the smallest search radius that contains the
true displacements (it has no hierarchy, so that radius is what it needs to
find them; it is told the answer's range, which favours it). ITK's cost per
point does not depend on the number of points (an independent exhaustive
search for each), so it is timed on a random subset and scaled to all
blocks; the JSON says so (``itk_points_timed``, ``itk_s_timed``). Errors are
against the known field at the block centres, in voxels.

Timings are medians over ``repeats``; the first (JIT-compiling) call is a
smaller warm-up and is not timed.
"""

from __future__ import annotations

import statistics
import time

import numpy as np
from scipy import ndimage

from ..metrics import block_matching
from ..metrics.blockmatching import itk_block_matching, itk_safe_points
from ..verification.blockmatching import interior_mask, smooth_field_pair
from .common import machine_info

__all__ = ["run_blockmatching_benchmark", "format_blockmatching_benchmark"]


def _truth_at(grid, d, points_mm):
    idx = grid.physical_to_index(points_mm)[:, ::-1].T
    return np.stack([ndimage.map_coordinates(d[..., k], idx, order=1) for k in range(3)], axis=1)


def run_blockmatching_benchmark(*, size: int = 256, quick: bool = False, repeats: int = 3,
                                itk_points: int = 3000, progress=print) -> dict:
    """Time block matching of a ``size``^3 pair and ITK's filter on the same points.

    Parameters
    ----------
    size : int
        Voxels per axis (1 mm voxels). ``quick`` uses 96.
    repeats : int
        Timed runs of our block matching (median reported); ``quick`` uses 1.
    itk_points : int
        Points on which ITK's filter is timed (then scaled to all blocks).

    Returns
    -------
    dict
        JSON-ready: ``ours_s``, ``itk_s``, ``ratio``, ``blocks``,
        ``mean_error_voxels`` and details.
    """
    if quick:
        size, repeats, itk_points = 96, 1, min(itk_points, 500)
    progress(f"block-matching bench: building a {size}^3 pair (smooth field up to 8 mm)")
    grid, fixed, moving, d = smooth_field_pair(shape=(size,) * 3, spacing_mm=1.0, amplitude_mm=8.0, seed=4)
    mask = interior_mask(grid, 12.0)
    # Warm-up (numba compilation) on a small pair.
    g2, f2, m2, _ = smooth_field_pair(shape=(40, 40, 40), spacing_mm=1.0, amplitude_mm=3.0, seed=1)
    block_matching(f2, m2)
    times, field = [], None
    for i in range(repeats):
        t0 = time.perf_counter()
        field = block_matching(fixed, moving, fixed_mask=mask)
        times.append(time.perf_counter() - t0)
        progress(f"  ours: run {i + 1}/{repeats}: {times[-1]:.2f} s, {len(field)} valid blocks")
    ours_s = statistics.median(times)
    valid = field.valid
    truth = _truth_at(grid, d, field.centres[valid])
    err = np.linalg.norm(field.vectors[valid] - truth, axis=1) / grid.spacing[0]

    max_d = float(np.abs(d).max())
    radius = int(np.ceil(max_d / grid.spacing[0])) + 1
    safe = np.flatnonzero(valid & itk_safe_points(fixed, field.centres, 2, radius))
    rng = np.random.default_rng(0)
    pick = rng.choice(safe, size=min(itk_points, len(safe)), replace=False)
    progress(f"  itk.BlockMatchingImageFilter: {len(pick)} points, block radius 2, search radius {radius}")
    t0 = time.perf_counter()
    d_itk, _, snapped = itk_block_matching(fixed, moving, field.centres[pick], block_radius=2,
                                           search_radius=radius)
    itk_timed = time.perf_counter() - t0
    itk_s = itk_timed / len(pick) * int(valid.sum())
    itk_err = np.linalg.norm(d_itk - _truth_at(grid, d, snapped), axis=1) / grid.spacing[0]
    ours_sub = np.linalg.norm(field.vectors[pick] - _truth_at(grid, d, field.centres[pick]), axis=1)
    progress(f"  itk: {itk_timed:.2f} s for {len(pick)} points -> {itk_s:.1f} s for {int(valid.sum())} blocks")
    return {
        "benchmark": "blockmatching",
        "machine": machine_info(),
        "image_voxels": [size] * 3,
        "spacing_mm": 1.0,
        "final_block_mm": float(field.block_mm[0]),
        "max_true_displacement_mm": float(np.linalg.norm(d, axis=-1).max()),
        "blocks": int(len(valid)),
        "valid_blocks": int(valid.sum()),
        "dropped": field.reasons,
        "levels": [{k: v for k, v in lv.items() if k != "dropped"} for lv in field.levels],
        "ours_s": ours_s,
        "ours_runs_s": times,
        "mean_error_voxels": float(err.mean()),
        "p95_error_voxels": float(np.percentile(err, 95)),
        "itk_block_radius": 2,
        "itk_search_radius": radius,
        "itk_points_timed": int(len(pick)),
        "itk_s_timed": itk_timed,
        "itk_s": itk_s,
        "itk_scaled_to_blocks": int(valid.sum()),
        "itk_mean_error_voxels": float(itk_err.mean()),
        "ours_mean_error_voxels_same_points": float(ours_sub.mean() / grid.spacing[0]),
        "ratio": itk_s / ours_s,
    }


def format_blockmatching_benchmark(r: dict) -> str:
    lines = [f"block matching, {r['image_voxels'][0]}^3 at {r['spacing_mm']} mm, "
             f"{r['final_block_mm']:.0f} mm final blocks, true field up to {r['max_true_displacement_mm']:.1f} mm",
             f"  ours: {r['ours_s']:.2f} s (median), {r['valid_blocks']} valid of {r['blocks']} blocks, "
             f"mean error {r['mean_error_voxels']:.3f} voxel (p95 {r['p95_error_voxels']:.3f})",
             f"  itk.BlockMatchingImageFilter (radius {r['itk_block_radius']}, search {r['itk_search_radius']}): "
             f"{r['itk_s_timed']:.2f} s on {r['itk_points_timed']} points -> {r['itk_s']:.1f} s for all, "
             f"mean error {r['itk_mean_error_voxels']:.3f} voxel (integer shifts)",
             f"  ratio (itk / ours): {r['ratio']:.1f}"]
    return "\n".join(lines)
