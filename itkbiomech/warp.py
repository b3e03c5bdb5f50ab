"""Warping images, label images and masks with any ITK transform; Jacobian maps.

All functions follow ITK's resampling convention: the transform maps each
point of the output grid to the point of the input image that is sampled
there (for an FE deformation that is the pull-back field, see
:mod:`itkbiomech.transform`). The output grid is ``reference_image``'s
(size, spacing, origin and direction), or the input's own grid.
"""

from __future__ import annotations

import numpy as np

from .errors import InputError
from .itk_adapters import ImageGrid, image_from_array, image_grid, vector_array
from .transform import displacement_field_transform

__all__ = ["warp_image", "warp_labels", "warp_mask", "jacobian_determinant", "transform_to_field"]

INTERPOLATORS = ("linear", "bspline", "nearest")


def _as_transform(transform):
    # FEDisplacementField and elastix results carry their transform.
    return getattr(transform, "transform", transform)


def _interpolator(name: str, image):
    import itk

    if name == "linear":
        return itk.LinearInterpolateImageFunction.New(image)
    if name == "nearest":
        return itk.NearestNeighborInterpolateImageFunction.New(image)
    if name == "bspline":
        return itk.BSplineInterpolateImageFunction.New(image)
    raise InputError(f"interpolator must be one of {INTERPOLATORS}, got {name!r}")


def _resample(image, transform, reference, interpolator, default_value):
    import itk

    grid = image_grid(reference if reference is not None else image)
    return itk.resample_image_filter(
        image, transform=_as_transform(transform), interpolator=_interpolator(interpolator, image),
        size=[int(n) for n in grid.size], output_spacing=[float(v) for v in grid.spacing],
        output_origin=[float(v) for v in grid.origin],
        output_direction=itk.matrix_from_array(np.ascontiguousarray(grid.direction)),
        default_pixel_value=default_value)


def warp_image(image, transform, *, reference_image=None, interpolator: str = "linear",
               default_value: float = 0.0, mask=None):
    """Resample an intensity image through ``transform``.

    Parameters
    ----------
    image : itk.Image
        Scalar 3-D image (any wrapped pixel type; integer images are rounded).
    transform : itk.Transform or an object with ``.transform``
        Maps output points to input points (mm).
    reference_image : itk.Image or ImageGrid, optional
        Output grid; default the input's grid.
    interpolator : {"linear", "bspline", "nearest"}
        "bspline" is cubic.
    default_value : float
        Value outside the input image.
    mask : itk.Image, optional
        On the output grid: voxels where it is 0 get ``default_value``. Pass
        an FE field's body ``mask`` so that nothing outside the deformed body
        is sampled (with the "zero" outside policy those voxels would show
        the source image in place, a ghost of the undeformed body).

    Returns
    -------
    itk.Image
        Same pixel type as ``image``.
    """
    _check_image(image, "image")
    if mask is not None:
        out = warp_image(image, transform, reference_image=reference_image, interpolator=interpolator,
                         default_value=default_value)
        return _apply_mask(out, mask, default_value)
    if interpolator == "bspline":
        import itk

        # Cubic B-spline overshoots; interpolate in float so integer images
        # are not wrapped around.
        floating = np.issubdtype(itk.array_view_from_image(image).dtype, np.floating)
        src = image if floating else itk.cast_image_filter(
            image, ttype=(type(image), itk.Image[itk.F, 3]))
        out = _resample(src, transform, reference_image, interpolator, default_value)
        return out if src is image else _cast_like(out, image)
    return _resample(image, transform, reference_image, interpolator, default_value)


def _apply_mask(image, mask, value):
    import itk

    grid = image_grid(image)
    if not image_grid(mask).same_as(grid):
        raise InputError("mask must lie on the output grid (same size, spacing, origin and direction)")
    arr = itk.array_from_image(image)
    m = itk.array_view_from_image(mask) != 0
    arr[~m] = value
    return image_from_array(arr, grid)


