"""MRI to mammogram: estimate the unknown compression pose of a labelled breast (thesis chapter 6).

A labelled breast (half-ellipsoid on the chest wall: adipose, a glandular
core, an 8 mm carcinoma) is compressed by FE between frictionless plates to
50 % under gravity, projected (exact path lengths, Beer-Lambert with the
thesis' attenuation, "for presentation" processing), and compared with a
"clinical" pseudo mammogram made at an unknown roll of the breast against
the plates and an unknown yaw about the nipple, with noise. The estimation
follows the thesis: translation from the nipple landmark, yaw by NCC-driven
rigid rotation about the nipple, roll by a sweep that re-runs the FE
compression each time, then a stiffness sweep at the best roll.

Printed: the recovered roll and yaw and the tumour's projected SMAD at the
visual set-up (roll 0, yaw 0, nipples aligned), after the yaw, and after
the roll (the thesis' 16.4 -> 8.4 -> 3.1 mm story). Written: the
sensitivity curves (thesis figure 6.9) and the images as PNG.

Run:  python examples/mri_to_mammogram.py --out out/mri_to_mammogram [--json result.json]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from itkbiomech.studies.mammography import (
    BreastPhantom,
    CompressionView,
    clinical_target,
    estimate_pose,
    sensitivity_figure,
    simulate_view,
)

TRUE_ROLL_DEG = -20.0
TRUE_YAW_DEG = 12.0
TRUE_C1_PA = 400.0


def run(out_dir, *, voxel_mm=1.5, mesh_n=8, pixel_mm=0.5, rolls=(-40, -30, -20, -10, 0, 10, 20),
        c1_values=(90.0, 200.0, 400.0, 500.0), progress=print):
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    phantom = BreastPhantom(voxel_mm=voxel_mm, mesh_n=mesh_n)
    view = CompressionView(pixel_mm=pixel_mm)
    truth = CompressionView(roll_deg=TRUE_ROLL_DEG, c1_pa=TRUE_C1_PA, pixel_mm=pixel_mm)
    if progress:
        progress("clinical view (unknown roll and yaw)")
    target = clinical_target(phantom, truth, yaw_deg=TRUE_YAW_DEG, offset_mm=(3.0, -2.0), progress=progress)
    result = estimate_pose(phantom, target, rolls=rolls, c1_values=c1_values, base_view=view, progress=progress)
    at_zero = next(r for r in result["roll_curve"] if r["roll_deg"] == 0.0) if 0.0 in rolls else None
    curves = sensitivity_figure(result, out / "sensitivity.png",
                                truth={"roll_deg": TRUE_ROLL_DEG, "c1_pa": TRUE_C1_PA})
    best = simulate_view(phantom, CompressionView(roll_deg=result["best"]["roll_deg"], pixel_mm=pixel_mm))
    images = _figure(out / "images.png", target, best)
    return {"target": target, "result": result, "after_yaw": at_zero, "png": curves, "images_png": images}


def _figure(path, target, model):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    g = target["geometry"]
    u0, v0 = g.detector_origin_2d()
    (nu, nv), (du, dv) = g.detector_pixels, g.pixel_spacing_mm
    ext = (u0, u0 + nu * du, v0 + nv * dv, v0)
    fig, ax = plt.subplots(1, 2, figsize=(11, 5), constrained_layout=True)
    lo, hi = np.percentile(target["image"], [1, 99.5])
    for a, img, title in ((ax[0], target["image"], "clinical (unknown roll, yaw; noise)"),
                          (ax[1], model["image"], "model at the recovered roll (before yaw)")):
        a.imshow(img, cmap="gray", extent=ext, vmin=lo, vmax=hi)
        a.set_title(title)
        a.set_xlabel("u (mm, towards the nipple)")
    ax[0].contour(np.linspace(u0, u0 + nu * du, nu), np.linspace(v0, v0 + nv * dv, nv),
                  target["tumour_mask"].astype(float), levels=[0.5], colors="r", linewidths=0.8)
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return Path(path)


def record(r) -> dict:
    """The numbers a docs table needs: the truth, the recovered pose, the tumour SMAD at each stage."""
    res = r["result"]
    return {"kind": "pose-estimation", "truth": {"roll_deg": TRUE_ROLL_DEG, "yaw_deg": TRUE_YAW_DEG,
                                                 "c1_pa": TRUE_C1_PA},
            "recovered": {"roll_deg": float(res["best"]["roll_deg"]), "yaw_deg": float(res["best"]["yaw_deg"])},
            "smad_mm": {"visual set-up": float(res["initial"]["smad_mm"]),
                        "after the yaw": float(r["after_yaw"]["smad_mm"]),
                        "after the roll": float(res["best"]["smad_mm"])},
            "c1_curve": [{"c1_pa": float(c["c1_pa"]), "ncc": float(c["ncc"]), "smad_mm": float(c["smad_mm"])}
                         for c in res["c1_curve"]]}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="out/mri_to_mammogram")
    ap.add_argument("--json", help="also write the truth, the recovered pose and the tumour SMAD per stage here")
    args = ap.parse_args(argv)
    r = run(args.out)
    res = r["result"]
    if args.json:
        Path(args.json).write_text(json.dumps(record(r), indent=2) + "\n")
    print(f"truth: roll {TRUE_ROLL_DEG} deg, yaw {TRUE_YAW_DEG} deg, C1 {TRUE_C1_PA} Pa")
    print(f"recovered: roll {res['best']['roll_deg']:.0f} deg, yaw {res['best']['yaw_deg']:.2f} deg")
    print(f"tumour SMAD: visual set-up {res['initial']['smad_mm']:.2f} mm -> after yaw "
          f"{r['after_yaw']['smad_mm']:.2f} mm -> after roll {res['best']['smad_mm']:.2f} mm")
    for row in res["c1_curve"]:
        print(f"  C1 {row['c1_pa']:.0f} Pa: NCC {row['ncc']:.4f}, tumour SMAD {row['smad_mm']:.2f} mm")
    print(f"figures: {r['png']}, {r['images_png']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
