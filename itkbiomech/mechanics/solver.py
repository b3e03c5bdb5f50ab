"""Newton's method with load stepping, cut-back and line search."""

from __future__ import annotations

import logging
import time
import warnings
from dataclasses import dataclass, field, replace

import numpy as np
import scipy.sparse as sp
from tqdm.auto import tqdm

from ..errors import InputError, SingularSystemError, SolverError
from ..units import M_TO_MM
from .assembly import Assembler
from .contact import ContactState, Frictional
from .linear import LinearSolver, make_linear_solver
from .problem import Problem

log = logging.getLogger("itkbiomech.mechanics")


@dataclass(frozen=True)
class NewtonSettings:
    """Tolerances and limits of the nonlinear solve.

    Parameters
    ----------
    rtol : float
        Converged when the free-DOF residual norm is below ``rtol`` times the
        force scale (the larger of the applied load and the reactions).
    max_iterations : int
        Newton iterations per load step before the step is cut back.
    max_cutbacks : int
        Consecutive halvings of a failing load increment before giving up.
    line_search : bool
        Backtrack out of inverted elements and damp steps that overshoot
        (residual projected on the search direction).
    min_increment : float
        Smallest load-factor increment tried.
    freeze_contact_after : int
        Iterations after which the contact open/closed and stick/slip sets
        are held fixed (checked against the true sets at convergence).
    support_regularization : float
        When only contact holds the body, this fraction of the mean tangent
        diagonal is added to the tangent (never to the residual, so the
        converged equilibrium is unchanged) to steer Newton through
        directions that the contact has not yet closed.
    indefinite_shift : float
        Where a symmetric tangent has negative pivots (PARDISO reports the
        inertia), it is shifted by a fraction of its mean absolute
        diagonal, raised tenfold until positive definite, so that the step
        descends the potential energy (see ``_factorize_descent``). This is
        the first fraction tried; after a shifted factorisation the next
        one starts a tenth below the shift that worked (down to a
        thousandth of this value), so that the shift
        follows the most negative eigenvalue down instead of staying
        orders of magnitude above it. 0 turns it off; solvers that report
        no inertia (SuperLU, unsymmetric PARDISO for friction) never shift.
    extrapolate : bool, optional
        Start each load step from the secant extrapolation of the last two
        converged states (``x + dlam / dlam_prev (x - x_prev)``) instead of
        the last converged state, when that start inverts no element; the
        mixed iteration's element pressures are extrapolated alike. Nodes
        carried by a moving plate then start on the plate instead of
        ``travel / n_steps`` inside it. After a failed try the next try
        starts from the converged state. Changes the Newton path only: the
        equilibria are the same. None (default): on unless a contact is
        frictional (where the start could pick another stick/slip state).
        With the mixed pressure it took the hemisphere's 50 % compression
        (``bench contact --case plates``) from 38 to 32 Newton iterations;
        with the geometric pressure the extrapolated shape's volume error
        had made the compression phantom's tangents indefinite (a third
        more iterations).
    check_stability : bool
        After the last load step, factorise the tangent at the converged
        state once more and count its negative eigenvalues (the inertia
        that PARDISO reports for symmetric tangents; other solvers and
        frictional, unsymmetric tangents cannot tell). More than zero means
        the state is a saddle point of the potential energy: an unstable
        equilibrium, which a real body would leave, and near which a
        perturbed problem need not converge. Costs one factorisation.
    intermediate_rtol : float, optional
        Looser tolerance for the load steps before the last one (the last
        step, load factor 1, always converges to ``rtol``). For a
        hyperelastic body with frictionless, tied or no contact the final
        equilibrium does not depend on the path, so the intermediate states
        only have to be close enough to start the next step from. Ignored
        (every step uses ``rtol``) when a contact is frictional: there the
        slip history makes the path part of the answer. None: ``rtol``
        everywhere.
    max_increment : float
        Largest load-factor increment the step control grows to (1: no
        limit); a smaller value samples a load curve densely (with
        ``solve(on_step=...)``).
    mixed_pressure : bool
        For elements with one pressure each (mean dilatation; the linear
        tetrahedron; not average nodal pressure): iterate as the mixed
        (u, p) element does, its pressure an unknown that each correction
        updates by the linearised volume change
        (``Assembler.linearised_pressure``), and use that pressure in the
        tangent's initial-stress terms. The residual is the element's own,
        so the equilibria are unchanged; only the Newton path differs. The
        pressure of the displaced geometry, ``kappa (v_e / V_e - 1)``,
        carries the volume error that is quadratic in the correction, times
        the bulk modulus: after a large correction of a compressed, nearly
        incompressible body it is many times the shear stress, the tangent
        turns indefinite and the corrections have to be shifted
        (``indefinite_shift``). At a converged state the two pressures
        agree; the tangent ``solve`` keeps there (stability check,
        ``keep_tangent``) is assembled with the geometric one.
    optimal_iterations : int, optional
        Step control (FEBio's automatic stepper is the model): the next
        increment doubles after a load step that converged at its first try
        in at most this many Newton corrections without a shifted
        (indefinite) tangent, stays after a harder one (or one that needed a
        cut-back) and halves after a failed try; increments
        end at every ramp's start and end (must-points, so that no step
        straddles a kink of the load curve). A contact-driven step costs
        about as many corrections whatever its size (the contact zone's
        edge is sorted out first), so growing is what saves them. Ignored
        where a contact is frictional: there the increments are part of
        the answer (the slip history), and steps grow by 1.5 only after at
        most 4 corrections, as they do everywhere with None.
    """

    rtol: float = 1e-8
    max_iterations: int = 25
    max_cutbacks: int = 10
    line_search: bool = True
    min_increment: float = 1e-6
    divergence_factor: float = 1e6
    max_augmentations: int = 20
    freeze_contact_after: int = 6
    support_regularization: float = 1e-8
    indefinite_shift: float = 1e-3
    extrapolate: bool | None = None
    intermediate_rtol: float | None = None
    check_stability: bool = True
    max_increment: float = 1.0
    mixed_pressure: bool = True
    optimal_iterations: int | None = 10


