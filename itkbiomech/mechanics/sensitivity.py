"""Parameter sensitivities of a converged equilibrium from its factorised tangent.

At an equilibrium ``R(u(theta), theta) = 0`` on the free DOFs, so

    K_ff du_f/dtheta = -(dR_f/dtheta + K_fc du_c/dtheta),

with ``K`` the tangent at the converged state (the one Newton's last
iteration assembled, contact blocks included) and ``du_c/dtheta`` the
change of the prescribed displacements. One back-substitution with the
factors a solve already made gives the derivative of every nodal position
with respect to one parameter, where a finite difference needs a full
re-solve per parameter (and per side, for a central difference).

``dR/dtheta`` is the central difference of the *residual* at the converged
positions between the problem at ``theta + h`` and at ``theta - h``: an
assembly, not a solve (the semi-analytic method). It covers every parameter
that enters the residual (C1 per label, the law's exponents, fibre ratio,
plate pose and friction, the CT of a tied wall, gravity) without a
derivative written for each; the residual is smooth in them, so its error
is of order ``h^2`` (``h`` a thousandth of a parameter's natural step).

What the sensitivity means where the state depends on the load path
(frictional contact): the stick anchors and the stick/slip partition are
those the last load step started from and converged with, held fixed. It
is the exact derivative of that last increment's equilibrium, which a
warm one-increment re-solve from the converged state reproduces; a full
re-solve with load steps re-lives the whole slip history, and its
difference from the sensitivity is the path's contribution
(``itkbiomech verify sensitivity`` measures both). For hyperelastic bodies
with frictionless, tied or no contact the equilibrium does not depend on
the path and the two agree.
"""

from __future__ import annotations

import copy

import numpy as np

from ..errors import InputError, SolverError
from .contact import ContactState
from .problem import Problem
from .solver import _System, make_assembler

__all__ = ["Tangent", "unloaded_sensitivities"]


