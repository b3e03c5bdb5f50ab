"""The report of a registration ladder: report.md and its figures, from the summary and the in-memory rows."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..itk_adapters import image_grid
from .run import REGIONS, _stem

__all__ = ["write_ladder_report", "ladder_table", "lesions_table", "FIGURES"]

#: The figures of each target (file name pattern -> what it shows).
FIGURES = {
    "TARGET_images.png": "the target, then per method the warped source, a checkerboard of both and their "
                         "difference, on the axial slice through the body's centre",
    "TARGET_jacobian.png": "the Jacobian determinant of each method's transform on that slice (folded voxels, "
                           "det <= 0, in black)",
    "TARGET_hybrid_vs_fem.png": "FEM+FFD's block error minus FEM's (red: the FFD made it worse), and with a truth the "
                                "same for the truth error",
    "TARGET_METHOD_errors.png": "block-matching error vectors of one method over three orthogonal slices",
    "TARGET_truth_error.png": "with a truth: each method's distance from the true source point on the slice",
}


def _f(x, nd=2):
    return "-" if x is None or (isinstance(x, float) and not np.isfinite(x)) else f"{x:.{nd}f}"


def _ms(d, nd=2, scale=1.0):
    if not d or d.get("mean") is None:
        return "-"
    se = d.get("se")
    return f"{scale * d['mean']:.{nd}f} +- {scale * se:.{nd}f}" if se is not None else f"{scale * d['mean']:.{nd}f}"


def _p(p):
    return "-" if p is None else f"{p:.2g}"


def ladder_table(summary: dict) -> str:
    """The thesis-style table (tables 3 and 4) of a ladder's ``summary.json``, pooled over its targets."""
    truth = any("truth_mean_mm" in r for r in summary["table"])
    head = "| method | block matching mm (n) | CENT mm | SMAD mm | DICE % | folded voxels |" + \
        (" truth error mm |" if truth else "") + " time s (elastix s) |"
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in summary["table"]:
        bm = r["block_matching"]
        t = f"{r['wall_s']:.1f}" + (f" ({r['elastix_s']:.1f})" if r.get("elastix_s") is not None else "")
        lines.append(f"| {r['name']} | {_ms(bm)} ({bm['n']}) | {_ms(r['cent_mm'])} | {_ms(r['smad_mm'])} | "
                     f"{_ms(r['dice'], 1, 100.0)} | {r['folded_voxels']} |"
                     + (f" {_f(r.get('truth_mean_mm'))} |" if truth else "") + f" {t} |")
    return "\n".join(lines)


def lesions_table(summary: dict) -> str:
    """CENT, SMAD and DICE per lesion label (tissue) and method, pooled over the targets."""
    names = summary.get("tissues", {})
    lines = ["| method | lesion label | n | CENT mm | SMAD mm | DICE % |", "|---|---|---|---|---|---|"]
    for r in summary["table"]:
        for lab, m in r.get("by_label", {}).items():
            lines.append(f"| {r['name']} | {lab} ({names.get(lab, '?')}) | {m['cent_mm']['n']} | {_ms(m['cent_mm'])} | "
                         f"{_ms(m['smad_mm'])} | {_ms(m['dice'], 1, 100.0)} |")
    return "\n".join(lines)


def _comparisons_table(t) -> list:
    lines = ["| A | B | measure | n | mean A | mean B | test (why) | p |", "|---|---|---|---|---|---|---|---|"]
    for c in t["comparisons"]:
        items = [("block matching mm", c["block_matching"])]
        if c["lesions"]:
            items += [(k.replace("_mm", " mm").upper().replace(" MM", " mm"), v) for k, v in c["lesions"].items()]
        for what, v in items:
            lines.append(f"| {c['a']} | {c['b']} | {what} | {v['n']} | {_f(v.get('mean_a'), 3)} | "
                         f"{_f(v.get('mean_b'), 3)} | {v['test'] or '-'} ({v['why']}) | {_p(v['p'])} |")
    return lines