@dataclass
class StepRecord:
    """Convergence record of one attempted load step."""

    step: int
    load_factor: float
    converged: bool
    iterations: int = 0
    residual_norms: list = field(default_factory=list)
    relative_residuals: list = field(default_factory=list)
    line_search_factors: list = field(default_factory=list)
    assembly_s: float = 0.0
    solve_s: float = 0.0
    augmentations: int = 0
    contact_refreezes: int = 0
    shifted_iterations: int = 0
    factorizations: int = 0       # tangent factorisations, shifted ones included
    corrections: int = 0          # Newton corrections solved for, a failed try's too
    extrapolated: bool = False
    rtol: float = 0.0             # the tolerance this step converged to (or tried)
    reason: str = ""

    def as_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


@dataclass(frozen=True)
class Solution:
    """A converged (or last converged) state.

    Attributes
    ----------
    problem : Problem
    positions : ndarray (n_nodes, 3)
        Deformed nodal coordinates, m.
    load_factor : float
        1.0 for a complete solve.
    internal_forces : ndarray (n_nodes, 3)
        Internal (elastic) nodal forces, N.
    reaction_forces : ndarray (n_nodes, 3)
        Force the supports exert on the body (internal minus external
        force) at constrained DOFs, zero elsewhere, N.
    strain_energy : float
        J.
    steps : tuple of StepRecord
        Every attempted load step, failed ones included.
    contact : dict
        Per contact pair: slave ``nodes``, ``gap`` (m), ``pressure`` (Pa),
        ``slip`` (m) and ``status`` (0 open, 1 stick/closed, 2 slip).
    contact_forces : ndarray (n_nodes, 3) or None
        Forces of the rigid bodies on the body's nodes, N.
    contact_seconds : float
        Wall time spent in contact search and contact forces, s.
    negative_eigenvalues : int or None
        Negative eigenvalues of the tangent at the converged state (see
        ``NewtonSettings.check_stability``); 0 for a stable equilibrium,
        None where the linear solver cannot tell or the solve stopped short.
    tangent : Tangent or None
        With ``solve(keep_tangent=True)``: the factorised tangent at the
        converged state, for parameter sensitivities
        (:class:`~itkbiomech.mechanics.sensitivity.Tangent`); its owner
        closes it.
    """

    problem: Problem
    positions: np.ndarray
    load_factor: float
    internal_forces: np.ndarray
    reaction_forces: np.ndarray
    strain_energy: float
    steps: tuple
    linear_solver: str = ""
    contact: dict = field(default_factory=dict)
    contact_forces: np.ndarray | None = None
    contact_seconds: float = 0.0
    negative_eigenvalues: int | None = None
    tangent: object | None = None

    @property
    def reference_positions(self) -> np.ndarray:
        return self.problem.mesh.nodes

    @property
    def displacement(self) -> np.ndarray:
        """Nodal displacement, m, shape (n_nodes, 3)."""
        return self.positions - self.problem.mesh.nodes

    @property
    def converged(self) -> bool:
        return self.load_factor >= 1.0 - 1e-12

    @property
    def newton_iterations(self) -> list:
        return [s.iterations for s in self.steps if s.converged]

    def deformed_mesh(self):
        """The mesh in its deformed configuration (same topology and sets)."""
        return self.problem.mesh.with_nodes(self.positions)


_MODE_NAMES = ["translation x", "translation y", "translation z",
               "rotation about x", "rotation about y", "rotation about z"]


def check_rigid_body_constraint(nodes: np.ndarray, constrained_dofs: np.ndarray) -> None:
    """Raise :class:`SingularSystemError` if the supports leave a rigid-body mode free."""
    c = nodes.mean(axis=0)
    X = nodes - c
    scale = max(np.abs(X).max(), 1e-300)
    n = len(nodes)
    modes = np.zeros((3 * n, 6))
    for i in range(3):
        modes[i::3, i] = 1.0
    e = np.eye(3)
    for k in range(3):
        modes[:, 3 + k] = (np.cross(e[k], X) / scale).ravel()
    M = modes[constrained_dofs]
    if M.shape[0] == 0:
        raise SingularSystemError(
            "the problem has no displacement constraints: all six rigid-body motions are free "
            "(fix or prescribe some nodes)")
    _, s, vt = np.linalg.svd(M, full_matrices=True)
    s = np.concatenate([s, np.zeros(6 - len(s))]) if len(s) < 6 else s
    free = np.flatnonzero(s < 1e-10 * max(s.max(), 1.0))
    if free.size:
        names = []
        for idx in free:
            v = vt[idx]
            names.append(" + ".join(f"{v[j]:.2g} {_MODE_NAMES[j]}" for j in np.flatnonzero(np.abs(v) > 1e-6)))
        raise SingularSystemError(
            "the constraints leave rigid-body motion free (the tangent is singular): "
            + "; ".join(names) + ". Add supports that stop it.")


