"""Cross-solver validation: NiftySim's plate compression of a real breast (``validate niftysim``).

Needs ``../shared/data/breast_ct_compression`` (or ``$ITKBIOMECH_SHARED_DATA``);
skips with a message where it is absent (a clone outside the project; CI has it).
The like-for-like runs (NiftySim's mesh and linear tetrahedra, static and
explicit, each with exact and with NiftySim's float32 update coefficients)
take about forty minutes on 2 cores and run only with
``ITKBIOMECH_HEAVY=full`` (with the locking-free hexahedral run too); CI
runs the same check from NiftySim's state, about a minute.
"""

import json

import meshio
import numpy as np
import pytest

from itkbiomech.cli import main
from itkbiomech.errors import InputError
from itkbiomech.itk_adapters import read_image_array
from itkbiomech.mesh.io import read_niftysim_model
from itkbiomech.validation.niftysim import (
    LABEL_FILE,
    MODEL_FILE,
    RESULT_FILE,
    SETTINGS,
    _niftysim_displacement_at,
    _on_the_plates,
    format_niftysim_validation,
    niftysim_hex_problem,
    niftysim_state_check,
    run_niftysim_comparison,
)


def test_missing_data_folder_is_named(tmp_path):
    with pytest.raises(InputError, match="volmesh3-model.xml.*missing in"):
        run_niftysim_comparison(tmp_path)


def test_unknown_element_or_analysis_is_refused(tmp_path):
    with pytest.raises(InputError, match="elements must be"):
        run_niftysim_comparison(tmp_path, elements=("tet8",))
    with pytest.raises(InputError, match="analyses must be"):
        run_niftysim_comparison(tmp_path, analyses=("implicit",))
    with pytest.raises(InputError, match="coefficients must be"):
        run_niftysim_comparison(tmp_path, coefficients=("float16",))
    with pytest.raises(InputError, match="start must be one of"):
        run_niftysim_comparison(tmp_path, start="loaded")
    with pytest.raises(InputError, match="static runs only"):
        run_niftysim_comparison(tmp_path, start="niftysim", analyses=("static", "explicit"))


def test_niftysim_final_state_is_not_a_static_equilibrium(niftysim_data):
    """NiftySim's result, under its own model (tet4, its materials, gravity):
    the interior nodes are out of balance by tens of times their weight, and
    whole 40 mm regions by more than their weight, while the plates carry
    about 19 N each against a weight of 2.9 N. A static solution would give
    zero (``test_equilibrium_check_is_zero_at_a_static_solution...``). Half
    of the regions' imbalance is the springs that NiftySim's float32 update
    coefficients put on every node (``niftysim_roundoff_springs``)."""
    data = niftysim_data
    model = read_niftysim_model(data / MODEL_FILE)
    u = np.asarray(meshio.read(data / RESULT_FILE).point_data["displacements"], float) * 1e-3
    ck = niftysim_state_check(model, u)
    assert ck["load_N"] == pytest.approx(0.599 * 4.905, rel=1e-2)          # 599 cm^3 at 0.5 g
    assert ck["residual_to_load_median"] > 10.0
    assert ck["residual_to_load_block"] > 1.0
    assert min(ck["plate_forces_N"]) > 5 * ck["load_N"]
    # NiftySim's float32 displacements (mm) at dt = 1e-5 s resolve, at the
    # median node, accelerations of about the gravity load itself (4.9 m/s^2)
    assert 1.0 < ck["float32_acceleration_resolution_median_m_s2"] < 20.0
    assert ck["nodes_below_float32_gravity_resolution"] > 0.1
    # NiftySim's float32 update coefficients add springs to the reference
    # (B + C - 1 < 0 at most nodes) of the order of the weight at its
    # displacements; with them the regions' imbalance halves (measured
    # 1.64x -> 0.81x the weight)
    sc = ck["with_roundoff_springs"]
    assert sc["eps_mean"] < 0 and sc["eps_negative_fraction"] > 0.5
    assert 0.5 < sc["spring_force_to_load_median"] < 5.0
    assert sc["residual_to_load_block"] < 0.6 * ck["residual_to_load_block"]


