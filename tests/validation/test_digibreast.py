"""The X-ray chain and its diagnosis on the measured DigiBreast mammogram (skips without the shared data)."""

import json

from itkbiomech.mammogram.diagnosis import XRaySettings
from itkbiomech.validation.digibreast import format_digibreast_validation, run_digibreast_validation


def test_digibreast_validation_finds_the_processing_and_not_scatter(digibreast_data, tmp_path):
    out = run_digibreast_validation(digibreast_data, out=tmp_path / "db", settings=XRaySettings(max_rounds=2))
    for k in ("dice", "contour_mm", "thickness_mae_mm", "keypoints_mm", "ncc_baseline", "ncc_final", "claimed",
              "gain_p", "wall_s"):
        assert k in out
    # the measured image is not processed as the thesis' model assumes: the processing is what is claimed
    assert out["claimed"] and set(out["claimed"]) <= {"presentation", "thickness_equalisation", "attenuation"}
    assert "scatter" not in out["claimed"]
    assert out["ncc_final"] > out["ncc_baseline"] + 0.3 and out["gain_p"] < 1e-3
    # the mesh was built from the measured maps: outline and thickness agree to a few mm
    assert out["dice"] > 0.93 and out["thickness_mae_mm"] < 2.0 and out["keypoints_mm"] < 5.0
    assert out["checks"]["projector"]["mean_abs_difference_mm"] < 0.2
    summary = json.loads((tmp_path / "db" / "summary.json").read_text())
    assert summary["claimed"] == out["claimed"]
    assert {p.name for p in (tmp_path / "db").iterdir()} >= {"summary.json", "report.md", "images.npz",
                                                             "images.png", "residual.png", "thickness.png"}
    assert "claimed:" in format_digibreast_validation(out)