class _Reducer:
    """Extract the free-free block of a CSR matrix by a precomputed gather."""

    def __init__(self, K: sp.csr_matrix, free: np.ndarray):
        n = K.shape[0]
        self.free_idx = np.flatnonzero(free)
        newnum = -np.ones(n, dtype=np.int64)
        newnum[self.free_idx] = np.arange(self.free_idx.size)
        rows = np.repeat(np.arange(n), np.diff(K.indptr))
        keep = free[rows] & free[K.indices]
        self.gather = np.flatnonzero(keep)
        counts = np.bincount(rows[self.gather], minlength=n)[self.free_idx]
        self.indptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        self.indices = newnum[K.indices[self.gather]].astype(np.int32)
        self.shape = (self.free_idx.size, self.free_idx.size)

    def __call__(self, K):
        A = sp.csr_matrix((K.data[self.gather], self.indices, self.indptr), shape=self.shape)
        A.has_sorted_indices = True
        return A


def make_assembler(problem: Problem):
    """The :class:`Assembler` of a problem's mesh and materials, and the density per Gauss point (kg/m^3)."""
    c1, kappa, rho = problem.gauss_point_properties()
    c2, fibre = problem.gauss_point_fibres()
    asm = Assembler(problem.mesh, c1, kappa, formulation=problem.formulation,
                    nodal_weight=problem.nodal_pressure_weight,
                    c2=c2, fibre=fibre, law_terms=problem.gauss_point_laws())
    return asm, rho


