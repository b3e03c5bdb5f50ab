"""A phantom truth that shares no set-up code with the model it tests.

The diagnosis' model meshes a study's source labels with voxel-block
hexahedra (Q1/P0), places penalty plates with a smooth onset, and builds
every scan's problem in :func:`itkbiomech.model.build_problem`. A digital
phantom whose "measured" shapes came from that same path would hide a
set-up bug: a plate moved the wrong way, a support on the wrong face, a
gravity sign, all cancel between truth and model. This module computes the
truth another way, from what ``study.toml`` records:

* **another mesh and element**: quadratic tetrahedra with a constant
  element pressure (P2/P0, :data:`~itkbiomech.mesh.cells.TET10`) on a
  conforming tetrahedral mesh of the rendered body, a Kuhn-split lattice
  whose boundary nodes are moved onto the zero level of the body's signed
  distance (computed here from the fine labels), the tissue of each Gauss
  point read from the labels at that point;
* **another contact treatment**: hard plates (no onset) whose normal
  gap is closed to :data:`AUGMENTED_TOLERANCE_MM` by augmented-Lagrangian
  updates, on the boundary's 6-node faces split into four 3-node facets (so
  that the mid-edge nodes are slaves too);
* **its own reading of the set-up**: plates, their pose and law, resting
  plates, supports, the chest wall and gravity from the
  :class:`~itkbiomech.studies.folder.Scan` records, with the hidden effect's
  parameters from the truth :class:`~itkbiomech.model.ModelSpec`.

Only the mechanics core (materials, assembly, Newton) is shared: those are
verified against closed forms, published values and other solvers on
their own (``itkbiomech verify``).

Units: the study in mm and degrees, the problem in SI (m).
"""

from __future__ import annotations

import logging

import numpy as np
from scipy import ndimage

from ..errors import InputError, MeshError, SolverError
from ..mechanics import (
    Contact,
    Frictional,
    Frictionless,
    Gravity,
    Hyperelastic,
    NeoHookean,
    NewtonSettings,
    Problem,
    RigidPlate,
    Tied,
    TransverselyIsotropic,
    fixed,
    solve,
)
from ..mesh import Mesh
from ..mesh.cells import TET10
from ..mesh.generators import box_mesh, quadratic_tetrahedra, tetrahedralize
from ..rotations import rotation_about_axis
from ..units import M_TO_MM, MM

__all__ = ["AUGMENTED_TOLERANCE_MM", "TRUTH_CN", "TRUTH_METHODS", "body_tetrahedra", "flat_faces",
           "truth_problem", "solve_truth"]

log = logging.getLogger(__name__)

#: How a phantom's truth is computed: ``"independent"`` (this module) or ``"model"`` (the model's
#: own mesh generator, problem builder and solve on a finer hexahedral mesh).
TRUTH_METHODS = ("independent", "model")
#: Largest penetration (mm) of a plate that the augmented-Lagrangian updates leave.
AUGMENTED_TOLERANCE_MM = 0.01
#: Penalty of the augmented-Lagrangian contact (Pa/m); the updates, not it, set the final gap.
TRUTH_CN = 5.0e7
#: Onset (m) of the normal law: a micrometre of smoothing keeps Newton's open/closed set from
#: cycling (a hard law stalled at a relative residual of 1e-4 at 71 % of the small twin's CC load).
TRUTH_ONSET = 1e-6
#: How far (mm) a boundary node may lie off a recorded flat face to be put onto it.
FLAT_FACE_MM = 0.6


def _signed_distance(labels, grid, smoothing_voxels=1.0):
    """The body's signed distance (mm, negative inside) on the label grid and its gradient there."""
    inside = np.asarray(labels) > 0
    if not inside.any():
        raise InputError("the labels hold no body (every voxel is 0)")
    sp = np.asarray(grid.spacing, float)[::-1]              # numpy order (z, y, x)
    # distances between voxel centres; the surface lies half a voxel from the last inside centre
    d_out = ndimage.distance_transform_edt(inside, sampling=sp)
    d_in = ndimage.distance_transform_edt(~inside, sampling=sp)
    half = 0.5 * float(np.min(sp))
    phi = np.where(inside, -(d_out - half), d_in - half)
    if smoothing_voxels:
        phi = ndimage.gaussian_filter(phi, smoothing_voxels)
    grad = np.stack(np.gradient(phi, *sp), axis=0)          # d/dz, d/dy, d/dx

    def sample(points_mm):
        ijk = grid.physical_to_index(points_mm)              # (i, j, k): x index first
        coords = ijk[:, ::-1].T
        val = ndimage.map_coordinates(phi, coords, order=1, mode="nearest")
        g = np.stack([ndimage.map_coordinates(grad[a], coords, order=1, mode="nearest") for a in range(3)], 1)
        return val, g[:, ::-1]                               # gradient in (x, y, z)

    return sample


