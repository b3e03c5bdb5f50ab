"""Study folders: write, read back, validate; every malformed input named."""

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from itkbiomech.itk_adapters import ImageGrid
from itkbiomech.studies.folder import StudyError, read_landmarks, read_study, write_landmarks, write_study


def test_round_trip_and_validate(tmp_path, study_images, small_study):
    study_images(tmp_path)
    write_study(small_study(tmp_path))
    s = read_study(tmp_path).validate()
    assert s == small_study(tmp_path)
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
def test_malformed_study_toml_is_named(tmp_path, edit, match, study_images, small_study):
    study_images(tmp_path)
    f = write_study(small_study(tmp_path))
    f.write_text(edit(f.read_text()))
    with pytest.raises(StudyError, match=match):
        read_study(tmp_path)


def test_data_errors_are_named(tmp_path, study_images, small_study):
    with pytest.raises(StudyError, match="no study.toml"):
        read_study(tmp_path)
    study_images(tmp_path)
    write_study(small_study(tmp_path))
    (tmp_path / "cc.nrrd").unlink()
    with pytest.raises(StudyError, match="missing file.*cc.nrrd"):
        read_study(tmp_path).validate()

    far = tmp_path / "far"
    far.mkdir()
    study_images(far, target_origin=(500.0, 0.0, 0.0))
    write_study(small_study(far))
    with pytest.raises(StudyError, match="does not overlap the source"):
        read_study(far).validate()

    unknown = tmp_path / "unknown"
    unknown.mkdir()
    study_images(unknown, labels_values=(1, 7))
    write_study(small_study(unknown))
    with pytest.raises(StudyError, match=r"labels \[7\].*no \[tissues\] entry"):
        read_study(unknown).validate()

    grid = tmp_path / "grid"
    grid.mkdir()
    study_images(grid, label_grid=ImageGrid((20, 18, 16), np.ones(3), np.zeros(3), np.eye(3)))
    write_study(small_study(grid))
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


# ------------------------------------------------------------------ bad input, by class
def _dump(data: dict) -> str:
    """A small TOML writer for the mutated studies (tables, arrays of tables, values)."""
    from itkbiomech.studies.folder import _toml_value

    def table(d, prefix):
        scalars = [(k, v) for k, v in d.items() if not isinstance(v, dict)
                   and not (isinstance(v, list) and v and all(isinstance(x, dict) for x in v))]
        out = [f"{k} = {_toml_value(v)}" for k, v in scalars]
        for k, v in d.items():
            if isinstance(v, dict):
                out += ["", f"[{prefix}{k}]"] + table(v, f"{prefix}{k}.")
            elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
                for x in v:
                    out += ["", f"[[{prefix}{k}]]"] + table(x, f"{prefix}{k}.")
        return out
    return "\n".join(table(data, "")) + "\n"


def _mutated(tmp_path, change, study_images, small_study):
    """The small study with ``change(data)`` applied to its parsed study.toml."""
    import tomllib

    study_images(tmp_path)
    f = write_study(small_study(tmp_path))
    data = tomllib.loads(f.read_text())
    change(data)
    f.write_text(_dump(data))
    return tmp_path


def _set(path, value):
    def change(data):
        *head, last = path
        d = data
        for k in head:
            d = d[k]
        d[last] = value
    return change


