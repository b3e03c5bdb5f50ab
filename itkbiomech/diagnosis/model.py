"""The FE model of a study: the recorded set-up plus the extensions a diagnosis may add.

A :class:`ModelSpec` is a frozen description of everything the physics
needs beyond the mesh: stiffness per tissue label, density, anisotropy, the
chest-wall condition, the plate contact law and pose corrections, and
whether the imaged source shape carries its gravity load (so that the
unloaded state must be computed first). :func:`baseline_spec` reads the
recorded set-up of a study; the ``with_*`` methods return extended copies
(the old model is never changed). :func:`simulate` solves one target and
returns the target positions of the mesh nodes, with the source
configuration as reference, whatever the spec says about unloading.

Units: the mesh in m (the mechanics core's unit); the study in mm.
"""

from __future__ import annotations

import dataclasses
import functools
import logging

import numpy as np

from ..errors import InputError, SolverError

__all__ = ["ModelSpec", "baseline_spec", "model_mesh", "chest_wall_nodes", "chest_wall_faces", "build_problem", "simulate",
           "solver_settings", "PLATE_CN", "resolve_chest_wall", "wall_master", "wall_signed_distance_mm",
           "body_signed_distance", "supports_beyond_plates", "block_edge_mm"]

log = logging.getLogger(__name__)

#: Penalty normal stiffness of plates and tied walls (Pa/m); the thesis' CN = 50 MPa/m.
PLATE_CN = 5.0e7


def solver_settings(*, check_stability: bool = False):
    from ..mechanics import NewtonSettings

    # Image-level accuracy: 1e-5 of the force scale moves nodes by far less
    # than the 2 mm voxels here; tighter tolerances stall on contact and
    # stick/slip sets (a 4.6e-6 plateau was seen with fibres and plates).
    # The stability check costs a factorisation per solve: only the solves
    # whose caller reads it (the baseline, the truth) ask for it, not the
    # many re-solves of the candidate fits.
    return NewtonSettings(rtol=1e-5, check_stability=check_stability)


def _rotate(v, rot_deg):
    from ..mechanics.contact import _rotation

    r = np.deg2rad(np.asarray(rot_deg, dtype=float))
    a = float(np.linalg.norm(r))
    if a == 0:
        return np.asarray(v, dtype=float)
    return _rotation(r / a, a) @ np.asarray(v, dtype=float)


