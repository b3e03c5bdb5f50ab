"""The diagnosis of a population: the twin against measured prone-to-supine motion, cause by cause.

The data are the measured displacement vectors of the landmarks; the model
is the twin of :mod:`.twin` with its parameters (a C1 factor on the prior
breast and muscle stiffness, the chest wall's compliance 1 / CT: 0 is the
fixed wall of the recorded model, and the chest wall's shape: the plane of
the recorded model, or the curved chest when its twin is given). The loop
is that of the image diagnosis:

1. the baseline (the priors, fixed wall) and its residual against depth,
   direction and quadrant;
2. every candidate cause adds its parameter to the current model and is
   fitted; its gain is measured on volunteers the fit never saw: each
   volunteer in turn is left out, both the current and the candidate model
   are fitted on the others and predict the left-out one's landmarks
   (leave-one-volunteer-out), and the per-volunteer errors of the two are
   compared by a paired test (the test chosen by the normality of the
   differences, see :func:`~itkbiomech.metrics.statistics.compare_models`);
3. a candidate is claimed when that test rejects at ``alpha`` and the mean
   held-out gain exceeds the floor: the measured rib-cage alignment error
   of the data (its median), below which the data cannot tell models
   apart; the best claimed candidate extends the model and the loop goes
   on with the remaining ones.

Every prediction comes from the twin's response grid (no FE solve here),
so the fits are exhaustive searches on a fine parameter grid.
"""

from __future__ import annotations

import dataclasses
import logging
import math

import numpy as np

from ..errors import InputError
from ..metrics.statistics import compare_models
from .data import LandmarkSet
from .twin import BreastTwin, Placement, ResponseSurface

__all__ = ["CANDIDATES", "PopulationSettings", "Model", "PopulationDiagnosis", "diagnose_population", "predict",
           "line_fit", "residual_statistics", "lateral_frame"]

log = logging.getLogger(__name__)

#: The causes a population diagnosis can fit, and the parameter each frees.
CANDIDATES = {
    "chest_wall_sliding": "compliance",      # the wall tied with a finite CT instead of fixed
    "global_stiffness": "c1_factor",         # breast (and muscle) C1 scaled from the prior
    "chest_wall_shape": "chest_wall",        # the curved chest instead of the plane tangent to it
}
#: Depth bins (mm, prone distance to the rib cage) of the residual statistics.
DEPTH_BINS_MM = (0.0, 15.0, 30.0, 60.0, math.inf)


@dataclasses.dataclass(frozen=True)
class PopulationSettings:
    """How the population diagnosis decides.

    Attributes
    ----------
    candidates : tuple of str
        Names from :data:`CANDIDATES`.
    alpha : float
        Level of the held-out paired test.
    floor_mm : float or None
        Smallest mean held-out gain (mm) a claim needs; None: the median
        rib-cage alignment error of the data.
    fit_points : int
        Points per parameter of the exhaustive fit.
    """

    candidates: tuple = tuple(CANDIDATES)
    alpha: float = 0.05
    floor_mm: float | None = None
    fit_points: int = 49

    def __post_init__(self):
        bad = [c for c in self.candidates if c not in CANDIDATES]
        if bad:
            raise InputError(f"unknown population candidate(s) {bad}; known: {sorted(CANDIDATES)}")
        if not 0 < self.alpha < 1:
            raise InputError(f"alpha must lie in (0, 1), got {self.alpha!r}")
        if self.fit_points < 5:
            raise InputError(f"fit_points must be >= 5, got {self.fit_points!r}")


@dataclasses.dataclass(frozen=True)
class Model:
    """Parameters of the twin: C1 factor on the priors, wall compliance 1 / CT (m/Pa; 0 fixed), wall shape."""

    c1_factor: float = 1.0
    compliance: float = 0.0
    free: tuple = ()
    shape: str = "plane"

    def describe(self, c1_prior_pa: float) -> dict:
        d = {"c1_factor": self.c1_factor, "c1_breast_pa": self.c1_factor * c1_prior_pa,
             "chest_wall": "fixed" if self.compliance == 0 else "tied", "chest_wall_shape": self.shape,
             "free": list(self.free)}
        if self.compliance > 0:
            d["chest_wall_ct_pa_per_m"] = 1.0 / self.compliance
        return d


