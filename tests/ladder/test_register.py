"""The registration ladder (``itkbiomech register``): FEM, FFD and FEM+FFD on a study, judged side by side."""

import json

import numpy as np
import pytest

from itkbiomech.errors import InputError
from itkbiomech.itk_adapters import ImageGrid, image_from_array
from itkbiomech.ladder import LadderSettings, register_study
from itkbiomech.ladder.run import elastix_seconds, method_name
from itkbiomech.metrics.landmarks import inclusion_measures
from itkbiomech.model import ModelSpec, baseline_spec
from itkbiomech.studies.phantoms import PhantomSpec, generate_phantom, truth_field_name

itk = pytest.importorskip("itk")


def test_settings_refuse_what_does_not_exist():
    assert LadderSettings(methods="fem,fem+ffd").methods == ("fem", "hybrid")
    with pytest.raises(InputError, match="unknown name 'demons'"):
        LadderSettings(methods="fem,demons")
    with pytest.raises(InputError, match="unknown name 'truth'"):
        LadderSettings(models=("truth",))
    with pytest.raises(InputError, match="need an FE model"):
        LadderSettings(methods=("hybrid",), models=())
    with pytest.raises(InputError, match="at least one"):
        LadderSettings(methods="")
    with pytest.raises(InputError, match="ffd_iterations"):
        LadderSettings(ffd_iterations=0)
    assert LadderSettings(methods=("ffd",), models=()).models == ()
    assert method_name("hybrid", "diagnosed", 2) == "fem+ffd (diagnosed)"
    assert method_name("hybrid", "diagnosed", 1) == "fem+ffd"


def test_elastix_time_is_read_from_its_log():
    log = ("Time spent in resolution 0 (ITK initialization and iterating): 0.563\n"
           "Time spent in resolution 1 (ITK initialization and iterating): 1.5\n"
           "Time spent on saving the results, applying the final transform etc.: 427 ms.\n"
           "Time spent in resolution 0 (ITK initialization and iterating): 2\n")
    assert elastix_seconds(log) == pytest.approx(0.563 + 1.5 + 2 + 0.427)
    assert elastix_seconds("no timing here") is None


def test_model_description_round_trips_and_refuses_a_broken_one():
    s = ModelSpec(c1=((1, 1000.0), (2, 4000.0)), density=((1, 1000.0), (2, 1040.0)))
    ext = (s.with_tied_chest_wall(3e4).with_friction(0.5, 1e5).with_fibre([2, 0, 0], 3.0)
           .with_plate_rotation("ap", 0, [0.0, 0.0, 5.0]).with_material_law(5.5).with_unloading())
    for spec in (s, ext):
        assert ModelSpec.from_description(spec.describe()) == spec
    with pytest.raises(InputError, match="unknown key"):
        ModelSpec.from_description({**s.describe(), "c2_pa": {}})
    with pytest.raises(InputError, match="incomplete or malformed"):
        ModelSpec.from_description({"density": {"1": 1000.0}})
    with pytest.raises(InputError, match="chest_wall must be"):
        ModelSpec.from_description({**s.describe(), "chest_wall": "glued"})


def test_inclusion_measures_of_a_shifted_sphere():
    """A sphere of radius 6 mm moved 3 mm along x: CENT = 3 mm exactly (voxel centroids of the same
    voxel set, shifted by whole voxels); DICE of two spheres offset by d: the lens volume
    1 - 3 d / (4 r) + d^3 / (16 r^3); SMAD: the mean over one sphere's surface of the distance to the
    other's, |sqrt(r^2 + d^2 - 2 r d u) - r| averaged over u = cos(angle) uniform in [-1, 1]; both
    within the voxelisation. A landmark on the bulk is skipped."""
    grid = ImageGrid((40, 40, 40), np.ones(3), np.zeros(3), np.eye(3))
    z, y, x = np.indices(grid.shape)
    r, d = 6.0, 3.0
    target = np.ones(grid.shape, np.uint8)
    warped = np.ones(grid.shape, np.uint8)
    target[(x - 20) ** 2 + (y - 20) ** 2 + (z - 20) ** 2 <= r ** 2] = 2
    warped[(x - 23) ** 2 + (y - 20) ** 2 + (z - 20) ** 2 <= r ** 2] = 2
    out = inclusion_measures(image_from_array(warped, grid), image_from_array(target, grid),
                             {"lesion": (20.0, 20.0, 20.0), "bulk": (2.0, 2.0, 2.0)})
    assert [m["inclusion"] for m in out] == ["lesion"]
    assert out[0]["label"] == 2
    assert out[0]["cent_mm"] == pytest.approx(d, abs=1e-9)
    assert out[0]["dice"] == pytest.approx(1 - 3 * d / (4 * r) + d ** 3 / (16 * r ** 3), abs=0.03)
    u = np.linspace(-1.0, 1.0, 20001)
    smad = float(np.mean(np.abs(np.sqrt(r ** 2 + d ** 2 - 2 * r * d * u) - r)))
    assert out[0]["smad_mm"] == pytest.approx(smad, abs=0.25)


