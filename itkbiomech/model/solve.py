"""Solving a model: the target positions of the mesh nodes, with the unloaded state first where needed."""

from __future__ import annotations

import contextlib
import dataclasses
import logging

import numpy as np

from ..errors import InputError, SolverError
from ..mechanics import Frictional, NewtonSettings, solve
from ..mechanics.inverse import unloaded_reference
from ..mechanics.sensitivity import unloaded_sensitivities
from ..units import M_TO_MM
from .chest_wall import wall_master
from .problem import build_problem, plate_law
from .spec import ModelSpec

__all__ = ["solver_settings", "newton_overrides", "simulate", "sensitivities_apply", "unloaded_warning"]

log = logging.getLogger(__name__)

#: NewtonSettings fields that :func:`solver_settings` replaces (see :func:`newton_overrides`).
_OVERRIDES: dict = {}


@contextlib.contextmanager
def newton_overrides(**fields):
    """Run the model solves of this process with some :class:`NewtonSettings` fields replaced.

    For benchmarks that compare Newton iterations side by side in one
    process (``bench diagnosis`` runs the previous method with the previous
    iteration, ``benchmarks.contact.PREVIOUS_NEWTON``); worker processes of
    a distributed scheduler do not see it.
    """
    bad = set(fields) - {f.name for f in dataclasses.fields(NewtonSettings)}
    if bad:
        raise InputError(f"newton_overrides: {sorted(bad)} are not NewtonSettings fields")
    saved = dict(_OVERRIDES)
    _OVERRIDES.update(fields)
    try:
        yield
    finally:
        _OVERRIDES.clear()
        _OVERRIDES.update(saved)


def solver_settings(*, check_stability: bool = False) -> NewtonSettings:
    """The Newton settings of every model solve of a study: relative tolerance 1e-5 of the force scale.

    Parameters
    ----------
    check_stability : bool
        Count the negative eigenvalues of the tangent at convergence
        (:attr:`~itkbiomech.mechanics.Solution.negative_eigenvalues`).
    """
    # Image-level accuracy: 1e-5 of the force scale moves nodes by far less
    # than the 2 mm voxels here; tighter tolerances stall on contact and
    # stick/slip sets (a 4.6e-6 plateau was seen with fibres and plates).
    # The stability check costs a factorisation per solve: only the solves
    # whose caller reads it (the baseline, the truth) ask for it, not the
    # many re-solves of the candidate fits.
    # A solve whose increments fall below 1e-3 of the load gives up: the
    # retry with three times the load steps takes another path (a fibre
    # probe of the demo crawled near load 0.87 through 1040 Newton
    # iterations of ever smaller steps, their tries stalling near 7e-5
    # against the 1e-5 tolerance, before its retry passed).
    return dataclasses.replace(NewtonSettings(rtol=1e-5, check_stability=check_stability, min_increment=1e-3),
                               **_OVERRIDES)


def _solve(problem, *, n_steps, warm=None, check_stability=False, keep_tangent=False):
    """Newton solve; from ``warm`` positions in one step when given, cold with load steps if that fails.

    Returns the solution and the Newton iterations and factorisations of
    the tries that failed before it.
    """
    settings = solver_settings(check_stability=check_stability)
    spent = [0, 0]

    def count(exc):
        last = getattr(exc, "last_converged", None)
        for st in (last.steps if last is not None else ()):
            spent[0] += st.corrections
            spent[1] += st.factorizations

    if warm is not None:
        try:
            # No cut-backs: a smaller load factor from the full-load shape is
            # no nearer its equilibrium (the plates would be half-way back).
            # On the full compression phantom ten such cut-backs cost 134 s
            # before every fall-back to load steps.
            return solve(problem, n_steps=1, initial_positions=warm,
                         settings=dataclasses.replace(settings, max_cutbacks=0), check_initial_contact=False,
                         keep_tangent=keep_tangent), spent
        except SolverError as exc:
            count(exc)
            log.info("warm start failed; solving with load steps")
    try:
        return solve(problem, n_steps=n_steps, settings=settings, keep_tangent=keep_tangent), spent
    except SolverError as exc:
        count(exc)
        # Contact sets that cycle at a large increment settle at smaller ones.
        log.info("solve failed with %d load steps (%s); retrying with %d", n_steps, exc, 3 * n_steps)
        return solve(problem, n_steps=3 * n_steps, settings=settings, keep_tangent=keep_tangent), spent


def _frictional(spec: ModelSpec, scans=()) -> bool:
    """Whether any of ``scans`` presses frictional plates on the body (the model's law or the scan's own)."""
    return spec.plate_law == "frictional" or any(
        s.plates and isinstance(plate_law(spec, s), Frictional) for s in scans)