@dataclasses.dataclass(frozen=True)
class ModelSpec:
    """Parameters of a study's FE model.

    Attributes
    ----------
    c1 : tuple of (label, Pa)
        Neo-Hookean C1 per tissue label.
    density : tuple of (label, kg/m^3)
    fibre : (3,) tuple or None
        Fibre direction (source image frame) of a transversely isotropic
        material, or None for isotropic tissue.
    fibre_ratio : float
        c2 / C1 of the fibre term (see
        :class:`~itkbiomech.mechanics.materials.TransverselyIsotropic`).
    chest_wall : {"fixed", "tied", "frictionless"}
    chest_wall_ct : float
        Tangential stiffness of a tied chest wall (Pa/m).
    plate_law : {"frictionless", "frictional"}
    plate_mu, plate_ct : float
        Coulomb coefficient and stick stiffness (Pa/m) of frictional plates.
    plate_rotation : tuple of (target, plate index, (3,) degrees)
        Rotation vectors (deg) applied to a plate's normal about its point:
        a pose correction to the recorded set-up.
    loaded : bool
        The source image shows the shape loaded by the source gravity; the
        unloaded state is computed before the target load.
    """

    c1: tuple
    density: tuple
    fibre: tuple | None = None
    fibre_ratio: float = 0.0
    chest_wall: str = "fixed"
    chest_wall_ct: float = 0.0
    plate_law: str = "frictionless"
    plate_mu: float = 0.0
    plate_ct: float = 2.9e4
    plate_rotation: tuple = ()
    loaded: bool = False

    def c1_of(self, label: int) -> float:
        return dict(self.c1)[int(label)]

    def with_c1(self, updates: dict) -> "ModelSpec":
        c = dict(self.c1)
        for k, v in updates.items():
            if int(k) not in c:
                raise InputError(f"label {k} is not a tissue of this model (labels {sorted(c)})")
            if not (np.isfinite(v) and v > 0):
                raise InputError(f"C1 of label {k} must be a positive number of Pa, got {v!r}")
            c[int(k)] = float(v)
        return dataclasses.replace(self, c1=tuple(sorted(c.items())))

    def scaled_c1(self, factor: float) -> "ModelSpec":
        return self.with_c1({k: v * factor for k, v in self.c1})

    def with_fibre(self, direction, ratio: float) -> "ModelSpec":
        d = np.asarray(direction, dtype=float)
        return dataclasses.replace(self, fibre=tuple(float(x) for x in d / np.linalg.norm(d)),
                                   fibre_ratio=float(ratio))

    def with_tied_chest_wall(self, ct: float) -> "ModelSpec":
        return dataclasses.replace(self, chest_wall="tied", chest_wall_ct=float(ct))

    def with_friction(self, mu: float, ct: float | None = None) -> "ModelSpec":
        return dataclasses.replace(self, plate_law="frictional", plate_mu=float(mu),
                                   plate_ct=float(self.plate_ct if ct is None else ct))

    def with_plate_rotation(self, target: str, plate: int, rotation_deg) -> "ModelSpec":
        rest = tuple(r for r in self.plate_rotation if not (r[0] == target and r[1] == plate))
        rot = tuple(float(x) for x in rotation_deg)
        return dataclasses.replace(self, plate_rotation=rest + ((target, int(plate), rot),))

    def with_unloading(self) -> "ModelSpec":
        return dataclasses.replace(self, loaded=True)

    def describe(self) -> dict:
        """Plain JSON-able parameters."""
        d = {"c1_pa": {str(k): v for k, v in self.c1}, "density": {str(k): v for k, v in self.density},
             "chest_wall": self.chest_wall, "plate_law": self.plate_law, "loaded": self.loaded}
        if self.fibre is not None:
            d["fibre"] = list(self.fibre)
            d["fibre_ratio"] = self.fibre_ratio
        if self.chest_wall == "tied":
            d["chest_wall_ct_pa_per_m"] = self.chest_wall_ct
        if self.plate_law == "frictional":
            d["plate_mu"] = self.plate_mu
            d["plate_ct_pa_per_m"] = self.plate_ct
        if self.plate_rotation:
            d["plate_rotation_deg"] = [{"target": t, "plate": p, "rotation": list(r)}
                                       for t, p, r in self.plate_rotation]
        return d


def baseline_spec(study) -> ModelSpec:
    """The model exactly as the study records it; tissues without a C1 start from the bulk value.

    The bulk tissue is the first ``[tissues]`` entry with a known C1 (the
    README's study format lists the bulk first).
    """
    known = [t for t in study.tissues if t.c1_pa is not None]
    if not known:
        raise InputError(f"study {study.name!r}: no tissue has a C1; give at least the bulk tissue's c1 (Pa)")
    bulk = known[0].c1_pa
    c1 = tuple(sorted((t.label, t.c1_pa if t.c1_pa is not None else bulk) for t in study.tissues))
    dens = tuple(sorted((t.label, t.density if t.density is not None else 1000.0) for t in study.tissues))
    cw = study.chest_wall
    contact = {t.contact for t in study.targets if t.plates}
    law = "frictionless" if not contact or contact == {None} or contact == {"frictionless"} else contact.pop()
    if law not in ("frictionless", "frictional"):
        raise InputError(f"plate contact {law!r} is not supported by the diagnosis (frictionless or frictional)")
    return ModelSpec(c1=c1, density=dens, chest_wall=cw.condition if cw else "fixed",
                     chest_wall_ct=float(cw.ct_pa_per_m or 0.0) if cw else 0.0, plate_law=law,
                     loaded=bool(study.source.loaded) and any(g != 0 for g in study.source.gravity))


def resolve_chest_wall(study):
    """The study with its chest-wall surface file (if any) as an absolute path, for worker processes."""
    cw = study.chest_wall
    if cw is None or cw.surface is None:
        return study
    return dataclasses.replace(study, chest_wall=dataclasses.replace(cw, surface=str(study.path(cw.surface))))


