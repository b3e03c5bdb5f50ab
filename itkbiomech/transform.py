"""FE deformations as ITK transforms: dense displacement fields, point maps, files.

An FE solution maps each reference (source) point ``X`` to its deformed
position ``x = phi(X)``. Two dense fields come from it, both sampled on a
user-chosen image grid and both exact FE interpolations (each grid point is
located in its element by inverting the element map, see
:mod:`itkbiomech.mesh.locate`):

``"pullback"`` (the default)
    On a grid in the *deformed* space: ``d(x) = phi^-1(x) - x``. This is what
    ITK resampling needs to warp the source image into the deformed space,
    because ITK maps each output point to an input point:
    ``out(x) = source(x + d(x))``. In elastix terms it maps fixed (deformed)
    points to moving (source) points.
``"pushforward"``
    On a grid in the *reference* space: ``u(X) = phi(X) - X``. Resampling
    with it warps a deformed-space image back onto the source grid; for
    scattered points (landmarks, centroids) use :func:`map_points`, which is
    exact and needs no grid.

Grid points outside the body have no FE displacement; ``outside`` chooses
``"zero"`` (identity there) or ``"nearest"`` (the displacement of the
nearest body voxel, which keeps the map continuous across the skin), and a
body mask always comes back with the field.

Lengths: the mesh is in metres (the mechanics core); fields, points and
images are in ITK physical mm. The conversion happens here.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from .errors import InputError, MeshError
from .itk_adapters import (
    ImageGrid,
    from_simpleitk_image,
    image_from_array,
    image_grid,
    to_simpleitk_image,
    vector_array,
    vector_image_from_array,
)
from .mesh.core import Mesh
from .mesh.locate import PointLocator, rasterize_nodal_field
from .units import MM, length_scale

__all__ = ["FEDisplacementField", "fe_displacement_field", "fe_transform", "map_points",
           "to_simpleitk_transform", "write_transform", "read_transform", "write_displacement_field",
           "read_displacement_field", "displacement_field_transform", "downcast_transform", "mask_path"]

DIRECTIONS = ("pullback", "pushforward")
OUTSIDE_POLICIES = ("zero", "nearest")


@dataclass(frozen=True)
class FEDisplacementField:
    """A dense FE displacement field on an image grid, with its ITK transform.

    Attributes
    ----------
    field : itk.Image[itk.Vector[itk.D, 3], 3]
        Displacement in mm on the grid (float64).
    mask : itk.Image[itk.UC, 3]
        1 where the grid point lies inside the body (in the configuration the
        field is sampled in), 0 outside.
    transform : itk.DisplacementFieldTransform[itk.D, 3]
        The field as an ITK transform: ``T(p) = p + field(p)``.
    direction : str
        ``"pullback"`` or ``"pushforward"`` (see the module docstring).
    outside : str
        The policy used outside the body.
    """

    field: object
    mask: object
    transform: object
    direction: str
    outside: str

    @property
    def grid(self) -> ImageGrid:
        return image_grid(self.field)

    def array(self) -> np.ndarray:
        """The displacement (mm) as a (nz, ny, nx, 3) array (a copy)."""
        return vector_array(self.field)

    def mask_array(self) -> np.ndarray:
        """The body mask as a (nz, ny, nx) bool array."""
        import itk

        return itk.array_from_image(self.mask).astype(bool)

    def to_simpleitk(self):
        """The same field as a ``SimpleITK.DisplacementFieldTransform``."""
        return to_simpleitk_transform(self.transform)


def _positions(deformed, mesh: Mesh) -> np.ndarray:
    # Accept a Solution (duck-typed: ``.positions``) without importing the solver.
    pos = getattr(deformed, "positions", deformed)
    pos = np.asarray(pos, dtype=np.float64)
    if pos.shape != (mesh.n_nodes, 3):
        raise InputError(f"deformed positions must have shape ({mesh.n_nodes}, 3) (one row per mesh "
                         f"node, in the mesh's length unit), got {pos.shape}")
    if not np.all(np.isfinite(pos)):
        raise InputError(f"deformed positions contain {np.count_nonzero(~np.isfinite(pos))} non-finite values")
    return pos


def _configurations(mesh, deformed, unit):
    if not isinstance(mesh, Mesh):
        raise InputError(f"mesh must be an itkbiomech Mesh, got {type(mesh).__name__}")
    x = _positions(deformed, mesh)
    try:
        mesh.check_elements(x, what="deformed mesh")
    except MeshError as exc:
        raise MeshError(f"{exc}; a folded or inverted deformation has no inverse, so no "
                        "pull-back field exists") from None
    to_mm = length_scale(unit) / MM
    return mesh.nodes * to_mm, x * to_mm


def _check_overlap(points_mm, grid: ImageGrid, what: str):
    lo, hi = grid.bounds()
    half = 0.5 * np.abs(grid.index_to_physical).sum(axis=1)
    plo, phi = points_mm.min(axis=0), points_mm.max(axis=0)
    if np.any(phi < lo - half) or np.any(plo > hi + half):
        hint = ""
        for factor, unit in ((1e3, "m"), (1e-3, "mm")):
            if not (np.any(phi * factor < lo) or np.any(plo * factor > hi)):
                hint = f" (scaled by {factor:g} they would overlap: is the mesh unit {unit!r}?)"
                break
        raise InputError(
            f"{what} and the reference image do not overlap: the mesh spans "
            f"{np.round(plo, 2).tolist()} to {np.round(phi, 2).tolist()} mm, the image "
            f"{np.round(lo, 2).tolist()} to {np.round(hi, 2).tolist()} mm{hint}")


def fe_displacement_field(mesh: Mesh, deformed, reference_image, *, direction: str = "pullback",
                          outside: str = "zero", unit: str = "m") -> FEDisplacementField:
    """Dense displacement field of an FE deformation on an image grid.

    Parameters
    ----------
    mesh : Mesh
        The FE mesh; ``mesh.nodes`` is the reference (source) configuration.
    deformed : ndarray (n_nodes, 3) or Solution
        Deformed nodal positions in the mesh's length unit (a
        :class:`~itkbiomech.mechanics.Solution` is accepted).
    reference_image : itk.Image, SimpleITK.Image or ImageGrid
        Defines the output grid (size, spacing, origin, direction); its pixels
        are not used. For ``"pullback"`` this grid lives in the deformed
        space, for ``"pushforward"`` in the reference space.
    direction : {"pullback", "pushforward"}
        See the module docstring.
    outside : {"zero", "nearest"}
        Displacement at grid points outside the body.
    unit : str
        Length unit of the mesh and ``deformed`` ("m", the default, "mm", "cm").

    Returns
    -------
    FEDisplacementField
    """
    if direction not in DIRECTIONS:
        raise InputError(f"direction must be one of {DIRECTIONS}, got {direction!r}")
    if outside not in OUTSIDE_POLICIES:
        raise InputError(f"outside must be one of {OUTSIDE_POLICIES}, got {outside!r}")
    grid = image_grid(reference_image)
    X, x = _configurations(mesh, deformed, unit)
    search, target = (x, X) if direction == "pullback" else (X, x)
    _check_overlap(search, grid, "the deformed mesh" if direction == "pullback" else "the mesh")
    idx = grid.physical_to_index(search)
    disp, owner = rasterize_nodal_field(mesh, idx, target - search, grid.shape)
    inside = owner >= 0
    if not inside.any():
        raise InputError("no grid point of the reference image lies inside the mesh: the image grid is "
                         "coarser than the body or does not cover it")
    if outside == "nearest" and not inside.all():
        nearest = ndimage.distance_transform_edt(~inside, sampling=grid.spacing[::-1],
                                                 return_distances=False, return_indices=True)
        disp = disp[nearest[0], nearest[1], nearest[2]]
    field = vector_image_from_array(disp, grid)
    mask = image_from_array(inside.astype(np.uint8), grid)
    return FEDisplacementField(field, mask, displacement_field_transform(field), direction, outside)


def fe_transform(mesh: Mesh, deformed, reference_image, **kwargs):
    """The ``itk.DisplacementFieldTransform`` of :func:`fe_displacement_field`."""
    return fe_displacement_field(mesh, deformed, reference_image, **kwargs).transform


def displacement_field_transform(field):
    """Wrap a float64 vector image (itk or SimpleITK) as ``itk.DisplacementFieldTransform[itk.D, 3]``."""
    import itk

    if type(field).__module__.split(".")[0] == "SimpleITK":
        field = from_simpleitk_image(field)
    expected = itk.Image[itk.Vector[itk.D, 3], 3]
    if not isinstance(field, expected):
        raise InputError(f"a displacement field must be an itk.Image[itk.Vector[itk.D, 3], 3] (float64 "
                         f"3-vectors), got {type(field).__name__}; float32 fields lose sub-micron accuracy "
                         "and ITK's DisplacementFieldTransform[D, 3] rejects them")
    t = itk.DisplacementFieldTransform[itk.D, 3].New()
    t.SetDisplacementField(field)
    return t


def map_points(mesh: Mesh, deformed, points, *, direction: str = "forward", outside: str = "raise",
               unit: str = "m") -> np.ndarray:
    """Map scattered points exactly through the FE deformation.

    Parameters
    ----------
    mesh : Mesh
    deformed : ndarray (n_nodes, 3) or Solution
        Deformed nodal positions (mesh length unit).
    points : array (n, 3)
        Physical points in mm (landmarks, centroids, surface points).
    direction : {"forward", "inverse"}
        ``"forward"``: reference points to deformed positions, ``phi(X)``;
        ``"inverse"``: deformed points back to the reference, ``phi^-1(x)``.
    outside : {"raise", "nearest", "keep"}
        Points outside the body: raise :class:`InputError` naming them
        (default), move them with the displacement of the nearest node, or
        keep them where they are (zero displacement).
    unit : str
        Length unit of the mesh.

    Returns
    -------
    ndarray (n, 3)
        Mapped points in mm.

    Notes
    -----
    Points move the other way to images. Resampling an image needs the
    pull-back field (``out(x) = in(x + d(x))``), so the transform written
    for images maps target points to source points. To move source
    landmarks to the target with ITK's or ANTs' point mapping
    (``TransformPoint``, ``ants.apply_transforms_to_points``), give them the
    push-forward field (``fe_displacement_field(..., direction="pushforward")``),
    or use this function, which inverts the element map exactly.
    """
    if direction not in ("forward", "inverse"):
        raise InputError(f"direction must be 'forward' or 'inverse', got {direction!r}")
    if outside not in ("raise", "nearest", "keep"):
        raise InputError(f"outside must be 'raise', 'nearest' or 'keep', got {outside!r}")
    pts = np.asarray(points, dtype=np.float64)
    single = pts.ndim == 1
    pts = np.atleast_2d(pts)
    if pts.shape[1] != 3:
        raise InputError(f"points must have shape (n, 3) in mm, got {np.shape(points)}")
    X, x = _configurations(mesh, deformed, unit)
    search, target = (X, x) if direction == "forward" else (x, X)
    locator = PointLocator(mesh, search)
    elem, xi = locator.locate(pts)
    out = pts + locator.interpolate(target - search, elem, xi)
    missing = np.flatnonzero(elem < 0)
    if missing.size:
        if outside == "raise":
            raise InputError(
                f"{missing.size} of {len(pts)} points lie outside the "
                f"{'reference' if direction == 'forward' else 'deformed'} body, e.g. indices "
                f"{missing[:10].tolist()} at {np.round(pts[missing[:3]], 3).tolist()} mm; pass "
                "outside='nearest' or 'keep' to map them anyway")
        if outside == "nearest":
            _, node = cKDTree(search).query(pts[missing])
            out[missing] = pts[missing] + (target - search)[node]
    return out[0] if single else out


def to_simpleitk_transform(transform):
    """Convert an ``itk.DisplacementFieldTransform`` (float64) to a SimpleITK one."""
    import itk
    import SimpleITK as sitk

    name = transform.GetNameOfClass()
    if name != "DisplacementFieldTransform":
        raise InputError(f"only displacement-field transforms convert to SimpleITK here, got {name}; "
                         "write the transform to a .h5 file and read it with SimpleITK.ReadTransform")
    t = itk.DisplacementFieldTransform[itk.D, 3].cast(transform)
    image = to_simpleitk_image(t.GetDisplacementField())
    # The SimpleITK constructor takes the image over (and empties it).
    return sitk.DisplacementFieldTransform(sitk.Cast(image, sitk.sitkVectorFloat64))


_TRANSFORM_SUFFIXES = (".h5", ".hdf5", ".tfm", ".txt", ".mat", ".xfm")
_FIELD_SUFFIXES = (".nii", ".nii.gz", ".nrrd", ".nhdr", ".mha", ".mhd")


def _suffix(path: Path) -> str:
    name = path.name.lower()
    return ".nii.gz" if name.endswith(".nii.gz") else path.suffix.lower()


def write_transform(transform, path) -> Path:
    """Write an ITK transform (any kind, composite included) to ``.h5`` or ``.tfm``.

    The file is ITK's own format, read by ITK, SimpleITK (``ReadTransform``),
    3D Slicer and ANTs. Displacement fields belong in ``.h5``: a ``.tfm``
    stores every vector as text.
    """
    import itk

    path = Path(path)
    if _suffix(path) not in _TRANSFORM_SUFFIXES:
        raise InputError(f"{path}: transform files end in one of {_TRANSFORM_SUFFIXES}; for a "
                         "displacement-field image use write_displacement_field")
    if isinstance(transform, FEDisplacementField):
        transform = transform.transform
    path.parent.mkdir(parents=True, exist_ok=True)
    itk.transformwrite([transform], str(path))
    return path


def read_transform(path):
    """Read an ITK transform file; a file of several transforms comes back as one CompositeTransform."""
    import itk

    path = Path(path)
    if not path.is_file():
        raise InputError(f"transform file {path} does not exist")
    transforms = itk.transformread(str(path))
    if len(transforms) == 1:
        return downcast_transform(transforms[0])
    comp = itk.CompositeTransform[itk.D, 3].New()
    for t in transforms:
        comp.AddTransform(t)
    return comp


def downcast_transform(transform):
    """The concrete ``[itk.D, 3]`` class of a transform returned as a base class (file reads, elastix)."""
    import itk

    name = transform.GetNameOfClass()
    cls = getattr(itk, name, None)
    if cls is not None:
        try:
            return cls[itk.D, 3].cast(transform)
        except Exception:  # not templated over (D, 3): keep the base class
            pass
    return transform


def mask_path(path) -> Path:
    """Where :func:`write_displacement_field` puts the body mask of a field file: ``NAME_mask.EXT`` beside it."""
    path = Path(path)
    suffix = _suffix(path)
    return path.with_name(path.name[:-len(suffix)] + "_mask" + suffix)


def write_displacement_field(field, path, *, write_mask: bool = True) -> Path:
    """Write a displacement field as an image (``.nii.gz``, ``.nrrd``, ``.mha``).

    Parameters
    ----------
    field : FEDisplacementField, itk.DisplacementFieldTransform or vector image
    path : str or Path
    write_mask : bool
        For an :class:`FEDisplacementField`, also write its body mask
        (uint8, 1 inside the deformed body) as :func:`mask_path` beside the
        field. A tool that reads only the field (ANTs, 3D Slicer) warps the
        voxels outside the body with whatever source tissue lies there;
        :func:`~itkbiomech.warp.warp_image` keeps them at background, and the
        mask lets other tools do the same.

    Returns
    -------
    Path
        The field file.

    Notes
    -----
    The vectors are written as float64 in ITK physical (LPS) mm, the
    convention of ITK, SimpleITK, ANTs and 3D Slicer's grid transforms. ITK
    Python wraps file I/O for ``VectorImage`` only, so the field is copied to
    one on the way out. NIfTI fields carry intent code 1007 (a vector per
    voxel), as ITK and ANTs read them; 3D Slicer logs that it expects 1006
    and reads the field all the same. For Slicer, ``.nrrd`` or an ``.h5``
    transform (:func:`write_transform`) avoids the message.
    """
    import itk

    path = Path(path)
    if _suffix(path) not in _FIELD_SUFFIXES:
        raise InputError(f"{path}: displacement-field images end in one of {_FIELD_SUFFIXES}")
    mask = None
    if isinstance(field, FEDisplacementField):
        field, mask = field.field, field.mask
    elif hasattr(field, "GetDisplacementField"):
        field = itk.DisplacementFieldTransform[itk.D, 3].cast(field).GetDisplacementField()
    grid = image_grid(field)
    out = itk.GetImageFromArray(vector_array(field), is_vector=True)
    out.SetSpacing([float(v) for v in grid.spacing])
    out.SetOrigin([float(v) for v in grid.origin])
    out.SetDirection(itk.matrix_from_array(np.ascontiguousarray(grid.direction)))
    path.parent.mkdir(parents=True, exist_ok=True)
    compress = _suffix(path) in (".nii.gz", ".nrrd", ".mha")
    itk.imwrite(out, str(path), compression=compress)
    if mask is not None and write_mask:
        itk.imwrite(mask, str(mask_path(path)), compression=compress)
    return path


def read_displacement_field(path):
    """Read a displacement-field image; returns ``(field, transform)`` (float64)."""
    import itk

    path = Path(path)
    if not path.is_file():
        raise InputError(f"displacement-field file {path} does not exist")
    reader = itk.ImageFileReader[itk.VectorImage[itk.D, 3]].New(FileName=str(path))
    reader.Update()
    image = reader.GetOutput()
    if image.GetNumberOfComponentsPerPixel() != 3:
        raise InputError(f"{path}: a displacement field needs 3 components per voxel, found "
                         f"{image.GetNumberOfComponentsPerPixel()}")
    field = vector_image_from_array(itk.array_from_image(image).astype(np.float64), image_grid(image))
    return field, displacement_field_transform(field)
