"""A pseudo X-ray of the labelled phantom, aligned to a "clinical" image taken at an unknown pose.

The thesis' phantom in miniature (an ellipsoidal bulk with a solid and a
cystic inclusion; effective attenuation 79 / 104 / 99 per m) is projected
with a mammography geometry (SDD 660 mm, SOD 600 mm, 0.4 mm pixels): exact
path lengths per tissue, Beer-Lambert, "for presentation" processing. The
"clinical" image is the same phantom placed 4 mm and -3 mm off in the
detector plane and turned 5 degrees about the beam axis, with noise; the
pose loop (thesis chapter 6) moves the volume in the ray caster until its
pseudo X-ray aligns. Printed: the recovered pose and the projected-mask
CENT, SMAD and DICE of the solid inclusion before and after. Written: a PNG
(target, pseudo X-ray before and after, difference).

Run:  python examples/phantom_xray.py --out out/phantom_xray
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from itkbiomech.drr import (
    ProjectionGeometry,
    VolumePose,
    align_pose,
    attenuation_from_tissues,
    for_presentation,
    pseudo_xray,
    rotation_matrix,
)
from itkbiomech.drr.project import projected_mask
from itkbiomech.metrics.landmarks import mask_measures
from itkbiomech.verification.drr import phantom_labels

TRUE_OFFSET_MM = (4.0, -3.0)
TRUE_ANGLE_DEG = 5.0


def run(out_dir, *, spacing_mm: float = 1.0, pixel_mm: float = 0.4, noise: float = 0.02, progress=print):
    """Project, align, measure. Returns a dict of the poses, the measures and the PNG path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    labels = phantom_labels(spacing_mm)
    mu = attenuation_from_tissues({1: "bulk", 2: "solid", 3: "cyst"})
    n = int(round(120 / pixel_mm))
    geom = ProjectionGeometry(660.0, 600.0, (n, int(round(110 / pixel_mm))), (pixel_mm, pixel_mm))

    def project(pose):
        return for_presentation(pseudo_xray(labels, geom, mu, pose=pose), geom.pixel_spacing_mm)

    true = VolumePose(rotation_matrix(geom.w, TRUE_ANGLE_DEG),
                      TRUE_OFFSET_MM[0] * geom.u + TRUE_OFFSET_MM[1] * geom.v, np.zeros(3))
    target = project(true)
    target = target + noise * np.ptp(target) * np.random.default_rng(0).standard_normal(target.shape)
    start = VolumePose()
    before = project(start)
    res = align_pose(project, target, geom, initial=start, progress=progress)
    after = project(res.pose)

    def solid(pose):
        return projected_mask(labels, geom, 2, pose=pose)

    sp = geom.pixel_spacing_mm[::-1]
    m_before = mask_measures(solid(start), solid(true), sp)
    m_after = mask_measures(solid(res.pose), solid(true), sp)
    dR = res.pose.rotation @ true.rotation.T
    angle_err = float(np.rad2deg(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))))
    offset = np.array([res.pose.translation_mm @ geom.u, res.pose.translation_mm @ geom.v])
    png = _figure(out / "phantom_xray.png", geom, target, before, after)
    return {"converged": res.converged, "iterations": len(res.history), "offset_mm": offset.tolist(),
            "angle_deg": float(np.rad2deg(np.arctan2(res.pose.rotation[1, 0], res.pose.rotation[0, 0]))),
            "angle_error_deg": angle_err, "solid_before": m_before, "solid_after": m_after, "png": png}


def _figure(path, geom, target, before, after):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    u0, v0 = geom.detector_origin_2d()
    (nu, nv), (du, dv) = geom.detector_pixels, geom.pixel_spacing_mm
    ext = (u0 - 0.5 * du, u0 + (nu - 0.5) * du, v0 + (nv - 0.5) * dv, v0 - 0.5 * dv)
    fig, ax = plt.subplots(1, 4, figsize=(17, 4.6), constrained_layout=True)
    lo, hi = np.percentile(target, [1, 99.5])
    for a, img, title in zip(ax[:3], (target, before, after),
                             ("target (unknown pose, noise)", "pseudo X-ray, start", "pseudo X-ray, aligned")):
        a.imshow(img, cmap="gray", extent=ext, vmin=lo, vmax=hi)
        a.set_title(title)
        a.set_xlabel("u (mm)")
    ax[0].set_ylabel("v (mm)")
    d = after - target
    im = ax[3].imshow(d, cmap="coolwarm", extent=ext, vmin=-np.abs(d).max(), vmax=np.abs(d).max())
    ax[3].set_title("aligned - target")
    fig.colorbar(im, ax=ax[3], shrink=0.8)
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return Path(path)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="out/phantom_xray")
    args = ap.parse_args(argv)
    r = run(args.out)
    print(f"pose loop: converged {r['converged']} in {r['iterations']} iterations")
    print(f"recovered offset ({r['offset_mm'][0]:.2f}, {r['offset_mm'][1]:.2f}) mm (true {TRUE_OFFSET_MM}), "
          f"angle {r['angle_deg']:.2f} deg (true {TRUE_ANGLE_DEG}), error {r['angle_error_deg']:.3f} deg")
    for when in ("before", "after"):
        m = r[f"solid_{when}"]
        print(f"solid inclusion {when}: CENT {m['cent_mm']:.2f} mm, SMAD {m['smad_mm']:.2f} mm, "
              f"DICE {100 * m['dice']:.1f} %")
    print(f"figure: {r['png']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
