"""ITK / SimpleITK adapters: label images in, plain numpy geometry out.

The only module of this layer that touches ``itk`` or ``SimpleITK``; both are
imported inside the functions, so ``import itkbiomech`` stays fast and the
mesh and mechanics layers run without ITK.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import InputError
from .mesh.core import Mesh
from .mesh.from_labels import hex_mesh_from_labels

__all__ = ["label_geometry", "mesh_from_label_image", "ImageGrid", "image_grid", "read_image_array",
           "image_from_array",
           "vector_image_from_array", "vector_array", "to_simpleitk_image", "from_simpleitk_image"]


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


@dataclass(frozen=True)
class ImageGrid:
    """The sampling grid of a 3-D image, in ITK physical space (mm).

    Attributes
    ----------
    size : tuple of int
        Number of voxels (nx, ny, nz), ITK order.
    spacing : ndarray (3,)
        Voxel size in mm.
    origin : ndarray (3,)
        Physical position (mm) of voxel (0, 0, 0).
    direction : ndarray (3, 3)
        Direction matrix; ``x = origin + direction @ (spacing * index)``.
    """

    size: tuple
    spacing: np.ndarray
    origin: np.ndarray
    direction: np.ndarray

    @property
    def shape(self) -> tuple:
        """Array shape (nz, ny, nx), numpy order."""
        return tuple(int(n) for n in self.size[::-1])

    @property
    def index_to_physical(self) -> np.ndarray:
        """The 3x3 matrix ``direction @ diag(spacing)``."""
        return self.direction * self.spacing[None, :]

    def physical_to_index(self, points) -> np.ndarray:
        """Continuous (i, j, k) index of physical points (n, 3) in mm."""
        m = np.linalg.inv(self.index_to_physical)
        return (np.asarray(points, dtype=float) - self.origin) @ m.T

    def index_to_physical_points(self, index) -> np.ndarray:
        """Physical points (mm) of continuous indices (n, 3), (i, j, k) order."""
        return np.asarray(index, dtype=float) @ self.index_to_physical.T + self.origin

    def physical_points(self) -> np.ndarray:
        """Physical position (mm) of every voxel, shape (nz, ny, nx, 3)."""
        nz, ny, nx = self.shape
        k, j, i = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
        idx = np.stack([i, j, k], axis=-1).astype(float)
        return idx @ self.index_to_physical.T + self.origin

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned physical bounding box (mm) of the voxel centres."""
        corners = np.array([[a, b, c] for a in (0, self.size[0] - 1) for b in (0, self.size[1] - 1)
                            for c in (0, self.size[2] - 1)], dtype=float)
        pts = self.index_to_physical_points(corners)
        return pts.min(axis=0), pts.max(axis=0)

    def same_as(self, other: "ImageGrid", *, tol: float = 1e-6) -> bool:
        """Whether two grids sample the same points (to ``tol`` mm / relative)."""
        return (tuple(self.size) == tuple(other.size)
                and np.allclose(self.spacing, other.spacing, rtol=tol, atol=0)
                and np.allclose(self.origin, other.origin, rtol=0, atol=tol * max(1.0, np.abs(self.spacing).max()))
                and np.allclose(self.direction, other.direction, atol=tol))


def image_grid(image) -> ImageGrid:
    """The :class:`ImageGrid` of a 3-D ``itk.Image`` or ``SimpleITK.Image`` (any pixel type)."""
    if isinstance(image, ImageGrid):
        return image
    if _is_simpleitk(image):
        if image.GetDimension() != 3:
            raise InputError(f"expected a 3-D image, got a {image.GetDimension()}-D SimpleITK image")
        return ImageGrid(tuple(int(n) for n in image.GetSize()), np.array(image.GetSpacing(), dtype=float),
                         np.array(image.GetOrigin(), dtype=float),
                         np.array(image.GetDirection(), dtype=float).reshape(3, 3))
    if _is_itk(image):
        import itk

        if image.GetImageDimension() != 3:
            raise InputError(f"expected a 3-D image, got a {image.GetImageDimension()}-D itk image")
        region = image.GetLargestPossibleRegion()
        return ImageGrid(tuple(int(n) for n in region.GetSize()), np.array(image.GetSpacing(), dtype=float),
                         np.array(image.GetOrigin(), dtype=float),
                         np.array(itk.array_from_matrix(image.GetDirection()), dtype=float))
    raise InputError(f"expected an itk.Image or a SimpleITK.Image, got {type(image).__module__}."
                     f"{type(image).__name__}")


