"""Explicit central-difference dynamics, checked against closed forms, the
Newton static solver and the finite-element eigenfrequency."""

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from itkbiomech import Gravity, InputError, NeoHookean, Problem, SolverError, fixed, solve
from itkbiomech.mechanics import Contact, Frictional, Frictionless, RigidPlate
from itkbiomech.mechanics.assembly import Assembler
from itkbiomech.mechanics.explicit import (
    ExplicitSettings,
    critical_time_step,
    load_curve,
    solve_explicit,
    update_coefficients,
)
from itkbiomech.mesh.generators import box_mesh, tetrahedralize
from itkbiomech.validation.niftysim import equilibrium_check

# a compressible soft solid (Poisson 0.3) keeps the time step large
MAT = NeoHookean(c1=5000.0, kappa=2.0 * 10000.0 * 1.3 / (3 * 0.4), density=1000.0)


def _bar(n=(8, 2, 2), size=(0.08, 0.02, 0.02)):
    return tetrahedralize(box_mesh(n, size))


def _dt(problem, fraction=0.5):
    c1, kappa, rho = problem.gauss_point_properties()
    return fraction * critical_time_step(problem.mesh, c1, kappa, rho)


def test_free_fall_follows_the_central_difference_recurrence_and_the_closed_form():
    """A free body under a gravity ramp g t/T: every node moves as one, as the
    scalar damped recurrence with NiftySim's coefficients (to round-off), and
    as the closed form g t^3 / (6 T) to O(dt)."""
    g = np.array([0.0, -2.0, 0.0])
    prob = Problem(_bar(), MAT, [], [Gravity(tuple(g))], formulation="standard")
    dt = _dt(prob)
    T = 400 * dt
    alpha = 3.0
    sol = solve_explicit(prob, ExplicitSettings(time_step=dt, total_time=T, mass_damping=alpha,
                                                load_curve="ramp"))
    u = sol.displacement
    assert np.ptp(u[:, 1]) < 1e-12 * abs(u[:, 1]).max()          # no deformation
    # scalar recurrence: m u'' + alpha m u' = m g (k+1) dt / T
    a_ = 1.0 / (1 / dt ** 2 + alpha / (2 * dt))
    b_ = 2 * a_ / dt ** 2
    c_ = alpha * a_ / (2 * dt) - b_ / 2
    up, uc = 0.0, 0.0
    for k in range(sol.steps):
        up, uc = uc, a_ * g[1] * (k + 1) * dt / T + b_ * uc + c_ * up
    assert u[:, 1].mean() == pytest.approx(uc, rel=1e-10)
    # undamped: the closed form
    sol0 = solve_explicit(prob, ExplicitSettings(time_step=dt, total_time=T, load_curve="ramp"))
    # the loads lead by one step (NiftySim's t_(n+1) = (n + 1) dt): O(3 dt / T)
    assert sol0.displacement[:, 1].mean() == pytest.approx(g[1] * T ** 2 / 6, rel=4.0 / sol0.steps)


def _cantilever():
    mesh = _bar()
    return Problem(mesh, MAT, [fixed("xmin")], [Gravity((0.0, -1.0, 0.0))], formulation="standard")


def test_slow_damped_loading_reaches_the_newton_static_solution():
    """Gravity applied smoothly over many periods with mass damping near the
    fundamental mode's critical value: the final state is the static
    equilibrium of the Newton solver (standard tet4, same energy)."""
    prob = _cantilever()
    static = solve(prob, n_steps=2)
    tip = prob.mesh.node_set("xmax")
    w_static = static.displacement[tip, 1].mean()
    dt = _dt(prob)
    sol = solve_explicit(prob, ExplicitSettings(time_step=dt, total_time=3.0, mass_damping=40.0,
                                                load_curve="smooth", history_every=50))
    w = sol.displacement[tip, 1].mean()
    assert abs(w_static) > 1e-3                                   # a real deflection (mm)
    assert w == pytest.approx(w_static, rel=5e-3)
    err = np.abs(sol.displacement - static.displacement).max()
    assert err < 1e-2 * np.abs(static.displacement).max()
    assert sol.history["kinetic_energy"][-1] < 2e-3 * sol.history["kinetic_energy"].max()


