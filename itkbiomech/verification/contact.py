"""Contact verification: Hertz, incline slip, tied-contact limits, plate compression.

Each function solves one problem from scratch and returns a
:class:`~itkbiomech.verification.CaseResult` against a closed-form or
independent reference (``incline_slip`` reports the slip-onset angle in
degrees; penetrations are reported as a fraction of the plate travel).
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import SolverError
from ..mechanics import Gravity, NeoHookean, NewtonSettings, Problem, fixed, prescribed, solve
from ..mechanics.contact import Contact, Frictional, Frictionless, RigidPlate, Tied
from ..mechanics.inverse import unloaded_reference
from ..mesh.generators import box_mesh, hemisphere_mesh
from ..units import M_TO_MM
from .common import CaseResult, run_cases, timed


def hertz_force(c1, radius, indentation):
    """Incompressible Hertz: F = (32/3) C1 sqrt(R) delta^1.5 (E* = 8 C1 for a rigid plane), N."""
    return 32.0 / 3.0 * c1 * math.sqrt(radius) * indentation ** 1.5


@timed
def hertz_sphere(indentation_ratio: float = 0.02, *, n: int = 32, c1: float = 1.0e3,
                 radius: float = 0.05) -> CaseResult:
    """Neo-Hookean sphere pressed on a rigid plane, delta/R = 0.02.

    A quarter hemisphere whose flat face is the sphere's symmetry plane (held
    in z only), pushed by delta onto a frictionless rigid plane. Reference:
    incompressible Hertz F = (32/3) C1 sqrt(R) delta^1.5; tolerance 5 %.
    """
    d = indentation_ratio * radius
    mesh = hemisphere_mesh(radius, n, dome="down", quadrant=True)
    plate = RigidPlate((0.0, 0.0, -radius), (0.0, 0.0, 1.0), translation=(0.0, 0.0, d))
    law = Frictionless(cn=1e5 * c1 / radius)
    prob = Problem(mesh, NeoHookean(c1=c1),
                   [fixed("base", "z"), fixed("x0", "x"), fixed("y0", "y")],
                   contacts=[Contact(plate, law, slave="dome", augmented_tolerance=1e-4 * d)])
    sol = solve(prob, n_steps=3)
    F = 4.0 * sol.contact_forces[:, 2].sum()           # four quadrants
    return CaseResult.compare("hertz_sphere", hertz_force(c1, radius, d), F, tolerance=0.05,
                              dofs=3 * mesh.n_nodes, unit="N", description=hertz_sphere.__doc__.split("\n")[0])


def block_sticks(theta_deg: float, *, mu: float = 0.95, c1: float = 1.0e3, size: float = 0.02,
                 n: int = 3) -> bool:
    """Whether a block on a plane tilted by ``theta_deg`` finds static equilibrium.

    The tilt is applied by turning gravity in the plate's frame. No node is
    fixed: the plate holds the block by contact and friction alone, so above
    the friction angle Newton finds no equilibrium (:class:`SolverError`).
    Caveat: any solver failure counts as sliding; the bisection's bracket
    (sticks at 30 deg, slides at 60 deg) and the onset within 0.01 deg of
    atan(mu) show that it is the friction limit that decides here.
    """
    th = math.radians(theta_deg)
    g = 9.81 * np.array([math.sin(th), 0.0, -math.cos(th)])
    mesh = box_mesh((n, n, n), (size, size, size / 2))
    law = Frictional(cn=1e7, ct=1e6, mu=mu, onset=1e-6)
    prob = Problem(mesh, NeoHookean(c1=c1, density=1000.0), [], [Gravity(tuple(g))],
                   contacts=[Contact(RigidPlate((0, 0, 0), (0, 0, 1)), law, slave="zmin")])
    try:
        solve(prob, n_steps=2, settings=NewtonSettings(max_cutbacks=3, max_iterations=20))
        return True
    except SolverError:
        return False


@timed
def incline_slip(mu: float = 0.95, *, resolution_deg: float = 0.05) -> CaseResult:
    """Block on a plane tilted step by step under gravity, friction mu = 0.95.

    Sticks below and slides above atan(mu) = 43.53 deg (the thesis' incline
    test); the onset is bracketed by bisection to 0.05 deg. Tolerance 1 deg.
    """
    lo, hi = 30.0, 60.0
    if not block_sticks(lo, mu=mu) or block_sticks(hi, mu=mu):
        onset = float("nan")
    else:
        while hi - lo > resolution_deg:
            mid = 0.5 * (lo + hi)
            if block_sticks(mid, mu=mu):
                lo = mid
            else:
                hi = mid
        onset = 0.5 * (lo + hi)
    ref = math.degrees(math.atan(mu))
    res = CaseResult.compare("incline_slip", ref, onset, tolerance=1.0 / ref, dofs=3 * 4 * 4 * 4,
                             unit="deg", description=incline_slip.__doc__.split("\n")[0])
    res.passed = bool(abs(onset - ref) <= 1.0)
    return res


def _tied_block(bottom, *, law=None):
    L = 0.02
    mesh = box_mesh((3, 3, 3), (L, L, L))
    top = prescribed("zmax", [(0.2 * L, 0.05 * L, -0.1 * L)], "xyz")
    contacts = [] if law is None else [Contact(RigidPlate((0, 0, 0), (0, 0, 1)), law, slave="zmin")]
    prob = Problem(mesh, NeoHookean(c1=1.0e3), bottom + [top], contacts=contacts)
    return solve(prob, n_steps=2).displacement


@timed
def tied_limits() -> CaseResult:
    """Tied contact limits: CT = 1e9 Pa/m equals the fixed boundary, CT = 1 Pa/m frictionless sliding.

    A block whose top face is moved obliquely, its bottom face tied to a rigid
    plane; each limit is compared with the matching Dirichlet solution
    (bottom fully fixed; bottom held only normally). Reported: the larger of
    the two maximum differences over the maximum displacement (tolerance 1 %).
    """
    u_fixed = _tied_block([fixed("zmin")])
    u_slide = _tied_block([fixed("zmin", "z")])
    u_t_stiff = _tied_block([], law=Tied(cn=1e10, ct=1e9))
    u_t_soft = _tied_block([], law=Tied(cn=1e10, ct=1.0))
    e1 = np.abs(u_t_stiff - u_fixed).max() / np.abs(u_fixed).max()
    e2 = np.abs(u_t_soft - u_slide).max() / np.abs(u_slide).max()
    # the two limits must differ clearly, or the check could not fail
    sep = np.abs(u_fixed - u_slide).max() / np.abs(u_fixed).max()
    res = CaseResult.compare("tied_limits", 0.0, max(e1, e2), tolerance=0.01, dofs=3 * 64,
                             description=tied_limits.__doc__.split("\n")[0])
    res.passed = bool(res.passed and sep > 0.05)
    return res


def plate_compression(law, *, n: int = 12, radius: float = 0.05, c1: float = 1.0e3,
                      compression: float = 0.5):
    """Hemisphere (dome up) squeezed between two plates to ``compression`` of its height.

    Returns (largest penetration / plate travel, solution).
    """
    travel = compression * radius
    mesh = hemisphere_mesh(radius, n, dome="up", quadrant=True)
    tol = 0.002 * travel
    top = Contact(RigidPlate((0, 0, radius), (0, 0, -1), translation=(0, 0, -travel)), law,
                  slave="dome", name="top", augmented_tolerance=tol)
    bottom = Contact(RigidPlate((0, 0, 0), (0, 0, 1)), law, slave="base", name="bottom",
                     augmented_tolerance=tol)
    prob = Problem(mesh, NeoHookean(c1=c1), [fixed("x0", "x"), fixed("y0", "y")],
                   contacts=[top, bottom])
    sol = solve(prob, n_steps=10, settings=NewtonSettings(max_iterations=30))
    pen = max(-min(sol.contact[k]["gap"].min(), 0.0) for k in ("top", "bottom"))
    return pen / travel, sol


@timed
def plate_compression_50_frictionless() -> CaseResult:
    """Hemisphere compressed to 50 % of its height by frictionless plates: converges,
    largest penetration below 1 % of the plate travel."""
    frac, sol = plate_compression(Frictionless(cn=1e7, onset=1e-5))
    return CaseResult.compare("plate_compression_50_frictionless", 0.0, frac, tolerance=0.01,
                              dofs=3 * sol.problem.mesh.n_nodes,
                              description="50 % plate compression, frictionless (penetration / travel)")


@timed
def plate_compression_50_frictional() -> CaseResult:
    """Hemisphere compressed to 50 % of its height by frictional plates (mu = 0.95)."""
    frac, sol = plate_compression(Frictional(cn=1e7, ct=1e6, mu=0.95, onset=1e-5))
    return CaseResult.compare("plate_compression_50_frictional", 0.0, frac, tolerance=0.01,
                              dofs=3 * sol.problem.mesh.n_nodes,
                              description="50 % plate compression, mu = 0.95 (penetration / travel)")


def inverse_recovery_mm(problem) -> float:
    """Forward-load ``problem`` (its mesh is the true reference), then compute the
    unloaded state from the loaded shape; return the largest nodal distance
    (mm) between the recovered and the true reference."""
    fwd = solve(problem, n_steps=4)
    loaded = problem.with_mesh(problem.mesh.with_nodes(fwd.positions))
    state = unloaded_reference(loaded, tolerance=1e-6)
    return float(np.linalg.norm(state.mesh.nodes - problem.mesh.nodes, axis=1).max() * M_TO_MM)


def _gravity_sag_problem(c1=300.0, n=8):
    mesh = hemisphere_mesh(0.05, n, dome="down")
    return Problem(mesh, NeoHookean(c1=c1), [fixed("base")], [Gravity((0.0, 0.0, -9.81))])


def _resting_on_plate_problem(c1=300.0, n=8):
    mesh = hemisphere_mesh(0.05, n, dome="up", quadrant=True)
    c = Contact(RigidPlate((0, 0, 0), (0, 0, 1)), Frictionless(cn=1e7, onset=1e-6), slave="base")
    return Problem(mesh, NeoHookean(c1=c1), [fixed("x0", "x"), fixed("y0", "y")],
                   [Gravity((0.0, 0.0, -9.81))], contacts=[c])


def _tied_chest_wall_problem(c1=300.0, n=8, ct=2e4):
    mesh = hemisphere_mesh(0.05, n, dome="down")
    c = Contact(RigidPlate((0, 0, 0), (0, 0, -1)), Tied(cn=1e6, ct=ct), slave="base")
    return Problem(mesh, NeoHookean(c1=c1), [], [Gravity((0.0, 0.0, -9.81))], contacts=[c])


@timed
def inverse_roundtrip() -> CaseResult:
    """Unloaded state from a gravity-loaded shape recovers the known reference within 0.1 mm.

    Two set-ups: a hemisphere hanging from a fixed base, and one resting on a
    frictionless plate by contact alone (no node fixed on the contact face).
    The reported value is the larger recovery error, in mm.
    """
    a, b = _gravity_sag_problem(), _resting_on_plate_problem()
    err = max(inverse_recovery_mm(a), inverse_recovery_mm(b))
    return CaseResult.compare("inverse_roundtrip", 0.0, err, tolerance=0.1,
                              dofs=3 * max(a.mesh.n_nodes, b.mesh.n_nodes), unit="mm",
                              description=inverse_roundtrip.__doc__.split("\n")[0])


@timed
def tied_inverse() -> CaseResult:
    """Unloaded state with a tied chest wall (CT = 20 kPa/m, sliding) recovers the reference within 0.1 mm."""
    prob = _tied_chest_wall_problem()
    err = inverse_recovery_mm(prob)
    return CaseResult.compare("tied_inverse", 0.0, err, tolerance=0.1, dofs=3 * prob.mesh.n_nodes, unit="mm",
                              description=tied_inverse.__doc__.split("\n")[0])


CASES = {
    "hertz_sphere": lambda: hertz_sphere(),
    "incline_slip": lambda: incline_slip(),
    "tied_limits": lambda: tied_limits(),
    "plate_compression_50_frictionless": lambda: plate_compression_50_frictionless(),
    "plate_compression_50_frictional": lambda: plate_compression_50_frictional(),
    "inverse_roundtrip": lambda: inverse_roundtrip(),
    "tied_inverse": lambda: tied_inverse(),
}


def run_contact_verification(names=None, progress=None):
    """Run the contact verification cases (all by default) and return CaseResults."""
    return run_cases(CASES, names, suite="contact", progress=progress)
