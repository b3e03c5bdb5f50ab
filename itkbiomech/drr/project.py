"""Pseudo X-rays of ITK images: label path lengths, intensity DRRs, ITK's ray caster as reference.

The numba kernels (:mod:`.raycast`) trace rays in the volume's own
coordinates: the source and the detector pixels are mapped there by the
inverse of the volume pose. Results come back as numpy arrays (rows along
v, columns along u) or as 2-D ``itk.Image`` on the detector
(:func:`detector_image`): spacing the pixel pitch, origin the (u, v)
position of pixel (0, 0) with the beam axis at (0, 0).
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..itk_adapters import ImageGrid, image_from_array, image_grid
from ..metrics.similarity import as_array
from .geometry import ProjectionGeometry, VolumePose
from .raycast import (
    detector_line_integrals,
    label_path_lengths,
    line_integrals,
    resample_to_frame,
    shear_warp_line_integrals,
)
from .xray import beer_lambert

__all__ = ["project_labels", "project_intensity", "pseudo_xray", "detector_image", "itk_ray_cast_drr",
           "projected_mask"]


def _volume(image, name):
    return image_grid(image), as_array(image, name)


def _native_array(image):
    """Pixels as float32 when the image is float32 (no float64 copy), else float64."""
    if isinstance(image, np.ndarray):
        return image if image.dtype == np.float32 else image.astype(np.float64)
    if type(image).__module__.split(".")[0] == "itk":
        import itk

        a = itk.array_view_from_image(image)
        if a.dtype == np.float32:
            return np.asarray(a)
    return as_array(image, "image")


def _box_corners(grid) -> np.ndarray:
    """The 8 corners (mm) of the volume's voxel box (voxel centres +- half a voxel)."""
    n = np.asarray(grid.size, dtype=float)
    idx = np.array([[i, j, k] for i in (-0.5, n[0] - 0.5) for j in (-0.5, n[1] - 0.5) for k in (-0.5, n[2] - 0.5)])
    return grid.index_to_physical_points(idx)


def _rays(grid, geometry: ProjectionGeometry, pose: VolumePose | None, *, targets: bool = True):
    """Source and pixel centres (None unless ``targets``) in volume coordinates, with the geometry checks."""
    if not isinstance(geometry, ProjectionGeometry):
        raise InputError(f"geometry must be a ProjectionGeometry, got {type(geometry).__name__}")
    pose = VolumePose() if pose is None else pose
    src = pose.inverse_apply(geometry.source[None, :])[0]
    tgt = pose.inverse_apply(geometry.pixel_centres().reshape(-1, 3)) if targets else None
    q = grid.physical_to_index(src[None, :])[0]
    if np.all((q >= -0.5) & (q <= np.asarray(grid.size) - 0.5)):
        raise InputError(f"the source {np.round(geometry.source, 2).tolist()} mm lies inside the volume; "
                         "increase source_to_isocentre_mm or move the volume")
    # The object must lie between the source and the detector: a detector
    # plane through the volume would cut every ray short (ITK's ray caster
    # would instead integrate past the detector).
    depth = (pose.apply(_box_corners(grid)) - geometry.source) @ geometry.w
    if depth.max() > geometry.source_to_detector_mm:
        raise InputError(f"the detector plane cuts the volume (it reaches {depth.max():.1f} mm from the source, "
                         f"the detector is at {geometry.source_to_detector_mm:.1f} mm); increase "
                         "source_to_detector_mm or move the isocentre towards the source")
    return src, tgt


def _check_hit(values, what):
    if not np.any(values > 0):
        raise InputError(f"no ray of the detector crosses the {what}: the volume lies outside the beam "
                         "(check the isocentre, the pose and the detector size)")


