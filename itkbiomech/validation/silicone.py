"""Measured silicone compression tests: the diagnosis on every phantom, and the published fits.

``itkbiomech validate silicone --data DIR`` runs :func:`run_silicone_validation`
on every phantom folder under DIR laid out as the database is
(``<phantom>/<phantom>_A1.csv`` ...; default ``../shared/data/silicone_phantoms``).
Each phantom's two series (castings) are diagnosed by
:func:`itkbiomech.specimen.diagnosis.diagnose_tests`; beside it,
:func:`authors_fits` evaluates the authors' own fits
(``hyperelastic_parameters.json``) with our closed forms against the
measured mean curve, which checks that we read each law's parameter
convention as they wrote it.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..specimen.data import read_phantom, series_curve
from ..specimen.diagnosis import SpecimenSettings, diagnose_tests
from ..specimen.fit import homogeneous_stress_kpa
from ..specimen.model import BONDED_MU
from ..studies.data import shared_data_dir

#: The authors' law names, and how their parameter lists map onto ours.
#: Ogden: their list is (mu_1..mu_n, alpha_1..alpha_n) with W = sum mu_p / alpha_p (...), ours interleaved;
#: neo-Hookean: theirs is the shear modulus mu = 2 c10; "Mooney Rivlin_o2" is (c10, c01, c20), which is our
#: second-order polynomial with c11 = c02 = 0, not the three-term Mooney-Rivlin (c10, c01, c11).
AUTHORS_LAWS = {
    "Neo Hookean": ("neo-hookean", lambda p: (p[0] / 2.0,)),
    "Mooney Rivlin_o1": ("mooney-rivlin", lambda p: tuple(p)),
    "Mooney Rivlin_o2": ("polynomial", lambda p: (p[0], p[1], p[2], 0.0, 0.0)),
    "Yeoh_o1": ("yeoh", lambda p: tuple(p)),
    "Yeoh_o2": ("yeoh", lambda p: tuple(p)),
    "Yeoh_o3": ("yeoh", lambda p: tuple(p)),
    "Ogden_o1": ("ogden", lambda p: _interleave(p)),
    "Ogden_o2": ("ogden", lambda p: _interleave(p)),
    "Ogden_o3": ("ogden", lambda p: _interleave(p)),
    "Veronda Westmann": ("veronda-westmann", lambda p: tuple(p)),
    "Humphrey": ("humphrey", lambda p: tuple(p)),
}


def _interleave(p):
    n = len(p) // 2
    return tuple(v for pair in zip(p[:n], p[n:]) for v in pair)


#: The table's settings: the friction candidate is bonded plates only (Coulomb's extreme; each
#: coefficient in between costs FE solves of about 20 s, which fourteen phantoms cannot afford in the
#: table's half hour); a phantom's own study (``itkbiomech diagnose``) tries the whole grid.
TABLE_SETTINGS = SpecimenSettings(friction_grid=(BONDED_MU,), friction_refine=False)


def silicone_data_dir() -> Path:
    return shared_data_dir() / "silicone_phantoms"


def phantom_folders(data) -> list:
    """The phantom folders under ``data`` (those holding ``<name>_<series><k>.csv`` files)."""
    root = Path(data)
    if not root.is_dir():
        raise InputError(f"silicone data folder {root} does not exist (see ../shared/data/README.md)")
    out = [p for p in sorted(root.iterdir()) if p.is_dir() and any(p.glob(f"{p.name}_*.csv"))]
    if not out:
        raise InputError(f"{root} holds no phantom folders laid out as <phantom>/<phantom>_A1.csv ...")
    return out


def authors_fits(data, phantom: str, *, max_strain: float = 0.66, step: float = 0.01, tests=None) -> dict:
    """The authors' engineering-stress fits of one phantom, evaluated with our closed forms.

    Returns ``{law_name: {"law", "parameters" (ours), "rms_kpa", "authors_S_kpa"}}``:
    ``rms_kpa`` is the RMS difference (kPa) between the authors' curve and the
    mean measured curve of all ten tests; with the right conventions it is
    the authors' standard error S (theirs is of their own resampled mean
    curve) within a few per cent. ``tests``: the phantom's tests where
    already read (``{series: [CompressionTest, ...]}``).
    """
    f = Path(data) / "hyperelastic_parameters.json"
    if not f.is_file():
        raise InputError(f"{f} does not exist")
    fits = json.loads(f.read_text()).get("engineering", {}).get(phantom)
    if fits is None:
        raise InputError(f"{f} has no engineering fits of {phantom}")
    by_series = read_phantom(Path(data) / phantom) if tests is None else tests
    tests = [t for ts in by_series.values() for t in ts]
    grid = np.arange(1, int(round(max_strain / step)) + 1) * step
    mean = series_curve(tests, grid).stress_kpa
    out = {}
    for name, entry in fits.items():
        if name not in AUTHORS_LAWS:
            continue
        law, convert = AUTHORS_LAWS[name]
        p = convert(entry["parameters"])
        pred = homogeneous_stress_kpa(law, p, grid)
        out[name] = {"law": law, "parameters": list(p), "rms_kpa": float(np.sqrt(np.mean((pred - mean) ** 2))),
                     "authors_S_kpa": float(entry["S"]), "authors_AIC": float(entry["AIC"])}
    return out


def run_silicone_validation(data=None, *, phantoms=None, settings: SpecimenSettings | None = None,
                            reports=None, replace: bool = False, progress=None) -> dict:
    """Diagnose every phantom under ``data``; the ``validate silicone`` JSON.

    Parameters
    ----------
    data : path, optional
        Default :func:`silicone_data_dir`.
    phantoms : sequence of str, optional
        Only these phantom folders.
    settings : SpecimenSettings, optional
        Default :data:`TABLE_SETTINGS`.
    reports : path, optional
        Write each phantom's report (summary, figures, FE checks) to ``reports/<phantom>``.
    progress : callable, optional

    Returns
    -------
    dict
        ``{"phantoms": [{"name", "peak_kpa", "baseline": {"law", "heldout_rms_kpa"}, "claimed",
        "final": {"law", "parameters", "heldout_rms_kpa", ...}, "p_value", "wall_s", "authors": {...}}],
        "wall_s", "data"}``
    """
    from ..specimen.report import write_specimen_report

    data = Path(data) if data is not None else silicone_data_dir()
    folders = phantom_folders(data)
    if phantoms:
        names = {p.name for p in folders}
        missing = sorted(set(phantoms) - names)
        if missing:
            raise InputError(f"phantoms {missing} are not under {data}; there are {sorted(names)}")
        folders = [p for p in folders if p.name in set(phantoms)]
    st = settings or TABLE_SETTINGS
    say = progress or (lambda m: None)
    t0 = time.perf_counter()
    rows = []
    for k, folder in enumerate(folders, start=1):
        say(f"[{k}/{len(folders)}] {folder.name}")
        tests = read_phantom(folder)
        d = diagnose_tests(tests, name=folder.name, settings=st, progress=say)
        row = d.to_json()
        if reports is not None:
            summary = write_specimen_report(d, Path(reports) / folder.name, replace=replace,
                                            command=f"itkbiomech validate silicone --phantom {folder.name}")
            row["fe_checks"] = {k: {q: v[q] for q in ("status", "reached_strain", "max_relative_difference", "dofs",
                                                      "wall_s", "mu") if q in v}
                                for k, v in summary["fe_checks"].items()}
        if (data / "hyperelastic_parameters.json").is_file():
            af = authors_fits(data, folder.name, max_strain=float(d.curves[sorted(d.curves)[0]].strain[-1]),
                              tests=tests)
            best = min(af, key=lambda n: af[n]["authors_AIC"])
            row["authors"] = {"best_by_aic": best, "best_S_kpa": af[best]["authors_S_kpa"], "fits": af}
        rows.append(row)
    return {"phantoms": rows, "wall_s": time.perf_counter() - t0, "data": str(data)}


def format_silicone_validation(out: dict) -> str:
    lines = [f"{'phantom':12s} {'peak kPa':>8s} {'baseline':>9s} {'final':>8s} {'law':>16s} {'claimed':28s} "
             f"{'p':>8s} {'authors best':>16s} {'wall s':>7s}"]
    for r in out["phantoms"]:
        a = r.get("authors", {})
        lines.append(f"{r['name']:12s} {r['peak_kpa']:8.2f} {r['baseline']['heldout_rms_kpa']:9.3f} "
                     f"{r['final']['heldout_rms_kpa']:8.3f} {r['final']['law']:>16s} "
                     f"{','.join(r['claimed']) or '-':28s} {r['p_value']:8.2g} {a.get('best_by_aic', '-'):>16s} "
                     f"{r['wall_s']:7.1f}")
    lines.append(f"held-out RMS in kPa (fit on one casting, predict the other); total {out['wall_s']:.0f} s")
    return "\n".join(lines)


__all__ = ["run_silicone_validation", "format_silicone_validation", "authors_fits", "phantom_folders",
           "silicone_data_dir", "AUTHORS_LAWS"]
