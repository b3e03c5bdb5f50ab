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
from .problem import Problem
from .solver import _System, make_assembler

__all__ = ["Tangent"]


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
        states = [st.with_contact(c) for st, c in zip(self._contacts, problem.contacts)]
        system = _System(asm, states, springs=problem.nodal_springs())
        x = self.positions.ravel()
        r, _, _, bad = system.evaluate(x, 1.0, tangent=False)
        if bad.size:
            raise SolverError(f"the perturbed problem inverts {bad.size} elements at the converged positions")
        return r - fext

    def _assembler_for(self, problem):
        """The assembler of ``problem``: the converged one's geometry and pattern with its materials."""
        if self._asm is None or problem.formulation != self.problem.formulation \
                or problem.formulation == "average_nodal_pressure" \
                or problem.mesh is not self.problem.mesh and not np.array_equal(problem.mesh.nodes,
                                                                                 self.problem.mesh.nodes):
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