def read_image_array(path):
    """Read a 3-D image file (NRRD, NIfTI, MetaImage, ...) as ``(array [z, y, x], ImageGrid)``.

    The pixels keep their stored type (labels stay integers).
    """
    import itk

    p = Path(path)
    if not p.is_file():
        raise InputError(f"image file not found: {p}")
    try:
        image = itk.imread(str(p))
    except Exception as exc:            # ITK raises RuntimeError with its own text
        raise InputError(f"cannot read the image {p}: {exc}") from None
    return np.asarray(itk.array_from_image(image)), image_grid(image)


def _set_geometry(image, grid: ImageGrid):
    # Set one by one: CopyInformation from a scalar image would reset the
    # component count of a vector image.
    import itk

    image.SetSpacing([float(v) for v in grid.spacing])
    image.SetOrigin([float(v) for v in grid.origin])
    image.SetDirection(itk.matrix_from_array(np.ascontiguousarray(grid.direction, dtype=np.float64)))
    return image


def image_from_array(array, grid: ImageGrid):
    """A scalar ``itk.Image`` from a (nz, ny, nx) array, on ``grid``."""
    import itk

    arr = np.ascontiguousarray(array)
    if arr.shape != grid.shape:
        raise InputError(f"array has shape {arr.shape}, expected {grid.shape} (nz, ny, nx) for the grid")
    return _set_geometry(itk.image_from_array(arr), grid)


def vector_image_from_array(array, grid: ImageGrid):
    """An ``itk.Image[itk.Vector[itk.D, 3], 3]`` (a displacement field, float64) from (nz, ny, nx, 3)."""
    import itk

    arr = np.asarray(array)
    if arr.shape != grid.shape + (3,):
        raise InputError(f"vector array has shape {arr.shape}, expected {grid.shape + (3,)}")
    image = itk.Image[itk.Vector[itk.D, 3], 3].New()
    image.SetRegions([int(n) for n in grid.size])
    image.Allocate()
    itk.array_view_from_image(image)[...] = arr
    return _set_geometry(image, grid)


def vector_array(image) -> np.ndarray:
    """The (nz, ny, nx, 3) float64 array of a 3-D vector image (itk or SimpleITK), copied."""
    if _is_simpleitk(image):
        import SimpleITK as sitk

        arr = sitk.GetArrayFromImage(image)
    else:
        import itk

        arr = itk.array_from_image(image)
    if arr.ndim != 4 or arr.shape[-1] != 3:
        raise InputError(f"expected a 3-D image of 3-vectors, got an array of shape {arr.shape}")
    return np.asarray(arr, dtype=np.float64)


def to_simpleitk_image(image):
    """Copy an itk image (scalar or vector) to SimpleITK, geometry included."""
    import itk
    import SimpleITK as sitk

    grid = image_grid(image)
    arr = itk.array_from_image(image)
    out = sitk.GetImageFromArray(arr, isVector=image.GetNumberOfComponentsPerPixel() > 1)
    out.SetSpacing(tuple(float(v) for v in grid.spacing))
    out.SetOrigin(tuple(float(v) for v in grid.origin))
    out.SetDirection(tuple(float(v) for v in grid.direction.ravel()))
    return out


def from_simpleitk_image(image):
    """Copy a SimpleITK image to itk; 3-vector float images become float64 displacement fields."""
    import SimpleITK as sitk

    grid = image_grid(image)
    arr = sitk.GetArrayFromImage(image)
    if image.GetNumberOfComponentsPerPixel() == 3:
        return vector_image_from_array(arr.astype(np.float64), grid)
    if image.GetNumberOfComponentsPerPixel() != 1:
        raise InputError(f"only scalar or 3-vector SimpleITK images convert, got "
                         f"{image.GetNumberOfComponentsPerPixel()} components")
    return image_from_array(arr, grid)
