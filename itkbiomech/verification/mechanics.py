"""Mechanics verification: homogeneous, analytic and published benchmark cases.

Each function solves one problem from scratch and returns a
:class:`~itkbiomech.verification.CaseResult` against a closed-form or
published reference. Stress ratios are dimensionless (stress / C1),
displacements are reported in mm.
"""

from __future__ import annotations

import numpy as np
from scipy import integrate, optimize

from ..mechanics import Gravity, Hyperelastic, NeoHookean, Problem, SurfaceTraction, fixed, prescribed, solve
from ..mechanics.homogeneous import nominal_stress
from ..mesh.generators import box_mesh, quad_slab_mesh, sphere_octant_shell_mesh, tetrahedralize
from .common import CaseResult, run_cases, timed

#: kappa / C1 used where the reference is the *incompressible* closed form,
#: so that the comparison measures the discretisation, not the penalty.
INCOMPRESSIBLE_RATIO = 1.0e5


def _cube_with_symmetry(n=2, size=1.0):
    mesh = box_mesh((n, n, n), (size, size, size))
    sym = [fixed("xmin", "x"), fixed("ymin", "y"), fixed("zmin", "z")]
    return mesh, sym


@timed
def uniaxial_stretch(stretch: float = 2.0, *, n: int = 2, c1: float = 1.0e3,
                     kappa_ratio: float = INCOMPRESSIBLE_RATIO, formulation="mean_dilatation") -> CaseResult:
    """Uniaxial tension of a unit cube to stretch ``l`` (traction-free sides).

    Incompressible neo-Hookean: nominal stress P / C1 = 2 (l - l^-2)
    (3.5 at l = 2). P is the total reaction on the loaded face over its
    reference area.
    """
    mesh, sym = _cube_with_symmetry(n)
    mat = NeoHookean(c1=c1, kappa_ratio=kappa_ratio)
    prob = Problem(mesh, mat, sym + [prescribed("zmax", stretch - 1.0, "z")], formulation=formulation)
    sol = solve(prob, n_steps=4)
    P = sol.reaction_forces[mesh.node_set("zmax"), 2].sum() / 1.0
    ref = 2.0 * (stretch - stretch ** -2)
    return CaseResult.compare(f"uniaxial_stretch_{stretch:g}", ref, P / c1, tolerance=1e-3,
                              dofs=3 * mesh.n_nodes, description=uniaxial_stretch.__doc__.split("\n")[0])


@timed
def equibiaxial_stretch(stretch: float = 1.5, *, n: int = 2, c1: float = 1.0e3,
                        kappa_ratio: float = INCOMPRESSIBLE_RATIO) -> CaseResult:
    """Equibiaxial tension (x and y) of a unit cube, free in z.

    Incompressible neo-Hookean: P / C1 = 2 (l - l^-5) = 2.736626 at l = 1.5.
    """
    mesh, sym = _cube_with_symmetry(n)
    mat = NeoHookean(c1=c1, kappa_ratio=kappa_ratio)
    d = stretch - 1.0
    prob = Problem(mesh, mat, sym + [prescribed("xmax", d, "x"), prescribed("ymax", d, "y")])
    sol = solve(prob, n_steps=4)
    P = sol.reaction_forces[mesh.node_set("xmax"), 0].sum() / 1.0
    ref = 2.0 * (stretch - stretch ** -5)
    return CaseResult.compare(f"equibiaxial_{stretch:g}", ref, P / c1, tolerance=1e-3,
                              dofs=3 * mesh.n_nodes, description=equibiaxial_stretch.__doc__.split("\n")[0])


@timed
def simple_shear(gamma: float = 0.5, *, n: int = 2, c1: float = 1.0e3,
                 kappa_ratio: float = 1.0e3) -> CaseResult:
    """Homogeneous simple shear x += gamma y of a unit cube (all faces prescribed).

    Neo-Hookean: Cauchy shear stress s12 = 2 C1 gamma exactly (det F = 1, so
    the bulk term plays no part). s12 is the shear reaction on the top face
    over its current area (which simple shear leaves unchanged).
    """
    mesh = box_mesh((n, n, n), (1.0, 1.0, 1.0))
    bnd = mesh.boundary_nodes()
    X = mesh.nodes[bnd]
    u = np.column_stack([gamma * X[:, 1], np.zeros(len(bnd)), np.zeros(len(bnd))])
    prob = Problem(mesh, NeoHookean(c1=c1, kappa_ratio=kappa_ratio), [prescribed(bnd, u, "xyz")])
    sol = solve(prob, n_steps=2)
    s12 = sol.reaction_forces[mesh.node_set("ymax"), 0].sum() / 1.0
    return CaseResult.compare(f"simple_shear_{gamma:g}", 2.0 * gamma, s12 / c1, tolerance=1e-8,
                              dofs=3 * mesh.n_nodes, description=simple_shear.__doc__.split("\n")[0])


