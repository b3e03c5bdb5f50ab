"""Measured diagnoses as Markdown tables, generated from their ``summary.json`` (and the phantom's truth).

A *record* is the compact, JSON-able extract of one diagnosis that a results
page needs (:func:`diagnosis_record`); :func:`diagnosis_table` renders
records as the table the ``docs/`` pages show, so that the numbers there are
generated, never retyped. ``docs/tables.py`` is the command-line front.
"""

from __future__ import annotations

from ..mammogram.report import measures_table as mammogram_measures_table
from ..mammogram.report import rounds_table as mammogram_rounds_table
from ..population.report import models_table, rounds_table

__all__ = ["diagnosis_record", "diagnosis_table", "TABLE_COLUMNS", "prone_supine_record", "prone_supine_table"]

#: The columns of :func:`diagnosis_table`.
TABLE_COLUMNS = ("study", "hidden effect (truth)", "claimed, estimate", "block matching, baseline -> final",
                 "floors: noise / discretisation / model error; threshold", "time", "command, commit")


#: How a parameter of a cause or a truth is named in a table.
_LABELS = {"ct": "CT", "chest_wall_ct": "CT", "plate_ct": "plate CT", "c1_factor": "C1 x", "plate_mu": "mu"}


def _parameters(params: dict) -> str:
    parts = []
    for k, v in sorted(params.items()):
        if isinstance(v, float) and k.endswith("_pa_per_m"):
            name = k[:-len("_pa_per_m")]
            parts.append(f"{_LABELS.get(name, name)} {v / 1e3:.1f} kPa/m")
        elif isinstance(v, float):
            label = _LABELS.get(k, k.replace("_", " ") + " ")
            parts.append(f"{label}{v:.3g}")
        elif isinstance(v, (list, tuple)) and all(isinstance(x, (int, float)) for x in v):
            parts.append(f"{k.replace('_', ' ')} ({', '.join(f'{x:.3g}' for x in v)})")
        else:
            parts.append(f"{k.replace('_', ' ')} {v}")
    return ", ".join(parts)


def diagnosis_record(summary: dict, truth: dict | None = None, *, command: str = "", version: str = "") -> dict:
    """The extract of one diagnosis that a results table needs.

    Parameters
    ----------
    summary : dict
        A diagnosis' ``summary.json``.
    truth : dict, optional
        The phantom's ``truth/truth.json`` (hidden effects and their
        parameters); None for a study without a known truth.
    command, version : str
        The command that produced the diagnosis and the commit it ran at,
        kept with the numbers.
    """
    if summary.get("status") != "complete":
        raise ValueError(f"diagnosis of {summary.get('study')!r} is not complete (status {summary.get('status')!r})")
    claimed = [{"effect": c["effect"], "parameters": c["parameters"]} for c in summary["causes"] if c["claimed"]]
    bm = (summary.get("gain") or {}).get("block_matching")
    models = summary["models"]
    rounds = summary.get("rounds") or []
    return {
        "study": summary["study"], "command": command, "version": version,
        "truth": None if truth is None else {"effects": list(truth["effects"]), "parameters": truth["parameters"]},
        "claimed": claimed,
        # the paired test's means (blocks valid in both models), as the CLI prints them; the
        # models' own means where nothing joined the baseline
        "block_matching": ({"baseline_mm": bm["baseline_mean_mm"], "final_mm": bm["model_mean_mm"], "p": bm["p"],
                            "n": bm["n"]} if bm is not None else
                           {"baseline_mm": models[0]["block_matching"]["mean_mm"],
                            "final_mm": models[-1]["block_matching"]["mean_mm"], "p": None, "n": None}),
        "noise_floor_mm": summary["noise_floor_mm"],
        "discretisation_floor_mm": summary["discretisation_floor"]["mean_mm"],
        "threshold_mm": rounds[0]["threshold_mm"] if rounds else None,
        # round 1's model-error floor (diagnoses since the floor joined the claim rule)
        "model_error_floor_mm": ((rounds[0].get("model_error_floor") or {}).get("mm") if rounds else None),
        "unexplained": ({k: summary["unexplained"][k] for k in ("verdict", "mean_mm", "excess_mm")}
                        if summary.get("unexplained") else None),
        "seconds": summary["seconds"],
    }


