"""The diagnosis report: Markdown and HTML with figures and thesis-style tables.

:func:`write_report` turns a :class:`~itkbiomech.diagnosis.run.Diagnosis`
into ``report.md`` and ``report.html`` in its output folder, with PNG
figures: error vectors on slices (baseline and final model), the gain of
every candidate extension (the sensitivity of the error to each
extension), the parameter landscape of each claimed cause, and a 3-D
render of the model mesh coloured by the baseline error near it.
"""

from __future__ import annotations

import html
import logging
import os
import re
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from ..units import M_TO_MM

__all__ = ["write_report"]

log = logging.getLogger(__name__)


def _with_intervals(cause) -> str:
    """``name = value [lo, hi]`` for each parameter of a cause (the interval where the fit gave one)."""
    unc = cause.get("uncertainty") or {}
    parts = []
    for k, v in cause["parameters"].items():
        u = unc.get(k)
        iv = f" [{_fmt(u['interval'][0], 3)} - {_fmt(u['interval'][1], 3)}]" if u else ""
        parts.append(f"{k} = {_fmt(v, 3)}{iv}")
    return ", ".join(parts)


def _fmt(x, nd=2):
    if x is None:
        return "-"
    if isinstance(x, float):
        if not np.isfinite(x):
            return "-"
        if x != 0 and (abs(x) < 1e-3 or abs(x) >= 1e5):
            return f"{x:.2e}"
        return f"{x:.{nd}f}"
    return str(x)


def _p(p):
    if p is None or not np.isfinite(p):
        return "-"
    return "< 1e-16" if p < 1e-16 else f"{p:.2g}"


def _figures(diag, fields, targets, mesh, ladder) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = diag.out
    figs = {}
    for td in targets:
        for which in ("baseline", "final"):
            f = fields[which].get(td.name)
            if f is None:
                continue
            p = out / f"error_{which}_{td.name}.png"
            f.plot(td.image, p, title=f"{which} model, target {td.name}: block-matching error vectors")
            figs[f"error_{which}_{td.name}"] = p.name
    rounds = diag.summary["rounds"]
    if rounds:
        fig, axes = plt.subplots(1, len(rounds), figsize=(6 * len(rounds), 4), squeeze=False, constrained_layout=True)
        for ax, rnd in zip(axes[0], rounds):
            c = [e for e in rnd["candidates"] if e.get("error") is None]
            names = [e["effect"] for e in c]
            gains = [e["gain_mm"] for e in c]
            colours = ["tab:green" if e["claimable"] else "tab:grey" for e in c]
            ax.barh(names[::-1], gains[::-1], color=colours[::-1])
            ax.axvline(rnd["threshold_mm"], color="k", ls="--", lw=1, label="claim threshold")
            ax.set_xlabel("error removed (mm)")
            ax.set_title(f"round {rnd['round']}: from {rnd['current_mean_mm']:.2f} mm")
            ax.legend(loc="lower right")
        p = out / "candidate_gains.png"
        fig.savefig(p, dpi=90)
        plt.close(fig)
        figs["candidate_gains"] = p.name
        claimed = [c for c in diag.summary["causes"] if c["claimed"]]
        land = []
        for c in claimed:
            rnd = rounds[c["round"] - 1]
            e = next(e for e in rnd["candidates"] if e["effect"] == c["effect"])
            # failed trial solves have no error to plot
            pts = [(q["theta"], q["mean_error_mm"]) for q in e["landscape"]
                   if len(q["theta"]) >= 1 and q.get("mean_error_mm") is not None]
            if pts:
                land.append((c["effect"], pts))
        if land:
            fig, axes = plt.subplots(1, len(land), figsize=(5 * len(land), 4), squeeze=False, constrained_layout=True)
            for ax, (name, pts) in zip(axes[0], land):
                th = np.array([p[0][0] for p in pts])
                err = np.array([p[1] for p in pts])
                order = np.argsort(th)
                ax.plot(th[order], err[order], "o-")
                ax.set_xlabel("first parameter (fit units)")
                ax.set_ylabel("mean correspondence error (mm)")
                ax.set_title(f"{name}: evaluated landscape")
            p = out / "landscapes.png"
            fig.savefig(p, dpi=90)
            plt.close(fig)
            figs["landscapes"] = p.name
    try:
        figs.update(_render_3d(diag, mesh, fields["baseline"], ladder))
    except Exception as exc:            # a missing OpenGL stack must not lose the report
        log.warning("3-D render skipped: %s", exc)
    return figs


