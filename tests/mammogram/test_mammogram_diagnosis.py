"""The X-ray diagnosis on twins whose measured image comes from the voxel ray caster, not the chain's projector."""

import numpy as np
import pytest

from itkbiomech.errors import InputError
from itkbiomech.mammogram.chain import ChainModel
from itkbiomech.mammogram.diagnosis import XRaySettings, diagnose_mammogram, noise_floor
from itkbiomech.mammogram.twin import synthetic_mammogram_case


def _diagnose(effect, seed=2):
    case, truth = synthetic_mammogram_case(effect, seed=seed)
    return diagnose_mammogram(ChainModel(case)), truth, case


def test_nothing_is_claimed_on_the_null_twin():
    d, truth, case = _diagnose(None)
    assert d.claimed == []
    # the baseline (the truth's X-ray model) explains the image up to about the noise and the voxel path
    assert d.measures["unexplained"]["ratio_to_noise"] < 2.0
    assert abs(d.final["shift_row_mm"]) < 0.5 and abs(d.final["shift_col_mm"]) < 0.5


def test_a_hidden_scatter_fraction_is_found_and_estimated():
    d, truth, _ = _diagnose("scatter")
    assert d.claimed[0] == "scatter"
    assert abs(d.final["spr"] - truth["spr"]) < 0.05
    assert abs(d.final["scatter_sigma_mm"] - truth["scatter_sigma_mm"]) < 5.0
    assert d.measures["gain"]["p"] < 1e-3
    assert d.measures["final"]["heldout_rms"] < 0.6 * d.measures["baseline"]["heldout_rms"]


def test_a_wrong_glandular_attenuation_is_found_with_its_alternative_and_the_contrast_estimated():
    d, truth, _ = _diagnose("attenuation")
    # for a log-linear chain a glandular / adipose ratio r and a thickness equalisation a change the image
    # alike: only the glandular-to-thickness contrast (r - 1) / (1 - a) is in the data
    pair = {"attenuation", "thickness_equalisation"}
    assert len(d.claimed) == 1 and d.claimed[0] in pair
    assert d.claims[0]["alternatives"] == list(pair - {d.claimed[0]})
    contrast = (d.final["ratio"] - 1) / (1 - d.final["thickness_eq"])
    assert abs(contrast - (truth["ratio"] - 1)) < 0.05


def test_the_noise_estimate_recovers_white_noise():
    rng = np.random.default_rng(0)
    y, x = np.mgrid[:200, :200]
    img = 1000 + 0.5 * x + 3.0 * rng.standard_normal((200, 200))
    assert abs(noise_floor(img, np.ones_like(img, bool)) - 3.0) < 0.2


def test_unknown_candidates_and_tiny_breasts_are_refused():
    with pytest.raises(InputError, match="unknown X-ray candidates"):
        XRaySettings(candidates=("attenuation", "gamma"))
    case, _ = synthetic_mammogram_case(None)
    with pytest.raises(InputError, match="held-out squares"):
        diagnose_mammogram(ChainModel(case), settings=XRaySettings(square_mm=60.0))
