"""Measured prone-to-supine motion in volunteers: the twin population, its diagnosis and its checks.

``itkbiomech validate prone-supine --data DIR`` runs
:func:`run_prone_supine_validation` on the landmark table of DIR (default
``../shared/data/prone_supine_landmarks``): the reference twin of
:mod:`itkbiomech.population.twin` is solved on its parameter grid, the
landmarks placed in it, and :func:`~itkbiomech.population.diagnosis.diagnose_population`
compares the baseline (fixed chest wall, the chest-wall phantom's priors)
with the candidate causes on volunteers the fits never saw. Two checks
follow, each a direct FE solve: the final model at the fitted parameters
against the grid's interpolation (the response surface's error), and the
baseline and the final model on a mesh of 2/3 the element size (the
discretisation's share of the residual).
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from ..errors import InputError, SolverError
from ..mesh.locate import interpolate_at
from ..model import simulate
from ..population.data import read_landmarks
from ..population.diagnosis import PopulationSettings, diagnose_population, line_fit, residual_statistics
from ..population.twin import TwinSettings, build_twin, place_landmarks, response_surface
from ..studies.data import shared_data_dir
from ..units import M_TO_MM

__all__ = ["prone_supine_data_dir", "run_prone_supine_validation", "format_prone_supine_validation"]


def prone_supine_data_dir() -> Path:
    return shared_data_dir() / "prone_supine_landmarks"


def _summary_line(data, pred) -> dict:
    mag = np.linalg.norm(pred, axis=1)
    err = np.linalg.norm(pred - data.displacement_mm, axis=1)
    return {"mean_error_mm": float(np.mean(err)), **line_fit(data.prone_rib_mm, mag),
            "mean_displacement_mm": float(np.mean(mag))}


def _check_direct(surface, data, model, twin, placement):
    """``twin`` solved directly at ``model`` against the grid's interpolation (``surface``) there.

    Every placed landmark is compared at the twin's own size (the similarity
    law, checked by the tests, carries the result to the other sizes). On
    the grid's own twin the difference is the interpolation's; on a finer
    mesh of the same twin it includes the discretisation's. Returns the mean
    and largest difference (mm) and the mean displacement it is relative to.
    """
    st = twin.settings
    t0 = time.perf_counter()
    details = {}
    rec = {"chest_wall_shape": twin.chest_wall, "element_mm": float(st.element_mm),
           "c1_pa": st.c1_pa * model.c1_factor,
           "ct_pa_per_m": None if model.compliance == 0 else 1.0 / model.compliance}
    try:
        x = simulate(twin.mesh, twin.spec(st.c1_pa * model.c1_factor, model.compliance), twin.study,
                     twin.study.targets[0], details=details, unloading_iterations=st.unloading_iterations,
                     unloading_tolerance_mm=st.unloading_tolerance_mm, unloading_stall=st.unloading_stall)
    except SolverError as exc:
        return {**rec, "ok": False, "error": str(exc), "seconds": time.perf_counter() - t0}
    direct = interpolate_at(twin.mesh, (x - twin.mesh.nodes) * M_TO_MM, placement.element, placement.xi)
    grid, outside = surface.at(np.full(len(data), st.c1_pa * model.c1_factor), model.compliance)
    ok = ~outside
    diff = np.linalg.norm(direct - grid, axis=1)[ok]
    return {**rec, "ok": True, "landmarks": int(ok.sum()), "mean_difference_mm": float(np.mean(diff)),
            "max_difference_mm": float(np.max(diff)),
            "mean_displacement_mm": float(np.mean(np.linalg.norm(direct[ok], axis=1))),
            "unloaded_rms_error_mm": details.get("unloaded_rms_error_mm"), "seconds": time.perf_counter() - t0}


def run_prone_supine_validation(data=None, *, out=None, twin_settings: TwinSettings | None = None,
                                settings: PopulationSettings | None = None, cache_dir=None, checks: bool = True,
                                curved: bool = True, progress=None) -> dict:
    """The population diagnosis on measured prone-to-supine landmarks (see the module's description).

    Parameters
    ----------
    data : path-like, optional
        The landmark table or its folder (default the shared data set).
    out : path-like, optional
        Write the report (``summary.json``, ``report.md``, figures) here.
    twin_settings, settings : optional
        The twin and the diagnosis' settings.
    cache_dir : path-like, optional
        Keep the response grid here (default ``out``, if given): a second
        run with the same inputs reads it back instead of solving.
    checks : bool
        Run the two direct-solve checks (interpolation, mesh).
    curved : bool
        Also solve the curved-chest twin, so that the chest wall's shape is
        a candidate (its grid costs about as much as the plane's).

    Returns
    -------
    dict
        ``volunteers``, ``landmarks``, ``baseline``, ``claimed``, ``final``,
        ``measured``, ``heldout_p``, ``wall_s`` (the issue's keys), and the
        details: ``twin``, ``rounds``, ``residual`` (baseline and final),
        ``heldout``, ``floor_mm``, ``identifiability``, ``grid`` (its solves),
        ``placement``, ``checks``, ``landmark_table`` (per landmark).
    """
    t0 = time.perf_counter()
    say = progress or (lambda msg: None)
    path = Path(data) if data is not None else prone_supine_data_dir()
    # leaving a volunteer out needs three: two to fit on, and a paired test over the held-out ones
    d = read_landmarks(path, min_volunteers=3)
    ts = dataclasses.replace(twin_settings or TwinSettings(), chest_wall="plane")
    cache = cache_dir if cache_dir is not None else out
    models = {}
    for shape in ("plane", "curved") if curved else ("plane",):
        tw = build_twin(d, dataclasses.replace(ts, chest_wall=shape), workdir=cache)
        say(f"{shape} twin: depth {tw.depth_mm:.0f} mm, base radius {tw.radius_mm:.0f} mm, wall normal "
            f"{tw.inclination_deg:.1f} deg from anterior, {tw.mesh.n_nodes} nodes")
        pl = place_landmarks(tw, d)
        surf = response_surface(tw, pl, cache_dir=cache, progress=say)
        if not any(s["ok"] for s in surf.solves):
            raise InputError(f"every solve of the {shape} twin's grid failed or missed its unloaded state; see the "
                             "grid's solves (a stiffer C1 grid or a finer element may help)")
        models[shape] = (tw, surf, pl)
    twin, surf, pl = models["plane"]
    diag = diagnose_population(twin, surf, pl, d, curved=models.get("curved"), settings=settings, progress=say)
    c1p = ts.c1_pa
    meas_line = line_fit(d.prone_rib_mm, np.linalg.norm(d.displacement_mm, axis=1))
    res_b = residual_statistics(d, diag.baseline_prediction)
    res_f = residual_statistics(d, diag.final_prediction)
    result = {
        "volunteers": len(d.volunteers), "landmarks": len(d),
        "baseline": _summary_line(d, diag.baseline_prediction),
        "claimed": list(diag.claimed),
        "final": {**_summary_line(d, diag.final_prediction), "parameters": diag.final.describe(c1p)},
        "measured": {**meas_line, "mean_displacement_mm": float(np.mean(np.linalg.norm(d.displacement_mm, axis=1)))},
        "heldout_p": diag.heldout["p"],
        "floor_mm": diag.floor_mm,
        "heldout": diag.heldout,
        "rounds": diag.rounds,
        "residual": {"baseline": res_b, "final": res_f},
        "identifiability": diag.identifiability,
        "not_tried": diag.not_tried,
        "twin": twin.describe(),
        "twins": {shape: m[0].describe() for shape, m in models.items()},
        "grid": {shape: {"c1_pa": m[1].c1_pa.tolist(),
                         "ct_pa_per_m": [None if k == 0 else float(1 / k) for k in m[1].compliance],
                         "solves": m[1].solves, "usable": int(sum(s["ok"] for s in m[1].solves)),
                         "total": len(m[1].solves)} for shape, m in models.items()},
        "placement": {shape: {"clipped": int(m[2].clipped.sum()),
                              "rib_error_mm_median": float(np.median(np.abs(m[2].rib_mm - d.prone_rib_mm))),
                              "skin_error_mm_median": float(np.median(np.abs(m[2].skin_mm - d.prone_skin_mm))),
                              "scale_range": [float(m[2].scale.min()), float(m[2].scale.max())]}
                      for shape, m in models.items()},
        "source": d.source,
    }
    result["unexplained"] = _unexplained(result)
    result["landmark_table"] = _landmark_table(d, diag)
    if checks:
        say("checks: the final model solved directly, and on a finer mesh")
        finer = {}                                   # shape -> (twin, placement) on the 2/3 mesh, built once

        def on_finer(shape):
            if shape not in finer:
                tw = models[shape][0]
                ftw = build_twin(d, dataclasses.replace(tw.settings, element_mm=ts.element_mm * 2.0 / 3.0,
                                                        depth_mm=tw.depth_mm, inclination_deg=tw.inclination_deg),
                                 workdir=cache)
                finer[shape] = (ftw, place_landmarks(ftw, d))
            return finer[shape]

        fin_twin, fin_surf, fin_pl = models[diag.final.shape]
        result["checks"] = {
            "interpolation": _check_direct(fin_surf, d, diag.final, fin_twin, fin_pl),
            "mesh_baseline": _check_direct(surf, d, diag.baseline, *on_finer(diag.baseline.shape)),
            "mesh_final": _check_direct(fin_surf, d, diag.final, *on_finer(diag.final.shape))}
    result["wall_s"] = time.perf_counter() - t0
    if out is not None:
        from ..population.report import write_population_report  # noqa: PLC0415  (matplotlib only when asked)

        write_population_report(result, out)
    return result


def _unexplained(r: dict) -> dict:
    """What the final model leaves: its residual's size against the data's floor, and its direction."""
    f = r["residual"]["final"]
    v = np.asarray(f["mean_residual_lateral_posterior_superior_mm"])
    axes = ("lateral", "posterior", "superior")
    k = int(np.argmax(np.abs(v)))
    return {"mean_error_mm": f["mean_error_mm"], "floor_mm": r["floor_mm"],
            "times_floor": f["mean_error_mm"] / r["floor_mm"],
            "mean_residual_mm": dict(zip(axes, v.tolist())),
            "largest_component": f"{axes[k]} ({'+' if v[k] > 0 else '-'}{abs(v[k]):.1f} mm: the model moves "
                                 f"the landmarks {'less' if v[k] > 0 else 'more'} {axes[k]}ly than measured)"}


def _landmark_table(d, diag) -> dict:
    """Per landmark: what the figures are drawn from (mm, rib-cage frame)."""
    return {"volunteer": d.volunteer.tolist(), "name": d.name.tolist(), "side": d.side.tolist(),
            "quadrant": d.quadrant.tolist(), "prone_rib_mm": d.prone_rib_mm.tolist(),
            "measured_mm": d.displacement_mm.tolist(), "baseline_mm": diag.baseline_prediction.tolist(),
            "final_mm": diag.final_prediction.tolist()}


def format_prone_supine_validation(r: dict) -> str:
    """A few lines for the terminal."""
    b, f, m = r["baseline"], r["final"], r["measured"]
    lines = [f"prone to supine: {r['landmarks']} landmarks of {r['volunteers']} volunteers ({r['source']})",
             f"{'':10} {'mean error':>11} {'|u| mean':>9} {'slope':>7} {'intercept':>10}",
             f"{'measured':10} {'':>11} {m['mean_displacement_mm']:9.1f} {m['slope_mm_per_mm']:7.2f} "
             f"{m['intercept_mm']:10.1f}"]
    for name, x in (("baseline", b), ("final", f)):
        lines.append(f"{name:10} {x['mean_error_mm']:11.1f} {x['mean_displacement_mm']:9.1f} "
                     f"{x['slope_mm_per_mm']:7.2f} {x['intercept_mm']:10.1f}")
    for rnd, rows in enumerate(r["rounds"], 1):
        for c in rows:
            lines.append(f"round {rnd}: {c['candidate']:<20} held-out {c['current_heldout_mean_error_mm']:.1f} -> "
                         f"{c['heldout_mean_error_mm']:.1f} mm, p = {c['p']:.2g} ({c['test']}): {c['verdict']}")
    p = r["heldout_p"]
    lines.append(f"claimed: {', '.join(r['claimed']) or 'nothing'}; final {json.dumps(f['parameters'])}; held-out p "
                 + (f"{p:.2g}" if p is not None else "-"))
    u = r["unexplained"]
    lines.append(f"unexplained: {u['mean_error_mm']:.1f} mm mean error ({u['times_floor']:.1f} x the "
                 f"{u['floor_mm']:.1f} mm alignment floor); largest residual component {u['largest_component']}")
    lines.append(f"wall time {r['wall_s']:.0f} s")
    return "\n".join(lines)
