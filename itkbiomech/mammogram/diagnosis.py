"""What the pseudo X-ray gets wrong on a measured mammogram: candidate effects fitted, ranked, proven.

The rules are the image diagnosis' (:mod:`itkbiomech.diagnosis`):

* a **baseline**: the thesis' X-ray model (:data:`~itkbiomech.mammogram.chain.BASELINE`)
  at the pose the key points and the pose refinement give;
* a **residual map**: measured grey values minus the model's after the
  affine grey map (gain, offset), with region statistics (inner breast and
  edge band, dense and fatty pixels);
* **candidates**, each a set of model parameters with a physical cause
  (:data:`CANDIDATES`), fitted by least squares on the *training* squares of
  a checkerboard over the breast;
* the in-plane pose (shift, rotation about the beam) is refitted with every
  model, as the thesis' pose loop runs with each;
* the **gain on pixels the fit never saw**: the residual on the held-out
  squares, the squares as paired units (t-test or Wilcoxon, chosen by
  Shapiro-Wilk), claimed when ``p < alpha`` and the gain exceeds the
  **floor** measured on the data (how much the baseline's residual differs
  between the two halves of the checkerboard alone);
* greedy **rounds**: the claimed candidate joins the model at its fitted
  values, the others are fitted on top of it, until none is claimed; a candidate of the claim's
  round that gained as much (within the floor) and adds nothing on top of
  it is reported as its **alternative** (the data cannot tell them apart:
  for a log-linear chain a glandular / adipose attenuation ratio and an
  equalisation of the thickness signal change the image the same way);
* **identifiability**: at the final model, the standard error and
  correlation of every candidate's parameters from the Gauss-Newton
  covariance, the pairs the data cannot separate and the parameters that
  have no effect there.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage, optimize

from ..drr.align import masked_ncc
from ..errors import InputError
from ..metrics.statistics import compare_models
from .chain import BASELINE, PARAMETERS, ChainModel, compare_images, grey_map, outline_measures, thickness_measures

__all__ = ["CANDIDATES", "XRaySettings", "XRayDiagnosis", "diagnose_mammogram", "refine_pose", "checkerboard",
           "noise_floor", "evaluate"]

log = logging.getLogger(__name__)

#: Candidate causes: the parameters each frees and what it means physically.
CANDIDATES = {
    "attenuation": (("ratio",), "effective energy: the glandular / adipose attenuation ratio"),
    "scatter": (("spr", "scatter_sigma_mm"), "scattered radiation (scatter-to-primary ratio, kernel width)"),
    "thickness_equalisation": (("thickness_eq",),
                               "presentation processing that removes the thickness signal (peripheral "
                               "equalisation from the compressed thickness)"),
    "presentation": (("response", "equalise", "unsharp", "unsharp_sigma_mm"),
                     "the detector's response and the rest of the presentation processing (trend "
                     "equalisation, unsharp masking)"),
    "edge": (("edge_mm",), "the breast edge's thickness roll-off (the mesh's vertical skin line)"),
    "pose": (("sid_mm", "tilt_row_deg", "tilt_col_deg"),
             "the acquisition geometry beyond the in-plane pose: source distance (magnification), plate tilt"),
}
_POSE = ("shift_row_mm", "shift_col_mm", "yaw_deg")
#: Starting values where the baseline's value sits on a flat stretch of the model (a rounded edge
#: narrower than the skin line's offset changes nothing).
_START = {"edge_mm": 8.0}
#: Points of the coarse scan of each candidate parameter before its local fit.
_SCAN = 5
#: Finite-difference steps (fraction of the range) where the default 0.2 % is too small: the
#: geometric parameters move the outline across pixels.
_STEP = {"sid_mm": 2e-3, "shift_row_mm": 5e-3, "shift_col_mm": 5e-3, "yaw_deg": 5e-3, "tilt_row_deg": 5e-3,
         "tilt_col_deg": 5e-3, "edge_mm": 5e-3}


@dataclass(frozen=True)
class XRaySettings:
    """Settings of :func:`diagnose_mammogram`.

    Attributes
    ----------
    square_mm : float
        Side of the checkerboard squares (training / held-out), mm.
    skin_band_mm : float
        Pixels closer than this to the measured outline are left out of the intensity fits and tests:
        the skin line's partial volume (and the mask the image was cut with) is not tissue
        attenuation. The outline is compared on its own (DICE, contour distance).
    min_square_pixels : int
        Held-out squares with fewer breast pixels are not test units.
    alpha : float
        Significance level of the claim.
    max_rounds : int
    candidates : tuple of str
    max_evaluations : int
        Forward-model evaluations per fit and free parameter.
    """

    square_mm: float = 12.0
    skin_band_mm: float = 5.0
    min_square_pixels: int = 40
    alpha: float = 0.05
    max_rounds: int = 4
    candidates: tuple = tuple(CANDIDATES)
    max_evaluations: int = 40

    def __post_init__(self):
        unknown = [c for c in self.candidates if c not in CANDIDATES]
        if unknown:
            raise InputError(f"unknown X-ray candidates {unknown}; known: {sorted(CANDIDATES)}")
        if not (self.square_mm > 0 and 0 < self.alpha < 1 and self.max_rounds >= 1):
            raise InputError("square_mm must be positive, alpha in (0, 1), max_rounds >= 1")


def checkerboard(shape, spacing_mm, square_mm: float, offset_mm=(0.0, 0.0)) -> tuple:
    """Square index map and parity: ``(squares (rows, cols) int, parity (rows, cols) bool)``.

    ``offset_mm`` shifts the squares' phase (rows, columns).
    """
    r = ((np.arange(shape[0]) * spacing_mm[0] + offset_mm[0]) // square_mm).astype(int)
    c = ((np.arange(shape[1]) * spacing_mm[1] + offset_mm[1]) // square_mm).astype(int)
    sq = r[:, None] * (c.max() + 1) + c[None, :]
    return sq, ((r[:, None] + c[None, :]) % 2 == 0)


def noise_floor(image: np.ndarray, mask: np.ndarray) -> float:
    """Pixel noise of a measured image (grey values): robust SD of the 4-neighbour Laplacian / sqrt(20).

    For white noise of SD s the Laplacian ``4 x - sum of 4 neighbours`` has
    SD ``sqrt(20) s``; smooth anatomy contributes little to it at 1 mm.
    """
    lap = 4 * image - (np.roll(image, 1, 0) + np.roll(image, -1, 0) + np.roll(image, 1, 1) + np.roll(image, -1, 1))
    inner = ndimage.binary_erosion(mask, iterations=2)
    v = lap[inner]
    if v.size < 10:
        raise InputError("the breast is too small to estimate the image noise")
    return float(1.4826 * np.median(np.abs(v - np.median(v))) / math.sqrt(20.0))


def evaluate(model: ChainModel, params: dict, *, pixels: np.ndarray | None = None) -> dict:
    """Every measure of the chain at ``params``: image similarity, outline, thickness, key points."""
    case = model.case
    y, body = model.image(params)
    px = case.mask if pixels is None else pixels
    out = {"image": compare_images(y, case.mammogram, px),
           "outline": outline_measures(body, case.mask, case.pixel_spacing_mm)}
    L, _ = model.paths(params)
    if case.thickness_mm is not None:
        out["thickness"] = thickness_measures(L, case.thickness_mm, case.mask, case.pixel_spacing_mm)
    kp = model.keypoints_on_detector(params)
    e = np.linalg.norm(kp - case.keypoints_image_mm[:, :2], axis=1)
    out["keypoints"] = {"mean_mm": float(e.mean()), "max_mm": float(e.max()), "each_mm": e.tolist()}
    return out


def refine_pose(model: ChainModel, params: dict | None = None, *, progress=None) -> dict:
    """The pose loop: in-plane shift and rotation about the beam that best align the pseudo X-ray.

    The thesis alternates ray casting and 2-D rigid registration until the
    2-D correction vanishes; this optimises the same three pose parameters
    of the 3-D placement directly on the similarity of the re-projected
    image (normalised cross-correlation over the measured breast and the
    model's, background included, so the outline counts).
    """
    p = dict(BASELINE if params is None else params)
    case = model.case
    region = ndimage.binary_dilation(case.mask, iterations=5)
    M = case.mammogram

    def cost(z):
        y, _ = model.image({**p, **dict(zip(_POSE, z))})
        return -masked_ncc(y, M, region)

    z0 = np.array([p[k] for k in _POSE])
    c0 = cost(z0)
    res = optimize.minimize(cost, z0, method="Powell",
                            bounds=[PARAMETERS[k][2] for k in _POSE],
                            options={"xtol": 2e-2, "ftol": 1e-5, "maxfev": 80})
    out = {**p, **dict(zip(_POSE, (float(v) for v in res.x)))}
    if progress:
        progress(f"pose refinement: shift ({out['shift_row_mm']:.2f}, {out['shift_col_mm']:.2f}) mm, "
                 f"yaw {out['yaw_deg']:.2f} deg; NCC {-c0:.4f} -> {-res.fun:.4f} ({res.nfev} projections)")
    return out


@dataclass
class _Split:
    fit: np.ndarray          # training pixels (bool image)
    held: np.ndarray         # held-out pixels
    units: list              # held-out squares: list of pixel index arrays (flat)


def _split(case, settings, *, phase=(0.0, 0.0), swap=False) -> _Split:
    sq, parity = checkerboard(case.shape, case.pixel_spacing_mm, settings.square_mm, offset_mm=phase)
    parity = parity ^ bool(swap)
    m = compared_pixels(case, settings.skin_band_mm)
    fit, held = m & parity, m & ~parity
    flat_sq, flat_held = sq.ravel(), held.ravel()
    units = []
    for s in np.unique(flat_sq[flat_held]):
        idx = np.flatnonzero(flat_held & (flat_sq == s))
        if idx.size >= settings.min_square_pixels:
            units.append(idx)
    if len(units) < 8:
        raise InputError(f"the breast gives only {len(units)} held-out squares of {settings.square_mm} mm: "
                         "too few to test a gain (use smaller squares)")
    return _Split(fit, held, units)


def compared_pixels(case, skin_band_mm: float) -> np.ndarray:
    """The measured breast without its skin band: the pixels whose intensities are compared."""
    dist = ndimage.distance_transform_edt(case.mask, sampling=case.pixel_spacing_mm)
    m = dist > float(skin_band_mm)
    if m.sum() < 100:
        raise InputError(f"only {int(m.sum())} breast pixels lie more than {skin_band_mm} mm inside the outline")
    return m


def _split_floor(model, params, case, settings) -> dict:
    """The baseline's held-out RMS on four checkerboards (two phases, both parities): their spread."""
    y, _ = model.image(params)
    vals = []
    for phase in ((0.0, 0.0), (0.5 * settings.square_mm, 0.5 * settings.square_mm)):
        for swap in (False, True):
            sp = _split(case, settings, phase=phase, swap=swap)
            r = _grey_residual(y, case.mammogram, sp.fit)
            vals.append(float(np.sqrt(np.mean(r[sp.held] ** 2))))
    return {"split_rms": vals, "split_spread": float(max(vals) - min(vals))}


def _grey_residual(y, measured, fit):
    """Measured minus model on every pixel, the affine grey map fitted on the ``fit`` pixels."""
    a, b = grey_map(y, measured, fit)
    return measured - (a + b * y)


def _residual_map(model, params, split):
    """The residual image of ``params`` (grey map from the split's training pixels)."""
    return _grey_residual(model.image(params)[0], model.case.mammogram, split.fit)


def _fit(model, base: dict, free: tuple, split, settings) -> tuple:
    """Least-squares fit of the ``free`` parameters on the training pixels, the rest at ``base``."""
    lo = np.array([PARAMETERS[k][2][0] for k in free])
    hi = np.array([PARAMETERS[k][2][1] for k in free])
    x0 = np.clip(np.array([_START.get(k, base[k]) if base[k] == BASELINE[k] else base[k] for k in free]), lo, hi)
    span = hi - lo
    # Finite-difference steps of 0.2 % of each range (scipy scales diff_step by max(1, |x|)).
    h = np.array([_STEP.get(k, 2e-3) for k in free]) * span

    def fun(x):
        return _residual_map(model, {**base, **dict(zip(free, x))}, split)[split.fit]

    t = time.perf_counter()
    # A coarse scan of each candidate parameter alone (five points across its range) picks the start: a
    # local fit from the baseline's value alone can stop on a slope that turns over further on.
    scanned = 0
    best_c = float(np.sum(fun(x0) ** 2))
    for i, k in enumerate(free):
        if k in _POSE:
            continue
        best_x = x0[i]
        for v in np.linspace(lo[i], hi[i], _SCAN + 2)[1:-1]:
            x = x0.copy()
            x[i] = v
            c = float(np.sum(fun(x) ** 2))
            scanned += 1
            if c < best_c:
                best_x, best_c = v, c
        x0[i] = best_x
    diff = h / np.maximum(1.0, np.abs(x0))
    # Tolerances far below what a held-out test can see: a 1e-5 relative change of the training sum of
    # squares is a thousandth of the floor's size.
    res = optimize.least_squares(fun, x0, bounds=(lo, hi), x_scale=span * 0.1, diff_step=diff,
                                 max_nfev=settings.max_evaluations * len(free), method="trf",
                                 ftol=1e-5, xtol=1e-4, gtol=1e-8)
    params = {**base, **dict(zip(free, (float(v) for v in res.x)))}
    return params, {"nfev": int(res.nfev) + scanned, "wall_s": time.perf_counter() - t}


def _heldout(residual, split) -> np.ndarray:
    """Mean square of a residual image on each held-out square."""
    r = residual.ravel()
    return np.array([float(np.mean(r[u] ** 2)) for u in split.units])


def _identifiability(model, params: dict, split, candidates) -> dict:
    """Which parameters the data fix at the final model, and which pairs they cannot tell apart.

    A forward-difference Jacobian of the training residual (the grey map
    refitted at each point) for the in-plane pose and every candidate's
    parameters; a parameter whose column is flat has no effect at this
    model (a kernel width of a zero amount), the others get their standard
    error and pairwise correlation from the Gauss-Newton covariance.
    """
    names = tuple(dict.fromkeys(_POSE + tuple(k for c in candidates for k in CANDIDATES[c][0])))
    r0 = _residual_map(model, params, split)[split.fit]
    cols, used, flat = [], [], []
    for k in names:
        lo, hi = PARAMETERS[k][2]
        h = _STEP.get(k, 2e-3) * (hi - lo)
        x = params[k] + h if params[k] + h <= hi else params[k] - h
        col = (_residual_map(model, {**params, k: x}, split)[split.fit] - r0) / (x - params[k])
        if np.linalg.norm(col) * abs(h) < 1e-6 * np.linalg.norm(r0):
            flat.append(k)
        else:
            cols.append(col)
            used.append(k)
    if not cols:
        return {"no_effect_here": flat}
    J = np.stack(cols, axis=1)
    n = len(r0)
    cov = np.linalg.pinv(J.T @ J) * float(r0 @ r0) / max(n - len(used), 1)
    sd = np.sqrt(np.clip(np.diag(cov), 0, None))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(sd, sd)
    pairs = [{"a": used[i], "b": used[j], "correlation": float(corr[i, j])}
             for i in range(len(used)) for j in range(i + 1, len(used)) if np.isfinite(corr[i, j])]
    return {"se": {k: float(v) for k, v in zip(used, sd)}, "no_effect_here": flat,
            "correlations": pairs, "confounded": [p for p in pairs if abs(p["correlation"]) > 0.9]}


@dataclass
class XRayDiagnosis:
    """The result of :func:`diagnose_mammogram` (strict-JSON ready through :meth:`to_dict`)."""

    baseline: dict
    final: dict
    claimed: list
    claims: list
    rounds: list
    measures: dict
    floor: dict
    identifiability: dict
    residual_baseline: np.ndarray = field(repr=False)
    residual_final: np.ndarray = field(repr=False)
    split: _Split = field(repr=False)
    wall_s: float = 0.0

    def to_dict(self) -> dict:
        return {"baseline": self.baseline, "final": self.final, "claimed": self.claimed, "claims": self.claims,
                "rounds": self.rounds,
                "measures": self.measures, "floor": self.floor, "identifiability": self.identifiability,
                "wall_s": self.wall_s}


def _regions(model, residual, split):
    case = model.case
    m = case.mask
    dist = ndimage.distance_transform_edt(m, sampling=case.pixel_spacing_mm)
    out = {}
    sel = {"inner": m & (dist > 10.0), "edge band (skin band to 10 mm)": m & (dist <= 10.0)}
    if case.glandularity_map is not None:
        g = case.glandularity_map
        med = float(np.median(g[m]))
        sel["dense"] = m & (g > med)
        sel["fatty"] = m & (g <= med)
    for k, s in sel.items():
        r = residual[s & split.held]
        out[k] = {"pixels": int(r.size), "mean": float(r.mean()) if r.size else float("nan"),
                  "rms": float(np.sqrt((r ** 2).mean())) if r.size else float("nan")}
    return out


def diagnose_mammogram(model: ChainModel, *, settings: XRaySettings | None = None, progress=None) -> XRayDiagnosis:
    """Baseline, candidates in greedy rounds, held-out gains and the final model of a measured mammogram."""
    settings = XRaySettings() if settings is None else settings
    say = progress or (lambda s: None)
    t0 = time.perf_counter()
    case = model.case
    split = _split(case, settings)
    base = refine_pose(model, BASELINE, progress=say)
    base, info = _fit(model, base, _POSE, split, settings)
    say(f"pose on the breast's intensities: shift ({base['shift_row_mm']:.2f}, {base['shift_col_mm']:.2f}) mm, "
        f"yaw {base['yaw_deg']:.2f} deg ({info['nfev']} projections)")
    r_all = _residual_map(model, base, split)
    base_units = _heldout(r_all, split)
    sizes = np.array([len(x) for x in split.units], dtype=float)

    def rms(units):
        """Held-out RMS over the test squares (each square's mean square weighted by its pixels)."""
        return float(np.sqrt(np.sum(units * sizes) / sizes.sum()))

    noise = noise_floor(case.mammogram, case.mask)
    # The floor: how much the baseline's held-out RMS moves with the choice of checkerboard alone.
    floor = {**_split_floor(model, base, case, settings), "noise_sd": noise,
             "rule": "claimed when the held-out RMS gain exceeds the spread of the baseline's held-out RMS "
                     "over four checkerboards and p < alpha"}
    say(f"baseline: held-out residual RMS {rms(base_units):.2f} grey values (noise {noise:.2f}, "
        f"floor {floor['split_spread']:.2f})")
    current, current_units, claimed, rounds, claims = dict(base), base_units, [], [], []
    r_final = r_all
    remaining = list(settings.candidates)
    for rnd in range(1, settings.max_rounds + 1):
        rows = []
        for name in remaining:
            # The candidate's parameters on top of the current model (the claimed ones stay where their round
            # put them), and the in-plane pose with every model, as the thesis' pose loop runs with each.
            free = tuple(dict.fromkeys(CANDIDATES[name][0] + _POSE))
            params, info = _fit(model, current, free, split, settings)
            res_map = _residual_map(model, params, split)
            units = _heldout(res_map, split)
            gain = rms(current_units) - rms(units)
            if np.allclose(units, current_units, rtol=1e-9, atol=0.0):
                cmp = {"p": 1.0, "test": "none", "why": "the fit left the held-out residual unchanged"}
            else:
                cmp = compare_models({"current": np.sqrt(current_units), name: np.sqrt(units)}, paired=True,
                                     alpha=settings.alpha)
            # one-sided: the candidate must lower the residual
            p = float(cmp["p"]) if gain > 0 else 1.0
            row = {"candidate": name, "free": list(free), "estimate": {k: params[k] for k in CANDIDATES[name][0]},
                   "heldout_rms": rms(units), "gain": gain, "p": p, "test": cmp["test"], "why": cmp["why"],
                   "fit_evaluations": info["nfev"], "fit_s": info["wall_s"],
                   "verdict": "claimed" if (p < settings.alpha and gain > floor["split_spread"]) else (
                       "below the floor" if p < settings.alpha else "not significant")}
            rows.append((row, params, units, res_map))
            say(f"round {rnd}: {name}: held-out RMS {row['heldout_rms']:.2f} (gain {gain:+.2f}, p {p:.2g}) "
                f"{row['estimate']} [{row['verdict']}]")
        ok = [r for r in rows if r[0]["verdict"] == "claimed"]
        best = max(ok, key=lambda r: r[0]["gain"]) if ok else None
        for r in ok:                    # one claim per round: the largest gain
            if r is not best:
                r[0]["verdict"] = f"passes, smaller gain than {best[0]['candidate']}"
        rounds.append({"round": rnd, "rows": [r[0] for r in rows],
                       "claimed": best[0]["candidate"] if best else None})
        # A claim's alternatives: candidates of its round that explain as much (within the floor) and, in
        # the next round, add nothing on top of it: the data cannot tell them apart.
        if claims:
            prev = claims[-1]
            adds = {r[0]["candidate"]: r[0]["gain"] for r in rows}
            prev["alternatives"] = [c for c in prev.pop("_near") if adds.get(c, 0.0) <= floor["split_spread"]]
        if best is None:
            break
        claims.append({"candidate": best[0]["candidate"], "round": rnd, "gain": best[0]["gain"],
                       "_near": [r[0]["candidate"] for r in ok if r is not best
                                 and r[0]["gain"] >= best[0]["gain"] - floor["split_spread"]]})
        claimed.append(best[0]["candidate"])
        current, current_units, r_final = best[1], best[2], best[3]
        remaining.remove(best[0]["candidate"])
        if not remaining:
            break
    for c in claims:                     # the last claim, if no round followed it
        if "_near" in c:
            c["alternatives"] = [] if not c["_near"] else [f"{n} (untested after it)" for n in c.pop("_near")]
            c.pop("_near", None)
    ident = _identifiability(model, current, split, settings.candidates)
    measures = {"baseline": evaluate(model, base), "final": evaluate(model, current)}
    for k, r, u in (("baseline", r_all, base_units), ("final", r_final, current_units)):
        measures[k]["heldout_rms"] = rms(u)
        measures[k]["regions"] = _regions(model, r, split)
    if claimed:
        cmp = compare_models({"baseline": np.sqrt(base_units), "final": np.sqrt(current_units)}, paired=True,
                             alpha=settings.alpha)
    else:
        cmp = {"p": 1.0, "test": "none", "why": "nothing claimed: the final model is the baseline"}
    measures["gain"] = {"heldout_rms_baseline": rms(base_units), "heldout_rms_final": rms(current_units),
                        "p": float(cmp["p"]), "test": cmp["test"], "why": cmp["why"],
                        "units": len(split.units), "square_mm": settings.square_mm}
    measures["unexplained"] = {"heldout_rms": rms(current_units), "noise_sd": noise,
                               "ratio_to_noise": rms(current_units) / noise if noise > 0 else float("inf")}
    return XRayDiagnosis(baseline=base, final=current, claimed=claimed, claims=claims, rounds=rounds,
                         measures=measures,
                         floor=floor, identifiability=ident, residual_baseline=r_all, residual_final=r_final,
                         split=split, wall_s=time.perf_counter() - t0)