COOK_CORNERS_MM = np.array([[0.0, 0.0], [48.0, 44.0], [48.0, 60.0], [0.0, 44.0]])
COOK_REFERENCE_MM = 6.9


def cook_membrane_tip(n: int = 32, *, formulation: str = "mean_dilatation", n_steps: int = 4,
                      cell: str = "hexahedron"):
    """Tip (48, 60) vertical displacement (mm) of the nearly incompressible Cook's membrane.

    ``cell="tetra"`` splits each of the n x n hexahedra into six linear
    tetrahedra (one layer, plane strain as for the hexahedra).
    """
    mm = 1e-3
    thickness = 1.0 * mm
    mesh = quad_slab_mesh(COOK_CORNERS_MM * mm, (n, n), thickness)
    if cell == "tetra":
        mesh = tetrahedralize(mesh)
    elif cell != "hexahedron":
        raise ValueError(f"cell must be 'hexahedron' or 'tetra', got {cell!r}")
    x = mesh.nodes
    left = np.flatnonzero(np.abs(x[:, 0]) < 1e-9)
    right_faces = mesh.select_faces(lambda c: np.abs(c[:, 0] - 48 * mm) < 1e-9)
    # G = 80.1938 MPa, nu = 0.499; shear load: 100 N per mm of thickness over the 16 mm edge.
    mat = NeoHookean.from_shear_poisson(80.1938e6, 0.499)
    traction = 100.0 / (16 * mm * 1.0 * mm)           # N / (edge length x 1 mm) = Pa
    prob = Problem(mesh, mat,
                   [fixed(np.arange(mesh.n_nodes), "z"), fixed(left, "xy")],
                   [SurfaceTraction(right_faces, (0.0, traction, 0.0))],
                   formulation=formulation)
    sol = solve(prob, n_steps=n_steps)
    tip = np.flatnonzero(np.linalg.norm(x[:, :2] - np.array([48, 60]) * mm, axis=1) < 1e-9)
    return float(sol.displacement[tip, 1].mean() / mm), 3 * mesh.n_nodes


@timed
def cook_membrane(n: int = 32) -> CaseResult:
    """Cook's membrane, plane strain, G = 80.1938 MPa, nu = 0.499, 100 N/mm shear.

    Tip vertical displacement converges to about 6.9 mm (F-bar Q4 30 x 30:
    6.891 mm); a locking element gives about 4.7 mm. Tolerance 2 %.
    """
    tip, dofs = cook_membrane_tip(n)
    return CaseResult.compare("cook_membrane", COOK_REFERENCE_MM, tip, tolerance=0.02, dofs=dofs,
                              unit="mm", description=cook_membrane.__doc__.split("\n")[0])


@timed
def cook_membrane_tet4_anp(n: int = 48) -> CaseResult:
    """Cook's membrane on linear tetrahedra with average nodal pressure (ANP).

    Same problem and reference (6.9 mm) as :func:`cook_membrane`, on n x n
    hexahedra split into six tetrahedra each. Measured: 4.98 / 6.21 / 6.67 /
    6.79 / 6.83 mm at n = 8 / 16 / 32 / 48 / 64, against 2.28 / 2.59 / 3.37 /
    4.12 / 4.73 mm for the standard (locking) tetrahedron. Tolerance 2 %.
    """
    tip, dofs = cook_membrane_tip(n, formulation="average_nodal_pressure", cell="tetra")
    return CaseResult.compare("cook_membrane_tet4_anp", COOK_REFERENCE_MM, tip, tolerance=0.02, dofs=dofs,
                              unit="mm", description=cook_membrane_tet4_anp.__doc__.split("\n")[0])


def thick_sphere_pressure_ratio(inner_stretch=1.5, ratio=0.5):
    """Closed-form p / C1 of an incompressible neo-Hookean thick sphere."""
    la = inner_stretch
    lb = (1.0 + (la ** 3 - 1.0) * ratio ** 3) ** (1.0 / 3.0)
    return 2.0 * ((2.0 / lb + 1.0 / (2.0 * lb ** 4)) - (2.0 / la + 1.0 / (2.0 * la ** 4)))


