"""``validate prone-supine`` on the measured landmarks (reduced grid), and its bad input."""

import json

import pytest
from population_files import landmark_row, write_table

from itkbiomech.cli import main
from itkbiomech.cli.common import EXIT_BAD_INPUT
from itkbiomech.population.twin import TwinSettings
from itkbiomech.validation.prone_supine import format_prone_supine_validation, run_prone_supine_validation

#: A coarse twin and grid: the whole run, both chest shapes and the checks, in about a minute.
QUICK = TwinSettings(element_mm=25.0, voxel_mm=4.0, c1_grid_pa=(160.0, 330.0, 700.0), ct_grid_pa_per_m=(2.0e4, 1.0e4))


def test_the_measured_population_is_diagnosed_end_to_end(prone_supine_data, tmp_path):
    r = run_prone_supine_validation(prone_supine_data, out=tmp_path / "report", twin_settings=QUICK)
    for key in ("volunteers", "landmarks", "baseline", "claimed", "final", "measured", "heldout_p", "wall_s"):
        assert key in r
    assert (r["volunteers"], r["landmarks"]) == (42, 84)
    assert r["measured"]["slope_mm_per_mm"] == pytest.approx(0.61, abs=0.005)
    assert r["measured"]["intercept_mm"] == pytest.approx(49.4, abs=0.05)
    for which in ("baseline", "final"):
        assert set(r[which]) >= {"mean_error_mm", "slope_mm_per_mm", "intercept_mm"}
    assert "parameters" in r["final"]
    # a fixed wall holds the tissue next to it: the baseline's line starts near zero, the
    # measured one at 49 mm (the finding the loop must reach)
    assert r["baseline"]["intercept_mm"] < 15.0
    assert r["final"]["mean_error_mm"] <= r["baseline"]["mean_error_mm"]
    if r["claimed"]:
        assert r["heldout_p"] < 0.05
        assert r["final"]["intercept_mm"] > r["baseline"]["intercept_mm"]
    else:
        assert r["heldout_p"] is None
    # the direct solve at the final model agrees with the grid it was fitted on
    c = r["checks"]["interpolation"]
    assert c["ok"] and c["mean_difference_mm"] < 0.1 * c["mean_displacement_mm"]
    assert set(r["twins"]) == {"plane", "curved"}
    summary = json.loads((tmp_path / "report" / "summary.json").read_text())      # strict JSON
    assert summary["claimed"] == r["claimed"]
    for f in ("report.md", "depth.png", "directions.png", "heldout.png"):
        assert (tmp_path / "report" / f).is_file()
    assert list((tmp_path / "report").glob("twin-*.npz"))                       # the grids, for a rerun
    text = format_prone_supine_validation(r)
    assert "measured" in text and "unexplained" in text


def test_a_rerun_reads_the_grids_back(prone_supine_data, tmp_path):
    first = run_prone_supine_validation(prone_supine_data, cache_dir=tmp_path, twin_settings=QUICK, curved=False,
                                        checks=False)
    said = []
    again = run_prone_supine_validation(prone_supine_data, cache_dir=tmp_path, twin_settings=QUICK, curved=False,
                                        checks=False, progress=said.append)
    assert again["final"] == first["final"]
    assert any("response surface read from" in m for m in said)
    assert not any(m.startswith("twin solve") for m in said)          # no FE solve the second time


def test_bad_input_stops_before_any_solve(tmp_path, capsys):
    assert main(["validate", "prone-supine", "--data", str(tmp_path), "--json"]) == EXIT_BAD_INPUT
    assert "landmarks.csv does not exist" in capsys.readouterr().err
    write_table(tmp_path / "landmarks.csv", [landmark_row("1", f"c_{i}") for i in range(3)])
    assert main(["validate", "prone-supine", "--data", str(tmp_path), "--json"]) == EXIT_BAD_INPUT
    assert "3 landmarks of 1 volunteers" in capsys.readouterr().err
    # two volunteers: no split leaves one out with two to fit on
    rows = [landmark_row(str(v), f"c_{i}") for v in (1, 2) for i in range(2)]
    write_table(tmp_path / "landmarks.csv", rows)
    assert main(["validate", "prone-supine", "--data", str(tmp_path), "--json"]) == EXIT_BAD_INPUT
    assert "4 landmarks of 2 volunteers" in capsys.readouterr().err