# complexity: load stepping with cut-backs, warm starts and the stability check
def solve(problem: Problem, *, n_steps: int = 10, settings: NewtonSettings | None = None,  # noqa: C901
          linear_solver: str | LinearSolver = "auto", initial_positions: np.ndarray | None = None,
          progress: bool = False, check_supports: bool = True,
          check_initial_contact: bool = True, on_step=None, keep_tangent: bool = False) -> Solution:
    """Solve a quasi-static problem by Newton's method with load stepping.

    Loads and prescribed displacements ramp linearly with the load factor
    from 0 to 1 over ``n_steps`` equal increments; an increment that does not
    converge (divergence, NaN, inverted elements, iteration limit) is halved
    and retried, and increments grow again after easy steps.

    Parameters
    ----------
    problem : Problem
    n_steps : int
        Initial number of equal load increments.
    settings : NewtonSettings, optional
    linear_solver : str or LinearSolver
        ``"auto"`` (PARDISO, else SuperLU with METIS), or a solver instance.
    initial_positions : ndarray (n_nodes, 3), optional
        Starting configuration (m) at load factor 0; default the reference.
    progress : bool
        Show a tqdm progress bar of the load factor.
    check_supports : bool
        Check that the supports stop all rigid-body motion.
    check_initial_contact : bool
        Refuse a start in which the body penetrates a plate (more than 1e-3
        of the mesh size); the unloaded-state iteration turns it off, as its
        first iterate is the loaded shape, pressed into its plate.
    on_step : callable, optional
        Called with the :class:`Solution` of every converged load step (its
        ``load_factor`` below 1 until the last): the load path, for example
        a force-displacement curve.
    keep_tangent : bool
        Factorise the tangent at the converged state and keep it, with the
        contact history of the last load step, in ``Solution.tangent``
        (:class:`~itkbiomech.mechanics.sensitivity.Tangent`): parameter
        sensitivities then cost one back-substitution each. The caller
        closes it (it holds the solver's factors).

    Returns
    -------
    Solution

    Raises
    ------
    SolverError
        After all cut-backs; ``error.last_converged`` holds the last
        converged :class:`Solution` and ``error.failed_step`` the step index.
    SingularSystemError
        Unconstrained rigid-body motion.
    """
    settings = settings or NewtonSettings()
    if int(n_steps) < 1:
        raise InputError(f"n_steps must be >= 1, got {n_steps}")
    if not 0.0 < settings.max_increment <= 1.0:
        raise InputError(f"NewtonSettings.max_increment must lie in (0, 1], got {settings.max_increment!r}")
    mesh = problem.mesh
    asm, rho = make_assembler(problem)
    kappa = asm.kappa
    fext = problem.external_force_history(asm, rho)
    cdofs, cvals = problem.dirichlet_history()
    supported = True
    springs = problem.nodal_springs()
    held_by_springs = bool(np.any(springs[1] > 0))
    if check_supports:
        try:
            check_rigid_body_constraint(mesh.nodes, cdofs)
        except SingularSystemError:
            # springs to the reference hold the body themselves (a singular
            # tangent is still caught by the linear solve); otherwise
            # contact has to hold it
            if not problem.contacts and not held_by_springs:
                raise
            supported = held_by_springs
    free = np.ones(asm.n_dof, dtype=bool)
    free[cdofs] = False
    unsymmetric = any(isinstance(c.law, Frictional) for c in problem.contacts)
    step_settings = settings               # the load steps before the last one
    if settings.intermediate_rtol is not None:
        if not settings.intermediate_rtol > 0:
            raise InputError(f"NewtonSettings.intermediate_rtol must be > 0 or None, got "
                             f"{settings.intermediate_rtol}")
        if not unsymmetric:            # friction: the path is part of the answer
            step_settings = replace(settings, rtol=max(settings.rtol, settings.intermediate_rtol))
    own_solver = isinstance(linear_solver, str)
    ls = make_linear_solver(linear_solver, symmetric=not unsymmetric) if own_solver else linear_solver

    X = mesh.nodes.ravel().copy()
    x = X.copy() if initial_positions is None else np.asarray(initial_positions, dtype=float).ravel().copy()
    if x.shape != X.shape or not np.all(np.isfinite(x)):
        raise InputError(f"initial_positions must be a finite array of shape {mesh.nodes.shape}")
    u_c0 = x[cdofs] - X[cdofs]
    system = _System(asm, [ContactState(c, mesh, x) for c in problem.contacts],
                     regularize=0.0 if supported else settings.support_regularization,
                     springs=springs)
    # Residual forces below this are round-off (the bulk stress times an area
    # at machine precision): a step with no load yet (a later ramp) is then
    # converged instead of chasing a relative residual of noise.
    system.force_floor = 1e-13 * float(kappa.max()) * mesh.bounding_box_diagonal() ** 2
    if check_initial_contact:
        system.check_initial_penetration(x)
    reducer = None
    records = []
    lam = 0.0
    dlam = min(1.0 / int(n_steps), settings.max_increment)
    must = _must_points(problem)
    extrapolate = settings.extrapolate if settings.extrapolate is not None else not unsymmetric
    mixed = settings.mixed_pressure and asm.element_pressure
    stability = settings.check_stability and getattr(ls, "symmetric", False)
    grow_easy = settings.optimal_iterations is not None and not unsymmetric
    r_conv, _, W_conv, bad = system.evaluate(x, 0.0, tangent=False)
    if bad.size:
        raise SolverError(f"initial configuration has {bad.size} inverted elements, e.g. {bad[:10].tolist()}")

    def make_solution(xs, lam_s, r_s, W_s, negative=None, tangent=None):
        # r_s = f_int - f_contact; the supports carry what is left of f_ext
        react = np.zeros(asm.n_dof)
        react[cdofs] = (r_s - fext.at(lam_s))[cdofs]
        fc = system.contact_forces(xs, lam_s)
        return Solution(problem, xs.reshape(-1, 3).copy(), lam_s, (r_s + fc).reshape(-1, 3),
                        react.reshape(-1, 3), W_s, tuple(records), ls.name,
                        {st.contact.name: st.result_fields() for st in system.contacts},
                        fc.reshape(-1, 3), system.contact_s, negative, tangent)

    bar = None
    if progress:
        bar = tqdm(total=1.0, desc="load", unit="", bar_format="{l_bar}{bar}| {n:.3f}/1 [{elapsed}]")
    cutbacks = 0
    step = 0
    x_prev, lam_prev = None, None        # the converged state before x (secant predictor)
    K_conv, negative, tangent = None, None, None
    history = None                       # the contact history the last step converged with
    try:
        while lam < 1.0 - 1e-12:
            lam_new = min(1.0, lam + dlam)
            ahead = must[(must > lam + 1e-12) & (must < lam_new - 1e-12)]
            if ahead.size:
                lam_new = float(ahead[0])
            rec = StepRecord(step=step, load_factor=lam_new, converged=False)
            records.append(rec)
            saved = system.save()
            x_start, p_start = x, None
            if extrapolate and x_prev is not None and cutbacks == 0:
                ratio = (lam_new - lam) / (lam - lam_prev)
                x_try = x + ratio * (x - x_prev)
                if mesh.inverted_elements(x_try.reshape(-1, 3)).size == 0:
                    x_start = x_try
                    rec.extrapolated = True
                    if mixed:
                        # the pressure extrapolated like the positions: the
                        # extrapolated geometry's own carries its volume error
                        p_now = asm.element_pressures(x)
                        p_start = p_now + ratio * (p_now - asm.element_pressures(x_prev))
            st_step = settings if lam_new >= 1.0 else step_settings
            rec.rtol = st_step.rtol
            out = _newton_step(system, ls, x_start, lam_new, fext, cdofs, cvals, u_c0, X, free,
                               st_step, rec, reducer, p_start)
            for _aug in range(settings.max_augmentations):
                if out is None or not system.needs_augmentation():
                    break
                system.augment()
                rec.augmentations += 1
                out = _newton_step(system, ls, out[0], lam_new, fext, cdofs, cvals, u_c0, X,
                                   free, st_step, rec, out[3])
            else:
                if out is not None and system.needs_augmentation():
                    rec.reason = (f"penetration still above the augmented-Lagrangian tolerance after "
                                  f"{settings.max_augmentations} updates")
                    warnings.warn(f"load step {step}: {rec.reason}", stacklevel=2)
            if out is not None:
                x_prev, lam_prev = x, lam
                x, r_conv, W_conv, reducer, K_conv = out
                if mixed and lam_new >= 1.0 - 1e-12 and (stability or keep_tangent):
                    # the tangent kept at the end (stability check, sensitivities)
                    # is the element's own, with the geometric pressure; before
                    # the commit moves the contact history
                    K_conv = system.evaluate(x, lam_new)[1]
                if keep_tangent and lam_new >= 1.0 - 1e-12:
                    # before the commit moves the stick anchors: the residual
                    # this step converged to is the one to differentiate
                    history = [st.snapshot() for st in system.contacts]
                system.commit()
                rec.converged = True
                log.info("step %d: load %.4g converged in %d iterations (relative residuals %s)",
                         step, lam_new, rec.iterations,
                         " ".join(f"{v:.1e}" for v in rec.relative_residuals[-rec.iterations:]))
                lam = lam_new
                step += 1
                if bar is not None:
                    bar.update(lam - bar.n)
                after_cutback, cutbacks = cutbacks > 0, 0
                if grow_easy:
                    # easy: at the first try, in few corrections, no shifted tangent
                    # (doubling right after a cut-back retries what just failed)
                    if not after_cutback and rec.corrections <= settings.optimal_iterations \
                            and rec.shifted_iterations == 0:
                        dlam = min(settings.max_increment, dlam * 2.0)
                elif rec.iterations <= 4 and dlam < settings.max_increment:
                    dlam = min(settings.max_increment, dlam * 1.5)
                if on_step is not None:
                    on_step(make_solution(x, lam, r_conv, W_conv))
            else:
                system.restore(saved)        # multipliers and frozen sets of the failed try
                cutbacks += 1
                log.info("step %d at load %.4g failed (%s); cutting back", step, lam_new, rec.reason)
                dlam *= 0.5
                if cutbacks > settings.max_cutbacks or dlam < settings.min_increment:
                    last = make_solution(x, lam, r_conv, W_conv)
                    raise SolverError(
                        f"Newton failed at load step {step} (load factor {lam_new:.4g}, last converged "
                        f"{lam:.4g}) after {cutbacks} cut-backs: {rec.reason}. The last converged state "
                        f"is kept in error.last_converged.", last_converged=last, failed_step=step)
        if K_conv is not None and (stability or keep_tangent):
            # the last factorisation was of the iterate before x (and maybe shifted)
            ls.factorize(reducer(K_conv))
            if stability:
                negative = ls.info().get("negative_eigenvalues")
            if keep_tangent:
                from .sensitivity import Tangent

                tangent = Tangent(problem, x, K_conv, free, cdofs, ls, history,
                                  own_solver=own_solver, assembler=asm)
            if negative:
                log.warning("the converged state is unstable: its tangent has %d negative eigenvalue(s), a "
                            "saddle point of the potential energy (a perturbed problem may not converge near it)",
                            negative)
    finally:
        if bar is not None:
            bar.close()
        if own_solver and tangent is None:
            ls.close()      # the factors are not needed after the solve (and MKL would keep them)
    for st in system.contacts:
        if not st.ever_active:
            warnings.warn(f"contact {st.contact.name!r} never touched the body: its plate or "
                          f"surface stays clear of the slave surface over the whole load", stacklevel=2)
    return make_solution(x, lam, r_conv, W_conv, negative, tangent)


