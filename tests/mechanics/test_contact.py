"""Contact: tangent consistency, the verification cases, and bad input."""

import math
import warnings

import meshio
import numpy as np
import pytest

from itkbiomech import Gravity, InputError, MaterialError, NeoHookean, Problem, SolverError, fixed, solve
from itkbiomech.mechanics.contact import Contact, ContactState, Frictional, Frictionless, RigidPlate, Tied
from itkbiomech.mesh.generators import box_mesh
from itkbiomech.mesh.generators import box_mesh as bm
from itkbiomech.results import write_solution
from itkbiomech.verification import contact as vc


@pytest.mark.parametrize("law", [Frictionless(10.0), Frictionless(10.0, onset=0.01),
                                 Frictional(10.0, 7.0, 0.3), Frictional(10.0, 7.0, 5.0),
                                 Tied(10.0, 7.0)])
def test_contact_tangent_matches_finite_differences(assert_contact_tangent, law):
    """The 3x3 blocks are -d(contact force)/dx, stick, slip and tied alike, on a
    moving (translated and rotated) plate."""
    mesh = box_mesh((2, 2, 1), (1.0, 1.0, 0.5))
    plate = RigidPlate((0, 0, 0.01), (0, 0, 1), translation=(0.05, 0.02, 0.03),
                       pivot=(0, 0, 0), axis=(0, 1, 0), rotation=0.1)
    st = ContactState(Contact(plate, law, slave="zmin"), mesh, mesh.nodes.ravel())
    x = mesh.nodes.ravel() + 0.03 * np.random.default_rng(0).standard_normal(mesh.nodes.size)
    assert_contact_tangent(st, x, 0.7, h=1e-7, atol=1e-7)


def test_frictionless_plates_uniaxial_compression():
    """A block squeezed between frictionless plates is in homogeneous uniaxial
    compression: the plate force equals 2 C1 (l - l^-2) A with l = 0.7
    (both plates augmented to a negligible penetration)."""
    L, lam = 0.02, 0.7
    mesh = box_mesh((3, 3, 3), (L, L, L))
    law = Frictionless(1e8)
    bottom = Contact(RigidPlate((0, 0, 0), (0, 0, 1)), law, slave="zmin", name="bottom",
                     augmented_tolerance=1e-8)
    top = Contact(RigidPlate((0, 0, L), (0, 0, -1), translation=(0, 0, -(1 - lam) * L)), law,
                  slave="zmax", name="top", augmented_tolerance=1e-8)
    prob = Problem(mesh, NeoHookean(c1=1e3, kappa_ratio=1e4), [fixed("xmin", "x"), fixed("ymin", "y")],
                   contacts=[bottom, top])
    sol = solve(prob, n_steps=4)
    F = sol.contact_forces[mesh.node_set("zmax"), 2].sum()
    assert F == pytest.approx(2e3 * (lam - lam ** -2) * L * L, rel=2e-3)
    res = sol.contact["top"]
    assert np.all(res["status"] == 1) and res["pressure"].min() > 0


def test_hertz_sphere_coarse():
    r = vc.hertz_sphere(0.02, n=24)
    assert r.rel_error < 0.05, r


def test_incline_slip_brackets_friction_angle():
    assert vc.block_sticks(42.5)
    assert not vc.block_sticks(44.5)


def test_tied_limits():
    r = vc.tied_limits()
    assert r.passed and r.computed < 0.01


def test_tied_contact_ties_the_reference_not_the_start():
    """A warm start (from the solution, or from a perturbed one) finds the cold solve's equilibrium:
    the springs hold the nodes where the reference has them, wherever Newton starts."""
    mesh = box_mesh((3, 3, 2), (0.04, 0.04, 0.02))
    wall = RigidPlate((0, 0, 0), (0, 0, 1))
    prob = Problem(mesh, NeoHookean(c1=500.0), [], [Gravity((6.0, 2.0, -9.81))],
                   contacts=[Contact(wall, Tied(1e7, 3e4), slave="zmin")])
    cold = solve(prob, n_steps=2)
    u = np.linalg.norm(cold.displacement, axis=1).max()
    assert u > 1e-3                                    # the base slides on its springs, the body sags
    base = mesh.node_set("zmin")
    assert np.abs(cold.displacement[base, :2]).max() > 1e-4
    for start in (cold.positions, cold.positions + 0.1 * cold.displacement):
        warm = solve(prob, n_steps=1, initial_positions=start, check_initial_contact=False)
        assert np.abs(warm.positions - cold.positions).max() < 1e-3 * u


@pytest.mark.parametrize("law", [Frictionless(cn=1e7, onset=1e-5),
                                 Frictional(cn=1e7, ct=1e6, mu=0.95, onset=1e-5)])
