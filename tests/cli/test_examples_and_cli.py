"""Examples run as tests (so they never rot) and the CLI's JSON contract."""

import importlib.util
import json
from pathlib import Path

import meshio
import numpy as np
import pytest

from itkbiomech import cli
from itkbiomech.benchmarks.contact import benchmark_niftysim, run_contact_benchmark
from itkbiomech.errors import InputError

ROOT = Path(__file__).resolve().parents[2]


def _load_example(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "examples" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_gravity_sag_example(tmp_path):
    mod = _load_example("gravity_sag")
    sol, paths = mod.run(tmp_path, n=6, c1=150.0, progress=False)
    assert sol.converged
    m = meshio.read(paths["vtu"])
    # the file is in mm and carries the displacement for ParaView's Warp By Vector
    assert np.allclose(m.points / 1e3, sol.problem.mesh.nodes, atol=1e-9)
    assert np.allclose(m.point_data["displacement"] / 1e3, sol.displacement, atol=1e-9)
    # the base stays on the chest wall; the rest sags down (gravity -z)
    base = sol.problem.mesh.node_set("base")
    assert np.abs(sol.displacement[base]).max() == 0.0
    assert sol.displacement[:, 2].min() < -5e-3
    assert paths["png"].stat().st_size > 10_000
    # equilibrium: the chest wall holds the weight rho g V up (+z)
    weight = 1000.0 * 9.81 * sol.problem.mesh.element_volumes().sum()
    assert sol.reaction_forces[base, 2].sum() == pytest.approx(weight, rel=1e-6)


def test_verify_mechanics_json(capsys):
    rc = cli.main(["verify", "mechanics", "--json", "--case", "simple_shear_0.5", "--case", "patch_test"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0
    assert [c["name"] for c in out] == ["simple_shear_0.5", "patch_test"]
    for c in out:
        assert set(c) >= {"name", "reference", "computed", "rel_error", "dofs", "passed"}
        assert c["passed"] is True


def test_verify_human_table(capsys):
    rc = cli.main(["verify", "mechanics", "--case", "uniaxial_stretch_2"])
    out = capsys.readouterr().out
    assert rc == 0 and "uniaxial_stretch_2" in out and "PASS" in out


def test_unknown_case_is_an_error(capsys):
    assert cli.main(["verify", "mechanics", "--case", "nope"]) == 2
    assert "unknown mechanics verification cases ['nope']" in capsys.readouterr().err


def test_bench_case_selection_is_checked(capsys):
    assert cli.main(["bench", "drr", "--case", "plates"]) == 2
    assert "contact suite" in capsys.readouterr().err
    with pytest.raises(InputError, match="cases must be"):
        run_contact_benchmark(cases=("hertz",))

    with pytest.raises(InputError, match="rows must be"):
        benchmark_niftysim(rows=("float16_replica",))


def test_verify_contact_json(capsys):
    rc = cli.main(["verify", "contact", "--json", "--case", "tied_limits"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0 and out[0]["name"] == "tied_limits" and out[0]["passed"] is True


def test_phantom_compression_example(tmp_path):
    """Unloaded state with contact, then gravity and a rotating plate to 46 %:
    the unloaded state reproduces the imaged shape, the plate really compresses
    the phantom, and friction holds the base better than oil."""
    mod = _load_example("phantom_compression")
    res = mod.run(tmp_path, n=6, render=False, progress=False)
    st = res["unloaded"]
    assert st.converged and st.max_error < 5e-5
    assert st.mesh.nodes[:, 2].max() > mod.SEMI_AXES[2]      # taller without gravity
    for name in ("frictional", "frictionless"):
        sol = res[name]
        assert sol.converged
        top = sol.contact["top"]
        assert (top["status"] > 0).sum() >= 10 and top["pressure"].max() > 0
        # the apex is pushed down by more than a third of the unloaded height
        apex = np.argmax(st.mesh.nodes[:, 2])
        assert -sol.displacement[apex, 2] > 0.33 * st.mesh.nodes[apex, 2]
        assert (tmp_path / f"phantom_{name}.vtu").exists()
    base = st.mesh.node_set("base")
    slide = {k: np.linalg.norm(res[k].displacement[base, :2], axis=1).max() for k in ("frictional", "frictionless")}
    assert slide["frictional"] < slide["frictionless"]


def test_readme_tour_runs(tmp_path, monkeypatch):
    """The README's Python tour runs as written (only the output path moved)."""
    text = (ROOT / "README.md").read_text()
    code = text.split("```python")[1].split("```")[0]
    monkeypatch.chdir(tmp_path)
    ns = {}
    exec(compile(code, "README.md", "exec"), ns)
    sol = ns["solution"]
    assert sol.converged and (tmp_path / "sag.vtu").exists()
    # the chest wall carries the weight
    base = sol.problem.mesh.node_set("base")
    weight = 1000.0 * 9.81 * sol.problem.mesh.element_volumes().sum()
    assert sol.reaction_forces[base, 2].sum() == pytest.approx(weight, rel=1e-6)


def test_hybrid_fem_ffd_example(tmp_path):
    """FEM, FFD and FEM+FFD on the compressed digital pair (1.5 mm voxels; at
    2-3 mm the FFD stage degrades the FE prior, see the closing note of the
    transforms issue): every method beats no registration, the hybrid has
    the lowest vector error, and the transforms and the figure are written."""
    mod = _load_example("hybrid_fem_ffd")
    rows, paths = mod.run(tmp_path, spacing_mm=1.5, progress=False)
    by = {r["method"]: r for r in rows}
    assert set(by) == {"FEM", "FFD", "FEM+FFD"}
    for r in rows:
        assert r["tre_mean_mm"] < 1.0 and r["ncc"] > 0.9
    assert by["FEM+FFD"]["mean_mm"] < min(by["FEM"]["mean_mm"], by["FFD"]["mean_mm"])
    for name in ("FEM", "FFD", "FEM+FFD"):
        assert paths[name].stat().st_size > 1000
    assert paths["png"].stat().st_size > 20_000
    assert "FEM+FFD" in mod.format_table(rows)


def test_verify_transforms_json(capsys):
    rc = cli.main(["verify", "transforms", "--json", "--case", "pullback_inverse", "--case", "roundtrip_files"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0
    assert [r["name"] for r in out] == ["pullback_inverse", "roundtrip_files", "roundtrip_files_nifti"]
    assert all(r["passed"] for r in out)
    assert out[0]["details"]["inside_disagreements"] == 0


def test_verify_blockmatching_json(capsys):
    rc = cli.main(["verify", "blockmatching", "--json", "--case", "known_translation", "--case", "itk_agreement"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0
    assert [r["name"] for r in out] == ["known_translation", "itk_agreement"]
    assert all(r["passed"] for r in out)
    assert out[0]["computed"] < 0.1 and out[0]["details"]["valid"] > 1000
    assert out[1]["details"]["points"] >= 200


def test_phantom_xray_example(tmp_path):
    """The phantom's pseudo X-ray realigned to a noisy image at an unknown pose (1 mm pixels)."""
    mod = _load_example("phantom_xray")
    r = mod.run(tmp_path, pixel_mm=1.0, progress=None)
    assert r["converged"]
    assert np.allclose(r["offset_mm"], mod.TRUE_OFFSET_MM, atol=0.3)
    assert r["angle_error_deg"] < 0.3
    assert r["solid_before"]["dice"] < 0.7 < 0.95 < r["solid_after"]["dice"]
    assert r["solid_after"]["cent_mm"] < 0.3 < r["solid_before"]["cent_mm"]
    assert r["png"].stat().st_size > 20_000


def test_mri_to_mammogram_example(tmp_path):
    """Roll recovered by the FE sweep and yaw by NCC about the nipple (coarse phantom, three rolls)."""
    mod = _load_example("mri_to_mammogram")
    r = mod.run(tmp_path, voxel_mm=2.0, mesh_n=6, pixel_mm=1.0, rolls=(-30, -20, 0), c1_values=(200.0, 400.0),
                progress=None)
    res = r["result"]
    assert res["best"]["roll_deg"] == mod.TRUE_ROLL_DEG
    assert abs(res["best"]["yaw_deg"] - mod.TRUE_YAW_DEG) < 0.5
    # The thesis' story: each step cuts the tumour's projected surface distance.
    assert res["initial"]["smad_mm"] > r["after_yaw"]["smad_mm"] > res["best"]["smad_mm"]
    assert res["best"]["smad_mm"] < 1.0 < res["initial"]["smad_mm"]
    assert r["png"].stat().st_size > 20_000 and r["images_png"].stat().st_size > 20_000
    rec = mod.record(r)                                  # what --json writes for the docs' table
    assert list(rec["smad_mm"].values()) == [res["initial"]["smad_mm"], r["after_yaw"]["smad_mm"],
                                             res["best"]["smad_mm"]]
