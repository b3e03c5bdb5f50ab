"""X-ray physics of the pseudo mammogram: Beer-Lambert, effective attenuation, presentation processing.

Linear attenuation coefficients are in 1/m (the thesis' unit), path lengths
in mm (the images' unit); the conversion is done here, once.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from ..errors import InputError
from ..units import MM

__all__ = ["PHANTOM_MU_PER_M", "BREAST_MU_PER_M", "attenuation_from_tissues", "beer_lambert",
           "effective_mu", "for_presentation"]

#: Effective linear attenuation (1/m) of the thesis' phantom (Rh/Rh 31 kVp).
PHANTOM_MU_PER_M = {"bulk": 79.0, "solid": 104.0, "cyst": 99.0}
#: Effective linear attenuation (1/m) of breast tissues (Rh/Rh 29 kVp).
BREAST_MU_PER_M = {"adipose": 73.0, "glandular": 92.0, "muscle": 110.0, "carcinoma": 109.0}


def attenuation_from_tissues(tissues: dict, table: dict | None = None) -> dict:
    """Map ``{label: tissue name}`` to ``{label: mu (1/m)}`` with a table (default: breast and phantom)."""
    tab = {**PHANTOM_MU_PER_M, **BREAST_MU_PER_M} if table is None else dict(table)
    out = {}
    for lab, name in tissues.items():
        if name not in tab:
            raise InputError(f"tissue {name!r} (label {lab}) has no attenuation value; known: {sorted(tab)}")
        out[int(lab)] = float(tab[name])
    return out


def beer_lambert(path_lengths_mm: np.ndarray, labels, mu_per_m: dict, *, i0: float = 1.0) -> np.ndarray:
    """Transmitted intensity ``I = I0 exp(-sum_t mu_t L_t)``.

    Parameters
    ----------
    path_lengths_mm : ndarray (..., k)
        Path length per tissue (mm), last axis in the order of ``labels``.
    labels : sequence of int
        The label of each column.
    mu_per_m : dict
        Linear attenuation (1/m) of every label in ``labels``.
    i0 : float
        Incident intensity.
    """
    L = np.asarray(path_lengths_mm, dtype=float)
    labels = [int(v) for v in labels]
    if L.shape[-1] != len(labels):
        raise InputError(f"path lengths have {L.shape[-1]} tissues, labels {len(labels)}")
    missing = [v for v in labels if v not in {int(k) for k in mu_per_m}]
    if missing:
        raise InputError(f"labels {missing} have no attenuation value (mu_per_m has {sorted(mu_per_m)})")
    mu = np.array([float({int(k): v for k, v in mu_per_m.items()}[v]) for v in labels])
    if not np.all(np.isfinite(mu)) or np.any(mu < 0):
        raise InputError(f"attenuation values must be finite and non-negative, got {mu.tolist()}")
    return float(i0) * np.exp(-(L * MM) @ mu)


def effective_mu(counts, mass_attenuation_cm2_g, density_g_cm3: float, thickness_m: float) -> float:
    """Effective monoenergetic linear attenuation of a polyenergetic beam (thesis eq. 2.2), 1/m.

    ``mu_eff = -ln( sum_i I_i exp(-(mu/rho)_i rho x) / sum_i I_i ) / x``: the
    single coefficient that transmits the same fraction of photons through a
    thickness ``x`` as the spectrum ``I_i`` does (it falls with ``x``: beam
    hardening).

    Parameters
    ----------
    counts : array_like (n,)
        Photons per energy bin of the spectrum.
    mass_attenuation_cm2_g : array_like (n,)
        Mass attenuation coefficient of the tissue at each bin (cm^2/g).
    density_g_cm3 : float
    thickness_m : float
    """
    I = np.asarray(counts, dtype=float)
    mr = np.asarray(mass_attenuation_cm2_g, dtype=float)
    if I.shape != mr.shape or I.ndim != 1 or len(I) == 0:
        raise InputError("counts and mass_attenuation_cm2_g must be 1-D arrays of the same length")
    if np.any(I < 0) or I.sum() <= 0 or np.any(mr < 0) or not np.all(np.isfinite(mr)):
        raise InputError("counts must be non-negative with a positive sum; attenuation non-negative and finite")
    if not (density_g_cm3 > 0 and thickness_m > 0):
        raise InputError("density and thickness must be positive")
    mu = mr * float(density_g_cm3) * 100.0          # 1/cm -> 1/m
    return float(-np.log((I * np.exp(-mu * thickness_m)).sum() / I.sum()) / thickness_m)


def for_presentation(transmitted: np.ndarray, pixel_spacing_mm, *, body=None, unsharp_sigma_mm: float = 5.0,
                     unsharp_amount: float = 1.0, equalise_sigma_mm: float | None = 20.0,
                     equalise_strength: float = 1.0, i0: float = 1.0) -> np.ndarray:
    """"For presentation" processing of a raw (transmitted) image, as clinical systems do.

    1. Negative log: ``y = -ln(I / I0)`` (dense tissue bright).
    2. Thickness equalisation (if ``equalise_sigma_mm``): inside ``body``,
       subtract the large-scale trend (normalised Gaussian of that sigma
       over the body) and add back its mean, which flattens the fall-off of
       thickness towards the skin line; ``equalise_strength`` (0-1) is the
       fraction of the trend removed.
    3. Unsharp masking: ``y' = y + c (y - s)``, ``s`` a Gaussian blur of
       ``unsharp_sigma_mm``, ``c = unsharp_amount``.

    Parameters
    ----------
    transmitted : ndarray (nv, nu)
        I, positive.
    pixel_spacing_mm : (du, dv)
    body : ndarray of bool (nv, nu), optional
        Pixels under the object (default: where I < I0).
    """
    I = np.asarray(transmitted, dtype=float)
    if I.ndim != 2:
        raise InputError(f"transmitted must be a 2-D image, got shape {I.shape}")
    if not np.all(np.isfinite(I)) or np.any(I <= 0):
        raise InputError("transmitted intensities must be finite and positive")
    du, dv = np.broadcast_to(np.asarray(pixel_spacing_mm, dtype=float), 2)
    y = -np.log(I / float(i0))
    inside = (I < float(i0) * (1 - 1e-12)) if body is None else np.asarray(body, dtype=bool)
    if inside.shape != y.shape:
        raise InputError(f"body has shape {inside.shape}, the image {y.shape}")
    if equalise_sigma_mm and equalise_strength and inside.any():
        sig = (float(equalise_sigma_mm) / dv, float(equalise_sigma_mm) / du)
        w = ndimage.gaussian_filter(inside.astype(float), sig)
        trend = ndimage.gaussian_filter(np.where(inside, y, 0.0), sig) / np.maximum(w, 1e-12)
        y = np.where(inside, y - float(equalise_strength) * (trend - y[inside].mean()), y)
    if unsharp_amount:
        s = ndimage.gaussian_filter(y, (float(unsharp_sigma_mm) / dv, float(unsharp_sigma_mm) / du))
        y = y + float(unsharp_amount) * (y - s)
    return y
