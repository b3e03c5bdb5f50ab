"""Newton solver: heterogeneity, element families, quadratic convergence,
cut-back, and the errors on bad input."""

import gc

import numpy as np
import psutil
import pytest
import scipy.sparse as sp
from scipy import optimize

from itkbiomech import (
    Displacement,
    Gravity,
    InputError,
    MaterialError,
    Mesh,
    MeshError,
    NeoHookean,
    NewtonSettings,
    NodalSpring,
    Problem,
    SingularSystemError,
    SolverError,
    SurfaceTraction,
    TransverselyIsotropic,
    fixed,
    prescribed,
    solve,
)
from itkbiomech.mechanics import (
    Contact,
    Frictional,
    Frictionless,
    RigidPlate,
    linear,
    solve_by_nodal_pressure_continuation,
)
from itkbiomech.mechanics.assembly import Assembler
from itkbiomech.mechanics.explicit import ExplicitSettings, solve_explicit
from itkbiomech.mechanics.linear import make_linear_solver
from itkbiomech.mechanics.loading import ramp_factor
from itkbiomech.mechanics.solver import StepRecord, _factorize_descent, _negative_pivots
from itkbiomech.mesh.generators import box_mesh, hemisphere_mesh, quadratic_tetrahedra, tetrahedralize


def _stretch_for_nominal_stress(P, c1):
    """Incompressible uniaxial: P = 2 C1 (l - l^-2)."""
    return optimize.brentq(lambda l: 2 * c1 * (l - l ** -2) - P, 1.0, 10.0)


def test_two_tissues_in_series_follow_their_own_c1():
    """A bar of two labels (C1 = 1 and 4 kPa) under the same dead end traction:
    away from the interface, each half stretches as the incompressible closed
    form for its own C1."""
    mesh = box_mesh((1, 1, 32), (0.005, 0.005, 0.08))
    zc = mesh.nodes[mesh.elements].mean(axis=1)[:, 2]
    labels = np.where(zc < 0.04, 1, 2)
    mesh = mesh.replace(element_labels=labels, tissue_labels=(1, 2))
    P = 3000.0                                           # Pa, nominal
    mats = {1: NeoHookean(c1=1000.0, kappa_ratio=1e4), 2: NeoHookean(c1=4000.0, kappa_ratio=1e4)}
    prob = Problem(mesh, mats, [fixed("xmin", "x"), fixed("ymin", "y"), fixed("zmin", "z")],
                   [SurfaceTraction("zmax", (0.0, 0.0, P))])
    sol = solve(prob, n_steps=4)
    z = sol.positions[:, 2]

    def level(zref):
        return z[np.isclose(mesh.nodes[:, 2], zref)].mean()

    l_soft = (level(0.03) - level(0.01)) / 0.02
    l_stiff = (level(0.07) - level(0.05)) / 0.02
    assert l_soft == pytest.approx(_stretch_for_nominal_stress(P, 1000.0), rel=2e-3)
    assert l_stiff == pytest.approx(_stretch_for_nominal_stress(P, 4000.0), rel=2e-3)


def test_gauss_point_fractions_mix_material_constants():
    mesh = box_mesh((1, 1, 1), (1.0, 1.0, 1.0))
    fr = np.zeros((1, 8, 2))
    fr[0, :, 0] = np.linspace(0, 1, 8)
    fr[0, :, 1] = 1 - fr[0, :, 0]
    mesh = mesh.replace(tissue_labels=(1, 2), gauss_fractions=fr, element_labels=[1])
    prob = Problem(mesh, {1: NeoHookean(c1=100.0, density=900.0), 2: NeoHookean(c1=300.0, density=1100.0)},
                   [fixed("zmin")])
    c1, kappa, rho = prob.gauss_point_properties()
    assert np.allclose(c1[0], 100 * fr[0, :, 0] + 300 * fr[0, :, 1])
    assert np.allclose(rho[0], 900 * fr[0, :, 0] + 1100 * fr[0, :, 1])


@pytest.mark.parametrize("family", ["tetra", "tetra10"])
def test_tetrahedral_families_uniaxial(family):
    """Homogeneous uniaxial stretch is reproduced exactly by both tetrahedral families."""
    hexm = box_mesh((2, 2, 2), (1.0, 1.0, 1.0))
    mesh = tetrahedralize(hexm) if family == "tetra" else quadratic_tetrahedra(tetrahedralize(hexm))
    prob = Problem(mesh, NeoHookean(c1=1000.0, kappa_ratio=1e5),
                   [fixed("xmin", "x"), fixed("ymin", "y"), fixed("zmin", "z"), prescribed("zmax", 1.0, "z")])
    sol = solve(prob, n_steps=4)
    P = sol.reaction_forces[mesh.node_set("zmax"), 2].sum()
    assert P / 1000.0 == pytest.approx(3.5, rel=1e-4)