def test_niftysim_state_is_near_an_equilibrium_of_the_float32_replica(niftysim_data, capsys):
    """The one-minute form of the like-for-like check (CI runs it; the full
    one, from rest, is the heavy test below). From NiftySim's final state
    with the full load, Newton finds the nearest equilibrium of NiftySim's
    model on its mesh and element (tet4) with the springs of NiftySim's
    float32 update coefficients. It lies within the issue's 2 mm (RMS) of
    NiftySim's nodes: measured 0.53 mm in 8 Newton iterations, the state the
    solve from rest reaches (0.53 mm). It must also close the plates to
    NiftySim's gap up to the penalty's penetration, and the plates must carry
    what NiftySim's state says its plates carry."""
    data = niftysim_data
    rc = main(["validate", "niftysim", "--json", "--data", str(data), "--element", "tet4",
               "--coefficients", "float32", "--start", "niftysim"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0
    (r,) = out["runs"]
    ns = out["niftysim"]
    assert (r["element"], r["analysis"], r["coefficients"], r["start"]) == ("tet4", "static", "float32", "niftysim")
    assert r["status"] == "converged" and r["load_steps"] == 1 and r["newton_iterations"] <= SETTINGS.max_iterations
    assert r["compared_nodes"] == ns["nodes"]
    assert r["rms_mm"] < 2.0
    assert r["max_penetration_mm"] < 1.0
    assert r["thickness_mm"] == pytest.approx(ns["thickness_mm"] + 2 * r["max_penetration_mm"], abs=0.5)
    for ours, theirs in zip(r["plate_forces_N"], ns["state_check"]["plate_forces_N"]):
        assert ours == pytest.approx(theirs, rel=0.25)
    # the text table names the start and carries the numbers

    row = format_niftysim_validation(out).splitlines()[-1].split()
    assert row[:4] == ["tet4", "static", "float32", "niftysim"]
    assert float(row[5]) == pytest.approx(r["rms_mm"], abs=0.005)


@pytest.mark.heavy
def test_niftysim_compression_like_for_like(niftysim_data, heavy_full, capsys, tmp_path):
    """NiftySim's model on its mesh and element (tet4), statically (Newton)
    and with NiftySim's own explicit scheme (central differences, its time
    step, damping, load curves and kinematic plates), each with exact update
    coefficients (the stated model) and with NiftySim's float32 ones (the
    springs B + C - 1 != 0 puts on every node), all from rest.

    About 40 minutes on 2 cores (an hour or more with hex8), so it runs only
    with ``ITKBIOMECH_HEAVY=full``; CI's reduced size is the one-minute
    check above (from NiftySim's state). CI once ran this test in full and
    took 37 minutes.

    With NiftySim's float32 coefficients both analyses meet the issue's
    bound, RMS < 2 mm to NiftySim's nodes. With the stated model they do not
    (measured 2026-12-17: static 7.8 mm, explicit 28.0 mm), and must not be
    expected to: NiftySim's result is the model plus its round-off springs.
    Every run must reproduce what the set-up fixes: the plate gap, no
    penetration beyond the penalty's, supports that carry next to nothing,
    and plate forces near those NiftySim's state implies.
    """
    if not heavy_full:
        pytest.skip("the like-for-like runs from rest take about 40 minutes on 2 cores: "
                    "ITKBIOMECH_HEAVY=full runs them (CI runs the check from NiftySim's state)")
    data = niftysim_data
    elements = ["tet4", "tet4-anp", "hex8"]
    argv = ["validate", "niftysim", "--json", "--data", str(data), "--out", str(tmp_path / "niftysim.json")]
    for e in elements:
        argv += ["--element", e]
    rc = main(argv)
    out = json.loads(capsys.readouterr().out)
    runs = {(r["element"], r["analysis"], r["coefficients"]): r for r in out["runs"]}
    failed = {k for k, r in runs.items() if r["status"] == "failed"}
    # the hex8 runs are reported, not required: measured 2026-12-17, the
    # stated model meets a limit point at 57.5 % of the travel, the run with
    # round-off springs stalls at 90 %. The locking-free tet4-anp run of the
    # stated model has not been tried (its standard-element stage is the
    # exact tet4 run, 594 s; then the continuation)
    assert failed <= {("hex8", "static", "exact"), ("hex8", "static", "float32"),
                      ("tet4-anp", "static", "exact")}, failed
    assert rc == (1 if failed else 0)
    expected = ([(e, "static", c) for e in elements for c in ("exact", "float32")]
                + [("tet4", "explicit", c) for c in ("exact", "float32")])
    assert sorted(runs) == sorted(expected)
    ns = out["niftysim"]
    assert ns["mean_displacement_mm"] == pytest.approx(17.4, abs=0.1)     # the data's README
    for key, r in runs.items():
        if key in failed:
            continue               # a hex8 run (above): reported, not required
        if key[0] not in ("tet4", "tet4-anp"):
            continue
        assert r["compared_nodes"] == ns["nodes"] and r["nodes_outside_niftysim_mesh"] == 0
        if key[1] == "static":
            # the plates close the breast to NiftySim's thickness (126.7 ->
            # 65.1 mm) up to the penalty's penetration
            assert r["thickness_mm"] == pytest.approx(ns["thickness_mm"] + 2 * r["max_penetration_mm"], abs=0.5)
            assert r["max_penetration_mm"] < 1.0
            # no load acts along x: x supports (exact run only) carry little
            assert r["x_anchor_reaction_N"] < 0.05 * min(r["plate_forces_N"])
        else:
            assert r["thickness_mm"] == pytest.approx(ns["thickness_mm"], abs=0.01)
            assert r["max_penetration_mm"] < 1e-6
        # the plates carry what NiftySim's state says its plates carry
        for ours, theirs in zip(r["plate_forces_N"], ns["state_check"]["plate_forces_N"]):
            assert ours == pytest.approx(theirs, rel=0.25), key
    # issue 3's bound, met by the replica of NiftySim's arithmetic
    for analysis in ("static", "explicit"):
        assert runs[("tet4", analysis, "float32")]["rms_mm"] < 2.0, analysis
    # the locking-free element on the same mesh, with the same springs:
    # farther from NiftySim than the like-for-like element (measured 1.58 mm
    # RMS against 0.53 mm)
    anp = runs[("tet4-anp", "static", "float32")]
    assert anp["status"] == "converged"
    assert runs[("tet4", "static", "float32")]["rms_mm"] < anp["rms_mm"] < 2.0
    # the stated model is farther from NiftySim's state than the replica
    for analysis in ("static", "explicit"):
        assert runs[("tet4", analysis, "exact")]["rms_mm"] > 2 * runs[("tet4", analysis, "float32")]["rms_mm"]
    for key in [("hex8", "static", c) for c in ("exact", "float32")]:
        if key in runs and key not in failed:
            hx = runs[key]
            assert hx["thickness_mm"] == pytest.approx(ns["thickness_mm"] + 2 * hx["max_penetration_mm"], abs=2.0)


def test_hex_mesh_of_the_label_image_matches_niftysims_breast(niftysim_data):
    """The locking-free run's mesh: the label image meshed at 3.3 mm has
    the tetrahedral mesh's volume (within 0.5 %), its chest-wall nodes on
    z = 0 (to the image's half voxel) held in z, no node beyond a plate, and
    every label takes its NiftySim material."""
    data = niftysim_data
    model = read_niftysim_model(data / MODEL_FILE)
    labels, grid = read_image_array(data / LABEL_FILE)
    prob = niftysim_hex_problem(model, labels, grid, element_mm=3.3)
    mesh = prob.mesh
    assert mesh.cell == "hexahedron" and prob.formulation == "mean_dilatation"
    v_tet = model.mesh.element_volumes().sum()
    assert mesh.element_volumes().sum() == pytest.approx(v_tet, rel=5e-3)
    base = prob.constraints[0].nodes
    assert base.size > 500 and np.abs(mesh.nodes[base, 2]).max() <= 0.5 * grid.spacing[2] * 1e-3 + 1e-12
    for plate in model.plates:
        gap = (mesh.nodes - np.asarray(plate.point)) @ np.asarray(plate.normal)
        assert gap.min() > -1e-12
    for L, mat in prob.materials.items():
        assert mat.c1 == pytest.approx(model.materials[L - 1].mu / 2)
    # NiftySim's final state carried onto these nodes (the start of
    # ``--start niftysim``): interpolated inside its mesh, extrapolated
    # linearly outside (nearest-node values inverted 73 elements), then put
    # on the plates where it ends behind them

    u_ref = np.asarray(meshio.read(data / RESULT_FILE).point_data["displacements"], float) * 1e-3
    u, outside = _niftysim_displacement_at(model, u_ref, mesh.nodes)
    assert 0 < outside < mesh.n_nodes // 4
    x = mesh.nodes + u
    assert mesh.inverted_elements(x).size == 0
    # points of NiftySim's own mesh come back exactly (linear interpolation)
    u_t, out_t = _niftysim_displacement_at(model, u_ref, model.mesh.nodes[::50])
    assert out_t == 0 and np.abs(u_t - u_ref[::50]).max() < 1e-9
    x_on = _on_the_plates(prob, x)
    for plate in model.plates:
        n = np.asarray(plate.normal)
        P = np.asarray(plate.point) + np.asarray(plate.displacement)
        assert ((x - P) @ n).min() < -1e-4             # behind the plate by more than 0.1 mm ...
        assert ((x_on - P) @ n).min() > -1e-12         # ... until put on it
    assert np.abs(x_on - x).max() < 2e-3