def _bases(twin: BreastTwin, data: LandmarkSet) -> np.ndarray:
    """(n, 3, 3): each landmark's twin axes (rows) in the rib-cage frame."""
    return np.stack([twin.basis(side) for side in data.side])


def predict(twin: BreastTwin, surface: ResponseSurface, placement: Placement, data: LandmarkSet,
            c1_factor, compliance, *, bases=None) -> tuple:
    """Predicted displacement vectors (mm, rib-cage frame) of the landmarks, and where the grid was left.

    Each landmark's breast is ``scale`` times the twin: it deforms as
    ``scale`` times the twin with C1 / ``scale`` (see :mod:`.twin`).
    Returns ``(vectors (n, 3), outside (n,) bool)``.
    """
    s = placement.scale
    u, outside = surface.at(twin.settings.c1_pa * np.asarray(c1_factor, float) / s, compliance)
    B = _bases(twin, data) if bases is None else bases
    return s[:, None] * np.einsum("nij,ni->nj", B, u), outside


def line_fit(depth_mm, magnitude_mm) -> dict:
    """Least-squares line of displacement magnitude against prone depth to the rib cage."""
    A = np.stack([np.asarray(depth_mm, float), np.ones(len(depth_mm))], axis=1)
    (slope, icpt), *_ = np.linalg.lstsq(A, np.asarray(magnitude_mm, float), rcond=None)
    return {"slope_mm_per_mm": float(slope), "intercept_mm": float(icpt)}


def lateral_frame(side, v) -> np.ndarray:
    """Vectors (n, 3) of breasts ``side`` ("L"/"R") with x made lateral-positive (left breasts +x, right -x):
    (lateral, posterior, superior)."""
    out = np.array(v, float, copy=True)
    out[:, 0] *= np.where(np.asarray(side) == "L", 1.0, -1.0)
    return out


def residual_statistics(data: LandmarkSet, predicted) -> dict:
    """The residual (measured - predicted, mm) by depth bin, quadrant and direction."""
    meas = data.displacement_mm
    res = meas - predicted
    err = np.linalg.norm(res, axis=1)
    lat = lateral_frame(data.side, res)
    out = {"mean_error_mm": float(np.mean(err)), "median_error_mm": float(np.median(err)),
           "mean_residual_lateral_posterior_superior_mm": lat.mean(axis=0).tolist(),
           "by_depth": [], "by_quadrant": []}
    for lo, hi in zip(DEPTH_BINS_MM[:-1], DEPTH_BINS_MM[1:]):
        m = (data.prone_rib_mm >= lo) & (data.prone_rib_mm < hi)
        if m.any():
            out["by_depth"].append({"from_mm": lo, "to_mm": None if math.isinf(hi) else hi, "n": int(m.sum()),
                                    "mean_error_mm": float(err[m].mean()),
                                    "measured_mm": float(np.linalg.norm(meas[m], axis=1).mean()),
                                    "predicted_mm": float(np.linalg.norm(predicted[m], axis=1).mean()),
                                    "mean_residual_lateral_posterior_superior_mm": lat[m].mean(axis=0).tolist()})
    for q in ("UO", "UI", "LO", "LI", "central"):
        m = data.quadrant == q
        if m.any():
            out["by_quadrant"].append({"quadrant": q, "n": int(m.sum()), "mean_error_mm": float(err[m].mean()),
                                       "mean_residual_lateral_posterior_superior_mm": lat[m].mean(axis=0).tolist()})
    return out