def _must_points(problem: Problem) -> np.ndarray:
    """Load factors in (0, 1) where a ramp of the problem starts or ends, sorted."""
    ramps = [getattr(c, "ramp", (0.0, 1.0)) for c in problem.constraints]
    ramps += [getattr(ld, "ramp", (0.0, 1.0)) for ld in problem.loads]
    ramps += [getattr(c.master, "ramp", (0.0, 1.0)) for c in problem.contacts]
    pts = {float(v) for r in ramps for v in r}
    return np.array(sorted(v for v in pts if 1e-12 < v < 1.0 - 1e-12))


class _System:
    """Elasticity plus contact: residual r = f_int - f_contact and its tangent."""

    def __init__(self, asm, contacts, *, regularize=0.0, springs=None):
        self.asm = asm
        # nodal springs to the reference (Problem.nodal_springs): DOFs, N/m
        self.spring_dofs, self.spring_k = springs if springs is not None else (np.zeros(0, int), np.zeros(0))
        self.X = asm.mesh.nodes.ravel()
        self._spring_pos = None       # CSR data positions of the springs' diagonal entries
        self.contacts = contacts
        self.regularize = regularize
        self.regularize0 = regularize
        self.force_floor = 0.0
        self.contact_s = 0.0          # wall time in contact search and forces, s
        self.shift_memory = {}        # the last shift of an indefinite tangent (_factorize_descent)
        for st in contacts:
            st.ever_active = False

    def check_initial_penetration(self, x):
        scale = self.asm.mesh.bounding_box_diagonal()
        for st in self.contacts:
            if st.tied:
                continue
            st.evaluate(x, 0.0, tangent=False)
            pen = st.penetration()
            if pen > 1e-3 * scale:
                raise InputError(
                    f"contact {st.contact.name!r}: the body penetrates the rigid plate by {pen * M_TO_MM:.3g} mm "
                    f"at the start (load factor 0); move the plate or the body apart (or, for a "
                    f"RigidSurface, check that its normals face the body: flip=True)")

    def evaluate(self, x, lam, *, tangent=True, pressure=None):
        r, K, W, bad = self.asm.assemble(x, tangent=tangent, pressure=pressure if tangent else None)
        self.contact_norm = 0.0
        if bad.size:
            return r, K, W, bad
        if self.spring_dofs.size:
            d = self.spring_dofs
            stretch = x[d] - self.X[d]
            r[d] += self.spring_k * stretch
            W = W + 0.5 * float(np.sum(self.spring_k * stretch ** 2))
            if tangent:
                if self._spring_pos is None:
                    pos = self.asm.diagonal_block_positions()
                    self._spring_pos = pos[d // 3, d % 3, d % 3]
                K.data[self._spring_pos] += self.spring_k
        if self.contacts:
            ftot = np.zeros_like(r)
            if tangent:
                diag = self.asm.diagonal_block_positions()
            t0 = time.perf_counter()
            for st in self.contacts:
                fc, blocks = st.evaluate(x, lam, tangent=tangent)
                r = r - fc
                ftot += fc
                if tangent:
                    np.add.at(K.data, diag[st.nodes].ravel(), blocks.ravel())
            self.contact_norm = float(np.linalg.norm(ftot))
            self.contact_s += time.perf_counter() - t0
            if tangent and self.regularize:
                # tangent-only regularisation: steers Newton while contact is
                # not yet closed, but leaves the converged equilibrium exact
                d = K.diagonal()
                eps = self.regularize * np.abs(d).mean()
                dpos = diag[:, np.arange(3), np.arange(3)].ravel()
                K.data[dpos] += eps
        return r, K, W, bad

    def save(self):
        """Contact state to restore when a load step fails."""
        return [st.multiplier.copy() for st in self.contacts]

    def restore(self, saved):
        for st, mult in zip(self.contacts, saved):
            st.multiplier = mult
            st.unfreeze()

    def contact_forces(self, x, lam):
        """Total contact force on the body (n_dof,), N, at ``x`` and load factor ``lam``."""
        f = np.zeros(self.asm.n_dof)
        for st in self.contacts:
            f += st.evaluate(x, lam, tangent=False)[0]
        return f

    def freeze(self):
        for st in self.contacts:
            st.freeze()

    def freezable(self):
        """Whether some contact has an open/closed or stick/slip set to hold (a
        smooth frictionless law and tied contact have none)."""
        return any(st.freezable for st in self.contacts)

    def frozen(self):
        return any(st.frozen is not None for st in self.contacts)

    def status_consistent(self, x, lam):
        ok = [st.status_consistent(x, lam) for st in self.contacts]
        return all(ok)

    def needs_augmentation(self):
        return any(st.contact.augmented_tolerance is not None
                   and st.penetration() > st.contact.augmented_tolerance for st in self.contacts)

    def augment(self):
        for st in self.contacts:
            if st.contact.augmented_tolerance is not None:
                st.augment()

    def commit(self):
        for st in self.contacts:
            st.commit()
            if st.last is not None and np.any(st.last["active"]):
                st.ever_active = True


def _force_scale(system, fl, r, free):
    """Force scale of the relative residual (N): applied loads, support
    reactions and contact forces."""
    return max(np.linalg.norm(fl[free]), np.linalg.norm((r - fl)[~free]), system.contact_norm, 1e-300)


def _negative_pivots(ls) -> int:
    """Negative eigenvalues of the last factorised matrix (0 when the solver cannot tell)."""
    if not getattr(ls, "symmetric", False):
        return 0
    return int(ls.info().get("negative_eigenvalues", 0))


def _factorize_descent(ls, A, st, rec, memory):
    """Factorise the tangent, shifted until positive definite where it is indefinite.

    Away from equilibrium a compressed, nearly incompressible body has an
    indefinite tangent (geometric stiffness under compression; hundreds of
    negative pivots were seen in a 30 % plate compression). The Newton step
    of an indefinite tangent is no descent direction of the potential
    energy: it inverts elements and the line search crawls. A shift
    ``K + s mean|diag(K)| I``, raised tenfold until the factorisation has no
    negative pivots (Levenberg-Marquardt), gives a descent direction; near a
    stable equilibrium the tangent is positive definite and Newton is
    unchanged, so the converged state and quadratic convergence are too.

    The shift that worked is remembered (``memory["shift"]``) and the next
    shifted factorisation starts a tenth below it (not below 1e-3 of
    ``st.indefinite_shift``). A fixed first shift fails
    where one soft mode is barely unstable: in NiftySim's breast compression
    the one negative eigenvalue at half the plate travel was -2e-6 of the
    mean diagonal, a shift of 1e-2 made every soft mode (eigenvalues
    1e-6..1e-5) contract by 0.1 % per iteration, and Newton stalled at a
    relative residual of 2e-3 for 30 iterations.
    Returns the matrix that was factorised (the linear-solve check uses it).
    """
    ls.factorize(A)
    rec.factorizations += 1
    if st.indefinite_shift <= 0 or _negative_pivots(ls) == 0:
        return A
    d = np.abs(A.diagonal()).mean()
    last = memory.get("shift")
    # not below 1e-3 of the first try, so that climbing back costs few rungs
    shift = max(0.1 * last, 1e-3 * st.indefinite_shift) if last else st.indefinite_shift
    for _ in range(16):
        As = A + sp.identity(A.shape[0], format="csr") * (shift * d)
        ls.factorize(As)
        rec.factorizations += 1
        rec.shifted_iterations += 1
        if _negative_pivots(ls) == 0:
            memory["shift"] = shift
            return As
        shift *= 10.0
    return As


def _newton_step(asm, ls, x0, lam, fext, cdofs, cvals, u_c0, X, free, st, rec, reducer,  # noqa: C901 (Newton with line search, shifts and contact updates)
                 p_start=None):
    # ``asm`` is the _System (elasticity + contact) evaluated at load factor ``lam``
    """One load increment; returns (x, r, W, reducer, K) or None on failure (K: the tangent at x,
    with the mixed iteration's pressures where it is on).

    ``p_start``: the mixed iteration's element pressures at ``x0`` (None:
    the geometric ones, right at a converged state).
    """
    mixed = st.mixed_pressure and asm.asm.element_pressure
    p_cur = p_start if mixed else None
    x = x0.copy()
    fl = fext.at(lam)
    for cs in asm.contacts:
        cs.unfreeze()
    asm.regularize = asm.regularize0
    # Predictor: move the prescribed DOFs and correct the free ones with the
    # tangent at the converged state (consistent with the Dirichlet increment).
    t0 = time.perf_counter()
    r, K, W, bad = asm.evaluate(x, lam, pressure=p_cur)
    rec.assembly_s += time.perf_counter() - t0
    if bad.size:
        rec.reason = "inverted elements at the start of the step"
        return None
    du_c = np.zeros_like(x)
    du_c[cdofs] = (u_c0 + cvals.at(lam)) - (x[cdofs] - X[cdofs])
    R = r - fl + K @ du_c
    prescribed = bool(np.any(du_c))
    if reducer is None:
        reducer = _Reducer(K, free)
    scale0 = max(_force_scale(asm, fl, r, free), np.linalg.norm(R[free]))
    first = True
    for it in range(st.max_iterations + 1):
        Rf = R[free]
        rn = float(np.linalg.norm(Rf))
        if not np.isfinite(rn):
            rec.reason = "non-finite residual"
            return None
        scale = _force_scale(asm, fl, r, free)
        rel = rn / scale
        if asm.regularize and rec.residual_norms:
            # Levenberg-Marquardt-like: relax the support regularisation while
            # Newton makes progress, stiffen it when the residual grows
            prev = rec.residual_norms[-1]
            if rn < 0.5 * prev:
                asm.regularize = max(asm.regularize * 0.1, 1e-12)
            elif rn > prev:
                asm.regularize = min(asm.regularize * 10.0, 1e-2)
        if not first:
            rec.residual_norms.append(rn)
            rec.relative_residuals.append(rel)
            log.debug("  step %d load %.4g it %d |R| %.3e rel %.3e", rec.step, lam, it, rn, rel)
            if rel <= st.rtol or rn <= asm.force_floor:
                if asm.frozen() and not asm.status_consistent(x, lam):
                    # The frozen contact sets differ from the true ones here. Nodes
                    # sitting on the open/closed or stick/slip boundary flip at no
                    # cost in force, so judge by the true residual.
                    r, K, W, bad = asm.evaluate(x, lam, pressure=p_cur)
                    R = r - fl
                    scale = _force_scale(asm, fl, r, free)
                    if np.linalg.norm(R[free]) > max(st.rtol * scale, asm.force_floor):
                        rec.contact_refreezes += 1
                        continue
                rec.iterations += it          # summed over augmented-Lagrangian passes
                return x, r, W, reducer, K
            if asm.contacts and it >= st.freeze_contact_after and not asm.frozen() \
                    and rec.contact_refreezes < 5 and asm.freezable():
                asm.freeze()
                r, K, W, bad = asm.evaluate(x, lam, pressure=p_cur)
                R = r - fl
                continue
            if rn > st.divergence_factor * max(scale0, 1e-300):
                rec.reason = f"diverging residual ({rel:.2e} relative)"
                return None
        if it == st.max_iterations:
            rec.reason = f"no convergence in {st.max_iterations} iterations (relative residual {rel:.2e})"
            return None
        t0 = time.perf_counter()
        A = reducer(K)
        try:
            A = _factorize_descent(ls, A, st, rec, asm.shift_memory)
            duf = ls.solve(-Rf)
            rec.corrections += 1
        except SingularSystemError as exc:
            rec.reason = f"singular tangent ({exc})"
            return None
        rec.solve_s += time.perf_counter() - t0
        if not np.all(np.isfinite(duf)):
            rec.reason = "linear solve gave non-finite values (singular tangent)"
            return None
        # PARDISO perturbs tiny pivots instead of failing: a singular tangent
        # then shows as a linear solve that does not solve
        lin_res = np.linalg.norm(A @ duf + Rf)
        if lin_res > 1e-6 * max(rn, 1e-300):
            rec.reason = f"singular tangent (linear solve residual {lin_res / max(rn, 1e-300):.1e})"
            return None
        du = du_c.copy() if first else np.zeros_like(x)
        du[free] = duf
        p_t = None
        if mixed:
            t0 = time.perf_counter()
            p_geo, p_lin = asm.asm.linearised_pressure(x, du)
            p_base = p_geo if p_cur is None else p_cur
            rec.assembly_s += time.perf_counter() - t0
        # line search
        s = 1.0
        r0 = float(du[free] @ Rf)
        for _ in range(12):
            xt = x + s * du
            t0 = time.perf_counter()
            if mixed:
                p_t = p_base + s * (p_lin - p_base)
            rt, Kt, Wt, bad = asm.evaluate(xt, lam, pressure=p_t)
            rec.assembly_s += time.perf_counter() - t0
            if bad.size == 0 or not st.line_search:
                break
            s *= 0.5
        if bad.size:
            rec.reason = f"{bad.size} inverted elements (e.g. {bad[:5].tolist()}) even after backtracking"
            return None
        if st.line_search and not first:
            # damp overshoots: residual projected on the direction should drop
            r1 = float(du[free] @ (rt - fl)[free])
            tries = 0
            while abs(r1) > 0.9 * abs(r0) and tries < 4 and r0 < 0 and r1 > 0:
                s_new = s * r0 / (r0 - r1)
                s = min(max(s_new, 0.1 * s), 0.9 * s)
                xt = x + s * du
                t0 = time.perf_counter()
                if mixed:
                    p_t = p_base + s * (p_lin - p_base)
                rt, Kt, Wt, bad = asm.evaluate(xt, lam, pressure=p_t)
                rec.assembly_s += time.perf_counter() - t0
                if bad.size:
                    rec.reason = "inverted elements during line search"
                    return None
                r1 = float(du[free] @ (rt - fl)[free])
                tries += 1
        rec.line_search_factors.append(s)
        if first and s < 1.0 and prescribed:
            # the prescribed DOFs must reach their values in this first step
            # (later corrections leave them alone); a step driven by loads or
            # moving contacts alone may backtrack like any other
            rec.reason = "prescribed-displacement increment inverts elements"
            return None
        x, r, K, W = xt, rt, Kt, Wt
        p_cur = p_t
        R = r - fl
        first = False
    rec.reason = "iteration limit"
    return None


def solve_by_nodal_pressure_continuation(problem: Problem, *, n_steps: int = 10,
                                         settings: NewtonSettings | None = None,
                                         initial_positions: np.ndarray | None = None,
                                         first_increment: float = 0.25, min_increment: float = 1.0 / 64,
                                         linear_solver: str | LinearSolver = "auto",
                                         progress=None) -> Solution:
    """Solve an average-nodal-pressure problem through its standard-element equilibrium.

    The full load is first solved with the standard tetrahedron (its tangent
    has the one-ring pattern: about 5x cheaper to factorise than the ANP
    two-ring), then the share of the volumetric energy carried by the nodes
    (``Problem.nodal_pressure_weight``) is raised from 0 to 1 at the full
    load, each increment solved by Newton from the last equilibrium. A
    failed increment is halved. Started from a distant state at once, ANP's
    Newton wandered (relative residual 0.3-0.9 over nine iterations on
    NiftySim's breast compression, 20-70 s each).

    Parameters
    ----------
    problem : Problem
        With ``formulation="average_nodal_pressure"``; its
        ``nodal_pressure_weight`` is the end of the path (normally 1).
    n_steps, settings, initial_positions, linear_solver
        As for :func:`solve`, for the standard-element solve.
    first_increment, min_increment : float
        Increments of the nodal weight: the first one tried, and the
        smallest before giving up.
    progress : callable(str), optional
        Receives a line per increment.

    Returns
    -------
    Solution
        At the full load and weight; ``steps`` holds every Newton step of
        the whole path (standard solve first).

    Raises
    ------
    SolverError
        When an increment below ``min_increment`` fails;
        ``last_converged`` is the equilibrium at the last weight reached.
    """
    if problem.formulation != "average_nodal_pressure":
        raise InputError(f"nodal-pressure continuation needs formulation 'average_nodal_pressure', "
                         f"got {problem.formulation!r}")
    say = progress or (lambda msg: None)
    st = settings or NewtonSettings()
    target = float(problem.nodal_pressure_weight)
    sol = solve(replace(problem, formulation="standard"), n_steps=n_steps, settings=st,
                linear_solver=linear_solver, initial_positions=initial_positions)
    steps = list(sol.steps)
    say(f"standard element: {sum(s.iterations for s in sol.steps)} Newton iterations")
    # each increment starts from an equilibrium: no load cut-back, only a smaller increment
    inc_st = replace(st, max_cutbacks=0)
    # prescribed displacements are reached: hold them where they are (solve()
    # adds the prescribed values to the initial displacement)
    held = replace(problem, constraints=tuple(replace(c, values=0.0) for c in problem.constraints))
    w, dw = 0.0, float(first_increment)
    while w < target - 1e-12:
        w_try = min(target, w + dw)
        try:
            nxt = solve(replace(held, nodal_pressure_weight=w_try), n_steps=1, settings=inc_st,
                        linear_solver=linear_solver, initial_positions=sol.positions)
        except SolverError as err:
            say(f"nodal weight {w_try:.4g}: failed ({err}); halving the increment")
            dw *= 0.5
            if dw < min_increment:
                raise SolverError(f"nodal-pressure continuation stalled at weight {w:.4g} (increments below "
                                  f"{min_increment:g} fail)", last_converged=sol) from err
            continue
        steps += list(nxt.steps)
        say(f"nodal weight {w_try:.4g}: {sum(s.iterations for s in nxt.steps)} Newton iterations")
        sol, w = nxt, w_try
        dw = min(2.0 * dw, 1.0)
    return replace(sol, problem=problem, steps=tuple(steps))
