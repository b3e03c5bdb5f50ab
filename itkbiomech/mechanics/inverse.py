"""The stress-free (unloaded) reference state of an imaged, loaded shape.

An image shows tissue under load (gravity, plates, the chest wall). The
forward model needs the shape the tissue would have without those loads.
Given the loaded mesh and the loads, find reference coordinates ``X`` whose
forward solve reproduces the loaded coordinates ``x_img``:

    X_{k+1} = X_k - w_k (x(X_k) - x_img)

(the backward-displacement fixed point), accelerated by Anderson mixing
(the default: the update that best cancels the last few residuals, a secant
approximation of the inverse Jacobian d x / d X; Walker & Ni 2011) or by
Aitken's dynamic relaxation of ``w_k``. Any forward boundary condition is allowed, contact included (the
thesis could only fix the contact nodes; THESIS_NOTES "Open problems" 2).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass, field

import numpy as np
from tqdm.auto import tqdm

from ..errors import InputError, MeshError, SolverError
from ..units import M_TO_MM
from .contact import ContactState, RigidPlate, Tied
from .problem import Gravity, Problem
from .solver import NewtonSettings, Solution, solve

log = logging.getLogger("itkbiomech.mechanics.inverse")


@dataclass(frozen=True)
class UnloadedState:
    """Result of :func:`unloaded_reference`.

    Attributes
    ----------
    problem : Problem
        The loading problem on the unloaded mesh (forward-solving it gives
        the imaged shape back).
    forward : Solution
        The forward solve of ``problem`` at the returned reference.
    history : list of dict
        Per iteration: ``iteration``, ``max_error`` and ``rms_error`` (m, the
        distance between the forward result and the imaged shape),
        ``relaxation``, ``seconds``, ``newton_iterations``; the entry of a
        gravity continuation also ``forward_solves`` (the failed one and
        those of its unloaded state under half the gravity) and a ``note``.
    converged : bool
    """

    problem: Problem
    forward: Solution
    history: list = field(default_factory=list)
    converged: bool = True

    @property
    def mesh(self):
        """The unloaded (stress-free) mesh."""
        return self.problem.mesh

    @property
    def max_error(self) -> float:
        return self.history[-1]["max_error"] if self.history else float("nan")


#: Accelerations of the unloaded state's fixed point (:func:`unloaded_reference`).
ACCELERATIONS = ("anderson", "aitken")
#: Residuals that Anderson mixing combines.
ANDERSON_MEMORY = 5


def unloaded_reference(loaded: Problem, *, tolerance: float = 1e-5, max_iterations: int = 40,
                       relaxation: float = 1.0, n_steps: int = 4,
                       settings: NewtonSettings | None = None, progress: bool = False,
                       stall_iterations: int | None = None, acceleration: str = "anderson",
                       walls=(), gravity_continuation: int = 2, start: np.ndarray | None = None) -> UnloadedState:
    """Compute the unloaded reference state of an imaged, loaded shape.

    Parameters
    ----------
    loaded : Problem
        The problem as imaged: its mesh is the loaded shape (m) and its
        constraints, loads and contacts are those acting during imaging.
    tolerance : float
        Largest allowed distance (m) between the forward result and the
        imaged shape at any node (default 0.01 mm).
    max_iterations : int
        Fixed-point iterations (each one a forward solve).
    relaxation : float
        Initial relaxation factor; Aitken's rule adapts it.
    n_steps : int
        Load steps of each forward solve.
    stall_iterations : int, optional
        Stop early when the best maximum error has not dropped by 2 % in
        this many iterations (a stalled iteration: soft tissue hanging far
        from a fixed wall stalls at millimetres and each further iteration
        is a full forward solve). None: run to ``max_iterations``.
    acceleration : {"anderson", "aitken"}
        Anderson mixing of the last :data:`ANDERSON_MEMORY` residuals
        (restarted from the best state, with the plain relaxed step, when a
        mixed step raises the maximum error), or Aitken's dynamic
        relaxation of one scalar ``w``.
    walls : sequence of (point, normal)
        Planes that the reference must not cross (m; ``normal`` towards the
        body): the supports that no tissue lies behind, such as a chest wall.
        The backward-displacement update moves every node against its misfit,
        and next to a fixed wall, where the forward solve shears the tissue
        hardest, that can carry the first layer of nodes onto or behind the
        wall's plane, a reference that no forward solve can bring back. After
        each update the nodes that crossed a plane are put back onto it
        (``history``'s ``wall_nodes``).
    gravity_continuation : int
        When the first forward solve fails (soft tissue loaded again from its
        imaged, already sagged shape sags about twice as far), the unloaded
        state under half the gravity is computed first, to ten times the
        tolerance (it is only a start), and the iteration starts from it; up
        to this many halvings.
        0 raises at once, as before.
    start : (n_nodes, 3) array, optional
        The first reference to try (m); default the imaged shape.

    Returns
    -------
    UnloadedState

    Raises
    ------
    SolverError
        When the iteration does not reach ``tolerance``; ``last_converged``
        holds the best :class:`UnloadedState` found.
    """
    if not (tolerance > 0 and max_iterations >= 1 and 0 < relaxation <= 2):
        raise InputError("unloaded_reference needs tolerance > 0, max_iterations >= 1 and 0 < relaxation <= 2")
    if acceleration not in ACCELERATIONS:
        raise InputError(f"unloaded_reference: acceleration must be one of {ACCELERATIONS}, got {acceleration!r}")
    if stall_iterations is not None and stall_iterations < 1:
        raise InputError(f"unloaded_reference: stall_iterations must be >= 1 or None, got {stall_iterations!r}")
    if isinstance(gravity_continuation, bool) or not isinstance(gravity_continuation, int) or gravity_continuation < 0:
        raise InputError(f"unloaded_reference: gravity_continuation must be a whole number >= 0, "
                         f"got {gravity_continuation!r}")
    if start is not None:
        start = np.asarray(start, float)
        if start.shape != loaded.mesh.nodes.shape or not np.all(np.isfinite(start)):
            raise InputError(f"unloaded_reference: start must be a finite array of shape {loaded.mesh.nodes.shape} "
                             f"(m), got shape {start.shape}")
    planes = _wall_planes(walls, loaded.mesh.nodes)
    x_img = loaded.mesh.nodes.copy()
    X = x_img.copy() if start is None else start.copy()
    continued = False
    restarted = False        # Anderson: the last step was the plain one from the best state
    w = float(relaxation)
    r_prev = None
    history = []
    best = None
    best_r = None            # the residual of the best state (set with it)
    dX_hist, dR_hist = [], []   # Anderson: differences of the iterates and of their residuals
    X_prev = None
    bar = None
    if progress:
        bar = tqdm(total=max_iterations, desc="unloaded state")
    try:
        for k in range(max_iterations):
            t0 = time.perf_counter()
            prob = loaded.with_mesh(loaded.mesh.with_nodes(X))
            try:
                sol = solve(prob, n_steps=n_steps, settings=settings, check_initial_contact=False)
            except (SolverError, MeshError) as exc:   # a too-long update can invert elements
                if best is None and not continued and gravity_continuation > 0 and _gravity(loaded):
                    # from the imaged shape the tissue sags twice: start from half the gravity's unloaded state
                    continued = True
                    log.info("unloaded state: the forward solve from the imaged shape failed (%s); computing the "
                             "unloaded state under half the gravity first", exc)
                    half = _half_gravity_start(loaded, exc, tolerance=10 * tolerance, max_iterations=max_iterations,
                                               relaxation=relaxation, n_steps=n_steps, settings=settings,
                                               stall_iterations=stall_iterations, acceleration=acceleration,
                                               walls=walls, gravity_continuation=gravity_continuation - 1)
                    X = half.problem.mesh.nodes.copy()
                    history.append({"iteration": k, "max_error": float("nan"), "rms_error": float("nan"),
                                    "relaxation": w, "seconds": time.perf_counter() - t0,
                                    "newton_iterations": int(sum(h.get("newton_iterations", 0)
                                                                 for h in half.history)),
                                    "forward_solves": 1 + int(sum(h.get("forward_solves", 1) for h in half.history)),
                                    "note": f"forward solve failed; restarted from the unloaded state under half "
                                            f"the gravity ({len(half.history)} iterations, max error "
                                            f"{half.max_error * M_TO_MM:.3g} mm)"})
                    continue
                if best is None:
                    raise SolverError(f"unloaded_reference: the forward solve failed at iteration {k}: {exc}",
                                      last_converged=None, failed_step=k) from exc
                # the last update overshot: halve it from the best state
                w *= 0.5
                X, _ = _update_without_inversion(loaded.mesh, best.problem.mesh.nodes, w * best_r)
                X, _ = _keep_off_walls(X, planes)
                X = _settle_on_supports(loaded, X)
                history.append({"iteration": k, "max_error": float("nan"), "rms_error": float("nan"),
                                "relaxation": w, "seconds": time.perf_counter() - t0,
                                "newton_iterations": 0, "note": "forward solve failed; step halved"})
                r_prev = None
                dX_hist.clear()
                dR_hist.clear()
                continue
            r = sol.positions - x_img
            err = np.linalg.norm(r, axis=1)
            rec = {"iteration": k, "max_error": float(err.max()), "rms_error": float(np.sqrt(np.mean(err ** 2))),
                   "relaxation": w, "seconds": time.perf_counter() - t0,
                   "newton_iterations": int(sum(sol.newton_iterations))}
            history.append(rec)
            log.info("unloaded state it %d: max error %.3e m, rms %.3e m, w %.3f", k, rec["max_error"],
                     rec["rms_error"], w)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(max_mm=f"{rec['max_error'] * M_TO_MM:.4f}")
            if best is None or rec["max_error"] < best.max_error:
                best = UnloadedState(prob, sol, list(history), False)
                best_r = r
            if rec["max_error"] <= tolerance:
                return UnloadedState(prob, sol, history, True)
            if stall_iterations is not None and _stalled(history, stall_iterations):
                log.info("unloaded state: the best max error has not dropped by 2 %% in %d iterations; stopping",
                         stall_iterations)
                break
            if acceleration == "anderson":
                if best.problem is not prob:
                    # the mixed step made it worse: restart the memory from the best state; when the plain
                    # step from there made it worse too, shorten it (else the same step repeats for ever)
                    if restarted:
                        w = max(0.5 * w, 0.05)
                    dX_hist.clear()
                    dR_hist.clear()
                    X_prev = r_prev = None
                    X_base, r_base = best.problem.mesh.nodes, best_r
                    rec["note"] = "Anderson restarted from the best state"
                    restarted = True
                else:
                    restarted = False
                    X_base, r_base = X, r
                    if r_prev is not None:
                        dX_hist.append((X - X_prev).ravel())
                        dR_hist.append((r - r_prev).ravel())
                        del dX_hist[:-ANDERSON_MEMORY], dR_hist[:-ANDERSON_MEMORY]
                step = w * r_base
                if dR_hist:
                    # X_new = X - w r - (dX - w dR) gamma, gamma minimising |r - dR gamma|
                    dRm, dXm = np.stack(dR_hist, axis=1), np.stack(dX_hist, axis=1)
                    gamma = np.linalg.lstsq(dRm, r_base.ravel(), rcond=1e-10)[0]
                    step = (step.ravel() + (dXm - w * dRm) @ gamma).reshape(r_base.shape)
                X_prev, r_prev = X_base, r_base
                X, rec["damped_nodes"] = _update_without_inversion(loaded.mesh, X_base, step)
            else:
                # Aitken's dynamic relaxation on the fixed point X = X - r(X)
                if r_prev is not None:
                    dr = (r - r_prev).ravel()
                    denom = float(dr @ dr)
                    if denom > 0:
                        w = -w * float(r_prev.ravel() @ dr) / denom
                        w = float(np.clip(w, 0.05, 2.0))
                r_prev = r
                X, rec["damped_nodes"] = _update_without_inversion(loaded.mesh, X, w * r)
            X, rec["wall_nodes"] = _keep_off_walls(X, planes)
            X = _settle_on_supports(loaded, X)
    finally:
        if bar is not None:
            bar.close()
    raise SolverError(
        f"unloaded_reference did not reach {tolerance * M_TO_MM:.3g} mm in {len(history)} iterations "
        f"(best max error {best.max_error * M_TO_MM:.3g} mm); the best state is kept in error.last_converged",
        last_converged=best, failed_step=max_iterations)


def _gravity(problem: Problem) -> bool:
    return any(isinstance(ld, Gravity) for ld in problem.loads)


def _half_gravity_start(loaded: Problem, failure: Exception, **kw) -> UnloadedState:
    """The unloaded state of ``loaded`` with every gravity load halved (its best state where it stops short)."""
    half = dataclasses.replace(loaded, loads=tuple(
        dataclasses.replace(ld, acceleration=tuple(0.5 * float(a) for a in ld.acceleration))
        if isinstance(ld, Gravity) else ld for ld in loaded.loads))
    try:
        return unloaded_reference(half, **kw)
    except SolverError as exc:
        if exc.last_converged is None:
            raise SolverError(f"unloaded_reference: the forward solve from the imaged shape failed ({failure}), "
                              f"and so did the unloaded state under half the gravity: {exc}",
                              last_converged=None, failed_step=0) from exc
        return exc.last_converged


def _wall_planes(walls, nodes: np.ndarray) -> list:
    """The ``walls`` as (point, unit normal) pairs, checked against the imaged shape (m)."""
    out = []
    for i, wall in enumerate(walls):
        try:
            point, normal = (np.asarray(v, float).reshape(3) for v in wall)
        except (TypeError, ValueError) as exc:
            raise InputError(f"unloaded_reference: walls[{i}] must be a (point, normal) pair of 3-vectors (m), "
                             f"got {wall!r}") from exc
        length = np.linalg.norm(normal)
        if not (np.all(np.isfinite(point)) and np.isfinite(length) and length > 0):
            raise InputError(f"unloaded_reference: walls[{i}] needs a finite point and a non-zero normal, got {wall!r}")
        normal = normal / length
        depth = float(((nodes - point) @ normal).min())
        # the imaged shape itself lies on the body's side (its wall nodes on the plane, up to the mesher's
        # and the penalty's fraction of a millimetre)
        if depth < -1e-3:
            raise InputError(f"unloaded_reference: the imaged shape reaches {-depth * M_TO_MM:.3g} mm behind "
                             f"walls[{i}] (point {point}, normal {normal} towards the body); check the normal's sign")
        out.append((point, normal, min(depth, 0.0)))
    return out


def _keep_off_walls(X: np.ndarray, planes: list):
    """The reference with every node that crossed a wall's plane put back onto it; and their number.

    A node is put back to the depth the imaged shape itself reaches (0, or the
    fraction of a millimetre a penalty wall lets it in)."""
    moved = np.zeros(len(X), bool)
    for point, normal, depth in planes:
        d = (X - point) @ normal
        behind = d < depth
        if behind.any():
            X = X.copy()
            X[behind] += (depth - d[behind])[:, None] * normal[None, :]
            moved |= behind
    return X, int(np.count_nonzero(moved))


def _stalled(history: list, n: int) -> bool:
    """The best max error of the last ``n`` iterations is not 2 % below the best before them."""
    errs = [h["max_error"] for h in history if np.isfinite(h["max_error"])]
    if len(errs) <= n:
        return False
    return min(errs[-n:]) > 0.98 * min(errs[:-n])


def _update_without_inversion(mesh, X: np.ndarray, step: np.ndarray, *, max_halvings: int = 12):
    """``X - step``, with the step halved at the nodes of elements it would invert.

    Where the loaded shape is sheared hard (tissue hanging from a curved
    chest wall), the full fixed-point update can fold a few elements next
    to the supports while it is fine everywhere else; halving it only there
    keeps the rest of the iteration at full speed (those nodes catch up in
    the next iterations). Returns the new reference and the number of
    damped nodes.
    """
    scale = np.ones(len(X))
    for _ in range(max_halvings):
        Xn = X - scale[:, None] * step
        bad = mesh.inverted_elements(Xn)
        if bad.size == 0:
            return Xn, int(np.count_nonzero(scale < 1))
        scale[np.unique(mesh.elements[bad])] *= 0.5
    return Xn, int(np.count_nonzero(scale < 1))       # the forward solve will report the inversion


def _settle_on_supports(problem: Problem, X: np.ndarray) -> np.ndarray:
    """Place the reference so that it just touches its supporting plates.

    A body held against a plate by its load (resting on it, pressed by
    gravity) reaches the same loaded shape from a reference that floats
    above the plate (it falls onto it) or starts pressed into it (the
    penalty pushes it out): the inverse problem leaves that translation
    undetermined. The natural unloaded state touches its support, so the
    reference is moved along the plate normal until its nearest slave node
    touches, wherever no Dirichlet constraint fixes that direction.
    """
    cdofs, _ = problem.dirichlet()
    comp = np.zeros((len(X), 3), dtype=bool)
    comp.reshape(-1)[cdofs] = True
    constrained_axes = comp.any(axis=0)
    for c in problem.contacts:
        if isinstance(c.law, Tied) or not isinstance(c.master, RigidPlate):
            continue                  # tied: unique already; a curved surface has no single normal
        _, n, _, _, _ = c.master.pose(0.0)
        if np.any(np.abs(n[constrained_axes]) > 1e-12):
            continue                  # a support already fixes the normal translation
        st = ContactState(c, problem.mesh.with_nodes(X), X.ravel())
        _, _, g, inside = st._local(X[st.nodes], 0.0)
        if inside.any():
            X = X - g[inside].min() * n[None, :]
    return X


def reload(unloaded: UnloadedState, constraints=None, loads=None, contacts=None, *, n_steps: int = 10,
           settings: NewtonSettings | None = None, progress: bool = False) -> Solution:
    """Forward-solve new loads from an unloaded state (prone -> unloaded -> supine,
    loaded -> unloaded -> compressed).

    Parameters default to the unloaded problem's own; pass the new set-up's
    constraints, loads (e.g. gravity in another direction) and contacts
    (e.g. compression plates).
    """
    p = unloaded.problem
    new = dataclasses.replace(
        p,
        constraints=p.constraints if constraints is None else tuple(constraints),
        loads=p.loads if loads is None else tuple(loads),
        contacts=p.contacts if contacts is None else tuple(contacts))
    return solve(new, n_steps=n_steps, settings=settings, progress=progress)


def prone_to_supine(prone: Problem, supine_gravity, *, constraints=None, contacts=None,
                    tolerance: float = 1e-5, n_steps: int = 10, progress: bool = False):
    """Prone (imaged, loaded) -> unloaded -> supine in one call.

    Parameters
    ----------
    prone : Problem
        The imaged prone shape and the loads acting on it (gravity, chest wall).
    supine_gravity : (3,) array
        Gravitational acceleration of the supine set-up, m/s^2, in the same frame.
    constraints, contacts : optional
        Supine supports; default the prone ones.

    Returns
    -------
    (UnloadedState, Solution)
    """
    state = unloaded_reference(prone, tolerance=tolerance, progress=progress)
    other = [ld for ld in prone.loads if not isinstance(ld, Gravity)]
    sol = reload(state, constraints=constraints, loads=other + [Gravity(tuple(supine_gravity))],
                 contacts=contacts, n_steps=n_steps, progress=progress)
    return state, sol


def unload_and_compress(imaged: Problem, plates, *, gravity_ramp=(0.0, 0.3), plate_ramp=(0.3, 1.0),
                        tolerance: float = 1e-5, n_steps: int = 10, progress: bool = False):
    """Loaded (imaged) -> unloaded -> gravity, then plate compression, in one call.

    ``plates`` are :class:`~itkbiomech.mechanics.contact.Contact` pairs whose
    masters move over ``plate_ramp``; gravity of the imaged problem is
    re-applied over ``gravity_ramp`` and the imaged problem's own contacts
    (the plate it rested on) are kept. Returns (UnloadedState, Solution).
    """
    state = unloaded_reference(imaged, tolerance=tolerance, progress=progress)
    loads = [(dataclasses.replace(ld, ramp=gravity_ramp) if isinstance(ld, Gravity) else ld) for ld in imaged.loads]
    moved = [dataclasses.replace(c, master=dataclasses.replace(c.master, ramp=plate_ramp)) for c in plates]
    sol = reload(state, loads=loads, contacts=list(imaged.contacts) + moved, n_steps=n_steps,
                 progress=progress)
    return state, sol