BAD_STUDIES = [
    # types: booleans only as TOML booleans, numbers as numbers, paths as strings, tables as tables
    ("loaded-string", _set(["source", "loaded"], "false"), r"\[source\]\.loaded must be true or false"),
    ("label-boolean", _set(["tissues", "bulk", "label"], True), "needs a positive integer label, got True"),
    ("c1-string", _set(["tissues", "bulk", "c1"], "1000"), r"c1 \(Pa\) must be a number, got '1000' \(a string\)"),
    ("c1-boolean", _set(["tissues", "bulk", "c1"], True), r"c1 \(Pa\) must be a number, got True \(a boolean\)"),
    ("rotation-string", _set(["targets", 0, "plates", 1, "rotation_deg"], "2"), "rotation_deg must be a number"),
    ("tissues-number", _set(["tissues"], 5), r"\[tissues\] must be a table of tissue tables"),
    ("source-string", _set(["source"], "x"), r"\[source\] must be a table, got 'x'"),
    ("labels-number", _set(["source", "labels"], 3), r"\[source\]\.labels must name a file.*a number"),
    ("image-empty", _set(["source", "image"], ""), r"\[source\]\.image must name a file"),
    ("targets-table", lambda d: d.update(targets=d["targets"][0]), r"write \[\[targets\]\] \(two brackets\)"),
    ("plane-string", _set(["chest_wall", "plane"], "x=0"), r"\[chest_wall\]\.plane must be a table"),
    ("gravity-strings", _set(["source", "gravity"], ["0", "0", "-9.81"]), r"gravity\[0\] must be a number"),
    # names and paths
    ("target-escape", _set(["targets", 0, "name"], "../../escape"), "used in file names"),
    ("image-outside", _set(["source", "image"], "../outside.nrrd"), "lies outside the study folder"),
    ("image-absolute", _set(["source", "image"], "/etc/passwd"), "lies outside the study folder"),
    # physics
    ("c1-one-pascal", _set(["tissues", "bulk", "c1"], 1.0), r"c1 = 1 is not a physical value"),
    ("density-absurd", _set(["tissues", "bulk", "density"], 1e30), r"density = 1e\+30 is not a physical value"),
    ("gravity-absurd", _set(["source", "gravity"], [0.0, 0.0, 1e9]), r"gravity\| = 1e\+09 is not a physical"),
    ("rotation-absurd", _set(["targets", 0, "plates", 1, "rotation_deg"], 120.0), "between -90 and 90"),
    ("plates-cross", _set(["targets", 0, "plates", 1, "travel"], [0.0, 0.0, -40.0]), "cross at full load"),
    # resting plates, supports, measured friction
    ("rests-moving", _set(["targets", 0, "plates", 1, "rests"], True), r"plates\[1\]: a plate the body rests on"),
    ("rests-string", _set(["targets", 0, "plates", 0, "rests"], "yes"), r"plates\[0\]\.rests must be true or false"),
    ("support-components", _set(["targets", 0, "supports"], [{"point": [0.0, 0.0, 0.0], "components": "xw"}]),
     r"supports\[0\]\.components must name displacement components"),
    ("support-table", _set(["targets", 0, "supports"], {"point": [0.0, 0.0, 0.0]}), r"supports must be an array"),
    ("support-no-point", _set(["targets", 0, "supports"], [{"components": "x"}]), r"supports\[0\] needs 'point'"),
    ("support-oblique", _set(["targets", 0, "supports"], [{"point": [0.0, 0.0, 0.0], "normal": [1.0, 1.0, 0.0]}]),
     r"supports\[0\]\.normal must be along an image axis"),
    ("support-radius", _set(["targets", 0, "supports"], [{"point": [0.0, 0.0, 0.0], "radius": -1.0}]),
     r"supports\[0\]\.radius must be at least 0"),
    ("mu-frictionless", _set(["targets", 0, "mu"], 0.9), r"mu and ct describe frictional plates"),
    ("force-negative", _set(["targets", 0, "plates", 1, "force"], -2.0), r"plates\[1\]\.force \(N\) must be a positive"),
    ("force-absurd", _set(["targets", 0, "plates", 1, "force"], 5e5), r"is not a plate force on soft tissue"),
    ("force-sd-alone", _set(["targets", 0, "plates", 1, "force_sd"], 0.2), r"force_sd needs the measured force"),
    ("mu-absurd", lambda d: d["targets"][0].update(contact="frictional", mu=9.0), r"mu must be a Coulomb"),
    # material laws
    ("law-unknown", _set(["tissues", "solid", "law"], "hooke"), r"\[tissues.solid\]\.law must be one of"),
    ("law-no-parameters", _set(["tissues", "solid", "law"], "yeoh"), r"parameters must be a list of numbers"),
    ("law-ogden-softening", lambda d: d["tissues"]["solid"].update(law="ogden", parameters=[-800.0, 5.0]),
     r"\[tissues.solid\]: ogden term 1: mu1 \* alpha1 must be > 0"),
    ("law-c1-disagrees", lambda d: d["tissues"]["bulk"].update(law="yeoh", parameters=[500.0, 20.0]),
     r"c1 = 1070 Pa disagrees with its law"),
]


@pytest.mark.parametrize("name, change, match", BAD_STUDIES, ids=[c[0] for c in BAD_STUDIES])
def test_bad_study_is_refused_by_name(tmp_path, name, change, match, study_images, small_study):
    """Every class of malformed study.toml is refused with a message that names the key and what was expected."""
    (tmp_path / "s").mkdir()
    root = _mutated(tmp_path / "s", change, study_images, small_study)
    with pytest.raises(StudyError, match=match):
        read_study(root).validate()