class _Grid:
    """Predictions of every landmark on the fine (shape, C1 factor, compliance) grid, computed once."""

    def __init__(self, twins: dict, data, n):
        self.shapes = list(twins)
        twin0, surface0, placement0 = twins[self.shapes[0]]
        s = placement0.scale
        c = np.asarray(surface0.c1_pa, float)
        c1 = twin0.settings.c1_pa
        # C1 factors for which every landmark's effective C1 lies on the twin's grid
        lo, hi = c[0] * s.max() / c1, c[-1] * s.min() / c1
        if not lo < 1.0 < hi:
            raise InputError(f"the twin's C1 grid {c.tolist()} Pa does not cover the prior {c1} Pa for breasts "
                             f"{s.min():.2f}-{s.max():.2f} times the twin's size (C1 factors {lo:.2f}-{hi:.2f})")
        for name, (tw, surf, pl) in twins.items():
            if not (np.allclose(surf.c1_pa, c) and np.allclose(surf.compliance, surface0.compliance)
                    and np.allclose(pl.scale, s) and tw.settings.c1_pa == c1):
                raise InputError(f"the {name} twin's grid, sizes or prior differ from the {self.shapes[0]} twin's")
        self.factors = np.unique(np.concatenate([np.exp(np.linspace(np.log(lo), np.log(hi), n)), [1.0]]))
        self.compliances = np.linspace(0.0, float(surface0.compliance[-1]), n)
        ng, nf, nk = len(self.shapes), len(self.factors), len(self.compliances)
        self.pred = np.empty((ng, nf, nk, len(data), 3))
        self.bad = np.zeros((ng, nf, nk, len(data)), bool)
        for g, name in enumerate(self.shapes):
            tw, surf, pl = twins[name]
            B = _bases(tw, data)
            for i, f in enumerate(self.factors):
                for j, k in enumerate(self.compliances):
                    self.pred[g, i, j], self.bad[g, i, j] = predict(tw, surf, pl, data, f, k, bases=B)
        self.err = np.linalg.norm(self.pred - data.displacement_mm[None, None, None], axis=4)
        self.err[self.bad] = np.inf                  # a failed or clamped prediction never wins a fit

    def index(self, model: "Model") -> tuple:
        return (self.shapes.index(model.shape), int(np.argmin(np.abs(np.log(self.factors) - math.log(model.c1_factor)))),
                int(np.argmin(np.abs(self.compliances - model.compliance))))

    def fit(self, free, train, base: "Model") -> tuple:
        """The best (g, i, j) grid point for the training landmarks, the non-free parameters as in ``base``."""
        g0, i0, j0 = self.index(base)
        g_opts = range(len(self.shapes)) if "chest_wall" in free else [g0]
        i_opts = range(len(self.factors)) if "c1_factor" in free else [i0]
        j_opts = range(len(self.compliances)) if "compliance" in free else [j0]
        best, arg = math.inf, None
        for g in g_opts:
            sub = self.err[g][np.ix_(list(i_opts), list(j_opts))][..., train]     # (ni, nj, n_train)
            m = sub.mean(axis=2)
            i, j = np.unravel_index(int(np.argmin(m)), m.shape)
            if m[i, j] < best:
                best, arg = float(m[i, j]), (g, list(i_opts)[i], list(j_opts)[j])
        if arg is None or not math.isfinite(best):
            raise InputError("no parameter of the twin's grid predicts every training landmark (failed solves)")
        return arg

    def model(self, gij, free) -> "Model":
        g, i, j = gij
        return Model(float(self.factors[i]), float(self.compliances[j]), tuple(free), self.shapes[g])

    def usable(self, free, base: "Model") -> float:
        """Fraction of the candidate's fine-grid points (its free parameters, the rest as in ``base``; the other
        chest-wall shapes when the shape is free) that predict every landmark: the rest lie beyond the twin's
        usable solves."""
        g0, i0, j0 = self.index(base)
        g = [k for k in range(len(self.shapes)) if k != g0] if "chest_wall" in free else [g0]
        i = range(len(self.factors)) if "c1_factor" in free else [i0]
        j = range(len(self.compliances)) if "compliance" in free else [j0]
        ok = np.isfinite(self.err[np.ix_(list(g), list(i), list(j))]).all(axis=3)
        return float(ok.mean())

    def at_bound(self, gij, free) -> list:
        out = []
        if "c1_factor" in free and gij[1] in (0, len(self.factors) - 1):
            out.append("c1_factor")
        if "compliance" in free and gij[2] == len(self.compliances) - 1:
            out.append("compliance")
        return out