def project_labels(label_image, geometry: ProjectionGeometry, *, pose: VolumePose | None = None,
                   labels=None, method: str = "siddon", oversample: float | None = None) -> tuple[np.ndarray, list]:
    """Path length (mm) through each tissue label per detector pixel.

    Parameters
    ----------
    method : {"siddon", "planes"}
        ``"siddon"``: exact path lengths through the voxels of each label
        (all labels in one pass). ``"planes"``: each label's mask ray cast as
        ITK's ray caster does it (one bilinear sample of the mask per voxel
        plane; the thesis' per-tissue DRRs), by separable plane sums when the
        volume lines up with the detector and by shear-warp
        (:func:`~.raycast.shear_warp_line_integrals`) otherwise: partial
        voxels at tissue boundaries count by interpolation, not exactly.
    oversample : float, optional
        ``"planes"`` on a rotated volume: intermediate pixels per detector pixel and axis (default: four
        per voxel, at least one).

    Returns
    -------
    lengths : ndarray (nv, nu, k)
    labels : list of int
        The label of each of the k tissues (default: every non-zero label).
    """
    if method not in ("siddon", "planes"):
        raise InputError(f"method must be 'siddon' or 'planes', got {method!r}")
    grid, lab = _volume(label_image, "label_image")
    if labels is None:
        labels = [int(v) for v in np.unique(lab) if v != 0]
        if not labels:
            raise InputError("label_image has no non-zero label")
    nu, nv = geometry.detector_pixels
    if method == "planes":
        aligned = pose is None or np.allclose(np.asarray(pose.rotation), np.eye(3))
        lab = np.rint(lab).astype(np.int64) if not np.issubdtype(lab.dtype, np.integer) else lab
        src, p00, du, dv = _detector_in_volume(grid, geometry, pose)      # with the geometry's checks
        if aligned:
            L = np.stack([detector_line_integrals((lab == v).astype(np.float32), grid, src, p00, du, dv, (nv, nu))
                          for v in labels], axis=-1)
        else:
            L = shear_warp_line_integrals(lab, grid, src, p00, du, dv, (nv, nu), oversample=oversample,
                                          label_values=labels)
        _check_hit(L.sum(axis=-1).ravel(), "labelled volume")
        return L, list(labels)
    src, tgt = _rays(grid, geometry, pose)
    L = label_path_lengths(np.rint(lab).astype(np.int64), grid, src, tgt, labels)
    _check_hit(L.sum(axis=1), "labelled volume")
    return L.reshape(nv, nu, len(labels)), list(labels)


def _beam_frame_volume(vol, grid, geometry: ProjectionGeometry, pose: VolumePose):
    """The volume resampled onto a grid aligned with (u, v, w), at its smallest spacing."""
    D = np.column_stack([geometry.u, geometry.v, geometry.w])
    c = pose.apply(_box_corners(grid)) @ D                             # (u, v, w) coordinates
    h = float(np.min(grid.spacing))
    lo, hi = c.min(axis=0) + 0.5 * h, c.max(axis=0) - 0.5 * h
    size = np.maximum(np.ceil((hi - lo) / h).astype(int) + 1, 2)
    frame = ImageGrid(tuple(int(v) for v in size), np.full(3, h), D @ lo, D)
    # output index -> world -> volume point -> volume index, all affine
    M = np.linalg.inv(grid.index_to_physical)
    A = M @ pose.rotation.T @ (D * h)
    b = M @ (pose.rotation.T @ (D @ lo - pose.centre_mm - pose.translation_mm) + pose.centre_mm - grid.origin)
    return resample_to_frame(vol, grid, (A, b), frame.shape), frame