def test_resting_plates_supports_and_measured_friction_round_trip(tmp_path, study_images, small_study):
    """The compression device's keys: a plate the body rests on, supports (a point's nearest node, a disc,
    a whole flat face) and a scan's measured mu and ct; written, read back equal, and modelled: the
    frictional scan's own law, the resting plate moved onto the mesh, the supports' nodes held."""
    from itkbiomech.mechanics import Frictional, Frictionless
    from itkbiomech.mesh import box_mesh
    from itkbiomech.model import baseline_spec, build_problem, flat_planes, plate_law, support_nodes
    from itkbiomech.studies.folder import Support

    study_images(tmp_path)
    base = small_study(tmp_path)
    cc = base.targets[0]
    supports = (Support((0.0, 0.0, 0.0), "y"), Support((0.0, 2.5, 5.5), "xz", 4.0),
                Support((0.0, 0.0, 0.0), "x", None, (1.0, 0.0, 0.0)))
    rested = (dataclasses.replace(cc.plates[0], rests=True), dataclasses.replace(cc.plates[1], force_n=6.5,
                                                                                  force_sd_n=0.13))
    cc = dataclasses.replace(cc, plates=rested, supports=supports, contact="frictional", mu=0.95, ct_pa_per_m=2.9e4)
    study = dataclasses.replace(base, targets=(cc,))
    write_study(study)
    back = read_study(tmp_path).validate()
    assert back == study
    assert flat_planes(back) == (((0.0, 0.0, 0.0), (0.0, 0.0, 1.0)), ((0.0, 0.0, 0.0), (1.0, 0.0, 0.0)))
    spec = baseline_spec(back)
    law = plate_law(spec, back.target("cc"))
    assert isinstance(law, Frictional) and (law.mu, law.ct) == (0.95, 2.9e4)
    assert spec.plate_law == "frictionless" and isinstance(plate_law(spec, back.source), Frictionless)
    # a 20 mm cube, 5 mm elements, lifted 3 mm above the resting plate z = 0
    mesh = box_mesh((4, 4, 4), (0.02, 0.02, 0.02), origin=(0.0, -0.01, 0.003))
    prob = build_problem(mesh, spec, back.target("cc"), None)
    lower = prob.contacts[0].master
    assert lower.pose(0.0)[0][2] == pytest.approx(0.003) and lower.pose(1.0)[0][2] == pytest.approx(0.003)
    assert prob.contacts[0].law.onset == 1e-4 and prob.contacts[1].law.onset == 1e-6
    nodes = [support_nodes(mesh, s) for s in supports]
    assert len(nodes[0]) == 1 and np.allclose(mesh.nodes[nodes[0][0]], [0.0, 0.0, 0.003])
    near = mesh.nodes[nodes[1]] * 1e3
    assert len(near) == 4 and np.all(np.linalg.norm(near - [0.0, 2.5, 5.5], axis=1) <= 4.0 + 1e-9)
    assert len(nodes[2]) == 25 and np.all(mesh.nodes[nodes[2], 0] == 0.0)
    assert [(d.components, len(d.nodes)) for d in prob.constraints] == [("y", 1), ("xz", 4), ("x", 25)]
    with pytest.raises(Exception, match="lies 15.0 mm from the nearest mesh node"):
        support_nodes(mesh, Support((-15.0, 0.0, 3.0), "x"))


def test_a_tissue_law_is_read_written_and_modelled(tmp_path, study_images, small_study):
    """[tissues.NAME] law and parameters: C1 is the law's mu0 / 2, the file round-trips, and the
    model scales the law's shape with the label's C1 (the diagnosis' stiffness estimates)."""
    import dataclasses

    from itkbiomech.model import baseline_spec
    from itkbiomech.model.problem import _materials

    study_images(tmp_path)
    base = small_study(tmp_path)
    solid = dataclasses.replace(base.tissues[1], c1_pa=None, law="ogden", parameters=(400.0, 5.5))
    write_study(dataclasses.replace(base, tissues=(base.tissues[0], solid)))
    s = read_study(tmp_path)
    assert s.tissue_of(2).law == "ogden" and s.tissue_of(2).c1_pa == pytest.approx(550.0)
    spec = baseline_spec(s)
    assert spec.laws == ((2, "ogden", (400.0, 5.5)),) and spec.c1_of(2) == pytest.approx(550.0)
    mats = _materials(spec.scaled_c1(2.0))
    assert mats[2].law == "ogden" and mats[2].parameters == pytest.approx((800.0, 5.5))
    assert mats[1].__class__.__name__ == "NeoHookean" and mats[1].c1 == pytest.approx(2140.0)


