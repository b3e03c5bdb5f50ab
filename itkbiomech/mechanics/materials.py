"""Hyperelastic materials (SI units: Pa, kg/m^3).

All materials share the decoupled neo-Hookean strain energy

.. math:: W = C_1 (J^{-2/3} I_1 - 3) + \\frac{\\kappa}{2} (J - 1)^2,

whose isochoric part is the incompressible neo-Hookean ``W = C1 (I1 - 3)``
of the thesis (``mu = 2 C1``) and whose volumetric part is the penalty that
makes it nearly incompressible. This is also exactly NiftySim's
neo-Hookean (``mu/2 (I1bar - 3) + kappa/2 (J - 1)^2``), so the same element
code serves like-for-like comparisons. In the (default) mean-dilatation
element the volumetric term is evaluated once per element with the
element's volume ratio theta in place of J; :class:`TransverselyIsotropic`
adds a fibre term.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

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