def test_newton_converges_quadratically():
    mesh = hemisphere_mesh(0.05, 6)
    prob = Problem(mesh, NeoHookean(c1=500.0), [fixed("base")], [Gravity((0.0, 0.0, -9.81))])
    # from the last converged state (the secant start is closer and its step
    # converges within round-off in two corrections)
    sol = solve(prob, n_steps=2, settings=NewtonSettings(rtol=1e-11, extrapolate=False))
    rel = sol.steps[-1].relative_residuals
    # in the asymptotic range (e_k < 1e-3, above round-off) e_{k+1} <= 10 e_k^2
    pairs = [(a, b) for a, b in zip(rel[:-1], rel[1:]) if 1e-9 < a < 1e-3]
    assert pairs and all(b <= 10 * a * a for a, b in pairs), rel
    assert len(rel) <= 6


def test_cut_back_recovers_from_a_too_large_step():
    """Soft tissue (C1 = 50 Pa) under gravity in one step: with the
    geometric pressure in the tangent, Newton inverts elements or diverges,
    and the solver halves the increment and still reaches load 1. The mixed
    pressure iteration (the default) takes the same step at once and finds
    the same equilibrium."""
    mesh = hemisphere_mesh(0.05, 6)
    prob = Problem(mesh, NeoHookean(c1=50.0), [fixed("base")], [Gravity((0.0, 0.0, -9.81))])
    sol = solve(prob, n_steps=1, settings=NewtonSettings(max_iterations=8, mixed_pressure=False))
    assert sol.converged
    assert any(not s.converged for s in sol.steps)
    sag = -sol.displacement[:, 2].max(), -sol.displacement[:, 2].min()
    assert sag[1] > 0.01                                 # more than 10 mm of sag: a large deformation
    mixed = solve(prob, n_steps=1, settings=NewtonSettings(max_iterations=8))
    assert [s.converged for s in mixed.steps] == [True]
    assert np.abs(mixed.positions - sol.positions).max() < 1e-6 * sag[1]


def test_failure_keeps_last_converged_state():
    """Crushing a block to 10 % of its height is not reachable with a few steps
    and few cut-backs: SolverError names the step and keeps the last converged state."""
    mesh = box_mesh((2, 2, 2), (1.0, 1.0, 1.0))
    prob = Problem(mesh, NeoHookean(c1=1.0e3), [fixed("zmin"), prescribed("zmax", -1.2, "z")])
    with pytest.raises(SolverError) as info:
        solve(prob, n_steps=4, settings=NewtonSettings(max_cutbacks=2, max_iterations=10))
    err = info.value
    assert "load step" in str(err) and err.failed_step is not None
    last = err.last_converged
    assert last is not None and 0.0 < last.load_factor < 1.0
    assert np.all(np.isfinite(last.positions))
    top = mesh.node_set("zmax")
    assert last.displacement[top, 2] == pytest.approx(-1.2 * last.load_factor)


def test_unconstrained_rigid_body_motion_is_reported():
    mesh = box_mesh((1, 1, 1), (1.0, 1.0, 1.0))
    with pytest.raises(SingularSystemError, match="no displacement constraints"):
        solve(Problem(mesh, NeoHookean(c1=1e3), [], [Gravity((0, 0, -9.81))]))
    with pytest.raises(SingularSystemError, match="translation x"):
        solve(Problem(mesh, NeoHookean(c1=1e3), [fixed("zmin", "z")], [Gravity((0, 0, -9.81))]))


@pytest.mark.parametrize("kwargs, match", [
    (dict(c1=0.0), "c1"), (dict(c1=-5.0), "c1"), (dict(c1=float("nan")), "c1"),
    (dict(c1=1.0, density=0.0), "density"), (dict(c1=1.0, kappa=-1.0), "kappa"),
])
def test_bad_material_parameters(kwargs, match):
    with pytest.raises(MaterialError, match=match):
        NeoHookean(**kwargs)