def _regions_table(t) -> list:
    lines = ["| method | " + " | ".join(f"{r} BM mm (n)" for r in REGIONS) + " | " +
             " | ".join(f"{r} folded" for r in REGIONS) + " |", "|---|" + "---|" * (2 * len(REGIONS))]
    for r in t["rows"]:
        reg = r["block_matching"]["regions"]
        lines.append(f"| {r['name']} | " + " | ".join(f"{_ms(reg[k])} ({reg[k]['n']})" for k in REGIONS) + " | " +
                     " | ".join(str(r["folding"]["regions"][k]) for k in REGIONS) + " |")
    return lines


def _hybrid_section(t) -> list:
    lines = []
    for h in t["hybrid_vs_fem"]:
        truth = any("truth_diff_mm" in v for v in h["regions"].values())
        where = ", ".join(h["worse_in"]) if h["worse_in"] else "nowhere"
        said = (f"; against the truth, worse in **{', '.join(h['truth_worse_in']) or 'nowhere'}** (mean truth "
                "error up by more than 0.1 mm, more than half the voxels worse)") if truth else ""
        lines += [f"{h['hybrid']} against {h['fem']}: by the images, worse in **{where}** (one-sided paired t-test "
                  f"on the region's independent blocks, p < alpha){said}.", "",
                  "| region | blocks | block error change mm | p worse | p better | folded FEM / FEM+FFD |"
                  + (" truth error change mm | voxels worse | truth verdict |" if truth else "") + " verdict |",
                  "|---|---|---|---|---|---|" + ("---|---|---|" if truth else "") + "---|"]
        for k, v in h["regions"].items():
            lines.append(f"| {k} | {v['blocks']} | {_f(v['block_diff_mm'], 3)} | {_p(v['p_worse'])} | "
                         f"{_p(v['p_better'])} | {v['folded_voxels_fem']} / {v['folded_voxels_hybrid']} |"
                         + (f" {_f(v.get('truth_diff_mm'), 3)} | "
                            f"{_f(100 * v['truth_worse_fraction'] if v.get('truth_worse_fraction') is not None else None, 0)} % | "
                            f"{v.get('truth_verdict', '-')} |" if truth else "") + f" {v['verdict']} |")
        lines.append("")
    return lines


def _markdown(summary: dict, figures: dict) -> str:
    s = summary
    lines = [f"# Registration ladder: {s['study']}", "",
             f"Study `{s['root']}`; methods {', '.join(s['methods'])}; {s['seconds']:.0f} s.", ""]
    if s["models"]:
        lines += ["## FE models", ""]
        for k, m in s["models"].items():
            lines.append(f"- **{k}**: {m['source']}; `{m['spec']}`")
        if s["mesh"]:
            lines.append(f"- mesh: {s['mesh']['elements']} hexahedra of {s['mesh']['element_mm']:g} mm, "
                         f"{s['mesh']['dofs']} DOFs")
        lines.append("")
    st = s["settings"]
    lines += ["## The ladder (all targets)", "",
              f"FFD alone: elastix stages {', '.join(st['ffd_stages'])}; FEM+FFD: the FE field as elastix's external "
              f"initial transform, then {', '.join(st['hybrid_stages'])}. Block matching of the target against the "
              "warped source (mean +- SE over the blocks); CENT, SMAD, DICE per landmarked lesion (mean +- SE over "
              "the lesions); folded voxels: Jacobian determinant <= 0 inside the target body and the method's warped "
              "source body. Time: wall-clock of the method, the FE solve included, elastix's own time (its "
              "resolutions and the saving of its results, from its log) in brackets.", "",
              ladder_table(s), ""]
    if any(r.get("by_label") for r in s["table"]):
        lines += ["Per lesion label:", "", lesions_table(s), ""]
    if s["warnings"]:
        lines += ["## Warnings", ""] + [f"- {w}" for w in s["warnings"]] + [""]
    for t in s["targets"]:
        lines += [f"## Target `{t['target']}`", "", f"Blocks of {t['block_mm']:g} mm. Regions: the "
                  f"{st['wall_layer_mm']:g} mm chest-wall layer, the {st['skin_layer_mm']:g} mm skin layer, the "
                  "interior.", ""]
        lines += _regions_table(t) + [""]
        if t["comparisons"]:
            lines += ["### Paired tests between the methods", "",
                      "On the independent blocks valid in every method, and on the lesions found in both (the test "
                      "is chosen by Shapiro-Wilk on the paired differences).", ""]
            lines += _comparisons_table(t) + [""]
        if t["hybrid_vs_fem"]:
            lines += ["### Where FEM+FFD is worse than FEM", ""] + _hybrid_section(t)
        lines += ["### Files", "", "| method | transform | field (+ mask) | warped | Jacobian |", "|---|---|---|---|---|"]
        for r in t["rows"]:
            f = r["files"]
            lines.append(f"| {r['name']} | `{f['transform']}` | `{f['field']}` | `{f['warped']}` | `{f['jacobian']}` |")
        lines.append("")
        for name in figures.get(t["target"], []):
            lines += [f"![{name}]({name})", ""]
    return "\n".join(lines)