@functools.lru_cache(maxsize=8)
def _wall_surface(path: str):
    from ..mechanics.surface import RigidSurface

    return RigidSurface.from_file(path, length_unit="mm")


def wall_master(chest_wall):
    """The chest wall as a rigid contact master (m): a RigidPlate for a plane, a RigidSurface for a file.

    A surface file is in mm; its triangles' normals must face the body
    (checked by :func:`model_mesh`).
    """
    from ..mechanics import RigidPlate

    if chest_wall.surface is not None:
        return _wall_surface(str(chest_wall.surface))
    n = np.asarray(chest_wall.normal, float)
    return RigidPlate(tuple(np.asarray(chest_wall.point_mm, float) * 1e-3), tuple(n / np.linalg.norm(n)))


def wall_signed_distance_mm(chest_wall, points_mm) -> np.ndarray:
    """Distance (mm) of points to the chest wall, positive on the body's side."""
    p = np.asarray(points_mm, float).reshape(-1, 3)
    if chest_wall.surface is None:
        n = np.asarray(chest_wall.normal, float)
        return (p - np.asarray(chest_wall.point_mm, float)) @ (n / np.linalg.norm(n))
    cp, n, g, _ = wall_master(chest_wall).project(p * 1e-3, 0.0)
    return np.sign(g) * np.linalg.norm(p * 1e-3 - cp, axis=1) * 1e3


def body_signed_distance(labels, grid, *, smoothing_voxels: float = 1.0):
    """Signed distance (m, negative inside) to the body (labels > 0) and its gradient, as a callable.

    From Euclidean distance transforms of the mask and its complement on
    the label grid (the boundary half a voxel from the voxel centres),
    Gaussian-smoothed by ``smoothing_voxels`` so that the voxel staircase
    does not pull nodes into its steps; trilinear interpolation between
    voxel centres.
    """
    from scipy import ndimage

    body = np.asarray(labels) > 0
    h = np.asarray(grid.spacing, float)
    samp = h[::-1]                                           # numpy axes (z, y, x)
    half = 0.5 * float(h.min())
    d_out = ndimage.distance_transform_edt(~body, sampling=samp)
    d_in = ndimage.distance_transform_edt(body, sampling=samp)
    sdf = np.where(body, half - d_in, d_out - half)
    if smoothing_voxels > 0:
        sdf = ndimage.gaussian_filter(sdf, smoothing_voxels, mode="nearest")
    grads = np.gradient(sdf)                                 # per index step, numpy axes
    M = np.linalg.inv(np.asarray(grid.direction, float) @ np.diag(h))   # physical mm -> index (x, y, z)
    origin = np.asarray(grid.origin, float)

    def evaluate(points_m):
        idx = (np.asarray(points_m, float) * 1e3 - origin) @ M.T          # (k, 3) index x, y, z
        coords = idx[:, ::-1].T
        d = ndimage.map_coordinates(sdf, coords, order=1, mode="nearest")
        gi = np.stack([ndimage.map_coordinates(grads[2 - a], coords, order=1, mode="nearest")
                       for a in range(3)], axis=1)                        # d/d index x, y, z
        return d * 1e-3, gi @ M                                           # chain rule: d/dp = M^T d/di

    return evaluate


def _block_voxels(element_mm, spacing):
    """Voxels per block edge (along the finest axis) of a mesh with element edge about ``element_mm``."""
    return max(1, int(round(element_mm / float(np.min(spacing)))))


def block_edge_mm(element_mm, grid) -> float:
    """The element edge (mm, along the finest image axis) that :func:`model_mesh` builds for ``element_mm``."""
    return _block_voxels(element_mm, grid.spacing) * float(np.min(grid.spacing))