def test_bad_loads_and_constraints():
    mesh = box_mesh((1, 1, 1), (1.0, 1.0, 1.0))
    with pytest.raises(InputError, match="Gravity"):
        solve(Problem(mesh, NeoHookean(c1=1e3), [fixed("zmin")], [Gravity((0, np.nan, -9.81))]))
    with pytest.raises(InputError, match="NaN"):
        Problem(mesh, NeoHookean(c1=1e3), [prescribed("zmax", np.nan, "z")]).dirichlet()
    with pytest.raises(MeshError, match="node set 'nope'"):
        Problem(mesh, NeoHookean(c1=1e3), [fixed("nope")]).dirichlet()
    with pytest.raises(MaterialError, match="no material for tissue labels"):
        Problem(mesh.replace(element_labels=[7], tissue_labels=(7,)), {1: NeoHookean(c1=1e3)})
    with pytest.raises(MeshError, match="not in tissue_labels"):
        mesh.replace(element_labels=[7])


def test_bad_meshes():
    with pytest.raises(MeshError, match="non-finite"):
        Mesh(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, np.nan]]), [[0, 1, 2, 3]], "tetra")
    with pytest.raises(MeshError, match="empty"):
        Mesh(np.zeros((0, 3)), np.zeros((0, 4), dtype=int), "tetra")
    inverted = Mesh(np.array([[0, 0, 0], [0, 1, 0], [1, 0, 0], [0, 0, 1.0]]), [[0, 1, 2, 3]], "tetra")
    with pytest.raises(MeshError, match="inverted or degenerate"):
        solve(Problem(inverted, NeoHookean(c1=1e3), [fixed([0, 1, 2])]))
    flat = Mesh(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0.0]]), [[0, 1, 2, 3]], "tetra")
    with pytest.raises(MeshError, match="inverted or degenerate"):
        solve(Problem(flat, NeoHookean(c1=1e3), [fixed([0, 1, 2])]))


def _uniaxial_nominal_stress(mesh, mat, stretch, axis):
    names = "xyz"
    cons = [fixed("xmin", "x"), fixed("ymin", "y"), fixed("zmin", "z"),
            prescribed(f"{names[axis]}max", stretch - 1.0, names[axis])]
    sol = solve(Problem(mesh, mat, cons), n_steps=4)
    return sol.reaction_forces[mesh.node_set(f"{names[axis]}max"), axis].sum(), sol


def test_transversely_isotropic_along_and_across_fibres():
    """Incompressible closed forms. Along the fibre, stretched: P = 2 C1 (l - l^-2)
    + 2 c2 l (l^2 - 1); compressed, the cross-section term c2/2 (Kbar - 1)^2 with
    Kbar = l^-2 gives P = 2 C1 (l - l^-2) - 2 c2 l^-3 (l^-2 - 1). Across it the lateral
    stretches differ, found by minimising the 1-D energy W(l, m) over the fibre stretch m."""
    c1, c2, l = 1000.0, 3000.0, 1.4
    mesh = box_mesh((2, 2, 2), (1.0, 1.0, 1.0))
    mat = TransverselyIsotropic(c1=c1, c2=c2, fibre=(0, 0, 1), kappa_ratio=1e5)
    P_along, _ = _uniaxial_nominal_stress(mesh, mat, l, axis=2)
    assert P_along == pytest.approx(2 * c1 * (l - l ** -2) + 2 * c2 * l * (l * l - 1), rel=5e-4)
    # compressed along the fibre to 0.7, past 0.82 where the one-energy form
    # c2/2 (I4bar - 1)^2 would lose strong ellipticity (this coarse block itself
    # bifurcates near 0.67: its tangent has a negative eigenvalue at 0.65)
    lc = 0.7
    P_comp, _ = _uniaxial_nominal_stress(mesh, mat, lc, axis=2)
    assert P_comp == pytest.approx(2 * c1 * (lc - lc ** -2) - 2 * c2 * lc ** -3 * (lc ** -2 - 1), rel=5e-4)

    def W(l, m):
        # the fibre (z) stretch m: I4bar = m^2 in tension, Kbar = m^-2 in compression
        fib = (m * m - 1) ** 2 if m >= 1 else (1 / (m * m) - 1) ** 2
        return c1 * (l * l + m * m + 1 / (l * m) ** 2 - 3) + 0.5 * c2 * fib

    m_opt = optimize.minimize_scalar(lambda m: W(l, m), bounds=(0.3, 1.5), method="bounded",
                                     options={"xatol": 1e-12}).x
    h = 1e-6
    P_exact = (W(l + h, m_opt) - W(l - h, m_opt)) / (2 * h)   # dW/dl at the optimal m (envelope)
    P_across, sol = _uniaxial_nominal_stress(mesh, mat, l, axis=0)
    assert P_across == pytest.approx(P_exact, rel=5e-4)
    # the fibre (z) resists lateral contraction more than y does
    top_z = sol.positions[mesh.node_set("zmax"), 2].mean()
    assert top_z == pytest.approx(m_opt, rel=1e-3)
    assert P_along > 2 * P_across


