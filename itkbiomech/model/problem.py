"""A study's scan as an FE problem: materials, chest-wall conditions and plates on a model mesh.

Units: the study in mm, degrees and SI stiffness; the problem in SI (m).
"""

from __future__ import annotations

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

__all__ = ["PLATE_CN", "build_problem", "supports_beyond_plates"]


#: Penalty normal stiffness of plates and tied walls (Pa/m); the thesis' CN = 50 MPa/m.
PLATE_CN = 5.0e7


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
    rot = {(t, p): r for t, p, r in spec.plate_rotation}
    for i, p in enumerate(scan.plates):
        normal = _rotate(p.normal, rot.get((scan.name, i), (0.0, 0.0, 0.0)))
        if spec.plate_law == "frictional":
            law = Frictional(cn=PLATE_CN, ct=spec.plate_ct, mu=spec.plate_mu, onset=1e-6)
        else:
            law = Frictionless(cn=PLATE_CN, onset=1e-6)
        plate_kw = {}
        if p.rotation_deg:
            plate_kw = {"pivot": tuple(np.asarray(p.pivot_mm) * MM), "axis": p.axis,
                        "rotation": float(np.deg2rad(p.rotation_deg))}
        contacts.append(Contact(RigidPlate(tuple(np.asarray(p.point_mm) * MM), tuple(normal),
                                           translation=tuple(np.asarray(p.travel_mm) * MM), **plate_kw),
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

