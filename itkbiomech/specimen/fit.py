"""Models of a compression test and their least-squares fits.

A model of the test is a material law with its parameters, the friction of
the plates, the compressibility and a contact offset. Its compressive nominal
stress at engineering strain e is

    P(e) = r(e; mu) P_hom(1 - e_eff),   e_eff = max(e - offset / H, 0),

with ``P_hom`` the homogeneous uniaxial stress of the law
(:mod:`itkbiomech.mechanics.homogeneous`; compressible: the lateral stretch
that frees the sides, solved per sample) and ``r`` the ratio of the plate
force of the FE model with friction ``mu`` to the homogeneous force, from
:func:`friction_ratio` (1 for frictionless plates, where the FE solution *is*
the homogeneous one). Stresses are in kPa, as in the test files; the laws'
stress-like parameters too.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np
from scipy import optimize, stats

from ..errors import InputError, MaterialError
from ..mechanics import Hyperelastic
from ..mechanics.homogeneous import nominal_stress
from ..mechanics.kernels import isochoric_principal
from ..mechanics.materials import _stress_like, energy_terms, initial_shear_modulus
from .model import Cylinder, FESettings, compress

#: The laws a test is fitted with, by name: (law of ``mechanics.LAWS``, parameter count).
LAW_VARIANTS = {
    "neo-hookean": ("neo-hookean", 1),
    "mooney-rivlin-2": ("mooney-rivlin", 2),
    "mooney-rivlin-3": ("mooney-rivlin", 3),
    "yeoh-1": ("yeoh", 1),
    "yeoh-2": ("yeoh", 2),
    "yeoh-3": ("yeoh", 3),
    "polynomial-2": ("polynomial", 5),
    "ogden-1": ("ogden", 2),
    "ogden-2": ("ogden", 4),
    "ogden-3": ("ogden", 6),
    "veronda-westmann": ("veronda-westmann", 2),
    "humphrey": ("humphrey", 2),
}


@dataclass(frozen=True)
class TestModel:
    """A model of a compression test (stresses in kPa).

    Attributes
    ----------
    variant : str
        A key of :data:`LAW_VARIANTS`.
    parameters : tuple
        The law's parameters, stress-like ones in kPa.
    mu : float
        Coulomb friction of the plates (0: frictionless; >= BONDED_MU: bonded).
    offset_mm : float
        Plate travel before the specimen is loaded, mm.
    poisson : float or None
        Small-strain Poisson's ratio; None: incompressible.
    """

    variant: str
    parameters: tuple
    mu: float = 0.0
    offset_mm: float = 0.0
    poisson: float | None = None

    @property
    def law(self) -> str:
        return LAW_VARIANTS[self.variant][0]

    @property
    def mu0_kpa(self) -> float:
        """Initial shear modulus, kPa."""
        return initial_shear_modulus(self.law, self.parameters)

    def material(self, kappa_ratio: float = 1.0e3) -> Hyperelastic:
        """The law as an FE material (Pa)."""
        p = tuple(v * 1e3 if s else v for v, s in zip(self.parameters, _stress_like(self.law)))
        return Hyperelastic(law=self.law, parameters=p, kappa_ratio=kappa_ratio)

    def to_json(self) -> dict:
        return {"law": self.variant, "parameters": list(self.parameters), "parameter_names": parameter_names(
            self.variant), "mu": self.mu, "offset_mm": self.offset_mm, "poisson": self.poisson,
            "mu0_kpa": self.mu0_kpa}


def parameter_names(variant: str) -> list:
    law, n = LAW_VARIANTS[variant]
    names = {"neo-hookean": ["c10"], "mooney-rivlin": ["c10", "c01", "c11"], "yeoh": ["c10", "c20", "c30"],
             "polynomial": ["c10", "c01", "c20", "c11", "c02"],
             "ogden": ["mu1", "alpha1", "mu2", "alpha2", "mu3", "alpha3"],
             "veronda-westmann": ["c1", "c2"], "humphrey": ["c1", "c2"]}[law]
    return names[:n]


def homogeneous_stress_kpa(law, parameters, strain, *, offset_strain: float = 0.0, poisson=None) -> np.ndarray:
    """Compressive nominal stress (kPa) of homogeneous uniaxial compression to ``strain``.

    Incompressible (``poisson`` None): the closed forms. Compressible: the
    decoupled law with ``kappa/2 (J - 1)^2``, ``kappa`` from the small-strain
    Poisson's ratio, and the lateral stretch that makes the lateral stress
    zero, per sample.
    """
    e = np.maximum(np.asarray(strain, dtype=float) - offset_strain, 0.0)
    lam = 1.0 - e
    if np.any(lam <= 0):
        raise InputError(f"strain must stay below 1, got {e.max():.4g}")
    if poisson is None:
        return -nominal_stress(law, parameters, lam, "uniaxial")
    mu0 = initial_shear_modulus(law, parameters)
    kappa = 2.0 * mu0 * (1.0 + poisson) / (3.0 * (1.0 - 2.0 * poisson))
    poly, og, ex = energy_terms(law, parameters)
    og_mu, og_al = np.ascontiguousarray(og[:, 0]), np.ascontiguousarray(og[:, 1])
    ex_c, ex_k = np.ascontiguousarray(ex[:, 0]), np.ascontiguousarray(ex[:, 1])
    psi = np.empty(3)
    dpsi = np.empty((3, 3))

    def cauchy(l1, t):
        J = l1 * t * t
        f = J ** (-1.0 / 3.0)
        s = np.array([(f * l1) ** 2, (f * t) ** 2, (f * t) ** 2])
        isochoric_principal(s, poly, og_mu, og_al, ex_c, ex_k, psi, dpsi)
        tau = psi - psi.mean()
        p = kappa * (J - 1.0)
        return tau[0] / J + p, tau[1] / J + p

    out = np.zeros(len(lam))
    for i, l1 in enumerate(lam):
        if l1 >= 1.0:
            continue
        t_inc = l1 ** -0.5
        lo, hi = 1.0, 2.0 * t_inc
        t = optimize.brentq(lambda t: cauchy(l1, t)[1], lo, hi, xtol=1e-14)
        out[i] = -cauchy(l1, t)[0] * t * t
    return out


@dataclass
class FrictionRatio:
    """FE plate force over homogeneous force against strain, for one friction coefficient.

    Attributes
    ----------
    mu : float
    strain, ratio : ndarray
        Where the FE solve reached (a solve that stopped early holds its last
        ratio beyond: ``reached_strain``, the last strain, says where).
    wall_s, newton_iterations, dofs : the FE cost.
    law_variant : str
        The law the ratio was computed with (it depends on the law's shape,
        not its scale).
    """

    mu: float
    strain: np.ndarray
    ratio: np.ndarray
    wall_s: float
    newton_iterations: int
    dofs: int
    law_variant: str

    @property
    def reached_strain(self) -> float:
        return float(self.strain[-1])

    def __call__(self, strain) -> np.ndarray:
        return np.interp(np.asarray(strain, dtype=float), self.strain, self.ratio)


def friction_ratio(model: TestModel, specimen: Cylinder, max_strain: float, mu: float,
                   settings: FESettings | None = None) -> FrictionRatio:
    """Run the FE compression of ``model``'s law with friction ``mu`` and return its force ratio."""
    travel = max_strain * specimen.height_mm
    curve = compress(specimen, model.material(), travel, mu=mu, settings=settings)
    e = curve.compression_mm[1:] / specimen.height_mm
    hom = homogeneous_stress_kpa(model.law, model.parameters, e) * specimen.area_mm2 * 1e-3   # N
    ratio = curve.force_n[1:] / hom
    # at vanishing strain both forces vanish: hold the first ratio
    e = np.concatenate([[0.0], e])
    ratio = np.concatenate([[ratio[0]], ratio])
    return FrictionRatio(mu, e, ratio, curve.wall_s, curve.newton_iterations, curve.dofs,
                         model.variant)


