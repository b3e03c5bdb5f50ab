"""Textured synthetic images for registration tests and phantoms.

Registration needs image structure at the scale of the deformation; smoothed
white noise gives isotropic texture with a controllable correlation length,
like parenchymal texture in breast MRI.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from ..errors import InputError
from ..itk_adapters import ImageGrid, image_from_array, image_grid

__all__ = ["textured_image"]


def textured_image(reference, *, correlation_mm: float = 3.0, seed: int = 0, body=None,
                   body_offset: float = 1.0, background: float = 0.0):
    """A float32 ``itk.Image`` of smoothed noise (unit variance) on ``reference``'s grid.

    Parameters
    ----------
    reference : itk.Image or ImageGrid
        Grid of the result.
    correlation_mm : float
        Gaussian smoothing sigma (mm) of the white noise: the texture scale.
    seed : int
        Random seed (the image is reproducible).
    body : ndarray of bool (nz, ny, nx), optional
        Where the tissue is; outside it the image is ``background``, inside
        ``body_offset`` plus the texture (so the outline is visible too).
    """
    grid: ImageGrid = image_grid(reference)
    if not np.isfinite(correlation_mm) or correlation_mm <= 0:
        raise InputError(f"correlation_mm must be a positive length in mm, got {correlation_mm!r}")
    rng = np.random.default_rng(seed)
    noise = rng.standard_normal(grid.shape)
    sigma_vox = correlation_mm / grid.spacing[::-1]
    tex = ndimage.gaussian_filter(noise, sigma_vox, mode="wrap")
    tex /= tex.std()
    if body is not None:
        body = np.asarray(body, dtype=bool)
        if body.shape != grid.shape:
            raise InputError(f"body mask has shape {body.shape}, expected {grid.shape}")
        tex = np.where(body, body_offset + 0.5 * tex, background)
    return image_from_array(tex.astype(np.float32), grid)
