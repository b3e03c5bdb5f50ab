"""Penalty contact of the deformable body with rigid bodies (thesis 2.5; SI units).

Slave side: nodes of a boundary surface of the mesh, each with a tributary
area (a share of its faces' reference area), so that penalty tractions (Pa)
become nodal forces. Master side: a rigid plane or finite rectangular plate
with prescribed motion (translation, rotation about a pivot axis), ramped
with the load factor.

Contact laws (``CN``, ``CT`` in Pa/m; penetration ``d = -gN >= 0``):

* :class:`Frictionless`: ``tN = CN d`` when penetrating, no tangential traction;
* :class:`Frictional`: Coulomb with a penalty stick state: trial
  ``tT = -CT gT`` from the stick anchor; slip when ``|tT| > mu tN``, return
  mapping onto the cone, history per slave node (updated at converged steps),
  unsymmetric tangent while slipping;
* :class:`Tied`: bilateral normal ``tN = -CN (gN - gN0)`` and tangential
  spring ``tT = -CT gT`` from the reference point on the plate (recoverable
  sliding; the reference configuration carries no contact force, and a
  solve started elsewhere finds the same equilibrium):
  ``CT -> infinity`` reproduces a fixed boundary, ``CT -> 0`` frictionless sliding.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import numpy as np

from ..errors import InputError, MaterialError
from ..rotations import rotation_about_axis
from .loading import check_ramp, ramp_factor
from .surface import RigidSurface


def _unit(v, name):
    v = np.asarray(v, dtype=float)
    n = np.linalg.norm(v)
    if v.shape != (3,) or not np.isfinite(n) or n == 0:
        raise InputError(f"{name} must be a finite non-zero 3-vector, got {v!r}")
    return v / n


@dataclass(frozen=True)
class RigidPlate:
    """A rigid plane, or a finite rectangular plate, with prescribed motion.

    Parameters
    ----------
    point : (3,) array
        A point of the contact face at load factor 0, m (the plate centre
        for a finite plate).
    normal : (3,) array
        Unit normal of the contact face, pointing from the plate into the
        body's side.
    translation : (3,) array
        Rigid translation at load factor 1, m (applied after the rotation).
    pivot, axis : (3,) arrays, optional
        Rotation axis (through ``pivot``, direction ``axis``) for
        ``rotation`` (rad at load factor 1), e.g. the thesis' top plate
        pivoting 280 mm from the front.
    rotation : float
        Rotation angle in rad at load factor 1 (right-hand rule about ``axis``).
    half_size : (float, float), optional
        Half extents along ``in_plane_axis`` and ``normal x in_plane_axis``
        (m) for a finite plate; None for an infinite plane.
    in_plane_axis : (3,) array, optional
        First in-plane axis of the plate (default: any perpendicular).
    ramp : (float, float)
        Load-factor interval over which the motion happens (staged loading;
        see :func:`~itkbiomech.mechanics.loading.ramp_factor`).
    """

    point: tuple
    normal: tuple
    translation: tuple = (0.0, 0.0, 0.0)
    pivot: tuple | None = None
    axis: tuple | None = None
    rotation: float = 0.0
    half_size: tuple | None = None
    in_plane_axis: tuple | None = None
    ramp: tuple = (0.0, 1.0)

    def __post_init__(self):
        p = np.asarray(self.point, dtype=float)
        t = np.asarray(self.translation, dtype=float)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise InputError(f"RigidPlate.point must be 3 finite numbers (m), got {self.point!r}")
        if t.shape != (3,) or not np.all(np.isfinite(t)):
            raise InputError(f"RigidPlate.translation must be 3 finite numbers (m), got {self.translation!r}")
        n = _unit(self.normal, "RigidPlate.normal")
        if self.in_plane_axis is None:
            trial = np.eye(3)[np.argmin(np.abs(n))]
            u = np.cross(n, trial)
        else:
            u = np.asarray(self.in_plane_axis, dtype=float)
            u = u - (u @ n) * n
        u = _unit(u, "RigidPlate.in_plane_axis (perpendicular to the normal)")
        if self.rotation != 0.0:
            if self.pivot is None or self.axis is None:
                raise InputError("RigidPlate.rotation needs a pivot and an axis")
            _unit(self.axis, "RigidPlate.axis")
        check_ramp(self.ramp, "RigidPlate")
        if self.half_size is not None:
            hs = tuple(float(h) for h in self.half_size)
            if len(hs) != 2 or min(hs) <= 0:
                raise InputError(f"RigidPlate.half_size must be two positive lengths (m), got {self.half_size!r}")
            object.__setattr__(self, "half_size", hs)
        object.__setattr__(self, "point", tuple(p))
        object.__setattr__(self, "translation", tuple(t))
        object.__setattr__(self, "normal", tuple(n))
        object.__setattr__(self, "in_plane_axis", tuple(u))

    def pose(self, lam: float):
        """Plate frame at load factor ``lam``: (point, normal, u, v, R) with R the rotation."""
        lam = ramp_factor(self.ramp, lam)
        p = np.asarray(self.point)
        R = np.eye(3)
        if self.rotation != 0.0:
            R = rotation_about_axis(_unit(self.axis, "axis"), lam * self.rotation)
            c = np.asarray(self.pivot, dtype=float)
            p = c + R @ (p - c)
        p = p + lam * np.asarray(self.translation)
        n = R @ np.asarray(self.normal)
        u = R @ np.asarray(self.in_plane_axis)
        v = np.cross(n, u)
        return p, n, u, v, R

    def project(self, xs, lam):
        """Closest points (k, 3), normals (k, 3), signed gaps (k,) in m, and whether
        each point lies over the plate (always, for an infinite plane)."""
        p, n, u, v, _ = self.pose(lam)
        d = xs - p
        g = d @ n
        cp = xs - g[:, None] * n[None, :]
        if self.half_size is None:
            inside = np.ones(len(xs), dtype=bool)
        else:
            inside = (np.abs(d @ u) <= self.half_size[0]) & (np.abs(d @ v) <= self.half_size[1])
        return cp, np.broadcast_to(n, xs.shape).copy(), g, inside

    def rotation_matrix(self, lam):
        """The plate's rotation matrix at load factor ``lam`` (from its load-factor-0 frame)."""
        return self.pose(lam)[4]

    def to_world(self, points_ref, lam):
        """Points attached to the plate: from its load-factor-0 frame to ``lam``."""
        p0 = np.asarray(self.point)
        p, _, _, _, R = self.pose(lam)
        return p + (np.asarray(points_ref) - p0) @ R.T

    def to_reference(self, points, lam):
        """Inverse of :meth:`to_world`."""
        p0 = np.asarray(self.point)
        p, _, _, _, R = self.pose(lam)
        return p0 + (np.asarray(points) - p) @ R