def _render_3d(diag, mesh, fields, ladder) -> dict:
    os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
    import pyvista as pv

    pv.OFF_SCREEN = True
    name, f = next(iter(fields.items()))
    pos = ladder[0]["positions"][name] * M_TO_MM
    c = f.centres[f.valid]
    mag = np.linalg.norm(f.vectors[f.valid], axis=1)
    _, idx = cKDTree(c).query(pos)
    cells = np.hstack([np.full((mesh.n_elements, 1), 8), mesh.elements]).ravel()
    grid = pv.UnstructuredGrid(cells, np.full(mesh.n_elements, pv.CellType.HEXAHEDRON, dtype=np.uint8), pos)
    grid.point_data["baseline error (mm)"] = mag[idx]
    pl = pv.Plotter(off_screen=True, window_size=(900, 700))
    pl.add_mesh(grid, scalars="baseline error (mm)", cmap="jet", show_edges=True)
    pl.add_axes()
    pl.view_isometric()
    p = diag.out / f"render_baseline_{name}.png"
    pl.screenshot(str(p))
    pl.close()
    return {f"render_baseline_{name}": p.name}


def _floor_sentence(d) -> str:
    """The report's sentence on the discretisation floor (measured on a refined or a coarsened mesh, or not)."""
    if d.get("mean_mm") is None:
        return ("**Discretisation floor: not measured** (no comparison mesh converged; see the warnings). Claims "
                "are held only to the noise floor and the minimum gain, so a cause that removes little more than "
                "them may be the discretisation error.")
    why = ("" if d["comparison"] == "refined" else
           ", because the refined mesh failed; a coarsening moves the predictions further, so this errs high")
    return (f"**Discretisation floor** (how far the baseline's predictions move when the mesh is {d['comparison']} "
            f"to {d['compared_element_mm']:g} mm{why}): {d['mean_mm']:.2f} mm. A claimed cause must remove more "
            "than both.")


def _unexplained_sentence(un) -> str:
    """The report's account of an unexplained residual (``summary["unexplained"]``)."""
    r = un["regional"]
    labels = sorted(((k, v) for k, v in r.get("by_label", {}).items() if v["n"] >= 10), key=lambda kv: -kv[1]["mean_mm"])
    where = ", ".join(f"label {k} {v['mean_mm']:.2f} mm (n = {v['n']})" for k, v in labels[:3])
    text = (f"**Unexplained residual**: the {un['model']} model misses the data by {un['mean_mm']:.2f} mm on average, "
            f"{un['excess_mm']:.2f} mm above the noise and discretisation floors ({un['floor_mm']:.2f} mm combined)")
    if un["verdict"] == "mesh":
        text += (f", but within the model mesh's own error extrapolated to a fine mesh ({un['mesh_error_mm']:.2f} mm, "
                 "for an error that falls with the square of the element edge): a finer model would tell.")
    else:
        text += (f", more than the model mesh's own error extrapolated to a fine mesh "
                 f"({un['mesh_error_mm']:.2f} mm): a model error that none of the candidates removes.")
    if where:
        text += f" By tissue: {where}."
    me = un.get("model_error_floor") or {}
    if me.get("beyond_candidates_mm") is not None:
        text += (f" In the last round, {me['beyond_candidates_mm']:.2f} mm of the {me['current_mm']:.2f} mm lay beyond "
                 f"every direction ({me['directions']}) in which the candidates move the predictions.")
    text += " Its map: the final model's block-matching error vectors (section Models)."
    ed = r.get("error_vs_displacement")
    if ed and ed.get("spearman_r") is not None:
        text += f" It grows with the model's displacement (Spearman r = {ed['spearman_r']:.2f}, p = {_p(ed['p'])})." \
            if ed["spearman_r"] > 0 and ed["p"] < 0.01 else ""
    return text


