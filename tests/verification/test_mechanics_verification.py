"""The mechanics verification cases, each against its closed-form or published value.

Tolerances are tight enough that a locking element, a wrong tangent or a
wrong stress fails (a locking hexahedron gives Cook's tip 3.5 mm at 16 x 16,
50 % off).
"""

import pytest
from scipy import optimize

from itkbiomech.verification import mechanics as vm


def test_uniaxial_stretch_matches_incompressible_closed_form():
    r = vm.uniaxial_stretch(2.0)
    assert r.reference == pytest.approx(3.5)
    assert r.rel_error < 1e-4, r


def test_uniaxial_stretch_matches_compressible_exact_solution():
    """With kappa/C1 = 100 the exact homogeneous solution is known: lateral stress
    s_xx = 2 C1 J^-5/3 (lx^2 - I1/3) + kappa (J - 1) = 0 gives lx for l = 2;
    P = s_zz J / l. The FE result must equal it to solver precision."""
    c1, kappa, l = 1.0e3, 1.0e5, 2.0

    def lateral(lx):
        J = l * lx * lx
        I1 = l * l + 2 * lx * lx
        return 2 * c1 * J ** (-5 / 3) * (lx * lx - I1 / 3) + kappa * (J - 1)

    lx = optimize.brentq(lateral, 0.3, 1.0, xtol=1e-15)
    J = l * lx * lx
    I1 = l * l + 2 * lx * lx
    szz = 2 * c1 * J ** (-5 / 3) * (l * l - I1 / 3) + kappa * (J - 1)
    P_exact = szz * lx * lx          # nominal: force / reference area = s_zz * lx^2
    r = vm.uniaxial_stretch(2.0, kappa_ratio=kappa / c1)
    assert r.computed * c1 == pytest.approx(P_exact, rel=1e-8)
    # and it is measurably off the incompressible value, so the check can fail
    assert abs(P_exact / c1 - 3.5) > 1e-3


def test_equibiaxial():
    r = vm.equibiaxial_stretch(1.5)
    assert r.reference == pytest.approx(2.736626, abs=1e-6)
    assert r.rel_error < 1e-4


def test_simple_shear_exact():
    r = vm.simple_shear(0.5)
    assert r.computed == pytest.approx(1.0, abs=1e-9)


def test_patch_test_distorted_hexahedra():
    r = vm.patch_test()
    assert r.computed < 1e-10


def test_hanging_bar_reference_and_solution():
    ref_mm = vm.hanging_bar_elongation_exact() * 1e3
    assert ref_mm == pytest.approx(9.137, abs=1e-3)      # the quoted value
    r = vm.hanging_bar()
    assert r.rel_error < 0.005, r


def test_thick_sphere_closed_form_and_fe():
    assert vm.thick_sphere_pressure_ratio(1.5, 0.5) == pytest.approx(1.510866, abs=1e-6)
    r = vm.thick_sphere(1.5, n_tangential=6, n_radial=6)
    assert r.rel_error < 0.01, r


def test_cook_membrane_locking_free_hexahedron():
    """Q1/P0 at 16 x 16 is within 2 % of the converged 6.9 mm; the standard
    trilinear hexahedron locks (below 4 mm on the same mesh)."""
    tip, _ = vm.cook_membrane_tip(16)
    assert abs(tip - vm.COOK_REFERENCE_MM) / vm.COOK_REFERENCE_MM < 0.02
    locked, _ = vm.cook_membrane_tip(16, formulation="standard")
    assert locked < 4.0


def test_cook_membrane_converges_monotonically():
    tips = [vm.cook_membrane_tip(n)[0] for n in (4, 8, 16)]
    assert tips[0] < tips[1] < tips[2] < 6.95
    # error to the reference roughly quarters per refinement (O(h^2) in displacement)
    e = [abs(vm.COOK_REFERENCE_MM - t) for t in tips]
    assert e[1] < 0.5 * e[0] and e[2] < 0.5 * e[1]


def test_cook_membrane_locking_free_tetrahedron():
    """Average nodal pressure removes most of the linear tetrahedron's locking:
    32 x 32 x 6 tetrahedra give 6.67 mm (reference 6.9), the plain element 3.37."""
    anp, _ = vm.cook_membrane_tip(32, formulation="average_nodal_pressure", cell="tetra")
    locked, _ = vm.cook_membrane_tip(32, formulation="standard", cell="tetra")
    assert abs(anp - vm.COOK_REFERENCE_MM) / vm.COOK_REFERENCE_MM < 0.04
    assert locked < 3.6
    r = vm.patch_test(formulation="average_nodal_pressure", cell="tetra", name="patch_test_tet4_anp")
    assert r.passed, r


@pytest.mark.parametrize("name", [k for k in vm.CASES if k.split("_")[0] in ("uniaxial", "equibiaxial", "pure")
                                  and k not in ("uniaxial_stretch_2", "equibiaxial_1.5")])
def test_every_law_matches_its_homogeneous_closed_forms(name):
    r = vm.CASES[name]()
    assert r.passed and r.rel_error < 3e-4, r


def test_a_wrong_ogden_convention_would_fail():
    """The cases can fail: Ogden parameters read in the other common convention
    (W = sum 2 mu / alpha^2 (...), mu0 = sum mu) are 20 % and more off."""
    from itkbiomech.mechanics.homogeneous import nominal_stress

    p = vm.LAW_PARAMETERS["ogden"]
    other = tuple(v * 2.0 / p[i + 1] if i % 2 == 0 else v for i, v in enumerate(p))
    r = vm.homogeneous_law("ogden", "uniaxial")
    wrong = float(nominal_stress("ogden", other, 0.4)) / (0.5 * sum(m * a for m, a in zip(p[0::2], p[1::2])))
    assert abs(wrong - r.computed) > 0.2 * abs(r.computed)