def test_transversely_isotropic_stays_strongly_elliptic_under_fibre_compression():
    """The acoustic tensor Q(n) = d2W/dF dF [n, n] of the assembled energy (finite
    differences of the element's internal forces under homogeneous F) stays positive
    definite compressed along the fibre, where c2/2 (I4bar - 1)^2 alone gives a negative
    eigenvalue (for c2 = 2.37 C1 below a fibre stretch of about 0.76, the anisotropy-2
    phantom's truth stalled there)."""
    mesh = box_mesh((1, 1, 1), (1.0, 1.0, 1.0))
    ng = mesh.cell_type.n_gauss
    c1, c2 = 1.0, 2.37
    asm = Assembler(mesh, np.full((1, ng), c1), np.zeros((1, ng)), c2=np.full((1, ng), c2),
                    fibre=np.tile([1.0, 0.0, 0.0], (1, ng, 1)))
    X = mesh.nodes

    def energy(F):
        return asm.assemble(X @ F.T, tangent=False)[2]

    rng = np.random.default_rng(3)
    normals = rng.standard_normal((200, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    h = 1e-4
    for lam in (0.9, 0.72, 0.6):
        F = np.diag([lam, lam ** -0.5, lam ** -0.5])
        A = np.zeros((3, 3, 3, 3))
        for i, J, k, L in np.ndindex(3, 3, 3, 3):
            def w(s, t):
                G = F.copy()
                G[i, J] += s
                G[k, L] += t
                return energy(G)
            A[i, J, k, L] = (w(h, h) - w(h, -h) - w(-h, h) + w(-h, -h)) / (4 * h * h)
        q = min(np.linalg.eigvalsh(np.einsum("iJkL,J,L->ik", A, n, n)).min() for n in normals)
        assert q > 1.0 * c1, (lam, q)      # at least the matrix's 2 C1 over most directions


def test_staged_loading_with_ramps():
    """Load curves: gravity over (0, 0.5), then a stretch over (0.5, 1). Hyperelasticity
    without contact is path independent, so the end state equals the one-stage solve."""
    assert [ramp_factor((0.2, 0.6), t) for t in (0.0, 0.2, 0.4, 0.6, 1.0)] == pytest.approx([0, 0, 0.5, 1, 1])
    mesh = box_mesh((2, 2, 4), (0.02, 0.02, 0.04))
    mat = NeoHookean(c1=500.0)
    staged = Problem(mesh, mat, [fixed("zmin"), Displacement("zmax", "z", 0.01, ramp=(0.5, 1.0))],
                     [Gravity((0.0, -9.81, 0.0), ramp=(0.0, 0.5))])
    simple = Problem(mesh, mat, [fixed("zmin"), prescribed("zmax", 0.01, "z")], [Gravity((0.0, -9.81, 0.0))])
    a = solve(staged, n_steps=6)
    b = solve(simple, n_steps=3)
    assert np.abs(a.positions - b.positions).max() < 1e-9
    # the staged history really is staged: at load factor 0.4 the top has not moved yet
    dofs, hist = staged.dirichlet_history()
    top_z = 3 * mesh.node_set("zmax") + 2
    assert np.all(hist.at(0.4)[np.isin(dofs, top_z)] == 0.0)
    assert np.allclose(hist.at(0.75)[np.isin(dofs, top_z)], 0.005)


def test_step_control_grows_after_easy_steps_and_stops_at_ramp_ends():
    """The automatic step control: a load step converged in at most
    ``optimal_iterations`` corrections (without a shifted tangent) doubles
    the next increment; increments end at the ramps' starts and ends
    (must-points) and the staged solve still reaches the one-stage
    equilibrium. None keeps the earlier rule (x1.5 after at most 4
    iterations), and so does a frictional contact, whose increments are part
    of its answer."""
    mesh = box_mesh((2, 2, 4), (0.02, 0.02, 0.04))
    mat = NeoHookean(c1=500.0)
    staged = Problem(mesh, mat, [fixed("zmin"), Displacement("zmax", "z", 0.01, ramp=(0.3, 1.0))],
                     [Gravity((0.0, -9.81, 0.0), ramp=(0.0, 0.3))])
    sol = solve(staged, n_steps=8)
    lams = [s.load_factor for s in sol.steps if s.converged]
    assert all(s.converged for s in sol.steps)
    # 0.125, then doubled to 0.25 and stopped at the must-point 0.3; 0.3 + 0.5; the rest
    np.testing.assert_allclose(lams, [0.125, 0.3, 0.8, 1.0])
    simple = Problem(mesh, mat, [fixed("zmin"), prescribed("zmax", 0.01, "z")], [Gravity((0.0, -9.81, 0.0))])
    assert np.abs(sol.positions - solve(simple, n_steps=3).positions).max() < 1e-9
    old = solve(staged, n_steps=8, settings=NewtonSettings(optimal_iterations=None, extrapolate=False))
    np.testing.assert_allclose([s.load_factor for s in old.steps],
                               [0.125, 0.3, 0.58125, 1.0])   # x1.5 to the must-point, x1.5 twice
    # friction: the same increments with and without optimal_iterations
    box = box_mesh((2, 2, 1), (0.02, 0.02, 0.01))
    law = Frictional(cn=1e8, ct=1e8, mu=0.5)
    fric = Problem(box, mat, [fixed("zmax", "z"), prescribed("zmax", 0.002, "x")], [],
                   contacts=[Contact(RigidPlate((0, 0, 0), (0, 0, 1)), law, slave="zmin")])
    a = solve(fric, n_steps=8, check_supports=False)
    b = solve(fric, n_steps=8, check_supports=False, settings=NewtonSettings(optimal_iterations=None))
    assert [s.load_factor for s in a.steps] == [s.load_factor for s in b.steps]


def test_step_with_no_load_yet_converges():
    """Before a ramp starts nothing acts: such steps converge at once instead of
    chasing a relative residual of round-off."""
    mesh = box_mesh((2, 2, 2), (0.02, 0.02, 0.02))
    prob = Problem(mesh, NeoHookean(c1=1e3), [fixed("zmin"), Displacement("zmax", "z", 0.004, ramp=(0.5, 1.0))])
    sol = solve(prob, n_steps=4)
    assert sol.converged and all(s.converged for s in sol.steps)
    assert sol.displacement[mesh.node_set("zmax"), 2] == pytest.approx(0.004)


def test_indefinite_tangent_shift_changes_the_path_not_the_equilibrium():
    """A hemisphere squeezed to half its height by frictionless plates: away
    from equilibrium the tangent has negative pivots, and the solver shifts
    it (Levenberg-Marquardt) into a descent direction. The shifted path and
    plain Newton reach the same equilibrium (to the Newton tolerance), and
    the force balance holds: the two plates push with equal and opposite
    total force."""
    R, travel = 0.05, 0.025
    mesh = hemisphere_mesh(R, 8, dome="up", quadrant=True)
    law = Frictionless(cn=1e7, onset=1e-5)
    prob = Problem(mesh, NeoHookean(c1=1e3), [fixed("x0", "x"), fixed("y0", "y")],
                   contacts=[Contact(RigidPlate((0, 0, R), (0, 0, -1), translation=(0, 0, -travel)), law,
                                     slave="dome", name="top"),
                             Contact(RigidPlate((0, 0, 0), (0, 0, 1)), law, slave="base", name="bottom")])
    runs = {}
    for shift in (1e-3, 0.0):
        st = NewtonSettings(max_iterations=30, indefinite_shift=shift, mixed_pressure=False)
        sol = solve(prob, n_steps=4, settings=st)
        assert sol.converged
        runs[shift] = sol
    assert sum(s.shifted_iterations for s in runs[1e-3].steps) > 0          # the shift did act
    assert sum(s.shifted_iterations for s in runs[0.0].steps) == 0
    assert np.abs(runs[1e-3].positions - runs[0.0].positions).max() < 1e-6 * R
    # the mixed-pressure iteration's tangent stays positive definite on this
    # path: no shift, fewer factorisations, the same equilibrium
    mixed = solve(prob, n_steps=4, settings=NewtonSettings(max_iterations=30))
    assert sum(s.shifted_iterations for s in mixed.steps) == 0
    assert sum(s.factorizations for s in mixed.steps) < sum(s.factorizations for s in runs[1e-3].steps)
    assert np.abs(mixed.positions - runs[0.0].positions).max() < 1e-6 * R
    sol = runs[1e-3]
    top = sol.contact_forces[sol.contact["top"]["nodes"], 2].sum()
    fz = sol.contact_forces[:, 2].sum()
    assert top < 0 and abs(fz) < 1e-4 * abs(top)


def test_indefinite_shift_follows_the_negative_eigenvalue_down():
    """One barely negative eigenvalue (-2e-6 of the mean diagonal, as in
    NiftySim's breast compression at half the plate travel): the first
    shift is the configured 1e-3, later ones start a tenth below the last
    shift that worked and settle at the smallest rung that makes the matrix
    positive definite (1e-5), not below the floor of 1e-3 of the first try;
    every factorised matrix is positive definite."""
    ls = make_linear_solver("auto", symmetric=True)
    if not getattr(ls, "symmetric", False) or "negative_eigenvalues" not in ls.info():
        pytest.skip("the linear solver reports no inertia (no PARDISO)")
    rng = np.random.default_rng(0)
    n = 40
    Q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    lam = np.linspace(1.0, 2.0, n)
    lam[0] = -2e-6 * lam.mean()
    A = sp.csr_matrix(Q @ np.diag(lam) @ Q.T)
    d = np.abs(A.diagonal()).mean()
    st = NewtonSettings(indefinite_shift=1e-3)
    memory, rec = {}, StepRecord(step=0, load_factor=1.0, converged=False)
    shifts = []
    for _ in range(6):
        As = _factorize_descent(ls, A, st, rec, memory)
        assert _negative_pivots(ls) == 0
        shifts.append((As - A).diagonal().mean() / d)
    np.testing.assert_allclose(shifts, [1e-3, 1e-4, 1e-5, 1e-5, 1e-5, 1e-5], rtol=1e-9)
    # the rungs tried: 1, 1, 1, then 1e-6 (fails) + 1e-5 three times
    assert rec.shifted_iterations == 3 + 2 * 3
    # a positive definite matrix is factorised as it is
    B = (A + sp.identity(n) * 0.1).tocsr()
    assert _factorize_descent(ls, B, st, rec, memory) is B
    assert rec.shifted_iterations == 9


def test_single_precision_pardiso_is_refined_to_double_accuracy():
    """float32 factors, refined in double: the solution of a badly scaled
    SPD system (eigenvalues 1e-6..1, the soft modes of a squeezed body) and
    of an indefinite one agree with the double-precision solve to 1e-9, and
    the inertia the shift relies on is the same."""
    try:
        single = make_linear_solver("pardiso-single")
    except Exception as exc:          # no MKL here
        pytest.skip(f"PARDISO unavailable ({exc})")
    double = make_linear_solver("pardiso")
    assert single.name == "pardiso-sym-single"
    rng = np.random.default_rng(3)
    n = 60
    Q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    b = rng.standard_normal(n)
    for lam in (np.logspace(-6, 0, n), np.concatenate([[-1e-3, -0.5], np.linspace(0.01, 1.0, n - 2)])):
        A = sp.csr_matrix(Q @ np.diag(lam) @ Q.T)
        x = np.linalg.solve(A.toarray(), b)
        for ls in (single, double):
            ls.factorize(A)
            y = ls.solve(b)
            assert np.linalg.norm(y - x) < 1e-9 * np.linalg.norm(x)
            assert ls.info()["negative_eigenvalues"] == int(np.sum(lam < 0))
        assert single.refinements >= 1          # the float32 solve alone is not that accurate
    assert single.fallbacks == 0
    # beyond float32's reach (cond 3e7) the refinement stalls and the solve is redone in double
    A = sp.csr_matrix(Q @ np.diag(np.logspace(-7.5, 0, n)) @ Q.T)
    single.factorize(A)
    y = single.solve(b)
    assert single.fallbacks == 1
    assert np.linalg.norm(A @ y - b) < 1e-9 * np.linalg.norm(b)
    with pytest.raises(ValueError, match="precision"):
        type(double)(precision="half")


def test_negative_eigenvalues_mark_a_column_past_euler_buckling():
    """The inertia at convergence against Euler's clamped-clamped column.

    A square column (h/L = 0.1) compressed straight by its end displacement
    stays straight (the symmetric problem gives Newton no push sideways),
    so beyond the critical strain it converges to an unstable equilibrium.
    Euler: eps_cr = 4 pi^2 I / (A L^2) = pi^2 h^2 / (3 L^2), with both
    bending planes at once (two negative eigenvalues); the second,
    antisymmetric mode at 2.046 eps_cr adds two more. Linear hexahedra
    are a little stiff in bending (here both thresholds lie ~7 % high),
    hence the margins.
    """
    L, h = 0.1, 0.01
    mesh = box_mesh((2, 2, 20), (h, h, L))
    eps_cr = np.pi ** 2 * h ** 2 / (3 * L ** 2)

    def negative(factor, **kw):
        prob = Problem(mesh, NeoHookean(c1=1e3), [fixed("zmin"), prescribed("zmax", (0.0, 0.0, -factor * eps_cr * L))])
        sol = solve(prob, n_steps=4, **kw)
        assert np.abs(sol.displacement[:, :2]).max() < 0.05 * h      # it stayed straight
        return sol.negative_eigenvalues

    assert negative(0.9) == 0
    assert negative(1.25) == 2
    assert negative(2.5) == 4
    assert negative(2.5, settings=NewtonSettings(check_stability=False)) is None
    assert negative(2.5, linear_solver="superlu") is None       # SuperLU reports no inertia


def test_pardiso_releases_its_factors(monkeypatch):
    """MKL holds PARDISO's factors outside Python: dropped solvers must free
    them (phase -1). Ten factorised and dropped solvers grow the process by
    less than two solvers' factors as PARDISO itself reports them (iparm 16,
    17); without the release each kept its own (75 MB per 64k-DOF
    Laplacian, which grew a full-size diagnosis' workers to 10 GB). And
    ``solve`` closes the solver it made itself."""
    try:
        linear.PardisoSolver()
    except Exception as exc:          # no MKL here
        pytest.skip(f"PARDISO unavailable ({exc})")
    n = 30
    L = sp.diags([-1.0, 2.1, -1.0], [-1, 0, 1], shape=(n, n))
    I1 = sp.identity(n)
    A = (sp.kron(sp.kron(L, I1), I1) + sp.kron(sp.kron(I1, L), I1) + sp.kron(sp.kron(I1, I1), L)).tocsr()
    b = np.ones(A.shape[0])
    proc = psutil.Process()

    def factor_and_drop():
        ls = linear.PardisoSolver()
        ls.factorize(A)
        x = ls.solve(b)
        assert np.linalg.norm(A @ x - b) < 1e-10 * np.linalg.norm(b)
        kib = max(int(ls._ps.iparm[15]), int(ls._ps.iparm[16]))   # peak analysis / factor memory
        del ls
        gc.collect()
        return kib

    factor_and_drop()                  # MKL's own start-up allocations
    rss0 = proc.memory_info().rss
    kib = [factor_and_drop() for _ in range(10)]
    grown = proc.memory_info().rss - rss0
    assert min(kib) > 5_000                              # the check can see a leak: 10 x 5 MB at least
    assert grown < 2 * 1024 * max(kib), (grown, kib)
    # close() frees now, and the solver factorises again afterwards
    ls = linear.PardisoSolver()
    ls.factorize(A)
    ls.close()
    ls.factorize(A)
    assert np.linalg.norm(A @ ls.solve(b) - b) < 1e-10 * np.linalg.norm(b)

    made = []
    real = linear.make_linear_solver

    def recording(*args, **kwargs):
        made.append(real(*args, **kwargs))
        made[-1].close = lambda: made.append("closed")
        return made[-1]

    monkeypatch.setattr("itkbiomech.mechanics.solver.make_linear_solver", recording)
    mesh = box_mesh((2, 2, 2), (0.02, 0.02, 0.02))
    solve(Problem(mesh, NeoHookean(c1=1e3), [fixed("zmin")], [Gravity((0.0, 0.0, -9.81))]), n_steps=1)
    assert made[-1] == "closed"


def test_intermediate_tolerance_changes_the_path_not_the_final_equilibrium():
    """The hemisphere squeezed by frictionless plates, with the load steps
    before the last converged only to 1e-4: the final state is the one of
    the strict solve (both end at rtol 1e-8 on the last step), every step
    records the tolerance it met, and the loose steps take fewer iterations.
    With friction the option is ignored (the slip history makes the path
    part of the answer)."""
    R, travel = 0.05, 0.02
    mesh = hemisphere_mesh(R, 8, dome="up", quadrant=True)
    law = Frictionless(cn=1e7, onset=1e-5)

    def problem(base_law):
        return Problem(mesh, NeoHookean(c1=1e3), [fixed("x0", "x"), fixed("y0", "y")],
                       contacts=[Contact(RigidPlate((0, 0, R), (0, 0, -1), translation=(0, 0, -travel)),
                                         law, slave="dome", name="top"),
                                 Contact(RigidPlate((0, 0, 0), (0, 0, 1)), base_law, slave="base",
                                         name="bottom")])

    strict = solve(problem(law), n_steps=5, settings=NewtonSettings(max_iterations=30))
    loose = solve(problem(law), n_steps=5, settings=NewtonSettings(max_iterations=30, intermediate_rtol=1e-4))
    assert strict.converged and loose.converged
    done = [s for s in loose.steps if s.converged]
    assert all(s.rtol == 1e-4 for s in done[:-1]) and done[-1].rtol == 1e-8
    assert done[-1].relative_residuals[-1] <= 1e-8
    assert max(s.relative_residuals[-1] for s in done[:-1]) > 1e-8      # the loose steps did stop early
    n_strict = sum(s.iterations for s in strict.steps)
    n_loose = sum(s.iterations for s in loose.steps)
    assert n_loose < n_strict
    assert np.abs(loose.positions - strict.positions).max() < 1e-6 * R

    fric = solve(problem(Frictional(mu=0.3, cn=1e7, ct=1e6)), n_steps=5,
                 settings=NewtonSettings(max_iterations=30, intermediate_rtol=1e-4))
    assert all(s.rtol == 1e-8 for s in fric.steps)
    with pytest.raises(InputError, match="intermediate_rtol"):
        solve(problem(law), settings=NewtonSettings(intermediate_rtol=0.0))


def test_nodal_springs_hold_a_free_body_against_gravity():
    """A stiff block with no supports, every node tied to its reference by
    a spring k: under gravity it translates by m g / (n k) (the springs share
    the weight equally; the block barely deforms), Newton converges
    quadratically (the springs' tangent is consistent), and bad
    stiffnesses and explicit dynamics are refused."""
    mesh = box_mesh((2, 2, 2), (0.02, 0.02, 0.02))
    mat = NeoHookean(c1=1e6, kappa=1e8, density=1000.0)
    n = mesh.n_nodes
    weight = 1000.0 * 0.02 ** 3 * 9.81
    k = weight / (n * 1e-3)                       # 1 mm translation
    prob = Problem(mesh, mat, [], [Gravity((0.0, 0.0, -9.81)), NodalSpring(np.arange(n), k)])
    sol = solve(prob, n_steps=1)
    u = sol.displacement
    assert np.mean(u[:, 2]) == pytest.approx(-1e-3, rel=1e-4)
    assert np.abs(u[:, :2]).max() < 1e-6 and np.ptp(u[:, 2]) < 1e-5
    rel = sol.steps[-1].relative_residuals
    assert rel[-1] <= 1e-8 and len(rel) <= 3
    with pytest.raises(InputError, match="NodalSpring.stiffness"):
        solve(Problem(mesh, mat, [], [NodalSpring([0, 1], [1.0, np.nan])]))
    with pytest.raises(InputError, match="NodalSpring"):
        solve_explicit(prob, ExplicitSettings(time_step=1e-7, total_time=1e-6))


def test_nodal_pressure_continuation_reaches_the_direct_anp_equilibrium():
    """A bent, nearly incompressible tetrahedral cantilever: raising the nodal
    share of the volumetric energy from the standard element's equilibrium
    ends where the direct ANP solve does, and the ANP bar bends more (the
    standard tetrahedron locks)."""
    mesh = tetrahedralize(box_mesh((8, 2, 2), (0.08, 0.02, 0.02)))
    mat = NeoHookean(c1=3e4, kappa_ratio=500.0, density=1000.0)     # tip sag about a tenth of the length
    prob = Problem(mesh, mat, [fixed("xmin")], [Gravity((0.0, -9.81, 0.0))],
                   formulation="average_nodal_pressure")
    direct = solve(prob, n_steps=4)
    lines = []
    cont = solve_by_nodal_pressure_continuation(prob, n_steps=4, progress=lines.append)
    scale = np.abs(direct.displacement).max()
    assert np.abs(cont.positions - direct.positions).max() < 1e-6 * scale
    assert lines[0].startswith("standard element") and lines[-1].startswith("nodal weight 1")
    std = solve(Problem(mesh, mat, [fixed("xmin")], [Gravity((0.0, -9.81, 0.0))], formulation="standard"),
                n_steps=4)
    assert -direct.displacement[:, 1].min() > 1.2 * -std.displacement[:, 1].min()
    # a prescribed stretch is held where the standard solve put it, not applied twice
    pull = Problem(mesh, mat, [fixed("xmin"), prescribed("xmax", 0.01, "x")], [Gravity((0.0, -9.81, 0.0))],
                   formulation="average_nodal_pressure")
    cont = solve_by_nodal_pressure_continuation(pull, n_steps=4)
    assert np.abs(cont.positions - solve(pull, n_steps=4).positions).max() < 1e-6 * scale
    assert cont.problem is pull
    with pytest.raises(InputError, match="average_nodal_pressure"):
        solve_by_nodal_pressure_continuation(Problem(mesh, mat, [fixed("xmin")], formulation="standard"))
    with pytest.raises(InputError, match="nodal_pressure_weight"):
        Problem(mesh, mat, [fixed("xmin")], formulation="average_nodal_pressure", nodal_pressure_weight=1.5)
