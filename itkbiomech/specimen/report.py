"""The report of a compression-test diagnosis: summary.json, report.md and figures."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np

from ..errors import InputError, SolverError
from .diagnosis import SpecimenDiagnosis
from .fit import predict_kpa
from .model import BONDED_MU, compress

#: The files a report writes (a previous report is refused unless replaced).
FILES = ("summary.json", "report.md", "curves.png", "residuals.png", "shape.png")


def fe_check(diag: SpecimenDiagnosis, which: str = "final") -> dict:
    """FE compression of the cylinder with a model of the diagnosis, against its curve.

    The frictionless FE solution is the homogeneous one; with friction the
    FE force is the truth the ratio model approximates. Returns the FE
    curve, the model's prediction, their largest relative difference beyond
    5 % strain and the deformed nodes (for the shape figure).
    """
    ev = diag.final if which == "final" else diag.baseline
    s = sorted(ev.fits)[0]
    model = ev.fits[s].model
    c = diag.curves[s]
    travel = float(c.strain[-1]) * c.specimen.height_mm
    try:
        curve = compress(c.specimen, model.material(), travel, mu=model.mu, settings=diag.settings.fe)
    except SolverError as err:
        return {"series": s, "status": "failed", "reason": str(err)}
    e = curve.compression_mm / c.specimen.height_mm
    fe_kpa = curve.force_n / c.specimen.area_mm2 * 1e3
    pred = predict_kpa(model, e, c.specimen.height_mm, ev.ratios.get(s))
    far = e > 0.05
    dev = float(np.max(np.abs(fe_kpa[far] / pred[far] - 1.0))) if far.any() else math.nan
    return {"series": s, "status": "ok" if curve.converged else "stopped", "mu": model.mu,
            "reached_strain": float(e[-1]), "max_relative_difference": dev, "wall_s": curve.wall_s,
            "dofs": curve.dofs, "strain": e.tolist(), "fe_kpa": fe_kpa.tolist(), "model_kpa": pred.tolist(),
            "_curve": curve}


def write_specimen_report(diag: SpecimenDiagnosis, out, *, replace: bool = False, fe: bool = True,
                          command: str = "") -> dict:
    """Write ``summary.json``, ``report.md`` and the figures of a diagnosis to ``out``.

    Returns the summary. A folder holding a previous report is refused
    unless ``replace``.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    old = [f for f in FILES if (out / f).exists()]
    if old and not replace:
        raise InputError(f"{out} holds a previous report ({', '.join(old)}); give another folder or replace it "
                         f"(--force)")
    summary = diag.to_json()
    checks = {}
    if fe:
        for which in ("baseline", "final"):
            checks[which] = fe_check(diag, which)
    summary["fe_checks"] = {k: {kk: vv for kk, vv in v.items() if not kk.startswith("_")} for k, v in checks.items()}
    summary["command"] = command
    tmp = out / ".summary.json.tmp"
    tmp.write_text(json.dumps(summary, indent=1, default=_json_default))
    _figures(diag, out, checks)
    (out / "report.md").write_text(_markdown(diag, summary))
    shutil.move(tmp, out / "summary.json")
    return summary


def _json_default(v):
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    raise TypeError(f"not JSON: {type(v).__name__}")


def _figures(diag: SpecimenDiagnosis, out: Path, checks: dict) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    series = sorted(diag.curves)
    fig, axes = plt.subplots(1, len(series), figsize=(5.5 * len(series), 4.2), squeeze=False)
    for ax, o in zip(axes[0], series):
        c = diag.curves[o]
        ax.fill_between(c.strain, c.stress_kpa - 2 * c.spread_kpa, c.stress_kpa + 2 * c.spread_kpa, color="0.85",
                        label="measured, mean +- 2 sd of the tests")
        ax.plot(c.strain, c.stress_kpa, "k-", lw=1.5, label=f"measured series {o} ({c.n_tests} tests)")
        for ev, style, label in ((diag.baseline, "C3--", "baseline"), (diag.final, "C0-", "final")):
            for s in ev.fits:
                if s == o:
                    continue
                pred = predict_kpa(ev.fits[s].model, c.strain, c.specimen.height_mm, ev.ratios.get(s))
                ax.plot(c.strain, pred, style, lw=1.2,
                        label=f"{label} {ev.fits[s].model.variant}, fitted on {s} (held out)")
        ax.set_xlabel("engineering compressive strain")
        ax.set_ylabel("nominal stress (kPa)")
        ax.set_title(f"{diag.name}: series {o}")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "curves.png", dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6.5, 4))
    for ev, style in ((diag.baseline, "--"), (diag.final, "-")):
        for k, r in sorted(ev.heldout.items()):
            o = k.split("->")[1]
            ax.plot(diag.curves[o].strain[1:], r, style, lw=1.2, label=f"{ev.name}: fit {k}")
    ax.axhline(0.0, color="k", lw=0.5)
    ax.set_xlabel("engineering compressive strain")
    ax.set_ylabel("held-out residual, model - measured (kPa)")
    ax.set_title(f"{diag.name}: held-out residual against strain")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "residuals.png", dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6.5, 4))
    chk = checks.get("final", {})
    curve = chk.get("_curve")
    if curve is not None:
        mesh = curve.mesh
        x = curve.positions_mm
        on = np.abs(mesh.nodes[:, 1]) < 1e-12
        faces = mesh.boundary_faces()
        sec = faces[np.all(on[faces], axis=1)]
        for sx in (1, -1):
            for sz in (1, -1):
                for f in sec:
                    q = x[np.r_[f, f[0]]]
                    ax.plot(sx * q[:, 0], sz * q[:, 2], "C0-", lw=0.4)
        R = 0.5 * diag.curves[chk["series"]].specimen.diameter_mm
        H = diag.curves[chk["series"]].specimen.height_mm
        ax.plot([-R, R, R, -R, -R], [-H / 2, -H / 2, H / 2, H / 2, -H / 2], "k:", lw=0.8, label="reference")
        ax.set_aspect("equal")
        friction = "bonded" if chk["mu"] >= BONDED_MU else ("frictionless" if chk["mu"] == 0 else
                                                              f"mu = {chk['mu']:g}")
        ax.set_title(f"{diag.name}: FE section at strain {chk['reached_strain']:.2f}, final model, {friction}")
        ax.set_xlabel("x (mm)")
        ax.set_ylabel("z (mm)")
        ax.legend(fontsize=7)
    else:
        ax.text(0.5, 0.5, "no FE run", ha="center")
    fig.tight_layout()
    fig.savefig(out / "shape.png", dpi=110)
    plt.close(fig)