@dataclass
class Fit:
    """A fitted test model with its residuals and evidence.

    Attributes
    ----------
    model : TestModel
    sse : float
        Sum of squared stress residuals on the fit curve, kPa^2.
    n : int
        Samples fitted.
    k : int
        Free parameters.
    aic : float
        Akaike's criterion n ln(SSE / n) + 2 k.
    correlation : ndarray or None
        Correlation matrix of the free parameters (from the Jacobian).
    free : list of str
        The free parameters' names, in the order of ``correlation``.
    """

    model: TestModel
    sse: float
    n: int
    k: int
    correlation: np.ndarray | None = None
    free: list = field(default_factory=list)

    @property
    def aic(self) -> float:
        return self.n * math.log(max(self.sse, 1e-300) / self.n) + 2 * self.k

    @property
    def rms_kpa(self) -> float:
        return math.sqrt(self.sse / self.n)


def _starts(variant: str, mu0: float):
    """Starting parameter sets (kPa) of a law from the small-strain shear modulus ``mu0``."""
    law, n = LAW_VARIANTS[variant]
    if law == "neo-hookean":
        return [(mu0 / 2,)]
    if law == "mooney-rivlin":
        return [(mu0 / 4, mu0 / 4, 0.0)[:n], (mu0 / 2, 0.0, 0.0)[:n]]
    if law == "yeoh":
        return [(mu0 / 2, 0.0, 0.0)[:n], (mu0 / 2, mu0 / 20, 0.0)[:n]]
    if law == "polynomial":
        return [(mu0 / 4, mu0 / 4, 0.0, 0.0, 0.0)]
    if law == "ogden":
        out = []
        for a in (2.0, 4.0, 7.0, -2.0):
            s = [2 * mu0 / a, a]
            if n >= 4:
                s += [0.05 * mu0 / 2.0 * np.sign(-a), -2.0 * np.sign(a)]
            if n >= 6:
                s += [0.02 * mu0 / 8.0, 8.0]
            out.append(tuple(s))
        return out
    if law == "veronda-westmann":
        return [(mu0 / 0.3, 0.3), (mu0 / 1.0, 1.0)]
    return [(mu0 / 0.6, 0.3), (mu0 / 2.0, 1.0)]