def model_mesh(labels, grid, element_mm: float, chest_wall=None, *, smoothing_iterations: int = 5,
               snap: bool = True):
    """Hexahedral FE mesh (m) of a label array on ``grid`` with element edge about ``element_mm``.

    With a chest-wall plane normal to an image axis the voxel blocks start
    at the plane, so that the body's back face is flat and lies on it; with
    a chest-wall surface file the back nodes move onto the surface. Taubin
    smoothing of the outer surface and the snapping onto the labels' signed
    distance keep the wall nodes in place.

    Parameters
    ----------
    labels : ndarray (nz, ny, nx)
    grid : ImageGrid
        The labels' grid (mm); its direction must be the identity when a
        chest wall is given.
    element_mm : float
    chest_wall : ChestWall, optional
    """
    from ..mesh import hex_mesh_from_labels
    from ..mesh.smoothing import smooth_surface

    lab = np.asarray(labels)
    h = np.asarray(grid.spacing, float)
    block = _block_voxels(element_mm, h)
    origin = np.asarray(grid.origin, float).copy()
    wall = None
    if chest_wall is not None and chest_wall.point_mm is not None:
        n = np.asarray(chest_wall.normal, float)
        n = n / np.linalg.norm(n)
        ax = int(np.argmax(np.abs(n)))
        if np.count_nonzero(np.abs(n) > 1e-9) != 1 or not np.allclose(grid.direction, np.eye(3)):
            raise InputError("the chest-wall plane must be normal to an image axis of an image with identity "
                             f"direction (normal {chest_wall.normal})")
        if n[ax] < 0:
            raise InputError("the chest-wall normal must point along +axis into the body (flip the image axis)")
        npax = 2 - ax                                           # numpy axis of image axis ax
        edge = origin[ax] - 0.5 * h[ax]
        i0 = int(round((chest_wall.point_mm[ax] - edge) / h[ax]))
        if i0 < 0 or i0 > lab.shape[npax]:
            raise InputError(f"the chest-wall plane at {chest_wall.point_mm} lies outside the label image")
        behind = np.take(lab, np.arange(0, i0), axis=npax)
        if np.any(behind > 0):
            raise InputError(f"the label image has {int(np.count_nonzero(behind))} tissue voxels behind the "
                             "chest-wall plane")
        lab = np.ascontiguousarray(np.take(lab, np.arange(i0, lab.shape[npax]), axis=npax))
        origin[ax] += i0 * h[ax]
        wall = (ax, float(chest_wall.point_mm[ax]) * 1e-3)
    tissue = tuple(int(v) for v in np.unique(lab) if v != 0)
    mesh = hex_mesh_from_labels(lab, h, origin, np.eye(3) if wall else grid.direction, block=block,
                                tissue_labels=tissue)
    fixed_nodes = np.flatnonzero(np.abs(mesh.nodes[:, wall[0]] - wall[1]) < 1e-9) if wall else None
    if chest_wall is not None and chest_wall.surface is not None:
        mesh, fixed_nodes = _onto_wall_surface(mesh, chest_wall, block * float(h.min()))
    if smoothing_iterations:
        mesh = smooth_surface(mesh, smoothing_iterations, fixed_nodes=fixed_nodes)
    if snap:
        from ..mesh.smoothing import snap_to_surface

        mesh = snap_to_surface(mesh, body_signed_distance(labels, grid), fixed_nodes=fixed_nodes)
    if chest_wall is not None and chest_wall.surface is not None:
        mesh = _close_to_wall_onto_it(mesh, chest_wall, fixed_nodes, block * float(h.min()))
    return mesh


def _close_to_wall_onto_it(mesh, chest_wall, wall_nodes, block_mm, fraction=0.3):
    """Move boundary nodes that the smoothing and snapping left near a curved wall onto it.

    Where the skin meets a curved wall, the snapping onto the labels' surface
    can leave nodes of the back rim a millimetre in front of the wall (or
    behind it) without making them wall nodes: they are neither held nor in
    contact. The unloaded state then moves them behind the wall, where the
    first element layer is a sliver: on the chest-wall phantom's rib surface
    (7 mm mesh, tied wall) the fixed-point iteration stalled at 0.9 mm, with
    the worst nodes 3.4 mm behind the wall. Boundary nodes closer than
    ``fraction`` of a block move onto the wall (and so become wall nodes)
    unless that inverts an element.
    """
    d = wall_signed_distance_mm(chest_wall, mesh.nodes * 1e3)
    b = np.unique(mesh.boundary_faces())
    near = b[(d[b] <= fraction * block_mm) & (np.abs(d[b]) > 1e-6) & ~np.isin(b, wall_nodes)]
    if near.size == 0:
        return mesh
    cp, _, _, _ = wall_master(chest_wall).project(mesh.nodes[near], 0.0)
    x, keep, ok = _move_unless_inverting(mesh, near, cp)
    if not ok:
        return mesh
    log.info("model mesh: %d boundary nodes within %.1f mm of the chest-wall surface moved onto it",
             int(keep.sum()), fraction * block_mm)
    return mesh.with_nodes(x)


