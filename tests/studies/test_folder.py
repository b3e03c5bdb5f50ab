"""Study folders: write, read back, validate; every malformed input named."""

from pathlib import Path

import numpy as np
import pytest

from itkbiomech.itk_adapters import ImageGrid, image_from_array
from itkbiomech.studies.folder import (
    ChestWall,
    Plate,
    Scan,
    Study,
    StudyError,
    Tissue,
    read_landmarks,
    read_study,
    write_landmarks,
    write_study,
)


def _write_images(root, *, target_origin=(0.0, 0.0, 0.0), labels_values=(1, 2), label_grid=None):
    import itk

    grid = ImageGrid((20, 18, 16), np.array([1.0, 1.2, 1.5]), np.zeros(3), np.eye(3))
    rng = np.random.default_rng(0)
    itk.imwrite(image_from_array(rng.random(grid.shape).astype(np.float32), grid), str(root / "source.nrrd"))
    lab = np.zeros(grid.shape, np.uint8)
    lab[4:12, 4:14, 4:16] = labels_values[0]
    lab[6:9, 6:9, 6:9] = labels_values[1]
    itk.imwrite(image_from_array(lab, label_grid or grid), str(root / "labels.nrrd"))
    tgrid = ImageGrid(grid.size, grid.spacing, np.asarray(target_origin, dtype=float), np.eye(3))
    itk.imwrite(image_from_array(rng.random(grid.shape).astype(np.float32), tgrid), str(root / "cc.nrrd"))
    write_landmarks(root / "lm_source.csv", {"nipple": (10.0, 11.0, 12.0), "lesion": (7.5, 8.0, 9.0)})


def _study(root, **changes):
    s = Study(root, "phantom-01", "compression",
              Scan("source", "source.nrrd", (0.0, 0.0, -9.81), labels="labels.nrrd", landmarks="lm_source.csv"),
              (Scan("cc", "cc.nrrd", (0.0, 0.0, -9.81), contact="frictionless",
                    plates=(Plate((0.0, 0.0, 0.0), (0.0, 0.0, 1.0)),
                            Plate((0.0, 0.0, 24.0), (0.0, 0.0, -1.0), (0.0, 0.0, -10.0), (-280.0, 0.0, 24.0),
                                  (0.0, 1.0, 0.0), 2.0))),),
              (Tissue("bulk", 1, 1070.0, 1000.0, 79.0), Tissue("solid", 2, None, 1040.0, 104.0)),
              ChestWall("tied", (0.0, 0.0, 0.0), (1.0, 0.0, 0.0), ct_pa_per_m=1e4))
    return Study(**{**s.__dict__, **changes})


def test_round_trip_and_validate(tmp_path):
    _write_images(tmp_path)
    write_study(_study(tmp_path))
    s = read_study(tmp_path).validate()
    assert s == _study(tmp_path)
    assert s.tissue_of(2).c1_pa is None and s.tissue_of(2).mu_per_m == 104.0
    assert s.target("cc").plates[1].rotation_deg == 2.0
    assert s.landmarks(s.source)["nipple"] == (10.0, 11.0, 12.0)
    img = s.read_image(s.source.image)
    assert tuple(img.GetSpacing()) == pytest.approx((1.0, 1.2, 1.5))


@pytest.mark.parametrize("edit, match", [
    (lambda t: t.replace('name = "phantom-01"', ""), r"\[study\].*needs a name"),
    (lambda t: t.replace('kind = "compression"', 'kind = "squash"'), "kind must be one of"),
    (lambda t: t.replace("[source]", "[source]\ngravty = [0.0, 0.0, 1.0]"), r"unknown key.*gravty"),
    (lambda t: t.replace('labels = "labels.nrrd"', ""), "needs labels"),
    (lambda t: t.replace("label = 2", "label = 1"), "label twice"),
    (lambda t: t.replace("c1 = 1070.0", "c1 = -5.0"), r"c1 \(Pa\) must be a positive"),
    (lambda t: t.replace('contact = "frictionless"', 'contact = "glued"'), "contact must be one of"),
    (lambda t: t.replace('condition = "tied"', 'condition = "welded"'), "condition must be one of"),
    (lambda t: t.replace("gravity = [0.0, 0.0, -9.81]", "gravity = [0.0, -9.81]", 1), "gravity must be 3"),
    (lambda t: t.split("[[targets]]")[0], r"at least one \[\[targets\]\]"),
    (lambda t: t + "\n[extra]\nx = 1\n", r"unknown key.*extra"),
    (lambda t: t.replace("[study]", "[study"), "not valid TOML"),
])
def test_malformed_study_toml_is_named(tmp_path, edit, match):
    _write_images(tmp_path)
    f = write_study(_study(tmp_path))
    f.write_text(edit(f.read_text()))
    with pytest.raises(StudyError, match=match):
        read_study(tmp_path)


def test_data_errors_are_named(tmp_path):
    with pytest.raises(StudyError, match="no study.toml"):
        read_study(tmp_path)
    _write_images(tmp_path)
    write_study(_study(tmp_path))
    (tmp_path / "cc.nrrd").unlink()
    with pytest.raises(StudyError, match="missing file.*cc.nrrd"):
        read_study(tmp_path).validate()

    far = tmp_path / "far"
    far.mkdir()
    _write_images(far, target_origin=(500.0, 0.0, 0.0))
    write_study(_study(far))
    with pytest.raises(StudyError, match="does not overlap the source"):
        read_study(far).validate()

    unknown = tmp_path / "unknown"
    unknown.mkdir()
    _write_images(unknown, labels_values=(1, 7))
    write_study(_study(unknown))
    with pytest.raises(StudyError, match=r"labels \[7\].*no \[tissues\] entry"):
        read_study(unknown).validate()

    grid = tmp_path / "grid"
    grid.mkdir()
    _write_images(grid, label_grid=ImageGrid((20, 18, 16), np.ones(3), np.zeros(3), np.eye(3)))
    write_study(_study(grid))
    with pytest.raises(StudyError, match="does not lie on the grid"):
        read_study(grid).validate()


def test_landmark_files(tmp_path):
    p = write_landmarks(tmp_path / "a.csv", {"n": (1.0, 2.0, 3.0)})
    assert read_landmarks(p) == {"n": (1.0, 2.0, 3.0)}
    (tmp_path / "b.csv").write_text("label,x,y,z\nn,1,2,3\n")
    with pytest.raises(StudyError, match="header name,x,y,z"):
        read_landmarks(tmp_path / "b.csv")
    (tmp_path / "c.csv").write_text("name,x,y,z\nn,1,2,abc\n")
    with pytest.raises(StudyError, match="row 2"):
        read_landmarks(tmp_path / "c.csv")


def test_readme_study_toml_parses(tmp_path):
    """The README's study.toml is read as written."""
    text = (Path(__file__).resolve().parents[2] / "README.md").read_text()
    block = text.split("## Study folders")[1].split("```toml")[1].split("```")[0]
    (tmp_path / "study.toml").write_text(block)
    s = read_study(tmp_path)
    assert s.name == "phantom-01" and s.tissue_of(1).c1_pa == 1070.0
    assert s.target("cc").plates[1].pivot_mm == (-280.0, 0.0, 24.0)
    assert s.chest_wall.condition == "tied" and s.chest_wall.ct_pa_per_m == 1e4
