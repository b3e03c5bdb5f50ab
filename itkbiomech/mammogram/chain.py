"""The MRI-to-mammogram X-ray chain on a measured case: placement, pseudo X-ray, comparison.

The forward model, from the mesh of the compressed breast to the grey values
of the measured mammogram (thesis chapter 6, on a mesh with a glandular
fraction per node instead of label masks):

1. **Geometry.** A craniocaudal view: the breast support on the detector
   (an air gap ``gap_mm`` between them), a point source ``sid_mm`` above
   the detector over the middle of the chest-wall edge (mammography's
   central ray). The mesh is placed by the rigid fit of its key points to
   the image's, then by an in-plane pose (``shift_row_mm``, ``shift_col_mm``,
   ``yaw_deg`` about the beam) and a plate tilt (``tilt_row_deg``,
   ``tilt_col_deg``, about the detector's axes through the breast).
2. **Edge.** ``edge_mm`` > 0 rounds the breast's edge: within that distance
   of the outline (in the plate plane) the mesh is squeezed towards the
   mid-plane with a circular profile ``sqrt(1 - (1 - d / edge_mm)^2)`` of
   the distance ``d`` to the skin line (taken 1 mm outside the mesh's side
   wall), so the projected thickness falls towards the skin line as a
   compressed breast's does.
3. **Projection.** Exact path lengths per pixel through the tetrahedra, and
   the glandular path (the line integral of the nodal glandular fraction).
4. **Attenuation.** Beer-Lambert with adipose ``mu_adipose_per_m`` (thesis:
   73 1/m) and glandular ``ratio`` x that (thesis: 92 / 73 at Rh/Rh 29 kVp).
5. **Scatter.** ``spr`` x the local mean primary (Gaussian kernel of
   ``scatter_sigma_mm`` over the breast) is added to the primary.
6. **Presentation.** The detector's response (``response`` k: the signal
   ``(1 - I^k) / k``, the negative log at 0, linear in I at 1), peripheral
   equalisation from the
   thickness (``thickness_eq``: the fraction of the adipose-equivalent
   thickness signal removed), trend equalisation (strength ``equalise`` over
   ``equalise_sigma_mm``), unsharp masking (``unsharp``); the thesis'
   processing has the trend equalisation and the unsharp mask at 1.
7. **Grey scale.** The measured grey values are an affine map of the model's
   (gain and offset, fitted in closed form on the pixels compared).

Lengths in mm, attenuation in 1/m, angles in degrees.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from ..drr.align import _nmi, masked_ncc
from ..drr.geometry import ProjectionGeometry
from ..drr.tetra import project_tetrahedra
from ..drr.xray import BREAST_MU_PER_M, for_presentation
from ..errors import InputError
from ..rotations import rotation_about_axis
from .data import MammogramCase

__all__ = ["BASELINE", "PARAMETERS", "Placement", "place_by_keypoints", "ChainModel", "compare_images",
           "outline_measures", "thickness_measures"]

#: The thesis' model: its attenuation, its presentation processing, no scatter, a flat-walled mesh,
#: a typical mammography source-to-image distance (the data do not record it).
BASELINE = {
    "sid_mm": 660.0, "gap_mm": 0.0, "shift_row_mm": 0.0, "shift_col_mm": 0.0, "yaw_deg": 0.0,
    "tilt_row_deg": 0.0, "tilt_col_deg": 0.0, "edge_mm": 0.0,
    "mu_adipose_per_m": BREAST_MU_PER_M["adipose"],
    "ratio": BREAST_MU_PER_M["glandular"] / BREAST_MU_PER_M["adipose"],
    "spr": 0.0, "scatter_sigma_mm": 20.0,
    "equalise": 1.0, "equalise_sigma_mm": 20.0, "thickness_eq": 0.0, "response": 0.0, "unsharp": 1.0, "unsharp_sigma_mm": 5.0,
}
#: What each parameter is, its unit and the range a fit may search.
PARAMETERS = {
    "sid_mm": ("source-to-image distance", "mm", (450.0, 5000.0)),
    "gap_mm": ("breast support to detector", "mm", (0.0, 60.0)),
    "shift_row_mm": ("in-plane shift along the rows", "mm", (-20.0, 20.0)),
    "shift_col_mm": ("in-plane shift along the columns", "mm", (-20.0, 20.0)),
    "yaw_deg": ("rotation about the beam", "deg", (-10.0, 10.0)),
    "tilt_row_deg": ("plate tilt about the row axis", "deg", (-10.0, 10.0)),
    "tilt_col_deg": ("plate tilt about the column axis", "deg", (-10.0, 10.0)),
    "edge_mm": ("width of the rounded breast edge", "mm", (0.0, 40.0)),
    "mu_adipose_per_m": ("adipose attenuation", "1/m", (20.0, 200.0)),
    # Tabulated attenuation of glandular and adipose tissue differs by 1.2-1.6 x over 15-40 keV: a ratio
    # beyond 2 is not an effective energy (a log-linear chain cannot tell it from thickness equalisation).
    "ratio": ("glandular / adipose attenuation", "", (1.0, 2.0)),
    "spr": ("scatter-to-primary ratio", "", (0.0, 1.5)),
    "scatter_sigma_mm": ("scatter kernel width", "mm", (3.0, 80.0)),
    "equalise": ("trend-equalisation strength", "", (0.0, 1.0)),
    "thickness_eq": ("thickness equalisation: fraction of the adipose-equivalent thickness signal removed", "",
                     (0.0, 1.0)),
    "response": ("detector response exponent: (1 - I^k) / k, the log image at 0, the linear one at 1", "",
                 (-1.0, 1.5)),
    "equalise_sigma_mm": ("thickness-equalisation scale", "mm", (5.0, 80.0)),
    "unsharp": ("unsharp-mask amount", "", (0.0, 3.0)),
    "unsharp_sigma_mm": ("unsharp-mask scale", "mm", (1.0, 30.0)),
}
_SKIN_OFFSET_MM = 1.0
_GEOMETRIC = ("sid_mm", "gap_mm", "shift_row_mm", "shift_col_mm", "yaw_deg", "tilt_row_deg", "tilt_col_deg",
              "edge_mm")


def _params(p: dict | None) -> dict:
    out = dict(BASELINE)
    for k, v in (p or {}).items():
        if k not in BASELINE:
            raise InputError(f"unknown X-ray model parameter {k!r}; known: {sorted(BASELINE)}")
        v = float(v)
        lo, hi = PARAMETERS[k][2]
        if not (math.isfinite(v) and lo - 1e-9 <= v <= hi + 1e-9):
            raise InputError(f"X-ray model parameter {k} = {v!r} is outside its range [{lo}, {hi}] "
                             f"({PARAMETERS[k][1] or 'no unit'})")
        out[k] = v
    return out


@dataclass(frozen=True)
class Placement:
    """Rigid map of mesh points to image coordinates ``x = R p + t`` (row, column, height; mm)."""

    rotation: np.ndarray
    translation_mm: np.ndarray
    keypoint_rms_mm: float
    keypoint_max_mm: float

    def apply(self, p) -> np.ndarray:
        return np.asarray(p, dtype=float) @ self.rotation.T + self.translation_mm


def place_by_keypoints(case: MammogramCase) -> Placement:
    """Least-squares rigid fit (Kabsch, no scaling, no reflection) of the mesh key points to the image's.

    Raises
    ------
    InputError
        When the fit leaves a key point more than 10 mm off: the pairs do not belong together.
    """
    P, Q = case.keypoints_mesh_mm, case.keypoints_image_mm
    pc, qc = P.mean(0), Q.mean(0)
    U, _, Vt = np.linalg.svd((P - pc).T @ (Q - qc))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    t = qc - R @ pc
    err = np.linalg.norm(P @ R.T + t - Q, axis=1)
    if err.max() > 10.0:
        raise InputError(f"the key points do not fit a rigid placement: residuals up to {err.max():.1f} mm "
                         "(are the image and mesh points in the same order?)")
    return Placement(R, t, float(np.sqrt((err ** 2).mean())), float(err.max()))


def _chest_wall_edge(mask: np.ndarray) -> str:
    """The image edge the breast touches most: the chest wall ("top", "bottom", "left" or "right")."""
    touch = {"top": mask[0].sum(), "bottom": mask[-1].sum(), "left": mask[:, 0].sum(), "right": mask[:, -1].sum()}
    side = max(touch, key=touch.get)
    if touch[side] == 0:
        raise InputError("the breast touches no image edge: the chest wall (where mammography's central ray "
                         "lies) cannot be found")
    return side


class ChainModel:
    """The pseudo mammogram of a :class:`MammogramCase` for a set of X-ray model parameters.

    Parameters
    ----------
    case : MammogramCase
    placement : Placement, optional
        Default: :func:`place_by_keypoints`.
    """

    def __init__(self, case: MammogramCase, placement: Placement | None = None):
        self.case = case
        self.placement = place_by_keypoints(case) if placement is None else placement
        self.nodes_image = self.placement.apply(case.nodes_mm)
        h = self.nodes_image[:, 2]
        self.height_range_mm = (float(h.min()), float(h.max()))
        if self.height_range_mm[1] - self.height_range_mm[0] <= 0:
            raise InputError("the placed mesh is flat along the beam")
        mask = case.mask
        self.chest_wall = _chest_wall_edge(mask)
        nr, nc = case.shape
        dr, dc = case.pixel_spacing_mm
        rows = np.flatnonzero(mask.any(axis=1))
        cols = np.flatnonzero(mask.any(axis=0))
        if self.chest_wall in ("left", "right"):
            line = mask[:, 0 if self.chest_wall == "left" else -1]
            idx = np.flatnonzero(line)
            self.source_rc = (0.5 * (idx.min() + idx.max()) * dr, (-0.5 if self.chest_wall == "left" else nc - 0.5) * dc)
        else:
            line = mask[0 if self.chest_wall == "top" else -1]
            idx = np.flatnonzero(line)
            self.source_rc = ((-0.5 if self.chest_wall == "top" else nr - 0.5) * dr, 0.5 * (idx.min() + idx.max()) * dc)
        self.breast_centre = np.array([0.5 * (rows.min() + rows.max()) * dr, 0.5 * (cols.min() + cols.max()) * dc,
                                       0.5 * sum(self.height_range_mm)])
        # Distance of every node to the mesh's side wall in the plate plane (for the rounded edge).
        faces = _boundary_faces(case.tets)
        fx = self.nodes_image[faces]
        n = np.cross(fx[:, 1] - fx[:, 0], fx[:, 2] - fx[:, 0])
        side = np.abs(n[:, 2]) < 0.5 * np.linalg.norm(n, axis=1)
        wall = np.unique(faces[side])
        if wall.size == 0:
            raise InputError("the mesh has no side wall (every boundary face faces the plates)")
        self.edge_distance_mm = cKDTree(self.nodes_image[wall, :2]).query(self.nodes_image[:, :2])[0]
        self._cache_key = None
        self._cache = None

    # -- geometry ------------------------------------------------------------------------------------------
    def geometry(self, p: dict | None = None) -> ProjectionGeometry:
        """The CC view's source and detector in image coordinates for the parameters ``p``."""
        q = _params(p)
        nr, nc = self.case.shape
        dr, dc = self.case.pixel_spacing_mm
        sid = q["sid_mm"]
        gap = q["gap_mm"]
        hmid = 0.5 * sum(self.height_range_mm)
        # World = image coordinates, the support at height 0, the detector at -gap; the beam runs down.
        iso = np.array([self.source_rc[0], self.source_rc[1], hmid])
        sod = sid - gap - hmid
        if sod <= 0:
            raise InputError(f"sid_mm = {sid} puts the source inside the breast")
        centre = np.array([0.5 * (nr - 1) * dr, 0.5 * (nc - 1) * dc])
        return ProjectionGeometry(sid, sod, detector_pixels=(nc, nr), pixel_spacing_mm=(dc, dr),
                                  isocentre_mm=tuple(iso), beam_axis=(0.0, 0.0, -1.0), detector_u=(0.0, 1.0, 0.0),
                                  detector_offset_mm=(centre[1] - self.source_rc[1], centre[0] - self.source_rc[0]))

    def placed_nodes(self, p: dict | None = None, points=None) -> np.ndarray:
        """Mesh nodes (or other mesh-frame ``points``, without the edge rounding) in image coordinates."""
        q = _params(p)
        X = self.nodes_image.copy()
        h0, h1 = self.height_range_mm
        if q["edge_mm"] > 0:
            mid = 0.5 * (h0 + h1)
            # The skin line sits 1 mm outside the side wall's nodes (within the outermost elements), so the
            # profile starts from the identity as edge_mm grows from 0 instead of collapsing the wall.
            s = np.clip((self.edge_distance_mm + _SKIN_OFFSET_MM) / q["edge_mm"], 0.0, 1.0)
            f = np.sqrt(np.clip(1.0 - (1.0 - s) ** 2, 0.0, 1.0))
            X[:, 2] = mid + (X[:, 2] - mid) * f
        c = self.breast_centre
        R = (rotation_about_axis(np.array([0.0, 0.0, 1.0]), math.radians(q["yaw_deg"]))
             @ rotation_about_axis(np.array([1.0, 0.0, 0.0]), math.radians(q["tilt_row_deg"]))
             @ rotation_about_axis(np.array([0.0, 1.0, 0.0]), math.radians(q["tilt_col_deg"])))
        t = np.array([q["shift_row_mm"], q["shift_col_mm"], 0.0]) + c
        # A tilted breast still rests on the support: lift it back to its lowest height.
        t[2] += h0 - ((X - c) @ R.T + t)[:, 2].min()
        if points is not None:
            X = self.placement.apply(points)
        return (X - c) @ R.T + t

    def keypoints_on_detector(self, p: dict | None = None) -> np.ndarray:
        """The mesh key points projected on the detector, (k, 2) as (row, column) mm."""
        g = self.geometry(p)
        uv = g.project_points(self.placed_nodes(p, points=self.case.keypoints_mesh_mm))
        u0, v0 = g.detector_origin_2d()
        return np.stack([uv[:, 1] - v0, uv[:, 0] - u0], axis=1)

    # -- images --------------------------------------------------------------------------------------------
    def paths(self, p: dict | None = None) -> tuple:
        """(path_mm, glandular_path_mm) per pixel; cached for the last geometric parameters."""
        q = _params(p)
        key = tuple(q[k] for k in _GEOMETRIC)
        if key != self._cache_key:
            L, Lg = project_tetrahedra(self.placed_nodes(q), self.case.tets, self.geometry(q),
                                       values=self.case.glandularity)
            self._cache_key, self._cache = key, (L, Lg)
        return self._cache

    def transmitted(self, p: dict | None = None) -> tuple:
        """(I / I0, body mask): primary plus scatter."""
        q = _params(p)
        L, Lg = self.paths(q)
        mu_a = q["mu_adipose_per_m"] * 1e-3
        A = mu_a * ((L - Lg) + q["ratio"] * Lg)
        body = L > 0.0
        Ip = np.exp(-A)
        if q["spr"] > 0:
            sig = q["scatter_sigma_mm"] / np.asarray(self.case.pixel_spacing_mm)
            w = ndimage.gaussian_filter(body.astype(float), sig)
            mean = ndimage.gaussian_filter(np.where(body, Ip, 0.0), sig) / np.maximum(w, 1e-12)
            Ip = np.where(body, Ip + q["spr"] * mean, Ip)
        return Ip, body

    def image(self, p: dict | None = None) -> tuple:
        """(presentation image, body mask): the pseudo mammogram before the grey-scale map."""
        q = _params(p)
        I, body = self.transmitted(q)
        dc, dr = self.case.pixel_spacing_mm[1], self.case.pixel_spacing_mm[0]
        L, _ = self.paths(q)
        if q["thickness_eq"] > 0:
            # peripheral equalisation as systems do it from the compressed thickness: -log I loses
            # thickness_eq x mu_adipose x L (the log image of fat of the same thickness)
            I = I * np.exp(q["thickness_eq"] * q["mu_adipose_per_m"] * 1e-3 * L)
        if q["response"] != 0:
            # a detector whose signal is the Box-Cox transform (1 - I^k) / k of the transmission instead of
            # -log I: for_presentation takes -log, so hand it exp(-(1 - I^k) / k)
            k = q["response"]
            I = np.exp(-(1.0 - I ** k) / k)
        y = for_presentation(I, (dc, dr), body=body, unsharp_sigma_mm=q["unsharp_sigma_mm"],
                             unsharp_amount=q["unsharp"], equalise_sigma_mm=q["equalise_sigma_mm"],
                             equalise_strength=q["equalise"])
        # 0 outside the breast, as the measured image is masked (the unsharp mask's halo lies outside)
        return np.where(body, y, 0.0), body


