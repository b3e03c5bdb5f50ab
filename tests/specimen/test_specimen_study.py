"""Specimen study folders through ``itkbiomech diagnose``, ``validate silicone``, and the authors' fits."""

import json

import numpy as np
import pytest
from specimen_files import database_file

from itkbiomech.cli import main
from itkbiomech.errors import InputError
from itkbiomech.specimen.study import read_specimen_study
from itkbiomech.validation.silicone import authors_fits, run_silicone_validation

STUDY = """[study]
name = "cast"
kind = "specimen"

[specimen]
shape = "cylinder"
diameter_mm = 50.0
height_mm = 30.0

[plates]
friction_grid = [10.0]

[priors]
laws = ["yeoh-2", "yeoh-3"]
effects = ["material_law", "contact_offset"]

{tests}
"""


def make_study(folder, *, extra="", tests=None):
    folder.mkdir(parents=True, exist_ok=True)
    rows = []
    for s, scale in (("A", 1.0), ("B", 1.03)):
        for k in (1, 2, 3):
            database_file(folder / f"cast_{s}{k}.csv", scale=scale * (1 + 0.005 * (k - 2)))
            rows.append(f'[[tests]]\nfile = "cast_{s}{k}.csv"\n')
    text = STUDY.format(tests="\n".join(rows) if tests is None else tests) + extra
    (folder / "study.toml").write_text(text)
    return folder


def test_a_specimen_study_is_diagnosed_by_the_diagnose_command(tmp_path, capsys):
    study = make_study(tmp_path / "study")
    out = tmp_path / "diag"
    assert main(["diagnose", str(study), "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    # the files' stress is 7 e (1 + 3 e^2): stiffening that neo-Hookean cannot follow
    assert summary["claimed"] == ["material_law"]
    assert summary["final"]["law"] in ("yeoh-2", "yeoh-3")
    assert summary["final"]["heldout_rms_kpa"] < 0.3 * summary["baseline"]["heldout_rms_kpa"]
    for f in ("report.md", "curves.png", "residuals.png", "shape.png"):
        assert (out / f).stat().st_size > 0
    assert "claimed material_law" in capsys.readouterr().out
    # a second run into the same folder is refused, --force replaces it
    assert main(["diagnose", str(study), "--out", str(out)]) == 2
    assert "previous report" in capsys.readouterr().err


@pytest.mark.parametrize("edit,match", [
    (lambda t: t.replace('kind = "specimen"', 'kind = "specimen"\ncolour = 1'), "unknown keys \\['colour'\\]"),
    (lambda t: t.replace("height_mm = 30.0", "height_mm = -30.0"), "must be a positive number"),
    (lambda t: t.replace("friction_grid = [10.0]", "gap_mm = 20.0"), "does not fit between the plates"),
    (lambda t: t.replace('laws = ["yeoh-2", "yeoh-3"]', 'laws = ["hooke"]'), "\\[priors\\].laws"),
    (lambda t: t.replace('shape = "cylinder"', 'shape = "cube"'), "only specimen modelled"),
    (lambda t: t.replace('file = "cast_B1.csv"', 'file = "../elsewhere.csv"'), "outside the study folder"),
    (lambda t: t.replace('file = "cast_B1.csv"', 'file = "missing.csv"'), "does not exist"),
])
def test_bad_specimen_studies_are_refused_with_the_key_named(tmp_path, edit, match):
    study = make_study(tmp_path / "s")
    toml = study / "study.toml"
    toml.write_text(edit(toml.read_text()))
    with pytest.raises(InputError, match=match):
        read_specimen_study(study)


def test_a_study_with_one_series_is_refused(tmp_path):
    rows = "\n".join(f'[[tests]]\nfile = "cast_A{k}.csv"\n' for k in (1, 2, 3))
    study = make_study(tmp_path / "s", tests=rows)
    with pytest.raises(InputError, match="held-out gain needs two"):
        read_specimen_study(study)


def test_authors_fits_are_read_in_their_conventions(silicone_data):
    """Each of the authors' fits, evaluated with our closed forms in the convention
    mapped in AUTHORS_LAWS, is as far from the measured mean curve as their own
    standard error S says (within 15 %); the three-term Mooney-Rivlin reading of
    their 'Mooney Rivlin_o2' (c10, c01, c11) would miss by orders of magnitude."""
    data = silicone_data
    for phantom in ("EF10_100T", "EF30_0T", "EF10_50T"):
        fits = authors_fits(data, phantom)
        for name, f in fits.items():
            assert f["rms_kpa"] == pytest.approx(f["authors_S_kpa"], rel=0.15), (phantom, name, f)
    from itkbiomech.mechanics.homogeneous import nominal_stress
    p = fits["Mooney Rivlin_o2"]["parameters"][:3]
    e = np.linspace(0.01, 0.66, 66)
    wrong = -nominal_stress("mooney-rivlin", p, 1 - e)
    right = -nominal_stress("polynomial", fits["Mooney Rivlin_o2"]["parameters"], 1 - e)
    assert np.sqrt(np.mean((wrong - right) ** 2)) > 20 * fits["Mooney Rivlin_o2"]["authors_S_kpa"]


def test_validate_silicone_on_one_phantom(silicone_data, tmp_path):
    """The measured EF10_100T: neo-Hookean at small strain misses the other casting by
    several kPa; a stiffening law is claimed and predicts it to about 2.5 % of the peak."""
    data = silicone_data
    from itkbiomech.specimen.diagnosis import SpecimenSettings

    out = run_silicone_validation(data, phantoms=["EF10_100T"], settings=SpecimenSettings(effects=(
        "material_law", "compressibility", "contact_offset")))
    row = out["phantoms"][0]
    assert row["name"] == "EF10_100T" and 30 < row["peak_kpa"] < 50
    assert row["claimed"] == ["material_law"]
    assert row["baseline"]["heldout_rms_kpa"] > 3.0
    assert row["final"]["heldout_rms_kpa"] < 0.03 * row["peak_kpa"]
    assert row["claims"][0]["p_value"] < 0.01 and row["p_value"] < 0.05
    # the authors' best law by AIC is the same law, with parameters within the castings' spread
    assert row["authors"]["best_by_aic"] == "Yeoh_o3" and row["final"]["law"] == "yeoh-3"
    ours = row["final"]["intervals"]
    theirs = row["authors"]["fits"]["Yeoh_o3"]["parameters"]
    for name, value in zip(("c10", "c20", "c30"), theirs):
        assert ours[name]["low"] < value < ours[name]["high"], (name, value, ours[name])
    with pytest.raises(InputError, match="not under"):
        run_silicone_validation(data, phantoms=["EF99"])