def _move_unless_inverting(mesh, nodes, targets, tries=5):
    """Move ``nodes`` to ``targets`` (m), leaving out those whose move inverts an element.

    Returns ``(x, keep, ok)``: the new nodal positions, which of ``nodes``
    moved, and whether the result inverts nothing (after ``tries`` rounds of
    leaving out the nodes of inverted elements).
    """
    keep = np.ones(len(nodes), bool)
    for _ in range(tries):
        x = mesh.nodes.copy()
        x[nodes[keep]] = targets[keep]
        bad = mesh.inverted_elements(x)
        if bad.size == 0:
            return x, keep, True
        keep &= ~np.isin(nodes, mesh.elements[bad])
    return x, keep, False


def _onto_wall_surface(mesh, chest_wall, block_mm):
    """Put the back of a block mesh onto a curved chest-wall surface.

    The voxel blocks at the back stand off the surface by up to a block;
    boundary nodes within 0.75 of a block of it move to their closest points
    on it and become the wall nodes (held by the smoothing and the snapping
    that follow).
    """
    from ..errors import MeshError

    d = wall_signed_distance_mm(chest_wall, mesh.nodes * 1e3)
    inside = np.median(d)
    if inside < 0:
        raise InputError(f"the chest-wall surface {chest_wall.surface}: its triangle normals face away from the "
                         "body (the body lies on their back side); reverse the triangles' orientation")
    b = np.unique(mesh.boundary_faces())
    wall = b[d[b] <= 0.75 * block_mm]
    if wall.size < 3:
        raise InputError(f"the chest-wall surface {chest_wall.surface} is not within {0.75 * block_mm:g} mm of "
                         f"the body's surface (closest boundary node {d[b].min():.1f} mm away)")
    cp, _, _, _ = wall_master(chest_wall).project(mesh.nodes[wall], 0.0)
    # a back node whose move would invert an element stays where it is (and
    # off the wall): a block corner the curved surface cuts through
    x, keep, ok = _move_unless_inverting(mesh, wall, cp)
    if ok:
        return mesh.with_nodes(x), wall[keep]
    try:
        mesh.check_elements(x, what="mesh with its back on the chest-wall surface")
    except MeshError as exc:
        raise MeshError(f"{exc}; the chest-wall surface cuts the back elements: use a smaller element size") from None
    return mesh.with_nodes(x), wall[keep]


def chest_wall_nodes(mesh, chest_wall, *, tolerance_mm: float = 0.5) -> np.ndarray:
    """Mesh nodes on the chest wall, plane or surface (within ``tolerance_mm``)."""
    if chest_wall is None:
        return np.zeros(0, dtype=np.int64)
    dist = wall_signed_distance_mm(chest_wall, mesh.nodes * 1e3)
    nodes = np.flatnonzero(np.abs(dist) <= tolerance_mm)
    if nodes.size < 3:
        what = (f"surface {chest_wall.surface}" if chest_wall.surface is not None else
                f"plane (point {chest_wall.point_mm}, normal {chest_wall.normal})")
        raise InputError(f"the chest-wall {what} touches {nodes.size} mesh nodes; it must lie on the body's back")
    return nodes


def chest_wall_faces(mesh, chest_wall) -> np.ndarray:
    """Boundary faces lying on the chest-wall plane (the slave surface of a tied wall)."""
    on = np.zeros(mesh.n_nodes, bool)
    on[chest_wall_nodes(mesh, chest_wall)] = True
    faces = mesh.boundary_faces()
    return faces[on[faces].all(axis=1)]