def test_the_dumper_round_trips_the_small_study(tmp_path, study_images, small_study):
    (tmp_path / "s").mkdir()
    root = _mutated(tmp_path / "s", lambda d: None, study_images, small_study)
    assert read_study(root).validate() == small_study(root)


def test_outside_paths_are_allowed_on_request(tmp_path, study_images, small_study):
    (tmp_path / "s").mkdir()
    study_images(tmp_path)                  # the images one folder up
    root = _mutated(tmp_path / "s", _set(["source", "image"], "../source.nrrd"), study_images, small_study)
    assert read_study(root, allow_outside_paths=True).source.image == "../source.nrrd"


def test_text_files_must_be_utf8(tmp_path, study_images, small_study):
    study_images(tmp_path)
    f = write_study(small_study(tmp_path))
    f.write_bytes(f.read_bytes().replace(b"phantom-01", b"phantom-\xe901"))
    with pytest.raises(StudyError, match=r"study.toml is not UTF-8 text \(byte \d+: b'\\xe9'\)"):
        read_study(tmp_path)
    (tmp_path / "lm.csv").write_bytes(b"name,x,y,z\nn\xff,1,2,3\n")
    with pytest.raises(StudyError, match="landmarks file .*lm.csv is not UTF-8"):
        read_landmarks(tmp_path / "lm.csv")


def test_target_landmarks_must_share_names_with_the_source(tmp_path, study_images, small_study):
    study_images(tmp_path)
    write_landmarks(tmp_path / "lm_cc.csv", {"elsewhere": (1.0, 2.0, 3.0)})
    target = dataclasses.replace(small_study(tmp_path).targets[0], landmarks="lm_cc.csv")
    write_study(small_study(tmp_path, targets=(target,)))
    with pytest.raises(StudyError, match="share no name with the source's"):
        read_study(tmp_path).validate()


def test_a_plate_that_never_reaches_the_body_is_refused(tmp_path, study_images, small_study):
    study_images(tmp_path)
    t = small_study(tmp_path).targets[0]
    far = dataclasses.replace(t.plates[0], point_mm=(0.0, 0.0, -60.0))
    write_study(small_study(tmp_path, targets=(dataclasses.replace(t, plates=(far, t.plates[1])),)))
    with pytest.raises(StudyError, match=r"plate 0 of target 'cc' never reaches the body: .* 66.0 mm"):
        read_study(tmp_path).validate()


def test_images_are_checked_from_their_header(tmp_path, monkeypatch, study_images, small_study):
    """A cut file is refused (ITK would fill the rest with zeros), so are a 2-D image and an absurd size."""
    import itk

    study_images(tmp_path)
    write_study(small_study(tmp_path))
    study = read_study(tmp_path).validate()
    data = (tmp_path / "source.nrrd").read_bytes()
    (tmp_path / "source.nrrd").write_bytes(data[:len(data) // 2])
    with pytest.raises(StudyError, match=r"source.nrrd is truncated: its header promises 23040 bytes"):
        study.read_image("source.nrrd")
    itk.imwrite(itk.image_from_array(np.zeros((4, 5), np.float32)), str(tmp_path / "cc.nrrd"))
    with pytest.raises(StudyError, match=r"cc.nrrd is a 2-D image of size \[5, 4\]"):
        study.read_image("cc.nrrd")
    monkeypatch.setenv("ITKBIOMECH_MAX_VOXELS", "1000")
    with pytest.raises(StudyError, match=r"labels.nrrd: its header claims \[20, 18, 16\] voxels .* "
                                         "ITKBIOMECH_MAX_VOXELS"):
        study.read_image("labels.nrrd")
    gz = tmp_path / "cut.nii.gz"
    itk.imwrite(itk.image_from_array(np.random.default_rng(0).random((8, 8, 8)).astype(np.float32)), str(gz))
    gz.write_bytes(gz.read_bytes()[:-40])
    with pytest.raises(StudyError, match="cut.nii.gz is truncated or corrupt"):
        study.read_image("cut.nii.gz")
