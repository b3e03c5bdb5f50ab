"""The phantoms' independent truth: its mesh of the rendered body, and its agreement with the model's path
and a closed form on a set-up where both are exact."""

import dataclasses

import numpy as np
import pytest
from scipy.optimize import brentq

from itkbiomech.errors import InputError
from itkbiomech.itk_adapters import ImageGrid
from itkbiomech.mesh import Mesh
from itkbiomech.mesh.cells import TET10
from itkbiomech.mesh.generators import box_mesh, quadratic_tetrahedra, tetrahedralize
from itkbiomech.model import baseline_spec, simulate
from itkbiomech.studies.folder import Plate, Scan, Study, Support, Tissue
from itkbiomech.studies.truth import body_tetrahedra, flat_faces, solve_truth, truth_problem

C1 = 1000.0
BOX_MM = (48.0, 40.0, 32.0)          # x (the back at x = 0), y, z (the plates' normal)
TRAVEL_MM = 3.2                       # the top plate's travel: 10 % of the height


def _box_study(tmp_path, travel=TRAVEL_MM):
    """A box on a resting lower plate, pressed by a frictionless top plate, its back held along x and
    the back's centre node along y: the homogeneous uniaxial compression solves it exactly."""
    X, Y, Z = BOX_MM
    lower = Plate((X / 2, Y / 2, 0.0), (0.0, 0.0, 1.0), rests=True)
    top = Plate((X / 2, Y / 2, Z + 1.0), (0.0, 0.0, -1.0), (0.0, 0.0, -(travel + 1.0)))
    supports = (Support((0.0, Y / 2, Z / 2), "x", None, (1.0, 0.0, 0.0)), Support((0.0, Y / 2, Z / 2), "y", 0.0))
    source = Scan("source", "source.nii.gz", (0.0, 0.0, 0.0), plates=(lower,), contact="frictionless",
                  loaded=False, supports=supports)
    cc = Scan("cc", "cc.nii.gz", (0.0, 0.0, 0.0), plates=(top, lower), contact="frictionless", supports=supports)
    return Study(tmp_path, "box", "compression", source, (cc,), (Tissue("bulk", 1, C1, 1000.0),))


def _closed_form(nodes_m, travel=TRAVEL_MM):
    """Uniaxial compression of the box (W = C1 (J^-2/3 I1 - 3) + kappa/2 (J - 1)^2, kappa = 1000 C1):
    stretch l along z, a across (traction-free sides: 2 C1 J^-5/3 (a^2 - I1/3) + kappa (J - 1) = 0), from
    the back (x = 0), the back's centre line (y = Y/2) and the lower plate (z = 0); and the plate force."""
    X, Y, Z = BOX_MM
    lam = (Z - travel) / Z
    kappa = 1000.0 * C1

    def sigma(a):
        J = a * a * lam
        i1 = 2 * a * a + lam * lam
        return (2 * C1 * J ** (-5 / 3) * (a * a - i1 / 3) + kappa * (J - 1),
                2 * C1 * J ** (-5 / 3) * (lam * lam - i1 / 3) + kappa * (J - 1))

    a = brentq(lambda v: sigma(v)[0], 1.0, 1.5)
    p = nodes_m * 1e3
    x = np.stack([p[:, 0] * a, Y / 2 + (p[:, 1] - Y / 2) * a, p[:, 2] * lam], axis=1)
    force = -sigma(a)[1] * (a * X) * (a * Y) * 1e-6               # N, compressive: the current area's
    return x, force