@timed
def thick_sphere(inner_stretch: float = 1.5, *, n_tangential: int = 10, n_radial: int = 8,
                 c1: float = 1.0e3, kappa_ratio: float = INCOMPRESSIBLE_RATIO) -> CaseResult:
    """Inflation of a thick sphere, A/B = 0.5, to inner stretch 1.5.

    p / C1 = 2[(2/lb + 1/(2 lb^4)) - (2/la + 1/(2 la^4))] = 1.510866,
    lb^3 = 1 + (la^3 - 1)(A/B)^3. One octant with symmetry planes; the inner
    surface is moved radially and p is the radial reaction over the current
    inner area.
    """
    A, B = 0.05, 0.1
    mesh = sphere_octant_shell_mesh(A, B, n_tangential, n_radial, grading=1.15)
    inner = mesh.node_set("inner")
    u = (inner_stretch - 1.0) * mesh.nodes[inner]
    prob = Problem(mesh, NeoHookean(c1=c1, kappa_ratio=kappa_ratio),
                   [fixed("x0", "x"), fixed("y0", "y"), fixed("z0", "z"), prescribed(inner, u, "xyz")])
    sol = solve(prob, n_steps=6)
    Xi = mesh.nodes[inner]
    nrm = Xi / np.linalg.norm(Xi, axis=1, keepdims=True)
    # reactions on the inner surface balance the pressure (sign: reaction = internal force)
    f_radial = np.sum(sol.reaction_forces[inner] * nrm)
    a = inner_stretch * A
    p = f_radial / (4.0 * np.pi * a ** 2 / 8.0)
    ref = thick_sphere_pressure_ratio(inner_stretch, A / B)
    return CaseResult.compare(f"thick_sphere_{inner_stretch:g}", ref, p / c1, tolerance=0.01,
                              dofs=3 * mesh.n_nodes, description=thick_sphere.__doc__.split("\n")[0])


def hanging_bar_elongation_exact(length=0.1, c1=1.0e3, density=1000.0, g=9.81):
    """Elongation (m) of an incompressible neo-Hookean bar under its own weight (1-D exact).

    The nominal stress at distance s from the support is the weight below
    over the reference area: rho g (L - s) = 2 C1 (l - l^-2).
    """
    def stretch(s):
        t = density * g * (length - s) / (2.0 * c1)
        return optimize.brentq(lambda l: l - l ** -2 - t, 1.0, 10.0) if t > 0 else 1.0
    val, _ = integrate.quad(lambda s: stretch(s) - 1.0, 0.0, length, epsabs=1e-14, epsrel=1e-12)
    return val


@timed
def hanging_bar(*, n_width: int = 2, n_length: int = 40, width: float = 0.01) -> CaseResult:
    """A slender bar (L = 0.1 m, 10 mm square) hanging under its own weight.

    rho = 1000 kg/m^3, C1 = 1 kPa, g = 9.81 m/s^2; the top face is held along
    the bar only (free to contract sideways). Exact 1-D elongation from
    rho g (L - Z) = 2 C1 (l - l^-2): 9.137 mm. A quarter of the bar is
    modelled with two symmetry planes through its axis.
    """
    L = 0.1
    half = width / 2
    mesh = box_mesh((n_width, n_width, n_length), (half, half, L), origin=(0.0, 0.0, -L))
    prob = Problem(mesh, NeoHookean(c1=1.0e3, density=1000.0),
                   [fixed("zmax", "z"), fixed("xmin", "x"), fixed("ymin", "y")],
                   [Gravity((0.0, 0.0, -9.81))])
    sol = solve(prob, n_steps=4)
    elong = -sol.displacement[mesh.node_set("zmin"), 2].mean()
    ref = hanging_bar_elongation_exact()
    return CaseResult.compare("hanging_bar", ref / 1e-3, elong / 1e-3, tolerance=0.01,
                              dofs=3 * mesh.n_nodes, unit="mm", description=hanging_bar.__doc__.split("\n")[0])


PATCH_F = np.array([[1.25, 0.10, 0.05], [0.02, 0.90, 0.12], [0.06, -0.04, 1.10]])


def distorted_cube(n=3, amplitude=0.25, seed=0):
    """A unit-cube hex mesh whose interior nodes are moved at random (seeded)."""
    mesh = box_mesh((n, n, n), (1.0, 1.0, 1.0))
    rng = np.random.default_rng(seed)
    x = mesh.nodes.copy()
    interior = np.setdiff1d(np.arange(mesh.n_nodes), mesh.boundary_nodes())
    x[interior] += amplitude / n * rng.uniform(-1, 1, (len(interior), 3))
    mesh = mesh.with_nodes(x)
    mesh.check_elements(what="distorted patch mesh")
    return mesh, interior


@timed
def patch_test(*, n: int = 3, formulation: str = "mean_dilatation", cell: str = "hexahedron",
               name: str = "patch_test") -> CaseResult:
    """Distorted-mesh patch test: boundary nodes follow x = F0 X (det F0 != 1).

    Every interior node must land on F0 X to round-off; the reported value is
    the largest interior position error over the largest displacement.
    ``cell="tetra"`` splits the distorted hexahedra into six tetrahedra each.
    """
    mesh, interior = distorted_cube(n)
    if cell == "tetra":
        mesh = tetrahedralize(mesh)
    bnd = mesh.boundary_nodes()
    X = mesh.nodes
    u = X[bnd] @ PATCH_F.T - X[bnd]
    prob = Problem(mesh, NeoHookean(c1=1.0e3, kappa_ratio=50.0), [prescribed(bnd, u, "xyz")],
                   formulation=formulation)
    sol = solve(prob, n_steps=3)
    exact = X @ PATCH_F.T
    err = np.abs(sol.positions[interior] - exact[interior]).max() / np.abs(exact - X).max()
    return CaseResult.compare(name, 0.0, err, tolerance=1e-10, dofs=3 * mesh.n_nodes,
                              description=patch_test.__doc__.split("\n")[0])