def sensitivities_apply(spec: ModelSpec, scans=()) -> str | None:
    """Why the tangent's sensitivities do not give the model's derivative (None: they do).

    ``scans`` are the targets concerned: a scan that records frictional
    plates of its own (``contact = "frictional"`` with a measured ``mu``) is
    frictional whatever the model's plate law.

    Frictional plates: the equilibrium depends on the slip history, and the
    tangent gives the last load increment's derivative only (see
    :mod:`itkbiomech.mechanics.sensitivity`). An unloaded state is no
    obstacle: its change with the parameters comes from the source solve's
    tangent (:func:`~itkbiomech.mechanics.sensitivity.unloaded_sensitivities`).
    """
    if _frictional(spec, scans):
        return "frictional plates: the equilibrium depends on the slip history"
    return None


def wall_planes(chest_wall) -> tuple:
    """A plane chest wall as the (point, normal towards the body) pair (m) that the unloaded reference must
    not cross (:func:`~itkbiomech.mechanics.inverse.unloaded_reference`'s ``walls``); none for a surface."""
    if chest_wall is None or chest_wall.surface is not None:
        return ()
    wall = wall_master(chest_wall)          # the study's normal points to the body's side
    return ((np.asarray(wall.point, float), np.asarray(wall.normal, float)),)


