"""A twin of the volunteers' breasts, prone to supine, and its response to the parameters a diagnosis fits.

The measured table has no images and no skin surfaces, only each
landmark's distances (prone) to the rib cage, the skin and the nipple, its
clock position, and the nipple's position relative to the sternum. The
twin is therefore a family of shapes scaled to each breast:

* an ellipsoid ``depth`` deep along the chest wall's normal with a
  circular section of radius ``base_ratio * depth``, the part in front of
  the chest wall, with a pectoral muscle layer on the wall (C1 three times
  the breast's, as in the chest-wall phantom); a breast's depth is its
  prone nipple's distance in front of the superior sternum (along the
  rib-cage frame's y);
* the chest wall (``chest_wall``) is either the plane tangent to the chest
  at the breast (``"plane"``, the chest-wall phantom's wall), turned
  ``inclination`` from anterior towards the side, or the chest itself
  (``"curved"``): an elliptic cylinder along the body axis with semi-axes
  ``chest_semi_axes_mm`` (lateral, antero-posterior) whose anterior point
  is the sternum, the breast's axis on its normal at the population's
  median lateral nipple offset from the sternum (the same normal the
  plane takes);
* prone: gravity along -y of the rib-cage frame (anterior), the imaged
  shape loaded (its unloaded state comes first); supine: gravity along +y.
  The arm positions of the two scans are not in the data and are not
  modelled.

One shape and similarity make a whole population cheap. With an
incompressible neo-Hookean material, gravity and a tied wall, a breast
``s`` times the reference size with stiffness C1 deforms exactly as ``s``
times the reference breast with stiffness ``C1 / s`` and the same wall
stiffness CT (the equilibrium ``div P + rho g = 0`` scales as ``P / L``;
the tied traction ``CT u`` as ``u``). The reference twin is solved once on
a grid of (effective C1, wall compliance 1 / CT), and every breast's
prediction for any (C1 factor, CT) interpolates that grid: fits and
leave-one-volunteer-out tests then cost no FE solves.

Frames: the plane twin's x is the wall normal (away from the chest), y the
lateral tangent of the wall (towards the volunteer's side), z superior;
the curved twin lies in the rib-cage frame of a left breast (x lateral, y
posterior, z superior, the sternum at the origin); a right breast is its
mirror image in x. Lengths in the twin are mm here and m in the mesh.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
import tempfile
import time
from pathlib import Path

import numpy as np

from ..errors import InputError, SolverError
from ..itk_adapters import ImageGrid
from ..mesh.locate import PointLocator, interpolate_at
from ..model import model_mesh, simulate
from ..model.chest_wall import wall_signed_distance_mm
from ..model.mesh import body_signed_distance
from ..model.spec import ModelSpec
from ..studies.folder import ChestWall, Scan, Study
from ..units import M_TO_MM, MM
from .data import LandmarkSet

__all__ = ["TwinSettings", "BreastTwin", "Placement", "ResponseSurface", "build_twin", "place_landmarks",
           "response_surface", "breast_depth_mm", "inclination_deg", "lateral_offset_mm", "CHEST_WALLS"]

log = logging.getLogger(__name__)

GRAVITY = 9.81
#: The compliance 1 / CT (m/Pa) of a fixed wall: the grid's first column.
FIXED = 0.0
#: The twin's chest-wall shapes.
CHEST_WALLS = ("plane", "curved")


@dataclasses.dataclass(frozen=True)
class TwinSettings:
    """The twin's geometry, priors, mesh and response grid.

    Attributes
    ----------
    chest_wall : {"plane", "curved"}
        The plane tangent to the chest at the breast, or the elliptic chest.
    depth_mm : float or None
        Depth of the reference twin along the wall normal (mm); None: the
        population's median breast depth.
    base_ratio : float
        Base radius / depth of every twin.
    inclination_deg : float or None
        Angle (deg) of the plane wall's normal from anterior towards the
        side; None: from the chest section and the median lateral nipple
        offset.
    lateral_offset_mm : float or None
        The breast axis' lateral distance from the sternum (mm); None: the
        population's median nipple offset. It places the curved twin's
        breast on its chest and gives the plane's inclination.
    chest_semi_axes_mm : (2,) float
        Lateral and antero-posterior semi-axes (mm) of the elliptical chest
        section (the curved wall; the plane's inclination).
    muscle_fraction : float
        Pectoral muscle layer thickness / depth (8 mm on a 127 mm breast).
    c1_pa : float
        Prior C1 of the breast tissue (Pa): the chest-wall phantom's 300 Pa.
    muscle_factor : float
        Muscle C1 / breast C1.
    density : float
        kg/m^3.
    element_mm, voxel_mm : float
        Model element edge and the render grid's voxel (mm).
    c1_grid_pa : tuple of float
        Effective C1 values (Pa) of the response grid (log-spaced).
    ct_grid_pa_per_m : tuple of float
        Tied-wall stiffness values (Pa/m) of the grid, besides the fixed wall;
        interpolated in compliance 1 / CT.
    unloading_iterations : int
    unloading_tolerance_mm : float
    unloading_stall : int
        The unloaded state's iteration budget, tolerance (mm at any node)
        and the iterations without progress after which it stops.
    max_unloaded_rms_mm : float
        A grid point whose unloaded state, reloaded, misses the prone shape
        by more than this RMS (mm) is not used: its predictions would carry
        that error. Soft breasts hanging far from a fixed wall reach it
        first (the fixed-point iteration of the unloaded state stalls).
    """

    chest_wall: str = "plane"
    depth_mm: float | None = None
    base_ratio: float = 0.55
    inclination_deg: float | None = None
    lateral_offset_mm: float | None = None
    chest_semi_axes_mm: tuple = (150.0, 100.0)
    muscle_fraction: float = 8.0 / 127.0
    c1_pa: float = 300.0
    muscle_factor: float = 3.0
    density: float = 1000.0
    element_mm: float = 15.0
    voxel_mm: float = 2.5
    c1_grid_pa: tuple = (110.0, 160.0, 230.0, 330.0, 480.0, 700.0)
    ct_grid_pa_per_m: tuple = (4.0e4, 2.0e4, 1.0e4, 6.67e3, 5.0e3)
    unloading_iterations: int = 20
    unloading_tolerance_mm: float = 0.5
    unloading_stall: int = 4
    max_unloaded_rms_mm: float = 2.0

    def __post_init__(self):
        if self.chest_wall not in CHEST_WALLS:
            raise InputError(f"TwinSettings.chest_wall must be one of {CHEST_WALLS}, got {self.chest_wall!r}")
        pos = {"base_ratio": self.base_ratio, "c1_pa": self.c1_pa, "muscle_factor": self.muscle_factor,
               "density": self.density, "element_mm": self.element_mm, "voxel_mm": self.voxel_mm,
               "unloading_tolerance_mm": self.unloading_tolerance_mm,
               "max_unloaded_rms_mm": self.max_unloaded_rms_mm}
        for k, v in pos.items():
            if not (math.isfinite(v) and v > 0):
                raise InputError(f"TwinSettings.{k} must be a positive number, got {v!r}")
        if not (0 <= self.muscle_fraction < 0.5):
            raise InputError(f"TwinSettings.muscle_fraction must lie in [0, 0.5), got {self.muscle_fraction!r}")
        if len(self.c1_grid_pa) < 2 or sorted(self.c1_grid_pa) != list(self.c1_grid_pa) or min(self.c1_grid_pa) <= 0:
            raise InputError(f"TwinSettings.c1_grid_pa must be >= 2 increasing positive values, got {self.c1_grid_pa}")
        ct = self.ct_grid_pa_per_m
        if len(ct) < 1 or sorted(ct, reverse=True) != list(ct) or min(ct) <= 0:
            raise InputError(f"TwinSettings.ct_grid_pa_per_m must be decreasing positive values, got {ct}")
        if self.depth_mm is not None and not self.depth_mm > 0:
            raise InputError(f"TwinSettings.depth_mm must be positive, got {self.depth_mm!r}")
        for k in ("unloading_iterations", "unloading_stall"):
            if int(getattr(self, k)) < 1:
                raise InputError(f"TwinSettings.{k} must be >= 1, got {getattr(self, k)!r}")

    @property
    def compliance_grid(self) -> np.ndarray:
        """The grid's wall compliances 1 / CT (m/Pa), the fixed wall (0) first."""
        return np.concatenate([[FIXED], 1.0 / np.asarray(self.ct_grid_pa_per_m, float)])


def breast_depth_mm(data: LandmarkSet) -> np.ndarray:
    """Each landmark's breast depth (mm): its prone nipple's distance in front of the superior sternum (along -y)."""
    return data.sternum_prone_mm[:, 1] - data.nipple_prone_mm[:, 1]


def lateral_offset_mm(data: LandmarkSet) -> float:
    """The population's median lateral distance (mm) of the prone nipples from the superior sternum."""
    return float(np.median(np.abs(data.nipple_prone_mm[:, 0] - data.sternum_prone_mm[:, 0])))


def _chest_point(x: float, chest_semi_axes_mm) -> tuple:
    """The chest section's point at lateral offset ``x`` (mm; sternum at the origin, y posterior) and its
    outward unit normal, in the (x, y) plane."""
    a, b = (float(v) for v in chest_semi_axes_mm)
    if not 0 <= x < a:
        raise InputError(f"the lateral nipple offset {x:.1f} mm lies outside the chest section "
                         f"(lateral semi-axis {a} mm)")
    c = math.sqrt(1.0 - (x / a) ** 2)
    p = np.array([x, b * (1.0 - c)])
    n = np.array([x / a ** 2, -c / b])              # gradient of (x/a)^2 + ((y - b)/b)^2, outwards
    return p, n / np.linalg.norm(n)


def inclination_deg(data: LandmarkSet, chest_semi_axes_mm=(150.0, 100.0), offset_mm: float | None = None) -> float:
    """The wall normal's angle from anterior (deg): the normal of an elliptical chest section at the
    population's median lateral nipple offset from the sternum (or ``offset_mm``)."""
    x = lateral_offset_mm(data) if offset_mm is None else float(offset_mm)
    _, n = _chest_point(x, chest_semi_axes_mm)
    return math.degrees(math.atan2(n[0], -n[1]))


def _chest_surface(path: Path, chest_semi_axes_mm, z_half_mm: float, x_max_mm: float) -> None:
    """The curved chest wall as triangles (mm), normals outwards (towards the breast)."""
    import meshio  # noqa: PLC0415  (only the curved twin writes a surface)

    a, b = (float(v) for v in chest_semi_axes_mm)
    top = math.asin(min(0.999, x_max_mm / a))
    phi = np.linspace(-0.25, top, 90)
    z = np.linspace(-z_half_mm, z_half_mm, max(8, int(2 * z_half_mm / 5.0)))
    P, Z = np.meshgrid(phi, z, indexing="ij")
    pts = np.stack([a * np.sin(P), b - b * np.cos(P), Z], axis=-1).reshape(-1, 3)
    idx = np.arange(P.size).reshape(P.shape)
    i, j, k, m = idx[:-1, :-1], idx[1:, :-1], idx[:-1, 1:], idx[1:, 1:]
    # (dP/dphi x dP/dz) points outwards (away from the chest's centre (0, b)): (i, j, k) faces the breast
    tris = np.concatenate([np.stack([i, j, k], -1).reshape(-1, 3), np.stack([j, m, k], -1).reshape(-1, 3)])
    meshio.write(str(path), meshio.Mesh(pts, [("triangle", tris)]))


@dataclasses.dataclass(frozen=True)
class BreastTwin:
    """The reference twin: its labels, mesh (m), study set-up and frame.

    Attributes
    ----------
    depth_mm, radius_mm, inclination_deg : float
    labels : ndarray (nz, ny, nx)
        1 breast, 5 muscle.
    grid : ImageGrid
    mesh : Mesh
        The prone (imaged) model mesh, m.
    study : Study
        Prone source (loaded) and supine target, the chest wall (plane x = 0,
        or the chest surface file).
    settings : TwinSettings
    base_mm, normal, lateral : ndarray (3,)
        The breast axis' foot on the chest wall (mm), the wall's outward
        normal there and the lateral tangent, in the twin's frame.
    behind_wall : ndarray of bool (nz, ny, nx)
        Voxels behind the chest wall: with the tissue, the body whose
        surface is the skin (the wall is not skin).
    """

    depth_mm: float
    radius_mm: float
    inclination_deg: float
    labels: np.ndarray
    grid: ImageGrid
    mesh: object
    study: Study
    settings: TwinSettings
    base_mm: np.ndarray
    normal: np.ndarray
    lateral: np.ndarray
    behind_wall: np.ndarray

    @property
    def chest_wall(self) -> str:
        return self.settings.chest_wall

    def basis(self, side: str) -> np.ndarray:
        """Rows: the twin's x, y and z axes in the rib-cage frame, for breast ``side``."""
        sx = 1.0 if side == "L" else -1.0        # the left breast's lateral direction is +x
        if self.chest_wall == "curved":
            return np.diag([sx, 1.0, 1.0])
        a = math.radians(self.inclination_deg)
        return np.array([[sx * math.sin(a), -math.cos(a), 0.0],
                         [sx * math.cos(a), math.sin(a), 0.0],
                         [0.0, 0.0, 1.0]])

    def spec(self, c1_pa: float, compliance: float) -> ModelSpec:
        """The model at breast C1 ``c1_pa`` (Pa) and wall compliance 1 / CT (m/Pa; 0: fixed)."""
        st = self.settings
        spec = ModelSpec(c1=((1, float(c1_pa)), (5, st.muscle_factor * float(c1_pa))),
                         density=((1, st.density), (5, st.density)), loaded=True)
        return spec if compliance == FIXED else spec.with_tied_chest_wall(1.0 / compliance)

    def describe(self) -> dict:
        st = self.settings
        d = {"chest_wall": st.chest_wall, "depth_mm": self.depth_mm, "base_radius_mm": self.radius_mm,
             "inclination_deg": self.inclination_deg,
             "muscle_mm": st.muscle_fraction * self.depth_mm, "c1_prior_pa": st.c1_pa,
             "muscle_c1_factor": st.muscle_factor, "density_kg_m3": st.density, "element_mm": st.element_mm,
             "nodes": int(self.mesh.n_nodes), "elements": int(self.mesh.n_elements),
             "prone_gravity_twin": list(self.study.source.gravity),
             "supine_gravity_twin": list(self.study.targets[0].gravity)}
        if st.chest_wall == "curved":
            d["chest_semi_axes_mm"] = list(st.chest_semi_axes_mm)
            d["lateral_offset_mm"] = float(self.base_mm[0])
        return d


def build_twin(data: LandmarkSet | None, settings: TwinSettings | None = None, *, workdir=None) -> BreastTwin:
    """The reference twin for the population ``data`` (its median depth and nipple offset unless set).

    ``data`` may be None when the settings give ``depth_mm`` and, for the
    plane, ``inclination_deg`` (for the curved chest, ``lateral_offset_mm``).
    The curved chest's surface is written to ``workdir`` (default a new
    temporary folder).
    """
    st = settings or TwinSettings()
    need = ("depth_mm", "inclination_deg") if st.chest_wall == "plane" else ("depth_mm", "lateral_offset_mm")
    if data is None and any(getattr(st, k) is None for k in need):
        raise InputError(f"build_twin without data needs TwinSettings.{need[0]} and {need[1]}")
    depth = float(st.depth_mm if st.depth_mm is not None else np.median(breast_depth_mm(data)))
    if depth <= 0:
        raise InputError(f"the median breast depth is {depth:.1f} mm: the nipples should lie in front of "
                         "(-y of) the superior sternum in prone")
    offset = st.lateral_offset_mm if st.lateral_offset_mm is not None else (
        lateral_offset_mm(data) if data is not None else None)
    incl = float(st.inclination_deg if st.inclination_deg is not None
                 else inclination_deg(data, st.chest_semi_axes_mm, offset))
    radius = st.base_ratio * depth
    h = st.voxel_mm
    a = math.radians(incl)
    if st.chest_wall == "plane":
        base, normal, lateral = np.zeros(3), np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])
        lo = np.array([0.0, -radius - 2 * h, -radius - 2 * h])
        hi = np.array([depth + 2 * h, radius + 2 * h, radius + 2 * h])
        g_prone = (GRAVITY * math.cos(a), -GRAVITY * math.sin(a), 0.0)
    else:
        p, n = _chest_point(float(offset), st.chest_semi_axes_mm)
        base, normal = np.array([p[0], p[1], 0.0]), np.array([n[0], n[1], 0.0])
        lateral = np.array([-n[1], n[0], 0.0])               # lateral and posterior
        incl = math.degrees(math.atan2(n[0], -n[1]))
        tip = base + depth * normal
        lo = np.array([base[0] - radius - 4 * h, tip[1] - 2 * h, -radius - 2 * h])
        hi = np.array([base[0] + radius + 4 * h, base[1] + radius + 2 * h, radius + 2 * h])
        g_prone = (0.0, -GRAVITY, 0.0)
    n_vox = np.ceil((hi - lo) / h).astype(int)
    grid = ImageGrid(tuple(int(v) for v in n_vox), np.full(3, h), lo + 0.5 * h, np.eye(3))
    ax = [grid.origin[i] + h * np.arange(n_vox[i]) for i in range(3)]
    Z, Y, X = np.meshgrid(ax[2], ax[1], ax[0], indexing="ij")
    Q = np.stack([X, Y, Z], axis=-1) - base
    qn, ql, qz = Q @ normal, Q @ lateral, Q[..., 2]
    inside = (qn / depth) ** 2 + (ql / radius) ** 2 + (qz / radius) ** 2 <= 1.0
    m = st.muscle_fraction * depth
    lab = np.zeros(X.shape, np.uint8)
    if st.chest_wall == "plane":
        lab[inside & (X >= 0)] = 1
        lab[(lab > 0) & (X < m)] = 5
        behind = X < 0
        wall = ChestWall("fixed", (0.0, 0.0, 0.0), (1.0, 0.0, 0.0))
    else:
        ca, cb = (float(v) for v in st.chest_semi_axes_mm)
        rho = (X / ca) ** 2 + ((Y - cb) / cb) ** 2
        behind = rho <= 1.0
        lab[inside & ~behind] = 1
        # the muscle layer: the shell between the chest and the chest grown by m (an offset ellipse to
        # within a few percent of m at these curvatures)
        lab[(lab > 0) & ((X / (ca + m)) ** 2 + ((Y - cb) / (cb + m)) ** 2 <= 1.0)] = 5
        folder = Path(workdir) if workdir is not None else Path(tempfile.mkdtemp(prefix="itkbiomech-twin-"))
        folder.mkdir(parents=True, exist_ok=True)
        key = hashlib.sha1(json.dumps([list(st.chest_semi_axes_mm), radius, float(offset)]).encode()).hexdigest()[:12]
        surface = folder / f"chest-{key}.vtk"
        _chest_surface(surface, st.chest_semi_axes_mm, radius + 6 * h, base[0] + radius + 6 * h)
        wall = ChestWall("fixed", surface=str(surface))
    mesh = model_mesh(lab, grid, st.element_mm, wall)
    prone = Scan("prone", "prone.nii.gz", g_prone, loaded=True)
    supine = Scan("supine", "supine.nii.gz", tuple(-g for g in g_prone))
    study = Study(Path("."), f"prone-supine twin ({st.chest_wall} chest wall)", "reorientation", prone, (supine,),
                  (), wall)
    return BreastTwin(depth, radius, incl, lab, grid, mesh, study, st, base, normal, lateral, behind)