#: Parameters (Pa; exponents dimensionless) of the law cases: terms of both
#: signs where the law allows them, stiffening about as much as silicone.
LAW_PARAMETERS = {
    "mooney-rivlin": (400.0, 150.0, 30.0),
    "yeoh": (500.0, -40.0, 20.0),
    "polynomial": (400.0, 100.0, 30.0, 20.0, 10.0),
    "ogden": (300.0, 4.0, -20.0, -3.0, 50.0, 1.5),
    "veronda-westmann": (800.0, 0.7),
    "humphrey": (400.0, 0.8),
}

#: The stretch of each homogeneous law case: uniaxial compression to 40 %
#: of the height (the silicone tests reach 33 %), equibiaxial and pure-shear tension.
LAW_STRETCHES = {"uniaxial": 0.4, "equibiaxial": 1.3, "pure_shear": 1.5}


@timed
def homogeneous_law(law: str, mode: str, stretch: float | None = None, *, parameters=None, n: int = 2,
                    kappa_ratio: float = INCOMPRESSIBLE_RATIO) -> CaseResult:
    """Homogeneous stretch of a unit cube with a law of ``materials.LAWS``, against its closed form.

    ``uniaxial``: stretch l in z, traction-free sides; ``equibiaxial``: l in
    x and y, free in z; ``pure_shear``: l in x, y held, free in z. The
    nominal stress P (reaction on the loaded face over its reference area)
    divided by the initial shear modulus mu0 is compared with the
    incompressible closed form of :mod:`itkbiomech.mechanics.homogeneous`.
    """
    parameters = LAW_PARAMETERS[law] if parameters is None else tuple(parameters)
    stretch = LAW_STRETCHES[mode] if stretch is None else float(stretch)
    mesh, sym = _cube_with_symmetry(n)
    mat = Hyperelastic(law=law, parameters=parameters, kappa_ratio=kappa_ratio)
    d = stretch - 1.0
    if mode == "uniaxial":
        bcs, face, axis = [prescribed("zmax", d, "z")], "zmax", 2
    elif mode == "equibiaxial":
        bcs, face, axis = [prescribed("xmax", d, "x"), prescribed("ymax", d, "y")], "xmax", 0
    elif mode == "pure_shear":
        bcs, face, axis = [prescribed("xmax", d, "x"), fixed("ymax", "y")], "xmax", 0
    else:
        raise ValueError(f"mode must be one of {tuple(LAW_STRETCHES)}, got {mode!r}")
    sol = solve(Problem(mesh, mat, sym + bcs), n_steps=6)
    P = sol.reaction_forces[mesh.node_set(face), axis].sum() / 1.0
    mu0 = mat.mu
    ref = float(nominal_stress(law, parameters, stretch, mode)) / mu0
    name = f"{mode}_{law.replace('-', '_')}"
    return CaseResult.compare(name, ref, P / mu0, tolerance=1e-3, dofs=3 * mesh.n_nodes,
                              description=f"{mode.replace('_', ' ')} {law} to l = {stretch:g}, P / mu0")


CASES = {
    "uniaxial_stretch_2": lambda: uniaxial_stretch(2.0),
    "equibiaxial_1.5": lambda: equibiaxial_stretch(1.5),
    "simple_shear_0.5": lambda: simple_shear(0.5),
    "cook_membrane": lambda: cook_membrane(32),
    "cook_membrane_tet4_anp": lambda: cook_membrane_tet4_anp(48),
    "thick_sphere_1.5": lambda: thick_sphere(1.5),
    "hanging_bar": lambda: hanging_bar(),
    "patch_test": lambda: patch_test(),
    "patch_test_tet4_anp": lambda: patch_test(formulation="average_nodal_pressure", cell="tetra",
                                              name="patch_test_tet4_anp"),
}
CASES.update({f"{mode}_{law.replace('-', '_')}": (lambda law=law, mode=mode: homogeneous_law(law, mode))
              for law in LAW_PARAMETERS for mode in LAW_STRETCHES})


def run_mechanics_verification(names=None, progress=None):
    """Run the mechanics verification cases (all by default) and return CaseResults."""
    return run_cases(CASES, names, suite="mechanics", progress=progress)