class Tangent:
    """The factorised tangent of a converged state (``solve(keep_tangent=True)``).

    Holds the linear solver's factors of the free-free tangent at the
    converged positions, the full tangent (for prescribed-displacement
    changes) and the contact history of the last load step. Close it (or
    use it as a context manager) to release the factors.

    Attributes
    ----------
    back_substitutions : int
        Right-hand sides solved so far.
    """

    def __init__(self, problem: Problem, x, K, free, cdofs, ls, contacts, *,
                 own_solver: bool, assembler=None):
        self.problem = problem
        self.positions = np.asarray(x, float).reshape(-1, 3).copy()
        self._K = K
        self._free = np.asarray(free, bool)
        self._cdofs = np.asarray(cdofs)
        self._ls = ls
        self._own = own_solver
        self._contacts = list(contacts or [])
        self._asm = assembler
        self.back_substitutions = 0
        self._closed = False

    # --- context manager -------------------------------------------------
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self) -> None:
        """Release the factors (when the solve made its own solver)."""
        if not self._closed and self._own:
            self._ls.close()
        self._closed = True

    # --- the pieces --------------------------------------------------------
    def residual(self, problem: Problem) -> np.ndarray:
        """Residual (N, shape (n_dof,)) of ``problem`` at the converged positions, full load.

        ``problem`` must be this state's problem with other parameter
        values: the same mesh, the same contact pairs (their laws and
        masters of the same kinds, in the same order) and the same
        constrained DOFs. Contacts evaluate with the converged history.
        """
        base = self.problem
        if problem.mesh.n_nodes != base.mesh.n_nodes or problem.mesh.n_elements != base.mesh.n_elements:
            raise InputError(f"the perturbed problem's mesh ({problem.mesh.n_nodes} nodes, "
                             f"{problem.mesh.n_elements} elements) is not the converged one's "
                             f"({base.mesh.n_nodes}, {base.mesh.n_elements})")
        if len(problem.contacts) != len(self._contacts):
            raise InputError(f"the perturbed problem has {len(problem.contacts)} contact pairs, the converged "
                             f"one {len(self._contacts)}")
        asm = self._assembler_for(problem)
        rho = problem.gauss_point_properties()[2]
        fext = problem.external_force_history(asm, rho).at(1.0)
        x = self.positions.ravel()
        if self._same_reference(problem):
            states = [st.with_contact(c) for st, c in zip(self._contacts, problem.contacts)]
        else:
            # another reference: the slave areas and tied anchors are the new reference's; the
            # converged multipliers and open/closed sets are kept (a frictional history is not)
            states = []
            for st, c in zip(self._contacts, problem.contacts):
                if st.frictional:
                    raise InputError(f"contact {c.name!r}: a derivative with respect to the reference "
                                     f"coordinates needs a path-independent contact, not friction")
                new = ContactState(c, problem.mesh, x)
                new.multiplier = st.multiplier.copy()
                new.frozen = st.frozen
                states.append(new)
        system = _System(asm, states, springs=problem.nodal_springs())
        r, _, _, bad = system.evaluate(x, 1.0, tangent=False)
        if bad.size:
            raise SolverError(f"the perturbed problem inverts {bad.size} elements at the converged positions")
        return r - fext

    def _same_reference(self, problem) -> bool:
        return problem.mesh is self.problem.mesh or np.array_equal(problem.mesh.nodes, self.problem.mesh.nodes)

    def _assembler_for(self, problem):
        """The assembler of ``problem``: the converged one's geometry and pattern with its materials."""
        if self._asm is None or problem.formulation != self.problem.formulation \
                or problem.formulation == "average_nodal_pressure" or not self._same_reference(problem):
            return make_assembler(problem)[0]
        c1, kappa, _ = problem.gauss_point_properties()
        c2, fibre = problem.gauss_point_fibres()
        laws = problem.gauss_point_laws()
        asm = copy.copy(self._asm)
        asm.c1 = np.ascontiguousarray(c1, dtype=np.float64)
        asm.kappa = np.ascontiguousarray(kappa, dtype=np.float64)
        shape = asm.c1.shape
        asm.c2 = np.zeros(shape) if c2 is None else np.ascontiguousarray(c2, dtype=np.float64)
        if fibre is None:
            fibre = np.zeros(shape + (3,))
            fibre[..., 0] = 1.0
        asm.fibre = np.ascontiguousarray(fibre, dtype=np.float64)
        asm.law_terms = None if laws is None else tuple(np.ascontiguousarray(t, dtype=np.float64) for t in laws)
        return asm

    def back_substitute(self, rhs_free: np.ndarray) -> np.ndarray:
        """``K_ff^-1 rhs`` for free-DOF right-hand sides (n_free,) or (n_free, k)."""
        if self._closed:
            raise InputError("this Tangent is closed: its factors were released")
        b = np.asarray(rhs_free, float)
        cols = b.reshape(b.shape[0], -1)
        out = np.column_stack([self._ls.solve(cols[:, j]) for j in range(cols.shape[1])])
        self.back_substitutions += cols.shape[1]
        if not np.all(np.isfinite(out)):
            raise SolverError("the back-substitution gave non-finite values (singular tangent)")
        return out.reshape(b.shape)

    @property
    def free(self) -> np.ndarray:
        """Free DOFs (n_dof,) bool."""
        return self._free

    def reference_product(self, problem_at, v, *, step: float | None = None) -> np.ndarray:
        """``dR/dX v``: the residual's change (N, shape (n_dof,)) when the reference moves along ``v``.

        ``problem_at(nodes) -> Problem`` is this state's problem on the
        reference ``nodes`` (n_nodes, 3), m; the residual is taken at the
        converged positions, by central differences of two assemblies
        (``step`` in m at the largest component of ``v``; default a
        millionth of the mesh's bounding-box diagonal).
        """
        v = np.asarray(v, float).ravel()
        vmax = float(np.abs(v).max())
        if vmax == 0.0:
            return np.zeros_like(v)
        h = (1e-6 * self.problem.mesh.bounding_box_diagonal() if step is None else float(step)) / vmax
        X = self.problem.mesh.nodes
        r_plus = self.residual(problem_at(X + h * v.reshape(-1, 3)))
        r_minus = self.residual(problem_at(X - h * v.reshape(-1, 3)))
        return (r_plus - r_minus) / (2.0 * h)

    def sensitivities(self, problem_of, theta, steps) -> np.ndarray:
        """Derivatives of the nodal positions with respect to each parameter.

        Parameters
        ----------
        problem_of : callable
            ``problem_of(theta) -> Problem``: the problem at parameter values
            ``theta`` (the converged state's problem at the given ``theta``).
        theta : array-like, shape (n,)
            The parameter values of the converged state.
        steps : array-like, shape (n,)
            Central-difference steps of the residual, in each parameter's
            units (small: the residual is smooth and no re-solve is involved).

        Returns
        -------
        ndarray, shape (n, n_nodes, 3)
            ``dx/dtheta_k`` in m per unit of parameter k.
        """
        theta = np.asarray(theta, float).ravel()
        steps = np.asarray(steps, float).ravel()
        if steps.shape != theta.shape or not np.all(steps > 0):
            raise InputError(f"steps must be {theta.size} positive numbers, got {steps.tolist()}")
        free, cdofs = self._free, self._cdofs
        n_dof = free.size
        rhs, du_c = [], []
        for k, h in enumerate(steps):
            parts, cvs = [], []
            for sign in (1.0, -1.0):
                th = theta.copy()
                th[k] += sign * h
                prob = problem_of(th)
                d, cv = prob.dirichlet_history()
                if not np.array_equal(d, cdofs):
                    raise InputError(f"parameter {k} changes which DOFs are prescribed; a sensitivity needs "
                                     f"the same supports on both sides")
                parts.append(self.residual(prob))
                cvs.append(cv.at(1.0))
            dR = (parts[0] - parts[1]) / (2.0 * h)
            dc = np.zeros(n_dof)
            dc[cdofs] = (cvs[0] - cvs[1]) / (2.0 * h)
            du_c.append(dc)
            rhs.append(-(dR + (self._K @ dc if np.any(dc) else 0.0))[free])
        du_f = self.back_substitute(np.column_stack(rhs))
        out = np.zeros((theta.size, n_dof))
        for k in range(theta.size):
            out[k] = du_c[k]
            out[k, free] = du_f[:, k]
        return out.reshape(theta.size, -1, 3)