@dataclass(frozen=True)
class Frictionless:
    """Frictionless penalty contact, normal penalty ``cn`` in Pa/m.

    ``onset`` (m, default 0): with a value, the normal traction is the smooth
    ``cn onset log(1 + exp(d / onset))``, equal to ``cn d`` beyond a few
    ``onset`` of penetration and vanishing a few ``onset`` away from the plate.
    Force and stiffness are then continuous, which stops Newton cycling
    between open and closed at nodes where the exact contact pressure is zero
    (the edge of a contact zone, a tipping block's heel). 0 gives the sharp
    penalty law ``cn d``.
    """

    cn: float
    onset: float = 0.0

    def __post_init__(self):
        _positive("Frictionless.cn (Pa/m)", self.cn)
        _non_negative("Frictionless.onset (m)", self.onset)


@dataclass(frozen=True)
class Frictional:
    """Coulomb friction with penalty stick: ``cn``, ``ct`` in Pa/m, friction coefficient ``mu``."""

    cn: float
    ct: float
    mu: float
    onset: float = 0.0

    def __post_init__(self):
        _non_negative("Frictional.onset (m)", self.onset)
        _positive("Frictional.cn (Pa/m)", self.cn)
        _positive("Frictional.ct (Pa/m)", self.ct)
        if not (math.isfinite(self.mu) and self.mu >= 0):
            raise MaterialError(f"Frictional.mu must be a finite number >= 0, got {self.mu!r}")


