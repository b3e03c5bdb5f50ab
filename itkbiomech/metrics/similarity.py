"""Image similarity: NCC, NCC^2, SSD and normalised mutual information, with masks.

All take two images on the same grid (``itk.Image``, ``SimpleITK.Image`` or
numpy arrays) and an optional mask (non-zero voxels are used).
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError

__all__ = ["ncc", "ncc2", "ssd", "nmi", "as_array"]


def as_array(image, name="image") -> np.ndarray:
    """The pixels of an itk / SimpleITK image or an array, as a float64 array [z, y, x]."""
    if isinstance(image, np.ndarray):
        return np.asarray(image, dtype=np.float64)
    mod = type(image).__module__.split(".")[0]
    if mod == "SimpleITK":
        import SimpleITK as sitk

        return sitk.GetArrayFromImage(image).astype(np.float64)
    if mod == "itk":
        import itk

        return itk.array_from_image(image).astype(np.float64)
    raise InputError(f"{name} must be an itk.Image, a SimpleITK.Image or a numpy array, got {type(image).__name__}")


def _pair(a, b, mask):
    x = as_array(a, "first image")
    y = as_array(b, "second image")
    if x.shape != y.shape:
        raise InputError(f"images must share a grid, got array shapes {x.shape} and {y.shape}; "
                         "resample one onto the other first")
    if mask is not None:
        m = as_array(mask, "mask") != 0
        if m.shape != x.shape:
            raise InputError(f"mask has shape {m.shape}, the images {x.shape}")
        if not m.any():
            raise InputError("mask is empty (no non-zero voxel)")
        x, y = x[m], y[m]
    x, y = x.ravel(), y.ravel()
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        raise InputError("images contain non-finite values")
    return x, y


def ncc(a, b, mask=None) -> float:
    """Normalised cross-correlation (Pearson) in [-1, 1]."""
    x, y = _pair(a, b, mask)
    x = x - x.mean()
    y = y - y.mean()
    den = np.sqrt((x * x).sum() * (y * y).sum())
    if den == 0:
        raise InputError("NCC is undefined: an image is constant over the mask")
    return float((x * y).sum() / den)


def ncc2(a, b, mask=None) -> float:
    """Squared NCC in [0, 1] (the thesis' block-matching score; sign-blind)."""
    return ncc(a, b, mask) ** 2


def ssd(a, b, mask=None) -> float:
    """Mean squared difference (intensity units squared)."""
    x, y = _pair(a, b, mask)
    return float(np.mean((x - y) ** 2))


def nmi(a, b, mask=None, *, bins: int = 64) -> float:
    """Studholme's normalised mutual information (H(A) + H(B)) / H(A, B), in [1, 2].

    Histograms with ``bins`` equal-width bins spanning each image's range
    over the mask.
    """
    x, y = _pair(a, b, mask)
    if not isinstance(bins, (int, np.integer)) or bins < 2:
        raise InputError(f"bins must be an integer >= 2, got {bins!r}")
    if np.ptp(x) == 0 or np.ptp(y) == 0:
        raise InputError("NMI is undefined: an image is constant over the mask")
    joint, _, _ = np.histogram2d(x, y, bins=int(bins))
    p = joint / joint.sum()

    def entropy(q):
        q = q[q > 0]
        return float(-(q * np.log(q)).sum())

    return (entropy(p.sum(axis=1)) + entropy(p.sum(axis=0))) / entropy(p.ravel())
