"""FEM, FFD and FEM+FFD toward a compressed target: the thesis' chapter 5 comparison.

A textured block of tissue (60 x 50 x 40 mm) is "imaged" (the moving image),
then compressed: its bottom held, its top pushed 12 mm down and 8 mm
sideways, plus a local 3 mm perturbation the model does not know about (the
fixed, "measured" image). The measured deformation comes from a fine
quadratic-tetrahedral FE solution; the model that the registrations use is
a coarse hexahedral FE solution of the same loading, so the model never
sees its own output.

Three registrations align the moving image to the fixed one:

* FEM: the model's pull-back field alone;
* FFD: elastix's multi-level B-spline (40 -> 20 -> 10 mm, NCC) alone;
* FEM+FFD: the FE field as elastix's external initial transform, refined by
  the same FFD; one ITK CompositeTransform.

Printed: a thesis-style table (vector error against the truth, target
registration error at 30 landmarks, NCC, Jacobian range, time). Written: a
PNG of mid-slices and of the Jacobian maps, and the three transforms (.h5).

Run:  python examples/hybrid_fem_ffd.py --out out/hybrid_fem_ffd
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np

from itkbiomech.registration import fem_registration, ffd_registration, hybrid_registration
from itkbiomech.transform import write_transform
from itkbiomech.verification.transforms import hybrid_pair, registration_errors
from itkbiomech.warp import jacobian_determinant


def landmarks(pair, n=30, seed=11):
    """Landmarks at grid points well inside the deformed body, with their true source positions."""
    from scipy import ndimage

    core = ndimage.binary_erosion(pair["body"], iterations=3)
    idx = np.argwhere(core)
    pick = idx[np.random.default_rng(seed).choice(len(idx), size=min(n, len(idx)), replace=False)]
    P = pair["grid"].physical_points()[tuple(pick.T)]
    return P, P + pair["truth"][tuple(pick.T)]


def run(out_dir, *, spacing_mm: float = 1.5, progress=True):
    """Run the comparison; returns ``(rows, paths)``."""
    import itk

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    say = print if progress else (lambda *a, **k: None)
    say(f"building the digital pair (fine tet10 truth, coarse hex model, {spacing_mm} mm voxels) ...")
    pair = hybrid_pair(spacing_mm=spacing_mm)
    from scipy import ndimage

    from itkbiomech.itk_adapters import image_from_array

    region = ndimage.binary_dilation(pair["body"], iterations=3)
    mask = image_from_array(region.astype(np.uint8), pair["grid"])
    runs = {}
    say("FEM alone ...")
    runs["FEM"] = fem_registration(pair["fixed"], pair["moving"], pair["fe_model"])
    say("FFD alone (elastix) ...")
    runs["FFD"] = ffd_registration(pair["fixed"], pair["moving"], fixed_mask=mask)
    say("FEM+FFD (elastix, FE as external initial transform) ...")
    runs["FEM+FFD"] = hybrid_registration(pair["fixed"], pair["moving"], pair["fe_model"], fixed_mask=mask)

    P, truth = landmarks(pair)
    # Jacobians away from the skin: there the model's body and the true body
    # differ and the field's outside extension has kinks by construction.
    core = ndimage.binary_erosion(pair["body"], iterations=2)
    rows = []
    jac = {}
    paths = {}
    for name, r in runs.items():
        e = registration_errors(r, pair, region)
        mapped = np.array([r.transform.TransformPoint([float(v) for v in p]) for p in P])
        tre = np.linalg.norm(mapped - truth, axis=1)
        J = itk.array_from_image(jacobian_determinant(r.transform, pair["grid"]))
        jac[name] = J
        rows.append({"method": name, "mean_mm": e["mean_mm"], "p95_mm": e["p95_mm"],
                     "tre_mean_mm": float(tre.mean()), "tre_max_mm": float(tre.max()),
                     "ncc": e["ncc_mask"], "jac_min": float(J[core].min()), "jac_max": float(J[core].max()),
                     "wall_s": r.wall_s})
        paths[name] = write_transform(r.transform, out / f"{name.lower().replace('+', '_')}.h5")
    # the registrations start from the unregistered pair: identity
    tre0 = np.linalg.norm(P - truth, axis=1)
    say("")
    say(format_table(rows, tre0))
    paths["png"] = _figure(pair, runs, jac, out / "hybrid_fem_ffd.png")
    return rows, paths


def format_table(rows, tre_identity=None) -> str:
    head = (f"{'method':<9} {'mean err':>9} {'p95 err':>8} {'TRE mean':>9} {'TRE max':>8} {'NCC':>7} "
            f"{'det J min':>9} {'det J max':>9} {'time s':>7}")
    lines = [head, "-" * len(head)]
    if tre_identity is not None:
        lines.append(f"{'none':<9} {'':>9} {'':>8} {tre_identity.mean():>9.2f} {tre_identity.max():>8.2f}")
    for r in rows:
        lines.append(f"{r['method']:<9} {r['mean_mm']:>9.3f} {r['p95_mm']:>8.3f} {r['tre_mean_mm']:>9.3f} "
                     f"{r['tre_max_mm']:>8.3f} {r['ncc']:>7.4f} {r['jac_min']:>9.3f} {r['jac_max']:>9.3f} "
                     f"{r['wall_s']:>7.1f}")
    lines.append("errors (mm) against the known truth inside the deformed body, TRE at 30 interior landmarks,\n"
                 "NCC over the registration mask, det J over the body 2 voxels in from the skin")
    return "\n".join(lines)


def _figure(pair, runs, jac, path):
    import itk
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    j = pair["grid"].shape[1] // 2                         # a coronal (x-z) mid slice
    fixed = itk.array_from_image(pair["fixed"])[:, j, :]
    moving = itk.array_from_image(pair["moving"])[:, j, :]
    fig, ax = plt.subplots(2, 4, figsize=(14, 6.5), constrained_layout=True)
    panels = [("moving (source)", moving), ("fixed (compressed)", fixed)]
    for name in ("FEM", "FFD", "FEM+FFD"):
        panels.append((f"{name}: |warped - fixed|", np.abs(itk.array_from_image(runs[name].warped)[:, j, :] - fixed)))
    for a, (title, img) in zip(ax[0], panels[:4]):
        a.imshow(img, origin="lower", cmap="gray" if "|" not in title else "magma")
        a.set_title(title)
    ax[1, 0].imshow(panels[4][1], origin="lower", cmap="magma")
    ax[1, 0].set_title(panels[4][0])
    body = pair["body"][:, j, :]
    for a, name in zip(ax[1, 1:], ("FEM", "FFD", "FEM+FFD")):
        im = a.imshow(np.where(body, jac[name][:, j, :], np.nan), origin="lower", cmap="coolwarm", vmin=0.8, vmax=1.2)
        a.set_title(f"{name}: det J (volume change)")
    fig.colorbar(im, ax=ax[1, 1:], shrink=0.8)
    for a in ax.ravel():
        a.set_xticks([])
        a.set_yticks([])
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return Path(path)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default=os.path.join("out", "hybrid_fem_ffd"))
    p.add_argument("--spacing", type=float, default=1.5, help="voxel size in mm")
    args = p.parse_args(argv)
    run(args.out, spacing_mm=args.spacing)
    return 0


if __name__ == "__main__":
    sys.exit(main())