@dataclass(frozen=True)
class Tied:
    """Tied contact: bilateral normal ``cn`` and tangential spring ``ct`` (Pa/m)."""

    cn: float
    ct: float

    def __post_init__(self):
        _positive("Tied.cn (Pa/m)", self.cn)
        if not (math.isfinite(self.ct) and self.ct >= 0):
            raise MaterialError(f"Tied.ct (Pa/m) must be finite and >= 0, got {self.ct!r}")


def _non_negative(name, v):
    if not (isinstance(v, (int, float, np.floating)) and math.isfinite(v) and v >= 0):
        raise MaterialError(f"{name} must be a finite number >= 0, got {v!r}")


def _positive(name, v):
    if not (isinstance(v, (int, float, np.floating)) and math.isfinite(v) and v > 0):
        raise MaterialError(f"{name} must be a finite positive number, got {v!r}")


@dataclass(frozen=True)
class Contact:
    """A contact pair: a slave surface of the mesh against a rigid master.

    Parameters
    ----------
    master : RigidPlate or RigidSurface
    law : Frictionless, Frictional or Tied
    slave : str or int array, optional
        Surface name, or face connectivity; default all boundary faces.
    augmented_tolerance : float, optional
        With a value (m), augmented-Lagrangian updates repeat each load step
        until the largest penetration is below it.
    name : str
        Label used in logs and result fields.
    """

    master: RigidPlate
    law: object
    slave: object = None
    augmented_tolerance: float | None = None
    name: str = "contact"

    def __post_init__(self):
        if not isinstance(self.master, (RigidPlate, RigidSurface)):
            raise InputError(f"Contact.master must be a RigidPlate or RigidSurface, got {self.master!r}")
        if not isinstance(self.law, (Frictionless, Frictional, Tied)):
            raise InputError(f"Contact.law must be Frictionless, Frictional or Tied, got {self.law!r}")
        if self.augmented_tolerance is not None and not self.augmented_tolerance > 0:
            raise InputError("Contact.augmented_tolerance must be positive (m)")


def tributary_areas(nodes: np.ndarray, faces: np.ndarray, n_nodes: int) -> np.ndarray:
    """Each node's share of the area (m^2) of the faces around it (area / corners)."""
    x = nodes[faces]
    if faces.shape[1] == 4:
        a = 0.5 * np.linalg.norm(np.cross(x[:, 2] - x[:, 0], x[:, 3] - x[:, 1]), axis=1)
    elif faces.shape[1] == 3:
        a = 0.5 * np.linalg.norm(np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0]), axis=1)
    else:
        raise InputError(f"slave faces must have 3 or 4 nodes, got {faces.shape[1]}")
    out = np.zeros(n_nodes)
    np.add.at(out, faces.ravel(), np.repeat(a / faces.shape[1], faces.shape[1]))
    return out


