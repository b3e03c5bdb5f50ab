"""Material laws beyond neo-Hookean: consistent tangents, the equal-stretch
limit, mixing by tissue fraction, the closed forms, and bad parameters."""

import dataclasses

import numpy as np
import pytest

from itkbiomech import Hyperelastic, MaterialError, NeoHookean, Problem
from itkbiomech.mechanics.assembly import Assembler
from itkbiomech.mechanics.homogeneous import nominal_stress
from itkbiomech.mechanics.kernels import eig_sym3
from itkbiomech.mechanics.materials import LAWS, initial_shear_modulus
from itkbiomech.mesh.generators import box_mesh, tetrahedralize

#: One parameter set per law, with terms of both signs where the law allows.
LAW_CASES = [
    ("mooney-rivlin", (600.0, 300.0, 50.0)),
    ("yeoh", (500.0, -40.0, 20.0)),
    ("polynomial", (400.0, 100.0, 30.0, 20.0, 10.0)),
    ("ogden", (300.0, 4.0, -20.0, -3.0, 50.0, 1.5)),
    ("veronda-westmann", (800.0, 0.7)),
    ("humphrey", (400.0, 0.8)),
]


def _assembler(mesh, material, formulation):
    prob = Problem(mesh, material, formulation=formulation)
    c1, kappa, _ = prob.gauss_point_properties()
    return Assembler(mesh, c1, kappa, formulation=formulation, law_terms=prob.gauss_point_laws())


def _finite_difference(asm, x, h=1e-6):
    n = x.size
    K = np.zeros((n, n))
    grad = np.zeros(n)
    for j in range(n):
        xp = x.ravel().copy()
        xp[j] += h
        rp, _, wp, _ = asm.assemble(xp.reshape(-1, 3), tangent=False)
        xm = x.ravel().copy()
        xm[j] -= h
        rm, _, wm, _ = asm.assemble(xm.reshape(-1, 3), tangent=False)
        K[:, j] = (rp - rm) / (2 * h)
        grad[j] = (wp - wm) / (2 * h)
    return K, grad


def test_jacobi_eigensolver_handles_equal_eigenvalues():
    rng = np.random.default_rng(1)
    w = np.empty(3)
    V = np.empty((3, 3))
    for A in (np.eye(3), np.diag([2.0, 2.0, 0.5]), np.full((3, 3), 1.0) + np.eye(3),
              (lambda m: m + m.T)(rng.normal(size=(3, 3)))):
        eig_sym3(A, w, V)
        assert np.allclose(V @ np.diag(w) @ V.T, A, atol=1e-14)
        assert np.allclose(V.T @ V, np.eye(3), atol=1e-14)
        assert np.allclose(np.sort(w), np.linalg.eigvalsh(A), atol=1e-14)


@pytest.mark.parametrize("formulation", ["mean_dilatation", "standard"])
@pytest.mark.parametrize("law,parameters", LAW_CASES)
def test_tangent_and_forces_are_the_derivatives_of_the_energy(law, parameters, formulation):
    """Central differences of the residual and the energy, at a random state,
    a uniaxial state (two equal stretches) and the reference (three)."""
    mesh = box_mesh((2, 1, 1), (1.0, 1.0, 1.0))
    asm = _assembler(mesh, Hyperelastic(law=law, parameters=parameters, kappa_ratio=50.0), formulation)
    X = mesh.nodes
    rng = np.random.default_rng(7)
    for x in (X + 0.15 * rng.normal(size=X.shape), X * np.array([0.6, 0.6 ** -0.5, 0.6 ** -0.5]), X.copy()):
        r, K, W, bad = asm.assemble(x)
        assert bad.size == 0 and np.isfinite(W)
        K = K.toarray()
        K_fd, grad = _finite_difference(asm, x)
        scale = np.abs(K).max()
        assert np.abs(K - K_fd).max() < 1e-8 * scale
        assert np.abs(K - K.T).max() < 1e-12 * scale
        assert np.abs(r - grad).max() < 1e-8 * scale


def test_tangent_on_tetrahedra():
    mesh = tetrahedralize(box_mesh((1, 1, 1), (1.0, 1.0, 1.0)))
    asm = _assembler(mesh, Hyperelastic(law="ogden", parameters=(500.0, 5.0), kappa_ratio=50.0), "standard")
    x = mesh.nodes + 0.1 * np.random.default_rng(3).normal(size=mesh.nodes.shape)
    r, K, _, _ = asm.assemble(x)
    K_fd, grad = _finite_difference(asm, x)
    assert np.abs(K.toarray() - K_fd).max() < 1e-8 * np.abs(K_fd).max()


@pytest.mark.parametrize("formulation", ["mean_dilatation", "standard"])
def test_principal_stretch_kernel_reproduces_the_neo_hookean_kernel(formulation):
    """The neo-Hookean law through the general kernel equals the dedicated one."""
    mesh = box_mesh((2, 2, 1), (1.0, 1.0, 0.5))
    c1 = np.full((mesh.n_elements, 8), 700.0)
    kappa = 80.0 * c1
    poly = np.zeros(c1.shape + (6,))
    poly[..., 0] = c1
    empty = np.zeros(c1.shape + (0,))
    general = Assembler(mesh, c1, kappa, formulation=formulation, law_terms=(poly, empty, empty, empty, empty))
    special = Assembler(mesh, c1, kappa, formulation=formulation)
    x = mesh.nodes + 0.08 * np.random.default_rng(5).normal(size=mesh.nodes.shape)
    r0, K0, W0, _ = special.assemble(x)
    r1, K1, W1, _ = general.assemble(x)
    assert np.abs(r0 - r1).max() < 1e-12 * np.abs(r0).max()
    assert abs(K0 - K1).max() < 1e-12 * abs(K0).max()
    assert W1 == pytest.approx(W0, rel=1e-12)


