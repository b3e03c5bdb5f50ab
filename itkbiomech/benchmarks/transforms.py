"""Transform benchmark: FE field rasterisation, warping and elastix FFD timings.

``itkbiomech bench transforms`` calls :func:`run_transforms_benchmark`.

* Pull-back field of a ~100k-element hexahedral mesh (a bent 0.12 m block)
  onto a 256^3 grid with :func:`itkbiomech.transform.fe_displacement_field`
  (element-wise rasterisation), side by side with two baselines in the same
  process on the same grid: the binned scattered point locator of
  :mod:`itkbiomech.mesh.locate` (one query per voxel) and scipy's
  ``griddata`` (Delaunay triangulation of the deformed nodes, linear), the
  usual ad-hoc way to turn nodal displacements into a field. griddata is not
  the FE interpolation; its error against the exact field is reported.
* Warping a 256^3 image with the field (ITK linear resampling) against the
  same resampling with an affine transform.
* elastix multi-level B-spline FFD at 128^3, alone and as FEM+FFD.

Timings are medians over ``repeats``; the first (JIT-compiling) call is not
timed.
"""

from __future__ import annotations

import time

import numpy as np
from scipy.interpolate import griddata

from ..itk_adapters import ImageGrid
from ..mesh.generators import box_mesh
from ..mesh.locate import PointLocator
from ..registration import ffd_registration, hybrid_registration
from ..studies.texture import textured_image
from ..transform import fe_displacement_field
from ..units import MM
from ..verification.transforms import bent_configuration, grid_around, hybrid_pair
from ..warp import warp_image
from .common import machine_info, median_time

__all__ = ["run_transforms_benchmark", "format_transforms_benchmark"]


def _bench_mesh(n):
    mesh = box_mesh((n, n, n), (0.12, 0.12, 0.12))
    return mesh, bent_configuration(mesh, amplitude=0.08)


def run_transforms_benchmark(*, quick: bool = False, repeats: int = 3, progress=print) -> dict:
    """Run the transform benchmark; returns a JSON-able dict."""
    import itk

    n_el = 30 if quick else 46
    size = 128 if quick else 256
    mesh, x = _bench_mesh(n_el)
    x_mm = x / MM
    lo, hi = x_mm.min(axis=0), x_mm.max(axis=0)
    spacing = float(np.max(hi - lo) + 10.0) / (size - 1)
    g = grid_around(lo, hi, spacing, margin_mm=5.0)
    grid = ImageGrid((size, size, size), g.spacing, g.origin, g.direction)
    progress(f"bench transforms: {mesh.n_elements} hexahedra onto {size}^3 ({size ** 3 / 1e6:.1f} M voxels)")

    fe_displacement_field(mesh, x, grid)                      # JIT warm-up, ITK load
    t_field, _, fe = median_time(lambda: fe_displacement_field(mesh, x, grid), repeats)
    inside = fe.mask_array()
    d_exact = fe.array()
    progress(f"  rasterised pull-back field: {t_field:.2f} s (median of {repeats})")

    P = grid.physical_points().reshape(-1, 3)
    PointLocator(mesh, x_mm).locate(P[:1000])                 # JIT warm-up
    t0 = time.perf_counter()
    loc = PointLocator(mesh, x_mm)
    elem, xi = loc.locate(P)
    loc.interpolate(mesh.nodes / MM - x_mm, elem, xi)
    t_loc = time.perf_counter() - t0
    progress(f"  point-locator baseline: {t_loc:.2f} s")

    t0 = time.perf_counter()
    X_mm = mesh.nodes / MM
    sel = np.flatnonzero(inside.ravel())
    d_grid = griddata(x_mm, X_mm - x_mm, P[sel], method="linear")
    t_griddata = time.perf_counter() - t0
    err = np.linalg.norm(d_grid - d_exact.reshape(-1, 3)[sel], axis=1)
    err = err[np.isfinite(err)]
    progress(f"  scipy griddata baseline (inside voxels only): {t_griddata:.2f} s, "
             f"error vs FE field mean {err.mean():.3g} mm, max {err.max():.3g} mm")

    image = textured_image(grid, correlation_mm=3 * spacing, seed=0)
    warp_image(image, fe.transform)
    t_warp, _, _ = median_time(lambda: warp_image(image, fe.transform), repeats)
    affine = itk.AffineTransform[itk.D, 3].New()
    t_affine, _, _ = median_time(lambda: warp_image(image, affine), repeats)
    progress(f"  warp {size}^3 with the field: {t_warp:.2f} s; with an affine: {t_affine:.2f} s")

    ffd = _bench_ffd(quick=quick, progress=progress)
    return {
        "machine": machine_info(),
        "field": {"elements": int(mesh.n_elements), "grid": [size] * 3, "voxels_inside": int(inside.sum()),
                  "rasterise_s": t_field, "point_locator_s": t_loc, "griddata_inside_only_s": t_griddata,
                  "ratio_point_locator_over_rasterise": t_loc / t_field,
                  "ratio_griddata_over_rasterise": t_griddata / t_field,
                  "griddata_error_mean_mm": float(err.mean()), "griddata_error_max_mm": float(err.max()),
                  "goal_s": 5.0},
        "warp": {"grid": [size] * 3, "field_s": t_warp, "affine_s": t_affine, "ratio_field_over_affine": t_warp / t_affine},
        "ffd": ffd,
        "repeats": repeats,
    }


def _bench_ffd(*, quick, progress):
    # The verification pair (60 x 50 x 40 mm block) sampled so that the grid is ~128^3.
    spacing = 1.5 if quick else 84.0 / 128
    pair = hybrid_pair(spacing_mm=spacing)
    size = list(pair["grid"].size)
    progress(f"  elastix FFD on {size} ...")
    ffd = ffd_registration(pair["fixed"], pair["moving"])
    hyb = hybrid_registration(pair["fixed"], pair["moving"], pair["fe_model"])
    progress(f"  elastix FFD {ffd.wall_s:.1f} s, FEM+FFD {hyb.wall_s:.1f} s")
    return {"grid": size, "ffd_s": ffd.wall_s, "hybrid_s": hyb.wall_s, "ratio_hybrid_over_ffd": hyb.wall_s / ffd.wall_s,
            "iterations": [len(h) for h in ffd.metric_history]}


def format_transforms_benchmark(result: dict) -> str:
    f, w, e = result["field"], result["warp"], result["ffd"]
    return "\n".join([
        f"pull-back field, {f['elements']} hex -> {f['grid'][0]}^3: {f['rasterise_s']:.2f} s "
        f"(goal {f['goal_s']:.0f} s); point locator x{f['ratio_point_locator_over_rasterise']:.1f}, "
        f"scipy griddata (inside only) x{f['ratio_griddata_over_rasterise']:.1f} "
        f"(and off by {f['griddata_error_mean_mm']:.2g} mm mean, {f['griddata_error_max_mm']:.2g} mm max)",
        f"warp {w['grid'][0]}^3: field {w['field_s']:.2f} s, affine {w['affine_s']:.2f} s "
        f"(x{w['ratio_field_over_affine']:.2f})",
        f"elastix on {e['grid']}: FFD {e['ffd_s']:.1f} s, FEM+FFD {e['hybrid_s']:.1f} s "
        f"(x{e['ratio_hybrid_over_ffd']:.2f})",
    ])
