"""Explicit dynamics: central differences with lumped mass (the TLED scheme).

NiftySim and other GPU soft-tissue codes integrate the equations of motion

    M u'' + alpha M u' + f_int(u) = f_ext(t)

with the central-difference rule and a diagonal (lumped) mass, which needs
no linear solve but a time step below the dilatational wave's transit time
through the smallest element (``dt < h / c_p``, ``c_p = sqrt((kappa + 4/3
mu) / rho)``). This module runs the same scheme on an itkbiomech
:class:`~itkbiomech.mechanics.problem.Problem`, so a result of such a code
can be reproduced step for step instead of compared with a static
equilibrium it may not have reached (mass damping of 0.065 1/s, as in the
NiftySim breast model, leaves a loaded body oscillating).

The update, with ``A = 1 / (M/dt^2 + alpha M/(2 dt))``, is

    u_{n+1} = A (f_ext - f_int(u_n)) + 2 M A / dt^2 u_n
              + (alpha M A / (2 dt) - M A / dt^2) u_{n-1},

then the prescribed degrees of freedom are set, then every slave node that
has crossed a frictionless rigid plate is put back on it (kinematic
contact: the plate carries exactly the force that stops the node, and there
is no penetration). Loads and plate motions follow load curves of the time
ratio ``t / T``: ``"ramp"`` (linear), ``"smooth"`` (``10 s^3 - 15 s^4 + 6
s^5``, zero velocity and acceleration at both ends) or ``"step"``.

Linear tetrahedra take a dedicated numba kernel (first Piola stress of the
neo-Hookean solid, ``P = mu J^{-2/3} (F - I1/3 F^{-T}) + kappa J (J - 1)
F^{-T}``); other elements use the general assembler's internal forces.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from itertools import combinations

import numpy as np
import scipy.sparse as sp
from numba import njit, prange
from scipy.sparse.csgraph import reverse_cuthill_mckee
from tqdm.auto import tqdm

from ..errors import InputError, SolverError
from .assembly import Assembler
from .contact import ContactState, Frictionless, RigidPlate
from .kernels import color_elements
from .loading import LoadHistory
from .problem import Problem

__all__ = ["ExplicitSettings", "ExplicitSolution", "load_curve", "solve_explicit",
           "critical_time_step"]

CURVES = ("ramp", "smooth", "step")


def load_curve(kind: str, s):
    """Load-curve value at time ratio ``s`` (clipped to [0, 1]).

    ``"ramp"``: ``s``; ``"smooth"``: ``s^3 (10 - 15 s + 6 s^2)`` (NiftySim's
    POLY345, which starts and ends at rest); ``"step"``: full value from the
    first step on (a suddenly applied load, for free vibration).
    """
    s = np.clip(s, 0.0, 1.0)
    if kind == "step":
        return np.where(s > 0, 1.0, 0.0)
    if kind == "ramp":
        return s
    if kind == "smooth":
        return s ** 3 * (10.0 - s * (15.0 - 6.0 * s))
    raise InputError(f"load curve must be one of {CURVES}, got {kind!r}")


@dataclass(frozen=True)
class ExplicitSettings:
    """Time integration of :func:`solve_explicit`.

    Parameters
    ----------
    time_step : float
        Central-difference step, s. Must be below the stability limit
        (:func:`critical_time_step`); a step above 0.9 of it is refused.
    total_time : float
        Simulated time T, s; the loads reach full value at ``T``.
    mass_damping : float
        Mass-proportional damping coefficient alpha, 1/s.
    load_curve : {"ramp", "smooth", "step"}
        Curve of the loads (gravity, forces) and prescribed displacements.
    plate_curve : {"ramp", "smooth", "step"}
        Curve of the rigid plates' motion.
    history_every : int
        Record time, kinetic energy and plate forces every this many steps.
    precision : {"double", "single"}
        Storage of displacements, forces and element data: ``"single"``
        rounds them to float32 every step, as GPU codes such as NiftySim do
        (the element arithmetic itself stays double): a probe of how much a
        result depends on round-off. On NiftySim's breast model (time step
        0.82 of the limit) it diverged at t = 0.8 s: with the ``"exact"``
        coefficients cast to float32, B + C - 1 = +5.96e-8 at every node, a
        uniform negative spring under which the free rigid motions (x,
        rotation about z) grow as exp(24 t).
    coefficients : {"exact", "float32"}
        The update's per-node coefficients A, B, C. ``"exact"``: computed in
        double, so that B + C = 1 (no force on a body at rest). ``"float32"``:
        computed in single-precision arithmetic in NiftySim's order
        (``A = 1/(M/dt/dt + alpha M/2/dt)``, ``B = 2 M A/dt/dt``,
        ``C = alpha M A/2/dt - B/2``), as NiftySim's GPU time stepper does;
        then ``B + C - 1 = eps`` differs from zero by round-off at each node,
        and the update carries a spurious force ``-eps u / A`` on the
        displacement ``u``: a spring that pulls each node back to its
        reference position where ``eps < 0`` (on NiftySim's breast mesh
        55 % of the nodes, zero at 38 %; mean eps = -3.8e-8; at NiftySim's
        displacements 1.6x the weight, median). Replicates NiftySim's
        scheme, round-off in the coefficients included.
    """

    time_step: float
    total_time: float
    mass_damping: float = 0.0
    load_curve: str = "ramp"
    plate_curve: str = "smooth"
    history_every: int = 1000
    precision: str = "double"
    coefficients: str = "exact"

    def __post_init__(self):
        for name in ("time_step", "total_time"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise InputError(f"ExplicitSettings.{name} must be a positive time in s, got {v!r}")
        if not (math.isfinite(self.mass_damping) and self.mass_damping >= 0):
            raise InputError(f"ExplicitSettings.mass_damping must be >= 0 (1/s), got {self.mass_damping!r}")
        for name in ("load_curve", "plate_curve"):
            if getattr(self, name) not in CURVES:
                raise InputError(f"ExplicitSettings.{name} must be one of {CURVES}, got {getattr(self, name)!r}")
        if self.precision not in ("double", "single"):
            raise InputError(f"ExplicitSettings.precision must be 'double' or 'single', got {self.precision!r}")
        if self.coefficients not in ("exact", "float32"):
            raise InputError(f"ExplicitSettings.coefficients must be 'exact' or 'float32', got "
                             f"{self.coefficients!r}")
        if int(self.history_every) < 1:
            raise InputError(f"ExplicitSettings.history_every must be >= 1, got {self.history_every!r}")

    @property
    def n_steps(self) -> int:
        return max(1, int(round(self.total_time / self.time_step)))


@dataclass
class ExplicitSolution:
    """Result of :func:`solve_explicit`.

    Attributes
    ----------
    positions : ndarray (n_nodes, 3)
        Nodal positions at ``total_time``, m.
    velocities : ndarray (n_nodes, 3)
        Central-difference velocities at the last half step, m/s.
    history : dict of ndarrays
        ``time`` (s), ``kinetic_energy`` (J), ``plate_force`` (N, one
        column per plate: the force the plate exerts on the body along its
        normal) and, with ``watch``, ``watch`` (m) every ``history_every``
        steps.
    plate_forces : ndarray (n_plates,)
        Plate forces of the last step, N.
    steps : int
    wall_s : float
    time_step : float
    critical_time_step : float
    """

    problem: Problem
    positions: np.ndarray
    velocities: np.ndarray
    history: dict
    plate_forces: np.ndarray
    steps: int
    wall_s: float
    time_step: float
    critical_time_step: float

    @property
    def displacement(self) -> np.ndarray:
        return self.positions - self.problem.mesh.nodes


# ----------------------------------------------------------------- kernels
@njit(cache=True, inline="always")
def _tet4_piola(e, u, conn, dNdX, mu, kappa):
    """First Piola stress of linear tetrahedron ``e`` (neo-Hookean), and 1 if it is inverted."""
    F00 = 1.0; F01 = 0.0; F02 = 0.0
    F10 = 0.0; F11 = 1.0; F12 = 0.0
    F20 = 0.0; F21 = 0.0; F22 = 1.0
    for a in range(4):
        n = conn[e, a]
        g0 = dNdX[e, a, 0]; g1 = dNdX[e, a, 1]; g2 = dNdX[e, a, 2]
        u0 = u[n, 0]; u1 = u[n, 1]; u2 = u[n, 2]
        F00 += u0 * g0; F01 += u0 * g1; F02 += u0 * g2
        F10 += u1 * g0; F11 += u1 * g1; F12 += u1 * g2
        F20 += u2 * g0; F21 += u2 * g1; F22 += u2 * g2
    # cofactor matrix = J F^{-T}
    c00 = F11 * F22 - F12 * F21; c01 = F12 * F20 - F10 * F22; c02 = F10 * F21 - F11 * F20
    c10 = F02 * F21 - F01 * F22; c11 = F00 * F22 - F02 * F20; c12 = F01 * F20 - F00 * F21
    c20 = F01 * F12 - F02 * F11; c21 = F02 * F10 - F00 * F12; c22 = F00 * F11 - F01 * F10
    J = F00 * c00 + F01 * c01 + F02 * c02
    bad = 0
    if not (J > 0.0):
        bad = 1
        J = 1e-12
    I1 = (F00 * F00 + F01 * F01 + F02 * F02 + F10 * F10 + F11 * F11 + F12 * F12
          + F20 * F20 + F21 * F21 + F22 * F22)
    r = 1.0 / np.cbrt(J)
    s = mu[e] * r * r
    # P = s F + q cof(F),  q = kappa (J - 1) - s I1 / (3 J)
    q = kappa[e] * (J - 1.0) - s * I1 / (3.0 * J)
    return (s * F00 + q * c00, s * F01 + q * c01, s * F02 + q * c02,
            s * F10 + q * c10, s * F11 + q * c11, s * F12 + q * c12,
            s * F20 + q * c20, s * F21 + q * c21, s * F22 + q * c22, bad)


@njit(cache=True, parallel=True)
def _tet4_element_forces(u, conn, dNdX, vol, mu, kappa, fe):
    """Internal nodal forces of each linear tetrahedron into ``fe`` (n_el, 4, 3), N."""
    n_el = conn.shape[0]
    bad = 0
    for e in prange(n_el):
        P00, P01, P02, P10, P11, P12, P20, P21, P22, b = _tet4_piola(e, u, conn, dNdX, mu, kappa)
        bad += b
        v = vol[e]
        for a in range(4):
            g0 = dNdX[e, a, 0]; g1 = dNdX[e, a, 1]; g2 = dNdX[e, a, 2]
            fe[e, a, 0] = v * (P00 * g0 + P01 * g1 + P02 * g2)
            fe[e, a, 1] = v * (P10 * g0 + P11 * g1 + P12 * g2)
            fe[e, a, 2] = v * (P20 * g0 + P21 * g1 + P22 * g2)
    return bad


@njit(cache=True, parallel=True)
def _tet4_colored_forces(u, conn, dNdX, vol, mu, kappa, color_ptr, out):
    """Internal nodal forces (N) of the linear tetrahedra summed straight into ``out`` (n_nodes, 3).

    The elements are sorted by colour (``color_ptr``): elements of one colour
    share no node, so the threads of a colour never add to the same node.
    Saves writing and re-reading the (n_el, 4, 3) element forces.
    """
    out[:] = 0.0
    bad = 0
    for c in range(color_ptr.shape[0] - 1):
        for e in prange(color_ptr[c], color_ptr[c + 1]):
            P00, P01, P02, P10, P11, P12, P20, P21, P22, b = _tet4_piola(e, u, conn, dNdX, mu, kappa)
            bad += b
            v = vol[e]
            for a in range(4):
                n = conn[e, a]
                g0 = dNdX[e, a, 0]; g1 = dNdX[e, a, 1]; g2 = dNdX[e, a, 2]
                out[n, 0] += v * (P00 * g0 + P01 * g1 + P02 * g2)
                out[n, 1] += v * (P10 * g0 + P11 * g1 + P12 * g2)
                out[n, 2] += v * (P20 * g0 + P21 * g1 + P22 * g2)
    return bad


@njit(cache=True, parallel=True)
def _gather(fe, ptr, items, out):
    """Sum element-node forces ``fe`` (n_el*4, 3) into nodes by the CSR map ``ptr, items``."""
    n = out.shape[0]
    for i in prange(n):
        a0 = 0.0; a1 = 0.0; a2 = 0.0
        for k in range(ptr[i], ptr[i + 1]):
            j = items[k]
            a0 += fe[j, 0]; a1 += fe[j, 1]; a2 += fe[j, 2]
        out[i, 0] = a0; out[i, 1] = a1; out[i, 2] = a2


@njit(cache=True, parallel=True)
def _central_difference(u_next, u, u_prev, fext, fint, A, B, C):
    n = u.shape[0]
    for i in prange(n):
        for d in range(3):
            u_next[i, d] = A[i] * (fext[i, d] - fint[i, d]) + B[i] * u[i, d] + C[i] * u_prev[i, d]


@njit(cache=True)
def _project_on_plate(u_next, X, nodes, A, p, n, uax, vax, h0, h1, finite):
    """Put slave nodes behind the plate back on it.

    Returns the force (N, along the plate normal) that makes this
    correction in one update: a correction ``delta`` of ``u_next`` is the
    force ``delta / A`` (``A`` the update's coefficient of the nodal force).
    """
    total = 0.0
    for k in range(nodes.shape[0]):
        i = nodes[k]
        d0 = X[i, 0] + u_next[i, 0] - p[0]
        d1 = X[i, 1] + u_next[i, 1] - p[1]
        d2 = X[i, 2] + u_next[i, 2] - p[2]
        g = d0 * n[0] + d1 * n[1] + d2 * n[2]
        if g >= 0.0:
            continue
        if finite:
            if abs(d0 * uax[0] + d1 * uax[1] + d2 * uax[2]) > h0:
                continue
            if abs(d0 * vax[0] + d1 * vax[1] + d2 * vax[2]) > h1:
                continue
        u_next[i, 0] -= g * n[0]
        u_next[i, 1] -= g * n[1]
        u_next[i, 2] -= g * n[2]
        total -= g / A[i]
    return total


def _node_map(conn, n_nodes):
    """CSR map node -> rows of the flattened (n_el*4) element-node array."""
    flat = conn.ravel()
    order = np.argsort(flat, kind="stable").astype(np.int64)
    counts = np.bincount(flat, minlength=n_nodes)
    ptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    return ptr, order


def _bandwidth_order(asm) -> np.ndarray:
    """Reverse Cuthill-McKee order of the mesh's node graph (new -> old node numbers)."""
    n = asm.mesh.n_nodes
    g = sp.csr_matrix((np.ones(len(asm.node_cols), dtype=np.int8), asm.node_cols, asm.node_rowptr), shape=(n, n))
    return np.asarray(reverse_cuthill_mckee(g, symmetric_mode=True), dtype=np.int64)


def update_coefficients(M, dt, alpha, arithmetic="exact"):
    """Per-node coefficients of ``u_next = A f + B u + C u_prev``.

    ``M`` lumped masses (kg), ``dt`` the time step (s), ``alpha`` the mass
    damping (1/s). ``arithmetic="float32"`` evaluates them in single
    precision in NiftySim's order (see :class:`ExplicitSettings`); the
    result is returned as float64 either way.
    """
    if arithmetic == "float32":
        f = np.float32
        m, h, a = np.asarray(M, dtype=f), f(dt), f(alpha)
        A = f(1) / (m / h / h + a * m / f(2) / h)
        B = f(2) * m * A / h / h
        C = a * m * A / f(2) / h - B / f(2)
        return A.astype(float), B.astype(float), C.astype(float)
    M = np.asarray(M, dtype=float)
    A = 1.0 / (M / dt ** 2 + alpha * M / (2.0 * dt))
    B = 2.0 * M * A / dt ** 2
    C = alpha * M * A / (2.0 * dt) - B / 2.0
    return A, B, C


def critical_time_step(mesh, c1, kappa, rho) -> float:
    """Central-difference stability limit, s: min over elements of ``h_e / c_p``.

    ``h_e`` is the element's smallest height (tetrahedra: 3 V / largest face
    area; other elements: the shortest edge), ``c_p = sqrt((kappa + 8/3 C1)
    / rho)`` the dilatational wave speed.
    """
    X = mesh.nodes
    conn = mesh.elements
    if mesh.cell_type.name == "tetra":
        P = X[conn]
        faces = ((1, 2, 3), (0, 2, 3), (0, 1, 3), (0, 1, 2))
        vol = np.abs(np.einsum("ij,ij->i", P[:, 1] - P[:, 0],
                               np.cross(P[:, 2] - P[:, 0], P[:, 3] - P[:, 0]))) / 6.0
        amax = np.zeros(len(conn))
        for a, b, c in faces:
            amax = np.maximum(amax, 0.5 * np.linalg.norm(np.cross(P[:, b] - P[:, a], P[:, c] - P[:, a]), axis=1))
        h = 3.0 * vol / amax
    else:
        P = X[conn]
        h = np.full(len(conn), np.inf)
        for a, b in combinations(range(conn.shape[1]), 2):
            h = np.minimum(h, np.linalg.norm(P[:, a] - P[:, b], axis=1))
    cp = np.sqrt((kappa.max(axis=1) + 8.0 / 3.0 * c1.max(axis=1)) / rho.min(axis=1))
    return float(np.min(h / cp))


# complexity: the time loop and its records in one place
def solve_explicit(problem: Problem, settings: ExplicitSettings, *, progress: bool = False,  # noqa: C901
                   check_every: int = 1000, stop_time: float | None = None,
                   watch=None, node_order: str = "rcm", tet4_kernel: str = "gather") -> ExplicitSolution:
    """Integrate the equations of motion from rest by central differences.

    Parameters
    ----------
    problem : Problem
        Mesh, materials (with their densities, kg/m^3), prescribed
        displacements, loads, and frictionless :class:`RigidPlate` contacts
        (kinematic: a slave node behind a plate is put back on it). Tied or
        frictional contact and rigid surfaces are not supported here.
    settings : ExplicitSettings
    progress : bool
        Show a tqdm bar of the simulated time.
    check_every : int
        Check for NaN and inverted elements every this many steps.
    stop_time : float, optional
        Stop at this time, s (the load curves still refer to
        ``settings.total_time``): the state part-way through the loading.
    watch : node set name or sequence of node indices, optional
        Record these nodes' displacements (m) in ``history["watch"]``,
        shape (n_records, n_watched, 3), every ``history_every`` steps.
    node_order : {"rcm", "input"}
        Work in a reverse Cuthill-McKee node order (default; faster) or in
        the mesh's own (the benchmark's baseline). The result is the same.
    tet4_kernel : {"gather", "colored"}
        Linear tetrahedra: write the element forces per element and gather
        them per node (default), or sum them straight into the nodes one
        element colour at a time. The same forces up to the order of the
        sums. On NiftySim's breast mesh (2 cores, 3 x 1000 steps, same
        process) "colored" took 5.25 ms/step against 4.78: it saves the
        element-force traffic but loses the RCM locality within a colour.

    Returns
    -------
    ExplicitSolution

    Raises
    ------
    InputError
        A time step above 0.9 of the stability limit, or unsupported contact.
    SolverError
        NaN or inverted elements (the time step is too large or the mesh
        collapses); ``error.last_good`` holds the positions of the last
        check that passed and ``error.time`` its time, s.
    """
    mesh = problem.mesh
    if problem.formulation == "average_nodal_pressure":
        # its forces are cheap, but the explicit kernels below are per element
        raise InputError("explicit dynamics supports the 'standard' and 'mean_dilatation' formulations, "
                         "not 'average_nodal_pressure' (use the static solve)")
    for c in problem.contacts:
        if not isinstance(c.master, RigidPlate) or not isinstance(c.law, Frictionless):
            raise InputError(f"contact {c.name!r}: explicit dynamics supports frictionless rigid plates "
                             f"only, got {type(c.master).__name__} with {type(c.law).__name__}")
    if problem.nodal_springs()[0].size:
        raise InputError("explicit dynamics does not support NodalSpring loads (use the static solve)")
    if problem.gauss_point_fibres()[0] is not None:
        raise InputError("explicit dynamics does not model fibres (TransverselyIsotropic); use the static solve")
    if problem.gauss_point_laws() is not None:
        raise InputError("explicit dynamics supports neo-Hookean materials only; this problem has "
                         "Hyperelastic laws (use the static solve)")
    c1, kappa, rho = problem.gauss_point_properties()
    dt_crit = critical_time_step(mesh, c1, kappa, rho)
    dt = float(settings.time_step)
    if dt > 0.9 * dt_crit:
        raise InputError(f"ExplicitSettings.time_step = {dt:.3g} s is above 0.9 of the central-difference "
                         f"stability limit {dt_crit:.3g} s of this mesh (smallest element height over the "
                         f"dilatational wave speed); take a smaller step")
    tet4 = mesh.cell_type.name == "tetra" and mesh.elements.shape[1] == 4
    asm = Assembler(mesh, c1, kappa, formulation=problem.formulation)
    if problem.formulation == "mean_dilatation" and tet4:
        tet4 = False           # a linear tet's mean dilatation is its own J: same forces, general path
    M = asm.lumped_mass(rho)
    if np.any(M <= 0):
        raise InputError(f"{int(np.sum(M <= 0))} nodes have no mass (density must be > 0)")
    fext_h = problem.external_force_history(asm, rho)
    cdofs, chist = problem.dirichlet_history()
    X = np.ascontiguousarray(mesh.nodes, dtype=float)
    n = mesh.n_nodes
    plates = [(c.master, np.asarray(ContactState(c, mesh, X.ravel()).nodes, dtype=np.int64))
              for c in problem.contacts]
    # Work in a reverse Cuthill-McKee node order (elements sorted to match):
    # neighbouring elements then touch nearby memory, 1.5x faster on the
    # breast mesh. ``perm`` maps work to problem node numbers.
    if node_order not in ("rcm", "input"):
        raise InputError(f"node_order must be 'rcm' or 'input', got {node_order!r}")
    if tet4_kernel not in ("colored", "gather"):
        raise InputError(f"tet4_kernel must be 'colored' or 'gather', got {tet4_kernel!r}")
    perm = _bandwidth_order(asm) if node_order == "rcm" else np.arange(n, dtype=np.int64)
    inv = np.empty_like(perm)
    inv[perm] = np.arange(n)
    X = np.ascontiguousarray(X[perm])
    M = M[perm]
    fext_parts = LoadHistory(3 * n)
    for v, r in fext_h.parts:
        fext_parts.add(v.reshape(-1, 3)[perm].ravel(), r)
    cdofs = (3 * inv[cdofs // 3] + cdofs % 3).astype(np.int64)
    plates = [(pl, np.sort(inv[nodes])) for pl, nodes in plates]
    watched = None if watch is None else inv[problem.node_indices(watch)]
    alpha = float(settings.mass_damping)
    real = np.float32 if settings.precision == "single" else np.float64
    A, B, C = update_coefficients(M, dt, alpha, settings.coefficients)
    A, B, C = (np.ascontiguousarray(v, dtype=real) for v in (A, B, C))
    if tet4:
        conn = inv[mesh.elements]
        eo = (np.argsort(conn.min(axis=1), kind="stable") if node_order == "rcm"
              else np.arange(len(conn)))
        conn = np.ascontiguousarray(conn[eo], dtype=np.int64)
        if tet4_kernel == "colored":
            colors, status = color_elements(conn, n)
            if status != 0:
                raise InputError("the tetrahedra need more than 63 colours (a node in too many elements)")
            by_color = np.argsort(colors, kind="stable")       # keeps the node order within a colour
            eo, conn = eo[by_color], np.ascontiguousarray(conn[by_color])
            color_ptr = np.concatenate([[0], np.cumsum(np.bincount(colors))]).astype(np.int64)
        dNdX = np.ascontiguousarray(asm.dNdX[eo, 0], dtype=real)
        vol = np.ascontiguousarray(asm.w0[eo, 0], dtype=real)
        mu = np.ascontiguousarray(2.0 * c1[eo, 0], dtype=real)
        kap = np.ascontiguousarray(kappa[eo, 0], dtype=real)
        if tet4_kernel == "colored":
            def internal(u, out):
                return _tet4_colored_forces(u, conn, dNdX, vol, mu, kap, color_ptr, out)
        else:
            fe = np.zeros((mesh.n_elements, 4, 3), dtype=real)
            ptr, items = _node_map(conn, n)

            def internal(u, out):
                bad = _tet4_element_forces(u, conn, dNdX, vol, mu, kap, fe)
                _gather(fe.reshape(-1, 3), ptr, items, out)
                return bad
    else:
        def internal(u, out):
            r, _, _, bad = asm.assemble((X + u)[inv].ravel(), tangent=False)
            out[:] = r.reshape(-1, 3)[perm]
            return bad.size

    u_prev = np.zeros((n, 3), dtype=real)
    u = np.zeros((n, 3), dtype=real)
    u_next = np.zeros((n, 3), dtype=real)
    fint = np.zeros((n, 3), dtype=real)
    T = settings.n_steps * dt
    steps = settings.n_steps
    if stop_time is not None:
        if not (0 < stop_time <= T * (1 + 1e-12)):
            raise InputError(f"stop_time must be in (0, total_time = {T:g}] s, got {stop_time!r}")
        steps = max(1, int(round(stop_time / dt)))
    every = int(settings.history_every)
    hist_t, hist_ke, hist_pf, hist_w = [], [], [], []
    pf = np.zeros(len(plates))
    bar = None
    if progress:
        bar = tqdm(total=steps, desc="explicit", unit="step", mininterval=1.0)
    last_good, last_t = u.copy(), 0.0
    t0 = time.perf_counter()
    bad_total = 0           # inverted elements seen since the last check
    try:
        for k in range(steps):
            s = (k + 1) * dt / T
            lam_load = float(load_curve(settings.load_curve, s))
            fext = fext_parts.at(lam_load).reshape(-1, 3).astype(real, copy=False)
            bad_total += internal(u, fint)
            _central_difference(u_next, u, u_prev, fext, fint, A, B, C)
            if cdofs.size:
                u_next.reshape(-1)[cdofs] = chist.at(lam_load)
            lam_plate = float(load_curve(settings.plate_curve, s))
            record = (k + 1) % every == 0 or k == steps - 1
            for j, (plate, nodes) in enumerate(plates):
                p, nrm, ua, va, _ = plate.pose(lam_plate)
                hs = plate.half_size or (0.0, 0.0)
                pf[j] = _project_on_plate(u_next, X, nodes, A, p, nrm, ua, va, hs[0], hs[1],
                                          plate.half_size is not None)
            if (k + 1) % check_every == 0 or k == steps - 1:
                if bad_total or not np.all(np.isfinite(u_next)):
                    err = SolverError(f"explicit dynamics failed by t = {(k + 1) * dt:.6g} s: "
                                      f"{bad_total} inverted elements (summed over the steps since "
                                      f"t = {last_t:.6g} s) or NaN (time step {dt:.3g} s, "
                                      f"stability limit {dt_crit:.3g} s)")
                    err.last_good = (X + last_good)[inv]
                    err.time = last_t
                    raise err
                last_good[:] = u_next
                last_t = (k + 1) * dt
            if record:
                v = (u_next - u) / dt
                hist_t.append((k + 1) * dt)
                hist_ke.append(0.5 * float(np.sum(M[:, None] * v * v)))
                hist_pf.append(pf.copy())
                if watched is not None:
                    hist_w.append(u_next[watched].copy())
            u_prev, u, u_next = u, u_next, u_prev
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - t0
    history = {"time": np.asarray(hist_t), "kinetic_energy": np.asarray(hist_ke),
               "plate_force": np.asarray(hist_pf).reshape(len(hist_t), len(plates))}
    if watched is not None:
        history["watch"] = np.asarray(hist_w)
    return ExplicitSolution(problem, (X + u)[inv], ((u - u_prev) / dt)[inv], history, pf.copy(), steps,
                            wall, dt, dt_crit)