@dataclasses.dataclass
class PopulationDiagnosis:
    """The result: the rounds, the claimed causes and the final model, with the held-out evidence."""

    baseline: Model
    final: Model
    claimed: list
    rounds: list
    heldout: dict
    floor_mm: float
    baseline_prediction: np.ndarray
    final_prediction: np.ndarray
    identifiability: list
    not_tried: list = dataclasses.field(default_factory=list)


def _heldout_errors(grid: _Grid, data: LandmarkSet, free, base: Model) -> tuple:
    """Leave-one-volunteer-out: per-volunteer mean error (mm) of the model with ``free`` parameters, and the fits."""
    errs, fits = [], []
    for v in data.volunteers:
        test = data.volunteer == v
        gij = grid.fit(free, ~test, base) if free else grid.index(base)
        errs.append(float(np.mean(grid.err[gij][test])))
        fits.append(grid.model(gij, free))
    return np.asarray(errs), fits


def diagnose_population(twin: BreastTwin, surface: ResponseSurface, placement: Placement, data: LandmarkSet, *,
                        curved: tuple | None = None, settings: PopulationSettings | None = None,
                        progress=None) -> PopulationDiagnosis:
    """Run the population diagnosis (see the module's description).

    Parameters
    ----------
    twin, surface, placement :
        The recorded model's twin (a plane chest wall), its grid and the landmarks placed in it.
    data : LandmarkSet
    curved : (twin, surface, placement), optional
        The curved-chest twin on the same grid: the ``chest_wall_shape``
        candidate is tried only with it.

    Raises
    ------
    InputError
        Fewer than 3 volunteers (a held-out volunteer needs at least two
        to fit on, and a paired test three), or a grid that cannot predict
        the prior.
    """
    st = settings or PopulationSettings()
    say = progress or (lambda msg: log.info("%s", msg))
    vols = data.volunteers
    if len(vols) < 3:
        raise InputError(f"{len(vols)} volunteers: leaving one out needs at least 3 (two to fit on, and a paired "
                         "test over the held-out volunteers)")
    floor = float(st.floor_mm if st.floor_mm is not None else np.nanmedian(data.alignment_error_mm))
    if not math.isfinite(floor):
        raise InputError("the data have no rib-cage alignment error column: give PopulationSettings.floor_mm (mm)")
    twins = {twin.chest_wall: (twin, surface, placement)}
    if curved is not None:
        if curved[0].chest_wall != "curved" or twin.chest_wall != "plane":
            raise InputError("diagnose_population takes the plane twin first and the curved one as curved=")
        twins["curved"] = tuple(curved)
    grid = _Grid(twins, data, st.fit_points)
    base = Model(shape=twin.chest_wall)
    current, free = base, ()
    cur_err, _ = _heldout_errors(grid, data, free, current)
    base_err = cur_err
    claimed, rounds = [], []
    remaining = [c for c in st.candidates if CANDIDATES[c] != "chest_wall" or curved is not None]
    not_tried = [c for c in st.candidates if c not in remaining]
    while remaining:
        rows = []
        for name in remaining:
            f = tuple(sorted(set(free) | {CANDIDATES[name]}))
            err, fits = _heldout_errors(grid, data, f, current)
            gij = grid.fit(f, np.ones(len(data), bool), current)
            model = grid.model(gij, f)
            if np.allclose(cur_err, err, rtol=0.0, atol=1e-9):
                # the fit kept the current parameters for every held-out volunteer
                cmp = {"test": "none", "why": "the candidate's fits equal the current model on every volunteer",
                       "p": 1.0}
            else:
                cmp = compare_models({"current": cur_err, name: err}, paired=True)
            gain = float(np.mean(cur_err - err))
            row = {"candidate": name, "parameters": model.describe(twin.settings.c1_pa),
                   "heldout_mean_error_mm": float(np.mean(err)), "current_heldout_mean_error_mm": float(np.mean(cur_err)),
                   "heldout_gain_mm": gain, "test": cmp["test"], "why": cmp["why"], "p": float(cmp["p"]),
                   "at_grid_bound": grid.at_bound(gij, f),
                   "grid_usable": grid.usable(f, current),
                   "fold_parameters": _fold_spread(fits, twin.settings.c1_pa),
                   "claimed": bool(cmp["p"] < st.alpha and gain > floor)}
            row["verdict"] = _verdict(row, floor, st.alpha)
            rows.append((row, model, err))
            say(f"round {len(rounds) + 1}: {name}: held-out {np.mean(cur_err):.2f} -> {np.mean(err):.2f} mm "
                f"(p {row['p']:.2g}, {row['test']}), {row['verdict']}")
        rounds.append([r for r, _, _ in rows])
        winners = [x for x in rows if x[0]["claimed"]]
        if not winners:
            break
        row, model, err = max(winners, key=lambda x: x[0]["heldout_gain_mm"])
        claimed.append(row["candidate"])
        current, free, cur_err = model, model.free, err
        remaining.remove(row["candidate"])
    final_cmp = compare_models({"baseline": base_err, "final": cur_err}, paired=True) if claimed else None
    heldout = {"volunteers": vols, "baseline_mm": base_err.tolist(), "final_mm": cur_err.tolist(),
               "test": final_cmp["test"] if final_cmp else None, "why": final_cmp["why"] if final_cmp else None,
               "p": float(final_cmp["p"]) if final_cmp else None}
    bp = grid.pred[grid.index(base)]
    fp = grid.pred[grid.index(current)]
    return PopulationDiagnosis(base, current, claimed, rounds, heldout, floor, bp, fp,
                               _valley(grid, grid.shapes.index(current.shape), twin.settings.c1_pa), not_tried)