def test_plate_compression_50(law):
    frac, sol = vc.plate_compression(law, n=8)
    assert sol.converged and frac < 0.01
    top = sol.contact["top"]
    # squeezed to half its height: the top contact patch is wide
    assert (top["status"] > 0).sum() > 10


def test_bad_contact_input():
    with pytest.raises(MaterialError, match="mu"):
        Frictional(cn=1e6, ct=1e5, mu=-0.1)
    with pytest.raises(MaterialError, match="cn"):
        Frictionless(cn=0.0)
    with pytest.raises(InputError, match="normal"):
        RigidPlate((0, 0, 0), (0, 0, 0))
    mesh = box_mesh((2, 2, 2), (0.02, 0.02, 0.02))
    # the plate cuts 5 mm into the body at the start
    deep = Contact(RigidPlate((0, 0, 0.005), (0, 0, 1)), Frictionless(1e7), slave="zmin")
    with pytest.raises(InputError, match="penetrates the rigid plate"):
        solve(Problem(mesh, NeoHookean(c1=1e3), [fixed("zmax")], [Gravity((0, 0, -9.81))], contacts=[deep]))


def test_plate_that_never_touches_warns():
    mesh = box_mesh((2, 2, 2), (0.02, 0.02, 0.02))
    far = Contact(RigidPlate((0, 0, -0.05), (0, 0, 1)), Frictionless(1e7), slave="zmin", name="far")
    prob = Problem(mesh, NeoHookean(c1=1e3), [fixed("zmax")], [Gravity((0, 0, -9.81))], contacts=[far])
    with pytest.warns(UserWarning, match="never touched"):
        sol = solve(prob, n_steps=2)
    assert sol.converged


def test_lost_support_is_a_solver_error_with_state_kept():
    """Gravity pulls the block away from the only plate: nothing holds it."""
    mesh = box_mesh((2, 2, 2), (0.02, 0.02, 0.02))
    c = Contact(RigidPlate((0, 0, 0), (0, 0, 1)), Frictionless(1e7), slave="zmin")
    prob = Problem(mesh, NeoHookean(c1=1e3), [], [Gravity((0, 0, 9.81))], contacts=[c])
    with pytest.raises(SolverError, match="load step 0") as info:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            solve(prob, n_steps=2)
    last = info.value.last_converged
    assert info.value.failed_step == 0 and last.load_factor == 0.0
    assert np.array_equal(last.positions, mesh.nodes)          # the start, intact


def test_partial_slip_fields_report_accumulated_slip():
    """Near the friction angle some nodes slip: they carry status 2 and a
    positive accumulated slip; open nodes carry no pressure."""
    th = math.radians(43.0)
    mesh = bm((3, 3, 3), (0.02, 0.02, 0.01))
    law = Frictional(cn=1e7, ct=1e6, mu=0.95, onset=1e-6)
    prob = Problem(mesh, NeoHookean(c1=1e3), [], [Gravity((9.81 * math.sin(th), 0.0, -9.81 * math.cos(th)))],
                   contacts=[Contact(RigidPlate((0, 0, 0), (0, 0, 1)), law, slave="zmin")])
    res = solve(prob, n_steps=2).contact["contact"]
    slipping = res["status"] == 2
    assert slipping.any() and np.all(res["slip"][slipping] > 0)
    assert np.all(res["pressure"][res["status"] == 0] < 1.0)


def test_contact_state_is_written_to_the_result_file(tmp_path):
    L = 0.02
    mesh = box_mesh((2, 2, 2), (L, L, L))
    c = Contact(RigidPlate((0, 0, L), (0, 0, -1), translation=(0, 0, -0.2 * L)), Frictionless(1e8),
                slave="zmax", name="top")
    sol = solve(Problem(mesh, NeoHookean(c1=1e3), [fixed("zmin")], contacts=[c]), n_steps=2)
    write_solution(tmp_path / "r.vtu", sol)
    m = meshio.read(tmp_path / "r.vtu")
    top = sol.contact["top"]
    assert np.allclose(m.point_data["top_pressure_Pa"][top["nodes"]], top["pressure"])
    assert np.allclose(m.point_data["top_gap"][top["nodes"]], top["gap"] * 1e3)          # mm
    assert np.all(m.point_data["top_status"][top["nodes"]] == 1)
    assert np.all(m.point_data["top_status"][mesh.node_set("zmin")] == -1)
    assert np.allclose(m.point_data["displacement"], sol.displacement * 1e3)
    # the plate force balances the base reaction
    assert m.point_data["contact_force_N"][:, 2].sum() == pytest.approx(-m.point_data["reaction_force_N"][:, 2].sum())