# ------------------------------------------------------------------ bad input, refused before any work
def _fake_diagnosis(folder, of, **changes):
    folder.mkdir()
    summary = {"study": of.name, "root": str(of.root), "status": "complete", "mesh": {"element_mm": 10.0},
               "block_mm": 10.0, "causes": [],
               "models": [{"name": "baseline", "spec": baseline_spec(of).describe()}], **changes}
    (folder / "summary.json").write_text(json.dumps(summary))
    return folder


def test_bad_input_is_refused_before_any_work(small_study_folder, tmp_path, monkeypatch):
    from itkbiomech.ladder import run
    from itkbiomech.studies.folder import read_study

    def no_work(*args, **kwargs):
        raise AssertionError("work started before the input was checked")

    monkeypatch.setattr(run, "simulate", no_work)
    monkeypatch.setattr(run, "ffd_registration", no_work)
    study = read_study(small_study_folder)
    out = tmp_path / "out"
    with pytest.raises(InputError, match="needs the diagnosis folder"):
        register_study(study, out, settings=LadderSettings(models=("diagnosed",)))
    other = _fake_diagnosis(tmp_path / "other", study, study="someone-else")
    with pytest.raises(InputError, match="belongs to another study: it diagnosed 'someone-else'"):
        register_study(study, out, diagnosis=other, settings=LadderSettings(models=("diagnosed",)))
    moved = _fake_diagnosis(tmp_path / "moved", study, root=str(tmp_path / "elsewhere"))
    with pytest.raises(InputError, match="belongs to another study"):
        register_study(study, out, diagnosis=moved)
    failed = _fake_diagnosis(tmp_path / "failed", study, status="failed", error="SolverError: no")
    with pytest.raises(InputError, match="did not complete"):
        register_study(study, out, diagnosis=failed)
    with pytest.raises(InputError, match="no summary.json"):
        register_study(study, out, diagnosis=tmp_path)
    with pytest.raises(InputError, match="no field field_cc.nii.gz"):
        register_study(study, out, truth=tmp_path)
    (out / "summary.json").parent.mkdir()
    (out / "summary.json").write_text("{}")
    with pytest.raises(InputError, match="already holds a registration ladder"):
        register_study(study, out)
    assert not any(p.suffix == ".h5" for p in out.rglob("*"))


def test_cli_bad_input_exits_2_with_the_message(small_study_folder, tmp_path, capsys):
    from itkbiomech.cli import main

    assert main(["register", str(small_study_folder), "--out", str(tmp_path / "o"), "--methods", "fem,snake"]) == 2
    assert "unknown name 'snake'" in capsys.readouterr().err
    assert main(["register", str(small_study_folder), "--out", str(tmp_path / "o"), "--model", "diagnosed"]) == 2
    assert "needs the diagnosis folder" in capsys.readouterr().err
    (small_study_folder / "cc.nrrd").unlink()
    assert main(["register", str(small_study_folder), "--out", str(tmp_path / "o")]) == 2
    assert "cc.nrrd" in capsys.readouterr().err


# ------------------------------------------------------------------ the ladder on a twin with a known truth
@pytest.fixture(scope="module")
def ladder(tmp_path_factory):
    """The weakly textured compression twin and its ladder, with the truth.

    No hidden effect (the recorded model is right up to its mesh); the tissue
    texture at 0.03 of the intensity, the scanner noise's level: like the
    thesis' gel phantom, homogeneous but for its inclusions.
    """
    root = tmp_path_factory.mktemp("ladder")
    study, _ = generate_phantom(root / "study", PhantomSpec(effect="none", seed=1, texture=0.03))
    summary = register_study(study, root / "reg", truth=root / "study" / "truth",
                             settings=LadderSettings(ffd_iterations=150))
    return study, root, summary