def test_free_vibration_period_matches_the_lowest_eigenfrequency():
    """A small load applied suddenly to the undamped cantilever strip: the
    tip swings about the linear static deflection with the period of the
    lowest mode of K phi = omega^2 M phi (tangent at the reference, lumped
    mass; scipy's eigensolver), which carries nearly all the response."""
    g = (0.0, 0.0, -0.05)
    prob = Problem(_bar((8, 4, 1), (0.08, 0.02, 0.005)), MAT, [fixed("xmin")], [Gravity(g)],
                   formulation="standard")
    mesh = prob.mesh
    c1, kappa, rho = prob.gauss_point_properties()
    asm = Assembler(mesh, c1, kappa, mean_dilatation=False)
    _, K, _, _ = asm.assemble(mesh.nodes.ravel(), tangent=True)
    free = np.ones(3 * mesh.n_nodes, bool)
    free[(3 * mesh.node_set("xmin")[:, None] + np.arange(3)).ravel()] = False
    Kf = K[free][:, free].tocsc()
    M = sp.diags(np.repeat(asm.lumped_mass(rho), 3)[free]).tocsc()
    w2, phi = spla.eigsh(Kf, k=6, M=M, sigma=0, which="LM")
    f = asm.body_force_vector(rho, g)[free]
    share = (phi.T @ f) ** 2 / w2                 # each mode's part of the static energy
    assert np.argmax(share) == 0 and share[0] > 0.95 * share.sum()
    period = 2 * np.pi / np.sqrt(w2[0])
    u_lin = np.zeros(3 * mesh.n_nodes)
    u_lin[free] = spla.spsolve(Kf, f)
    tip = mesh.node_set("xmax")
    sol = solve_explicit(prob, ExplicitSettings(time_step=_dt(prob), total_time=4.2 * period,
                                                load_curve="step", history_every=1), watch=tip)
    c = sol.history["watch"][:, :, 2].mean(axis=1) - u_lin.reshape(-1, 3)[tip, 2].mean()
    t = sol.history["time"]
    assert c.min() < 0 < c.max()
    up = np.flatnonzero((c[:-1] < 0) & (c[1:] >= 0))       # upward crossings, one a period
    tc = t[up] - c[up] * (t[up + 1] - t[up]) / (c[up + 1] - c[up])
    assert len(tc) >= 3
    assert np.median(np.diff(tc)) == pytest.approx(period, rel=0.01)


def test_a_body_settles_on_a_plate_without_penetrating_and_the_plate_carries_its_weight():
    """Kinematic contact: a block falls 0.5 mm onto a plane under gravity
    (damped); no node ends behind it and the plate force equals the weight."""
    mesh = tetrahedralize(box_mesh((3, 3, 2), (0.02, 0.02, 0.01)))
    plate = RigidPlate((0.0, 0.0, -0.0005), (0.0, 0.0, 1.0))
    prob = Problem(mesh, MAT, [fixed("xmin", "x"), fixed("ymin", "y")], [Gravity((0.0, 0.0, -9.81))],
                   formulation="standard",
                   contacts=[Contact(plate, Frictionless(cn=1e8), name="floor")])
    dt = _dt(prob)
    sol = solve_explicit(prob, ExplicitSettings(time_step=dt, total_time=0.6, mass_damping=60.0,
                                                load_curve="ramp", history_every=20))
    weight = MAT.density * 0.02 * 0.02 * 0.01 * 9.81
    assert sol.positions[:, 2].min() >= -0.0005 - 1e-12
    assert sol.positions[mesh.node_set("zmin"), 2].max() == pytest.approx(-0.0005, abs=2e-6)
    assert sol.plate_forces[0] == pytest.approx(weight, rel=0.01)