class ContactState:
    """Slave nodes, areas and history of one contact pair during a solve."""

    def __init__(self, contact: Contact, mesh, x0: np.ndarray):
        self.contact = contact
        if contact.slave is None:
            faces = mesh.boundary_faces()
        elif isinstance(contact.slave, str):
            faces = mesh.surface(contact.slave)
        else:
            faces = np.asarray(contact.slave, dtype=np.int64)
        if faces.size == 0:
            raise InputError(f"contact {contact.name!r}: the slave surface has no faces")
        area = tributary_areas(mesh.nodes, faces, mesh.n_nodes)
        self.nodes = np.flatnonzero(area > 0)
        self.area = area[self.nodes]
        law = contact.law
        self.cn = law.cn
        self.ct = getattr(law, "ct", 0.0)
        self.mu = getattr(law, "mu", None)
        self.onset = getattr(law, "onset", 0.0)
        self.tied = isinstance(law, Tied)
        self.frictional = isinstance(law, Frictional)
        self.multiplier = np.zeros(len(self.nodes))        # augmented-Lagrangian normal force, N
        # stick anchors: points on the master, in its load-factor-0 frame, from
        # the last converged state
        cp, n0, _, _ = self._local(x0.reshape(-1, 3)[self.nodes], 0.0)
        self.anchor = cp.copy()
        self.gap0 = np.zeros(len(self.nodes))
        if self.tied:
            # Tied nodes are attached where they are in the reference (the
            # mesh's nodes): the springs act on the gap change and the
            # tangential motion since then, so the reference is free of
            # contact force. Tying them at the start ``x0`` instead made a
            # warm start (x0 a deformed state) tie the body in that state:
            # another model, 5.4 mm off in a diagnosis.
            cp_ref, _, g_ref, _ = self._local(np.asarray(mesh.nodes, float)[self.nodes], 0.0)
            self.anchor = cp_ref.copy()
            self.gap0 = g_ref.copy()
            # Within a load step each tied node sees the master's tangent plane
            # at its closest point of the last converged state (point and normal
            # in the master's load-factor-0 frame, so they ride on its motion).
            # On a triangulated wall the nearest facet, and with it the normal,
            # jumps between neighbours as a node moves over an edge: with the
            # plane held during Newton, force and tangent stay smooth, and
            # :meth:`commit` moves the plane along with the node over a curved
            # wall. For a plane master nothing changes.
            self.plane_point = cp.copy()
            self.plane_normal = n0.copy()
        self.slip_total = np.zeros(len(self.nodes))      # accumulated slip (m), frictional
        self.fields = {}
        self.last = None
        self.frozen = None        # (active, slipping) held fixed during Newton iterations

    def _local(self, xs, lam):
        """Closest points on the master, unit normals (n, 3), gaps (m) and an inside mask."""
        return self.contact.master.project(xs, lam)

    def evaluate(self, x, lam, *, tangent=True):
        """Contact forces on the body (n_dof,) and 3x3 tangent blocks dR/dx per slave node."""
        xs = x.reshape(-1, 3)[self.nodes]
        A = self.area
        if self.tied:
            master = self.contact.master
            n = self.plane_normal @ master.rotation_matrix(lam).T
            g = np.einsum("ki,ki->k", xs - master.to_world(self.plane_point, lam), n)
            gn = g - self.gap0                                    # approach since the start
            cp = xs - g[:, None] * n
            if getattr(master, "half_size", None) is not None:
                inside = master.project(xs, lam)[3]               # a finite plate holds what is over it
            else:
                inside = np.ones(len(xs), dtype=bool)
            active = inside
            fn = np.where(active, -(self.cn * A * gn) + self.multiplier, 0.0)     # bilateral
            kn = self.cn * A
        else:
            cp, n, g, inside = self._local(xs, lam)
            # The augmented-Lagrangian multiplier (N) shifts the penetration
            # (Uzawa form), so that a node can still separate after an update.
            d = -g + self.multiplier / (self.cn * A)
            d0 = self.onset
            if d0 > 0:
                # smooth law: t = cn d0 softplus(d / d0); no open/closed switch at all
                t = self.cn * d0 * np.logaddexp(0.0, d / d0)
                kn = self.cn * A * 0.5 * (1.0 + np.tanh(0.5 * d / d0))
                active = inside & (t > 1e-9 * self.cn * d0)
            else:
                t = self.cn * d
                kn = self.cn * A
                # touching (g = 0) counts as closed, so a body resting on a plate
                # is supported from the first iteration
                active = inside & (t >= 0.0)
                if self.frozen is not None:
                    active = self.frozen[0]
            fn = np.where(active, A * t, 0.0)
        kn = np.broadcast_to(kn, A.shape)
        f = fn[:, None] * n
        nn = n[:, :, None] * n[:, None, :]                        # (k, 3, 3)
        PT = np.eye(3)[None] - nn
        blocks = np.zeros((len(self.nodes), 3, 3)) if tangent else None
        if tangent:
            blocks[active] += kn[active, None, None] * nn[active]
        slipping = np.zeros(len(self.nodes), dtype=bool)
        if self.tied or self.frictional:
            # slip: tangential part of the distance to the stick anchor, which
            # rides on the (moving) master
            a_world = self.contact.master.to_world(self.anchor, lam)
            gT = np.einsum("kij,kj->ki", PT, xs - a_world)
            fT = -(self.ct * A)[:, None] * gT
            stick_k = self.ct * A
            if self.frictional:
                lim = self.mu * fn
                mag = np.linalg.norm(fT, axis=1)
                slipping = active & (mag > lim) & (mag > 0)
                if self.frozen is not None:
                    slipping = active & self.frozen[1] & (mag > 0)
                gnorm = np.linalg.norm(gT, axis=1)
                t_hat = np.where(gnorm[:, None] > 0, gT / np.where(gnorm > 0, gnorm, 1.0)[:, None], 0.0)
                fT = np.where(slipping[:, None], -lim[:, None] * t_hat, fT)
                fT[~active] = 0.0
                if tangent:
                    st = active & ~slipping
                    blocks[st] += stick_k[st, None, None] * PT[st]
                    for i in np.flatnonzero(slipping):
                        th = t_hat[i]
                        # f_T = -mu fn t_hat; d(fn)/dx = -kn n, d(t_hat)/dx = (P_T - t t)/|g_T|
                        dth = (PT[i] - np.outer(th, th)) / gnorm[i]
                        blocks[i] += self.mu * (fn[i] * dth - kn[i] * np.outer(th, n[i]))
            else:
                fT[~active] = 0.0
                if tangent:
                    blocks[active] += stick_k[active, None, None] * PT[active]
            f = f + fT
        out = np.zeros_like(x).reshape(-1, 3)
        out[self.nodes] = f
        self.last = dict(gap=g, normal_force=fn, active=active, slipping=slipping, xs=xs.copy(),
                         closest=cp, normal=n, lam=lam)
        return out.ravel(), blocks

    def snapshot(self) -> "ContactState":
        """A copy of the history (anchors, multipliers, tied planes) that later commits do not move.

        Its open/closed and stick/slip sets are frozen at those of the last
        evaluation, so that a residual evaluated from it
        (:meth:`with_contact`) differentiates the law on the converged
        partition.
        """
        s = copy.copy(self)
        for name in ("anchor", "gap0", "multiplier", "slip_total", "plane_point", "plane_normal"):
            if hasattr(self, name):
                setattr(s, name, getattr(self, name).copy())
        if self.last is not None:
            s.frozen = (self.last["active"].copy(), self.last["slipping"].copy())
        return s

    def with_contact(self, contact: "Contact") -> "ContactState":
        """This state's slave nodes and history under another law or master of the same kind.

        A perturbed parameter (a plate's pose, CT, mu) then changes the
        residual at the same positions while the history stays that of the
        converged state.
        """
        if type(contact.law) is not type(self.contact.law) or type(contact.master) is not type(self.contact.master):
            raise InputError(f"contact {contact.name!r}: a {type(contact.law).__name__} law on a "
                             f"{type(contact.master).__name__} cannot take the history of a "
                             f"{type(self.contact.law).__name__} law on a {type(self.contact.master).__name__}")
        s = copy.copy(self)
        law = contact.law
        s.contact = contact
        s.cn = law.cn
        s.ct = getattr(law, "ct", 0.0)
        s.mu = getattr(law, "mu", None)
        s.onset = getattr(law, "onset", 0.0)
        s.last = None
        return s

    @property
    def freezable(self) -> bool:
        """Whether :meth:`freeze` holds anything: the sharp law's open/closed set,
        friction's stick/slip set (the smooth law and tied contact switch nothing)."""
        return self.frictional or (not self.tied and not self.onset > 0)

    def freeze(self):
        """Hold the open/closed and stick/slip sets of the last evaluation fixed.

        Newton on a penalty contact can cycle between two active sets; with
        the sets frozen it converges, and :meth:`status_consistent` then
        checks that the frozen sets are the true ones at the solution.
        """
        if self.last is not None:
            self.frozen = (self.last["active"].copy(), self.last["slipping"].copy())

    def unfreeze(self):
        self.frozen = None

    def status_consistent(self, x, lam):
        """Unfreeze and report whether the true sets at ``x`` equal the frozen ones."""
        if self.frozen is None:
            return True
        held = self.frozen
        self.frozen = None
        self.evaluate(x, lam, tangent=False)
        # the smooth normal law never freezes open/closed: compare stick/slip only
        same_active = self.onset > 0 or np.array_equal(held[0], self.last["active"])
        return same_active and np.array_equal(held[1], self.last["slipping"])

    def penetration(self):
        """Largest penetration (m) at the last evaluation among active nodes
        (for tied contact: the largest approach beyond the starting gap)."""
        if self.last is None:
            return 0.0
        g = (self.last["gap"] - self.gap0)[self.last["active"]]
        return float(max(0.0, -g.min())) if g.size else 0.0

    def augment(self):
        """Augmented-Lagrangian multiplier update from the last evaluation."""
        self.multiplier = np.where(self.last["active"] | self.tied, self.last["normal_force"], 0.0)

    def commit(self):
        """Accept the converged state: record the result fields, then move the
        anchors of slipping and free nodes."""
        last = self.last
        if last is None:
            return
        self.fields = self._fields()
        if self.tied:
            # the tangent plane moves to the node's new closest point (the
            # springs' anchors stay where the node started)
            master, lam = self.contact.master, last["lam"]
            cp, n, _, _ = self._local(last["xs"], lam)
            self.plane_point = master.to_reference(cp, lam)
            self.plane_normal = n @ master.rotation_matrix(lam)
            return
        master, lam = self.contact.master, last["lam"]
        cp_ref = master.to_reference(last["closest"], lam)
        if self.frictional:
            sl = last["slipping"]
            if np.any(sl):
                # new anchor behind the node along the slip, so that the trial
                # force from it equals the slip limit
                a_world = master.to_world(self.anchor[sl], lam)
                n = last["normal"][sl]
                d = last["xs"][sl] - a_world
                d = d - np.sum(d * n, axis=1, keepdims=True) * n
                dn = np.linalg.norm(d, axis=1, keepdims=True)
                back = self.mu * last["normal_force"][sl] / (self.ct * self.area[sl])
                new = last["closest"][sl] - d / np.where(dn > 0, dn, 1.0) * back[:, None]
                new_ref = master.to_reference(new, lam)
                self.slip_total[sl] += np.linalg.norm(new_ref - self.anchor[sl], axis=1)
                self.anchor[sl] = new_ref
        free = ~last["active"]
        self.anchor[free] = cp_ref[free]

    def result_fields(self):
        """Per-node contact state of the last converged step: ``nodes``, ``gap`` (m),
        ``pressure`` (Pa), ``normal_force`` (N, per node), ``slip`` (m: accumulated slip for friction, the
        tangential spring stretch for tied contact, 0 frictionless) and
        ``status`` (0 open, 1 closed/stick, 2 slip)."""
        return self.fields

    def _fields(self):
        last = self.last
        if last is None:
            return {}
        n_sl = len(self.nodes)
        status = np.where(last["active"], np.where(last["slipping"], 2, 1), 0)
        if self.tied:
            a_world = self.contact.master.to_world(self.anchor, last["lam"])
            d = last["xs"] - a_world
            d = d - np.sum(d * last["normal"], axis=1, keepdims=True) * last["normal"]
            slip = np.linalg.norm(d, axis=1)
        elif self.frictional:
            slip = self.slip_total.copy()
        else:
            slip = np.zeros(n_sl)
        return {"nodes": self.nodes, "gap": last["gap"], "pressure": last["normal_force"] / self.area,
                "normal_force": last["normal_force"], "slip": slip, "status": status}