def _cast_like(image, like):
    import itk

    arr = itk.array_from_image(image)
    dtype = itk.array_view_from_image(like).dtype
    if np.issubdtype(dtype, np.integer):
        info = np.iinfo(dtype)
        arr = np.clip(np.rint(arr), info.min, info.max)
    return image_from_array(arr.astype(dtype), image_grid(image))


def _check_image(image, name):
    import itk

    if type(image).__module__.split(".")[0] != "itk" or not hasattr(image, "GetLargestPossibleRegion"):
        raise InputError(f"{name} must be an itk.Image, got {type(image).__module__}.{type(image).__name__}")
    if image.GetImageDimension() != 3 or image.GetNumberOfComponentsPerPixel() != 1:
        raise InputError(f"{name} must be a scalar 3-D image, got {image.GetImageDimension()}-D with "
                         f"{image.GetNumberOfComponentsPerPixel()} components")
    return itk


def warp_labels(labels, transform, *, reference_image=None, method: str = "nearest", background: int = 0,
                mask=None):
    """Resample a label image so that its labels survive.

    Parameters
    ----------
    labels : itk.Image
        Integer label image.
    transform : itk.Transform
    reference_image : optional
        Output grid.
    method : {"nearest", "vote"}
        ``"nearest"``: nearest-neighbour lookup. ``"vote"``: each label's
        indicator is resampled linearly and every voxel takes the label with
        the largest value, which gives smooth boundaries without inventing
        intermediate labels.
    background : int
        Label written outside the input image (and outside ``mask``).
    mask : itk.Image, optional
        As in :func:`warp_image`.

    Returns
    -------
    itk.Image
        Same pixel type; only labels present in ``labels`` appear.
    """
    import itk

    _check_image(labels, "labels")
    arr = itk.array_view_from_image(labels)
    if not np.issubdtype(arr.dtype, np.integer):
        raise InputError(f"labels must have an integer pixel type, got {arr.dtype}")
    if mask is not None:
        out = warp_labels(labels, transform, reference_image=reference_image, method=method, background=background)
        return _apply_mask(out, mask, background)
    if method == "nearest":
        return _resample(labels, transform, reference_image, "nearest", background)
    if method != "vote":
        raise InputError(f"method must be 'nearest' or 'vote', got {method!r}")
    present = np.unique(arr)
    grid = image_grid(reference_image if reference_image is not None else labels)
    best = np.full(grid.shape, -1.0, dtype=np.float32)
    out = np.full(grid.shape, background, dtype=arr.dtype)
    src_grid = image_grid(labels)
    for value in present:
        ind = image_from_array((arr == value).astype(np.float32), src_grid)
        default = 1.0 if value == background else 0.0
        w = itk.array_from_image(_resample(ind, transform, reference_image, "linear", default))
        take = w > best
        out[take] = value
        best[take] = w[take]
    if background not in present:
        # Outside the input image: background wins over any label's zero weight.
        out[best <= 0.0] = background
    return image_from_array(out, grid)


def warp_mask(mask, transform, *, reference_image=None, body=None):
    """Resample a binary mask (linear interpolation, threshold 0.5); returns uint8 0/1.

    ``body`` (optional, on the output grid) zeroes the result outside it, as
    ``mask`` does in :func:`warp_image`.
    """
    import itk

    _check_image(mask, "mask")
    if body is not None:
        return _apply_mask(warp_mask(mask, transform, reference_image=reference_image), body, 0)
    arr = itk.array_view_from_image(mask)
    ind = image_from_array((arr != 0).astype(np.float32), image_grid(mask))
    w = itk.array_from_image(_resample(ind, transform, reference_image, "linear", 0.0))
    grid = image_grid(reference_image if reference_image is not None else mask)
    return image_from_array((w >= 0.5).astype(np.uint8), grid)


