"""Measured correspondences from block matching, the noise floor, and regional error statistics.

The baseline model is warped onto each target and block-matched against
it (:func:`~itkbiomech.metrics.blockmatching.block_matching`, fixed =
target). A valid block at target point ``c`` with error vector ``v``
shows the material that the model put at ``c + v``; pulled back through
the model that is the source point ``X``. The pair ``(X, c)`` is a
measured correspondence, independent of the model that found it: any
other model predicts ``phi(X)`` and its error at that block is
``phi(X) - c``. Candidate models are compared on these pairs (one FE solve
each, no image work); the reported gains are measured again by block
matching the warped images of the final models.

The blocks overlap by half; :func:`independent_blocks` keeps every second
one along each axis so that tests see independent samples.
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np
from scipy import ndimage, stats

from ..errors import InputError
from ..itk_adapters import image_from_array, image_grid
from ..mesh.locate import PointLocator, interpolate_at
from ..metrics.blockmatching import block_matching, independent_blocks, sample_image
from ..metrics.statistics import describe
from ..model import wall_signed_distance_mm
from ..transform import fe_displacement_field, map_points
from ..units import M_TO_MM
from ..warp import warp_image, warp_labels

__all__ = ["Correspondences", "TargetData", "block_errors", "measure_correspondences", "independent_blocks",
           "noise_floor", "regional_statistics", "warp_source"]

log = logging.getLogger(__name__)


@dataclasses.dataclass
class TargetData:
    """A target scan's images as arrays and ITK images (read once)."""

    name: str
    image: object
    mask: np.ndarray
    labels: object | None
    landmarks: dict


@dataclasses.dataclass
class Correspondences:
    """Measured source -> target point pairs of one target (mm).

    Attributes
    ----------
    target : str
    source_mm : (n, 3)
        Source points ``X``.
    target_mm : (n, 3)
        Their measured target positions (block centres).
    element, xi : arrays
        Location of ``X`` in the model mesh (its source configuration).
    independent : (n,) bool
        Non-overlapping subset.
    wall_distance_mm : (n,)
        Distance of ``X`` from the chest-wall plane (inf without one).
    label : (n,) int
        Source tissue label at ``X``.
    """

    target: str
    source_mm: np.ndarray
    target_mm: np.ndarray
    element: np.ndarray
    xi: np.ndarray
    independent: np.ndarray
    wall_distance_mm: np.ndarray
    label: np.ndarray

    def __len__(self):
        return len(self.target_mm)

    def residuals(self, mesh, x_target_m) -> np.ndarray:
        """Predicted minus measured target positions (n, 3) mm for nodal target positions (m)."""
        # the points were located once; each model only interpolates its nodal positions
        return interpolate_at(mesh, np.asarray(x_target_m) * M_TO_MM, self.element, self.xi) - self.target_mm


def warp_source(mesh, x_target_m, source_image, target_image, *, labels=False):
    """The source image (or labels) pulled back through a model onto the target grid, with the body mask."""
    import itk

    fe = fe_displacement_field(mesh, x_target_m, image_grid(target_image))
    if labels:
        out = warp_labels(source_image, fe.transform, reference_image=target_image, mask=fe.mask)
    else:
        out = warp_image(source_image, fe.transform, reference_image=target_image, mask=fe.mask)
    return out, itk.array_from_image(fe.mask).astype(bool)


def block_errors(target: TargetData, warped, warped_mask, *, block_mm: float):
    """Block matching of the target (fixed) against a warped model image (moving)."""
    g = image_grid(target.image)
    fm = image_from_array(target.mask.astype(np.uint8), g)
    mm = image_from_array(warped_mask.astype(np.uint8), g)
    return block_matching(target.image, warped, fixed_mask=fm, moving_mask=mm, final_block_mm=block_mm)