def _mm(v) -> str:
    return "-" if v is None else f"{v:.2f}"


def diagnosis_table(records) -> str:
    """A Markdown table of diagnosis records (:func:`diagnosis_record`), one row each."""
    lines = ["| " + " | ".join(TABLE_COLUMNS) + " |", "|" + "---|" * len(TABLE_COLUMNS)]
    for r in records:
        t = r.get("truth")
        hidden = "-" if t is None else (
            "+".join(t["effects"]) + (f" ({_parameters(t['parameters'])})" if t["parameters"] else ""))
        claimed = "; ".join(f"{c['effect']}" + (f", {_parameters(c['parameters'])}" if c["parameters"] else "")
                            for c in r["claimed"]) or "nothing"
        b = r["block_matching"]
        gain = f"{b['baseline_mm']:.2f} -> {b['final_mm']:.2f} mm"
        if b["p"] is not None:
            gain += f" (p = {b['p']:.2g}, n = {b['n']})"
        floors = (f"{_mm(r['noise_floor_mm'])} / {_mm(r['discretisation_floor_mm'])} / "
                  f"{_mm(r.get('model_error_floor_mm'))}; {_mm(r['threshold_mm'])} mm")
        run = f"`{r['command']}`" if r.get("command") else "-"
        if r.get("version"):
            run += f" at {r['version']}"
        lines.append(f"| {r['study']} | {hidden} | {claimed} | {gain} | {floors} | {r['seconds']:.0f} s | {run} |")
    return "\n".join(lines)


# --------------------------------------------------------------------------
# validate silicone: one row per phantom, next to the authors' fits
# --------------------------------------------------------------------------

#: The columns of :func:`silicone_table`.
SILICONE_COLUMNS = ("phantom", "peak (kPa)", "baseline held-out RMS (kPa)", "claimed", "final law, parameters",
                    "final held-out RMS (kPa)", "p", "authors' best (AIC), S (kPa)",
                    "authors' fits read back: RMS / S", "plate friction (last rung)", "time (s)")


def silicone_record(out: dict, *, command: str = "", version: str = "") -> dict:
    """The extract of a ``validate silicone`` JSON that the docs table needs."""
    rows = []
    for r in out["phantoms"]:
        a = r.get("authors") or {}
        rows.append({"name": r["name"], "peak_kpa": r["peak_kpa"], "baseline": r["baseline"],
                     "refit": r.get("refit"), "claimed": r["claimed"],
                     "claims": [{k: c[k] for k in ("name", "heldout_rms_kpa", "gain", "p_value", "aic_drop", "notes")}
                                for c in r["claims"]],
                     "final": {k: r["final"][k] for k in ("law", "parameters", "parameter_names", "mu",
                                                          "heldout_rms_kpa", "intervals")},
                     "p_value": r["p_value"], "wall_s": r["wall_s"], "fe_checks": r.get("fe_checks"),
                     "friction": _friction_verdict(r),
                     "authors": {"best_by_aic": a.get("best_by_aic"), "best_S_kpa": a.get("best_S_kpa"),
                                 "readback": _readback(a.get("fits") or {})}})
    return {"kind": "silicone", "command": command, "version": version, "wall_s": out["wall_s"], "phantoms": rows}


def _readback(fits: dict):
    """The range of RMS / S over the authors' fits (our closed forms, their parameters, the mean curve)."""
    r = [f["rms_kpa"] / f["authors_S_kpa"] for f in fits.values() if f.get("authors_S_kpa")]
    return [min(r), max(r)] if r else None


def _friction_verdict(row: dict) -> str:
    """What the last rung that tried it said of the plates' friction, in a few words."""
    for rung in reversed(row.get("rungs", [])):
        for c in rung["candidates"]:
            if c["name"] != "plate_friction":
                continue
            if c["passes"]:
                return "claimed" if c["name"] == rung["claimed"] else "passes, not claimed"
            notes = " ".join(c["notes"])
            if "fits worse than frictionless" in notes:
                return f"fits worse (held-out {c['gain']:+.0%})"
            if "not identifiable" in notes:
                return f"not identifiable (held-out {c['gain']:+.0%})"
            return f"held-out {c['gain']:+.0%}"
    return "not tried"