def _materials(spec: ModelSpec):
    from ..mechanics import NeoHookean, TransverselyIsotropic

    dens = dict(spec.density)
    out = {}
    for lab, c1 in spec.c1:
        if spec.fibre is not None and spec.fibre_ratio > 0:
            out[lab] = TransverselyIsotropic(c1=c1, c2=spec.fibre_ratio * c1, fibre=spec.fibre,
                                             density=dens.get(lab, 1000.0))
        else:
            out[lab] = NeoHookean(c1=c1, density=dens.get(lab, 1000.0))
    return out


def _chest_wall_bcs(mesh, chest_wall, spec):
    """Constraints and contacts that the chest wall contributes."""
    from ..mechanics import Contact, Tied, fixed

    if chest_wall is None:
        return [], []
    nodes = chest_wall_nodes(mesh, chest_wall)
    cond = spec.chest_wall
    if cond == "fixed":
        return [fixed(nodes)], []
    wall = wall_master(chest_wall)
    faces = chest_wall_faces(mesh, chest_wall)
    if cond == "tied":
        return [], [Contact(wall, Tied(cn=PLATE_CN, ct=float(spec.chest_wall_ct)), slave=faces, name="chest wall")]
    if cond == "frictionless":
        if chest_wall.surface is not None:
            raise InputError("a frictionless chest wall is supported for a plane only; for the surface "
                             f"{chest_wall.surface} use condition 'fixed' or 'tied'")
        n = np.asarray(chest_wall.normal, float)
        # normal held by the wall; the in-plane rigid motions by one node
        return [fixed(nodes, _normal_components(n)), fixed(nodes[:1])], []
    raise InputError(f"chest-wall condition {cond!r} is not known")


def _normal_components(n):
    axis = int(np.argmax(np.abs(n)))
    if np.count_nonzero(np.abs(n) > 1e-12) != 1:
        raise InputError("a frictionless chest wall must be normal to an image axis")
    return "xyz"[axis]


def build_problem(mesh, spec: ModelSpec, scan, chest_wall):
    """The FE problem of one scan on ``mesh`` (its reference configuration)."""
    from ..mechanics import Contact, Frictional, Frictionless, Gravity, Problem, RigidPlate

    cons, contacts = _chest_wall_bcs(mesh, chest_wall, spec)
    rot = {(t, p): r for t, p, r in spec.plate_rotation}
    for i, p in enumerate(scan.plates):
        normal = _rotate(p.normal, rot.get((scan.name, i), (0.0, 0.0, 0.0)))
        if spec.plate_law == "frictional":
            law = Frictional(cn=PLATE_CN, ct=spec.plate_ct, mu=spec.plate_mu, onset=1e-6)
        else:
            law = Frictionless(cn=PLATE_CN, onset=1e-6)
        plate_kw = {}
        if p.rotation_deg:
            plate_kw = {"pivot": tuple(np.asarray(p.pivot_mm) * 1e-3), "axis": p.axis,
                        "rotation": float(np.deg2rad(p.rotation_deg))}
        contacts.append(Contact(RigidPlate(tuple(np.asarray(p.point_mm) * 1e-3), tuple(normal),
                                           translation=tuple(np.asarray(p.travel_mm) * 1e-3), **plate_kw),
                                law, slave="boundary", name=f"{scan.name} plate {i}"))
    loads = [Gravity(tuple(scan.gravity))] if any(g != 0 for g in scan.gravity) else []
    return Problem(mesh, _materials(spec), cons, loads, contacts=contacts)