def _boundary_faces(tets: np.ndarray) -> np.ndarray:
    f = np.concatenate([tets[:, [0, 1, 2]], tets[:, [0, 1, 3]], tets[:, [0, 2, 3]], tets[:, [1, 2, 3]]])
    s = np.sort(f, axis=1)
    _, inv, cnt = np.unique(s, axis=0, return_inverse=True, return_counts=True)
    return f[cnt[inv.ravel()] == 1]


def grey_map(y: np.ndarray, measured: np.ndarray, pixels: np.ndarray) -> tuple:
    """Gain and offset ``(a, b)`` with ``measured ~ a + b y`` on ``pixels`` (least squares)."""
    x, m = y[pixels], measured[pixels]
    A = np.stack([np.ones_like(x), x], axis=1)
    (a, b), *_ = np.linalg.lstsq(A, m, rcond=None)
    return float(a), float(b)


def compare_images(model: np.ndarray, measured: np.ndarray, pixels: np.ndarray) -> dict:
    """NCC, NMI and the residual RMS (grey values, after the affine grey map) of two images on ``pixels``."""
    a, b = grey_map(model, measured, pixels)
    r = measured[pixels] - (a + b * model[pixels])
    return {"ncc": masked_ncc(model, measured, pixels), "nmi": _nmi(model, measured, pixels),
            "rms": float(np.sqrt((r ** 2).mean())), "gain": b, "offset": a}