def test_the_independent_path_and_the_models_agree_with_the_closed_form(tmp_path):
    """Both paths, each with its own element and contact treatment, reproduce the exact homogeneous
    compression of a box: the truth's (tet10, augmented Lagrangian) to its 0.01 mm gap, the model's (hex8,
    penalty plates) to the few tenths of a mm that its resting plate's smooth onset lifts the body."""
    study = _box_study(tmp_path)
    spec = baseline_spec(study)
    target = study.targets[0]
    hexes = box_mesh((6, 4, 4), tuple(v * 1e-3 for v in BOX_MM))
    hexes = dataclasses.replace(hexes, surfaces={**hexes.surfaces, "boundary": hexes.boundary_faces()})
    tets = quadratic_tetrahedra(tetrahedralize(box_mesh((6, 4, 4), tuple(v * 1e-3 for v in BOX_MM))))
    details_t, details_m = {}, {}
    x_truth = solve_truth(tets, spec, study, target, details=details_t)
    x_model = simulate(hexes, spec, study, target, details=details_m)
    exact_t, force = _closed_form(tets.nodes)
    exact_m, _ = _closed_form(hexes.nodes)
    err_t = np.abs(x_truth * 1e3 - exact_t)
    err_m = np.abs(x_model * 1e3 - exact_m)
    assert err_t.max() < 0.02, err_t.max(axis=0)
    assert details_t["max_penetration_mm"] <= 0.011
    # the model's resting plate pushes with 3.5 kPa at zero gap (onset 0.1 mm): at this box's 1.3 kPa the
    # body floats 0.23 mm over it
    assert err_m.max() < 0.4, err_m.max(axis=0)
    assert np.abs(x_model * 1e3 - exact_m)[hexes.nodes[:, 2] == 0.0, 2].min() > 0.05    # lifted, not pressed
    # the top plate's force, the closed form's: the truth's to its gaps (0.01 mm at each plate, 0.3 % each
    # of the 3.2 mm travel), the model's to its penalty and cushion
    assert details_t["plate_forces_n"][0] == pytest.approx(force, rel=6e-3)
    # the model's body, lifted by its resting plate's cushion (0.23 mm here) under a top plate that comes
    # down as far, is squeezed 0.2 mm more: 7 % more force at this 3.2 mm travel
    assert details_m["plate_forces_n"][0] == pytest.approx(force, rel=0.08)
    assert details_t["negative_eigenvalues"] == 0


def test_the_truth_reads_the_plate_pose_and_friction_from_the_records(tmp_path):
    """The truth's problem is built from the study's records and the truth spec: a rotated top plate's
    normal, a scan's own friction, resting plates on the lowest node, supports on their faces."""
    study = _box_study(tmp_path)
    tets = quadratic_tetrahedra(tetrahedralize(box_mesh((3, 2, 2), tuple(v * 1e-3 for v in BOX_MM))))
    spec = baseline_spec(study).with_plate_rotation("cc", 0, (5.0, 0.0, 0.0))
    prob = truth_problem(tets, spec, study, study.targets[0])
    top, lower = (c for c in prob.contacts)
    n = np.asarray(top.master.normal)
    assert np.degrees(np.arccos(-n[2])) == pytest.approx(5.0)
    assert np.asarray(lower.master.point)[2] == pytest.approx(0.0) and top.augmented_tolerance == pytest.approx(1e-5)
    held_x = prob.constraints[0]
    assert np.allclose(tets.nodes[held_x.nodes, 0], 0.0) and len(held_x.nodes) > 3
    # every face node, mid-edge ones included, is a slave of the plates
    slaves = np.unique(top.slave)
    assert set(slaves) == set(tets.boundary_nodes())
    friction = Scan("ap", "ap.nii.gz", plates=study.targets[0].plates, contact="frictional", mu=0.95,
                    ct_pa_per_m=2.9e4)
    law = truth_problem(tets, baseline_spec(study), study, friction).contacts[0].law
    assert (law.mu, law.ct) == (0.95, 2.9e4)


def _ellipsoid_labels(h=1.0, semi=(30.0, 22.0, 16.0), cut_z=-10.0):
    """A half-ellipsoid (x >= 0) cut flat at z = cut_z, rendered on a grid of h mm, with a stiff sphere."""
    lo = np.array([-4.0, -26.0, -20.0])
    n = np.round((np.array([36.0, 26.0, 20.0]) - lo) / h).astype(int)
    grid = ImageGrid(tuple(int(v) for v in n), np.full(3, h), lo + 0.5 * h, np.eye(3))
    ax = [grid.origin[i] + h * np.arange(grid.size[i]) for i in range(3)]
    Z, Y, X = np.meshgrid(ax[2], ax[1], ax[0], indexing="ij")
    body = ((X / semi[0]) ** 2 + (Y / semi[1]) ** 2 + (Z / semi[2]) ** 2 <= 1) & (X >= 0) & (Z >= cut_z)
    lab = body.astype(np.uint8)
    lab[body & ((X - 12) ** 2 + Y ** 2 + Z ** 2 <= 6.0 ** 2)] = 2
    return lab, grid