def _tet_volumes(x, tets):
    a = x[tets]
    return np.einsum("ij,ij->i", np.cross(a[:, 1] - a[:, 0], a[:, 2] - a[:, 0]), a[:, 3] - a[:, 0]) / 6.0


def body_tetrahedra(labels, grid, edge_mm: float, *, planes=(), snap_iterations: int = 4) -> Mesh:
    """A conforming quadratic tetrahedral mesh (tet10, m) of the body that ``labels`` render.

    A lattice of cubes of about ``edge_mm`` spans the body's bounding box
    (its faces on the box's faces, so that flat faces of the body there are
    lattice planes); the cubes whose centre lies inside the body are each
    split into six tetrahedra, the boundary's corner nodes are moved onto
    the zero level of the body's signed distance (moves that would flatten
    or invert a tetrahedron halved), nodes within :data:`FLAT_FACE_MM` of a
    plane of ``planes`` put onto it, and mid-edge nodes added, those of the
    boundary on the surface too (curved faces). Each Gauss
    point takes the tissue label of the voxel it lies in (the nearest tissue
    where it lies just outside the body).

    Parameters
    ----------
    labels : (nz, ny, nx) int array
        Tissue labels (0 outside the body) on ``grid``.
    grid : ImageGrid
        The labels' grid (mm, axis-aligned).
    edge_mm : float
        Lattice edge (mm); the tetrahedra's edges are this and up to sqrt(3) of it.
    planes : sequence of (point_mm, normal)
        Flat faces of the body (the recorded resting plates and planar supports).
    snap_iterations : int
        Projection steps of the boundary nodes onto the surface.
    """
    if not (np.isfinite(edge_mm) and edge_mm > 0):
        raise InputError(f"edge_mm must be a positive length in mm, got {edge_mm!r}")
    if not np.allclose(grid.direction, np.eye(3)):
        raise InputError("body_tetrahedra needs an axis-aligned label grid (identity direction)")
    labels = np.asarray(labels)
    if labels.shape != grid.shape:
        raise InputError(f"labels have shape {labels.shape}, the grid {grid.shape}")
    phi = _signed_distance(labels, grid)
    inside = labels > 0
    idx = np.argwhere(inside)[:, ::-1]                     # (i, j, k)
    h = np.asarray(grid.spacing, float)
    lo = grid.index_to_physical_points(idx.min(axis=0)[None])[0] - 0.5 * h
    hi = grid.index_to_physical_points(idx.max(axis=0)[None])[0] + 0.5 * h
    n = np.maximum(1, np.round((hi - lo) / edge_mm).astype(int))
    lattice = box_mesh(tuple(int(v) for v in n), tuple(hi - lo), tuple(lo))        # mm here
    centres = lattice.nodes[lattice.elements].mean(axis=1)
    keep = phi(centres)[0] < 0
    if np.count_nonzero(keep) < 1:
        raise MeshError(f"no lattice cube of {edge_mm} mm has its centre in the body; choose a smaller edge")
    tets = tetrahedralize(Mesh(lattice.nodes, lattice.elements[keep], "hexahedron")).elements
    used, tets = np.unique(tets, return_inverse=True)
    tets = tets.reshape(-1, 4)
    x0 = lattice.nodes[used]
    mesh4 = Mesh(x0, tets, "tetra")
    surf = np.unique(mesh4.boundary_faces())
    x = x0.copy()
    limit = 0.75 * float(np.min((hi - lo) / n))
    for _ in range(snap_iterations):
        _project(x, x0, surf, phi, 1, limit)
    _onto_planes(x, surf, planes)
    # no tetrahedron may lose more than 80 % of its lattice volume to the snapping
    v0 = _tet_volumes(x0, tets)
    for _ in range(30):
        bad = _tet_volumes(x, tets) < 0.2 * v0
        if not bad.any():
            break
        nodes = np.unique(tets[bad])
        x[nodes] = 0.5 * (x[nodes] + x0[nodes])
    else:
        # still flattened after 30 halvings: those tetrahedra's nodes go back to the lattice
        nodes = np.unique(tets[_tet_volumes(x, tets) < 0.2 * v0])
        x[nodes] = x0[nodes]
    if np.any(_tet_volumes(x, tets) <= 0):
        raise MeshError("the snapped tetrahedral mesh has inverted elements")
    mesh10 = quadratic_tetrahedra(Mesh(x * MM, tets, "tetra"))
    mesh10 = _curved_boundary(mesh10, phi, limit, planes)
    # the tissue at each Gauss point: the voxel's label, the nearest tissue's just outside the body
    near = ndimage.distance_transform_edt(~inside, return_distances=False, return_indices=True)
    filled = labels[tuple(near)]
    N = TET10.shape(TET10.gauss_points)                             # (g, 10)
    gp = np.einsum("gn,enk->egk", N, mesh10.nodes[mesh10.elements]) * M_TO_MM
    ijk = np.rint(grid.physical_to_index(gp.reshape(-1, 3))).astype(int)
    ijk = np.clip(ijk, 0, np.asarray(grid.size) - 1)
    lab = filled[ijk[:, 2], ijk[:, 1], ijk[:, 0]].reshape(gp.shape[:2])
    tissues = tuple(int(v) for v in np.unique(labels[inside]))
    fractions = (lab[:, :, None] == np.asarray(tissues)[None, None, :]).astype(float)
    majority = np.asarray(tissues)[np.argmax(fractions.sum(axis=1), axis=1)]
    return Mesh(mesh10.nodes, mesh10.elements, "tetra10", element_labels=majority, tissue_labels=tissues,
                gauss_fractions=fractions)