def measure_correspondences(mesh, x_target_m, field, target: TargetData, *, source_labels=None,
                            chest_wall=None) -> Correspondences:
    """Correspondences from the valid blocks of ``field`` (baseline model ``x_target_m``)."""
    ok = np.asarray(field.valid, bool)
    if ok.sum() < 10:
        raise InputError(f"target {target.name!r}: only {int(ok.sum())} valid blocks; the warped model and the "
                         "target image do not overlap enough to measure the error")
    c = field.centres[ok]
    v = field.vectors[ok]
    X = map_points(mesh, x_target_m, c + v, direction="inverse", outside="nearest")
    loc = PointLocator(mesh, mesh.nodes * M_TO_MM)          # mm, like the points
    elem, xi = loc.locate(X)
    inside = elem >= 0
    indep = independent_blocks(field.centres, field.block_mm)[ok]
    if chest_wall is not None:
        wall = np.abs(wall_signed_distance_mm(chest_wall, X))
    else:
        wall = np.full(len(X), np.inf)
    lab = (np.rint(sample_image(source_labels, X)).astype(int) if source_labels is not None
           else np.zeros(len(X), int))
    keep = inside
    return Correspondences(target.name, X[keep], c[keep], elem[keep], xi[keep], indep[keep], wall[keep], lab[keep])


def noise_floor(target: TargetData, *, block_mm: float, seed: int = 0) -> dict:
    """Block-matching error (mm) between the target and a copy with fresh noise of the same level.

    The Rician noise sigma comes from the background (voxels outside the
    dilated body): for a Rayleigh background ``E[I^2] = 2 sigma^2``. The
    error of matching the image with a re-noised copy of itself is what a
    perfect model would still show (it counts the noise twice, so it is an
    upper estimate).
    """
    import itk

    a = itk.array_from_image(target.image).astype(np.float64)
    far = ~ndimage.binary_dilation(target.mask, iterations=3)
    bg = a[far]
    if bg.size < 100:
        raise InputError(f"target {target.name!r}: too little background to estimate the noise level")
    sigma = float(np.sqrt(np.mean(bg ** 2) / 2.0))
    rng = np.random.default_rng(seed)
    b = np.hypot(a + sigma * rng.standard_normal(a.shape), sigma * rng.standard_normal(a.shape))
    g = image_grid(target.image)
    noisy = image_from_array(b.astype(np.float32), g)
    f = block_errors(target, noisy, target.mask, block_mm=block_mm)
    m = np.linalg.norm(f.vectors[f.valid], axis=1)
    return {"sigma": sigma, "mean_mm": float(m.mean()), "se_mm": float(m.std(ddof=1) / np.sqrt(m.size)),
            "n": int(m.size)}


def regional_statistics(corr_list, residuals: dict, model_displacement: dict | None = None,
                        near_wall_mm: float = 15.0) -> dict:
    """How the error is distributed: near the chest wall vs elsewhere, by tissue label, correlation with displacement.

    ``residuals`` maps target name -> (n, 3) residuals of the model on that
    target's correspondences; ``model_displacement`` the model's own
    displacement magnitude at the same points (optional).
    """
    mags = np.concatenate([np.linalg.norm(residuals[c.target], axis=1) for c in corr_list])
    wall = np.concatenate([c.wall_distance_mm for c in corr_list])
    lab = np.concatenate([c.label for c in corr_list])
    ind = np.concatenate([c.independent for c in corr_list])
    out = {"all": _desc(mags)}
    near = wall <= near_wall_mm
    if near.any() and (~near).any():
        r = stats.mannwhitneyu(mags[near & ind], mags[~near & ind], alternative="greater") \
            if (near & ind).sum() > 2 and (~near & ind).sum() > 2 else None
        out["near_chest_wall"] = {"within_mm": near_wall_mm, "near": _desc(mags[near]), "rest": _desc(mags[~near]),
                                  "mann_whitney_p": float(r.pvalue) if r is not None else None}
    out["by_label"] = {str(int(L)): _desc(mags[lab == L]) for L in np.unique(lab)}
    if model_displacement is not None:
        d = np.concatenate([model_displacement[c.target] for c in corr_list])
        if d.std() > 0 and mags.std() > 0:
            r = stats.spearmanr(d[ind], mags[ind])
            out["error_vs_displacement"] = {"spearman_r": float(r.statistic), "p": float(r.pvalue)}
    return out


def _desc(x):
    d = describe(x)
    return {"mean_mm": d["mean"], "se_mm": d["se"], "n": d["n"]}
