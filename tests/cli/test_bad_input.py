"""Bad command lines: refused before any work with exit status 2 and a message; defects and failed solves apart.

Exit status: 0 done, 1 a defect (traceback and a request to report it),
2 bad input, 3 a simulation that failed.
"""

import json

import pytest

import itkbiomech.cli.diagnose as diagnose_command
from itkbiomech.cli import main
from itkbiomech.errors import SolverError

BAD_COMMAND_LINES = [
    # (arguments after the study folder's "diagnose STUDY", the message on stderr)
    (["--element-mm", "-5"], "argument --element-mm: must be a length in mm above 0"),
    (["--element-mm", "nan"], "argument --element-mm: must be a length in mm above 0"),
    (["--element-mm", "1e6"], "argument --element-mm: must be a length in mm above 0"),
    (["--element-mm", "0"], "argument --element-mm: must be a length in mm above 0"),
    (["--element-mm", "900"], "element_mm = 900 mm does not fit the source image"),
    (["--element-mm", "0.2"], "element_mm = 0.2 mm does not fit the source image"),
    (["--workers", "0"], "argument --workers: must be at least 1, got 0"),
    (["--max-causes", "-1"], "argument --max-causes: must be at least 1, got -1"),
    (["--fit-evaluations", "x"], "argument --fit-evaluations: expected a whole number, got 'x'"),
]


@pytest.mark.parametrize("extra, message", BAD_COMMAND_LINES, ids=[" ".join(a) for a, _ in BAD_COMMAND_LINES])
def test_bad_diagnosis_options_are_refused_before_any_work(small_study_folder, tmp_path, capsys, extra, message):
    out = tmp_path / "diag"
    assert main(["diagnose", str(small_study_folder), "--out", str(out), *extra]) == 2
    assert message in capsys.readouterr().err
    assert not (out / "summary.json").exists()


def test_bad_output_folders_are_refused(small_study_folder, tmp_path, capsys):
    study = str(small_study_folder)
    assert main(["diagnose", study, "--out", ""]) == 2
    assert "--out must name a folder for the diagnosis, got ''" in capsys.readouterr().err
    (tmp_path / "a_file").write_text("x")
    assert main(["diagnose", study, "--out", str(tmp_path / "a_file")]) == 2
    assert "is a file; give a folder" in capsys.readouterr().err
    assert main(["diagnose", study, "--out", study]) == 2
    assert "lies in the input folder" in capsys.readouterr().err
    assert main(["diagnose", study, "--out", str(small_study_folder / "diagnosis")]) == 2
    assert "lies in the input folder" in capsys.readouterr().err


def test_a_previous_diagnosis_is_never_overwritten_in_place(small_study_folder, tmp_path, capsys):
    out = tmp_path / "diag"
    out.mkdir()
    previous = {"status": "complete", "causes": ["from before"]}
    (out / "summary.json").write_text(json.dumps(previous))
    (out / "report.md").write_text("the previous report")
    assert main(["diagnose", str(small_study_folder), "--out", str(out)]) == 2
    assert "already holds a diagnosis (summary.json)" in capsys.readouterr().err
    assert json.loads((out / "summary.json").read_text()) == previous
    assert (out / "report.md").read_text() == "the previous report"


def test_force_clears_the_previous_diagnosis_first(small_study_folder, tmp_path, monkeypatch):
    out = tmp_path / "diag"
    out.mkdir()
    (out / "summary.json").write_text("{}")
    (out / "report.md").write_text("the previous report")
    (out / "error_baseline_cc.png").write_bytes(b"")
    (out / "notes.txt").write_text("a user's file")

    def stop(*args, **kwargs):
        raise SolverError("Newton failed at load step 3 (load factor 0.5)")

    monkeypatch.setattr("itkbiomech.diagnosis.run._diagnose", stop)
    assert main(["diagnose", str(small_study_folder), "--out", str(out), "--force"]) == 3
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt", "summary.json"]
    assert json.loads((out / "summary.json").read_text())["status"] == "failed"


def test_phantom_refuses_to_overwrite_a_study(small_study_folder, capsys):
    before = (small_study_folder / "study.toml").read_text()
    assert main(["phantom", "--out", str(small_study_folder)]) == 2
    assert "already holds a study (study.toml)" in capsys.readouterr().err
    assert (small_study_folder / "study.toml").read_text() == before


def test_phantom_refuses_a_negative_seed(tmp_path, capsys):
    assert main(["phantom", "--seed", "-1", "--out", str(tmp_path / "p")]) == 2
    assert "argument --seed: must be at least 0, got -1" in capsys.readouterr().err
    assert not (tmp_path / "p").exists()


def test_exit_status_tells_a_failed_simulation_from_a_defect(small_study_folder, tmp_path, monkeypatch, capsys):
    def failing(*args, **kwargs):
        raise SolverError("Newton failed at load step 3 (load factor 0.5)")

    monkeypatch.setattr(diagnose_command, "diagnose", failing)
    assert main(["diagnose", str(small_study_folder), "--out", str(tmp_path / "a")]) == 3
    assert "simulation failed: Newton failed at load step 3" in capsys.readouterr().err

    def broken(*args, **kwargs):
        raise KeyError("a defect")

    monkeypatch.setattr(diagnose_command, "diagnose", broken)
    assert main(["diagnose", str(small_study_folder), "--out", str(tmp_path / "b")]) == 1
    err = capsys.readouterr().err
    assert "Traceback" in err and "KeyError: 'a defect'" in err and "please report it" in err


def test_outside_paths_need_the_option(small_study_folder, tmp_path, monkeypatch, capsys):
    toml = small_study_folder / "study.toml"
    (small_study_folder / "source.nrrd").rename(tmp_path / "source.nrrd")
    toml.write_text(toml.read_text().replace('image = "source.nrrd"', 'image = "../source.nrrd"'))
    assert main(["diagnose", str(small_study_folder), "--out", str(tmp_path / "a")]) == 2
    assert "[source].image = '../source.nrrd' lies outside the study folder" in capsys.readouterr().err
    seen = []
    monkeypatch.setattr(diagnose_command, "diagnose", lambda study, out, **kw: seen.append(study) or 1 / 0)
    assert main(["diagnose", str(small_study_folder), "--out", str(tmp_path / "b"), "--allow-outside-paths"]) == 1
    assert seen[0].source.image == "../source.nrrd"


def test_validate_digibreast_names_a_missing_data_set_and_an_output_inside_it(tmp_path, capsys):
    assert main(["validate", "digibreast", "--data", str(tmp_path / "nowhere")]) == 2
    assert "DigiBreast file" in capsys.readouterr().err
    (tmp_path / "db").mkdir()
    assert main(["validate", "digibreast", "--data", str(tmp_path / "db"), "--report", str(tmp_path / "db" / "r")]) == 2
    assert "lies in the input folder" in capsys.readouterr().err