@dataclasses.dataclass(frozen=True)
class Placement:
    """Landmarks placed in the reference twin.

    Attributes
    ----------
    scale : ndarray (n,)
        Each landmark's breast depth / the twin's depth.
    points_mm : ndarray (n, 3)
        Positions in the twin's prone shape (mm, twin frame).
    rib_mm, skin_mm : ndarray (n,)
        The placed points' distances to the wall and the skin in the twin,
        in the breast's own size (mm).
    clipped : ndarray of bool (n,)
        The placed point misses a measured distance by more than a voxel
        (1.5 for the skin): the twin is too thin there, or the landmark is
        ``central`` (on the axis, whatever its skin distance).
    element, xi : ndarray
        The points' elements and natural coordinates in the twin's mesh.
    """

    scale: np.ndarray
    points_mm: np.ndarray
    rib_mm: np.ndarray
    skin_mm: np.ndarray
    clipped: np.ndarray
    element: np.ndarray
    xi: np.ndarray


def _in_plane(data: LandmarkSet) -> np.ndarray:
    """Unit (lateral, superior) direction of each landmark's clock position; (0, 0) for ``central``."""
    th = 2.0 * np.pi * data.clock_hours / 12.0
    lateral = np.where(data.side == "L", np.sin(th), -np.sin(th))     # 3:00 is the volunteer's left
    d = np.stack([lateral, np.cos(th)], axis=1)
    return np.where(np.isfinite(d), d, 0.0)