@pytest.mark.heavy
def test_the_ladder_against_the_truth_field(ladder):
    """The truth is the phantom's own field (7 mm truth mesh of the fine anatomy), not the 10 mm model's.
    Where the images hold little structure, physics matters (the thesis' table 3): the FE model alone
    stays within its discretisation of the truth, and FEM and FEM+FFD both beat the FFD alone,
    against the truth and by block matching; the FFD refinement pulls the weakly textured interior
    away from the truth, and the report says so. No FE transform
    folds the body; every method finds the lesions; every pair is tested on the same blocks."""
    study, root, s = ladder
    assert s["status"] == "complete" and s["methods"] == ["fem", "ffd", "hybrid"]
    rows = {r["name"]: r for r in s["targets"][0]["rows"]}
    assert set(rows) == {"fem", "ffd", "fem+ffd"}
    truth = {k: r["truth"]["mean_mm"] for k, r in rows.items()}
    bm = {k: r["block_matching"]["mean_mm"] for k, r in rows.items()}
    assert truth["fem"] < 1.0 and max(truth.values()) < 4.0, truth
    assert truth["fem"] < truth["ffd"] and truth["fem+ffd"] < truth["ffd"], truth
    assert bm["fem"] < bm["ffd"] and bm["fem+ffd"] < bm["ffd"], bm
    assert rows["fem"]["folding"]["voxels"] == 0
    for r in rows.values():
        assert r["landmarks"]["dice"]["mean"] > 0.5
        assert r["block_matching"]["n"] > 1000
    assert rows["ffd"]["elastix_s"] > 0 and rows["ffd"]["wall_s"] >= rows["ffd"]["elastix_s"]
    # every pair is tested on the same blocks, with the test and the reason for it
    pairs = s["targets"][0]["comparisons"]
    assert {(c["a"], c["b"]) for c in pairs} == {("fem", "ffd"), ("fem", "fem+ffd"), ("ffd", "fem+ffd")}
    first = pairs[0]["block_matching"]
    assert first["test"] in ("paired t-test", "Wilcoxon signed-rank") and "Shapiro-Wilk" in first["why"]
    assert len({c["block_matching"]["n"] for c in pairs}) == 1
    (h,) = s["targets"][0]["hybrid_vs_fem"]
    assert set(h["regions"]) == {"chest_wall", "skin", "interior"}
    # the device twin has no chest wall: its layer is empty and says so
    wall = h["regions"]["chest_wall"]
    assert (wall["blocks"], wall["verdict"], wall["truth_verdict"]) == (0, "no blocks", "no voxels")
    for k in ("skin", "interior"):
        assert h["regions"][k]["verdict"] in ("worse", "better", "no difference")
        assert h["regions"][k]["truth_verdict"] in ("worse", "better", "no difference")
    # the weakly textured interior: the FFD pulls it 0.54 mm further from the truth (62 % of its voxels)
    assert "interior" in h["truth_worse_in"], h["regions"]["interior"]
    report = (root / "reg" / "report.md").read_text()
    assert "against the truth, worse in **" in report and "interior**" in report.split("against the truth")[1]
    name = study.targets[0].name                    # the small device twin's one target, "cc"
    assert (root / "reg" / f"{name}_images.png").is_file() and (root / "reg" / f"{name}_truth_error.png").is_file()


@pytest.mark.heavy
def test_written_transforms_are_what_was_measured(ladder):
    """The .h5 transform and the displacement field of each method, read back by ITK, map target points
    to the same source points, and SimpleITK warps the source with the .h5 as the run did."""
    import SimpleITK as sitk

    from itkbiomech.transform import read_displacement_field, read_transform

    study, root, s = ladder
    tgt = itk.imread(str(study.path(study.targets[0].image)))
    for r in s["targets"][0]["rows"]:
        f = r["files"]
        t = read_transform(root / "reg" / f["transform"])
        field, _ = read_displacement_field(root / "reg" / f["field"])
        disp = itk.array_from_image(field)
        idx = (20, 50, 40)                                   # (z, y, x): inside the compressed body
        p = [float(v) for v in tgt.TransformIndexToPhysicalPoint([idx[2], idx[1], idx[0]])]
        assert np.allclose(np.asarray(t.TransformPoint(p)) - p, disp[idx], atol=1e-3), r["name"]
        src = sitk.ReadImage(str(study.path(study.source.image)), sitk.sitkFloat32)
        ref = sitk.ReadImage(str(study.path(study.targets[0].image)), sitk.sitkFloat32)
        warped = sitk.GetArrayFromImage(sitk.Resample(src, ref, sitk.ReadTransform(str(root / "reg" / f["transform"])),
                                                      sitk.sitkLinear, 0.0))
        ours = itk.array_from_image(itk.imread(str(root / "reg" / f["warped"])))
        mask = itk.array_from_image(itk.imread(str(root / "reg" / f["field_mask"]))) > 0
        assert np.abs(warped - ours)[mask].max() < 1e-3 * np.abs(ours).max(), r["name"]
    assert (root / "study" / "truth" / truth_field_name("cc")).is_file()
    assert json.loads((root / "study" / "truth" / "truth.json").read_text())["texture"] == 0.03


