"""The report of a mammogram diagnosis: summary.json, report.md, images.npz and figures."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..results import strict_json
from .chain import PARAMETERS, grey_map

__all__ = ["FIGURES", "write_mammogram_report", "mammogram_figures", "report_markdown", "rounds_table",
           "measures_table", "round_verdict"]

#: The figures a report draws (file name -> what it shows).
FIGURES = {
    "images.png": "the measured mammogram beside the baseline and the final pseudo X-ray (grey-mapped)",
    "residual.png": "measured minus model, baseline and final, on one colour scale (the whole breast)",
    "thickness.png": "measured compressed thickness, the mesh's projected path length, and their difference",
}


def _images(model, diag) -> dict:
    case = model.case
    out = {"measured": case.mammogram, "mask": case.mask.astype(np.uint8), "held": diag.split.held.astype(np.uint8)}
    for k, p in (("baseline", diag.baseline), ("final", diag.final)):
        y, body = model.image(p)
        a, b = grey_map(y, case.mammogram, diag.split.fit)
        out[k] = np.where(body, a + b * y, 0.0)
        out[f"residual_{k}"] = diag.residual_baseline if k == "baseline" else diag.residual_final
        out[f"path_{k}_mm"] = model.paths(p)[0]
    if case.thickness_mm is not None:
        out["thickness_mm"] = case.thickness_mm
    return out


def mammogram_figures(images: dict, out, *, title: str = "") -> list:
    """Draw :data:`FIGURES` from the arrays of ``images.npz`` into ``out``."""
    import matplotlib  # noqa: PLC0415  (only when figures are asked for)

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    mask = images["mask"].astype(bool)
    files = []
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    crop = (slice(max(rows[0] - 5, 0), rows[-1] + 6), slice(max(cols[0] - 5, 0), cols[-1] + 6))

    def masked(a):
        return np.where(mask, a, np.nan)[crop]

    def subplots(n):
        return plt.subplots(1, n, figsize=(3.6 * n + 0.8, 4.6), layout="constrained")

    def save(fig, name):
        files.append(out / name)
        fig.savefig(files[-1], dpi=110)
        plt.close(fig)

    m = images["measured"][mask]
    lo, hi = np.percentile(m, [1, 99])
    fig, ax = subplots(3)
    for a, k in zip(ax, ("measured", "baseline", "final")):
        a.imshow(masked(images[k]), cmap="gray", vmin=lo, vmax=hi)
        a.set_title(k if k == "measured" else f"{k} pseudo X-ray")
        a.set_axis_off()
    if title:
        fig.suptitle(title, fontsize=9)
    save(fig, "images.png")

    rb, rf = masked(images["residual_baseline"]), masked(images["residual_final"])
    lim = float(np.nanpercentile(np.abs(rb), 98))
    fig, ax = subplots(2)
    for a, r, k in zip(ax, (rb, rf), ("baseline", "final")):
        im = a.imshow(r, cmap="RdBu_r", vmin=-lim, vmax=lim)
        a.set_title(f"measured - {k} (RMS {np.sqrt(np.nanmean(r ** 2)):.0f})")
        a.set_axis_off()
    fig.colorbar(im, ax=ax, shrink=0.8, label="grey value")
    save(fig, "residual.png")

    if "thickness_mm" in images:
        t, p = masked(images["thickness_mm"]), masked(images["path_final_mm"])
        fig, ax = subplots(3)
        vmin, vmax = np.nanpercentile(t, [1, 99.5])
        for a, v, k in zip(ax[:2], (t, p), ("measured thickness (mm)", "mesh path length, final (mm)")):
            im = a.imshow(v, vmin=vmin, vmax=vmax)
            a.set_title(k)
            a.set_axis_off()
            fig.colorbar(im, ax=a, shrink=0.8)
        d = p - t
        lim = float(np.nanpercentile(np.abs(d), 98))
        im = ax[2].imshow(d, cmap="RdBu_r", vmin=-lim, vmax=lim)
        ax[2].set_title("path - measured thickness (mm)")
        ax[2].set_axis_off()
        fig.colorbar(im, ax=ax[2], shrink=0.8)
        save(fig, "thickness.png")
    return files


def _fmt(v, unit=""):
    return f"{v:.3g}{(' ' + unit) if unit else ''}"


def measures_table(result: dict) -> str:
    """Markdown table of the baseline and final measures."""
    m = result["measures"]
    rows = ["| model | NCC | NMI | held-out RMS | DICE | contour (mm) | thickness MAE inner / edge (mm) "
            "| key points (mm) |", "|---|---|---|---|---|---|---|---|"]
    for k in ("baseline", "final"):
        e = m[k]
        th = e.get("thickness")
        tcell = f"{th['inner']['mae_mm']:.2f} / {th['edge']['mae_mm']:.2f}" if th else "-"
        rows.append(f"| {k} | {e['image']['ncc']:.3f} | {e['image']['nmi']:.3f} | {e['heldout_rms']:.1f} | "
                    f"{e['outline']['dice']:.3f} | {e['outline']['contour_mm']:.2f} | {tcell} | "
                    f"{e['keypoints']['mean_mm']:.2f} |")
    return "\n".join(rows)


def round_verdict(row: dict, rnd: dict) -> str:
    """The row's verdict; of the candidates that pass the rule, only the round's largest gain is claimed.

    (Records written before the diagnosis marked the others say "claimed" for every passing row.)
    """
    if row["verdict"] == "claimed" and row["candidate"] != rnd["claimed"]:
        return f"passes, smaller gain than {rnd['claimed']}"
    return row["verdict"]


def rounds_table(result: dict) -> str:
    """Markdown table of every candidate fit, round by round."""
    rows = ["| round | candidate | estimate | held-out RMS | gain | p (test) | verdict |",
            "|---|---|---|---|---|---|---|"]
    for rnd in result["rounds"]:
        for row in rnd["rows"]:
            est = ", ".join(f"{k} = {_fmt(v, PARAMETERS[k][1])}" for k, v in row["estimate"].items())
            rows.append(f"| {rnd['round']} | {row['candidate']} | {est} | {row['heldout_rms']:.1f} | "
                        f"{row['gain']:+.1f} | {row['p']:.2g} ({row['test']}) | {round_verdict(row, rnd)} |")
    return "\n".join(rows)


def report_markdown(result: dict) -> str:
    m = result["measures"]
    fl = result["floor"]
    un = m["unexplained"]
    claimed = ", ".join(result["claimed"]) or "nothing"
    changed = {k: v for k, v in result["final"].items() if abs(v - result["baseline"].get(k, v)) > 1e-9}
    lines = [f"# X-ray chain and diagnosis: {result['case']['name']}", "",
             f"Claimed: **{claimed}** (held-out gain p = {result['gain_p']:.2g}, "
             f"{m['gain']['units']} held-out squares of {m['gain']['square_mm']:g} mm).", "",
             "## Measures", "", measures_table(result), "",
             "Held-out RMS: grey values on the held-out squares, the grey map fitted on the training squares.", "",
             "## Rounds", "", rounds_table(result), "",
             f"Floor: {fl['split_spread']:.2f} grey values (the spread of the baseline's held-out RMS over four "
             f"checkerboards); pixel noise {fl['noise_sd']:.1f}.", "",
             "## Final model", ""]
    for k, v in changed.items():
        lines.append(f"- {k} = {_fmt(v, PARAMETERS[k][1])} ({PARAMETERS[k][0]}; baseline "
                     f"{_fmt(result['baseline'][k], PARAMETERS[k][1])})")
    lines += ["", "## What is left", "",
              f"Unexplained: held-out RMS {un['heldout_rms']:.1f} grey values, {un['ratio_to_noise']:.1f} x the "
              "pixel noise.", ""]
    for reg, v in m["final"]["regions"].items():
        lines.append(f"- {reg}: mean {v['mean']:+.1f}, RMS {v['rms']:.1f} ({v['pixels']} pixels)")
    conf = result["identifiability"].get("confounded", [])
    lines += ["", "## Identifiability", ""]
    if conf:
        lines += [f"- {c['a']} and {c['b']} are not separable from these pixels (correlation "
                  f"{c['correlation']:+.2f})" for c in conf]
    else:
        lines.append("No pair of the final model's parameters correlates beyond 0.9.")
    lines.append("")
    lines += [f"![{k}]({k}): {v}" for k, v in FIGURES.items()]
    return "\n".join(lines) + "\n"


def write_mammogram_report(result: dict, model, diag, out) -> list:
    """``summary.json``, ``report.md``, ``images.npz`` and the figures into ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(strict_json(result), encoding="utf-8")
    images = _images(model, diag)
    np.savez_compressed(out / "images.npz", **images)
    files = mammogram_figures(images, out, title=f"{result['case']['name']}: claimed "
                              f"{', '.join(result['claimed']) or 'nothing'}")
    (out / "report.md").write_text(report_markdown(result), encoding="utf-8")
    return [out / "summary.json", out / "report.md", out / "images.npz", *files]
