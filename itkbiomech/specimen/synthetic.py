"""Synthetic compression tests with a known truth, for testing the diagnosis.

The truth is an FE compression of the *whole* cylinder (not the eighth the
model solves) with the plates as boundary conditions instead of penalty
contact: the bottom face held in z, the top face pressed down, both faces
free to slide (frictionless) or held in x and y (bonded); the nodes on the
axis are held in x and y and one rim node of the base tangentially, which
the axial symmetry makes exact. A set-up error of the model's eighth
(symmetry planes, the plate, the force sum) therefore does not cancel out.
Noise mimics the measured curves: each series (casting) has its own
stiffness factor, each test a smaller one, and every sample white noise.
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..mechanics import Contact, Frictionless, NewtonSettings, Problem, RigidPlate, fixed, prescribed, solve
from ..mesh.generators import cylinder_mesh
from .data import CompressionTest
from .model import Cylinder


def truth_curve(specimen: Cylinder, material, max_strain: float, *, bonded: bool = False, n_radial: int = 6,
                n_height: int = 6, steps: int = 20):
    """Force (N) against compression (mm) of the whole cylinder, plates as boundary conditions."""
    R = 0.5e-3 * specimen.diameter_mm
    H = 1e-3 * specimen.height_mm
    d = max_strain * H
    mesh = cylinder_mesh(R, H, n_radial, n_height, sector="full")
    X = mesh.nodes
    axis = np.flatnonzero(np.hypot(X[:, 0], X[:, 1]) < 1e-9 * R)
    rim = mesh.node_set("bottom")[np.argmax(X[mesh.node_set("bottom"), 0])]        # on the +x axis
    held = [fixed("bottom", "xyz" if bonded else "z"), fixed(axis, "xy"), fixed([rim], "y"),
            prescribed("top", -d, "z")]
    if bonded:
        held.append(fixed("top", "xy"))
    # the bulge rolls onto both plates: frictionless contact of the side
    cn = 2.0 * material.mu / (1e-2 * H / n_height)
    plates = [Contact(RigidPlate((0.0, 0.0, H), (0.0, 0.0, -1.0), translation=(0.0, 0.0, -d)), Frictionless(cn),
                      slave=mesh.surface("side"), name="top", augmented_tolerance=1e-3 * d),
              Contact(RigidPlate((0.0, 0.0, 0.0), (0.0, 0.0, 1.0)), Frictionless(cn), slave=mesh.surface("side"),
                      name="bottom", augmented_tolerance=1e-3 * d)]
    comp, force = [0.0], [0.0]

    def record(sol):
        comp.append(1e3 * d * sol.load_factor)
        fz = sol.reaction_forces[mesh.node_set("bottom"), 2].sum()
        if sol.contact_forces is not None:       # what the bulge rolled onto the base carries
            side = np.unique(mesh.surface("side"))
            low = side[sol.positions[side, 2] < 0.5 * (H - d * sol.load_factor)]
            fz += sol.contact_forces[low, 2].sum()
        force.append(float(fz))

    solve(Problem(mesh, material, held, contacts=plates if bonded else ()), n_steps=steps,
          settings=NewtonSettings(max_increment=1.0 / steps, check_stability=False), on_step=record)
    c = np.array(comp)
    keep = np.concatenate([[True], np.diff(c) > 0])
    return c[keep], np.array(force)[keep]


def synthetic_tests(specimen: Cylinder, material, max_strain: float, *, bonded: bool = False,
                    series=("A", "B"), n_tests: int = 3, casting_spread: float = 0.04, test_spread: float = 0.01,
                    noise_kpa: float = 0.02, samples: int = 200, seed: int = 0, **fe) -> dict:
    """Noisy compression tests of a known material, ``{series: [CompressionTest, ...]}``.

    Parameters
    ----------
    casting_spread : float
        Relative stiffness difference between consecutive series (the
        database's castings differ by 1-20 %, median 4 %).
    test_spread : float
        Standard deviation of each test's relative stiffness within a series.
    noise_kpa : float
        White noise of each stress sample, kPa.
    """
    if not 0 < max_strain < 1:
        raise InputError(f"max_strain must lie in (0, 1), got {max_strain!r}")
    rng = np.random.default_rng(seed)
    c, f = truth_curve(specimen, material, max_strain, bonded=bonded, **fe)
    grid = np.linspace(0.0, c[-1], samples)
    force = np.interp(grid, c, f)
    out = {}
    for k, s in enumerate(series):
        casting = 1.0 + casting_spread * (k - 0.5 * (len(series) - 1))
        tests = []
        for i in range(n_tests):
            scale = casting * (1.0 + test_spread * rng.standard_normal())
            noisy = scale * force + noise_kpa * specimen.area_mm2 * 1e-3 * rng.standard_normal(samples)
            noisy[0] = 0.0
            tests.append(CompressionTest(f"synthetic_{s}{i + 1}", s, specimen, grid.copy(), noisy,
                                         "synthetic"))
        out[s] = tests
    return out