def test_the_tetrahedral_mesh_follows_the_rendered_body():
    """Quadratic tetrahedra, none inverted; the boundary on the body's surface (the analytic
    half-ellipsoid's volume, less its cut cap, to 3 %); the flat faces flat; the stiff sphere's labels
    at its Gauss points."""
    lab, grid = _ellipsoid_labels()
    planes = [((0.0, 0.0, 0.0), (1.0, 0.0, 0.0)), ((0.0, 0.0, -10.0), (0.0, 0.0, 1.0))]
    mesh = body_tetrahedra(lab, grid, 5.0, planes=planes)
    assert mesh.cell == "tetra10" and mesh.tissue_labels == (1, 2)
    vol = _volume(mesh)
    assert vol.min() > 0
    # the analytic body: the half-ellipsoid less the cap below z = -10 mm
    a, b, c = 30.0, 22.0, 16.0
    zc = -10.0
    # half of the ellipsoid's cap below z = zc: pi a b / 2 * integral_{-c}^{zc} (1 - z^2/c^2) dz
    cap = 0.5 * np.pi * a * b * ((zc + c) - (zc ** 3 + c ** 3) / (3 * c ** 2))
    exact = 2.0 / 3.0 * np.pi * a * b * c - cap
    assert vol.sum() * 1e9 == pytest.approx(exact, rel=0.03)
    x = mesh.nodes * 1e3
    surf = mesh.boundary_nodes()
    # the cut face, inside its rim (the rim's nodes belong to the curved surface as much as to the plane)
    k = np.sqrt(1.0 - (zc / c) ** 2)
    inner = (x[surf, 0] / (a * k)) ** 2 + (x[surf, 1] / (b * k)) ** 2 < 0.8
    flat = surf[(np.abs(x[surf, 2] - zc) < 0.6) & inner]
    assert len(flat) > 10 and np.abs(x[flat, 2] - zc).max() < 1e-9
    stiff = mesh.gauss_fractions[:, :, 1] > 0.5
    assert 0 < stiff.sum() and stiff.sum() < mesh.gauss_fractions[:, :, 0].size / 4
    with pytest.raises(InputError, match="edge_mm"):
        body_tetrahedra(lab, grid, 0.0)
    with pytest.raises(InputError, match="no body"):
        body_tetrahedra(np.zeros_like(lab), grid, 5.0)


def _volume(mesh: Mesh) -> np.ndarray:
    """Each tet10's volume (m^3) by its Gauss rule (exact for the quadratic map's Jacobian)."""
    d = TET10.shape_gradients(TET10.gauss_points)
    det = np.linalg.det(np.einsum("eni,gnj->egij", mesh.nodes[mesh.elements], d))
    assert det.min() > 0
    return det @ TET10.gauss_weights


def test_flat_faces_are_the_recorded_resting_plates_and_planar_supports(tmp_path):
    study = _box_study(tmp_path)
    faces = flat_faces(study)
    assert ((24.0, 20.0, 0.0), (0.0, 0.0, 1.0)) in faces
    assert ((0.0, 20.0, 16.0), (1.0, 0.0, 0.0)) in faces


def test_a_phantom_spec_names_its_truth_method():
    """``PhantomSpec.truth`` is one of the methods; the independent one refuses a rib-surface chest wall."""
    from itkbiomech.studies.phantoms import PhantomSpec
    from itkbiomech.studies.truth import TRUTH_METHODS

    assert PhantomSpec().truth == "model" and PhantomSpec(truth="independent").truth in TRUTH_METHODS
    with pytest.raises(InputError, match="truth must be one of"):
        PhantomSpec(truth="febio")
    with pytest.raises(InputError, match="plane chest wall"):
        PhantomSpec(kind="chest-wall", wall="ribs", truth="independent")