def _project(x, x0, nodes, phi, iterations, limit_mm):
    """Move ``x[nodes]`` (mm, in place) onto the zero level of ``phi`` by Newton steps along its
    gradient, each node's total move from ``x0`` capped at ``limit_mm``."""
    for _ in range(iterations):
        val, g = phi(x[nodes])
        g2 = np.maximum(np.einsum("ij,ij->i", g, g), 1e-12)
        x[nodes] -= (val / g2)[:, None] * g
    move = x[nodes] - x0[nodes]
    L = np.linalg.norm(move, axis=1)
    over = L > limit_mm
    x[nodes[over]] = x0[nodes[over]] + move[over] * (limit_mm / L[over])[:, None]


def _onto_planes(x, nodes, planes):
    """Put the ``nodes`` within :data:`FLAT_FACE_MM` of a plane ``(point_mm, normal)`` onto it (in place)."""
    for point, normal in planes:
        nrm = np.asarray(normal, float) / np.linalg.norm(normal)
        d = (x[nodes] - np.asarray(point, float)) @ nrm
        on = np.abs(d) <= FLAT_FACE_MM
        x[nodes[on]] -= d[on, None] * nrm


def _gauss_jacobians(nodes_m, elements):
    """det(dX/dxi) at each tet10 Gauss point, (n_el, n_gauss)."""
    d = TET10.shape_gradients(TET10.gauss_points)                   # (g, 10, 3)
    return np.linalg.det(np.einsum("eni,gnj->egij", nodes_m[elements], d))


def _curved_boundary(mesh: Mesh, phi, limit_mm, planes=(), iterations: int = 3) -> Mesh:
    """The boundary's mid-edge nodes moved onto the surface too (curved faces; straight chords lose
    h^2 / 8R of depth), those near a flat face put back on its plane, each element's move undone
    where a Gauss point's Jacobian would fall under a fifth of its straight value."""
    x = mesh.nodes * M_TO_MM
    mids = np.setdiff1d(mesh.boundary_nodes(), np.unique(mesh.elements[:, :4]))
    x0 = x.copy()
    _project(x, x0, mids, phi, iterations, 0.5 * limit_mm)
    _onto_planes(x, mids, planes)
    j0 = _gauss_jacobians(x0, mesh.elements).min(axis=1)
    for _ in range(10):
        bad = _gauss_jacobians(x, mesh.elements).min(axis=1) < 0.2 * j0
        if not bad.any():
            break
        nodes = np.intersect1d(np.unique(mesh.elements[bad]), mids)
        x[nodes] = x0[nodes]
    return Mesh(x * MM, mesh.elements, mesh.cell, element_labels=mesh.element_labels, node_sets=mesh.node_sets)


def _boundary_facets(mesh: Mesh) -> np.ndarray:
    """The boundary's 6-node faces split into four 3-node facets (outward), so every face node is a slave."""
    ct = mesh.cell_type
    faces = np.concatenate([ct.faces, ct.face_mid_nodes], axis=1)     # corners a b c, mids ab bc ca
    allf = mesh.elements[:, faces].reshape(-1, 6)
    key = np.sort(allf[:, :3], axis=1)
    _, inv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    f = allf[counts[inv.ravel()] == 1]
    a, b, c, ab, bc, ca = f.T
    return np.concatenate([np.stack(t, axis=1) for t in ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))])


