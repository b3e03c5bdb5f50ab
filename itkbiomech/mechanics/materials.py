"""Hyperelastic materials (SI units: Pa, kg/m^3).

The neo-Hookean materials share the decoupled strain energy

.. math:: W = C_1 (J^{-2/3} I_1 - 3) + \\frac{\\kappa}{2} (J - 1)^2,

whose isochoric part is the incompressible neo-Hookean ``W = C1 (I1 - 3)``
of the thesis (``mu = 2 C1``) and whose volumetric part is the penalty that
makes it nearly incompressible. This is also exactly NiftySim's
neo-Hookean (``mu/2 (I1bar - 3) + kappa/2 (J - 1)^2``), so the same element
code serves like-for-like comparisons. In the (default) mean-dilatation
element the volumetric term is evaluated once per element with the
element's volume ratio theta in place of J; :class:`TransverselyIsotropic`
adds a fibre term, and :class:`Hyperelastic` replaces the isochoric part by
any law of :data:`LAWS` (Mooney-Rivlin, Yeoh, polynomial, Ogden,
Veronda-Westmann, Humphrey) with the same volumetric penalty.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import MaterialError


def _check_positive(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value) or value <= 0.0:
        raise MaterialError(f"{name} must be a finite positive number, got {value!r}")
    return value


@dataclass(frozen=True)
class NeoHookean:
    """Nearly incompressible neo-Hookean solid.

    Parameters
    ----------
    c1 : float
        Neo-Hookean constant C1 in Pa (shear modulus mu = 2 C1).
    kappa : float, optional
        Bulk modulus in Pa. Default ``kappa_ratio * c1``.
    density : float
        Reference mass density in kg/m^3 (used by gravity loads).
    kappa_ratio : float
        kappa / C1 when ``kappa`` is not given (default 1e3, i.e. a
        small-strain Poisson's ratio of 0.4990).
    """

    c1: float
    kappa: float | None = None
    density: float = 1000.0
    kappa_ratio: float = 1.0e3

    def __post_init__(self):
        c1 = _check_positive("NeoHookean.c1 (Pa)", self.c1)
        ratio = _check_positive("NeoHookean.kappa_ratio", self.kappa_ratio)
        kappa = ratio * c1 if self.kappa is None else _check_positive("NeoHookean.kappa (Pa)", self.kappa)
        object.__setattr__(self, "c1", c1)
        object.__setattr__(self, "kappa", kappa)
        object.__setattr__(self, "density", _check_positive("NeoHookean.density (kg/m^3)", self.density))

    @property
    def mu(self) -> float:
        """Small-strain shear modulus in Pa."""
        return 2.0 * self.c1

    @property
    def poisson_ratio(self) -> float:
        """Small-strain Poisson's ratio implied by (mu, kappa)."""
        return (3 * self.kappa - 2 * self.mu) / (2 * (3 * self.kappa + self.mu))

    @classmethod
    def from_niftysim(cls, mu: float, kappa: float, density: float = 1000.0) -> "NeoHookean":
        """NiftySim's neo-Hookean: shear modulus ``mu`` and bulk modulus ``kappa`` in Pa."""
        mu = _check_positive("NiftySim mu (Pa)", mu)
        return cls(c1=mu / 2.0, kappa=kappa, density=density)

    @classmethod
    def from_shear_poisson(cls, mu: float, nu: float, density: float = 1000.0) -> "NeoHookean":
        """From the shear modulus ``mu`` (Pa) and Poisson's ratio ``nu`` (< 0.5)."""
        mu = _check_positive("shear modulus mu (Pa)", mu)
        if not (-1.0 < nu < 0.5):
            raise MaterialError(f"Poisson's ratio must be in (-1, 0.5), got {nu!r}")
        kappa = 2.0 * mu * (1.0 + nu) / (3.0 * (1.0 - 2.0 * nu))
        return cls(c1=mu / 2.0, kappa=kappa, density=density)

    def with_c1(self, c1: float) -> "NeoHookean":
        """Same material with a new C1, keeping kappa / C1."""
        return NeoHookean(c1=c1, kappa=self.kappa / self.c1 * c1, density=self.density)


@dataclass(frozen=True)
class TransverselyIsotropic(NeoHookean):
    """Neo-Hookean matrix reinforced along one direction (stiffer fibre direction).

    .. math:: W = C_1 (\\bar I_1 - 3)
              + \\frac{c_2}{2} \\langle \\bar I_4 - 1 \\rangle^2
              + \\frac{c_2}{2} \\langle \\bar K - 1 \\rangle^2
              + \\frac{\\kappa}{2} (J - 1)^2,
              \\quad \\bar I_4 = J^{-2/3}\\, a_0 \\cdot C a_0,
              \\quad \\bar K = J^{2/3}\\, a_0 \\cdot C^{-1} a_0

    (``<.>`` the positive part). The fibre resists both stretching (the
    squared fibre stretch I4) and compression (K, the squared area stretch of
    the fibre's cross-section, the cofactor invariant |cof F a0|^2): a
    transversely isotropic solid, not tension-only fibres. Both terms are
    convex, non-decreasing functions of the polyconvex invariants |F a0|^2
    and |cof F a0|^2 (here their isochoric forms), and the material stays
    strongly elliptic under fibre compression (test_solver checks the
    acoustic tensor); the single term c2/2 (I4 - 1)^2 does not below
    I4 = 1 - C1/c2 (a fibre stretch of 0.76 for c2 = 2.37 C1), where Newton
    stalls. To second order at the reference both forms agree, so the
    small-strain moduli are those of c2/2 (I4 - 1)^2: shear mu = 2 C1 across
    the fibres, Young's modulus 6 C1 + 4 c2 along them. For incompressible
    uniaxial stretch l along the fibres the nominal stress is
    2 C1 (l - l^-2) + 2 c2 l (l^2 - 1) in tension and
    2 C1 (l - l^-2) - 2 c2 l^-3 (l^-2 - 1) in compression.

    Parameters
    ----------
    c1 : float
        Matrix constant in Pa.
    c2 : float
        Fibre constant in Pa (>= 0; 0 gives the isotropic material).
    fibre : (3,) array
        Fibre direction in the mesh frame (normalised here).
    kappa, density, kappa_ratio
        As :class:`NeoHookean`.
    """

    c2: float = 0.0
    fibre: tuple = (0.0, 0.0, 1.0)

    def __post_init__(self):
        super().__post_init__()
        c2 = float(self.c2)
        if not math.isfinite(c2) or c2 < 0.0:
            raise MaterialError(f"TransverselyIsotropic.c2 (Pa) must be finite and >= 0, got {self.c2!r}")
        a = tuple(float(v) for v in self.fibre)
        n = math.sqrt(sum(v * v for v in a)) if len(a) == 3 else 0.0
        if not n > 0.0 or not math.isfinite(n):
            raise MaterialError(f"TransverselyIsotropic.fibre must be a non-zero 3-vector, got {self.fibre!r}")
        object.__setattr__(self, "c2", c2)
        object.__setattr__(self, "fibre", tuple(v / n for v in a))

    def with_c1(self, c1: float) -> "TransverselyIsotropic":
        return TransverselyIsotropic(c1=c1, kappa=self.kappa / self.c1 * c1, density=self.density,
                                     c2=self.c2, fibre=self.fibre)


# --------------------------------------------------------------------------
# Isotropic hyperelastic laws beyond neo-Hookean
# --------------------------------------------------------------------------

#: The isotropic laws of :class:`Hyperelastic`, each with its parameters
#: (stress-like ones in Pa) and strain energy of the isochoric invariants
#: ``I1, I2`` (of ``J^{-2/3} C``) or the isochoric principal stretches ``l_a``.
LAWS = {
    "neo-hookean": "(c10,): W = c10 (I1 - 3)",
    "mooney-rivlin": "(c10, c01) or (c10, c01, c11): W = c10 (I1 - 3) + c01 (I2 - 3) + c11 (I1 - 3)(I2 - 3)",
    "yeoh": "(c10,), (c10, c20) or (c10, c20, c30): W = sum_i ci0 (I1 - 3)^i",
    "polynomial": "(c10, c01, c20, c11, c02): W = sum_{i+j<=2} cij (I1 - 3)^i (I2 - 3)^j",
    "ogden": "(mu1, alpha1[, mu2, alpha2[, mu3, alpha3]]): W = sum_p mu_p / alpha_p (l1^alpha_p + l2^alpha_p "
             "+ l3^alpha_p - 3), initial shear modulus sum_p mu_p alpha_p / 2",
    "veronda-westmann": "(c1, c2): W = c1 (exp(c2 (I1 - 3)) - 1) - c1 c2 / 2 (I2 - 3), c2 dimensionless",
    "humphrey": "(c1, c2): W = c1 (exp(c2 (I1 - 3)) - 1), c2 dimensionless",
}

_N_PARAMETERS = {"neo-hookean": (1,), "mooney-rivlin": (2, 3), "yeoh": (1, 2, 3), "polynomial": (5,),
                 "ogden": (2, 4, 6),
                 "veronda-westmann": (2,), "humphrey": (2,)}


def initial_shear_modulus(law: str, parameters) -> float:
    """Small-strain shear modulus mu0 (Pa) of ``law`` with ``parameters`` (see :data:`LAWS`)."""
    p = tuple(float(v) for v in parameters)
    if law == "neo-hookean" or law == "yeoh":
        return 2.0 * p[0]
    if law in ("mooney-rivlin", "polynomial"):
        return 2.0 * (p[0] + p[1])
    if law == "ogden":
        return 0.5 * sum(m * a for m, a in zip(p[0::2], p[1::2]))
    if law == "veronda-westmann":
        return p[0] * p[1]
    if law == "humphrey":
        return 2.0 * p[0] * p[1]
    raise MaterialError(f"material law {law!r} is not known; expected one of {sorted(LAWS)}")


def _stress_like(law: str) -> tuple:
    """Mask of the parameters that scale with stress (Pa); the others are exponents."""
    n = max(_N_PARAMETERS[law])
    if law == "ogden":
        return tuple(i % 2 == 0 for i in range(n))
    if law in ("veronda-westmann", "humphrey"):
        return (True, False)
    return (True,) * n


@dataclass(frozen=True)
class Hyperelastic(NeoHookean):
    """Nearly incompressible isotropic solid with any law of :data:`LAWS`.

    The same split as :class:`NeoHookean`: the law is the isochoric energy
    (of ``J^{-2/3} C``) and ``kappa/2 (J - 1)^2`` the volumetric penalty.
    ``c1`` is derived: half the law's initial shear modulus, so that code that
    reads a material's stiffness as C1 (bulk modulus ratios, C1 scalings of
    the diagnosis) sees the neo-Hookean equivalent at small strain.

    Parameters
    ----------
    law : str
        A key of :data:`LAWS`.
    parameters : tuple of float
        The law's parameters in the order of :data:`LAWS`; stress-like ones
        in Pa, exponents dimensionless.
    kappa, density, kappa_ratio
        As :class:`NeoHookean` (``kappa`` defaults to ``kappa_ratio * c1``).

    Raises
    ------
    MaterialError
        Unknown law, wrong number of parameters, non-finite values, a
        non-positive initial shear modulus, or an Ogden term with
        ``alpha_p = 0`` or ``mu_p alpha_p <= 0`` (a term that softens
        under load, unstable at large strain).
    """

    c1: float | None = None
    law: str = "neo-hookean"
    parameters: tuple = ()

    def __post_init__(self):
        law = str(self.law).lower()
        if law not in LAWS:
            raise MaterialError(f"material law {self.law!r} is not known; expected one of {sorted(LAWS)}")
        try:
            p = tuple(float(v) for v in self.parameters)
        except (TypeError, ValueError):
            raise MaterialError(f"{law} parameters must be numbers, got {self.parameters!r}") from None
        if len(p) not in _N_PARAMETERS[law]:
            raise MaterialError(f"{law} takes {' or '.join(map(str, _N_PARAMETERS[law]))} parameters "
                                f"({LAWS[law]}), got {len(p)}: {p}")
        if not all(math.isfinite(v) for v in p):
            raise MaterialError(f"{law} parameters must be finite, got {p}")
        if law == "ogden":
            for i, (m, a) in enumerate(zip(p[0::2], p[1::2]), start=1):
                if a == 0.0 or not m * a > 0.0:
                    raise MaterialError(
                        f"ogden term {i}: mu{i} * alpha{i} must be > 0 (mu{i} = {m:g} Pa, alpha{i} = {a:g}); "
                        f"a term with mu alpha <= 0 softens under load")
        if law in ("veronda-westmann", "humphrey") and not p[1] > 0.0:
            raise MaterialError(f"{law}: the exponent c2 must be > 0, got {p[1]:g}")
        mu0 = initial_shear_modulus(law, p)
        if not mu0 > 0.0:
            raise MaterialError(f"{law} parameters {p} give a non-positive initial shear modulus "
                                f"mu0 = {mu0:g} Pa; a solid needs mu0 > 0")
        if self.c1 is not None and not math.isclose(float(self.c1), mu0 / 2.0, rel_tol=1e-9):
            raise MaterialError(f"Hyperelastic.c1 is derived (mu0 / 2 = {mu0 / 2:g} Pa for {law} {p}); "
                                f"got c1 = {self.c1!r}: leave it out")
        object.__setattr__(self, "law", law)
        object.__setattr__(self, "parameters", p)
        object.__setattr__(self, "c1", mu0 / 2.0)
        super().__post_init__()

    def with_c1(self, c1: float) -> "Hyperelastic":
        """Same law scaled so that its initial shear modulus is ``2 c1`` (exponents kept)."""
        f = _check_positive("c1 (Pa)", c1) / self.c1
        p = tuple(v * f if s else v for v, s in zip(self.parameters, _stress_like(self.law)))
        return Hyperelastic(law=self.law, parameters=p, kappa=self.kappa * f, density=self.density)

    def energy_terms(self):
        """The law as kernel terms: polynomial, Ogden and exponential coefficients.

        Returns
        -------
        poly : (6,) array
            ``c10, c01, c11, c20, c30, c02`` (Pa) of ``sum cij (I1 - 3)^i (I2 - 3)^j``.
        ogden : (n, 2) array
            ``(mu_p, alpha_p)`` of ``mu_p / alpha_p (sum_a l_a^alpha_p - 3)``.
        expo : (n, 2) array
            ``(c, k)`` of ``c (exp(k (I1 - 3)) - 1)``.
        """
        return energy_terms(self.law, self.parameters)


def energy_terms(law: str, parameters):
    """Kernel terms of a law (see :meth:`Hyperelastic.energy_terms`)."""
    p = list(parameters)
    poly = np.zeros(6)
    ogden = np.zeros((0, 2))
    expo = np.zeros((0, 2))
    if law == "neo-hookean":
        poly[0] = p[0]
    elif law == "mooney-rivlin":
        poly[0], poly[1] = p[0], p[1]
        if len(p) > 2:
            poly[2] = p[2]
    elif law == "yeoh":
        poly[0] = p[0]
        if len(p) > 1:
            poly[3] = p[1]
        if len(p) > 2:
            poly[4] = p[2]
    elif law == "polynomial":
        poly[0], poly[1], poly[3], poly[2], poly[5] = p
    elif law == "ogden":
        ogden = np.array(p, dtype=float).reshape(-1, 2)
    elif law == "veronda-westmann":
        expo = np.array([[p[0], p[1]]])
        poly[1] = -0.5 * p[0] * p[1]
    elif law == "humphrey":
        expo = np.array([[p[0], p[1]]])
    else:
        raise MaterialError(f"material law {law!r} is not known; expected one of {sorted(LAWS)}")
    return poly, ogden, expo


def material_energy_terms(material: NeoHookean):
    """Kernel terms of any material (a plain :class:`NeoHookean` is ``c10 = c1``)."""
    if isinstance(material, Hyperelastic):
        return material.energy_terms()
    return energy_terms("neo-hookean", (material.c1,))
