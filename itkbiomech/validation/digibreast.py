"""A measured mammogram: the X-ray chain and its diagnosis on DigiBreast.

``itkbiomech validate digibreast --data DIR`` runs
:func:`run_digibreast_validation` on the DigiBreast data set in DIR (default
``../shared/data/digibreast``): the authors' mesh of the compressed breast
is placed in a CC view by its six key points, the in-plane pose is refined
against the measured mammogram, the pseudo X-ray of the thesis' model is
compared with the measurement (outline, thickness, intensity, key points),
and :func:`~itkbiomech.mammogram.diagnosis.diagnose_mammogram` fits and
ranks the candidate X-ray effects on training squares of a checkerboard and
proves them on the others.

A check follows: the chain's exact tetrahedral projector against the voxel
ray caster (the mesh rasterised at 0.5 mm) on the final model's path
lengths, the projector's share of any residual.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from ..mammogram.chain import ChainModel
from ..mammogram.data import read_digibreast
from ..mammogram.diagnosis import XRaySettings, compared_pixels, diagnose_mammogram
from ..mammogram.report import round_verdict
from ..mammogram.twin import voxel_projection
from ..studies.data import shared_data_dir

__all__ = ["digibreast_data_dir", "run_digibreast_validation", "format_digibreast_validation", "projector_check"]


def digibreast_data_dir() -> Path:
    return shared_data_dir() / "digibreast"


def projector_check(model: ChainModel, params: dict, *, voxel_mm: float = 0.5) -> dict:
    """Path lengths of the exact tetrahedral projector against the voxel ray caster (mesh rasterised).

    Returns the mean and 95th-percentile absolute difference (mm) on the
    compared pixels (the breast without its skin band) and the mean path.
    """
    t0 = time.perf_counter()
    (voxel,) = voxel_projection(model, params, np.ones((len(model.case.nodes_mm), 1)), voxel_mm=voxel_mm)
    exact, _ = model.paths(params)
    px = compared_pixels(model.case, 5.0)
    d = np.abs(voxel - exact)[px]
    return {"voxel_mm": voxel_mm, "mean_abs_difference_mm": float(d.mean()),
            "p95_abs_difference_mm": float(np.percentile(d, 95)), "mean_path_mm": float(exact[px].mean()),
            "seconds": time.perf_counter() - t0}


def run_digibreast_validation(data=None, *, out=None, settings: XRaySettings | None = None, checks: bool = True,
                              progress=None) -> dict:
    """The X-ray chain and its diagnosis on DigiBreast (see the module's description).

    Parameters
    ----------
    data : path-like, optional
        The DigiBreast folder (default the shared data set).
    out : path-like, optional
        Write the report (``summary.json``, ``report.md``, ``images.npz``, figures) here.
    settings : XRaySettings, optional
    checks : bool
        Run the projector check.

    Returns
    -------
    dict
        ``dice``, ``contour_mm``, ``thickness_mae_mm``, ``keypoints_mm``, ``ncc_baseline``, ``ncc_final``,
        ``claimed``, ``gain_p``, ``wall_s`` (of the final model where a measure has one), and the details:
        ``baseline``, ``final`` (parameters), ``measures``, ``rounds``, ``floor``, ``identifiability``,
        ``placement``, ``case``, ``checks``.
    """
    t0 = time.perf_counter()
    say = progress or (lambda msg: None)
    folder = Path(data) if data is not None else digibreast_data_dir()
    case = read_digibreast(folder)
    model = ChainModel(case)
    say(f"{case.name}: mammogram {case.shape[0]} x {case.shape[1]} px at {case.pixel_spacing_mm[0]:g} mm, "
        f"mesh {len(case.nodes_mm)} nodes / {len(case.tets)} tetrahedra; key points placed with RMS "
        f"{model.placement.keypoint_rms_mm:.2f} mm; chest wall at the image's {model.chest_wall} edge")
    diag = diagnose_mammogram(model, settings=settings, progress=say)
    m = diag.measures
    fin, base = m["final"], m["baseline"]
    result = {
        "dice": fin["outline"]["dice"], "contour_mm": fin["outline"]["contour_mm"],
        "thickness_mae_mm": fin["thickness"]["all"]["mae_mm"], "keypoints_mm": fin["keypoints"]["mean_mm"],
        "ncc_baseline": base["image"]["ncc"], "ncc_final": fin["image"]["ncc"],
        "claimed": list(diag.claimed), "gain_p": m["gain"]["p"],
        **diag.to_dict(),
        "placement": {"keypoint_rms_mm": model.placement.keypoint_rms_mm,
                      "keypoint_max_mm": model.placement.keypoint_max_mm, "chest_wall": model.chest_wall,
                      "source_row_col_mm": [float(v) for v in model.source_rc]},
        "case": {"name": case.name, "shape": list(case.shape), "pixel_spacing_mm": list(case.pixel_spacing_mm),
                 "nodes": int(len(case.nodes_mm)), "tets": int(len(case.tets)), "breast_pixels": int(case.mask.sum()),
                 **{k: v for k, v in case.source.items() if k != "folder"}},
    }
    if checks:
        result["checks"] = {"projector": projector_check(model, diag.final)}
        c = result["checks"]["projector"]
        say(f"check: exact projector against the voxel ray caster: mean |difference| "
            f"{c['mean_abs_difference_mm']:.3f} mm of {c['mean_path_mm']:.1f} mm")
    result["wall_s"] = time.perf_counter() - t0
    if out is not None:
        from ..mammogram.report import write_mammogram_report  # noqa: PLC0415  (matplotlib only when asked)

        write_mammogram_report(result, model, diag, out)
    return result


def format_digibreast_validation(r: dict) -> str:
    """The validation as text: measures of the baseline and final model, the rounds, the verdict."""
    m = r["measures"]
    lines = [f"DigiBreast: {r['case']['breast_pixels']} breast pixels, mesh {r['case']['nodes']} nodes; key points "
             f"placed with RMS {r['placement']['keypoint_rms_mm']:.2f} mm",
             f"{'':<10} {'NCC':>6} {'held-out RMS':>13} {'DICE':>6} {'contour':>8} {'thick. MAE':>10} {'key pts':>8}"]
    for k in ("baseline", "final"):
        e = m[k]
        lines.append(f"{k:<10} {e['image']['ncc']:6.3f} {e['heldout_rms']:13.1f} {e['outline']['dice']:6.3f} "
                     f"{e['outline']['contour_mm']:6.2f}mm {e['thickness']['all']['mae_mm']:8.2f}mm "
                     f"{e['keypoints']['mean_mm']:6.2f}mm")
    for rnd in r["rounds"]:
        for row in rnd["rows"]:
            est = ", ".join(f"{k} {v:.3g}" for k, v in row["estimate"].items())
            lines.append(f"round {rnd['round']}: {row['candidate']:<22} gain {row['gain']:+7.2f}  p {row['p']:.2g}  "
                         f"({est})  {round_verdict(row, rnd)}")
    lines.append(f"claimed: {', '.join(r['claimed']) or 'nothing'}; held-out gain p = {r['gain_p']:.2g}; "
                 f"unexplained residual {m['unexplained']['heldout_rms']:.1f} grey values = "
                 f"{m['unexplained']['ratio_to_noise']:.1f} x the pixel noise")
    for c in r["identifiability"].get("confounded", []):
        lines.append(f"not separable: {c['a']} and {c['b']} (correlation {c['correlation']:+.2f})")
    lines.append(f"wall time {r['wall_s']:.0f} s")
    return "\n".join(lines)
