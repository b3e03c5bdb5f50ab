"""Statistics of error samples: the tests of the thesis' tables, chosen by their assumptions.

Thin, documented wrappers of :mod:`scipy.stats` that return plain dicts, and
:func:`compare_models`, which turns per-model error samples into a
thesis-style table: mean +- standard error (n) per model, the test used and
why, and p-values.
"""

from __future__ import annotations

import numpy as np
from scipy import stats

from ..errors import InputError

__all__ = ["describe", "shapiro_wilk", "levene", "paired_t", "independent_t", "one_way_anova", "tukey_hsd",
           "compare_models", "format_comparison"]


def _sample(x, name="sample", min_n=1):
    a = np.asarray(x, dtype=float).ravel()
    if a.size < min_n:
        raise InputError(f"{name} needs at least {min_n} values, got {a.size}")
    if not np.all(np.isfinite(a)):
        raise InputError(f"{name} contains non-finite values")
    return a


def describe(x) -> dict:
    """n, mean, standard deviation, standard error, median and 95th percentile."""
    a = np.asarray(x, dtype=float).ravel()
    a = a[np.isfinite(a)]
    n = int(a.size)
    if n == 0:
        return {"n": 0, "mean": float("nan"), "sd": float("nan"), "se": float("nan"),
                "median": float("nan"), "p95": float("nan")}
    sd = float(a.std(ddof=1)) if n > 1 else 0.0
    return {"n": n, "mean": float(a.mean()), "sd": sd, "se": sd / np.sqrt(n),
            "median": float(np.median(a)), "p95": float(np.percentile(a, 95))}


def shapiro_wilk(x) -> dict:
    """Shapiro-Wilk normality test: ``{"W", "p"}``."""
    a = _sample(x, min_n=3)
    r = stats.shapiro(a)
    return {"W": float(r.statistic), "p": float(r.pvalue)}


def levene(*samples) -> dict:
    """Levene's test of equal variances (median-centred, Brown-Forsythe): ``{"W", "p"}``."""
    if len(samples) < 2:
        raise InputError("levene needs at least two samples")
    r = stats.levene(*[_sample(s, min_n=2) for s in samples], center="median")
    return {"W": float(r.statistic), "p": float(r.pvalue)}


def paired_t(a, b) -> dict:
    """Paired t-test of a - b: ``{"t", "p", "df"}``."""
    x, y = _sample(a, "a", 2), _sample(b, "b", 2)
    if x.shape != y.shape:
        raise InputError(f"paired samples must have the same length, got {x.size} and {y.size}")
    r = stats.ttest_rel(x, y)
    return {"t": float(r.statistic), "p": float(r.pvalue), "df": int(x.size - 1)}


def independent_t(a, b, *, equal_var: bool = True) -> dict:
    """Student's (equal variances) or Welch's t-test: ``{"t", "p", "equal_var"}``."""
    r = stats.ttest_ind(_sample(a, "a", 2), _sample(b, "b", 2), equal_var=equal_var)
    return {"t": float(r.statistic), "p": float(r.pvalue), "equal_var": bool(equal_var)}


def one_way_anova(*samples) -> dict:
    """One-way ANOVA: ``{"F", "p"}``."""
    if len(samples) < 2:
        raise InputError("ANOVA needs at least two samples")
    r = stats.f_oneway(*[_sample(s, min_n=2) for s in samples])
    return {"F": float(r.statistic), "p": float(r.pvalue)}


def tukey_hsd(samples: dict) -> dict:
    """Tukey's honestly significant difference: p-value per pair ``"A vs B"``."""
    names = list(samples)
    r = stats.tukey_hsd(*[_sample(samples[k], k, 2) for k in names])
    return {f"{names[i]} vs {names[j]}": float(r.pvalue[i, j])
            for i in range(len(names)) for j in range(i + 1, len(names))}