def test_load_curves():
    s = np.array([0.0, 0.25, 0.5, 1.0, 1.5])
    assert load_curve("ramp", s).tolist() == [0.0, 0.25, 0.5, 1.0, 1.0]
    sm = load_curve("smooth", s)
    assert sm[2] == pytest.approx(0.5) and sm[3] == 1.0 and sm[0] == 0.0
    eps = 1e-6                          # zero slope at both ends
    assert load_curve("smooth", eps) / eps < 1e-9 and (1 - load_curve("smooth", 1 - eps)) / eps < 1e-9
    assert load_curve("step", s).tolist() == [0.0, 1.0, 1.0, 1.0, 1.0]
    with pytest.raises(InputError, match="load curve"):
        load_curve("cosine", 0.5)


def test_bad_input_is_refused_with_the_reason():
    prob = _cantilever()
    dt = _dt(prob, 1.0)
    with pytest.raises(InputError, match="stability limit"):
        solve_explicit(prob, ExplicitSettings(time_step=dt, total_time=10 * dt))
    with pytest.raises(InputError, match="time_step"):
        ExplicitSettings(time_step=-1.0, total_time=1.0)
    with pytest.raises(InputError, match="mass_damping"):
        ExplicitSettings(time_step=1e-4, total_time=1.0, mass_damping=-1.0)
    with pytest.raises(InputError, match="plate_curve"):
        ExplicitSettings(time_step=1e-4, total_time=1.0, plate_curve="linear")
    with pytest.raises(InputError, match="stop_time"):
        solve_explicit(prob, ExplicitSettings(time_step=0.5 * dt, total_time=10 * dt), stop_time=1.0)
    plate = RigidPlate((0.0, -0.001, 0.0), (0.0, 1.0, 0.0))
    fr = prob.with_contact(Contact(plate, Frictional(cn=1e7, ct=1e5, mu=0.5), slave="ymin", name="p"))
    with pytest.raises(InputError, match="frictionless rigid plates"):
        solve_explicit(fr, ExplicitSettings(time_step=0.5 * dt, total_time=10 * dt))
    anp = Problem(prob.mesh, MAT, prob.constraints, prob.loads, formulation="average_nodal_pressure")
    with pytest.raises(InputError, match="average_nodal_pressure"):
        solve_explicit(anp, ExplicitSettings(time_step=0.5 * dt, total_time=10 * dt))


def test_a_blow_up_raises_and_keeps_the_last_good_state():
    """A suddenly applied huge load folds elements: SolverError with the last
    checked state, not NaN."""
    prob = Problem(_bar(), MAT, [fixed("xmin")], [Gravity((0.0, -5e5, 0.0))], formulation="standard")
    dt = _dt(prob)
    with pytest.raises(SolverError, match="inverted elements .* or NaN") as info:
        solve_explicit(prob, ExplicitSettings(time_step=dt, total_time=2000 * dt, load_curve="step"),
                       check_every=20)
    assert np.all(np.isfinite(info.value.last_good))
    assert info.value.last_good.shape == prob.mesh.nodes.shape


def test_single_precision_storage_stays_close_to_double():
    """float32 storage (as GPU codes) changes a damped cantilever's answer
    only at round-off scale."""
    prob = _cantilever()
    st = dict(time_step=_dt(prob), total_time=0.5, mass_damping=40.0, load_curve="smooth")
    a = solve_explicit(prob, ExplicitSettings(**st))
    b = solve_explicit(prob, ExplicitSettings(**st, precision="single"))
    rel = np.abs(a.displacement - b.displacement).max() / np.abs(a.displacement).max()
    assert 0 < rel < 2e-3
    with pytest.raises(InputError, match="precision"):
        ExplicitSettings(time_step=1e-4, total_time=1.0, precision="half")


