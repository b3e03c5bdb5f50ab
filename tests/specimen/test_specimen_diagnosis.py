"""The compression-test diagnosis on synthetic tests with a known truth, and the FE model of the test.

The truths are FE compressions of the whole cylinder with the plates as
boundary conditions (:mod:`itkbiomech.specimen.synthetic`), not the
eighth-symmetric penalty-contact model the diagnosis fits with.
"""

import numpy as np
import pytest

from itkbiomech import Hyperelastic
from itkbiomech.errors import InputError
from itkbiomech.mechanics.homogeneous import nominal_stress
from itkbiomech.specimen.diagnosis import SpecimenSettings, diagnose_tests
from itkbiomech.specimen.model import BONDED_MU, Cylinder, FESettings, compress
from itkbiomech.specimen.synthetic import synthetic_tests, truth_curve

CYLINDER = Cylinder(50.0, 30.0)
#: Small and quick: five laws, bonded plates as the friction candidate, a coarse FE model.
SETTINGS = SpecimenSettings(laws=("neo-hookean", "yeoh-2", "yeoh-3", "ogden-1", "humphrey"),
                            friction_grid=(BONDED_MU,), friction_refine=False,
                            fe=FESettings(n_radial=6, n_height=3, steps=12))


def test_frictionless_fe_compression_is_the_homogeneous_closed_form():
    """With frictionless plates the cylinder stays a cylinder: the plate force is the
    closed-form stress times the area (to the penalty's compressibility, kappa = 1e3 C1)."""
    m = Hyperelastic(law="ogden", parameters=(600.0, 6.0))
    curve = compress(CYLINDER, m, 18.0, mu=0.0, settings=FESettings(n_radial=6, n_height=3, steps=12))
    assert curve.converged
    far = curve.compression_mm > 1.5
    hom = -nominal_stress("ogden", m.parameters, 1 - curve.compression_mm[far] / 30.0) * CYLINDER.area_mm2 * 1e-6
    assert np.abs(curve.force_n[far] / hom - 1).max() < 0.012


def test_eighth_model_equals_the_whole_cylinder_with_bonded_plates():
    """The eighth (symmetry planes, penalty plate, force x 4) against the whole cylinder
    held by boundary conditions, both bonded: 2 % (the two meshes' discretisation)."""
    m = Hyperelastic(law="neo-hookean", parameters=(900.0,))
    c, f = truth_curve(CYLINDER, m, 0.45, bonded=True, n_radial=8, n_height=8, steps=15)
    eighth = compress(CYLINDER, m, 13.5, mu=BONDED_MU, settings=FESettings(n_radial=8, n_height=4, steps=15))
    g = np.array([1.0, 4.0, 8.0, 12.0])
    assert np.abs(eighth.force_at(g) / np.interp(g, c, f) - 1).max() < 0.02
    # and friction matters: bonded plates carry 35 % and more above the homogeneous force
    hom = -nominal_stress("neo-hookean", (900.0,), 1 - g / 30.0) * CYLINDER.area_mm2 * 1e-6
    assert np.all(eighth.force_at(g) / hom > 1.3)


def test_an_ogden_truth_is_named_and_its_parameters_recovered():
    tests = synthetic_tests(CYLINDER, Hyperelastic(law="ogden", parameters=(600.0, 6.0)), 0.6, seed=1)
    d = diagnose_tests(tests, name="ogden-truth", settings=SETTINGS)
    assert [c["effect"] for c in d.claimed] == ["material_law"]
    out = d.to_json()
    assert out["final"]["law"] == "ogden-1"
    mu, alpha = out["final"]["parameters"]
    assert mu == pytest.approx(0.6, rel=0.03) and alpha == pytest.approx(6.0, rel=0.03)
    assert d.final.heldout_rms_kpa < 0.2 * d.baseline.heldout_rms_kpa
    assert d.p_value < 0.01
    assert out["final"]["intervals"]["alpha1"]["low"] < 6.0 < out["final"]["intervals"]["alpha1"]["high"]


def test_a_neo_hookean_frictionless_truth_claims_nothing():
    tests = synthetic_tests(CYLINDER, Hyperelastic(law="neo-hookean", parameters=(900.0,)), 0.5, seed=2)
    d = diagnose_tests(tests, name="null-truth", settings=SETTINGS)
    assert d.claimed == []
    assert d.to_json()["final"]["law"] == "neo-hookean"
    friction = [c for c in d.rungs[0]["candidates"] if c["name"] == "plate_friction"][0]
    assert not friction["passes"] and any("fits worse than frictionless" in n for n in friction["notes"])


def test_bonded_plates_are_named_where_the_castings_agree():
    tests = synthetic_tests(CYLINDER, Hyperelastic(law="neo-hookean", parameters=(900.0,)), 0.5, bonded=True,
                            casting_spread=0.01, seed=1)
    d = diagnose_tests(tests, name="bonded-truth", settings=SETTINGS)
    assert [c["effect"] for c in d.claimed] == ["plate_friction"]
    out = d.to_json()
    assert out["final"]["mu"] >= BONDED_MU and out["final"]["law"] == "neo-hookean"
    assert out["final"]["parameters"][0] == pytest.approx(0.9, rel=0.02)


def test_bonded_plates_behind_a_wide_casting_spread_are_said_not_identifiable():
    tests = synthetic_tests(CYLINDER, Hyperelastic(law="neo-hookean", parameters=(900.0,)), 0.5, bonded=True,
                            casting_spread=0.04, seed=1)
    d = diagnose_tests(tests, name="bonded-wide", settings=SETTINGS)
    assert "plate_friction" not in [c["effect"] for c in d.claimed]
    friction = [c for c in d.rungs[0]["candidates"] if c["name"] == "plate_friction"][0]
    assert any("not identifiable" in n for n in friction["notes"])


def test_one_series_and_short_tests_are_refused():
    tests = synthetic_tests(CYLINDER, Hyperelastic(law="neo-hookean", parameters=(900.0,)), 0.3, seed=3)
    with pytest.raises(InputError, match="two series"):
        diagnose_tests({"A": tests["A"]}, settings=SETTINGS)
    with pytest.raises(InputError, match="not beyond the baseline's fit range"):
        diagnose_tests(tests, settings=SpecimenSettings(small_strain=0.35))
    with pytest.raises(InputError, match="law 'ogden-9'"):
        SpecimenSettings(laws=("ogden-9",))
