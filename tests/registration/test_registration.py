"""elastix FFD, FEM and hybrid FEM+FFD registration; parameter files."""

import numpy as np
import pytest

from itkbiomech.errors import InputError, RegistrationError
from itkbiomech.itk_adapters import image_from_array
from itkbiomech.registration import (
    available_parameter_files,
    ffd_registration,
    hybrid_registration,
    load_parameter_map,
    parameter_object,
)
from itkbiomech.registration.parameters import parameter_files_folder
from itkbiomech.studies import textured_image
from itkbiomech.transform import read_transform, write_transform
from itkbiomech.verification import transforms as vt
from itkbiomech.warp import warp_image

itk = pytest.importorskip("itk")


def test_shipped_parameter_files_load_by_name_with_overrides(tmp_path):
    assert {"rigid", "affine", "bspline_ffd"} <= set(available_parameter_files())
    assert (parameter_files_folder() / "README.md").is_file()
    p = load_parameter_map("bspline_ffd")
    # the thesis' IRTK set-up: 40 -> 20 -> 10 mm, NCC, linear interpolation
    assert p["Transform"] == ["BSplineTransform"]
    assert p["Metric"] == ["AdvancedNormalizedCorrelation"]
    assert p["Interpolator"] == ["LinearInterpolator"]
    assert p["NumberOfResolutions"] == ["3"]
    spacing = float(p["FinalGridSpacingInPhysicalUnits"][0])
    sched = [float(v) for v in p["GridSpacingSchedule"]]
    assert [spacing * sched[3 * r] for r in range(3)] == [40.0, 20.0, 10.0]
    q = load_parameter_map("bspline_ffd", {"MaximumNumberOfIterations": 7, "UseDirectionCosines": True,
                                           "GridSpacingSchedule": [2.0, 2.0, 2.0, 1.0, 1.0, 1.0]})
    assert q["MaximumNumberOfIterations"] == ["7"]
    assert q["UseDirectionCosines"] == ["true"]
    assert q["GridSpacingSchedule"] == ["2.0", "2.0", "2.0", "1.0", "1.0", "1.0"]
    po = parameter_object(["affine", "bspline_ffd"],
                          {"MaximumNumberOfIterations": 11, "bspline_ffd": {"MaximumNumberOfIterations": 5}})
    assert po.GetNumberOfParameterMaps() == 2
    assert po.GetParameterMap(0)["MaximumNumberOfIterations"] == ("11",)
    assert po.GetParameterMap(1)["MaximumNumberOfIterations"] == ("5",)
    own = tmp_path / "mine.txt"
    own.write_text('(Transform "TranslationTransform")\n(Metric "AdvancedMeanSquares")\n')
    assert load_parameter_map(own)["Transform"] == ["TranslationTransform"]
    with pytest.raises(InputError, match="no shipped elastix parameter file named 'bspline'"):
        load_parameter_map("bspline")
    with pytest.raises(InputError, match="does not exist"):
        load_parameter_map(tmp_path / "nope.txt")
    with pytest.raises(InputError, match="values must be"):
        load_parameter_map("rigid", {"MaximumNumberOfIterations": object()})


def test_ffd_recovers_a_known_bspline():
    (r,) = vt.run_transforms_verification(["ffd_recovers_bspline"])
    assert r.passed, r
    assert r.details["true_mean_mm"] > 2.0          # the deformation is not trivial


@pytest.fixture(scope="module")
def hybrid_case():
    return vt.hybrid_beats_both()


def test_hybrid_beats_fem_and_ffd(hybrid_case):
    r = hybrid_case
    assert r.passed, r.details
    d = r.details
    assert d["fem+ffd"]["mean_mm"] < d["fem"]["mean_mm"] and d["fem+ffd"]["mean_mm"] < d["ffd"]["mean_mm"]
    # on the region elastix optimised, the hybrid also has the best NCC
    assert d["fem+ffd"]["ncc_mask"] > max(d["fem"]["ncc_mask"], d["ffd"]["ncc_mask"])


def test_hybrid_transform_is_fe_then_bspline_and_reproduces_elastix(tmp_path):
    pair = vt.hybrid_pair(spacing_mm=3.0)
    res = hybrid_registration(pair["fixed"], pair["moving"], pair["fe_model"],
                              overrides={"MaximumNumberOfIterations": 40})
    t = res.transform
    assert res.method == "fem+ffd"
    assert t.GetNameOfClass() == "CompositeTransform"
    # ITK applies the last transform of the queue first: the FE field, then the B-spline
    names = [t.GetNthTransform(i).GetNameOfClass() for i in range(t.GetNumberOfTransforms())]
    assert names == ["BSplineTransform", "DisplacementFieldTransform"]
    ours = itk.array_from_image(warp_image(pair["moving"], t, reference_image=pair["fixed"]))
    theirs = itk.array_from_image(res.warped)
    assert np.abs(ours - theirs).max() < 1e-4 * np.abs(theirs).max()
    # B(FE(p)) at a point, by hand
    p = [float(v) for v in pair["grid"].physical_points()[10, 12, 14]]
    fe_p = pair["fe_model"].transform.TransformPoint(p)
    b = t.GetNthTransform(0)
    assert np.allclose(t.TransformPoint(p), b.TransformPoint(fe_p), atol=1e-9)
    # the composite survives a file round trip
    write_transform(t, tmp_path / "hybrid.h5")
    back = read_transform(tmp_path / "hybrid.h5")
    assert np.allclose(back.TransformPoint(p), t.TransformPoint(p), atol=1e-9)
    assert len(res.metric_history) == 3 and all(len(h) == 40 for h in res.metric_history)
    assert "elastix" in res.log.lower()


def test_registration_bad_input():
    pair_grid = vt.grid_around(np.zeros(3), [20, 20, 20], 2.0, margin_mm=0.0)

    fixed = textured_image(pair_grid, seed=1)
    moving = textured_image(pair_grid, seed=2)
    with pytest.raises(InputError, match="fixed must be an itk.Image"):
        ffd_registration(np.zeros((4, 4, 4)), moving)
    empty = image_from_array(np.zeros(pair_grid.shape, dtype=np.uint8), pair_grid)
    with pytest.raises(InputError, match="fixed_mask is empty"):
        ffd_registration(fixed, moving, fixed_mask=empty)
    with pytest.raises(RegistrationError, match="elastix failed") as info:
        ffd_registration(fixed, moving, overrides={"Transform": "NoSuchTransform"})
    assert info.value.log
    with pytest.raises(InputError, match="fe_transform must be an ITK transform"):
        hybrid_registration(fixed, moving, "not a transform")
    with pytest.raises(InputError, match="at least one"):
        ffd_registration(fixed, moving, stages=[])