def test_mixed_gauss_points_sum_the_energies_of_their_tissues():
    """A Gauss point half of each tissue stores the fraction-weighted energy of both."""
    base = box_mesh((1, 1, 1), (1.0, 1.0, 1.0))
    mesh = dataclasses.replace(base, tissue_labels=(1, 2), gauss_fractions=np.full((1, 8, 2), 0.5))
    a = Hyperelastic(law="ogden", parameters=(400.0, 3.0), kappa_ratio=50.0)
    b = Hyperelastic(law="veronda-westmann", parameters=(900.0, 0.5), kappa=a.kappa)
    x = mesh.nodes * np.array([0.7, 1.1, 1.25])
    both = _assembler(mesh, {1: a, 2: b}, "mean_dilatation").assemble(x)[2]
    only = [_assembler(mesh, m, "mean_dilatation").assemble(x)[2] for m in (a, b)]
    assert both == pytest.approx(0.5 * (only[0] + only[1]), rel=1e-12)


@pytest.mark.parametrize("law,parameters", LAW_CASES)
def test_closed_forms_agree_with_the_derivative_of_the_energy(law, parameters):
    """Nominal stress = dW/dl along each homogeneous incompressible path
    (W from the law's formula, differentiated numerically)."""
    p = parameters

    def energy(l1, l2, l3):
        I1 = l1 ** 2 + l2 ** 2 + l3 ** 2
        I2 = (l1 * l2) ** 2 + (l1 * l3) ** 2 + (l2 * l3) ** 2
        A, B = I1 - 3, I2 - 3
        if law == "mooney-rivlin":
            return p[0] * A + p[1] * B + p[2] * A * B
        if law == "yeoh":
            return p[0] * A + p[1] * A ** 2 + p[2] * A ** 3
        if law == "polynomial":
            return p[0] * A + p[1] * B + p[2] * A ** 2 + p[3] * A * B + p[4] * B ** 2
        if law == "ogden":
            return sum(m / a * (l1 ** a + l2 ** a + l3 ** a - 3) for m, a in zip(p[0::2], p[1::2]))
        if law == "veronda-westmann":
            return p[0] * (np.exp(p[1] * A) - 1) - p[0] * p[1] / 2 * B
        return p[0] * (np.exp(p[1] * A) - 1)

    paths = {"uniaxial": lambda l: (l, l ** -0.5, l ** -0.5),
             "equibiaxial": lambda l: (l, l, l ** -2),
             "pure_shear": lambda l: (l, 1.0, 1.0 / l)}
    for mode, path in paths.items():
        for lam in (0.35, 0.8, 1.0, 1.3, 2.2):
            h = 1e-6
            dW = (energy(*path(lam + h)) - energy(*path(lam - h))) / (2 * h)
            if mode == "equibiaxial":
                dW /= 2.0            # two stretched directions share the work
            P = float(nominal_stress(law, p, lam, mode))
            assert P == pytest.approx(dW, rel=1e-6, abs=1e-6 * initial_shear_modulus(law, p))


def test_with_c1_scales_the_stress_like_parameters():
    m = Hyperelastic(law="ogden", parameters=(300.0, 4.0, -20.0, -3.0), kappa_ratio=100.0)
    assert m.c1 == pytest.approx(0.25 * (300 * 4 + 20 * 3))
    s = m.with_c1(2.0 * m.c1)
    assert s.parameters == (600.0, 4.0, -40.0, -3.0)
    assert s.kappa == pytest.approx(2.0 * m.kappa)
    lam = np.linspace(0.4, 1.6, 7)
    assert np.allclose(nominal_stress("ogden", s.parameters, lam), 2 * nominal_stress("ogden", m.parameters, lam))
    assert isinstance(Hyperelastic(law="neo-hookean", parameters=(5.0,)), NeoHookean)


@pytest.mark.parametrize("law,parameters,match", [
    ("hookean", (1.0,), "not known"),
    ("ogden", (1.0,), "takes 2 or 4 or 6 parameters"),
    ("ogden", (-300.0, 4.0), "mu1 \\* alpha1 must be > 0"),
    ("ogden", (300.0, 0.0), "mu1 \\* alpha1 must be > 0"),
    ("mooney-rivlin", (-500.0, 200.0), "non-positive initial shear modulus"),
    ("yeoh", (float("nan"),), "finite"),
    ("veronda-westmann", (100.0, -1.0), "exponent c2 must be > 0"),
    ("humphrey", ("a", 1.0), "must be numbers"),
])
def test_non_physical_parameters_are_refused(law, parameters, match):
    with pytest.raises(MaterialError, match=match):
        Hyperelastic(law=law, parameters=parameters)


def test_c1_is_derived_not_given():
    with pytest.raises(MaterialError, match="derived"):
        Hyperelastic(c1=5.0, law="yeoh", parameters=(1.0,))
    assert set(LAWS) >= {"neo-hookean", "mooney-rivlin", "yeoh", "ogden", "veronda-westmann"}
