"""The report of a population diagnosis: summary.json, report.md and figures, all drawn from the summary."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..results import strict_json
from .diagnosis import lateral_frame

__all__ = ["FIGURES", "write_population_report", "population_figures", "report_markdown", "models_table",
           "rounds_table"]

#: The figures a report draws (file name -> what it shows).
FIGURES = {
    "depth.png": "displacement magnitude against prone distance to the rib cage: measured, baseline and final",
    "directions.png": "mean displacement per quadrant (lateral, posterior, superior): measured, baseline, final",
    "heldout.png": "each volunteer's held-out mean error, baseline against final",
}
FILES = ("summary.json", "report.md") + tuple(FIGURES)


def population_figures(result: dict, out, *, prefix: str = "") -> list:
    """Draw :data:`FIGURES` from a validation result (its ``landmark_table`` and ``heldout``) into ``out``."""
    import matplotlib  # noqa: PLC0415  (only when figures are asked for)

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t = result["landmark_table"]
    depth = np.asarray(t["prone_rib_mm"])
    series = {"measured": (np.asarray(t["measured_mm"]), "k", "o"),
              "baseline": (np.asarray(t["baseline_mm"]), "tab:grey", "s"),
              "final": (np.asarray(t["final_mm"]), "tab:blue", "^")}
    lines = {"measured": result["measured"], "baseline": result["baseline"], "final": result["final"]}
    files = []

    def save(fig, name):
        fig.tight_layout()
        files.append(out / f"{prefix}{name}")
        fig.savefig(files[-1], dpi=110)
        plt.close(fig)

    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    xs = np.linspace(0, depth.max() * 1.05, 2)
    for name, (v, colour, marker) in series.items():
        ax.scatter(depth, np.linalg.norm(v, axis=1), s=14, c=colour, marker=marker, alpha=0.7, label=name)
        ln = lines[name]
        ax.plot(xs, ln["intercept_mm"] + ln["slope_mm_per_mm"] * xs, c=colour, lw=1.5,
                label=f"{name}: {ln['slope_mm_per_mm']:.2f} mm/mm + {ln['intercept_mm']:.1f} mm")
    ax.set_xlabel("prone distance to the rib cage (mm)")
    ax.set_ylabel("prone-to-supine displacement (mm)")
    ax.set_title(f"{result['landmarks']} landmarks, {result['volunteers']} volunteers")
    ax.legend(fontsize=7)
    save(fig, "depth.png")

    quads = [q for q in ("UO", "UI", "LO", "LI", "central") if q in t["quadrant"]]
    fig, axes = plt.subplots(1, 3, figsize=(9.6, 3.4), sharey=True)
    width = 0.8 / len(series)
    qarr = np.asarray(t["quadrant"])
    for a, comp in enumerate(("lateral", "posterior", "superior")):
        ax = axes[a]
        for s, (name, (v, colour, _)) in enumerate(series.items()):
            lat = lateral_frame(t["side"], v)
            means = [lat[qarr == q, a].mean() for q in quads]
            ax.bar(np.arange(len(quads)) + (s - 1) * width, means, width, color=colour, label=name)
        ax.axhline(0, c="k", lw=0.5)
        ax.set_xticks(np.arange(len(quads)), [f"{q}\n(n={int((qarr == q).sum())})" for q in quads], fontsize=7)
        ax.set_title(f"{comp} (mm)", fontsize=9)
    axes[0].legend(fontsize=7)
    fig.suptitle("mean displacement by prone quadrant", fontsize=9)
    save(fig, "directions.png")

    h = result["heldout"]
    fig, ax = plt.subplots(figsize=(5.2, 4.4))
    b, f = np.asarray(h["baseline_mm"]), np.asarray(h["final_mm"])
    ax.scatter(b, f, s=16)
    lim = [0, max(b.max(), f.max()) * 1.05]
    ax.plot(lim, lim, c="k", lw=0.7)
    ax.set_xlabel("baseline: held-out mean error (mm)")
    ax.set_ylabel("final: held-out mean error (mm)")
    p = result.get("heldout_p")
    ax.set_title("per volunteer, left out of the fit" + (f" ({h['test']}, p = {p:.2g})" if p is not None else ""),
                 fontsize=8)
    save(fig, "heldout.png")
    return files


def write_population_report(result: dict, out, *, replace: bool = True, command: str = "") -> Path:
    """Write ``summary.json``, ``report.md`` and the figures of a validation result to ``out``.

    A folder holding another report is refused unless ``replace`` (the
    default: the folder also caches the twin's grid for reruns).
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    old = [f for f in FILES if (out / f).exists()]
    if old and not replace:
        raise InputError(f"{out} holds a previous report ({', '.join(old)}); give another folder or replace it")
    (out / "summary.json").write_text(strict_json(result, indent=1) + "\n")
    population_figures(result, out)
    (out / "report.md").write_text(report_markdown(result, command=command))
    return out


def _fmt(v, spec=".1f"):
    return "-" if v is None else format(v, spec)


def _wall(p: dict) -> str:
    shape = p.get("chest_wall_shape", "plane")
    if p.get("chest_wall") == "tied":
        return f"{shape}, tied CT {p['chest_wall_ct_pa_per_m'] / 1e3:.1f} kPa/m"
    return f"{shape}, fixed"


def models_table(r: dict) -> list:
    """Markdown lines: measured, baseline and final displacement against depth, and each model."""
    m = r["measured"]
    lines = ["| | mean error (mm) | mean displacement (mm) | slope (mm/mm) | intercept (mm) | model |",
             "|---|---|---|---|---|---|",
             f"| measured | | {m['mean_displacement_mm']:.1f} | {m['slope_mm_per_mm']:.2f} | {m['intercept_mm']:.1f} | |"]
    for name in ("baseline", "final"):
        x = r[name]
        par = x.get("parameters") or {"chest_wall": "fixed", "c1_breast_pa": r["twins"]["plane"]["c1_prior_pa"]}
        lines.append(f"| {name} | {x['mean_error_mm']:.1f} | {x['mean_displacement_mm']:.1f} | "
                     f"{x['slope_mm_per_mm']:.2f} | {x['intercept_mm']:.1f} | C1 {par['c1_breast_pa']:.0f} Pa, "
                     f"{_wall(par)} |")
    return lines


def rounds_table(r: dict) -> list:
    """Markdown lines: every candidate of every round, its held-out gain, test, fit and verdict."""
    lines = ["| round | candidate | held-out error (mm), current -> candidate | gain (mm) | test | p | fit | "
             "usable grid | verdict |", "|---|---|---|---|---|---|---|---|---|"]
    for k, rows in enumerate(r["rounds"], 1):
        for c in rows:
            par = c["parameters"]
            bound = f" (at the grid's bound: {', '.join(c['at_grid_bound'])})" if c.get("at_grid_bound") else ""
            lines.append(f"| {k} | {c['candidate']} | {c['current_heldout_mean_error_mm']:.1f} -> "
                         f"{c['heldout_mean_error_mm']:.1f} | {c['heldout_gain_mm']:.2f} | {c['test']} | {c['p']:.2g} | "
                         f"C1 {par['c1_breast_pa']:.0f} Pa, {_wall(par)}{bound} | "
                         f"{100 * c.get('grid_usable', 1.0):.0f} % | {c['verdict']} |")
    return lines


def report_markdown(r: dict, *, command: str = "") -> str:
    """The report's text: the comparison, the rounds, the residual, the checks."""
    out = [f"# Prone to supine: {r['landmarks']} landmarks of {r['volunteers']} volunteers", ""]
    if command:
        out += [f"`{command}`", ""]
    out += [f"Data: `{r['source']}`."]
    for shape, tw in r["twins"].items():
        g, pl = r["grid"][shape], r["placement"][shape]
        wall = (f"a plane chest wall whose normal is turned {tw['inclination_deg']:.1f} deg from anterior "
                "towards the side" if shape == "plane" else
                f"an elliptic chest of semi-axes {tw['chest_semi_axes_mm'][0]:g} x {tw['chest_semi_axes_mm'][1]:g} mm, "
                f"the breast {tw['lateral_offset_mm']:.0f} mm lateral of the sternum")
        out.append(f"- {shape} twin: a breast {tw['depth_mm']:.0f} mm deep, section radius {tw['base_radius_mm']:.0f} "
                   f"mm, on {wall}; muscle layer {tw['muscle_mm']:.1f} mm, {tw['element_mm']:g} mm elements "
                   f"({tw['nodes']} nodes), scaled to each breast's depth (x {pl['scale_range'][0]:.2f}-"
                   f"{pl['scale_range'][1]:.2f}); {pl['clipped']} landmarks not placed at their measured distances; "
                   f"{g['usable']} of {g['total']} grid solves usable.")
    f = r["final"]
    out += [""] + models_table(r) + [
        "", f"Claimed: {', '.join(r['claimed']) or 'nothing'}. Final parameters: `{json.dumps(f['parameters'])}`. "
        f"Held-out (leave one volunteer out) baseline against final: "
        + (f"{r['heldout']['test']}, p = {r['heldout_p']:.2g} ({r['heldout']['why']})." if r["heldout_p"] is not None
           else "nothing claimed."), "", "## Rounds", ""] + rounds_table(r)
    u = r["unexplained"]
    out += ["", f"The claim floor is the data's median rib-cage alignment error, {r['floor_mm']:.1f} mm."]
    if r.get("not_tried"):
        out.append(f"Not tried (no twin for them): {', '.join(r['not_tried'])}.")
    out += ["",
            "## What the final model leaves unexplained", "",
            f"Mean error {u['mean_error_mm']:.1f} mm, {u['times_floor']:.1f} times the floor. Mean residual "
            f"(measured - final): lateral {u['mean_residual_mm']['lateral']:.1f}, posterior "
            f"{u['mean_residual_mm']['posterior']:.1f}, superior {u['mean_residual_mm']['superior']:.1f} mm; "
            f"largest: {u['largest_component']}.", "",
            "| prone depth to the rib cage (mm) | n | measured (mm) | final (mm) | error (mm) | residual lat / post / sup (mm) |",
            "|---|---|---|---|---|---|"]
    for row in r["residual"]["final"]["by_depth"]:
        to = "" if row["to_mm"] is None else f"{row['to_mm']:g}"
        res = " / ".join(f"{v:.1f}" for v in row["mean_residual_lateral_posterior_superior_mm"])
        out.append(f"| {row['from_mm']:g}-{to} | {row['n']} | {row['measured_mm']:.1f} | {row['predicted_mm']:.1f} | "
                   f"{row['mean_error_mm']:.1f} | {res} |")
    out += ["", "| quadrant | n | error (mm) | residual lat / post / sup (mm) |", "|---|---|---|---|"]
    for row in r["residual"]["final"]["by_quadrant"]:
        res = " / ".join(f"{v:.1f}" for v in row["mean_residual_lateral_posterior_superior_mm"])
        out.append(f"| {row['quadrant']} | {row['n']} | {row['mean_error_mm']:.1f} | {res} |")
    idf = r["identifiability"][0]
    out += ["", "## Identifiability", "",
            f"Within {idf['within_percent']:g} % of the best mean error ({idf['best_mm']:.1f} mm) over the "
            f"{idf['chest_wall_shape']} twin's grid: C1 {idf['c1_breast_pa'][0]:.0f}-{idf['c1_breast_pa'][1]:.0f} Pa, wall CT "
            f"{_fmt(idf['chest_wall_ct_pa_per_m'][0], '.3g')}-{_fmt(idf['chest_wall_ct_pa_per_m'][1], '.3g')} Pa/m "
            "(- : the fixed wall)."]
    failed = [(shape, s) for shape, g in r["grid"].items() for s in g["solves"] if not s["ok"]]
    if failed:
        out += ["", "## Grid points not used", ""]
        out += [f"- {shape}, C1 {s['c1_pa']:g} Pa, " + ("fixed wall" if s["ct_pa_per_m"] is None else
                                                        f"CT {s['ct_pa_per_m']:.3g} Pa/m") + f": {s.get('error', '')}"
                for shape, s in failed]
    if r.get("checks"):
        out += ["", "## Checks (direct FE solves)", "", "| check | wall | element (mm) | C1 (Pa) | CT (Pa/m) | mean / max "
                "difference to the grid (mm) | mean displacement (mm) |", "|---|---|---|---|---|---|---|"]
        for name, c in r["checks"].items():
            if c.get("ok"):
                out.append(f"| {name} | {c['chest_wall_shape']} | {c['element_mm']:g} | {c['c1_pa']:.0f} | "
                           f"{_fmt(c['ct_pa_per_m'], '.3g')} | "
                           f"{c['mean_difference_mm']:.2f} / {c['max_difference_mm']:.2f} | "
                           f"{c['mean_displacement_mm']:.1f} |")
            else:
                out.append(f"| {name} | {c['chest_wall_shape']} | {c['element_mm']:g} | {c['c1_pa']:.0f} | "
                           f"{_fmt(c['ct_pa_per_m'], '.3g')} | failed: {c.get('error', '')[:80]} | |")
    out += ["", "## Figures", ""] + [f"![{what}]({name})" for name, what in FIGURES.items()]
    out += ["", f"Wall time {r['wall_s']:.0f} s.", ""]
    return "\n".join(out)
