"""A study's scan as an FE problem: materials, chest-wall conditions and plates on a model mesh.

Units: the study in mm, degrees and SI stiffness; the problem in SI (m).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..errors import InputError
from ..mechanics import (
    Contact,
    Frictional,
    Frictionless,
    Gravity,
    Hyperelastic,
    NeoHookean,
    Problem,
    RigidPlate,
    Tied,
    TransverselyIsotropic,
    fixed,
)
from ..rotations import rotation_about_axis
from ..units import M_TO_MM, MM
from .chest_wall import chest_wall_faces, chest_wall_nodes, wall_master
from .spec import ModelSpec

__all__ = ["PLATE_CN", "build_problem", "plate_law", "plate_pose_axes", "support_nodes", "supports_beyond_plates"]


#: Penalty normal stiffness of plates and tied walls (Pa/m); the thesis' CN = 50 MPa/m.
PLATE_CN = 5.0e7
#: Onset (m) of the smooth normal law of a plate the body rests on (moving plates: 1e-6 m): the
#: plate pushes with cn onset ln 2 (3.5 kPa) at zero gap and lets go a few onsets away. Without it
#: the target solve on the unloaded reference of a body resting in its source scan (the resting face
#: lifted 0.05 mm where it was pressed) found the body unsupported and failed at 83 % of the load.
RESTING_ONSET = 1e-4


def _rotate(v, rot_deg):
    r = np.deg2rad(np.asarray(rot_deg, dtype=float))
    a = float(np.linalg.norm(r))
    if a == 0:
        return np.asarray(v, dtype=float)
    return rotation_about_axis(r / a, a) @ np.asarray(v, dtype=float)


def _materials(spec: ModelSpec):
    dens = dict(spec.density)
    out = {}
    anisotropic = spec.fibre is not None and spec.fibre_ratio > 0
    if anisotropic and (spec.ogden_alpha is not None or spec.laws):
        raise InputError("a model with fibres (anisotropy) and a law other than neo-Hookean (material_law, or a "
                         "tissue's law) is not supported: the fibre terms are neo-Hookean's")
    laws = {int(lab): (law, p) for lab, law, p in spec.laws}
    for lab, c1 in spec.c1:
        if spec.ogden_alpha is not None:
            a = spec.ogden_alpha          # mu alpha / 2 = 2 C1: the same small-strain shear modulus
            out[lab] = Hyperelastic(law="ogden", parameters=(4.0 * c1 / a, a), density=dens.get(lab, 1000.0))
        elif lab in laws:
            law, p = laws[lab]          # the study's law, scaled to the label's current C1
            out[lab] = Hyperelastic(law=law, parameters=p, density=dens.get(lab, 1000.0)).with_c1(c1)
        elif anisotropic:
            out[lab] = TransverselyIsotropic(c1=c1, c2=spec.fibre_ratio * c1, fibre=spec.fibre,
                                             density=dens.get(lab, 1000.0))
        else:
            out[lab] = NeoHookean(c1=c1, density=dens.get(lab, 1000.0))
    return out


def _chest_wall_bcs(mesh, chest_wall, spec):
    """Constraints and contacts that the chest wall contributes; ``mesh`` is where the wall's nodes are found."""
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