def flat_faces(study) -> list:
    """The flat faces a study's records imply (mm): each resting plate's plane and each planar support's."""
    out = []
    for scan in (study.source,) + tuple(study.targets):
        for p in scan.plates:
            if p.rests:
                out.append((tuple(p.point_mm), tuple(p.normal)))
        for s in scan.supports:
            if s.normal is not None:
                out.append((tuple(s.point_mm), tuple(s.normal)))
    return out


def _materials(spec, mesh):
    """The truth's material per tissue label, from the truth spec's parameters."""
    dens = dict(spec.density)
    laws = {int(lab): (law, p) for lab, law, p in spec.laws}
    c1 = dict(spec.c1)
    out = {}
    for lab in mesh.tissue_labels:
        if lab not in c1:
            raise InputError(f"the truth model has no C1 for tissue label {lab} (it has {sorted(c1)})")
        rho = dens.get(lab, 1000.0)
        if spec.ogden_alpha is not None:
            # one-term Ogden with the same small-strain shear modulus: mu alpha / 2 = 2 C1
            out[lab] = Hyperelastic(law="ogden", parameters=(4.0 * c1[lab] / spec.ogden_alpha, spec.ogden_alpha),
                                    density=rho)
        elif lab in laws:
            out[lab] = Hyperelastic(law=laws[lab][0], parameters=laws[lab][1], density=rho).with_c1(c1[lab])
        elif spec.fibre is not None and spec.fibre_ratio > 0:
            out[lab] = TransverselyIsotropic(c1=c1[lab], c2=spec.fibre_ratio * c1[lab], fibre=spec.fibre, density=rho)
        else:
            out[lab] = NeoHookean(c1=c1[lab], density=rho)
    return out


def _surface_nodes_on(mesh, point_mm, normal, radius_mm, what):
    """Boundary nodes (mid-edge ones included) on a plane (0.5 mm), within ``radius_mm`` of the point."""
    surf = mesh.boundary_nodes()
    x = mesh.nodes[surf] * M_TO_MM
    p = np.asarray(point_mm, float)
    d = np.linalg.norm(x - p, axis=1)
    if normal is None:
        on = d <= (radius_mm or 0.0)
        if not on.any():
            on = d == d.min()
    else:
        nrm = np.asarray(normal, float) / np.linalg.norm(normal)
        on = np.abs((x - p) @ nrm) <= 0.5
        if radius_mm is not None:
            disc = on & (d <= radius_mm)
            on = disc if disc.any() else on & (d == d[on].min()) if on.any() else on
    if not on.any():
        raise InputError(f"{what} holds no node of the truth mesh: it must lie on the body's surface")
    return surf[on]


def _rotated(v, rot_deg):
    r = np.deg2rad(np.asarray(rot_deg, float))
    a = float(np.linalg.norm(r))
    return np.asarray(v, float) if a == 0 else rotation_about_axis(r / a, a) @ np.asarray(v, float)


def _plate_law(spec, scan):
    """Frictional where the scan records its plates' friction or the truth has friction, else frictionless."""
    if scan.contact == "frictional" and scan.mu is not None:
        ct = spec.plate_ct if scan.ct_pa_per_m is None else scan.ct_pa_per_m
        return Frictional(cn=TRUTH_CN, ct=float(ct), mu=float(scan.mu), onset=TRUTH_ONSET)
    if spec.plate_law == "frictional":
        return Frictional(cn=TRUTH_CN, ct=float(spec.plate_ct), mu=float(spec.plate_mu), onset=TRUTH_ONSET)
    return Frictionless(cn=TRUTH_CN, onset=TRUTH_ONSET)