def _bounds(variant: str):
    law, n = LAW_VARIANTS[variant]
    lo = np.full(n, -np.inf)
    hi = np.full(n, np.inf)
    if law in ("veronda-westmann", "humphrey"):
        lo[:] = [0.0, 1e-6]
        hi[1] = 50.0
    if law == "neo-hookean":
        lo[0] = 0.0
    if law == "ogden":
        lo[1::2], hi[1::2] = -30.0, 30.0
    return lo, hi


def fit_model(curve, base: TestModel, *, variant: str | None = None, free_extra=(), ratio=None,
              max_strain: float | None = None, weights=None) -> Fit:
    """Least-squares fit of a test model to a series curve.

    Parameters
    ----------
    curve : SeriesCurve
        The measured mean curve (kPa).
    base : TestModel
        The model to start from (its law, friction, offset, compressibility).
    variant : str, optional
        Fit this law instead of the base's (all its parameters free).
    free_extra : sequence of {"offset", "poisson"}
        Effects fitted along with the law.
    ratio : FrictionRatio, optional
        The friction ratio the prediction is multiplied by (``base.mu``'s).
    max_strain : float, optional
        Fit only samples up to this strain (the small-strain baseline).

    Returns
    -------
    Fit
    """
    variant = variant or base.variant
    e = curve.strain
    y = curve.stress_kpa
    keep = e > 0
    if max_strain is not None:
        keep &= e <= max_strain + 1e-12
    e, y = e[keep], y[keep]
    if len(e) < 3:
        raise InputError(f"series {curve.series}: {len(e)} samples to fit; need at least 3")
    H = curve.specimen.height_mm
    r = np.ones_like(e) if ratio is None else ratio(e)
    n_law = LAW_VARIANTS[variant][1]
    law = LAW_VARIANTS[variant][0]
    extra = list(free_extra)
    lo, hi = _bounds(variant)
    lo, hi = list(lo), list(hi)
    for name in extra:
        if name == "offset":
            lo.append(0.0)
            hi.append(0.1 * H)
        elif name == "poisson":
            lo.append(0.3)
            hi.append(0.49999)
        else:
            raise InputError(f"free_extra {name!r} is not one of 'offset', 'poisson'")
    scale = max(float(np.max(np.abs(y))), 1e-9)

    def unpack(x):
        p = tuple(float(v) for v in x[:n_law])
        kw = {"offset_mm": base.offset_mm, "poisson": base.poisson}
        for name, v in zip(extra, x[n_law:]):
            kw["offset_mm" if name == "offset" else "poisson"] = float(v)
        return p, kw

    def residual(x):
        p, kw = unpack(x)
        try:
            Hyperelastic(law=law, parameters=tuple(v * 1e3 if s else v for v, s in zip(p, _stress_like(law))))
            pred = r * homogeneous_stress_kpa(law, p, e, offset_strain=kw["offset_mm"] / H, poisson=kw["poisson"])
        except (MaterialError, ValueError, RuntimeError, FloatingPointError, ZeroDivisionError):
            return np.full(len(e), 10.0 * scale)
        if not np.all(np.isfinite(pred)):
            return np.full(len(e), 10.0 * scale)
        return pred - y

    # small-strain shear modulus: E = 3 mu0 from the first 5 % of strain
    small = (e <= 0.05)
    if small.sum() >= 2:
        mu0 = max(float(np.polyfit(e[small], y[small] / r[small], 1)[0]) / 3.0, 1e-6 * scale)
    else:
        mu0 = y[0] / e[0] / 3.0
    if variant == base.variant and base.parameters:
        starts = [tuple(base.parameters)] + list(_starts(variant, mu0))
    else:
        starts = list(_starts(variant, mu0))
    best = None
    with np.errstate(all="ignore"):
        for s in starts:
            x0 = list(s) + [{"offset": 0.02 * H if base.offset_mm == 0 else base.offset_mm,
                             "poisson": 0.49 if base.poisson is None else base.poisson}[nm] for nm in extra]
            x0 = np.clip(np.array(x0, dtype=float), np.array(lo) + 1e-9, np.array(hi) - 1e-9)
            try:
                sol = optimize.least_squares(residual, x0, bounds=(lo, hi), x_scale="jac", max_nfev=400 * len(x0))
            except ValueError:
                continue
            if best is None or sol.cost < best.cost:
                best = sol
    if best is None:
        raise InputError(f"no start of the {variant} fit gave a valid material")
    p, kw = unpack(best.x)
    model = dataclasses.replace(base, variant=variant, parameters=p, **kw)
    corr = None
    try:
        JtJ = best.jac.T @ best.jac
        cov = np.linalg.pinv(JtJ)
        d = np.sqrt(np.clip(np.diag(cov), 1e-300, None))
        corr = cov / np.outer(d, d)
    except (np.linalg.LinAlgError, ValueError):
        pass
    return Fit(model, float(2.0 * best.cost), len(e), len(best.x), corr, parameter_names(variant) + extra)