def _at_skin_depth(depth_below_skin, origin, side, want: float, t_max: float) -> np.ndarray:
    """The point of the ray ``origin + t side`` (0 <= t <= ``t_max``) ``want`` mm below the skin (bisection; the
    depth falls along the ray); ``origin`` itself for a central landmark (no side) or where it is too shallow."""
    if not side.any() or depth_below_skin(origin)[0] <= want:
        return origin
    lo, hi = 0.0, t_max
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if depth_below_skin(origin + mid * side)[0] > want else (lo, mid)
    return origin + lo * side


def place_landmarks(twin: BreastTwin, data: LandmarkSet) -> Placement:
    """Put each landmark into the reference twin at its measured depths, scaled to its breast.

    The point lies on the ray of its clock position at a height above the
    wall's foot of the breast axis chosen so that it is ``rib / scale``
    from the chest wall (a few fixed-point steps on a curved wall), and
    along the ray ``skin / scale`` inside the skin (bisection on the
    twin's signed distance). Where the twin is too thin for the measured
    distances the point moves to the ray's deepest point and is marked
    ``clipped``.
    """
    scale = breast_depth_mm(data) / twin.depth_mm
    if np.any(scale <= 0):
        i = int(np.flatnonzero(scale <= 0)[0])
        raise InputError(f"volunteer {data.volunteer[i]} ({data.name[i]}): the prone nipple lies behind the sternum "
                         "(no breast depth)")
    # the skin is the surface of the tissue and of what lies behind the wall (the chest wall is no skin)
    sdf = body_signed_distance(((twin.labels > 0) | twin.behind_wall).astype(np.uint8), twin.grid)
    cw = twin.study.chest_wall

    def depth_below_skin(p_mm):                         # mm, positive inside
        d, _ = sdf(np.atleast_2d(p_mm) * MM)
        return -d * M_TO_MM

    def rib(p_mm):
        return wall_signed_distance_mm(cw, np.atleast_2d(p_mm))

    direction = _in_plane(data)
    up = np.array([0.0, 0.0, 1.0])
    want_rib = data.prone_rib_mm / scale
    want_skin = data.prone_skin_mm / scale
    pts = np.zeros((len(data), 3))
    t_max = twin.radius_mm + 2 * twin.settings.voxel_mm
    for j in range(len(data)):
        side = direction[j, 0] * twin.lateral + direction[j, 1] * up
        h = min(want_rib[j], 0.97 * twin.depth_mm)
        for _ in range(6):                              # height above the foot -> distance to the wall
            p = _at_skin_depth(depth_below_skin, twin.base_mm + h * twin.normal, side, want_skin[j], t_max)
            miss = want_rib[j] - rib(p)[0]
            if abs(miss) < 0.05 or twin.chest_wall == "plane":
                break
            h = float(np.clip(h + miss, 0.5, 0.97 * twin.depth_mm))
        pts[j] = p
    loc = PointLocator(twin.mesh)
    elem, xi = loc.locate(pts * MM)
    for _ in range(20):                             # just outside the smoothed mesh: step towards the axis
        out = elem < 0
        if not out.any():
            break
        rel = pts[out] - twin.base_mm
        along = rel @ twin.normal
        perp = rel - along[:, None] * twin.normal
        pts[out] = twin.base_mm + np.maximum(along - 0.3, 0.5)[:, None] * twin.normal + 0.97 * perp
        elem[out], xi[out] = loc.locate(pts[out] * MM)
    if (elem < 0).any():
        i = int(np.flatnonzero(elem < 0)[0])
        raise InputError(f"landmark {data.name[i]} of volunteer {data.volunteer[i]} could not be placed inside the "
                         f"twin's mesh (at {pts[i].round(1).tolist()} mm)")
    rib_mm = rib(pts) * scale
    skin = depth_below_skin(pts) * scale
    # a central landmark sits on the axis whatever its skin distance; any point whose
    # distances the twin could not honour to a voxel is marked
    tol = twin.settings.voxel_mm * scale
    clipped = (np.abs(rib_mm - data.prone_rib_mm) > tol) | (np.abs(skin - data.prone_skin_mm) > 1.5 * tol)
    return Placement(scale, pts, rib_mm, skin, clipped, elem, xi)


