"""Label image -> hexahedral mesh with tissue fractions per Gauss point.

One trilinear hexahedron per block of ``block x block x block`` voxels, its
corners at the block's outer voxel corners, so the mesh covers exactly the
voxels it keeps. Image geometry (spacing, origin, direction) is ITK's, in mm;
the mesh is in m. The conversion happens here and nowhere else in the mesh
layer. No ITK is imported: the label array and the geometry are plain numpy
values (:mod:`itkbiomech.itk_adapters` reads them from an image).

Tissue fractions follow the thesis' "Voronoi" rule: every voxel of an element
belongs to its nearest Gauss point in reference coordinates, voxels on a
mid-plane (odd ``block``) are shared equally between the Gauss points on either
side, and a Gauss point's fractions are its foreground voxel counts per label
divided by its foreground total.
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError, MeshError
from ..units import MM
from .cells import HEX8
from .core import Mesh
from .smoothing import smooth_surface

__all__ = ["hex_mesh_from_labels", "image_geometry"]

# Local node order of a VTK hexahedron as (x, y, z) offsets of block corners.
_CORNER_OFFSETS = np.array(
    [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0],
     [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], dtype=np.int64)

# Mirrors the reference x axis: node order of a positive element when the
# image direction has a negative determinant.
_FLIP_X = np.array([1, 0, 3, 2, 5, 4, 7, 6])


def image_geometry(spacing, origin=(0.0, 0.0, 0.0), direction=None):
    """Validate ITK image geometry.

    Parameters
    ----------
    spacing : sequence of 3 float
        Voxel size in mm, (x, y, z) order; positive.
    origin : sequence of 3 float
        Physical position (mm) of the centre of voxel index (0, 0, 0).
    direction : array (3, 3), optional
        ITK direction matrix (columns: physical directions of the index axes);
        identity if omitted. Must be non-singular.

    Returns
    -------
    spacing, origin : ndarray (3,)
    direction : ndarray (3, 3)
    """
    try:
        sp = np.asarray(spacing, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"spacing must be three positive numbers (mm), got {spacing!r}") from None
    if sp.shape != (3,) or not np.all(np.isfinite(sp)) or np.any(sp <= 0):
        raise InputError(
            f"spacing must be three positive finite numbers (mm) in (x, y, z) order, got {spacing!r}")
    try:
        org = np.asarray(origin, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"origin must be three numbers (mm), got {origin!r}") from None
    if org.shape != (3,) or not np.all(np.isfinite(org)):
        raise InputError(f"origin must be three finite numbers (mm) in (x, y, z) order, got {origin!r}")
    if direction is None:
        d = np.eye(3)
    else:
        try:
            d = np.asarray(direction, dtype=np.float64)
        except (TypeError, ValueError):
            raise InputError(f"direction must be a 3x3 matrix, got {direction!r}") from None
        if d.shape == (9,):
            d = d.reshape(3, 3)
    if d.shape != (3, 3) or not np.all(np.isfinite(d)):
        raise InputError(f"direction must be a finite 3x3 matrix, got shape {np.shape(d)}")
    det = np.linalg.det(d)
    if not abs(det) > 1e-9 * max(np.abs(d).max(), 1e-300) ** 3:
        raise InputError(f"direction matrix is singular (det = {det:.3g}); expected an invertible 3x3 matrix")
    return sp, org, d


def _check_labels(labels) -> np.ndarray:
    arr = np.asarray(labels)
    if arr.dtype == bool:
        arr = arr.view(np.uint8)
    if not np.issubdtype(arr.dtype, np.integer):
        raise InputError(
            f"labels must be an integer array (a label image), got dtype {arr.dtype}")
    if arr.ndim != 3:
        raise InputError(
            f"labels must be a 3-D array indexed [z, y, x] (as itk.array_from_image returns), "
            f"got shape {arr.shape}")
    if arr.size == 0:
        raise InputError(f"labels is empty (shape {arr.shape})")
    if arr.dtype == np.uint64 and arr.max() > np.iinfo(np.int64).max:
        raise InputError("labels has values above 2**63 - 1; labels must fit in int64")
    return arr


def _foreground_labels(arr: np.ndarray, background: int) -> np.ndarray:
    """Sorted distinct labels other than ``background``."""
    lo, hi = int(arr.min()), int(arr.max())
    if hi - lo < (1 << 22):
        # Narrow types widen first; 64-bit ones cannot overflow as hi - lo is small.
        flat = arr.ravel() if arr.dtype.itemsize == 8 else arr.ravel().astype(np.int64)
        shifted = (flat - flat.dtype.type(lo)).astype(np.intp, copy=False)
        counts = np.bincount(shifted, minlength=hi - lo + 1)
        present = np.flatnonzero(counts) + lo
    else:
        present = np.unique(arr)
    return present[present != background].astype(np.int64)


def _voronoi_weights(k: int) -> np.ndarray:
    """Share of each voxel of a ``k^3`` block at each Gauss point.

    Returns ``W`` of shape (k^3, 8): rows are local voxels flattened [z, y, x]
    (C order), columns Gauss points ``sx + 2 sy + 4 sz`` with ``s = 0`` on the
    low-index side. Voxel centre ``m`` sits at ``xi = -1 + (2m+1)/k``.
    """
    m = np.arange(k)
    side = np.zeros((2, k))
    side[0] = np.where(2 * m + 1 < k, 1.0, np.where(2 * m + 1 == k, 0.5, 0.0))
    side[1] = np.where(2 * m + 1 > k, 1.0, np.where(2 * m + 1 == k, 0.5, 0.0))
    # W[mz, my, mx, sz, sy, sx]
    w = (side.T[:, None, None, :, None, None]
         * side.T[None, :, None, None, :, None]
         * side.T[None, None, :, None, None, :])
    return w.reshape(k ** 3, 8)


def hex_mesh_from_labels(labels, spacing, origin=(0.0, 0.0, 0.0), direction=None, *,
                         block: int = 1, background: int = 0, min_fraction: float = 0.5,
                         smoothing_iterations: int = 0, tissue_labels=None) -> Mesh:
    """Hexahedral mesh of the foreground of a label image.

    Parameters
    ----------
    labels : ndarray of int, shape (nz, ny, nx)
        Label image indexed ``[k, j, i] = [z, y, x]``, as
        ``itk.array_from_image`` returns it.
    spacing : sequence of 3 float
        Voxel size in mm, (x, y, z) order.
    origin : sequence of 3 float
        Physical position (mm) of the centre of voxel (0, 0, 0), (x, y, z).
    direction : array (3, 3), optional
        ITK direction matrix; physical = origin + direction @ (spacing * index).
        Identity if omitted; a negative determinant is allowed.
    block : int
        Edge of the voxel block that becomes one element (voxels).
    background : int
        Label that is not tissue.
    min_fraction : float
        A block becomes an element when at least this fraction of its
        ``block^3`` voxels is foreground (0 < min_fraction <= 1). Blocks
        beyond the image edge count as background.
    smoothing_iterations : int
        Taubin iterations of :func:`~itkbiomech.mesh.smoothing.smooth_surface`
        applied to the outer surface (0: keep the voxel staircase).
    tissue_labels : sequence of int, optional
        The labels (and their order) of ``gauss_fractions``; default the
        sorted foreground labels of the image. Every foreground label of the
        image must be listed.

    Returns
    -------
    Mesh
        Nodes in m, positively oriented hexahedra, ``element_labels`` the
        majority foreground label of each element, ``gauss_fractions`` by the
        Voronoi rule, node sets ``"boundary"`` and ``"label_<L>"`` (nodes of
        the elements whose majority label is L; possibly empty) and surface
        ``"boundary"`` (outward faces).
    """
    arr = _check_labels(labels)
    sp, org, d = image_geometry(spacing, origin, direction)
    if isinstance(block, bool) or not isinstance(block, (int, np.integer)) or block < 1:
        raise InputError(f"block must be a positive integer (voxels per element edge), got {block!r}")
    b = int(block)
    if isinstance(background, bool) or not isinstance(background, (int, np.integer)):
        raise InputError(f"background must be an integer label, got {background!r}")
    background = int(background)
    if not (np.isscalar(min_fraction) and 0.0 < float(min_fraction) <= 1.0):
        raise InputError(f"min_fraction must be in (0, 1], got {min_fraction!r}")
    if isinstance(smoothing_iterations, bool) or not isinstance(smoothing_iterations, (int, np.integer)) \
            or smoothing_iterations < 0:
        raise InputError(f"smoothing_iterations must be a non-negative integer, got {smoothing_iterations!r}")

    present = _foreground_labels(arr, background)
    if present.size == 0:
        raise InputError(
            f"labels: label image has no foreground voxels (all equal to background {background})")
    if tissue_labels is None:
        tissue = present
    else:
        tissue = np.asarray([int(t) for t in np.atleast_1d(tissue_labels)], dtype=np.int64)
        if tissue.size == 0 or len(np.unique(tissue)) != tissue.size:
            raise InputError(f"tissue_labels must be distinct labels, got {list(tissue_labels)}")
        if background in tissue:
            raise InputError(f"tissue_labels must not contain the background label {background}")
        unknown = np.setdiff1d(present, tissue)
        if unknown.size:
            raise InputError(
                f"labels contains label(s) {unknown.tolist()} that are not in "
                f"tissue_labels {tissue.tolist()}")

    # ---- blocks: pad with background to a multiple of the block size
    nz, ny, nx = (-(-s // b) for s in arr.shape)
    pad = [(0, n * b - s) for n, s in zip((nz, ny, nx), arr.shape)]
    if any(p[1] for p in pad):
        arr = np.pad(arr, pad, constant_values=background)
    fg_img = arr != background
    fg_count = fg_img.reshape(nz, b, ny, b, nx, b).sum(axis=(1, 3, 5), dtype=np.int64)
    keep = fg_count >= float(min_fraction) * b ** 3 - 1e-9
    if not keep.any():
        raise MeshError(
            f"no element passes min_fraction={min_fraction}: the fullest {b}x{b}x{b}-voxel block "
            f"of labels is {fg_count.max() / b ** 3:.3g} foreground; lower min_fraction or block")
    kept = np.flatnonzero(keep.ravel())                        # block index ex + nx (ey + ny ez)
    ez, rem = np.divmod(kept, nx * ny)
    ey, ex = np.divmod(rem, nx)
    n_el = kept.size

    # ---- tissue fractions per Gauss point (index-space Gauss order)
    vox = arr.reshape(nz, b, ny, b, nx, b).transpose(0, 2, 4, 1, 3, 5).reshape(nz * ny * nx, b ** 3)
    vox = vox[kept]                                            # (n_el, b^3), local [z, y, x]
    W = _voronoi_weights(b)
    counts = np.empty((n_el, 8, tissue.size))
    for c, t in enumerate(tissue):
        counts[:, :, c] = (vox == t).astype(np.float64) @ W
    del vox
    element_counts = counts.sum(axis=1)                        # each voxel's shares sum to 1
    major = np.argmax(element_counts, axis=1)
    total = counts.sum(axis=2, keepdims=True)
    empty = total[..., 0] == 0
    fractions = np.divide(counts, total, out=np.zeros_like(counts), where=total > 0)
    if empty.any():
        e, g = np.nonzero(empty)
        fractions[e, g, major[e]] = 1.0
    element_labels = tissue[major]

    # ---- connectivity and nodes
    flip = np.linalg.det(d) < 0
    offsets = _CORNER_OFFSETS[_FLIP_X] if flip else _CORNER_OFFSETS
    if flip:
        # The reference xi axis now runs against the index x axis.
        gp = np.arange(8)
        fractions = fractions[:, gp ^ 1, :]
    sx, sy = 1, nx + 1
    sz = (nx + 1) * (ny + 1)
    c0 = ex * sx + ey * sy + ez * sz
    conn = c0[:, None] + offsets @ np.array([sx, sy, sz])      # corner-grid ids
    used = np.zeros((nz + 1) * (ny + 1) * (nx + 1), dtype=bool)
    used[conn.ravel()] = True
    corner_ids = np.flatnonzero(used)
    renumber = np.cumsum(used) - 1
    elements = renumber[conn]
    cz, r = np.divmod(corner_ids, sz)
    cy, cx = np.divmod(r, nx + 1)
    index = np.column_stack([cx, cy, cz]) * float(b) - 0.5      # continuous voxel index (x, y, z)
    nodes = (org + (index * sp) @ d.T) * MM

    # ---- outer surface: faces whose neighbouring block is not an element
    kp = np.pad(keep, 1, constant_values=False)
    face_list = []
    for local in HEX8.faces:
        off = offsets[local]
        axis = int(np.flatnonzero((off == off[0]).all(axis=0))[0])
        step = 1 if off[0, axis] == 1 else -1
        nb = [ez + 1, ey + 1, ex + 1]
        nb[2 - axis] = nb[2 - axis] + step                    # axis 0 = x = last array axis
        outer = ~kp[nb[0], nb[1], nb[2]]
        face_list.append(elements[outer][:, local])
    faces = np.concatenate(face_list, axis=0)

    node_sets = {"boundary": np.unique(faces)}
    for t in tissue:
        node_sets[f"label_{int(t)}"] = np.unique(elements[element_labels == t])
    mesh = Mesh(nodes=nodes, elements=elements, cell="hexahedron",
                element_labels=element_labels, tissue_labels=tuple(int(t) for t in tissue),
                gauss_fractions=fractions, node_sets=node_sets, surfaces={"boundary": faces})
    if smoothing_iterations:
        mesh = smooth_surface(mesh, iterations=int(smoothing_iterations))
    return mesh
