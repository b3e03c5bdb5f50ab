"""Aligning pseudo X-rays with X-ray images: 2-D rigid registration and the 3-D pose loop.

* :func:`rigid_2d`: translation (u, v) and in-plane rotation of one detector
  image onto another by NCC or NMI, coarse to fine (Gaussian pyramid,
  Powell's method on linear resampling).
* :func:`align_pose`: the thesis' alternating loop (chapter 6): project the
  3-D volume at the current pose, register the pseudo X-ray to the target in
  2-D, move the volume in the beam by the equivalent 3-D motion (rotation
  about the beam axis, translation parallel to the detector scaled by the
  magnification), and repeat until the 2-D correction is below tolerance.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage, optimize

from ..errors import InputError
from .geometry import ProjectionGeometry, VolumePose, rotation_matrix

__all__ = ["Rigid2D", "rigid_2d", "align_pose", "PoseAlignment", "resample_on_detector", "masked_ncc"]

log = logging.getLogger(__name__)


@dataclass
class Rigid2D:
    """A 2-D rigid map of detector coordinates: ``T(x) = R(angle) x + t`` (mm, degrees, about (0, 0))."""

    tu_mm: float = 0.0
    tv_mm: float = 0.0
    angle_deg: float = 0.0
    metric: float = float("nan")

    def apply(self, uv) -> np.ndarray:
        a = np.deg2rad(self.angle_deg)
        R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        return np.asarray(uv, dtype=float) @ R.T + np.array([self.tu_mm, self.tv_mm])


def resample_on_detector(img, geometry, params):
    """img(T(x)) on the detector pixels: (nv, nu) with linear interpolation, 0 outside.

    ``params = (tu, tv, angle)``: the in-plane translation (mm) and rotation
    (deg) of :class:`Rigid2D`; ``img`` is an array on ``geometry``'s
    detector pixels.
    """
    tu, tv, ang = params
    nu, nv = geometry.detector_pixels
    du, dv = geometry.pixel_spacing_mm
    u0, v0 = geometry.detector_origin_2d()
    uu, vv = np.meshgrid(u0 + du * np.arange(nu), v0 + dv * np.arange(nv))
    a = np.deg2rad(ang)
    x = np.cos(a) * uu - np.sin(a) * vv + tu
    y = np.sin(a) * uu + np.cos(a) * vv + tv
    return ndimage.map_coordinates(img, [(y - v0) / dv, (x - u0) / du], order=1, mode="constant", cval=0.0)


def masked_ncc(a, b, m) -> float:
    """Normalised cross-correlation of arrays ``a`` and ``b`` over the boolean mask ``m`` (0 where either is flat)."""
    x, y = a[m] - a[m].mean(), b[m] - b[m].mean()
    den = np.sqrt((x * x).sum() * (y * y).sum())
    return float((x * y).sum() / den) if den > 0 else 0.0


def _nmi(a, b, m, bins=32):
    h, _, _ = np.histogram2d(a[m], b[m], bins=bins)
    p = h / max(h.sum(), 1)

    def ent(q):
        q = q[q > 0]
        return -(q * np.log(q)).sum()

    j = ent(p.ravel())
    return float((ent(p.sum(0)) + ent(p.sum(1))) / j) if j > 0 else 0.0


def rigid_2d(fixed, moving, geometry: ProjectionGeometry, *, metric: str = "ncc", mask=None,
             initial: Rigid2D | None = None, levels=(4.0, 2.0, 1.0), max_shift_mm: float | None = None) -> Rigid2D:
    """Rigid 2-D registration of ``moving`` onto ``fixed`` (both (nv, nu) on the detector of ``geometry``).

    Finds ``T`` with ``moving(T(x)) ~ fixed(x)``: a feature at ``x`` in the
    fixed image is at ``T(x)`` in the moving one.

    Parameters
    ----------
    metric : {"ncc", "nmi"}
    mask : ndarray of bool (nv, nu), optional
        Fixed-image pixels that count (default: all).
    levels : sequence of float
        Gaussian sigmas (pixels) of the coarse-to-fine pyramid; the last
        level at 1 pixel keeps the optimum close to the sharp image's.
    """
    F = np.asarray(fixed, dtype=float)
    M = np.asarray(moving, dtype=float)
    nu, nv = geometry.detector_pixels
    if F.shape != (nv, nu) or M.shape != (nv, nu):
        raise InputError(f"images must be (rows, columns) = {(nv, nu)}, got {F.shape} and {M.shape}")
    if not (np.all(np.isfinite(F)) and np.all(np.isfinite(M))):
        raise InputError("images contain non-finite values")
    if np.ptp(F) == 0 or np.ptp(M) == 0:
        raise InputError("an image is constant: the similarity is undefined")
    if metric not in ("ncc", "nmi"):
        raise InputError(f"metric must be 'ncc' or 'nmi', got {metric!r}")
    m = np.ones(F.shape, bool) if mask is None else np.asarray(mask, dtype=bool)
    if m.shape != F.shape or not m.any():
        raise InputError("mask must be a non-empty boolean image of the detector's shape")
    score = masked_ncc if metric == "ncc" else _nmi
    x = np.zeros(3) if initial is None else np.array([initial.tu_mm, initial.tv_mm, initial.angle_deg])
    pitch = float(np.mean(geometry.pixel_spacing_mm))
    best = -np.inf
    for sigma in levels:
        Fs, Ms = ndimage.gaussian_filter(F, sigma), ndimage.gaussian_filter(M, sigma)
        # Scale the parameters so one unit is about a pixel of motion at the image edge.
        radius = 0.5 * pitch * max(nu, nv)
        scale = np.array([pitch * sigma, pitch * sigma, np.rad2deg(pitch * sigma / radius)])

        def cost(z):
            p = x0 + z * scale
            if max_shift_mm is not None and np.hypot(p[0], p[1]) > max_shift_mm:
                return 1.0 + np.hypot(p[0], p[1])
            return -score(Fs, resample_on_detector(Ms, geometry, p), m)

        x0 = x.copy()
        res = optimize.minimize(cost, np.zeros(3), method="Powell",
                                options={"xtol": 1e-3, "ftol": 1e-7, "maxfev": 2000})
        x = x0 + res.x * scale
        best = -res.fun
    return Rigid2D(float(x[0]), float(x[1]), float(x[2]), float(best))


@dataclass
class PoseAlignment:
    """Result of :func:`align_pose`: the pose, its 2-D residual correction and the history."""

    pose: VolumePose
    converged: bool
    correction: Rigid2D
    history: list = field(default_factory=list)


def align_pose(project, target, geometry: ProjectionGeometry, *, initial: VolumePose | None = None,
               metric: str = "ncc", mask=None, tol_mm: float = 0.05, tol_deg: float = 0.05,
               max_iterations: int = 10, progress=None) -> PoseAlignment:
    """Move a volume in the ray caster until its pseudo X-ray aligns with ``target`` (thesis chapter 6).

    Parameters
    ----------
    project : callable
        ``project(pose) -> (nv, nu) image`` comparable with ``target`` (e.g.
        a presentation-processed :func:`~itkbiomech.drr.project.pseudo_xray`).
    target : ndarray (nv, nu)
        The X-ray image to match.
    initial : VolumePose
        Starting pose (default identity).
    tol_mm, tol_deg
        Convergence: the 2-D correction's translation (detector mm) and rotation.

    Notes
    -----
    The 2-D correction ``T`` (pseudo X-ray features at ``T(x)`` sit at
    ``x`` in the target) moves the volume by the inverse of ``T``: a
    rotation by ``-angle`` about the beam axis through the source (which
    rotates the projection about the principal point exactly) and a
    translation ``-R^T t / M`` parallel to the detector, where ``M`` is the
    magnification at the isocentre (exact for points at the isocentre's
    depth, hence the iteration).
    """
    pose = VolumePose() if initial is None else initial
    T = np.asarray(target, dtype=float)
    history = []
    corr = Rigid2D()
    for k in range(int(max_iterations)):
        drr = np.asarray(project(pose), dtype=float)
        corr = rigid_2d(T, drr, geometry, metric=metric, mask=mask)
        history.append({"iteration": k, "tu_mm": corr.tu_mm, "tv_mm": corr.tv_mm, "angle_deg": corr.angle_deg,
                        "metric": corr.metric})
        if progress:
            progress(f"pose iteration {k}: 2-D correction ({corr.tu_mm:.3f}, {corr.tv_mm:.3f}) mm, "
                     f"{corr.angle_deg:.3f} deg, {metric} {corr.metric:.4f}")
        log.info("pose iteration %d: correction %.4f %.4f mm %.4f deg", k, corr.tu_mm, corr.tv_mm, corr.angle_deg)
        if np.hypot(corr.tu_mm, corr.tv_mm) < tol_mm and abs(corr.angle_deg) < tol_deg:
            return PoseAlignment(pose, True, corr, history)
        a = np.deg2rad(corr.angle_deg)
        R2 = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        t_inv = -(R2.T @ np.array([corr.tu_mm, corr.tv_mm])) / geometry.magnification
        Q = rotation_matrix(geometry.w, -corr.angle_deg)
        pose = pose.compose_in_beam(Q, t_inv[0] * geometry.u + t_inv[1] * geometry.v, geometry.source)
    return PoseAlignment(pose, False, corr, history)
