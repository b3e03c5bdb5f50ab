"""Landmark measures from label images: CENT, SMAD and DICE per label, in mm.

* CENT: distance (mm) between the label's centroids in the two images;
* SMAD: symmetric mean absolute surface distance (mm): the mean, over the
  surface voxels of each label, of the distance to the other label's
  surface, averaged over both directions;
* DICE: 2 |A n B| / (|A| + |B|).

Both label images must lie on the same grid; distances are physical
(anisotropic spacing honoured; the direction matrix is a rotation and does
not change distances).
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from ..errors import InputError
from ..itk_adapters import image_grid
from .similarity import as_array

__all__ = ["centroid_distance", "surface_distance", "dice", "landmark_measures", "mask_measures",
           "mask_centroid_distance", "mask_surface_distance", "mask_dice"]


def _labels(a, b):
    ga, gb = image_grid(a), image_grid(b)
    if not ga.same_as(gb):
        raise InputError("label images must lie on the same grid; resample one onto the other "
                         "(itkbiomech.warp.warp_labels)")
    A, B = as_array(a, "first label image"), as_array(b, "second label image")
    return ga, np.rint(A).astype(np.int64), np.rint(B).astype(np.int64)


def _require(mask, label, which):
    if not mask.any():
        raise InputError(f"label {label} is absent from the {which} label image")


def _masks(a, b, label):
    grid, A, B = _labels(a, b)
    ma, mb = A == label, B == label
    _require(ma, label, "first")
    _require(mb, label, "second")
    return ma, mb, grid.spacing[::-1]


def _check_masks(ma, mb, spacing):
    ma, mb = np.asarray(ma, dtype=bool), np.asarray(mb, dtype=bool)
    if ma.shape != mb.shape:
        raise InputError(f"masks must share a grid, got shapes {ma.shape} and {mb.shape}")
    sp = np.broadcast_to(np.asarray(spacing, dtype=float), (ma.ndim,))
    if not np.all(np.isfinite(sp) & (sp > 0)):
        raise InputError(f"spacing must be positive, got {spacing!r}")
    if not ma.any() or not mb.any():
        raise InputError("a mask is empty (no true pixel)")
    return ma, mb, sp


def mask_centroid_distance(ma, mb, spacing) -> float:
    """CENT (mm) of two boolean masks of any dimension on one grid (``spacing`` in numpy axis order)."""
    ma, mb, sp = _check_masks(ma, mb, spacing)
    ca = np.argwhere(ma).mean(axis=0)
    cb = np.argwhere(mb).mean(axis=0)
    # A rotation (the direction matrix) does not change distances.
    return float(np.linalg.norm((ca - cb) * sp))


def mask_surface_distance(ma, mb, spacing) -> float:
    """SMAD (mm) of two boolean masks of any dimension (boundary pixels in 2-D, surface voxels in 3-D)."""
    ma, mb, sp = _check_masks(ma, mb, spacing)
    sa, sb = _surface(ma), _surface(mb)
    da = ndimage.distance_transform_edt(~sb, sampling=sp)        # distance to B's surface
    db = ndimage.distance_transform_edt(~sa, sampling=sp)
    return float(0.5 * (da[sa].mean() + db[sb].mean()))


def mask_dice(ma, mb) -> float:
    """DICE of two boolean masks."""
    ma, mb = np.asarray(ma, dtype=bool), np.asarray(mb, dtype=bool)
    total = ma.sum() + mb.sum()
    if total == 0:
        raise InputError("both masks are empty")
    return float(2.0 * (ma & mb).sum() / total)


def mask_measures(ma, mb, spacing) -> dict:
    """CENT, SMAD (mm) and DICE of two boolean masks (e.g. projected tumour masks on a detector)."""
    return {"cent_mm": mask_centroid_distance(ma, mb, spacing), "smad_mm": mask_surface_distance(ma, mb, spacing),
            "dice": mask_dice(ma, mb)}


def centroid_distance(a, b, label: int) -> float:
    """CENT (mm) of one label."""
    return mask_centroid_distance(*_masks(a, b, label))


def _surface(mask):
    return mask & ~ndimage.binary_erosion(mask, border_value=0)


def surface_distance(a, b, label: int) -> float:
    """SMAD (mm) of one label."""
    return mask_surface_distance(*_masks(a, b, label))


def dice(a, b, label: int) -> float:
    """DICE overlap of one label."""
    _, A, B = _labels(a, b)
    ma, mb = A == label, B == label
    if ma.sum() + mb.sum() == 0:
        raise InputError(f"label {label} is absent from both label images")
    return mask_dice(ma, mb)


def landmark_measures(a, b, labels=None) -> dict:
    """CENT, SMAD and DICE of each label (default: the labels present in both, except 0)."""
    _, A, B = _labels(a, b)
    if labels is None:
        labels = sorted((set(np.unique(A)) & set(np.unique(B))) - {0})
        if not labels:
            raise InputError("the label images share no non-zero label")
    return {int(L): {"cent_mm": centroid_distance(a, b, L), "smad_mm": surface_distance(a, b, L),
                     "dice": dice(a, b, L)} for L in labels}