def project_intensity(image, geometry: ProjectionGeometry, *, pose: VolumePose | None = None,
                      step_mm: float | None = None, method: str = "auto", oversample: float | None = None) -> np.ndarray:
    """Line integral of the (trilinear) intensity per detector pixel, (nv, nu), intensity x mm.

    Parameters
    ----------
    step_mm : float, optional
        Midpoint rule with this step instead of one sample per voxel plane.
    method : {"auto", "rays", "resample"}
        ``"auto"``: separable plane sums when the volume's axes line up with
        the detector and the beam (:func:`~.raycast.detector_line_integrals`),
        the per-ray kernel otherwise; both take ITK's samples.
        ``"rays"``: always the per-ray kernel. ``"resample"``: a volume that
        does not line up is first resampled (trilinear) onto a beam-aligned
        grid of its smallest spacing and summed separably: several times
        faster for rotated poses (the pose loop), at the price of a second
        interpolation (no longer ITK's samples exactly). ``"warp"``: shear-warp
        (:func:`~.raycast.shear_warp_line_integrals`): ITK's samples for the
        rays of an intermediate image on the volume's far face, then a 2-D
        bilinear warp to the detector; the fastest for any pose.
    oversample : float, optional
        ``"warp"`` only: intermediate pixels per detector pixel and axis
        (default: enough for four per voxel, at least one).
    """
    if method not in ("auto", "rays", "resample", "warp"):
        raise InputError(f"method must be 'auto', 'rays', 'resample' or 'warp', got {method!r}")
    grid = image_grid(image)
    vol = _native_array(image)
    if method == "resample" and step_mm is None and pose is not None and not np.allclose(pose.rotation, np.eye(3)):
        _rays(grid, geometry, pose, targets=False)          # the checks on the original volume
        vol, grid = _beam_frame_volume(vol, grid, geometry, pose)
        pose = None
    out = _intensity(vol, grid, geometry, pose, step_mm, method, oversample)
    # An all-zero DRR of a non-zero volume: no ray met it.
    if not np.any(out) and np.any(vol):
        _check_hit(out, "volume")
    return out


def _detector_in_volume(grid, geometry, pose):
    """The source, pixel (0, 0) and the column / row steps in volume coordinates (a rigid pose keeps the
    detector a regular grid)."""
    src, _ = _rays(grid, geometry, pose, targets=False)
    pose = VolumePose() if pose is None else pose
    u0, v0 = geometry.detector_origin_2d()
    c = geometry.detector_centre - np.asarray(geometry.detector_offset_mm) @ np.stack([geometry.u, geometry.v])
    p00 = pose.inverse_apply((c + u0 * geometry.u + v0 * geometry.v)[None, :])[0]
    du = pose.rotation.T @ (geometry.pixel_spacing_mm[0] * geometry.u)
    dv = pose.rotation.T @ (geometry.pixel_spacing_mm[1] * geometry.v)
    return src, p00, du, dv


def _intensity(vol, grid, geometry, pose, step_mm, method, oversample=None):
    nu, nv = geometry.detector_pixels
    if method == "rays" and step_mm is None:
        src, tgt = _rays(grid, geometry, pose)
        return line_integrals(vol, grid, src, tgt).reshape(nv, nu)
    if step_mm is None:
        src, p00, du, dv = _detector_in_volume(grid, geometry, pose)
        if method == "warp":
            return shear_warp_line_integrals(vol, grid, src, p00, du, dv, (nv, nu), oversample=oversample)
        return detector_line_integrals(vol, grid, src, p00, du, dv, (nv, nu))
    src, tgt = _rays(grid, geometry, pose)
    out = line_integrals(vol, grid, src, tgt, step_mm=step_mm)
    return out.reshape(nv, nu)


def projected_mask(label_image, geometry: ProjectionGeometry, label: int, *, pose=None,
                   min_path_mm: float = 0.0) -> np.ndarray:
    """Detector pixels whose ray crosses ``label`` (path > ``min_path_mm``): the projected mask, bool (nv, nu)."""
    L, _ = project_labels(label_image, geometry, pose=pose, labels=[int(label)])
    return L[..., 0] > float(min_path_mm)