def simulate(mesh, spec: ModelSpec, study, target, *, warm=None, n_steps: int = 6,
             details: dict | None = None, unloading_iterations: int = 30,
             unloading_tolerance_mm: float = 0.02, unloading_stall: int | None = 4,
             check_stability: bool | None = None, sensitivity=None) -> np.ndarray:
    """Target positions (m) of the mesh nodes, shape (n_nodes, 3); ``mesh`` is the source (imaged) configuration.

    With ``spec.loaded`` the unloaded state under the source gravity comes
    first and the target load acts on it; either way the returned nodal
    positions pair with ``mesh.nodes`` as reference, so source points map
    to the target by interpolation on ``mesh``.

    Parameters
    ----------
    mesh : Mesh
        The model mesh of the source labels (m).
    spec : ModelSpec
    study : Study
        Its chest wall and source scan (gravity, loaded) complete the problem.
    target : Scan
        The target scan: its gravity and plates.
    warm : (n_nodes, 3) array, optional
        Target positions (m) of a nearby model: Newton starts at the full
        load from there (a parameter change of a few percent converges in a
        few iterations). Path-dependent laws (frictional plates) and the
        unloaded state always solve with load steps.
    n_steps : int
        Load steps of a cold solve (tripled on a retry).
    details : dict, optional
        Receives ``negative_eigenvalues`` of the converged state
        (:attr:`~itkbiomech.mechanics.Solution.negative_eigenvalues`: more
        than 0 is an unstable equilibrium) and, with ``spec.loaded``,
        ``unloaded_converged``, ``unloaded_max_error_mm`` and
        ``unloaded_rms_error_mm`` (the distance between the reloaded
        unloaded state and the imaged shape); always ``newton_iterations``
        (the Newton corrections solved for, over every try and load step of
        the target solve, failed ones included, and the converged iterations
        of the unloaded state's forward solves), ``factorizations`` of the
        target solve and ``plate_forces_n``: each target plate's normal force
        on the body at full load (N, the sum of its nodal contact forces).
    unloading_iterations : int
        Fixed-point iterations of the unloaded state (each one a forward solve).
    unloading_tolerance_mm : float
        Largest distance (mm) at any node between the reloaded unloaded
        state and the imaged shape; the best state found is used (with a
        warning) when the iterations do not reach it.
    unloading_stall : int, optional
        Stop the unloaded state's iterations when its best error has not
        dropped by 2 % in this many (see
        :func:`~itkbiomech.mechanics.inverse.unloaded_reference`; None: run
        all ``unloading_iterations``). Default 4: on the compression twin's
        resting source the misfit stops at 0.21-0.25 mm after three
        iterations (the resting plate's 0.1 mm onset keeps the forward shape
        off the imaged one); stopping there took its baseline solve from
        49 s to 32 s.
    check_stability : bool, optional
        Count the negative eigenvalues of the converged tangent (one more
        factorisation); default: whenever ``details`` is given.
    sensitivity : tuple, optional
        ``(spec_of, theta, steps)``: ``spec_of(theta) -> ModelSpec`` is the
        model at parameters ``theta`` (``spec_of(theta)`` is ``spec``), and
        ``steps`` the residual's difference steps per parameter
        (:meth:`~itkbiomech.mechanics.sensitivity.Tangent.sensitivities`).
        ``details["sensitivities"]`` then receives ``d x / d theta``, shape
        (n_params, n_nodes, 3), m per unit parameter, from the converged
        tangent (one back-substitution per parameter, no re-solve), and
        ``details["back_substitutions"]`` their number. Refused (InputError)
        where :func:`sensitivities_apply` says why it does not apply. With
        ``spec.loaded`` the derivative includes the unloaded reference's
        change (:func:`~itkbiomech.mechanics.sensitivity.unloaded_sensitivities`:
        one more warm solve of the source load for its tangent, and GMRES
        with it; ``details["gmres_iterations"]``).
    """
    if sensitivity is not None:
        why = sensitivities_apply(spec, (target,))
        if why:
            raise InputError(f"no sensitivities from the tangent for this model: {why}")
    ref = mesh
    unloading_its = 0          # Newton iterations of the unloaded state's forward solves
    if spec.loaded:
        src = build_problem(mesh, spec, study.source, study.chest_wall)
        try:
            state = unloaded_reference(src, tolerance=unloading_tolerance_mm / M_TO_MM,
                                       max_iterations=unloading_iterations, n_steps=3, settings=solver_settings(),
                                       stall_iterations=unloading_stall, walls=wall_planes(study.chest_wall))
        except SolverError as exc:
            best = exc.last_converged
            if best is None:
                raise
            log.warning("unloaded state not fully converged (best max error %.3g mm); using it",
                        best.max_error * M_TO_MM)
            state = best
        ref = state.mesh
        warm = None
        unloading_its = int(sum(h.get("newton_iterations", 0) for h in state.history))
        if sensitivity is not None:
            # the source load's tangent on the unloaded reference: a warm solve from its forward state
            src_sol, _ = _solve(src.with_mesh(ref), n_steps=3, warm=state.forward.positions, keep_tangent=True)
        if details is not None:
            last = state.history[-1] if state.history else {}
            details.update(unloaded_converged=bool(state.converged),
                           unloaded_max_error_mm=float(state.max_error * M_TO_MM),
                           unloaded_rms_error_mm=float(last.get("rms_error", np.nan) * M_TO_MM))
    prob = build_problem(ref, spec, target, study.chest_wall, wall_mesh=mesh)
    if _frictional(spec, (target,)):
        # frictional plates: the path matters (a tied wall does not: its
        # springs hold the reference, wherever Newton starts)
        warm = None
    stability = details is not None if check_stability is None else bool(check_stability)
    try:
        sol, spent = _solve(prob, n_steps=n_steps, warm=warm, check_stability=stability,
                            keep_tangent=sensitivity is not None)
    except BaseException:
        if sensitivity is not None and spec.loaded:
            src_sol.tangent.close()         # the source's factors are not needed any more
        raise
    if details is not None:
        details["plate_forces_n"] = [float(np.sum(sol.contact.get(f"{target.name} plate {i}", {}).get(
            "normal_force", 0.0))) for i in range(len(target.plates))]
        details["newton_iterations"] = int(sum(st.corrections for st in sol.steps)) + spent[0] + unloading_its
        details["factorizations"] = int(sum(st.factorizations for st in sol.steps)) + spent[1]
        if stability:
            details["negative_eigenvalues"] = sol.negative_eigenvalues
    if sensitivity is not None:
        spec_of, theta, steps = sensitivity
        if spec.loaded:
            # GMRES asks for the problems at one theta on many references: build each theta's once
            built = {}

            def on(scan, th, nodes):
                key = (scan.name, tuple(np.asarray(th, float).ravel()))
                if key not in built:
                    built[key] = build_problem(mesh, spec_of(th), scan, study.chest_wall)
                return built[key].with_mesh(mesh.with_nodes(nodes))

            def source_of(th, nodes):
                return on(study.source, th, nodes)

            def target_of(th, nodes):
                return on(target, th, nodes)

            with src_sol.tangent as src_tangent, sol.tangent as tangent:
                out = unloaded_sensitivities(src_tangent, tangent, source_of, target_of, theta, steps)
            sens, n_back = out["target"], out["back_substitutions"]
            if details is not None:
                details["gmres_iterations"] = out["gmres_iterations"]
        else:
            with sol.tangent as tangent:
                sens = tangent.sensitivities(
                    lambda th: build_problem(ref, spec_of(th), target, study.chest_wall, wall_mesh=mesh), theta, steps)
            n_back = tangent.back_substitutions
        if details is not None:
            details["sensitivities"] = sens
            details["back_substitutions"] = n_back
    return np.asarray(sol.positions)



def unloaded_warning(details: dict, what: str) -> str | None:
    """The warning for an unloaded state that did not converge (``details`` of :func:`simulate`), or None.

    ``what`` names the model and target (``"the baseline for target 'supine'"``).
    """
    if details.get("unloaded_converged") is not False:
        return None
    return (f"the unloaded state of {what} did not converge: reloading it misses the imaged shape by up to "
            f"{details['unloaded_max_error_mm']:.2f} mm (RMS {details['unloaded_rms_error_mm']:.2f} mm); the "
            "predictions start from the best state found, so errors of that size are the unloading's, not the "
            "physics'")