def build_problem(mesh, spec: ModelSpec, scan, chest_wall, *, wall_mesh=None) -> Problem:
    """The FE problem of one scan on ``mesh`` (its reference configuration).

    Parameters
    ----------
    mesh : Mesh
        The model mesh (m).
    spec : ModelSpec
        Materials per label, the chest-wall condition, the plate law and pose.
    scan : Scan
        The scan's gravity (m/s^2) and plates (mm, degrees).
    chest_wall : ChestWall or None
        The study's chest wall (mm); None for a body held by its plates alone.
    wall_mesh : Mesh, optional
        The same mesh in the configuration where its back lies on the wall
        (the imaged one) to find the wall's nodes and faces in; default
        ``mesh``. An unloaded reference on a tied curved wall has its back
        slid along the wall, and sliding along a convex surface leaves it
        (by several mm on a chest), so that the wall's nodes must be those
        of the image.
    """
    on_wall = mesh if wall_mesh is None else wall_mesh
    if on_wall.n_nodes != mesh.n_nodes:
        raise InputError(f"wall_mesh has {on_wall.n_nodes} nodes, the problem's mesh {mesh.n_nodes}")
    cons, contacts = _chest_wall_bcs(on_wall, chest_wall, spec)
    cons += _supports(on_wall, scan)
    rot = {(t, p): r for t, p, r in spec.plate_rotation}
    law = plate_law(spec, scan)
    for i, p in enumerate(scan.plates):
        normal = _rotate(p.normal, rot.get((scan.name, i), (0.0, 0.0, 0.0)))
        point = np.asarray(p.point_mm, float) * MM
        plate_law_ = law
        if p.rests:
            # the body lies on this plate: it touches the imaged mesh's lowest node, and its contact
            # sets in over RESTING_ONSET, so that an unloaded reference, whose resting face lies a
            # few hundredths of a mm off the plate, is still supported from the first iteration
            n = np.asarray(normal, float) / np.linalg.norm(normal)
            point = point + n * float(np.min((on_wall.nodes - point) @ n))
            plate_law_ = dataclasses.replace(law, onset=RESTING_ONSET)
        plate_kw = {}
        if p.rotation_deg:
            plate_kw = {"pivot": tuple(np.asarray(p.pivot_mm) * MM), "axis": p.axis,
                        "rotation": float(np.deg2rad(p.rotation_deg))}
        contacts.append(Contact(RigidPlate(tuple(point), tuple(normal),
                                           translation=tuple(np.asarray(p.travel_mm) * MM), **plate_kw),
                                plate_law_, slave="boundary", name=f"{scan.name} plate {i}"))
    loads = [Gravity(tuple(scan.gravity))] if any(g != 0 for g in scan.gravity) else []
    return Problem(mesh, _materials(spec), cons, loads, contacts=contacts)


def plate_pose_axes(plate) -> tuple:
    """``(yaw, tilt)``: the image axes about which a plate's misplacement is drawn (the ``plate_pose``
    effect) and first screened (the diagnosis' ``plate_pose`` candidate). Both are normal to the plate's
    normal axis; the yaw is not the plate's hinge (a pivoting plate's hinge error is its tilt)."""
    ax = int(np.argmax(np.abs(plate.normal)))
    others = [a for a in range(3) if a != ax]
    hinge = int(np.argmax(np.abs(plate.axis))) if plate.rotation_deg and plate.axis is not None else None
    yaw = next((a for a in reversed(others) if a != hinge), others[-1])
    return yaw, next(a for a in others if a != yaw)


def plate_law(spec: ModelSpec, scan):
    """The contact law of a scan's plates: the scan's own when it records frictional plates with a measured
    mu (and ct), else the model's (``spec.plate_law``, the diagnosis' candidate for plates recorded frictionless)."""
    if getattr(scan, "contact", None) == "frictional" and getattr(scan, "mu", None) is not None:
        ct = spec.plate_ct if scan.ct_pa_per_m is None else float(scan.ct_pa_per_m)
        return Frictional(cn=PLATE_CN, ct=ct, mu=float(scan.mu), onset=1e-6)
    if spec.plate_law == "frictional":
        return Frictional(cn=PLATE_CN, ct=spec.plate_ct, mu=spec.plate_mu, onset=1e-6)
    return Frictionless(cn=PLATE_CN, onset=1e-6)