def test_equilibrium_check_is_zero_at_a_static_solution_and_the_weight_in_free_fall():
    """The static-balance measure used on NiftySim's result: a Newton
    solution balances (to its tolerance); a freely falling body is out of
    balance by exactly its weight (f_int = 0)."""
    mesh = tetrahedralize(box_mesh((8, 4, 4), (0.08, 0.04, 0.04)))
    prob = Problem(mesh, MAT, [fixed("xmin")], [Gravity((0.0, -9.81, 0.0))], formulation="standard")
    static = solve(prob, n_steps=2)
    ok = equilibrium_check(prob, static.positions, block=0.02)
    assert ok["residual_to_load_median"] < 1e-5 and ok["residual_to_load_block"] < 1e-5
    moving = equilibrium_check(prob, mesh.nodes + np.array([0.0, -0.01, 0.0]), block=0.02)
    assert moving["residual_to_load_median"] == pytest.approx(1.0, rel=1e-9)
    assert moving["acceleration_median_m_s2"] == pytest.approx(9.81, rel=1e-9)
    assert moving["load_N"] == pytest.approx(MAT.density * 0.08 * 0.04 * 0.04 * 9.81, rel=1e-9)
    with pytest.raises(InputError, match="positions"):
        equilibrium_check(prob, mesh.nodes[:-1])


def test_float32_update_coefficients_carry_a_spurious_spring():
    """NiftySim evaluates its central-difference coefficients in float32.
    Exact coefficients satisfy B + C = 1 (a body at rest feels no force);
    float32 ones agree with the closed forms B = 2/(1 + alpha dt/2),
    C = -(1 - alpha dt/2)/(1 + alpha dt/2) to float32 rounding but leave
    eps = B + C - 1 != 0, and with no force a node displaced by u0 then
    oscillates about its reference position with the angular frequency
    sqrt(-eps)/dt of a spring (eps < 0), as the recurrence shows."""
    dt, alpha = 1e-5, 0.065            # NiftySim's breast model
    M = np.geomspace(1.7e-6, 7.8e-5, 400)          # its range of lumped masses, kg
    A, B, C = update_coefficients(M, dt, alpha)
    assert np.abs(B + C - 1.0).max() < 1e-15
    A32, B32, C32 = update_coefficients(M, dt, alpha, "float32")
    b = 2.0 / (1.0 + alpha * dt / 2.0)
    c = -(1.0 - alpha * dt / 2.0) / (1.0 + alpha * dt / 2.0)
    assert np.abs(B32 - b).max() < 4 * np.spacing(np.float32(2.0))
    assert np.abs(C32 - c).max() < 4 * np.spacing(np.float32(1.0))
    assert np.allclose(A32, A, rtol=1e-6)
    eps = B32 + C32 - 1.0
    assert np.any(eps != 0.0) and np.abs(eps).max() < 1e-6
    # a node with eps < 0, released at u0 with no force: u_n follows the
    # recurrence u+ = B u + C u-; its first zero crossing is a quarter period
    k = int(np.argmin(eps))
    assert eps[k] < 0
    omega = np.sqrt(-eps[k]) / dt
    quarter = np.pi / 2.0 / omega / dt          # steps
    u_prev, u, n = 1.0, 1.0, 0
    while u > 0.0 and n < 10 * quarter:
        u_prev, u = u, B32[k] * u + C32[k] * u_prev
        n += 1
    assert n == pytest.approx(quarter, rel=0.02)
    with pytest.raises(InputError, match="coefficients"):
        ExplicitSettings(time_step=1e-4, total_time=1.0, coefficients="float16")


def test_colored_and_gathered_tet4_forces_agree_in_any_node_order():
    """The two linear-tetrahedron kernels (element forces summed straight
    into the nodes colour by colour, or written per element and gathered)
    and the two node orders give the same motion of a loaded cantilever up
    to the order of the floating-point sums."""
    prob = _cantilever()
    st = ExplicitSettings(time_step=_dt(prob), total_time=0.05, load_curve="smooth")
    ref = solve_explicit(prob, st, tet4_kernel="gather", node_order="input")
    scale = np.abs(ref.displacement).max()
    assert scale > 0
    for kernel in ("colored", "gather"):
        for order in ("rcm", "input"):
            sol = solve_explicit(prob, st, tet4_kernel=kernel, node_order=order)
            assert np.abs(sol.displacement - ref.displacement).max() < 1e-9 * scale, (kernel, order)
    with pytest.raises(InputError, match="tet4_kernel"):
        solve_explicit(prob, st, tet4_kernel="atomic")