def _markdown(diag, figs) -> str:  # noqa: C901 (one branch per report section)
    s = diag.summary
    L = [f"# Diagnosis of study `{s['study']}`", ""]
    L += [f"Model mesh: {s['mesh']['elements']} hexahedra of {s['mesh']['element_mm']:g} mm ({s['mesh']['dofs']} "
          f"DOFs); blocks of {s['block_mm']:g} mm; significance level {s['alpha']}; run time {s['seconds']:.0f} s.",
          "", f"**Noise floor** (target block-matched against a re-noised copy of itself): "
          f"{s['noise_floor_mm']:.2f} mm. " + _floor_sentence(s['discretisation_floor']), ""]
    if s.get("warnings"):
        L += ["## Warnings", ""] + [f"- {w}" for w in s["warnings"]] + [""]
    claimed = [c for c in s["causes"] if c["claimed"]]
    L += ["## Causes", ""]
    un = s.get("unexplained")
    if not claimed:
        if un is None or un["explained"]:
            L += ["**No cause is claimed**: no candidate extension removes a significant and material part of the "
                  "error; the recorded model explains the data up to the noise and discretisation floor.", ""]
        elif un["verdict"] == "mesh":
            L += ["**No cause is claimed**: no candidate extension removes a significant and material part of the "
                  "error; what is left may be the model mesh's own error (below).", ""]
        else:
            L += ["**No cause is claimed**, but the recorded model does not explain the data: no candidate "
                  "extension removes a significant and material part of the error, and the error left is above "
                  "the noise and discretisation floors (below).", ""]
    if un is not None and not un["explained"]:
        L += [_unexplained_sentence(un), ""]
    if any(c.get("uncertainty") for c in claimed):
        L += ["Intervals in brackets: the wider of the 95 % statistical interval and the parameter change that "
              "moves the predictions by the discretisation floor.", ""]
    for i, c in enumerate(claimed, 1):
        L.append(f"{i}. **{c['effect']}** ({_with_intervals(c)}): {c['evidence']}.")
        vague = [k for k, u in (c.get("uncertainty") or {}).items() if not u["identifiable"]]
        if vague:
            L.append(f"   - *Not identifiable* from these data: {', '.join(vague)} (an interval wider than a quarter of "
                     "the bounds); the value is where the fit stopped, not an estimate.")
        for a in c["not_separable_from"]:
            L.append(f"   - *Not separable from* **{a['effect']}** on these data: it removes {a['gain_mm']:.2f} mm and "
                     f"is not significantly worse (p = {_p(a['p_worse_than_top'])}).")
    for c in s["causes"]:
        if not c["claimed"] and c.get("absorbed_by"):
            L.append(f"- *Explained by a claimed cause*: **{c['effect']}** {c['evidence']}.")
    for c in s["causes"]:
        if not c["claimed"] and not c.get("absorbed_by") and c.get("visible") is False:
            L.append(f"- *Cannot be seen here*: **{c['effect']}** {c['evidence']}.")
    L.append("")
    if s.get("plate_forces"):
        L += ["## Plate forces", "",
              "The recorded (measured) normal force of each plate on the body at full load against the recorded "
              "model's, with how far the comparison mesh's force lies from the model's (in the misfit's standard "
              "deviation with the measurement's); the C1 factor is the one the force alone asks for, from the "
              "model's force at its C1 and at twice it (affine in C1: exact in linear elasticity, where the plates' "
              "share scales with C1 and gravity's does not).", "",
              "| target | plate | measured (N) | recorded model (N) | its mesh's share (N) | misfit (sd) | C1 factor |",
              "|---|---|---|---|---|---|---|"]
        for f in s["plate_forces"]:
            L.append(f"| {f['target']} | {f['plate']} | {f['measured_n']:.3g} +- {f['sd_n']:.2g} | {f['model_n']:.3g} | "
                     f"{f.get('discretisation_n', 0.0):.2g} | {f['z']:+.1f} | {_fmt(f['c1_factor'], 3)} |")
        L.append("")
    L += ["## Candidate extensions, round by round", ""]
    for rnd in s["rounds"]:
        me = rnd.get("model_error_floor") or {}
        floor = (f" (the model-error floor {me['mm']:.2f} mm: {me['beyond_candidates_mm']:.2f} mm of the error "
                 f"lies beyond the {me['directions']} directions the candidates move the predictions in"
                 + ("; it sets the threshold)" if me.get("sets_threshold") else ")")
                 if me.get("mm") is not None else "")
        L += [f"Round {rnd['round']}: current mean correspondence error {rnd['current_mean_mm']:.2f} mm, "
              f"claim threshold {rnd['threshold_mm']:.2f} mm{floor}. Reach: how far the candidate's screening point, or "
              "a large change of a parameter (C1 x2, 5 deg of plate rotation, mu 0.5, CT x10, a fibre ratio x3, "
              "Ogden alpha 2; from the tangent), moves the predicted correspondences (mean over the blocks); under "
              "the threshold the images cannot show it.", "",
              "| candidate | parameters | mean (mm) | gain (mm) | p | n | FE solves | reach (mm) | claimable |",
              "|---|---|---|---|---|---|---|---|---|"]
        for e in rnd["candidates"]:
            par = ", ".join(f"{k} = {_fmt(v, 3)}" for k, v in e["parameters"].items()) or "-"
            if e.get("error"):
                L.append(f"| {e['effect']} | fit failed: {e['error'][:80]} | - | - | - | - | {e['n_solves']} | - | no |")
                continue
            reach = max((r["mm"] for r in (e.get("reach") or {}).values()), default=None)
            L.append(f"| {e['effect']} | {par} | {_fmt(e['mean_mm'])} | {_fmt(e['gain_mm'])} | {_p(e['p_value'])} | "
                     f"{e['n']} | {e['n_solves']} | {_fmt(reach)} | {'yes' if e['claimable'] else 'no'} |")
        L.append("")
    if "candidate_gains" in figs:
        L += [f"![candidate gains]({figs['candidate_gains']})", ""]
    if "landscapes" in figs:
        L += [f"![parameter landscapes]({figs['landscapes']})", ""]
    L += ["## Models (measured on images)", "",
          "Block matching of the target against the source warped by each model; landmark measures per inclusion "
          "(mean +- SE (n)).", "",
          "| model | block matching (mm) | CENT (mm) | SMAD (mm) | DICE | vs baseline (block matching) |",
          "|---|---|---|---|---|---|"]
    for m in s["models"]:
        bm = m["block_matching"]
        lm = m.get("landmarks") or {}

        def cell(k):
            v = lm.get(k)
            return f"{_fmt(v['mean'])} +- {_fmt(v['se'])} ({v['n']})" if v else "-"
        vs = m.get("vs_baseline")
        vs_s = f"t = {vs['t']:.2f}, p = {_p(vs['p'])} (n = {vs['n']})" if vs else "-"
        L.append(f"| {m['name']} | {_fmt(bm['mean_mm'])} +- {_fmt(bm['se_mm'], 3)} ({bm['n']}) | {cell('cent_mm')} | "
                 f"{cell('smad_mm')} | {cell('dice')} | {vs_s} |")
    L.append("")
    g = s["gain"]
    if g.get("block_matching"):
        b = g["block_matching"]
        L += [f"**Gain** ({g['baseline']} -> {g['final']}): block matching {b['baseline_mean_mm']:.2f} -> "
              f"{b['model_mean_mm']:.2f} mm, {b['test']}, t = {b['t']:.2f}, p = {_p(b['p'])}, n = {b['n']}.", ""]
    if g.get("landmarks"):
        for k, v in g["landmarks"].items():
            L.append(f"- {k}: {v['baseline']:.3f} -> {v['final']:.3f} (paired t-test over {v['n']} inclusions, "
                     f"p = {_p(v['p'])})")
        L.append("")
    for k, v in figs.items():
        if k.startswith("error_") or k.startswith("render_"):
            L += [f"![{k}]({v})", ""]
    reg = s.get("baseline_regional") or {}
    L += ["## Where the baseline is wrong", ""]
    if "near_chest_wall" in reg:
        r = reg["near_chest_wall"]
        L.append(f"- Within {r['within_mm']:g} mm of the chest wall: {r['near']['mean_mm']:.2f} mm (n = {r['near']['n']}) "
                 f"vs {r['rest']['mean_mm']:.2f} mm elsewhere (Mann-Whitney p = {_p(r['mann_whitney_p'])}).")
    for lab, d in (reg.get("by_label") or {}).items():
        L.append(f"- Tissue label {lab}: {d['mean_mm']:.2f} +- {d['se_mm']:.3f} mm (n = {d['n']})")
    if "error_vs_displacement" in reg:
        r = reg["error_vs_displacement"]
        L.append(f"- Error vs the model's own displacement: Spearman r = {r['spearman_r']:.2f} (p = {_p(r['p'])})")
    L.append("")
    if s.get("mesh_convergence"):
        L += ["## Mesh convergence (thesis appendix A)", ""]
        for r in s["mesh_convergence"]:
            L.append(f"- Target {r['target']}: NCC between the warped images of the final model on "
                     f"{r['element_mm']:g} mm ({r['dofs']} DOFs) and {r['comparison']} {r['compared_element_mm']:g} mm "
                     f"({r['compared_dofs']} DOFs) elements: {r['ncc']:.4f}")
        L.append("")
    return "\n".join(L) + "\n"


