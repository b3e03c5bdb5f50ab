"""The diagnosis of a compression test: where the model is wrong, why, and the gain.

The loop is the image diagnosis' (:mod:`itkbiomech.diagnosis`), on force
curves:

1. **Baseline**: neo-Hookean fitted on the small-strain part of the curve
   (<= 10 % strain by default), frictionless plates, incompressible. With
   frictionless plates the FE solution of the cylinder is the homogeneous one,
   so the baseline's curve is the closed form (the FE run of the report
   checks it). The same law refitted on the whole range is the first
   rung's reference where it predicts better: a law is claimed for its
   shape, not for the range it was fitted on.
2. **Error**: the stress residual against strain, per series.
3. **Candidates**, each an extension of the current model, fitted and
   scored: ``material_law`` (every law of :data:`~.fit.LAW_VARIANTS`),
   ``plate_friction`` (Coulomb, on a grid up to bonded, through the FE force
   ratio), ``compressibility`` (the small-strain Poisson's ratio) and
   ``contact_offset`` (plate travel before full contact).
4. **Gain on data the fit never saw**: each model is fitted on one series
   (casting) and predicts the other, both ways. The held-out errors are
   compared in bins of strain (their RMS per bin, paired by bin and
   direction) with a one-sided Wilcoxon signed-rank test: the residuals of
   neighbouring samples share one casting offset, so the samples themselves
   are not independent, while bins of 6-7 % strain are nearly so; the test
   makes no assumption on the errors' distribution, which mixes a scale
   error (casting) and a shape error (law). A candidate is claimed when its
   held-out RMS is at least ``min_gain`` below the current model's, the test
   gives p < ``alpha``, and Akaike's criterion of both fits drops by more
   than ``min_aic_drop`` (extra parameters must earn their place).
5. **Identifiability**: a fit whose parameter correlation exceeds 0.99, or
   a friction profile that changes the fit error by less than the AIC
   penalty, is reported as not identifiable from this test.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError
from .data import series_curve
from .fit import (
    LAW_VARIANTS,
    Fit,
    FrictionRatio,
    TestModel,
    binned_rms,
    fit_model,
    friction_ratio,
    paired_test,
    predict_kpa,
)
from .model import BONDED_MU, FESettings

log = logging.getLogger(__name__)

#: The candidate effects of a compression test, in the order they are tried.
EFFECTS = ("material_law", "plate_friction", "compressibility", "contact_offset")


@dataclass(frozen=True)
class SpecimenSettings:
    """Settings of the compression-test diagnosis.

    Parameters
    ----------
    strain_step : float
        Spacing of the strain samples of the series curves.
    max_strain : float, optional
        Largest strain analysed (default: the shortest test's, to the step below).
    small_strain : float
        The baseline's fit range, strain.
    n_bins : int
        Strain bins per direction of the paired test.
    min_gain : float
        Smallest relative held-out RMS gain of a claim.
    alpha : float
        Largest p-value of a claim.
    min_aic_drop : float
        Smallest drop of Akaike's criterion (each fit) of a claim.
    tie_tolerance : float
        Candidates whose held-out RMS is within this fraction of the best one
        count as equal; of those, one whose parameters are identifiable and,
        of those, the one with fewest parameters is claimed.
    laws : tuple of str
        The law variants the ``material_law`` candidate tries.
    friction_grid : tuple of float
        Friction coefficients of the ``plate_friction`` candidate (>= BONDED_MU: bonded).
    friction_refine : bool
        Recompute the FE ratio with the law refitted under the best friction
        (the ratio depends on the law's stiffening).
    effects : tuple of str
        The candidates tried (a subset of :data:`EFFECTS`).
    max_rungs : int
        Most effects claimed one after the other.
    fe : FESettings
        The FE model of the friction ratios and the report.
    """

    strain_step: float = 0.01
    max_strain: float | None = None
    small_strain: float = 0.10
    n_bins: int = 10
    min_gain: float = 0.10
    alpha: float = 0.01
    min_aic_drop: float = 2.0
    laws: tuple = tuple(LAW_VARIANTS)
    tie_tolerance: float = 0.02
    friction_grid: tuple = (0.3, BONDED_MU)
    friction_refine: bool = True
    effects: tuple = EFFECTS
    max_rungs: int = 3
    fe: FESettings = FESettings(n_radial=10, n_height=6)

    def __post_init__(self):
        if not 0 < self.strain_step < 0.2:
            raise InputError(f"strain_step must lie in (0, 0.2), got {self.strain_step!r}")
        if self.max_strain is not None and not 0 < self.max_strain < 1:
            raise InputError(f"max_strain must lie in (0, 1), got {self.max_strain!r}")
        if not 0 < self.small_strain < 0.5:
            raise InputError(f"small_strain must lie in (0, 0.5), got {self.small_strain!r}")
        if int(self.n_bins) < 3:
            raise InputError(f"n_bins must be >= 3, got {self.n_bins!r}")
        for v in self.laws:
            if v not in LAW_VARIANTS:
                raise InputError(f"law {v!r} is not one of {list(LAW_VARIANTS)}")
        for e in self.effects:
            if e not in EFFECTS:
                raise InputError(f"effect {e!r} is not one of {EFFECTS}")
        if any(not (m > 0 and math.isfinite(m)) for m in self.friction_grid):
            raise InputError(f"friction_grid must hold finite coefficients > 0, got {self.friction_grid!r}")


@dataclass(eq=False)
class Evaluation:
    """A model fitted on each series and scored on the other."""

    name: str
    fits: dict                       # series -> Fit
    heldout: dict                    # "A->B" -> residual (kPa) on the held-out series' samples
    ratios: dict = field(default_factory=dict)   # series -> FrictionRatio or None
    notes: list = field(default_factory=list)
    profile: dict = field(default_factory=dict)  # plate_friction: series -> {mu: sse}

    @property
    def heldout_rms_kpa(self) -> float:
        r = np.concatenate(list(self.heldout.values()))
        return float(math.sqrt(np.mean(r ** 2)))

    def binned(self, n_bins: int) -> list:
        return [binned_rms(r, n_bins) for _, r in sorted(self.heldout.items())]

    @property
    def aic(self) -> dict:
        return {s: f.aic for s, f in self.fits.items()}

    def to_json(self) -> dict:
        return {"name": self.name, "heldout_rms_kpa": self.heldout_rms_kpa,
                "fits": {s: {**f.model.to_json(), "fit_rms_kpa": f.rms_kpa, "aic": f.aic, "k": f.k}
                         for s, f in self.fits.items()},
                "notes": list(self.notes),
                "friction_profile": {s: {f"{m:g}": v for m, v in p.items()} for s, p in self.profile.items()}}


@dataclass
class SpecimenDiagnosis:
    """The result of :func:`diagnose_tests`."""

    name: str
    curves: dict
    baseline: Evaluation
    rungs: list                      # one dict per round: candidates, claimed
    final: Evaluation
    claimed: list
    p_value: float
    wall_s: float
    settings: SpecimenSettings
    fe_runs: list = field(default_factory=list)
    intervals: dict = field(default_factory=dict)
    refit: Evaluation | None = None

    @property
    def peak_kpa(self) -> float:
        return float(max(c.stress_kpa.max() for c in self.curves.values()))

    def to_json(self) -> dict:
        """The ``validate silicone`` row, with the ladder's evidence."""
        final_fit = self.final.fits[sorted(self.final.fits)[0]]
        return {
            "name": self.name,
            "peak_kpa": self.peak_kpa,
            "series": {s: {"tests": c.n_tests, "max_strain": float(c.strain[-1])} for s, c in self.curves.items()},
            "baseline": {"law": "neo-hookean", "fit_strain": self.settings.small_strain,
                         "heldout_rms_kpa": self.baseline.heldout_rms_kpa},
            "refit": None if self.refit is None else {"law": "neo-hookean", "fit_strain": "all",
                                                      "heldout_rms_kpa": self.refit.heldout_rms_kpa},
            "claimed": [c["effect"] for c in self.claimed],
            "claims": self.claimed,
            "final": {"law": final_fit.model.variant, "parameters": _pooled_parameters(self.final),
                      "parameter_names": final_fit.free, "mu": final_fit.model.mu,
                      "offset_mm": final_fit.model.offset_mm, "poisson": final_fit.model.poisson,
                      "heldout_rms_kpa": self.final.heldout_rms_kpa,
                      "intervals": self.intervals,
                      "per_series": {s: f.model.to_json() for s, f in self.final.fits.items()}},
            "p_value": self.p_value,
            "rungs": self.rungs,
            "fe_runs": self.fe_runs,
            "wall_s": self.wall_s,
        }


def _pooled_parameters(ev: Evaluation) -> list:
    """The mean of the per-series fits' law parameters (the casting spread is their difference)."""
    ps = [np.array(f.model.parameters) for f in ev.fits.values()]
    return [float(v) for v in np.mean(ps, axis=0)]


def _evaluate(name, curves: dict, fit_one, notes=None) -> Evaluation:
    """Fit with ``fit_one(series) -> (Fit, ratio)`` on each series; score on the others."""
    fits, ratios, held = {}, {}, {}
    for s in curves:
        fits[s], ratios[s] = fit_one(s)
    for s in curves:
        for o in curves:
            if o == s:
                continue
            c = curves[o]
            pred = predict_kpa(fits[s].model, c.strain, c.specimen.height_mm, ratios[s])
            held[f"{s}->{o}"] = (pred - c.stress_kpa)[1:]
    return Evaluation(name, fits, held, ratios, list(notes or []))


def _identifiability(fit: Fit) -> list:
    notes = []
    if fit.correlation is None or fit.correlation.shape[0] < 2:
        return notes
    c = np.abs(fit.correlation - np.eye(fit.correlation.shape[0]))
    i, j = np.unravel_index(np.argmax(c), c.shape)
    i, j = sorted((i, j))
    if c[i, j] > 0.99:
        notes.append(f"{fit.free[i]} and {fit.free[j]} are not separately identifiable from this curve "
                     f"(correlation {fit.correlation[i, j]:+.3f})")
    return notes


def diagnose_tests(tests_by_series: dict, *, name: str = "specimen", settings: SpecimenSettings | None = None,
                   progress=None) -> SpecimenDiagnosis:
    """Diagnose the compression tests of one material (two or more series).

    Parameters
    ----------
    tests_by_series : dict
        ``{series: [CompressionTest, ...]}`` (:func:`~.data.read_phantom`).
    name : str
    settings : SpecimenSettings
    progress : callable, optional
        Called with a line of text per stage.

    Returns
    -------
    SpecimenDiagnosis
    """
    st = settings or SpecimenSettings()
    say = progress or (lambda msg: log.info("%s", msg))
    t0 = time.perf_counter()
    if len(tests_by_series) < 2:
        raise InputError(f"{name}: the held-out gain needs two series (castings), got {sorted(tests_by_series)}")
    top = min(t.strain.max() for ts in tests_by_series.values() for t in ts)
    if st.max_strain is not None:
        if st.max_strain > top:
            raise InputError(f"{name}: max_strain {st.max_strain:g} is beyond the shortest test's {top:.4g}")
        top = st.max_strain
    n = int(math.floor(top / st.strain_step + 1e-9))
    if n * st.strain_step <= st.small_strain:
        raise InputError(f"{name}: the tests reach strain {top:.4g}, not beyond the baseline's fit range "
                         f"{st.small_strain:g}")
    grid = np.arange(n + 1) * st.strain_step
    curves = {s: series_curve(ts, grid) for s, ts in sorted(tests_by_series.items())}
    spec = next(iter(curves.values())).specimen
    for s, c in curves.items():
        if c.specimen != spec:
            raise InputError(f"{name}: series {s} has specimen {c.specimen}, another series {spec}")

    base_model = TestModel("neo-hookean", (1.0,))

    def fit_baseline(s):
        fit = fit_model(curves[s], base_model, max_strain=st.small_strain)
        # scored, like every candidate, on the whole fitted range (its AIC then compares)
        c = curves[s]
        r = predict_kpa(fit.model, c.strain, c.specimen.height_mm) - c.stress_kpa
        return dataclasses.replace(fit, sse=float(np.sum(r[1:] ** 2)), n=len(r) - 1), None

    baseline = _evaluate("baseline", curves, fit_baseline)
    say(f"{name}: baseline neo-Hookean (<= {st.small_strain:.0%} strain) held-out RMS "
        f"{baseline.heldout_rms_kpa:.3f} kPa")
    # the baseline's law refitted on the whole range: a law is claimed for its shape, so it must beat
    # this too (the better of the two is the first rung's reference; neither is a cause)
    refit = _evaluate("neo-hookean refit", curves, lambda s: (fit_model(curves[s], base_model), None))
    current = refit if refit.heldout_rms_kpa < baseline.heldout_rms_kpa else baseline
    claimed, rungs, fe_runs = [], [], []
    done = set()
    for rung in range(st.max_rungs):
        cands = []
        for effect in st.effects:
            if effect != "material_law" and effect in done:
                continue
            cands += _candidates(effect, current, curves, st, fe_runs,
                                 first=current is baseline or current is refit)
        rows = [_score(cand, current, st) for cand in cands]
        best = _choose(cands, rows, st)
        rungs.append({"rung": rung + 1, "current": current.name,
                      "current_heldout_rms_kpa": current.heldout_rms_kpa, "candidates": rows,
                      "claimed": best[1]["name"] if best else None})
        if best is None:
            say(f"{name}: rung {rung + 1}: no candidate passes the claim rule")
            break
        cand, row = best
        effect = row["name"].split(":")[0]
        claimed.append({"effect": effect, "name": row["name"], "heldout_rms_kpa": row["heldout_rms_kpa"],
                        "gain": row["gain"], "p_value": row["p_value"], "aic_drop": row["aic_drop"],
                        "notes": row["notes"]})
        done.add(effect)
        say(f"{name}: rung {rung + 1}: claimed {row['name']} (held-out {row['heldout_rms_kpa']:.3f} kPa, "
            f"gain {row['gain']:.0%}, p = {row['p_value']:.2g})")
        current = cand
    p = paired_test(baseline.binned(st.n_bins), current.binned(st.n_bins)) if claimed else 1.0
    intervals = _single_test_intervals(current, tests_by_series, grid)
    return SpecimenDiagnosis(name, curves, baseline, rungs, current, claimed, p, time.perf_counter() - t0, st,
                             fe_runs, intervals, refit)


def _single_test_intervals(final: Evaluation, tests_by_series: dict, grid) -> dict:
    """The final model fitted to every test alone: the spread of each parameter over tests and castings.

    Returns ``{name: {"mean", "sd", "low", "high", "n"}}`` with ``low, high =
    mean -+ 1.96 sd`` (the tests' own spread, not a standard error: the
    residuals along one curve are correlated, so a curve's Jacobian would
    give intervals far too narrow).
    """
    rows = []
    for s, tests in tests_by_series.items():
        f = final.fits[s]
        extras = tuple(x for x, on in (("offset", f.model.offset_mm > 0), ("poisson", f.model.poisson is not None))
                       if on)
        for t in tests:
            one = fit_model(series_curve([t], grid), f.model, free_extra=extras, ratio=final.ratios.get(s))
            m = one.model
            rows.append(list(m.parameters) + [m.offset_mm] * ("offset" in extras)
                        + [m.poisson] * ("poisson" in extras))
    names = next(iter(final.fits.values())).free
    names = [n for n in names if n != "mu"]
    a = np.array(rows, dtype=float)
    out = {}
    for i, n_ in enumerate(names[:a.shape[1]]):
        mean, sd = float(a[:, i].mean()), float(a[:, i].std(ddof=1)) if len(a) > 1 else 0.0
        out[n_] = {"mean": mean, "sd": sd, "low": mean - 1.96 * sd, "high": mean + 1.96 * sd, "n": len(a)}
    return out


def _choose(cands: list, rows: list, st: SpecimenSettings):
    """The claim of a rung: the passing candidate of lowest held-out error, or, within
    ``tie_tolerance`` of it, one without an identifiability note and, of those, the one
    with fewest parameters (parsimony: of models that predict the other casting equally
    well, the simplest whose parameters the test determines)."""
    passing = [(c, r) for c, r in zip(cands, rows) if r["passes"]]
    if not passing:
        return None
    best = min(r["heldout_rms_kpa"] for _, r in passing)
    tied = [(c, r) for c, r in passing if r["heldout_rms_kpa"] <= best * (1.0 + st.tie_tolerance)]
    return min(tied, key=lambda cr: (bool(cr[1]["notes"]), max(f.k for f in cr[0].fits.values()),
                                     cr[1]["heldout_rms_kpa"]))


def _score(cand: Evaluation, current: Evaluation, st: SpecimenSettings) -> dict:
    gain = 1.0 - cand.heldout_rms_kpa / current.heldout_rms_kpa
    p = paired_test(current.binned(st.n_bins), cand.binned(st.n_bins))
    drops = [current.fits[s].aic - cand.fits[s].aic for s in cand.fits]
    aic_drop = float(min(drops))
    notes = list(cand.notes)
    for f in cand.fits.values():
        for n_ in _identifiability(f):
            if n_ not in notes:
                notes.append(n_)
    if aic_drop > st.min_aic_drop and gain < st.min_gain:
        notes.append(f"fits each casting better (AIC drop {aic_drop:.1f}) but does not predict the other one "
                     f"better (held-out gain {gain:+.0%}): not identifiable from these tests"
                     + (" (one aspect ratio: the law's stiffening absorbs the plates' friction)"
                        if cand.name == "plate_friction" else ""))
    elif gain >= st.min_gain and aic_drop > st.min_aic_drop and p >= st.alpha:
        notes.append(f"predicts the other casting {gain:.0%} better, but not significantly (p = {p:.2g}): "
                     f"not identifiable against the spread between the castings")
    passes = gain >= st.min_gain and p < st.alpha and aic_drop > st.min_aic_drop
    return {"name": cand.name, "heldout_rms_kpa": cand.heldout_rms_kpa, "gain": gain, "p_value": p,
            "aic_drop": aic_drop, "passes": bool(passes), "notes": notes, "evaluation": cand.to_json()}


def _candidates(effect: str, current: Evaluation, curves: dict, st: SpecimenSettings, fe_runs: list,
                *, first: bool) -> list:
    """The candidate evaluations of one effect as extensions of ``current``."""
    out = []
    extras = {s: tuple(x for x, on in (("offset", f.model.offset_mm > 0), ("poisson", f.model.poisson is not None))
                       if on) for s, f in current.fits.items()}
    if effect == "material_law":
        for v in st.laws:
            if v == current.fits[next(iter(current.fits))].model.variant:
                continue            # the current law (neo-Hookean at first: the baseline and its refit)
            out.append(_evaluate(f"material_law:{v}", curves, lambda s, v=v: (
                fit_model(curves[s], current.fits[s].model if not first else TestModel(v, ()), variant=v,
                          free_extra=extras[s], ratio=current.ratios.get(s)), current.ratios.get(s))))
        return out
    if effect == "compressibility":
        out.append(_evaluate("compressibility", curves, lambda s: (
            fit_model(curves[s], current.fits[s].model, free_extra=extras[s] + ("poisson",),
                      ratio=current.ratios.get(s)), current.ratios.get(s))))
        return out
    if effect == "contact_offset":
        out.append(_evaluate("contact_offset", curves, lambda s: (
            fit_model(curves[s], current.fits[s].model, free_extra=extras[s] + ("offset",),
                      ratio=current.ratios.get(s)), current.ratios.get(s))))
        return out
    # plate_friction: the FE force ratio per coefficient, with the current law fitted on each series
    profile, chosen, notes = {}, {}, []
    for s, f in current.fits.items():
        c = curves[s]
        prof = {0.0: f.sse}
        best = None
        for mu in st.friction_grid:
            model = dataclasses.replace(f.model, mu=float(mu))
            ratio = friction_ratio(model, c.specimen, float(c.strain[-1]), mu, st.fe)
            fe_runs.append(_fe_record(ratio, s, "grid"))
            fit = fit_model(c, model, free_extra=extras[s], ratio=ratio)
            prof[float(mu)] = fit.sse
            if best is None or fit.sse < best[0].sse:
                best = (fit, ratio)
        fit, ratio = best
        if st.friction_refine and fit.model.mu > 0:
            ratio = friction_ratio(fit.model, c.specimen, float(c.strain[-1]), fit.model.mu, st.fe)
            fe_runs.append(_fe_record(ratio, s, "refined"))
            fit = fit_model(c, fit.model, free_extra=extras[s], ratio=ratio)
        if ratio.reached_strain < c.strain[-1] - 1e-9:
            notes.append(f"series {s}: the FE compression with mu = {fit.model.mu:g} stopped at strain "
                         f"{ratio.reached_strain:.3f}; its force ratio is held beyond")
        fit.k += 1                           # the friction coefficient is a fitted parameter
        fit.free = fit.free + ["mu"]
        profile[s] = prof
        chosen[s] = (fit, ratio)
        spread = (max(prof.values()) - min(prof.values())) / max(min(prof.values()), 1e-300)
        drop = fit.n * math.log(prof[0.0] / max(fit.sse, 1e-300))
        if drop < 0.0:
            notes.append(f"series {s}: every friction coefficient tried "
                         f"({', '.join(_mu_name(m) for m in st.friction_grid)}) fits worse than frictionless plates")
        elif drop < 2.0:
            notes.append(f"series {s}: friction is not identifiable from this test: the best coefficient "
                         f"({_mu_name(fit.model.mu)}) lowers the fit's n ln SSE by {drop:.2f} only, less than the "
                         f"AIC price of its parameter; the law's stiffening absorbs the friction "
                         f"(fit SSE over the grid varies by {spread:.0%})")
    ev = _evaluate("plate_friction", curves, lambda s: chosen[s], notes)
    ev.profile = profile
    out.append(ev)
    return out


def _mu_name(mu: float) -> str:
    return "bonded" if mu >= BONDED_MU else f"mu = {mu:g}"


def _fe_record(ratio: FrictionRatio, series: str, why: str) -> dict:
    return {"series": series, "why": why, "mu": ratio.mu, "law": ratio.law_variant, "wall_s": ratio.wall_s,
            "newton_iterations": ratio.newton_iterations, "dofs": ratio.dofs,
            "reached_strain": ratio.reached_strain}


__all__ = ["EFFECTS", "SpecimenSettings", "SpecimenDiagnosis", "Evaluation", "diagnose_tests"]
