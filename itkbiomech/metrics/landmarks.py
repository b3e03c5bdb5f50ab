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
           "mask_centroid_distance", "mask_surface_distance", "mask_dice", "inclusion_measures"]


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


def inclusion_measures(warped_labels, target_labels, landmarks: dict) -> list:
    """CENT, SMAD and DICE of each landmarked inclusion (the thesis' lesion measures, section 3.5.1).

    An inclusion is the connected component of the target's label at its
    landmark; it is compared with the component of the same label in the
    warped (model) labels that holds the landmark, or, where the model put
    the inclusion elsewhere, the component whose centroid lies nearest.

    Parameters
    ----------
    warped_labels, target_labels : itk.Image
        Label images on the target grid (the source labels warped by a
        registration, and the target's own).
    landmarks : dict of name -> (3,) mm
        Inclusion landmarks in the target's physical space. Landmarks off
        the grid, on the background or on the bulk label (1) are skipped.

    Returns
    -------
    list of dict
        ``inclusion``, ``label``, ``cent_mm``, ``smad_mm``, ``dice`` per
        inclusion found in both images.
    """
    grid, a, b = _labels(warped_labels, target_labels)
    out = []
    for name, p in landmarks.items():
        idx = np.rint(grid.physical_to_index(np.asarray(p, float)[None])[0]).astype(int)[::-1]
        if np.any(idx < 0) or np.any(idx >= np.array(b.shape)):
            continue
        label = int(b[tuple(idx)])
        if label <= 1:
            continue
        mb, ma = _component(b, label, idx), _component(a, label, idx)
        if ma is None or mb is None:
            continue
        m = mask_measures(ma, mb, grid.spacing[::-1])
        out.append({"inclusion": name, "label": label, **{k: float(v) for k, v in m.items()}})
    return out


def _component(arr, label, idx):
    """The connected component of ``label`` at voxel ``idx`` (or the one nearest it), None if absent."""
    comp, n = ndimage.label(arr == label)
    if n == 0:
        return None
    c = comp[tuple(idx)]
    if c == 0:
        cm = ndimage.center_of_mass(np.ones_like(comp), comp, range(1, n + 1))
        c = 1 + int(np.argmin([np.linalg.norm(np.asarray(q) - idx) for q in cm]))
    return comp == c