def compare_models(samples: dict, *, paired: bool = False, alpha: float = 0.05) -> dict:
    """Compare error samples of several models the way the thesis' tables do.

    Parameters
    ----------
    samples : dict of name -> array
        Errors (e.g. block-matching magnitudes in mm) per model; for
        ``paired`` the samples are matched element by element (same blocks).
    paired : bool
    alpha : float
        Level of the assumption tests.

    Returns
    -------
    dict
        ``rows`` (name, n, mean, se, sd, median), ``normality`` (Shapiro-Wilk
        per model), ``test`` (its name), ``why`` (the assumptions that chose
        it) and ``p`` (a float for two models, a dict per pair for more) with
        the overall ``p_overall`` for several models.
    """
    if len(samples) < 2:
        raise InputError("compare_models needs at least two models")
    data = {k: _sample(v, k, 3) for k, v in samples.items()}
    names = list(data)
    rows = [{"name": k, **describe(v)} for k, v in data.items()]
    if paired:
        lens = {len(v) for v in data.values()}
        if len(lens) != 1:
            raise InputError(f"paired samples must have the same length, got {sorted(lens)}")
    normal = {k: shapiro_wilk(v if not paired else v - data[names[0]] if k != names[0] else v)
              for k, v in data.items()}
    all_normal = all(r["p"] > alpha for r in normal.values())
    out = {"rows": rows, "normality": normal}
    if len(names) == 2:
        a, b = data[names[0]], data[names[1]]
        if paired:
            diff_normal = shapiro_wilk(a - b)["p"] > alpha
            if diff_normal:
                out.update(test="paired t-test", p=paired_t(a, b)["p"],
                           why="paired samples with normally distributed differences (Shapiro-Wilk)")
            else:
                out.update(test="Wilcoxon signed-rank", p=float(stats.wilcoxon(a, b).pvalue),
                           why="paired samples; differences not normal (Shapiro-Wilk p <= alpha)")
        else:
            eq = levene(a, b)["p"] > alpha
            if all_normal:
                out.update(test="Student t-test" if eq else "Welch t-test",
                           p=independent_t(a, b, equal_var=eq)["p"],
                           why=("normal samples (Shapiro-Wilk) with "
                                + ("equal" if eq else "unequal") + " variances (Levene)"))
            else:
                out.update(test="Mann-Whitney U", p=float(stats.mannwhitneyu(a, b).pvalue),
                           why="a sample is not normal (Shapiro-Wilk p <= alpha)")
        return out
    eq = levene(*data.values())["p"] > alpha
    if all_normal and eq and not paired:
        out.update(test="one-way ANOVA + Tukey HSD", p_overall=one_way_anova(*data.values())["p"],
                   p=tukey_hsd(data), why="normal samples with equal variances (Shapiro-Wilk, Levene)")
    else:
        out.update(test="Kruskal-Wallis + pairwise Mann-Whitney U (Bonferroni)",
                   p_overall=float(stats.kruskal(*data.values()).pvalue),
                   why="samples not normal or variances unequal (Shapiro-Wilk, Levene)" + (
                       "; paired designs with >2 models are compared as independent" if paired else ""))
        m = len(names) * (len(names) - 1) // 2
        out["p"] = {f"{names[i]} vs {names[j]}": min(1.0, m * float(stats.mannwhitneyu(data[names[i]],
                                                                                        data[names[j]]).pvalue))
                    for i in range(len(names)) for j in range(i + 1, len(names))}
    return out


def format_comparison(result: dict, unit: str = "mm") -> str:
    """The comparison as a thesis-style text table."""
    lines = [f"{'model':<16} {'mean +- SE (n)':>26} {'median':>8}"]
    for r in result["rows"]:
        lines.append(f"{r['name']:<16} {r['mean']:>10.3f} +- {r['se']:<6.3f} ({r['n']:>5}) {unit} "
                     f"{r['median']:>8.3f}")
    lines.append(f"test: {result['test']} ({result['why']})")
    p = result["p"]
    if isinstance(p, dict):
        if "p_overall" in result:
            lines.append(f"overall p = {result['p_overall']:.3g}")
        for k, v in p.items():
            lines.append(f"  {k}: p = {v:.3g}")
    else:
        lines.append(f"p = {p:.3g}")
    return "\n".join(lines)
