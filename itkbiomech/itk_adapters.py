"""ITK / SimpleITK adapters: label images in, plain numpy geometry out.

The only module of this layer that touches ``itk`` or ``SimpleITK``; both are
imported inside the functions, so ``import itkbiomech`` stays fast and the
mesh and mechanics layers run without ITK.
"""

from __future__ import annotations

import numpy as np

from .errors import InputError
from .mesh.core import Mesh
from .mesh.from_labels import hex_mesh_from_labels

__all__ = ["label_geometry", "mesh_from_label_image"]


def _is_simpleitk(image) -> bool:
    return type(image).__module__.split(".")[0] == "SimpleITK"


def _is_itk(image) -> bool:
    return type(image).__module__.split(".")[0] == "itk" and hasattr(image, "GetLargestPossibleRegion")


def label_geometry(image):
    """Array and physical geometry of a 3-D label image.

    Parameters
    ----------
    image : itk.Image or SimpleITK.Image
        Scalar 3-D image of an integer pixel type.

    Returns
    -------
    labels : ndarray, shape (nz, ny, nx)
        A read-only view of the pixels, indexed [z, y, x].
    spacing : ndarray (3,)
        Voxel size in mm, (x, y, z).
    origin : ndarray (3,)
        Physical position (mm) of voxel (0, 0, 0).
    direction : ndarray (3, 3)
        ITK direction matrix.
    """
    if _is_simpleitk(image):
        import SimpleITK as sitk

        if image.GetDimension() != 3 or image.GetNumberOfComponentsPerPixel() != 1:
            raise InputError(
                f"image must be a scalar 3-D label image, got a {image.GetDimension()}-D image "
                f"with {image.GetNumberOfComponentsPerPixel()} components per pixel")
        arr = sitk.GetArrayViewFromImage(image)
        spacing = np.array(image.GetSpacing(), dtype=float)
        origin = np.array(image.GetOrigin(), dtype=float)
        direction = np.array(image.GetDirection(), dtype=float).reshape(3, 3)
    elif _is_itk(image):
        import itk

        dim = image.GetImageDimension()
        ncomp = image.GetNumberOfComponentsPerPixel()
        if dim != 3 or ncomp != 1:
            raise InputError(
                f"image must be a scalar 3-D label image, got a {dim}-D image "
                f"with {ncomp} components per pixel")
        arr = itk.array_view_from_image(image)
        spacing = np.array(image.GetSpacing(), dtype=float)
        origin = np.array(image.GetOrigin(), dtype=float)
        direction = np.array(itk.array_from_matrix(image.GetDirection()), dtype=float)
    else:
        raise InputError(
            f"image must be an itk.Image or a SimpleITK.Image, got {type(image).__module__}."
            f"{type(image).__name__}; for a numpy array use hex_mesh_from_labels")
    if not np.issubdtype(arr.dtype, np.integer):
        raise InputError(f"image must have an integer pixel type (a label image), got {arr.dtype}")
    return arr, spacing, origin, direction


def mesh_from_label_image(image, *, block: int = 1, background: int = 0, min_fraction: float = 0.5,
                          smoothing_iterations: int = 0, tissue_labels=None) -> Mesh:
    """Hexahedral mesh (m) of the foreground of an ITK or SimpleITK label image.

    Reads the pixels, spacing, origin and direction of ``image`` and calls
    :func:`~itkbiomech.mesh.from_labels.hex_mesh_from_labels`; see there for
    the parameters and the result.
    """
    arr, spacing, origin, direction = label_geometry(image)
    return hex_mesh_from_labels(arr, spacing, origin, direction, block=block, background=background,
                                min_fraction=min_fraction, smoothing_iterations=smoothing_iterations,
                                tissue_labels=tissue_labels)
