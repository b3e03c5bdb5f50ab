"""Sensitivity verification: derivatives from the factorised tangent against closed forms and re-solves.

:meth:`~itkbiomech.mechanics.sensitivity.Tangent.sensitivities` gives
``dx/dtheta`` from one back-substitution per parameter. Each case here
checks it against something computed without the tangent: a closed form
differentiated by hand (the hanging bar, the stretched cube), or central
differences of full Newton re-solves at ``theta +- h`` (the contact,
material-law and friction cases). ``computed`` and ``reference`` are the
norms of the two nodal derivative fields (mm per unit parameter) and
``rel_error`` is the norm of their difference over the reference's.

The frictional case states what a sensitivity means on a path-dependent
state: with one load increment the converged state's history is the
initial one and the tangent's derivative must equal the re-solves'; with
four increments the re-solves also re-live the slip history, and their
difference from the tangent's derivative is reported (``details``), not
judged.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import optimize

from ..mechanics import (
    Gravity,
    Hyperelastic,
    NeoHookean,
    NewtonSettings,
    Problem,
    TransverselyIsotropic,
    fixed,
    prescribed,
    solve,
)
from ..mechanics.contact import Contact, Frictional, Frictionless, RigidPlate, Tied
from ..mechanics.inverse import unloaded_reference
from ..mechanics.sensitivity import unloaded_sensitivities
from ..mesh.generators import box_mesh, hemisphere_mesh
from ..units import M_TO_MM
from .common import CaseResult, run_cases, timed
from .mechanics import hanging_bar_elongation_exact

#: Newton tolerance of the re-solves: tight, so that their central differences carry no solver noise.
TIGHT = NewtonSettings(rtol=1e-11)


def tangent_sensitivity(problem_of, theta, steps, *, n_steps: int = 4, settings=TIGHT):
    """Solve at ``theta`` and return (solution, ``dx/dtheta`` (n, n_nodes, 3) m per unit, back-substitutions)."""
    sol = solve(problem_of(np.asarray(theta, float)), n_steps=n_steps, settings=settings, keep_tangent=True)
    with sol.tangent as t:
        sens = t.sensitivities(problem_of, theta, steps)
    return sol, sens, t.back_substitutions


def resolved_differences(problem_of, theta, h, *, n_steps: int = 4, settings=TIGHT):
    """Central differences of full re-solves: ``(x(theta + h e_k) - x(theta - h e_k)) / 2h`` for each k."""
    theta = np.asarray(theta, float)
    out = []
    for k, hk in enumerate(np.broadcast_to(h, theta.shape)):
        xs = []
        for sign in (1.0, -1.0):
            th = theta.copy()
            th[k] += sign * hk
            xs.append(solve(problem_of(th), n_steps=n_steps, settings=settings).positions)
        out.append((xs[0] - xs[1]) / (2.0 * hk))
    return np.asarray(out)


def _field_case(name, sens, ref, *, tolerance, dofs, description, details=None):
    """A case comparing two derivative fields (m per unit): norms in mm per unit, relative difference."""
    rn = float(np.linalg.norm(ref)) * M_TO_MM
    cn = float(np.linalg.norm(sens)) * M_TO_MM
    rel = float(np.linalg.norm(sens - ref)) * M_TO_MM / rn if rn > 0 else float("inf")
    # a derivative that vanishes could not fail the check: the case needs a response
    ok = bool(math.isfinite(rel) and rel <= tolerance and rn > 0)
    return CaseResult(name, rn, cn, rel, int(dofs), ok, "mm/unit", float(tolerance), description,
                      details=dict(details or {}))


#: A quarter of the hanging bar of :func:`~itkbiomech.verification.mechanics.hanging_bar` (L = 0.1 m, 10 mm square).
_BAR = box_mesh((2, 2, 40), (0.005, 0.005, 0.1), origin=(0.0, 0.0, -0.1))


def _bar(theta):
    """The hanging bar at theta = (log of a factor on C1 = 1 kPa, relative change of density 1000 kg/m^3)."""
    return Problem(_BAR, NeoHookean(c1=1.0e3 * math.exp(theta[0]), density=1000.0 * (1.0 + theta[1])),
                   [fixed("zmax", "z"), fixed("xmin", "x"), fixed("ymin", "y")], [Gravity((0.0, 0.0, -9.81))])


@timed
def hanging_bar_stiffness() -> CaseResult:
    """d(elongation)/d(log C1) and d/d(density) of the hanging bar against the 1-D closed form.

    The exact elongation e(C1, rho) of :func:`hanging_bar_elongation_exact`
    is differentiated by central differences of the quadrature (no FE); the
    FE derivative is the mean z sensitivity of the bottom face. Tolerance
    1 % (the discretisation error of the elongation itself is 0.1 %).
    """
    _, sens, _ = tangent_sensitivity(_bar, [0.0, 0.0], [1e-4, 1e-4])
    bottom = _BAR.node_set("zmin")
    fe = -sens[:, bottom, 2].mean(axis=1)
    h = 1e-3
    exact = np.array([
        (hanging_bar_elongation_exact(c1=1e3 * math.exp(h)) - hanging_bar_elongation_exact(c1=1e3 * math.exp(-h)))
        / (2 * h),
        (hanging_bar_elongation_exact(density=1000.0 * (1 + h)) - hanging_bar_elongation_exact(density=1000.0 * (1 - h)))
        / (2 * h)])
    rel = float(np.abs(fe - exact).max() / np.abs(exact).max())
    return CaseResult("hanging_bar_stiffness", float(exact[0] * M_TO_MM), float(fe[0] * M_TO_MM), rel,
                      3 * _BAR.n_nodes, bool(rel <= 0.01), "mm", 0.01,
                      "hanging bar: d elongation / d log C1 and / d rho, against the closed form",
                      details={"exact_mm": (exact * M_TO_MM).tolist(), "fe_mm": (fe * M_TO_MM).tolist()})


def lateral_stretch_exact(l: float, kappa_ratio: float) -> float:
    """Lateral stretch of a neo-Hookean cube stretched by ``l`` with free sides (compressible, exact).

    Traction-free sides: ``2 C1 J^-5/3 (lx^2 - I1/3) + kappa (J - 1) = 0``
    with ``J = l lx^2``, ``I1 = l^2 + 2 lx^2`` (stresses over C1).
    """
    def lateral(lx):
        J = l * lx * lx
        return 2.0 * J ** (-5.0 / 3.0) * (lx * lx - (l * l + 2.0 * lx * lx) / 3.0) + kappa_ratio * (J - 1.0)

    return optimize.brentq(lateral, 0.2, 1.5, xtol=1e-15)


@timed
def stretched_cube_contraction() -> CaseResult:
    """d(lateral stretch)/d(axial stretch) of a cube stretched by a prescribed displacement.

    The parameter is the prescribed stretch l = 1.5 (a Dirichlet value):
    the sensitivity carries it through ``K_fc du_c``. Reference: the exact
    homogeneous solution (:func:`lateral_stretch_exact`, the material's own
    kappa / C1) differentiated by central differences (about -l^-3/2 / 2 =
    -0.272 for an incompressible body); tolerance 1e-5.
    """
    mesh = box_mesh((2, 2, 2), (1.0, 1.0, 1.0))
    mat = NeoHookean(c1=1.0e3)

    def prob(th):
        return Problem(mesh, mat, [fixed("xmin", "x"), fixed("ymin", "y"), fixed("zmin", "z"),
                                   prescribed("zmax", float(th[0]) - 1.0, "z")])

    l, h = 1.5, 1e-4
    _, sens, _ = tangent_sensitivity(prob, [l], [1e-5])
    fe = float(sens[0, mesh.node_set("xmax"), 0].mean())
    ratio = mat.kappa / mat.c1
    ref = (lateral_stretch_exact(l + h, ratio) - lateral_stretch_exact(l - h, ratio)) / (2.0 * h)
    return CaseResult.compare("stretched_cube_contraction", ref, fe, tolerance=1e-5, dofs=3 * mesh.n_nodes,
                              description="prescribed stretch 1.5: d lateral / d axial stretch against the exact "
                                          "solution")


_MESHES = {}


def _hemisphere(dome: str, n: int = 6):
    """A hemisphere of radius 50 mm (built once per process)."""
    if (dome, n) not in _MESHES:
        _MESHES[dome, n] = hemisphere_mesh(0.05, n, dome=dome)
    return _MESHES[dome, n]


def _pressed_hemisphere(law, *, c1=1.0e3, fibre_ratio=0.0, ogden_alpha=None, tilt_deg=0.0, n=6):
    """A hemisphere (radius 50 mm, dome up) on a fixed base, pressed 10 mm by a plate tilted by ``tilt_deg`` about y."""
    mesh = _hemisphere("up", n)
    t = math.radians(tilt_deg)
    plate = RigidPlate((0.0, 0.0, 0.05), (math.sin(t), 0.0, -math.cos(t)), translation=(0.0, 0.0, -0.01))
    if ogden_alpha is not None:
        mat = Hyperelastic(law="ogden", parameters=(4.0 * c1 / ogden_alpha, ogden_alpha))
    elif fibre_ratio > 0:
        mat = TransverselyIsotropic(c1=c1, c2=fibre_ratio * c1, fibre=(1.0, 0.0, 0.0))
    else:
        mat = NeoHookean(c1=c1)
    return Problem(mesh, mat, [fixed("base")], [Gravity((0.0, 0.0, -9.81))],
                   contacts=[Contact(plate, law, slave="dome", name="plate")])


def _re_solved_case(name, problem_of, theta, steps, h, *, tolerance, description, n_steps=4):
    sol, sens, nb = tangent_sensitivity(problem_of, theta, steps, n_steps=n_steps)
    ref = resolved_differences(problem_of, theta, h, n_steps=n_steps)
    return _field_case(name, sens, ref, tolerance=tolerance, dofs=3 * sol.problem.mesh.n_nodes,
                       description=description, details={"back_substitutions": nb,
                                                         "re_solves": 2 * len(np.atleast_1d(theta))})


@timed
def plate_pose_and_stiffness() -> CaseResult:
    """A tilted frictionless plate pressing a hemisphere: d x / d(tilt, log C1) against re-solves.

    Parameters: the plate's tilt about y (degrees, at 3 deg) and a factor on
    C1 (log). Reference: central differences (h = 0.05 deg, 0.01) of full
    re-solves to a relative residual of 1e-11. Tolerance 1e-3.
    """
    law = Frictionless(cn=2.0e6, onset=1e-6)

    def prob(th):
        return _pressed_hemisphere(law, c1=1.0e3 * math.exp(th[1]), tilt_deg=th[0])

    return _re_solved_case("plate_pose_and_stiffness", prob, [3.0, 0.0], [1e-3, 1e-5], np.array([0.05, 0.01]),
                           tolerance=1e-3, description="plate tilt and C1 (frictionless contact) against re-solves")


@timed
def tied_wall_stiffness() -> CaseResult:
    """A hemisphere hanging from a tied wall (CT = 20 kPa/m): d x / d log10 CT against re-solves.

    Gravity pulls along the wall, so the body slides on it against the tied
    springs; the sliding moves with CT. Tolerance 1e-3.
    """
    mesh = _hemisphere("down")

    def prob(th):
        c = Contact(RigidPlate((0, 0, 0), (0, 0, -1)), Tied(cn=1e6, ct=10.0 ** th[0]), slave="base", name="wall")
        return Problem(mesh, NeoHookean(c1=300.0), [], [Gravity((0.0, 5.0, -8.0))], contacts=[c])

    return _re_solved_case("tied_wall_stiffness", prob, [math.log10(2e4)], [1e-5], 0.01, tolerance=1e-3,
                           description="tied wall: d x / d log10 CT against re-solves")


@timed
def material_law_exponents() -> CaseResult:
    """Ogden exponent alpha (at 4, C1 fixed) and fibre ratio c2/C1 (at 2) of a pressed hemisphere, against re-solves."""
    law = Frictionless(cn=2.0e6, onset=1e-6)
    a = _re_solved_case("ogden_alpha", lambda th: _pressed_hemisphere(law, ogden_alpha=th[0]), [4.0], [1e-5], 0.02,
                        tolerance=1e-3, description="")
    f = _re_solved_case("fibre_ratio", lambda th: _pressed_hemisphere(law, fibre_ratio=th[0]), [2.0], [1e-5], 0.02,
                        tolerance=1e-3, description="")
    worst = max((a, f), key=lambda r: r.rel_error)
    return CaseResult("material_law_exponents", worst.reference, worst.computed, worst.rel_error, a.dofs,
                      bool(a.passed and f.passed), "mm/unit", 1e-3,
                      "Ogden alpha and fibre ratio against re-solves (the worse of the two)",
                      details={"ogden_alpha_rel_error": a.rel_error, "fibre_ratio_rel_error": f.rel_error})


@timed
def friction_last_increment() -> CaseResult:
    """Frictional plate (mu = 0.3) pushed down and sideways on a hemisphere: d x / d mu.

    With one load increment the converged history is the initial state, so
    the tangent's derivative is that of the whole solve: it must equal the
    central differences of one-increment re-solves (tolerance 1e-3; some
    nodes slip). With four increments the re-solves re-live the slip
    history; their difference from the tangent's last-increment derivative
    is the path's share, reported in ``details`` (``path_rel_difference``).
    """
    mesh = _hemisphere("up")

    def prob(th):
        plate = RigidPlate((0.0, 0.0, 0.05), (0.0, 0.0, -1.0), translation=(0.006, 0.0, -0.006))
        law = Frictional(cn=2.0e6, ct=2.0e5, mu=float(th[0]), onset=1e-6)
        return Problem(mesh, NeoHookean(c1=1.0e3), [fixed("base")], contacts=[Contact(plate, law, slave="dome",
                                                                                      name="plate")])

    # h = 0.001: a node at the stick/slip boundary makes x(mu) kinked nearby
    # (h = 0.005 straddled one kink: 74 % off, while 0.001 and 0.02 agree to 2e-7 and 6e-5)
    sol1, sens1, nb = tangent_sensitivity(prob, [0.3], [1e-5], n_steps=1)
    ref1 = resolved_differences(prob, [0.3], 0.001, n_steps=1)
    slipping = int(np.sum(sol1.contact["plate"]["status"] == 2))
    sol4, sens4, _ = tangent_sensitivity(prob, [0.3], [1e-5], n_steps=4)
    ref4 = resolved_differences(prob, [0.3], 0.001, n_steps=4)
    path = float(np.linalg.norm(sens4 - ref4) / np.linalg.norm(ref4))
    res = _field_case("friction_last_increment", sens1, ref1, tolerance=1e-3, dofs=3 * mesh.n_nodes,
                      description="frictional plate, d x / d mu: one increment against re-solves (four: the "
                                  "path's share reported)",
                      details={"slipping_nodes": slipping, "back_substitutions": nb, "path_rel_difference": path,
                               "four_increments_slipping_nodes": int(np.sum(sol4.contact["plate"]["status"] == 2)),
                               "four_increments_tangent_mm": float(np.linalg.norm(sens4) * M_TO_MM),
                               "four_increments_re_solved_mm": float(np.linalg.norm(ref4) * M_TO_MM)})
    res.passed = bool(res.passed and slipping > 0)     # with no slip, mu would not act at all
    return res


def _hanging(load, theta, nodes):
    """The hemisphere (radius 50 mm, C1 = 300 Pa x exp(theta)) hanging from its fixed base under ``load`` (m/s^2)."""
    return Problem(_hemisphere("down").with_nodes(nodes), NeoHookean(c1=300.0 * math.exp(theta[0])), [fixed("base")],
                   [Gravity(load)])


_IMAGING, _TARGET_LOAD = (0.0, 0.0, -9.81), (0.0, 6.0, -7.0)


def _unloaded_chain(theta, image):
    """Unloaded state of ``image`` under the imaging load, its source tangent, the target solve with its tangent."""
    st = unloaded_reference(_hanging(_IMAGING, theta, image), tolerance=1e-10, max_iterations=200, settings=TIGHT)
    X = st.mesh.nodes
    src = solve(_hanging(_IMAGING, theta, X), n_steps=1, initial_positions=st.forward.positions, settings=TIGHT,
                check_initial_contact=False, keep_tangent=True)
    tgt = solve(_hanging(_TARGET_LOAD, theta, X), n_steps=4, settings=TIGHT, keep_tangent=True)
    return st, src, tgt


@timed
def unloaded_state_stiffness() -> CaseResult:
    """A target state on an unloaded reference: d x / d log C1 with the reference's change, against re-solves.

    A hemisphere imaged hanging from its base (the loaded shape: the forward
    solve of a known reference), its unloaded state computed from that
    shape, then a target with gravity turned 40 deg. Changing C1 changes the
    unloaded state too: :func:`~itkbiomech.mechanics.sensitivity.unloaded_sensitivities`
    (GMRES with the source tangent) against central differences of the whole
    chain (unloaded state to 1e-7 mm, target solve). Tolerance 1e-3;
    ``details`` also holds the error of the derivative with the reference
    held fixed (what the target's tangent alone would give).
    """
    image = solve(_hanging(_IMAGING, [0.0], _hemisphere("down").nodes), n_steps=4, settings=TIGHT).positions
    _, src, tgt = _unloaded_chain(np.zeros(1), image)
    with src.tangent as ts, tgt.tangent as tt:
        out = unloaded_sensitivities(ts, tt, lambda th, n: _hanging(_IMAGING, th, n),
                                     lambda th, n: _hanging(_TARGET_LOAD, th, n), [0.0], [1e-5])
        held = tt.sensitivities(lambda th: _hanging(_TARGET_LOAD, th, tt.problem.mesh.nodes), [0.0], [1e-5])
    h, xs = 0.01, []
    for sign in (1.0, -1.0):
        _, a, b = _unloaded_chain(np.array([sign * h]), image)
        a.tangent.close()
        b.tangent.close()
        xs.append(b.positions)
    ref = (xs[0] - xs[1]) / (2 * h)
    held_rel = float(np.linalg.norm(held[0] - ref) / np.linalg.norm(ref))
    return _field_case("unloaded_state_stiffness", out["target"], ref[None], tolerance=1e-3,
                       dofs=3 * tgt.problem.mesh.n_nodes,
                       description="target on an unloaded reference: d x / d log C1 (the reference moving with it) "
                                   "against re-solves of the chain",
                       details={"gmres_iterations": out["gmres_iterations"][0],
                                "back_substitutions": out["back_substitutions"],
                                "reference_held_rel_error": held_rel})


CASES = {
    "hanging_bar_stiffness": hanging_bar_stiffness,
    "stretched_cube_contraction": stretched_cube_contraction,
    "plate_pose_and_stiffness": plate_pose_and_stiffness,
    "tied_wall_stiffness": tied_wall_stiffness,
    "material_law_exponents": material_law_exponents,
    "friction_last_increment": friction_last_increment,
    "unloaded_state_stiffness": unloaded_state_stiffness,
}


def run_sensitivity_verification(names=None, progress=None):
    """Run the sensitivity verification cases (all by default) and return CaseResults."""
    return run_cases(CASES, names, suite="sensitivity", progress=progress)


__all__ = ["CASES", "run_sensitivity_verification", "tangent_sensitivity", "resolved_differences"]
