"""A measured mammogram with the mesh of its compressed breast: reading and checking the case.

A :class:`MammogramCase` holds what the X-ray chain needs on measured data:

* the mammogram (rows x columns, its pixel spacing in mm, 0 outside the
  breast where the image is masked), with the measured compressed-thickness
  and glandular-fraction maps when the system gives them;
* a tetrahedral mesh of the compressed breast (mm) with a glandular fraction
  per node;
* key points paired between the image and the mesh.

Image coordinates are ``(row, column, height)`` in mm: the pixel of
0-based index ``(i, j)`` is centred at ``(i * dr, j * dc)`` and the height
is measured from the breast support (the detector side) towards the source.

:func:`read_digibreast` reads the DigiBreast data set
(``../shared/data/digibreast``): a Philips MicroDose SI craniocaudal
mammogram at 1 mm pixels and the authors' mesh. Its ``Registration`` key
points are MATLAB image coordinates (1-based row and column, height 0 or
30 mm); the reader converts them to the 0-based convention above.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError

__all__ = ["MammogramCase", "read_digibreast", "DIGIBREAST_PIXEL_MM", "GLANDULARITY_VARIANTS"]

#: The DigiBreast source images' pixel pitch (mm), as its authors document it ("1x1 mm pixels").
DIGIBREAST_PIXEL_MM = 1.0
#: The nodal glandular-fraction fields of DigiBreast's forward mesh; "truth" is the measured one.
GLANDULARITY_VARIANTS = ("truth", "empirical", "dualgaussian", "thresholdp2", "threshold2")


def _image(a, name, shape=None, *, nonneg=True):
    v = np.asarray(a, dtype=float)
    if v.ndim != 2 or min(v.shape) < 8:
        raise InputError(f"{name} must be a 2-D image of at least 8 x 8 pixels, got shape {v.shape}")
    if shape is not None and v.shape != shape:
        raise InputError(f"{name} has shape {v.shape}, the mammogram {shape}: the maps must share its pixels")
    if not np.all(np.isfinite(v)):
        raise InputError(f"{name} holds non-finite values")
    if nonneg and v.min() < 0:
        raise InputError(f"{name} holds negative values (min {v.min():g})")
    return v


@dataclass(frozen=True)
class MammogramCase:
    """A measured mammogram and the tetrahedral mesh of its compressed breast.

    Parameters
    ----------
    mammogram : ndarray (rows, cols)
        The measured image (any grey scale, dense tissue bright), 0 outside the breast.
    pixel_spacing_mm : (float, float)
        Row and column pitch (mm). Required: an image whose spacing is unknown has no scale.
    nodes_mm : ndarray (n, 3)
        Mesh nodes in the mesh's frame (mm).
    tets : ndarray (m, 4)
        Linear tetrahedra, 0-based.
    glandularity : ndarray (n,)
        Glandular volume fraction per node, in [0, 1].
    keypoints_image_mm, keypoints_mesh_mm : ndarray (k, 3)
        Paired key points: image ``(row, column, height)`` mm and mesh frame mm (k >= 3).
    thickness_mm, glandularity_map : ndarray (rows, cols), optional
        Measured compressed thickness (mm) and glandular fraction per pixel.
    name : str
    """

    mammogram: np.ndarray
    pixel_spacing_mm: tuple
    nodes_mm: np.ndarray
    tets: np.ndarray
    glandularity: np.ndarray
    keypoints_image_mm: np.ndarray
    keypoints_mesh_mm: np.ndarray
    thickness_mm: np.ndarray | None = None
    glandularity_map: np.ndarray | None = None
    name: str = "mammogram"
    source: dict = field(default_factory=dict)

    def __post_init__(self):
        m = _image(self.mammogram, "mammogram")
        if not np.any(m > 0):
            raise InputError("mammogram is empty: no pixel above 0 (the breast is where the image is > 0)")
        if self.pixel_spacing_mm is None:
            raise InputError("pixel_spacing_mm is unknown: a mammogram needs its pixel spacing (mm) to be "
                             "compared with a mesh in mm")
        sp = np.broadcast_to(np.asarray(self.pixel_spacing_mm, dtype=float), 2)
        if not np.all(np.isfinite(sp) & (sp > 0)):
            raise InputError(f"pixel_spacing_mm must be two positive lengths (mm), got {self.pixel_spacing_mm!r}")
        X = np.asarray(self.nodes_mm, dtype=float)
        if X.ndim != 2 or X.shape[1] != 3 or len(X) < 4 or not np.all(np.isfinite(X)):
            raise InputError(f"nodes_mm must be a finite (n, 3) array of mesh nodes (mm), got shape {X.shape}")
        T = np.asarray(self.tets)
        if T.ndim != 2 or T.shape[1] != 4 or not np.issubdtype(T.dtype, np.integer) or len(T) == 0:
            raise InputError(f"tets must be an (m, 4) integer array of linear tetrahedra, got shape {T.shape}")
        if T.min() < 0 or T.max() >= len(X):
            raise InputError(f"tets refer to nodes outside [0, {len(X)}): range [{T.min()}, {T.max()}]")
        if self.glandularity is None:
            raise InputError("the mesh has no glandularity: a pseudo X-ray of breast tissue needs the "
                             "glandular fraction per node")
        g = np.asarray(self.glandularity, dtype=float).reshape(-1)
        if g.shape != (len(X),):
            raise InputError(f"glandularity has {g.size} values, the mesh {len(X)} nodes: one per node expected")
        if not np.all(np.isfinite(g)) or g.min() < -1e-9 or g.max() > 1 + 1e-9:
            raise InputError(f"glandularity must be a fraction in [0, 1], got range [{np.nanmin(g):g}, "
                             f"{np.nanmax(g):g}]")
        ki = np.asarray(self.keypoints_image_mm, dtype=float)
        km = np.asarray(self.keypoints_mesh_mm, dtype=float)
        if ki.ndim != 2 or ki.shape[1] != 3 or km.ndim != 2 or km.shape[1] != 3:
            raise InputError(f"key points must be (k, 3) arrays, got {ki.shape} (image) and {km.shape} (mesh)")
        if len(ki) != len(km):
            raise InputError(f"key points do not match in number: {len(ki)} in the image, {len(km)} on the mesh")
        if len(ki) < 3:
            raise InputError(f"a rigid placement needs at least 3 paired key points, got {len(ki)}")
        if not (np.all(np.isfinite(ki)) and np.all(np.isfinite(km))):
            raise InputError("key points hold non-finite coordinates")
        if np.linalg.matrix_rank(km - km.mean(0), tol=1e-6) < 2:
            raise InputError("the mesh key points are collinear: they do not fix a rigid placement")
        object.__setattr__(self, "mammogram", m)
        object.__setattr__(self, "pixel_spacing_mm", (float(sp[0]), float(sp[1])))
        object.__setattr__(self, "nodes_mm", X)
        object.__setattr__(self, "tets", T.astype(np.int64))
        object.__setattr__(self, "glandularity", np.clip(g, 0.0, 1.0))
        object.__setattr__(self, "keypoints_image_mm", ki)
        object.__setattr__(self, "keypoints_mesh_mm", km)
        if self.thickness_mm is not None:
            object.__setattr__(self, "thickness_mm", _image(self.thickness_mm, "thickness_mm", m.shape))
        if self.glandularity_map is not None:
            object.__setattr__(self, "glandularity_map", _image(self.glandularity_map, "glandularity_map", m.shape))

    @property
    def shape(self) -> tuple:
        return self.mammogram.shape

    @property
    def mask(self) -> np.ndarray:
        """The breast in the measured image (pixels > 0)."""
        return self.mammogram > 0

    def mesh(self):
        """The breast mesh as a :class:`~itkbiomech.mesh.Mesh` of linear tetrahedra (nodes in m, the core's unit)."""
        from ..mesh import Mesh

        return Mesh(self.nodes_mm * 1e-3, self.tets, "tetra")

    def mammogram_image(self):
        """The mammogram as an ``itk.Image[F, 2]`` with its spacing (x = columns, y = rows; mm)."""
        import itk

        image = itk.image_from_array(np.ascontiguousarray(self.mammogram, dtype=np.float32))
        image.SetSpacing((self.pixel_spacing_mm[1], self.pixel_spacing_mm[0]))
        return image


def _field(obj, name, where):
    if not hasattr(obj, name):
        raise InputError(f"{where} has no field {name!r}")
    return getattr(obj, name)


def read_digibreast(folder, *, glandularity: str = "truth", mesh: str = "ForwardMesh",
                    pixel_spacing_mm: float = DIGIBREAST_PIXEL_MM) -> MammogramCase:
    """Read the DigiBreast data set: the measured CC mammogram, its maps, key points and the mesh.

    Parameters
    ----------
    folder : path
        The folder with ``DigiBreast.mat`` and ``DigiBreast_source.mat``.
    glandularity : str
        Which nodal glandular fraction of the forward mesh (``GLANDULARITY_VARIANTS``; "truth" is the
        measured one).
    mesh : {"ForwardMesh", "ReconMesh"}
        The fine forward mesh or the coarser one (which has no glandularity: it is interpolated
        from the forward mesh's nodes, nearest node).
    pixel_spacing_mm : float
        Pitch of the source images (the authors document 1 mm).
    """
    from scipy.io import loadmat

    folder = Path(folder)
    files = {k: folder / f for k, f in (("main", "DigiBreast.mat"), ("source", "DigiBreast_source.mat"))}
    for f in files.values():
        if not f.is_file():
            raise InputError(f"DigiBreast file {f} is missing (expected DigiBreast.mat and DigiBreast_source.mat "
                             f"in {folder})")
    src = loadmat(files["source"])
    for k in ("Mammogram", "ThicknessMap", "Glandularity", "Registration"):
        if k not in src:
            raise InputError(f"{files['source']} has no variable {k!r}")
    main = loadmat(files["main"], squeeze_me=True, struct_as_record=False)
    if mesh not in ("ForwardMesh", "ReconMesh"):
        raise InputError(f"mesh must be 'ForwardMesh' or 'ReconMesh', got {mesh!r}")
    fm = main.get("ForwardMesh")
    if fm is None:
        raise InputError(f"{files['main']} has no variable 'ForwardMesh'")
    gl = _field(fm, "glandularity", "ForwardMesh")
    if glandularity not in GLANDULARITY_VARIANTS:
        raise InputError(f"glandularity must be one of {GLANDULARITY_VARIANTS}, got {glandularity!r}")
    g = np.asarray(_field(gl, glandularity, "ForwardMesh.glandularity"), dtype=float)
    nodes = np.asarray(_field(fm, "node", "ForwardMesh"), dtype=float)
    elem = np.asarray(_field(fm, "elem", "ForwardMesh"))
    if mesh == "ReconMesh":
        rm = main.get("ReconMesh")
        if rm is None:
            raise InputError(f"{files['main']} has no variable 'ReconMesh'")
        from scipy.spatial import cKDTree

        rn = np.asarray(_field(rm, "node", "ReconMesh"), dtype=float)
        g = g[cKDTree(nodes).query(rn)[1]]
        nodes, elem = rn, np.asarray(_field(rm, "elem", "ReconMesh"))
    elem = np.asarray(elem[:, :4], dtype=np.int64) - 1          # MATLAB is 1-based
    reg = np.asarray(src["Registration"], dtype=float)
    if reg.ndim != 2 or reg.shape[1] != 3 or reg.shape[0] % 2:
        raise InputError(f"Registration must be (2k, 3): image and mesh key points alternating, got {reg.shape}")
    mammo = np.asarray(src["Mammogram"], dtype=float)
    maps = {}
    for k in ("ThicknessMap", "Glandularity"):
        v = np.asarray(src[k], dtype=float)
        if v.shape == mammo.shape:
            bad = ~np.isfinite(v)
            if np.any(bad & (mammo > 0)):
                raise InputError(f"{files['source']}: {k} has {int((bad & (mammo > 0)).sum())} non-finite pixels "
                                 "inside the breast")
            v = np.where(bad, 0.0, v)            # the source has a few NaN pixels outside the breast
        maps[k] = v
    ki = reg[0::2].copy()
    ki[:, :2] = (ki[:, :2] - 1.0) * pixel_spacing_mm             # 1-based pixel -> 0-based, mm
    lesions = main.get("LesionCentroids")
    source = {"folder": str(folder), "mesh": mesh, "glandularity": glandularity}
    if lesions is not None:
        source["lesion_centroids_mesh_mm"] = {k: np.asarray(getattr(lesions, k), dtype=float).tolist()
                                              for k in ("adipose", "fibroglandular") if hasattr(lesions, k)}
    return MammogramCase(mammogram=mammo, pixel_spacing_mm=(pixel_spacing_mm,) * 2,
                         nodes_mm=nodes, tets=elem, glandularity=g, keypoints_image_mm=ki,
                         keypoints_mesh_mm=reg[1::2].copy(), thickness_mm=maps["ThicknessMap"],
                         glandularity_map=maps["Glandularity"], name="DigiBreast",
                         source=source)