def silicone_table(record: dict) -> str:
    """The ``validate silicone`` table of a :func:`silicone_record`."""
    lines = ["| " + " | ".join(SILICONE_COLUMNS) + " |", "|" + "---|" * len(SILICONE_COLUMNS)]
    for r in record["phantoms"]:
        f = r["final"]
        params = ", ".join(f"{n} {v:.3g}" for n, v in zip(f["parameter_names"], f["parameters"]) if n != "mu")
        if f.get("mu"):
            params += ", bonded plates" if f["mu"] >= 10 else f", mu {f['mu']:g}"
        a = r["authors"]
        authors = f"{a['best_by_aic']}, {a['best_S_kpa']:.3f}" if a.get("best_by_aic") else "-"
        rb = a.get("readback")
        readback = f"{rb[0]:.2f} - {rb[1]:.2f}" if rb else "-"
        lines.append(f"| {r['name']} | {r['peak_kpa']:.1f} | {r['baseline']['heldout_rms_kpa']:.3f} | "
                     f"{', '.join(c['name'] for c in r['claims']) or 'nothing'} | {f['law']}: {params} | "
                     f"{f['heldout_rms_kpa']:.3f} | {r['p_value']:.2g} | {authors} | {readback} | {r['friction']} | "
                     f"{r['wall_s']:.0f} |")
    checks = [r["fe_checks"] for r in record["phantoms"] if r.get("fe_checks")]
    if checks:
        def span(which, key):
            v = [c[which][key] for c in checks if which in c and c[which].get(key) is not None]
            return f"{min(v):.3g} - {max(v):.3g}" if v else "-"
        lines.append("")
        lines.append(f"FE checks of the {len(checks)} reports (the eighth cylinder, frictionless unless claimed): the "
                     f"baseline's neo-Hookean compression reached strain {span('baseline', 'reached_strain')} "
                     f"(largest difference from its closed form beyond 5 % strain "
                     f"{span('baseline', 'max_relative_difference')}); the final model's reached "
                     f"{span('final', 'reached_strain')} (difference {span('final', 'max_relative_difference')}).")
    lines.append("")
    lines.append(f"Made by `{record['command']}` at commit {record['version']} "
                 f"({record['wall_s'] / 60:.1f} min for the {len(record['phantoms'])} phantoms on 2 cores).")
    return "\n".join(lines)


__all__ += ["silicone_record", "silicone_table", "SILICONE_COLUMNS"]


#: The keys of a ``validate prone-supine`` JSON that its record keeps (the figures are drawn from them too).
PRONE_SUPINE_KEYS = ("volunteers", "landmarks", "baseline", "claimed", "final", "measured", "heldout_p", "floor_mm",
                     "heldout", "rounds", "unexplained", "identifiability", "twins", "checks", "not_tried",
                     "landmark_table", "wall_s")


def prone_supine_record(out: dict, *, command: str = "", version: str = "") -> dict:
    """The extract of a ``validate prone-supine`` JSON that the docs page needs: its table and its figures."""
    missing = [k for k in PRONE_SUPINE_KEYS if k not in out]
    if missing:
        raise ValueError(f"not a validate prone-supine output: missing {missing}")
    rec = {k: out[k] for k in PRONE_SUPINE_KEYS}
    rec["grid_usable"] = {s: [g["usable"], g["total"]] for s, g in out["grid"].items()}
    return {"kind": "prone-supine", "command": command, "version": version, **rec}


def prone_supine_table(record: dict) -> str:
    """The ``validate prone-supine`` tables of a :func:`prone_supine_record`: the models, then the rounds."""
    lines = models_table(record) + [""] + rounds_table(record)
    u = record["unexplained"]
    p = record["heldout_p"]
    lines += ["", f"Claimed: {', '.join(record['claimed']) or 'nothing'}"
              + (f" (held-out, baseline against final: p = {p:.2g}, {record['heldout']['test']})" if p is not None
                 else "") + f". Claim floor: the data's median rib-cage alignment error, {record['floor_mm']:.1f} mm. "
              f"Left unexplained: {u['mean_error_mm']:.1f} mm mean error ({u['times_floor']:.1f} x the floor), "
              f"mean residual lateral {u['mean_residual_mm']['lateral']:+.1f}, posterior "
              f"{u['mean_residual_mm']['posterior']:+.1f}, superior {u['mean_residual_mm']['superior']:+.1f} mm.", "",
              f"Made by `{record['command']}` at commit {record['version']} ({record['wall_s'] / 60:.1f} min on 2 cores; "
              + ", ".join(f"{s} twin {u_}/{t} grid solves usable" for s, (u_, t) in record["grid_usable"].items())
              + ")."]
    return "\n".join(lines)