def _verdict(row: dict, floor: float, alpha: float) -> str:
    """Why a candidate was claimed or not, in a few words."""
    if row["claimed"]:
        return "claimed"
    if row["grid_usable"] == 0.0:
        return ("not tested: no point of its grid predicts every landmark (failed solves, or unloaded states that "
                "miss the prone shape)")
    if row["heldout_gain_mm"] <= floor:
        return f"not claimed: gain {row['heldout_gain_mm']:.2f} mm <= floor {floor:.2f} mm"
    return f"not claimed: p = {row['p']:.3g} >= {alpha}"


def _fold_spread(fits, c1_prior) -> dict:
    """Range of the leave-one-out fits' parameters (how much one volunteer moves them)."""
    f = np.array([m.c1_factor for m in fits])
    k = np.array([m.compliance for m in fits])
    out = {"c1_breast_pa": [float(f.min() * c1_prior), float(f.max() * c1_prior)],
           "chest_wall_shapes": sorted({m.shape for m in fits})}
    if k.max() > 0:
        out["chest_wall_ct_pa_per_m"] = [float(1 / k.max()), float(1 / k.min()) if k.min() > 0 else None]
    return out


def _valley(grid: _Grid, g: int, c1_prior: float, within: float = 0.05) -> list:
    """Identifiability of (C1, CT) jointly on chest-wall shape ``g``: the parameter ranges whose mean error
    lies within ``within`` of the best."""
    e = np.mean(grid.err[g], axis=2)
    best = float(np.min(e))
    i, j = np.nonzero(e <= best * (1 + within))
    k = grid.compliances[j]
    notes = [{"objective": "mean landmark error (mm), all volunteers", "chest_wall_shape": grid.shapes[g],
              "best_mm": best,
              "within_percent": 100 * within,
              "c1_breast_pa": [float(grid.factors[i].min() * c1_prior), float(grid.factors[i].max() * c1_prior)],
              "chest_wall_ct_pa_per_m": [float(1 / k.max()) if k.max() > 0 else None,
                                         float(1 / k.min()) if k.min() > 0 else None]}]
    return notes