def supports_beyond_plates(mesh, spec: ModelSpec, study, *, tolerance_mm: float = 1.0) -> list:
    """Fixed chest-wall nodes that a target's plates pass by full load: a set-up without an exact solution.

    A node held in place beyond a plate's final position contradicts the
    contact: with exact contact no displacement field satisfies both. The
    penalty contact lets the held node stay beyond the plate (its contact
    force is a support reaction), and the elements next to it shear from
    the held node to the plate surface within one element, so the
    predictions near the wall's rim depend on the element size. The
    phantom in the compression device does this: its whole back is held on
    the wall, and its plates close to 42 mm (small) and 32.4 mm (full) from
    the midline, and its back reaches 60 mm from it. Only a ``fixed`` wall holds
    nodes; a tied or frictionless wall lets them move.

    Returns
    -------
    list of dict
        One entry per target plate that passes held nodes: ``target``,
        ``plate`` (index in the scan), ``nodes`` (how many) and
        ``max_depth_mm`` (the deepest one's distance beyond the plate).
    """
    from ..mechanics import RigidPlate

    if study.chest_wall is None or spec.chest_wall != "fixed":
        return []
    held = mesh.nodes[chest_wall_nodes(mesh, study.chest_wall)]
    out = []
    for scan in study.targets:
        plates = [c.master for c in build_problem(mesh, spec, scan, study.chest_wall).contacts
                  if isinstance(c.master, RigidPlate)]
        for i, plate in enumerate(plates):
            _, _, gap, over = plate.project(held, 1.0)
            beyond = over & (gap < -tolerance_mm * 1e-3)
            if beyond.any():
                out.append({"target": scan.name, "plate": i, "nodes": int(beyond.sum()),
                            "max_depth_mm": float(-gap[beyond].min() * 1e3)})
    return out


def _solve(problem, *, n_steps, warm=None, check_stability=False):
    """Newton solve; from ``warm`` positions in one step when given, cold with load steps if that fails."""
    from dataclasses import replace

    from ..mechanics import solve

    settings = solver_settings(check_stability=check_stability)
    if warm is not None:
        try:
            # No cut-backs: a smaller load factor from the full-load shape is
            # no nearer its equilibrium (the plates would be half-way back).
            # On the full compression phantom ten such cut-backs cost 134 s
            # before every fall-back to load steps.
            return solve(problem, n_steps=1, initial_positions=warm, settings=replace(settings, max_cutbacks=0),
                         check_initial_contact=False)
        except SolverError:
            log.info("warm start failed; solving with load steps")
    try:
        return solve(problem, n_steps=n_steps, settings=settings)
    except SolverError as exc:
        # Contact sets that cycle at a large increment settle at smaller ones.
        log.info("solve failed with %d load steps (%s); retrying with %d", n_steps, exc, 3 * n_steps)
        return solve(problem, n_steps=3 * n_steps, settings=settings)


def simulate(mesh, spec: ModelSpec, study, target, *, warm=None, n_steps: int = 6,
             details: dict | None = None) -> np.ndarray:
    """Target positions (m) of the mesh nodes; ``mesh`` is the source (imaged) configuration.

    With ``spec.loaded`` the unloaded state under the source gravity comes
    first and the target load acts on it; either way the returned nodal
    positions pair with ``mesh.nodes`` as reference, so source points map
    to the target by interpolation on ``mesh``.

    ``warm`` (target positions of a nearby model) starts Newton at the
    full load from there: a parameter change of a few percent converges in
    a few iterations. Path-dependent laws (frictional plates) and the
    unloaded state always solve with load steps.

    ``details``, when given, receives ``negative_eigenvalues`` of the
    converged state (:attr:`Solution.negative_eigenvalues`: more than 0
    is an unstable equilibrium).
    """
    from ..mechanics.inverse import unloaded_reference

    ref = mesh
    if spec.loaded:
        src = build_problem(mesh, spec, study.source, study.chest_wall)
        try:
            state = unloaded_reference(src, tolerance=2e-5, max_iterations=30, n_steps=3,
                                       settings=solver_settings())
        except SolverError as exc:
            best = exc.last_converged
            if best is None:
                raise
            log.warning("unloaded state not fully converged (best max error %.3g mm); using it",
                        best.max_error * 1e3)
            state = best
        ref = state.mesh
        warm = None
    prob = build_problem(ref, spec, target, study.chest_wall)
    if spec.plate_law == "frictional":
        # frictional plates: the path matters (a tied wall does not: its
        # springs hold the reference, wherever Newton starts)
        warm = None
    sol = _solve(prob, n_steps=n_steps, warm=warm, check_stability=details is not None)
    if details is not None:
        details["negative_eigenvalues"] = sol.negative_eigenvalues
    return np.asarray(sol.positions)