DIGIBREAST_KEYS = ("dice", "contour_mm", "thickness_mae_mm", "keypoints_mm", "ncc_baseline", "ncc_final", "claimed",
                   "gain_p", "wall_s", "claims", "rounds", "measures", "floor", "identifiability", "baseline", "final",
                   "placement", "case", "checks")


def digibreast_record(out: dict, *, command: str = "", version: str = "") -> dict:
    """The extract of a ``validate digibreast`` JSON that the docs page needs."""
    missing = [k for k in DIGIBREAST_KEYS if k not in out and k != "checks"]
    if missing:
        raise ValueError(f"not a validate digibreast output: missing {missing}")
    return {"kind": "digibreast", "command": command, "version": version,
            **{k: out[k] for k in DIGIBREAST_KEYS if k in out}}


def digibreast_table(record: dict) -> str:
    """The ``validate digibreast`` tables of a :func:`digibreast_record`: the measures, then the rounds."""
    m = record["measures"]
    lines = [mammogram_measures_table(record), "", mammogram_rounds_table(record), ""]
    alts = "; ".join(f"{c['candidate']} (alternatives: {', '.join(c['alternatives'])})" if c["alternatives"]
                     else c["candidate"] for c in record["claims"])
    conf = ", ".join(f"{c['a']} / {c['b']} ({c['correlation']:+.2f})"
                     for c in record["identifiability"].get("confounded", []))
    u = m["unexplained"]
    lines.append(f"Claimed: {alts or 'nothing'}; held-out gain, baseline against final: p = {record['gain_p']:.2g} "
                 f"({m['gain']['test']}, {m['gain']['units']} squares of {m['gain']['square_mm']:g} mm). Claim "
                 f"floor: {record['floor']['split_spread']:.1f} grey values (the baseline's held-out RMS over four "
                 f"checkerboards). Left unexplained: {u['heldout_rms']:.1f} grey values, {u['ratio_to_noise']:.1f} x "
                 f"the pixel noise ({u['noise_sd']:.1f}). Not separable: {conf or 'none'}.")
    chk = (record.get("checks") or {}).get("projector")
    if chk:
        lines.append("")
        lines.append(f"Projector check: the exact tetrahedral path lengths against the voxel ray caster "
                     f"({chk['voxel_mm']:g} mm voxels) differ by {chk['mean_abs_difference_mm']:.3f} mm on average "
                     f"(95th percentile {chk['p95_abs_difference_mm']:.2f} mm) of {chk['mean_path_mm']:.1f} mm.")
    lines += ["", f"Made by `{record['command']}` at commit {record['version']} ({record['wall_s'] / 60:.1f} min "
                  "on 2 cores)."]
    return "\n".join(lines)


# ------------------------------------------------------------------ the registration ladder (docs/registration-ladder.md)
def ladder_record(summary: dict, *, name: str, command: str = "", version: str = "") -> dict:
    """The extract of an ``itkbiomech register`` summary.json that the docs page needs.

    ``name`` says which twin it is (a table row label).
    """
    if "table" not in summary or "targets" not in summary:
        raise ValueError("not the summary.json of `itkbiomech register`")
    worse = {h["hybrid"]: h["worse_in"] for t in summary["targets"] for h in t["hybrid_vs_fem"]}
    truth_worse = {h["hybrid"]: h.get("truth_worse_in") for t in summary["targets"] for h in t["hybrid_vs_fem"]}
    return {"kind": "register", "name": name, "command": command, "version": version,
            "seconds": summary["seconds"], "study": summary["study"],
            "models": {k: v["spec"] for k, v in summary["models"].items()},
            "rows": summary["table"],
            "chest_wall_bm": {r["name"]: r["block_matching_regions"]["chest_wall"] for r in summary["table"]},
            "hybrid_worse_in": worse, "hybrid_worse_in_truth": truth_worse}