def _outline(mask):
    return mask & ~ndimage.binary_erosion(mask)


def outline_measures(model_body: np.ndarray, measured_mask: np.ndarray, spacing_mm) -> dict:
    """DICE of the breast outlines and the mean and 95th-percentile symmetric contour distance (mm)."""
    a, b = np.asarray(model_body, bool), np.asarray(measured_mask, bool)
    dice = 2.0 * (a & b).sum() / max(a.sum() + b.sum(), 1)
    ca, cb = _outline(a), _outline(b)
    if not ca.any() or not cb.any():
        raise InputError("an outline is empty: the model or the measured breast has no pixels")
    da = ndimage.distance_transform_edt(~cb, sampling=spacing_mm)[ca]
    db = ndimage.distance_transform_edt(~ca, sampling=spacing_mm)[cb]
    d = np.concatenate([da, db])
    return {"dice": float(dice), "contour_mm": float(d.mean()), "contour_p95_mm": float(np.percentile(d, 95))}


def thickness_measures(path_mm: np.ndarray, measured_mm: np.ndarray, mask: np.ndarray, spacing_mm, *,
                       edge_band_mm: float = 10.0) -> dict:
    """Projected thickness against the measured map: mean and p95 absolute error (mm), inside and near the edge."""
    m = np.asarray(mask, bool)
    dist = ndimage.distance_transform_edt(m, sampling=spacing_mm)
    err = np.abs(path_mm - measured_mm)
    out = {}
    for name, sel in (("all", m), ("inner", m & (dist > edge_band_mm)), ("edge", m & (dist <= edge_band_mm))):
        e = err[sel]
        out[name] = {"mae_mm": float(e.mean()), "p95_mm": float(np.percentile(e, 95)), "pixels": int(sel.sum()),
                     "model_mean_mm": float(path_mm[sel].mean()), "measured_mean_mm": float(measured_mm[sel].mean())}
    return out