def transform_to_field(transform, reference_image) -> np.ndarray:
    """Displacement (mm) ``T(p) - p`` of any ITK transform at every voxel, (nz, ny, nx, 3).

    A displacement-field transform sampled on the same grid is read directly
    (float64); other transforms go through ITK's
    ``TransformToDisplacementFieldFilter``, which ITK Python wraps with a
    float32 output (about 1e-6 mm for displacements of tens of mm).
    """
    import itk

    transform = _as_transform(transform)
    grid = image_grid(reference_image)
    if transform.GetNameOfClass() == "DisplacementFieldTransform":
        t = itk.DisplacementFieldTransform[itk.D, 3].cast(transform)
        field = t.GetDisplacementField()
        if image_grid(field).same_as(grid):
            return vector_array(field)
    f = itk.TransformToDisplacementFieldFilter[itk.Image[itk.Vector[itk.F, 3], 3], itk.D].New()
    f.SetTransform(transform)
    f.SetUseReferenceImage(False)
    f.SetSize([int(n) for n in grid.size])
    f.SetOutputSpacing([float(v) for v in grid.spacing])
    f.SetOutputOrigin([float(v) for v in grid.origin])
    f.SetOutputDirection(itk.matrix_from_array(np.ascontiguousarray(grid.direction)))
    f.Update()
    return vector_array(f.GetOutput())


def jacobian_determinant(transform, reference_image=None):
    """Jacobian determinant ``det(dT/dp)`` of a transform on an image grid.

    Parameters
    ----------
    transform : itk.Transform, FEDisplacementField or displacement-field image
    reference_image : itk.Image or ImageGrid, optional
        The grid; default the displacement field's own grid.

    Returns
    -------
    itk.Image[itk.D, 3]
        ``det(I + grad d)`` with physical-space derivatives (central
        differences, one-sided at the border; the image direction is
        honoured). For a resampling transform (output point -> input point)
        a value above 1 means one output voxel samples a larger input volume
        (the input content is shrunk in the output), below 1 the reverse, 1
        volume preserved. An FE pull-back of an incompressible deformation
        gives 1 up to the discretisation (and is the reciprocal of the FE
        ``J`` in general); an unconstrained FFD shows where it creates or
        destroys volume.
    """
    import itk

    if hasattr(transform, "field") and hasattr(transform, "mask"):  # FEDisplacementField
        disp_image = transform.field
        transform = transform.transform
    elif isinstance(transform, itk.Image[itk.Vector[itk.D, 3], 3]):
        disp_image = transform
        transform = None
    else:
        disp_image = None
        transform = _as_transform(transform)
    if reference_image is None:
        if disp_image is None:
            if transform.GetNameOfClass() != "DisplacementFieldTransform":
                raise InputError("reference_image is needed for a transform that has no grid of its own")
            disp_image = itk.DisplacementFieldTransform[itk.D, 3].cast(transform).GetDisplacementField()
        grid = image_grid(disp_image)
    else:
        grid = image_grid(reference_image)
    if disp_image is not None and image_grid(disp_image).same_as(grid):
        d = vector_array(disp_image)
    else:
        if transform is None:
            transform = displacement_field_transform(disp_image)
        d = transform_to_field(transform, grid)
    return image_from_array(jacobian_determinant_array(d, grid), grid)


def jacobian_determinant_array(displacement: np.ndarray, grid: ImageGrid) -> np.ndarray:
    """``det(I + grad d)`` of a (nz, ny, nx, 3) displacement array (mm) on ``grid``."""
    d = np.asarray(displacement, dtype=np.float64)
    if d.shape != grid.shape + (3,):
        raise InputError(f"displacement has shape {d.shape}, expected {grid.shape + (3,)}")
    if min(grid.shape) < 2:
        raise InputError(f"a Jacobian needs at least 2 voxels along each axis, got grid {grid.shape}")
    # Derivatives along index axes i, j, k (array axes 2, 1, 0).
    dd_didx = np.stack([np.gradient(d, axis=ax) for ax in (2, 1, 0)], axis=-1)   # [..., comp, idx]
    # d/dx = d/dindex @ inv(direction @ diag(spacing)).
    minv = np.linalg.inv(grid.index_to_physical)
    grad = dd_didx @ minv
    grad[..., 0, 0] += 1.0
    grad[..., 1, 1] += 1.0
    grad[..., 2, 2] += 1.0
    return np.linalg.det(grad)