@dataclasses.dataclass
class ResponseSurface:
    """The reference twin's prone-to-supine displacement at the placed landmarks, on a parameter grid.

    Attributes
    ----------
    c1_pa : ndarray (nc,)
        Effective breast C1 values (Pa).
    compliance : ndarray (nk,)
        Wall compliances 1 / CT (m/Pa); 0 is the fixed wall.
    displacement_mm : ndarray (nc, nk, n, 3)
        Displacement (mm, twin frame, reference size) of each placed
        landmark; NaN where the solve failed.
    solves : list of dict
        Per grid point: ``c1_pa``, ``ct_pa_per_m`` (None: fixed), ``seconds``,
        ``ok``, the unloaded state's convergence and errors, ``error``.
    """

    c1_pa: np.ndarray
    compliance: np.ndarray
    displacement_mm: np.ndarray
    solves: list

    def save(self, path) -> Path:
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(p, c1_pa=self.c1_pa, compliance=self.compliance, displacement_mm=self.displacement_mm,
                            solves=json.dumps(self.solves))
        return p

    @classmethod
    def load(cls, path) -> "ResponseSurface":
        z = np.load(path, allow_pickle=False)
        return cls(z["c1_pa"], z["compliance"], z["displacement_mm"], json.loads(str(z["solves"])))

    def at(self, c1_eff_pa, compliance) -> tuple:
        """Displacement (mm, twin frame, reference size) of each landmark at its own effective C1.

        Bilinear in (log C1, compliance) between grid points; values outside
        the grid are clamped to it. Returns ``(displacement (n, 3),
        outside (n,) bool)``: ``outside`` marks landmarks whose parameters
        lay beyond the grid or next to a failed solve (NaN there).
        """
        lc = np.log(np.asarray(self.c1_pa, float))
        q = np.log(np.broadcast_to(np.asarray(c1_eff_pa, float), (self.displacement_mm.shape[2],)))
        k = np.broadcast_to(np.asarray(compliance, float), q.shape)
        outside = (q < lc[0] - 1e-9) | (q > lc[-1] + 1e-9) | (k < self.compliance[0] - 1e-15) | (
            k > self.compliance[-1] * (1 + 1e-9))
        qc = np.clip(q, lc[0], lc[-1])
        kc = np.clip(k, self.compliance[0], self.compliance[-1])
        i = np.clip(np.searchsorted(lc, qc) - 1, 0, len(lc) - 2)
        j = np.clip(np.searchsorted(self.compliance, kc) - 1, 0, len(self.compliance) - 2)
        a = ((qc - lc[i]) / (lc[i + 1] - lc[i]))[:, None]
        b = ((kc - self.compliance[j]) / (self.compliance[j + 1] - self.compliance[j]))[:, None]
        n = np.arange(q.size)
        U = self.displacement_mm
        out = ((1 - a) * (1 - b) * U[i, j, n] + a * (1 - b) * U[i + 1, j, n]
               + (1 - a) * b * U[i, j + 1, n] + a * b * U[i + 1, j + 1, n])
        bad = ~np.isfinite(out).all(axis=1)
        return np.where(bad[:, None], np.nan, out), outside | bad