def predict_kpa(model: TestModel, strain, height_mm: float, ratio=None) -> np.ndarray:
    """A model's compressive nominal stress (kPa) at engineering strain ``strain``."""
    e = np.asarray(strain, dtype=float)
    r = np.ones_like(e) if ratio is None else ratio(e)
    return r * homogeneous_stress_kpa(model.law, model.parameters, e, offset_strain=model.offset_mm / height_mm,
                                      poisson=model.poisson)


def binned_rms(residual: np.ndarray, n_bins: int) -> np.ndarray:
    """RMS of consecutive residual samples in ``n_bins`` bins of equal count."""
    return np.array([math.sqrt(float(np.mean(b ** 2))) for b in np.array_split(residual, n_bins)])


def paired_test(errors_current, errors_candidate) -> float:
    """One-sided Wilcoxon signed-rank p-value that the candidate's binned errors are smaller."""
    a = np.concatenate(errors_current)
    b = np.concatenate(errors_candidate)
    d = a - b
    if np.allclose(d, 0.0):
        return 1.0
    return float(stats.wilcoxon(a, b, alternative="greater", zero_method="zsplit").pvalue)


__all__ = ["LAW_VARIANTS", "TestModel", "Fit", "FrictionRatio", "friction_ratio", "fit_model", "predict_kpa",
           "homogeneous_stress_kpa", "binned_rms", "paired_test", "parameter_names"]