def write_ladder_report(summary: dict, per_target: list, targets: list, out) -> dict:
    """Draw the figures (:data:`FIGURES`) and write ``report.md``; returns ``{target: [figure files]}``."""
    out = Path(out)
    figures = {}
    for t, td in zip(per_target, targets):
        figures[td.name] = _target_figures(t, td, out)
    (out / "report.md").write_text(_markdown(summary, figures) + "\n")
    return figures


def _slice_index(mask) -> int:
    zs = np.flatnonzero(mask.any(axis=(1, 2)))
    return int(np.rint(np.mean(zs))) if zs.size else mask.shape[0] // 2


def _target_figures(t, td, out: Path) -> list:  # noqa: C901 (one block per figure)
    import itk
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    rows = t["rows"]
    grid = image_grid(td.image)
    k = _slice_index(td.mask)
    fixed = itk.array_from_image(td.image)[k]
    lo, hi = np.percentile(fixed, [1, 99.5])
    ext = _extent(grid)
    files = []

    def save(fig, name):
        fig.savefig(out / name, dpi=90)
        plt.close(fig)
        files.append(name)

    # images: warped, checkerboard, difference
    fig, axes = plt.subplots(len(rows), 3, figsize=(11, 3.3 * len(rows) + 0.4), layout="constrained", squeeze=False)
    tile = max(1, int(round(10.0 / float(grid.spacing[0]))))
    yy, xx = np.indices(fixed.shape)
    board = ((yy // tile + xx // tile) % 2).astype(bool)
    for i, r in enumerate(rows):
        w = itk.array_from_image(r["_warped"])[k]
        for ax, (img, title, kw) in zip(axes[i], (
                (w, f"{r['name']}: warped source", {"cmap": "gray", "vmin": lo, "vmax": hi}),
                (np.where(board, fixed, w), "checkerboard with the target", {"cmap": "gray", "vmin": lo, "vmax": hi}),
                (w - fixed, "warped - target", {"cmap": "RdBu_r", "vmin": -(hi - lo) / 2, "vmax": (hi - lo) / 2}))):
            im = ax.imshow(img, origin="lower", extent=ext, **kw)
            ax.set_title(title, fontsize=9)
            ax.set_xlabel("x (mm)")
            ax.set_ylabel("y (mm)")
        if i == 0:
            fig.colorbar(im, ax=axes[:, 2], shrink=0.6, label="intensity difference")
    fig.suptitle(f"target {td.name!r}, axial slice {k}")
    save(fig, f"{td.name}_images.png")

    # Jacobian
    fig, axes = plt.subplots(1, len(rows), figsize=(3.8 * len(rows) + 0.8, 3.8), layout="constrained", squeeze=False)
    for ax, r in zip(axes[0], rows):
        jac = np.where(td.mask[k], r["_jac"][k], np.nan)
        im = ax.imshow(jac, origin="lower", extent=ext, cmap="coolwarm", vmin=0.5, vmax=1.5)
        fold = td.mask[k] & (r["_jac"][k] <= 0)
        if fold.any():
            ax.imshow(np.where(fold, 1.0, np.nan), origin="lower", extent=ext, cmap="gray_r", vmin=0, vmax=1)
        ax.set_title(f"{r['name']}: {r['folding']['voxels']} folded", fontsize=9)
    fig.colorbar(im, ax=axes[0], shrink=0.8, label="Jacobian determinant")
    _label_axes(axes)
    save(fig, f"{td.name}_jacobian.png")

    # FEM+FFD against FEM
    by = {r["name"]: r for r in rows}
    for h in t["hybrid_vs_fem"]:
        fb = by[h["fem"]]["_bm"]
        z = float(grid.origin[2]) + k * float(grid.spacing[2])       # the slice (axis-aligned, as _extent)
        slab = np.abs(fb.centres[:, 2] - z) <= 0.5 * float(fb.block_mm[2])
        sel = h["_ok"] & slab
        truth = td.truth is not None
        fig, axes = plt.subplots(1, 2 if truth else 1, figsize=(10 if truth else 5.5, 4.6), layout="constrained",
                                 squeeze=False)
        ax = axes[0, 0]
        ax.imshow(fixed, origin="lower", extent=ext, cmap="gray", vmin=lo, vmax=hi)
        v = float(np.nanpercentile(np.abs(h["_diff"][sel]), 95)) if sel.any() else 1.0
        sc = ax.scatter(fb.centres[sel, 0], fb.centres[sel, 1], c=h["_diff"][sel], cmap="RdBu_r", vmin=-v, vmax=v,
                        s=25, edgecolors="k", linewidths=0.3)
        fig.colorbar(sc, ax=ax, shrink=0.8, label="block error change (mm)")
        ax.set_title(f"{h['hybrid']} - {h['fem']}: blocks (worse in {', '.join(h['worse_in']) or 'no region'})",
                     fontsize=9)
        if truth:
            d = by[h["hybrid"]]["_truth_error"][k] - by[h["fem"]]["_truth_error"][k]
            v = float(np.nanpercentile(np.abs(d), 95)) if np.isfinite(d).any() else 1.0
            im = axes[0, 1].imshow(d, origin="lower", extent=ext, cmap="RdBu_r", vmin=-v, vmax=v)
            fig.colorbar(im, ax=axes[0, 1], shrink=0.8, label="truth error change (mm)")
            axes[0, 1].set_title("the same, against the truth", fontsize=9)
        _label_axes(axes)
        save(fig, f"{td.name}_hybrid_vs_fem{'' if len(t['hybrid_vs_fem']) == 1 else '_' + _stem(h['model'])}.png")

    # error vectors per method
    for r in rows:
        name = f"{td.name}_{_stem(r['name'])}_errors.png"
        r["_bm"].plot(background=td.image, path=out / name, title=f"{td.name}: {r['name']}, block-matching errors")
        files.append(name)

    # truth error maps
    if td.truth is not None:
        vmax = max(float(np.nanpercentile(r["_truth_error"][k], 98)) for r in rows)
        fig, axes = plt.subplots(1, len(rows), figsize=(3.8 * len(rows) + 0.8, 3.8), layout="constrained",
                                 squeeze=False)
        for ax, r in zip(axes[0], rows):
            im = ax.imshow(r["_truth_error"][k], origin="lower", extent=ext, cmap="magma", vmin=0, vmax=vmax)
            ax.set_title(f"{r['name']}: {r['truth']['mean_mm']:.2f} mm mean", fontsize=9)
        fig.colorbar(im, ax=axes[0], shrink=0.8, label="distance from the true source point (mm)")
        _label_axes(axes)
        save(fig, f"{td.name}_truth_error.png")
    return files


def _label_axes(axes):
    for ax in np.ravel(axes):
        ax.set_xlabel("x (mm)")
        ax.set_ylabel("y (mm)")


def _extent(grid):
    """imshow extent (x, y in mm) of an axial slice of an axis-aligned grid."""
    o, sp, n = np.asarray(grid.origin), np.asarray(grid.spacing), np.asarray(grid.size)
    return (o[0] - 0.5 * sp[0], o[0] + (n[0] - 0.5) * sp[0], o[1] - 0.5 * sp[1], o[1] + (n[1] - 0.5) * sp[1])