def _key(twin: BreastTwin, placement: Placement) -> str:
    st = dataclasses.asdict(twin.settings)
    blob = json.dumps({"settings": st, "depth": twin.depth_mm, "incl": twin.inclination_deg,
                       "points": np.round(placement.points_mm, 6).tolist()}, sort_keys=True, default=float)
    return hashlib.sha1(blob.encode()).hexdigest()[:16]


def response_surface(twin: BreastTwin, placement: Placement, *, cache_dir=None, progress=None) -> ResponseSurface:
    """Solve the reference twin on its (C1, compliance) grid and read the landmarks' displacements.

    Each grid point is one prone -> unloaded -> supine solve, from the
    stiffest C1 down on each wall. A solve that fails, or whose unloaded
    state misses the prone shape by more than ``max_unloaded_rms_mm``,
    leaves NaN at its grid point (predictions that need it are marked
    ``outside``) and the softer points on that wall are not tried; the
    reason is kept in ``solves``. With ``cache_dir`` the
    surface is saved as ``twin-<key>.npz`` (the key hashes the settings and
    the placed points) and read back by a later run with the same inputs.

    Parameters
    ----------
    progress : callable, optional
        Called with a message per solve (default: the log).
    """
    say = progress or (lambda msg: log.info("%s", msg))
    st = twin.settings
    path = Path(cache_dir) / f"twin-{_key(twin, placement)}.npz" if cache_dir is not None else None
    if path is not None and path.is_file():
        say(f"response surface read from {path}")
        return ResponseSurface.load(path)
    c1 = np.asarray(st.c1_grid_pa, float)
    comp = st.compliance_grid
    n = len(placement.points_mm)
    U = np.full((len(c1), len(comp), n, 3), np.nan)
    solves = [None] * (len(c1) * len(comp))
    total = len(solves)
    done = 0
    for j, k in enumerate(comp):
        wall = "fixed wall" if k == FIXED else f"CT {1.0 / k:.3g} Pa/m"
        failed_at = None
        # stiff to soft: a softer breast on the same wall is harder still, so once
        # a point fails (often after many costly cut-backs) the softer ones are skipped
        for i in reversed(range(len(c1))):
            c = c1[i]
            rec = {"c1_pa": float(c), "ct_pa_per_m": None if k == FIXED else float(1.0 / k)}
            done += 1
            if failed_at is not None:
                rec.update(ok=False, skipped=True, seconds=0.0,
                           error=f"not solved: softer than the failed C1 {failed_at:g} Pa on the same wall")
                solves[i * len(comp) + j] = rec
                continue
            t0 = time.perf_counter()
            details = {}
            try:
                x = simulate(twin.mesh, twin.spec(c, k), twin.study, twin.study.targets[0], details=details,
                             unloading_iterations=st.unloading_iterations,
                             unloading_tolerance_mm=st.unloading_tolerance_mm, unloading_stall=st.unloading_stall)
                u = (x - twin.mesh.nodes) * M_TO_MM
                rms = details.get("unloaded_rms_error_mm", 0.0)
                if rms > st.max_unloaded_rms_mm:
                    rec.update(ok=False, error=f"unloaded state misses the prone shape by {rms:.2f} mm RMS "
                                               f"(limit {st.max_unloaded_rms_mm:g} mm)")
                else:
                    U[i, j] = interpolate_at(twin.mesh, u, placement.element, placement.xi)
                    rec["ok"] = True
            except SolverError as exc:
                rec.update(ok=False, error=str(exc))
            rec.update(details, seconds=time.perf_counter() - t0)
            if not rec["ok"]:
                failed_at = float(c)
            solves[i * len(comp) + j] = rec
            say(f"twin solve {done}/{total}: C1 {c:g} Pa, {wall}: "
                + (f"{rec['seconds']:.1f} s" if rec["ok"] else f"not used ({rec['error'][:90]})"))
    surf = ResponseSurface(c1, comp, U, solves)
    if path is not None:
        surf.save(path)
    return surf