def _markdown(diag: SpecimenDiagnosis, summary: dict) -> str:
    lines = [f"# Compression-test diagnosis: {diag.name}", ""]
    lines += ["Series: " + ", ".join(f"{s} ({c.n_tests} tests, to strain {c.strain[-1]:.2f})"
                                      for s, c in diag.curves.items()),
              f"peak stress {diag.peak_kpa:.2f} kPa.", ""]
    lines += ["Each model is fitted on one series (casting) and predicts the other; the held-out RMS is over "
              "both directions. A claim needs a held-out gain of at least "
              f"{diag.settings.min_gain:.0%}, a one-sided Wilcoxon signed-rank p < {diag.settings.alpha:g} "
              f"over {diag.settings.n_bins} strain bins per direction, and an AIC drop above "
              f"{diag.settings.min_aic_drop:g} in each fit.", ""]
    lines += [f"- baseline (neo-Hookean fitted to {diag.settings.small_strain:.0%} strain, frictionless): "
              f"held-out RMS {diag.baseline.heldout_rms_kpa:.3f} kPa",
              f"- claimed: {', '.join(c['name'] for c in diag.claimed) or 'nothing'}",
              f"- final: held-out RMS {diag.final.heldout_rms_kpa:.3f} kPa, p = {diag.p_value:.2g} against the "
              f"baseline", ""]
    lines += ["![curves](curves.png)", "", "![residuals](residuals.png)", "", "![shape](shape.png)", ""]
    for rg in summary.get("rungs", []):
        lines += [f"## Rung {rg['rung']} (current: {rg['current']}, held-out "
                  f"{rg['current_heldout_rms_kpa']:.3f} kPa)", "",
                  "| candidate | held-out RMS (kPa) | gain | p | AIC drop | claimed | notes |", "|---|---|---|---|---|---|---|"]
        for c in rg["candidates"]:
            mark = "yes" if c["name"] == rg["claimed"] else ("passes" if c["passes"] else "")
            lines.append(f"| {c['name']} | {c['heldout_rms_kpa']:.3f} | {c['gain']:+.0%} | {c['p_value']:.2g} | "
                         f"{c['aic_drop']:.1f} | {mark} | {'; '.join(c['notes'])} |")
        lines.append("")
    fin = summary["final"]
    lines += ["## Final parameters", "",
              "Per series, and over the single tests (mean +- 1.96 sd: the spread of tests and castings).", "",
              "| parameter | " + " | ".join(f"series {s}" for s in sorted(fin["per_series"])) + " | tests |",
              "|---|" + "---|" * (len(fin["per_series"]) + 1)]
    for i, n in enumerate(fin["parameter_names"]):
        if n == "mu":
            continue
        vals = [fin["per_series"][s]["parameters"][i] if i < len(fin["per_series"][s]["parameters"]) else
                math.nan for s in sorted(fin["per_series"])]
        iv = fin["intervals"].get(n, {})
        lines.append(f"| {n} | " + " | ".join(f"{v:.4g}" for v in vals)
                     + f" | {iv.get('mean', math.nan):.4g} [{iv.get('low', math.nan):.4g}, "
                       f"{iv.get('high', math.nan):.4g}] |")
    lines += ["", "Stress-like parameters in kPa; the conventions are those of `itkbiomech.mechanics.LAWS`.", ""]
    for which, chk in summary.get("fe_checks", {}).items():
        if chk.get("status") == "failed":
            lines.append(f"- FE check of the {which} model: failed ({chk['reason']})")
        else:
            lines.append(f"- FE check of the {which} model (cylinder, {chk['dofs']} DOFs, {chk['wall_s']:.1f} s): "
                         f"reached strain {chk['reached_strain']:.3f}; largest difference from the model's curve "
                         f"beyond 5 % strain {chk['max_relative_difference']:.2%}")
    lines.append("")
    if summary.get("command"):
        lines += [f"Made by `{summary['command']}`.", ""]
    return "\n".join(lines)


__all__ = ["write_specimen_report", "fe_check", "FILES"]
