"""The mammogram case, the CC-view chain and its measures, on the synthetic twin and on DigiBreast."""

import numpy as np
import pytest

from itkbiomech.errors import InputError
from itkbiomech.mammogram import MammogramCase, read_digibreast
from itkbiomech.mammogram.chain import ChainModel, outline_measures, place_by_keypoints
from itkbiomech.mammogram.twin import synthetic_mammogram_case, voxel_projection


@pytest.fixture(scope="module")
def null_twin():
    return synthetic_mammogram_case(None, seed=1)


def _kw(case, **changes):
    kw = dict(mammogram=case.mammogram, pixel_spacing_mm=case.pixel_spacing_mm, nodes_mm=case.nodes_mm,
              tets=case.tets, glandularity=case.glandularity, keypoints_image_mm=case.keypoints_image_mm,
              keypoints_mesh_mm=case.keypoints_mesh_mm)
    kw.update(changes)
    return kw


def test_bad_cases_are_refused_with_what_was_expected(null_twin):
    case, _ = null_twin
    with pytest.raises(InputError, match="no glandularity"):
        MammogramCase(**_kw(case, glandularity=None))
    with pytest.raises(InputError, match="one per node"):
        MammogramCase(**_kw(case, glandularity=case.glandularity[:-3]))
    with pytest.raises(InputError, match="do not match in number: 5 in the image, 6 on the mesh"):
        MammogramCase(**_kw(case, keypoints_image_mm=case.keypoints_image_mm[:5]))
    with pytest.raises(InputError, match="spacing"):
        MammogramCase(**_kw(case, pixel_spacing_mm=None))
    with pytest.raises(InputError, match=r"fraction in \[0, 1\]"):
        MammogramCase(**_kw(case, glandularity=case.glandularity * 3))
    shuffled = case.keypoints_image_mm[[1, 0, 2, 3, 4, 5]]
    with pytest.raises(InputError, match="do not fit a rigid placement"):
        place_by_keypoints(MammogramCase(**_kw(case, keypoints_image_mm=shuffled)))
    # key points that put the mesh a metre beside the image
    off = MammogramCase(**_kw(case, keypoints_image_mm=case.keypoints_image_mm + np.array([1000.0, 0.0, 0.0])))
    with pytest.raises(InputError, match="misses the detector"):
        ChainModel(off).paths({})

def test_key_points_place_the_mesh_and_project_with_the_magnification_of_their_height(null_twin):
    case, _ = null_twin
    model = ChainModel(case)
    assert model.placement.keypoint_rms_mm < 1e-9
    g = model.geometry({"sid_mm": 800.0, "gap_mm": 20.0})
    on_det = model.keypoints_on_detector({"sid_mm": 800.0, "gap_mm": 20.0})
    # closed form: a point at height h above the support is magnified by SID / (SID - gap - h) about the
    # foot of the source on the detector
    src = np.array(model.source_rc)
    h = case.keypoints_image_mm[:, 2]
    expect = src + (case.keypoints_image_mm[:, :2] - src) * (800.0 / (800.0 - 20.0 - h))[:, None]
    assert np.allclose(on_det, expect, atol=1e-6)
    assert np.isclose(g.source[2], 780.0)


def test_the_exact_projector_agrees_with_the_voxel_ray_caster_inside_the_breast(null_twin):
    case, params = null_twin
    model = ChainModel(case)
    exact, _ = model.paths(params)
    (voxel,) = voxel_projection(model, params, np.ones((len(case.nodes_mm), 1)), voxel_mm=0.5)
    from itkbiomech.mammogram.diagnosis import compared_pixels

    px = compared_pixels(case, 5.0)
    assert abs(exact[px].mean() - 40.0) < 0.5          # the twin is 40 mm thick
    assert np.abs(exact - voxel)[px].mean() < 0.05
    # the outline: the measured (voxel) breast against the exact one
    o = outline_measures(exact > 0, case.mask, case.pixel_spacing_mm)
    assert o["dice"] > 0.99 and o["contour_mm"] < 0.5


def test_the_digibreast_case_reads_into_the_chain(digibreast_data):
    case = read_digibreast(digibreast_data)
    assert case.shape == (335, 307) and case.mask.sum() == 16129
    assert len(case.keypoints_image_mm) == 6 and case.glandularity.shape == (14490,)
    model = ChainModel(case)
    assert model.chest_wall == "right"
    assert model.placement.keypoint_rms_mm < 0.5          # the authors' key points are a rigid map
    L, Lg = model.paths({})
    inside = case.mask & (L > 0)
    # the mesh was built from the measured thickness: they agree to about a millimetre inside the breast
    assert abs(np.median(L[inside]) - np.median(case.thickness_mm[inside])) < 1.5
    assert 0 < (Lg / np.maximum(L, 1e-9))[inside].mean() < 1
    with pytest.raises(InputError, match="glandularity must be one of"):
        read_digibreast(digibreast_data, glandularity="nope")
    with pytest.raises(InputError, match="is missing"):
        read_digibreast(digibreast_data / "nowhere")
