"""Finite-element model of a cylindrical specimen compressed between two plates.

The specimen is a cylinder of diameter D and height H between two rigid
plates, one fixed and one moving by ``travel``. The problem is symmetric about
the two vertical planes through the axis and about the mid-height plane (for
the same friction at both plates), so one eighth is solved: a quarter
cylinder of height H/2 on the mid-plane (held in z), held in x on x = 0 and
in y on y = 0, pressed by one plate moving ``travel / 2``; the plate force
is four times that of the quarter. The plate face is in penalty contact with
the plate (augmented-Lagrangian updates to a gap tolerance), frictionless or
with Coulomb friction ``mu`` (penalty stick); ``mu >= BONDED_MU`` holds the
face to the plate (bonded). With friction the bulging side can roll onto
the plate (frictionless there: with friction the rim elements fold), as
silicone does at large strain.

SI units inside (m, N, Pa); the public functions take and give mm and N,
the units of the test files.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError, SolverError
from ..mechanics import (
    Contact,
    Frictional,
    Frictionless,
    Hyperelastic,
    NeoHookean,
    NewtonSettings,
    Problem,
    RigidPlate,
    fixed,
    prescribed,
    solve,
)
from ..mesh.generators import cylinder_mesh

log = logging.getLogger(__name__)

#: A friction coefficient from which the plate faces are bonded (held to the plates).
BONDED_MU = 10.0

#: Penetration of a pressure 2 C1 under the contact penalty, as a fraction of an element height
#: (before the augmented-Lagrangian updates take it to the gap tolerance).
PENALTY_DEPTH = 1.0e-2

#: Stick penalty / normal penalty of Coulomb friction.
STICK_RATIO = 0.1

#: Width of the smooth contact onset, as a fraction of an element height.
ONSET = 1.0e-2


@dataclass(frozen=True)
class Cylinder:
    """A cylindrical specimen, dimensions in mm."""

    diameter_mm: float
    height_mm: float

    def __post_init__(self):
        for name in ("diameter_mm", "height_mm"):
            v = float(getattr(self, name))
            if not np.isfinite(v) or v <= 0:
                raise InputError(f"Cylinder.{name} must be a positive length in mm, got {getattr(self, name)!r}")
            object.__setattr__(self, name, v)

    @property
    def area_mm2(self) -> float:
        return 0.25 * np.pi * self.diameter_mm ** 2


@dataclass(frozen=True)
class FESettings:
    """Mesh and solver settings of the specimen model.

    Parameters
    ----------
    n_radial : int
        Elements from the axis to the rim.
    n_height : int
        Element layers over the half height.
    kappa_ratio : float
        Bulk modulus / C1 (1e3: Poisson's ratio 0.4997 at small strain).
    steps : int
        Load increments to the largest compression (the force curve's samples;
        the step control may cut back, never grows beyond it).
    gap_tolerance : float
        Largest plate penetration, as a fraction of the travel.
    """

    n_radial: int = 8
    n_height: int = 5
    kappa_ratio: float = 1.0e3
    steps: int = 24
    gap_tolerance: float = 1.0e-3


@dataclass
class FECurve:
    """The force-compression curve of one FE compression.

    Attributes
    ----------
    compression_mm, force_n : ndarray
        Plate travel (mm) and plate force (N) at every converged load step,
        starting with (0, 0).
    positions_mm : ndarray (n_nodes, 3)
        The eighth model's deformed nodes at the last step, mm.
    mesh : Mesh
        The eighth model's reference mesh (m).
    wall_s, newton_iterations, dofs : the cost.
    converged : bool
        False when the solve stopped before the last compression (the
        curve then ends where it stopped).
    """

    compression_mm: np.ndarray
    force_n: np.ndarray
    positions_mm: np.ndarray
    mesh: object
    wall_s: float
    newton_iterations: int
    dofs: int
    converged: bool = True
    details: dict = field(default_factory=dict)

    def force_at(self, compression_mm) -> np.ndarray:
        """Force (N) interpolated at ``compression_mm`` (within the solved range)."""
        c = np.asarray(compression_mm, dtype=float)
        if np.any(c > self.compression_mm[-1] * (1 + 1e-9)):
            raise InputError(f"compression {c.max():.4g} mm is beyond the solved range "
                             f"({self.compression_mm[-1]:.4g} mm)")
        return np.interp(c, self.compression_mm, self.force_n)


def _with_kappa_ratio(material, ratio: float):
    """The material with bulk modulus ``ratio * c1`` (the model's compressibility, not the caller's)."""
    if isinstance(material, Hyperelastic):
        return Hyperelastic(law=material.law, parameters=material.parameters, kappa=ratio * material.c1,
                            density=material.density)
    if type(material) is NeoHookean:
        return NeoHookean(c1=material.c1, kappa=ratio * material.c1, density=material.density)
    raise InputError(f"the specimen model takes NeoHookean or Hyperelastic materials, got {type(material).__name__}")


def compress(specimen: Cylinder, material: Hyperelastic, travel_mm: float, *, mu: float = 0.0,
             settings: FESettings | None = None) -> FECurve:
    """Compress ``specimen`` by ``travel_mm`` between plates with friction ``mu``.

    Parameters
    ----------
    specimen : Cylinder
    material : NeoHookean or Hyperelastic
        Pa; its ``kappa`` is replaced by ``settings.kappa_ratio * c1``.
    travel_mm : float
        Total plate travel (both halves), mm; less than the height.
    mu : float
        Coulomb friction coefficient of both plates (0: frictionless).
    settings : FESettings

    Returns
    -------
    FECurve
    """
    st = settings or FESettings()
    travel_mm = float(travel_mm)
    if not 0.0 < travel_mm < specimen.height_mm:
        raise InputError(f"travel_mm must lie in (0, height = {specimen.height_mm:g} mm), got {travel_mm!r}")
    mu = float(mu)
    if not (np.isfinite(mu) and mu >= 0):
        raise InputError(f"friction coefficient mu must be finite and >= 0, got {mu!r}")
    R = 0.5e-3 * specimen.diameter_mm
    h = 0.5e-3 * specimen.height_mm
    d = 0.5e-3 * travel_mm
    mesh = cylinder_mesh(R, h, st.n_radial, st.n_height, sector="quarter")
    mat = _with_kappa_ratio(material, st.kappa_ratio)
    # penalty: a pressure of mu0 penetrates 1e-4 of the element height before augmentation
    h_el = h / st.n_height
    cn = 2.0 * mat.mu / (PENALTY_DEPTH * h_el)
    onset = ONSET * h_el
    plate = RigidPlate((0.0, 0.0, h), (0.0, 0.0, -1.0), translation=(0.0, 0.0, -d))
    held = [fixed("bottom", "z"), fixed("x0", "x"), fixed("y0", "y")]
    if mu >= BONDED_MU:
        # bonded: the plate face is held to the plate; the side can still roll onto it
        top = mesh.node_set("top")
        held += [fixed(top, "xy"), prescribed(top, -d, "z")]
        contact = None
    else:
        # the face starts on the plate: a smooth onset would press it with cn onset log 2 at zero gap
        law = Frictional(cn=cn, ct=STICK_RATIO * cn, mu=mu) if mu > 0 else Frictionless(cn=cn)
        contact = Contact(plate, law, slave=mesh.surface("top"), name="plate",
                          augmented_tolerance=st.gap_tolerance * d)
    # the bulge rolls onto the plate without friction (it folds at the rim otherwise)
    rolled = Contact(plate, Frictionless(cn=cn, onset=onset), slave=mesh.surface("side"), name="rolled",
                     augmented_tolerance=st.gap_tolerance * d)
    if mu == 0.0:
        rolled = None          # frictionless: the side stays straight, nothing rolls onto the plate
    prob = Problem(mesh, mat, held, contacts=[c for c in (contact, rolled) if c is not None])
    comp, force = [0.0], [0.0]

    def record(sol):
        comp.append(2e3 * d * sol.load_factor)
        force.append(4.0 * float(sol.reaction_forces[mesh.node_set("bottom"), 2].sum()))

    t0 = time.perf_counter()
    settings_n = NewtonSettings(max_iterations=30, max_increment=1.0 / st.steps, check_stability=False,
                                extrapolate=True)
    converged = True
    try:
        sol = solve(prob, n_steps=st.steps, settings=settings_n, on_step=record)
    except SolverError as err:
        if err.last_converged is None:
            raise
        sol = err.last_converged
        converged = False
        log.warning("specimen compression stopped at %.3g of %.3g mm: %s", 2e3 * d * sol.load_factor,
                    travel_mm, err)
    wall = time.perf_counter() - t0
    c = np.array(comp)
    keep = np.concatenate([[True], np.diff(c) > 0])          # the last step is recorded twice
    return FECurve(c[keep], np.array(force)[keep], sol.positions * 1e3, mesh, wall,
                   int(sum(sol.newton_iterations)), 3 * mesh.n_nodes, converged)