def test_a_failed_ladder_keeps_what_it_measured(small_study_folder, tmp_path, monkeypatch, capsys):
    """An elastix failure after the FE rows were measured: summary.json keeps them with the error, and the
    command exits 3 with elastix's message (not a traceback)."""
    from itkbiomech.cli import main
    from itkbiomech.errors import RegistrationError
    from itkbiomech.ladder import run

    def broken(*args, **kwargs):
        raise RegistrationError("elastix failed in ffd registration: out of samples", log="")

    monkeypatch.setattr(run, "ffd_registration", broken)
    # the small study's FE "solution" is the identity (its chest wall is not on the body's back)
    monkeypatch.setattr(run, "simulate", lambda mesh, spec, study, scan, details: mesh.nodes.copy())
    out = tmp_path / "out"
    assert main(["register", str(small_study_folder), "--out", str(out), "--element-mm", "4",
                 "--block-mm", "4"]) == 3
    assert "registration failed: elastix failed in ffd registration" in capsys.readouterr().err
    partial = json.loads((out / "summary.json").read_text())
    assert partial["status"] == "failed" and "out of samples" in partial["error"]
    assert [r["name"] for r in partial["rows"]] == ["fem"]
    assert partial["rows"][0]["block_matching"]["n"] >= 0
    assert (out / "cc" / "fem_transform.h5").is_file()


def test_regions_are_the_chest_wall_layer_then_the_skin_layer_then_the_interior():
    """A 40 x 40 x 40 mm box of 2 mm voxels on the wall x = 0: voxels within 8 mm of the wall are the
    chest-wall layer (even at the box's side faces), the others within 5 mm of the box's surface (the
    distance transform's depth) the skin layer, the rest the interior."""
    from types import SimpleNamespace

    from itkbiomech.ladder.run import REGIONS, _region_map
    from itkbiomech.studies.folder import ChestWall

    grid = ImageGrid((30, 30, 30), np.full(3, 2.0), np.array([-9.0, -29.0, -29.0]), np.eye(3))
    x, y, z = np.moveaxis(grid.physical_points(), -1, 0)
    mask = (x >= 0) & (x <= 40) & (np.abs(y) <= 20) & (np.abs(z) <= 20)
    study = SimpleNamespace(chest_wall=ChestWall("fixed", (0.0, 0.0, 0.0), (1.0, 0.0, 0.0)))
    reg = _region_map(study, grid, mask, LadderSettings())

    def at(px, py, pz):
        k = np.argmin((x - px) ** 2 + (y - py) ** 2 + (z - pz) ** 2)
        return REGIONS[reg.ravel()[k]]

    assert at(5, 1, 1) == "chest_wall" and at(5, 19, 1) == "chest_wall"
    assert at(21, 19, 1) == "skin" and at(39, 1, 1) == "skin"
    assert at(21, 1, 1) == "interior" and at(31, 9, -9) == "interior"
    no_wall = _region_map(SimpleNamespace(chest_wall=None), grid, mask, LadderSettings())
    assert set(np.unique(no_wall[mask])) == {1, 2}


def test_the_ffd_alone_needs_no_model(small_study_folder, tmp_path):
    """``--methods ffd``: elastix alone on the small study (no FE model is built or solved), its files and
    timing; the table pools the one target."""
    from itkbiomech.studies.folder import read_study

    s = register_study(read_study(small_study_folder), tmp_path / "out",
                       settings=LadderSettings(methods="ffd", models=(), ffd_iterations=5, block_mm=4.0))
    assert s["models"] == {} and s["mesh"] is None
    (row,) = s["targets"][0]["rows"]
    assert row["name"] == "ffd" and row["model"] is None and row["elastix_s"] > 0
    assert s["targets"][0]["comparisons"] == [] and s["targets"][0]["hybrid_vs_fem"] == []
    assert [r["name"] for r in s["table"]] == ["ffd"]
    assert s["table"][0]["block_matching"]["n"] == row["block_matching"]["n"]
    for f in row["files"].values():
        assert (tmp_path / "out" / f).is_file(), f