def unloaded_sensitivities(source: Tangent, target: Tangent, source_of, target_of, theta, steps, *,
                           rtol: float = 1e-8, max_iterations: int = 200) -> dict:
    """Sensitivities of a target state whose reference is an unloaded state that moves with the parameters.

    The reference ``X(theta)`` is defined by the source solve reproducing
    the imaged shape, ``phi(X, theta) = x_img``; the target state solves
    ``R_t(x, X, theta) = 0``. Differentiating both,

        phi_X dX/dtheta = -phi_theta,
        K_t dx/dtheta = -(dR_t/dtheta + dR_t/dX dX/dtheta),

    with ``phi_theta`` and ``phi_X v = -K_s^-1 dR_s/dX v`` from the source
    solve's tangent ``K_s`` (a back-substitution each) and ``dR/dX v`` the
    residual's change when the reference moves along ``v``
    (:meth:`Tangent.reference_product`, two assemblies). ``phi_X`` is never
    formed: GMRES solves with it matrix-free. For small strains ``phi_X``
    is the identity (``R = K (x - X)``), so few iterations are needed.

    Parameters
    ----------
    source : Tangent
        Of the source (imaging) load solved on the unloaded reference; its
        converged positions are (up to the unloading tolerance) the imaged
        shape.
    target : Tangent
        Of the target load solved on the same reference.
    source_of, target_of : callable
        ``(theta, nodes) -> Problem``: the source and target problems at
        parameters ``theta`` on the reference ``nodes`` (n_nodes, 3), m.
    theta, steps
        As for :meth:`Tangent.sensitivities`.
    rtol : float
        GMRES' relative residual.
    max_iterations : int
        GMRES iterations per parameter.

    Returns
    -------
    dict
        ``target``: ``dx/dtheta`` (n, n_nodes, 3), m per unit parameter;
        ``reference``: ``dX/dtheta`` (n, n_nodes, 3); ``gmres_iterations``
        per parameter; ``back_substitutions`` (both tangents).

    Raises
    ------
    SolverError
        GMRES did not reach ``rtol``.
    """
    from scipy.sparse.linalg import LinearOperator, gmres

    theta = np.asarray(theta, float).ravel()
    X = source.problem.mesh.nodes
    if target.problem.mesh.n_nodes != source.problem.mesh.n_nodes or not np.allclose(
            target.problem.mesh.nodes, X, rtol=0.0, atol=1e-12):
        raise InputError("the source and target tangents must share one reference (the unloaded state)")
    fs = source.free
    n_dof = fs.size
    phi = source.sensitivities(lambda th: source_of(th, X), theta, steps).reshape(theta.size, -1)

    def phi_x(v_free):
        v = np.zeros(n_dof)
        v[fs] = v_free
        r = source.reference_product(lambda nodes: source_of(theta, nodes), v)
        return -source.back_substitute(r[fs])

    op = LinearOperator((int(fs.sum()),) * 2, matvec=phi_x, dtype=float)
    dX = np.zeros((theta.size, n_dof))
    its = []
    for k in range(theta.size):
        count = [0]
        sol, info = gmres(op, -phi[k, fs], rtol=rtol, atol=0.0, restart=min(50, max_iterations),
                          maxiter=max_iterations, callback=lambda _: count.__setitem__(0, count[0] + 1),
                          callback_type="pr_norm")
        if info != 0:
            raise SolverError(f"unloaded-state sensitivity of parameter {k}: GMRES did not reach a relative "
                              f"residual of {rtol:g} in {count[0]} iterations")
        dX[k, fs] = sol
        its.append(count[0])
    if np.any(dX[:, ~target.free] != 0.0):
        raise InputError("the target holds DOFs that the source leaves free: the reference's change there "
                         "would be a prescribed displacement of the target (not supported)")
    dx_theta = target.sensitivities(lambda th: target_of(th, X), theta, steps).reshape(theta.size, -1)
    ft = target.free
    out = np.zeros((theta.size, n_dof))
    for k in range(theta.size):
        r = target.reference_product(lambda nodes: target_of(theta, nodes), dX[k])
        out[k] = dx_theta[k]
        out[k, ft] -= target.back_substitute(r[ft])
        out[k, ~ft] += dX[k, ~ft]
    return {"target": out.reshape(theta.size, -1, 3), "reference": dX.reshape(theta.size, -1, 3),
            "gmres_iterations": its, "back_substitutions": source.back_substitutions + target.back_substitutions}