def _order(rows, key) -> str:
    vals = [(r["name"], key(r)) for r in rows if key(r) is not None]
    return " < ".join(n for n, _ in sorted(vals, key=lambda t: t[1]))


def _ms_cell(d, scale=1.0, nd=2) -> str:
    if not d or d.get("mean") is None:
        return "-"
    return f"{scale * d['mean']:.{nd}f}" + (f" +- {scale * d['se']:.{nd}f}" if d.get("se") is not None else "")


def ladder_table(records) -> str:
    """One row per twin and method: block matching, CENT, SMAD, DICE, the truth error, folding, time; the commands."""
    lines = ["| twin | method | block matching mm | chest-wall layer mm | CENT mm | SMAD mm | DICE % | truth error mm "
             "| folded voxels | time s (elastix s) |", "|---|---|---|---|---|---|---|---|---|---|"]
    for rec in records:
        for r in rec["rows"]:
            t = f"{r['wall_s']:.0f}" + (f" ({r['elastix_s']:.0f})" if r.get("elastix_s") is not None else "")
            lines.append(f"| {rec['name']} | {r['name']} | {_ms_cell(r['block_matching'])} | "
                         f"{_ms_cell(rec['chest_wall_bm'].get(r['name']))} | {_ms_cell(r['cent_mm'])} | "
                         f"{_ms_cell(r['smad_mm'])} | {_ms_cell(r['dice'], 100.0, 1)} | "
                         f"{_mm(r.get('truth_mean_mm'))} | {r['folded_voxels']} | {t} |")
    lines.append("")
    lines += [f"- {rec['name']}: `{rec['command']}` at {rec['version']} ({rec['seconds']:.0f} s)" for rec in records]
    return "\n".join(lines)


def ladder_orders_table(records) -> str:
    """Each twin's methods ordered by block matching, by the lesions' CENT and by the truth error (smallest first)."""
    lines = ["| twin | by block matching | by CENT | by the truth error | FEM+FFD worse than FEM in (images) "
             "| (truth) |", "|---|---|---|---|---|---|"]

    def regions(d):
        return "; ".join(f"{k}: {', '.join(v) or 'no region'}" for k, v in d.items() if v is not None) or "-"

    for rec in records:
        rows = rec["rows"]
        lines.append(f"| {rec['name']} | {_order(rows, lambda r: r['block_matching']['mean'])} | "
                     f"{_order(rows, lambda r: r['cent_mm']['mean'])} | {_order(rows, lambda r: r.get('truth_mean_mm'))} "
                     f"| {regions(rec['hybrid_worse_in'])} | {regions(rec.get('hybrid_worse_in_truth') or {})} |")
    return "\n".join(lines)


def pose_table(record: dict) -> str:
    """The X-ray chain's pose estimation (examples/mri_to_mammogram.py --json): the tumour SMAD per stage."""
    t, r = record["truth"], record["recovered"]
    lines = [f"Truth: roll {t['roll_deg']:g} deg, yaw {t['yaw_deg']:g} deg, C1 {t['c1_pa']:g} Pa; recovered: roll "
             f"{r['roll_deg']:g} deg, yaw {r['yaw_deg']:.2f} deg.", "",
             "| stage | tumour SMAD mm |", "|---|---|"]
    lines += [f"| {k} | {v:.2f} |" for k, v in record["smad_mm"].items()]
    if record.get("c1_curve"):
        lines += ["", "The stiffness sweep at the recovered pose:", "", "| C1 Pa | NCC | tumour SMAD mm |",
                  "|---|---|---|"]
        lines += [f"| {c['c1_pa']:g} | {c['ncc']:.4f} | {c['smad_mm']:.2f} |" for c in record["c1_curve"]]
    lines.append("")
    lines.append(f"`{record.get('command', '')}` at {record.get('version', '')}.")
    return "\n".join(lines)


__all__ += ["ladder_record", "ladder_table", "ladder_orders_table", "pose_table"]
