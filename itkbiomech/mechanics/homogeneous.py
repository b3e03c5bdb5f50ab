"""Closed-form stresses of homogeneous incompressible deformations (SI units).

For an incompressible isotropic solid stretched by ``l`` in one direction the
nominal (first Piola-Kirchhoff, force over reference area) stress is

* uniaxial (the other two stretches ``l^-1/2``, traction-free sides):
  ``P = 2 (l - l^-2) (W1 + W2 / l)``;
* equibiaxial (``l, l, l^-2``, stress in each stretched direction):
  ``P = 2 (l - l^-5) (W1 + l^2 W2)``;
* pure shear (``l, 1, l^-1``, the second direction held):
  ``P = 2 (l - l^-3) (W1 + W2)``,

with ``Wi = dW/dIi`` at the deformation's invariants, and for Ogden's law

* uniaxial ``P = sum_p mu_p (l^(alpha_p - 1) - l^(-alpha_p/2 - 1))``,
* equibiaxial ``P = sum_p mu_p (l^(alpha_p - 1) - l^(-2 alpha_p - 1))``,
* pure shear ``P = sum_p mu_p (l^(alpha_p - 1) - l^(-alpha_p - 1))``

(Ogden, *Non-linear elastic deformations*, 1984, sec. 7.2). These are the
references of the ``uniaxial_<law>``, ``equibiaxial_<law>`` and
``pure_shear_<law>`` verification cases and the homogeneous fits of
specimen tests; they are written from the formulas above, not from the
element kernel, so a kernel error does not cancel out. Compression is
``l < 1`` and gives a negative ``P``.
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from .materials import LAWS

#: The homogeneous deformations and their stretches (l1, l2, l3) as functions of l.
DEFORMATIONS = ("uniaxial", "equibiaxial", "pure_shear")


def _invariants(mode: str, lam: np.ndarray):
    if mode == "uniaxial":
        return lam ** 2 + 2.0 / lam, 2.0 * lam + lam ** -2
    if mode == "equibiaxial":
        return 2.0 * lam ** 2 + lam ** -4, lam ** 4 + 2.0 * lam ** -2
    if mode == "pure_shear":
        i = lam ** 2 + 1.0 + lam ** -2
        return i, i
    raise InputError(f"deformation {mode!r} is not known; expected one of {DEFORMATIONS}")


def _w_derivatives(law: str, p, I1, I2):
    """dW/dI1 and dW/dI2 (Pa) of the invariant-based laws."""
    a, b = I1 - 3.0, I2 - 3.0
    if law == "neo-hookean":
        return p[0] + 0.0 * a, 0.0 * a
    if law == "mooney-rivlin":
        c11 = p[2] if len(p) > 2 else 0.0
        return p[0] + c11 * b, p[1] + c11 * a
    if law == "polynomial":
        c10, c01, c20, c11, c02 = p
        return c10 + 2.0 * c20 * a + c11 * b, c01 + c11 * a + 2.0 * c02 * b
    if law == "yeoh":
        c = list(p) + [0.0] * (3 - len(p))
        return c[0] + 2.0 * c[1] * a + 3.0 * c[2] * a ** 2, 0.0 * a
    if law == "veronda-westmann":
        return p[0] * p[1] * np.exp(p[1] * a), -0.5 * p[0] * p[1] + 0.0 * a
    if law == "humphrey":
        return p[0] * p[1] * np.exp(p[1] * a), 0.0 * a
    raise InputError(f"material law {law!r} is not known; expected one of {sorted(LAWS)}")


def nominal_stress(law: str, parameters, stretch, mode: str = "uniaxial") -> np.ndarray:
    """Nominal stress (Pa) of an incompressible homogeneous deformation.

    Parameters
    ----------
    law : str
        A key of :data:`~itkbiomech.mechanics.materials.LAWS`.
    parameters : sequence of float
        The law's parameters (Pa for the stress-like ones).
    stretch : float or array
        Principal stretch ``l > 0`` in the loaded direction (``1 + e`` for an
        engineering strain ``e``; compression is ``l < 1``).
    mode : {"uniaxial", "equibiaxial", "pure_shear"}

    Returns
    -------
    ndarray
        Force per reference area in the loaded direction, Pa.
    """
    lam = np.asarray(stretch, dtype=float)
    if np.any(~(lam > 0)):
        raise InputError(f"stretch must be > 0, got min {np.min(lam)!r}")
    p = [float(v) for v in parameters]
    if law == "ogden":
        mu, al = np.array(p[0::2]), np.array(p[1::2])
        lam_ = lam[..., None]
        if mode == "uniaxial":
            lateral = -al / 2.0 - 1.0
        elif mode == "equibiaxial":
            lateral = -2.0 * al - 1.0
        elif mode == "pure_shear":
            lateral = -al - 1.0
        else:
            raise InputError(f"deformation {mode!r} is not known; expected one of {DEFORMATIONS}")
        return np.sum(mu * (lam_ ** (al - 1.0) - lam_ ** lateral), axis=-1)
    I1, I2 = _invariants(mode, lam)
    W1, W2 = _w_derivatives(law, p, I1, I2)
    if mode == "uniaxial":
        return 2.0 * (lam - lam ** -2) * (W1 + W2 / lam)
    if mode == "equibiaxial":
        return 2.0 * (lam - lam ** -5) * (W1 + lam ** 2 * W2)
    return 2.0 * (lam - lam ** -3) * (W1 + W2)