def truth_problem(mesh: Mesh, spec, study, scan) -> Problem:
    """The truth's FE problem of one scan, read from the study's records (see the module).

    Parameters
    ----------
    mesh : Mesh
        The truth mesh (m; :func:`body_tetrahedra`), in the source (imaged) shape.
    spec : ModelSpec
        The truth's materials and hidden effect: C1 per label, density,
        fibres, Ogden exponent, the plates' law and pose.
    study : Study
        Its chest wall (a plane only).
    scan : Scan
        Gravity, plates (mm, degrees; ``rests``: placed on the body's lowest
        node along its normal) and supports.
    """
    facets = _boundary_facets(mesh)
    tol = AUGMENTED_TOLERANCE_MM * MM
    cons, contacts = [], []
    wall = study.chest_wall
    if wall is not None:
        if wall.surface is not None:
            raise InputError(f"the independent truth takes a plane chest wall; this study's is the surface "
                             f"{wall.surface} (use the model's truth)")
        nodes = _surface_nodes_on(mesh, wall.point_mm, wall.normal, None, "the chest wall")
        if spec.chest_wall == "fixed":
            cons.append(fixed(nodes))
        elif spec.chest_wall == "tied":
            on = np.isin(facets, nodes).all(axis=1)
            contacts.append(Contact(RigidPlate(tuple(np.asarray(wall.point_mm) * MM), tuple(wall.normal)),
                                    Tied(cn=TRUTH_CN, ct=float(spec.chest_wall_ct)), slave=facets[on],
                                    augmented_tolerance=tol, name="chest wall"))
        else:
            raise InputError(f"the independent truth takes a fixed or tied chest wall, not {spec.chest_wall!r}")
    for s in scan.supports:
        cons.append(fixed(_surface_nodes_on(mesh, s.point_mm, s.normal, s.radius_mm,
                                            f"the support at {list(s.point_mm)} mm"), s.components))
    rot = {(t, i): r for t, i, r in spec.plate_rotation}
    law = _plate_law(spec, scan)
    for i, p in enumerate(scan.plates):
        normal = _rotated(p.normal, rot.get((scan.name, i), (0.0, 0.0, 0.0)))
        normal = normal / np.linalg.norm(normal)
        point = np.asarray(p.point_mm, float) * MM
        if p.rests:
            point = point + normal * float(np.min((mesh.nodes - point) @ normal))
        kw = {}
        if p.rotation_deg:
            kw = dict(pivot=tuple(np.asarray(p.pivot_mm, float) * MM), axis=tuple(p.axis),
                      rotation=float(np.deg2rad(p.rotation_deg)))
        contacts.append(Contact(RigidPlate(tuple(point), tuple(normal), translation=tuple(np.asarray(p.travel_mm) * MM),
                                           **kw), law, slave=facets, augmented_tolerance=tol,
                                name=f"{scan.name} plate {i}"))
    loads = [Gravity(tuple(float(g) for g in scan.gravity))] if any(g != 0 for g in scan.gravity) else []
    return Problem(mesh, _materials(spec, mesh), cons, loads, contacts=contacts)


def solve_truth(mesh: Mesh, spec, study, scan, *, n_steps: int = 6, details: dict | None = None) -> np.ndarray:
    """The truth's positions (m, (n_nodes, 3)) of ``mesh`` under ``scan``'s loads, from ``mesh.nodes``.

    Newton with ``n_steps`` load steps (tripled once if that fails), the
    stability of the converged state counted. ``details`` receives
    ``negative_eigenvalues``, ``plate_forces_n`` (each plate's normal force
    on the body at full load, N), ``max_penetration_mm`` and
    ``newton_iterations``.
    """
    problem = truth_problem(mesh, spec, study, scan)
    # the intermediate load steps need only start the next one (ignored with frictional plates, whose
    # path is part of the answer), and the secant predictor starts each from the last two: on the small
    # twin's CC target 105 Newton corrections instead of 187, 61 s instead of 94 s (the end states
    # 0.14 mm apart along the weakly held roll about x, both at the relative residual 1e-5)
    settings = NewtonSettings(rtol=1e-5, check_stability=True, intermediate_rtol=1e-3, extrapolate=True)
    try:
        sol = solve(problem, n_steps=n_steps, settings=settings)
    except SolverError as exc:
        log.info("truth solve failed with %d load steps (%s); retrying with %d", n_steps, exc, 3 * n_steps)
        sol = solve(problem, n_steps=3 * n_steps, settings=settings)
    if details is not None:
        gaps = [np.min(sol.contact[c.name]["gap"]) for c in problem.contacts
                if isinstance(c.master, RigidPlate) and c.name != "chest wall"
                and np.size(sol.contact.get(c.name, {}).get("gap", ()))]
        details.update(
            negative_eigenvalues=sol.negative_eigenvalues,
            plate_forces_n=[float(np.sum(sol.contact.get(f"{scan.name} plate {i}", {}).get("normal_force", 0.0)))
                            for i in range(len(scan.plates))],
            max_penetration_mm=float(max([0.0] + [-g * M_TO_MM for g in gaps])),
            newton_iterations=int(sum(st.corrections for st in sol.steps)))
    return np.asarray(sol.positions)