def _html(md: str, title: str) -> str:
    """A small, dependency-free Markdown-to-HTML conversion for the report's own constructs."""
    def inline(t):
        t = html.escape(t)
        t = re.sub(r"!\[([^\]]*)\]\(([^)]+)\)", r'<img alt="\1" src="\2" style="max-width:100%">', t)
        t = re.sub(r"\*\*([^*]+)\*\*", r"<b>\1</b>", t)
        t = re.sub(r"\*([^*]+)\*", r"<i>\1</i>", t)
        t = re.sub(r"`([^`]+)`", r"<code>\1</code>", t)
        return t

    out, table, lst = [], [], False
    for line in md.splitlines() + [""]:
        if line.startswith("|"):
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if not all(set(c) <= set("-") for c in cells):
                table.append(cells)
            continue
        if table:
            out.append("<table border=1 cellspacing=0 cellpadding=4>")
            out.append("<tr>" + "".join(f"<th>{inline(c)}</th>" for c in table[0]) + "</tr>")
            for r in table[1:]:
                out.append("<tr>" + "".join(f"<td>{inline(c)}</td>" for c in r) + "</tr>")
            out.append("</table>")
            table = []
        is_item = bool(re.match(r"^\s*(-|\d+\.) ", line))
        if lst and not is_item:
            out.append("</ul>")
            lst = False
        if line.startswith("## "):
            out.append(f"<h2>{inline(line[3:])}</h2>")
        elif line.startswith("# "):
            out.append(f"<h1>{inline(line[2:])}</h1>")
        elif is_item:
            if not lst:
                out.append("<ul>")
                lst = True
            item = re.sub(r"^\s*(-|\d+\.) ", "", line)
            out.append(f"<li>{inline(item)}</li>")
        elif line.strip():
            out.append(f"<p>{inline(line)}</p>")
    body = "\n".join(out)
    return (f"<!DOCTYPE html>\n<html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
            "<style>body{font-family:sans-serif;max-width:1100px;margin:2em auto}td,th{font-size:90%}</style>"
            f"</head><body>\n{body}\n</body></html>\n")


def write_report(diag, *, fields, targets, mesh, ladder) -> dict:
    """Write the figures, ``report.md`` and ``report.html``; returns figure name -> file name."""
    try:
        figs = _figures(diag, fields, targets, mesh, ladder)
    except Exception as exc:            # figures are a view of the results; the tables must still be written
        log.warning("figures failed: %s", exc)
        figs = {}
    md = _markdown(diag, figs)
    out = Path(diag.out)
    (out / "report.md").write_text(md)
    (out / "report.html").write_text(_html(md, f"Diagnosis of {diag.summary['study']}"))
    return figs
