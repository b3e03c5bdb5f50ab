"""Perspective projection geometry: point source, flat detector, rigid volume pose.

Kept apart from the ray-casting kernels (:mod:`itkbiomech.drr.raycast`) and
free of ITK. Lengths in mm, angles in degrees at the API.

The beam frame: the source lies at ``isocentre - SOD * w`` and the detector
centre at ``isocentre + (SDD - SOD) * w``, where ``w`` is the unit beam axis
(source to detector). The detector rows run along ``u`` (columns index)
and ``v = w x u``; pixel ``(i, j)`` (column, row) sits at
``centre + (i - (nu - 1) / 2) du u + (j - (nv - 1) / 2) dv v``. A volume is
placed in the beam by a rigid pose ``x = R (p - c) + c + t`` (``p`` volume
point, ``c`` centre of rotation, ``x`` beam-frame point).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from ..errors import InputError
from ..rotations import rotation_about_axis

__all__ = ["ProjectionGeometry", "VolumePose", "rotation_matrix"]


def _unit(v, name):
    a = np.asarray(v, dtype=float).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)) or np.linalg.norm(a) == 0:
        raise InputError(f"{name} must be a finite non-zero 3-vector, got {v!r}")
    return a / np.linalg.norm(a)


@dataclass(frozen=True)
class ProjectionGeometry:
    """A point source and a flat detector.

    Parameters
    ----------
    source_to_detector_mm : float
        SDD: distance from the source to the detector plane along the beam axis.
    source_to_isocentre_mm : float
        SOD: distance from the source to the isocentre (0 < SOD < SDD).
    detector_pixels : (int, int)
        Columns and rows (nu, nv).
    pixel_spacing_mm : (float, float)
        Pixel pitch along u and v.
    isocentre_mm : (3,) float
        The point of the beam axis at SOD from the source (world mm).
    beam_axis : (3,) float
        Direction from the source to the detector (normalised).
    detector_u : (3,) float
        Direction of increasing column index (orthogonalised against the beam axis).
    detector_offset_mm : (float, float)
        Shift of the detector centre in its plane (u, v) from the beam axis.
    """

    source_to_detector_mm: float
    source_to_isocentre_mm: float
    detector_pixels: tuple = (256, 256)
    pixel_spacing_mm: tuple = (1.0, 1.0)
    isocentre_mm: tuple = (0.0, 0.0, 0.0)
    beam_axis: tuple = (0.0, 0.0, 1.0)
    detector_u: tuple = (1.0, 0.0, 0.0)
    detector_offset_mm: tuple = (0.0, 0.0)

    def __post_init__(self):
        sdd, sod = float(self.source_to_detector_mm), float(self.source_to_isocentre_mm)
        if not (np.isfinite(sdd) and sdd > 0):
            raise InputError(f"source_to_detector_mm must be a positive distance, got {self.source_to_detector_mm!r}")
        if not (np.isfinite(sod) and 0 < sod < sdd):
            raise InputError(f"source_to_isocentre_mm must lie in (0, source_to_detector_mm = {sdd}), "
                             f"got {self.source_to_isocentre_mm!r}")
        px = tuple(int(v) for v in np.broadcast_to(np.asarray(self.detector_pixels), 2))
        if min(px) < 1 or not np.allclose(np.asarray(self.detector_pixels, dtype=float), px):
            raise InputError(f"detector_pixels must be two positive integers, got {self.detector_pixels!r}")
        sp = np.broadcast_to(np.asarray(self.pixel_spacing_mm, dtype=float), 2)
        if not np.all(np.isfinite(sp) & (sp > 0)):
            raise InputError(f"pixel_spacing_mm must be positive, got {self.pixel_spacing_mm!r}")
        iso = np.asarray(self.isocentre_mm, dtype=float)
        if iso.shape != (3,) or not np.all(np.isfinite(iso)):
            raise InputError(f"isocentre_mm must be a finite 3-vector, got {self.isocentre_mm!r}")
        w = _unit(self.beam_axis, "beam_axis")
        u = _unit(self.detector_u, "detector_u")
        u = u - (u @ w) * w
        if np.linalg.norm(u) < 1e-6:
            raise InputError("detector_u must not be parallel to beam_axis")
        off = np.broadcast_to(np.asarray(self.detector_offset_mm, dtype=float), 2)
        object.__setattr__(self, "detector_pixels", px)
        object.__setattr__(self, "pixel_spacing_mm", tuple(float(v) for v in sp))
        object.__setattr__(self, "isocentre_mm", tuple(float(v) for v in iso))
        object.__setattr__(self, "beam_axis", tuple(w))
        object.__setattr__(self, "detector_u", tuple(u / np.linalg.norm(u)))
        object.__setattr__(self, "detector_offset_mm", tuple(float(v) for v in off))

    @property
    def w(self) -> np.ndarray:
        return np.asarray(self.beam_axis)

    @property
    def u(self) -> np.ndarray:
        return np.asarray(self.detector_u)

    @property
    def v(self) -> np.ndarray:
        return np.cross(self.w, self.u)

    @property
    def source(self) -> np.ndarray:
        """Source position (mm)."""
        return np.asarray(self.isocentre_mm) - self.source_to_isocentre_mm * self.w

    @property
    def detector_centre(self) -> np.ndarray:
        off = self.detector_offset_mm
        return (np.asarray(self.isocentre_mm) + (self.source_to_detector_mm - self.source_to_isocentre_mm) * self.w
                + off[0] * self.u + off[1] * self.v)

    @property
    def magnification(self) -> float:
        """SDD / SOD: the size on the detector of a unit length at the isocentre."""
        return self.source_to_detector_mm / self.source_to_isocentre_mm

    def detector_origin_2d(self) -> tuple:
        """Position (u, v) in mm of pixel (0, 0) in the detector plane, the beam axis at (0, 0)."""
        (nu, nv), (du, dv), off = self.detector_pixels, self.pixel_spacing_mm, self.detector_offset_mm
        return (off[0] - 0.5 * (nu - 1) * du, off[1] - 0.5 * (nv - 1) * dv)

    def pixel_centres(self) -> np.ndarray:
        """World positions of the pixel centres, (nv, nu, 3) mm."""
        (nu, nv), (du, dv) = self.detector_pixels, self.pixel_spacing_mm
        a = (np.arange(nu) - 0.5 * (nu - 1)) * du
        b = (np.arange(nv) - 0.5 * (nv - 1)) * dv
        return (self.detector_centre[None, None, :] + a[None, :, None] * self.u[None, None, :]
                + b[:, None, None] * self.v[None, None, :])

    def project_points(self, points_mm) -> np.ndarray:
        """Detector (u, v) mm of world points (n, 3), the beam axis at (0, 0)."""
        p = np.asarray(points_mm, dtype=float).reshape(-1, 3)
        rel = p - self.source
        depth = rel @ self.w
        if np.any(depth <= 0):
            raise InputError("a point lies behind the source (or on its plane); it does not project")
        s = self.source_to_detector_mm / depth
        return np.stack([(rel @ self.u) * s, (rel @ self.v) * s], axis=1)

    def with_(self, **changes) -> "ProjectionGeometry":
        return replace(self, **changes)


def rotation_matrix(axis, angle_deg: float) -> np.ndarray:
    """Rotation by ``angle_deg`` about ``axis`` (right hand, Rodrigues)."""
    return rotation_about_axis(_unit(axis, "axis"), np.deg2rad(float(angle_deg)))


@dataclass(frozen=True)
class VolumePose:
    """Rigid placement of a volume in the beam frame: ``x = R (p - c) + c + t`` (mm).

    Parameters
    ----------
    rotation : (3, 3) array
        Proper rotation matrix R.
    translation_mm : (3,) array
        t.
    centre_mm : (3,) array
        Centre of rotation c (volume coordinates).
    """

    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    translation_mm: np.ndarray = field(default_factory=lambda: np.zeros(3))
    centre_mm: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self):
        R = np.asarray(self.rotation, dtype=float)
        if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-9) or np.linalg.det(R) < 0:
            raise InputError("rotation must be a proper 3x3 rotation matrix")
        t = np.asarray(self.translation_mm, dtype=float)
        c = np.asarray(self.centre_mm, dtype=float)
        if t.shape != (3,) or c.shape != (3,) or not (np.all(np.isfinite(t)) and np.all(np.isfinite(c))):
            raise InputError("translation_mm and centre_mm must be finite 3-vectors")
        object.__setattr__(self, "rotation", R)
        object.__setattr__(self, "translation_mm", t)
        object.__setattr__(self, "centre_mm", c)

    def apply(self, p) -> np.ndarray:
        """Volume points (n, 3) -> beam-frame points."""
        p = np.asarray(p, dtype=float)
        return (p - self.centre_mm) @ self.rotation.T + self.centre_mm + self.translation_mm

    def inverse_apply(self, x) -> np.ndarray:
        """Beam-frame points (n, 3) -> volume points."""
        x = np.asarray(x, dtype=float)
        return (x - self.centre_mm - self.translation_mm) @ self.rotation + self.centre_mm

    def compose_in_beam(self, rotation, translation_mm, centre_mm) -> "VolumePose":
        """This pose followed by a rigid motion of the beam frame about ``centre_mm`` (beam frame)."""
        Q = np.asarray(rotation, dtype=float)
        cq = np.asarray(centre_mm, dtype=float)
        R = Q @ self.rotation
        # x' = Q (x - cq) + cq + tq with x = R0 (p - c) + c + t0
        t = Q @ (self.centre_mm + self.translation_mm - cq) + cq + np.asarray(translation_mm) - self.centre_mm
        return VolumePose(R, t, self.centre_mm)