def support_nodes(mesh, support) -> np.ndarray:
    """Indices of the mesh nodes (m) that a :class:`~itkbiomech.studies.folder.Support` (mm) holds.

    A planar support (a ``normal``): the surface nodes within 0.5 mm of its
    plane (and ``radius_mm`` of the point, if given, or the plane's node
    nearest the point where none is; the whole face at least 3). Otherwise
    every surface node within ``radius_mm`` of the point, or the nearest one where
    none is (``radius_mm`` 0); refused where the nearest node lies more than
    one element edge from the point (the point is off the body). Supports
    hold the surface only: an interior node held in place would pin the
    tissue around it.
    """
    p = np.asarray(support.point_mm, float) * MM
    surface = np.unique(mesh.boundary_faces())
    d = np.linalg.norm(mesh.nodes[surface] - p, axis=1)
    if support.normal is not None:
        n = np.asarray(support.normal, float) / np.linalg.norm(support.normal)
        on = np.abs((mesh.nodes[surface] - p) @ n) <= 0.5 * MM
        if support.radius_mm is not None:
            on &= d <= support.radius_mm * MM
        if support.radius_mm is not None and not on.any():
            # a disc smaller than the elements: the plane's node nearest its centre
            plane = np.abs((mesh.nodes[surface] - p) @ n) <= 0.5 * MM
            on = plane & (d == d[plane].min()) if plane.any() else plane
        if np.count_nonzero(on) < (1 if support.radius_mm is not None else 3):
            raise InputError(f"the support on the plane through {list(support.point_mm)} mm (normal "
                             f"{list(support.normal)}) holds {np.count_nonzero(on)} mesh nodes; it must lie on a "
                             "flat face of the body")
        return surface[on]
    nodes = surface[d <= support.radius_mm * MM]
    if nodes.size:
        return nodes
    i = int(np.argmin(d))
    d, i = d[i], int(surface[i])
    edge = float(np.max(np.ptp(mesh.nodes[mesh.elements[0]], axis=0)))
    if d > max(edge, support.radius_mm * MM):
        raise InputError(f"the support at {list(support.point_mm)} mm lies {d * M_TO_MM:.1f} mm from the nearest "
                         f"mesh node (more than an element, {edge * M_TO_MM:.1f} mm): it must lie on the body")
    return np.array([i], dtype=np.int64)


def _supports(mesh, scan):
    return [fixed(support_nodes(mesh, s), s.components) for s in getattr(scan, "supports", ())]


def supports_beyond_plates(mesh, spec: ModelSpec, study, *, tolerance_mm: float = 1.0) -> list:
    """Fixed chest-wall nodes that a target's plates pass by full load: a set-up without an exact solution.

    A node held in place beyond a plate's final position contradicts the
    contact: with exact contact no displacement field satisfies both. The
    penalty contact lets the held node stay beyond the plate (its contact
    force is a support reaction), and the elements next to it shear from
    the held node to the plate surface within one element, so the
    predictions near the wall's rim depend on the element size. The
    phantom in the compression device does this: its whole back is held on
    the wall, its back reaches 60 mm from the midline, and its AP plates
    close to 42 mm (small, 30 %) and 37.8 mm (full, 37 %) from it. Only a ``fixed`` wall holds
    nodes; a tied or frictionless wall lets them move.

    Parameters
    ----------
    mesh : Mesh
        The model mesh (m).
    spec : ModelSpec
    study : Study
        Its chest wall and targets' plates.
    tolerance_mm : float
        How far beyond a plate (mm) a held node must lie to count.

    Returns
    -------
    list of dict
        One entry per target plate that passes held nodes: ``target``,
        ``plate`` (index in the scan), ``nodes`` (how many) and
        ``max_depth_mm`` (the deepest one's distance beyond the plate).
    """
    if study.chest_wall is None or spec.chest_wall != "fixed":
        return []
    held = mesh.nodes[chest_wall_nodes(mesh, study.chest_wall)]
    out = []
    for scan in study.targets:
        plates = [c.master for c in build_problem(mesh, spec, scan, study.chest_wall).contacts
                  if isinstance(c.master, RigidPlate)]
        for i, plate in enumerate(plates):
            _, _, gap, over = plate.project(held, 1.0)
            beyond = over & (gap < -tolerance_mm * MM)
            if beyond.any():
                out.append({"target": scan.name, "plate": i, "nodes": int(beyond.sum()),
                            "max_depth_mm": float(-gap[beyond].min() * M_TO_MM)})
    return out