def pseudo_xray(label_image, geometry: ProjectionGeometry, mu_per_m: dict, *, pose=None,
                i0: float = 1.0, method: str = "siddon") -> np.ndarray:
    """Raw transmitted intensity ``I0 exp(-sum mu_t L_t)`` of a tissue-labelled volume, (nv, nu).

    Every non-zero label of the volume must have an attenuation value in
    ``mu_per_m`` (1/m); label 0 is air. ``method`` is :func:`project_labels`'
    (``"planes"``: the fast per-tissue mode).
    """
    grid, lab = _volume(label_image, "label_image")
    present = [int(v) for v in np.unique(np.rint(lab)) if v != 0]
    missing = [v for v in present if v not in {int(k) for k in mu_per_m}]
    if missing:
        raise InputError(f"labels {missing} of the volume have no attenuation value; give mu_per_m for them "
                         f"(e.g. attenuation_from_tissues({{{missing[0]}: 'glandular'}}))")
    L, labels = project_labels(label_image, geometry, pose=pose, labels=present, method=method)
    return beer_lambert(L, labels, mu_per_m, i0=i0)


def detector_image(array2d, geometry: ProjectionGeometry):
    """A (nv, nu) array as a 2-D ``itk.Image[F, 2]`` on the detector (mm in the detector plane)."""
    import itk

    a = np.asarray(array2d, dtype=np.float32)
    nu, nv = geometry.detector_pixels
    if a.shape != (nv, nu):
        raise InputError(f"array has shape {a.shape}, the detector {(nv, nu)} (rows, columns)")
    img = itk.image_from_array(np.ascontiguousarray(a))
    img.SetSpacing([float(v) for v in geometry.pixel_spacing_mm])
    img.SetOrigin([float(v) for v in geometry.detector_origin_2d()])
    return img


def itk_ray_cast_drr(image, geometry: ProjectionGeometry, *, pose: VolumePose | None = None,
                     threshold: float = 0.0) -> np.ndarray:
    """ITK's ``RayCastInterpolateImageFunction`` DRR (the DigitallyReconstructedRadiograph1 set-up).

    A ``ResampleImageFilter`` places a one-slice output grid on the detector
    (its direction ``[u, v, w]``); the interpolator casts a ray from the
    focal point (the source) to each output point and integrates the
    intensities above ``threshold``. The inverse of the volume pose is the
    transform of both, so rays are traced in the volume's coordinates as by
    :func:`project_intensity`. The reference implementation, and slow.
    """
    import itk

    grid, vol = _volume(image, "image")
    pose = VolumePose() if pose is None else pose
    _rays(grid, geometry, pose)                       # the same input checks

    img = image_from_array(vol.astype(np.float32), grid)
    IT = type(img)
    T = itk.AffineTransform[itk.D, 3].New()
    # world -> volume: p = R^T (x - c - t) + c = R^T (x - c) + c - R^T t
    Rt = pose.rotation.T
    T.SetCenter([float(v) for v in pose.centre_mm])
    T.SetMatrix(itk.matrix_from_array(np.ascontiguousarray(Rt)))
    T.SetTranslation([float(v) for v in -(Rt @ pose.translation_mm)])
    interp = itk.RayCastInterpolateImageFunction[IT, itk.D].New()
    interp.SetTransform(T)
    interp.SetThreshold(float(threshold))
    interp.SetFocalPoint([float(v) for v in geometry.source])
    f = itk.ResampleImageFilter[IT, IT].New()
    f.SetInput(img)
    f.SetDefaultPixelValue(0)
    f.SetInterpolator(interp)
    f.SetTransform(T)
    nu, nv = geometry.detector_pixels
    f.SetSize([int(nu), int(nv), 1])
    f.SetOutputSpacing([float(geometry.pixel_spacing_mm[0]), float(geometry.pixel_spacing_mm[1]), 1.0])
    origin = geometry.pixel_centres()[0, 0]
    f.SetOutputOrigin([float(v) for v in origin])
    D = np.column_stack([geometry.u, geometry.v, geometry.w])
    f.SetOutputDirection(itk.matrix_from_array(np.ascontiguousarray(D)))
    f.Update()
    return itk.array_from_image(f.GetOutput())[0].astype(np.float64)
