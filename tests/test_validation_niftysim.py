"""Cross-solver validation: NiftySim's plate compression of a real breast (``validate niftysim``).

Needs ``../shared/data/breast_ct_compression`` (or ``$ITKBIOMECH_SHARED_DATA``);
skips with a message where it is absent (a clone outside the project, CI).
The like-for-like run (NiftySim's mesh and linear tetrahedra) takes about
ten minutes on 2 cores; ``ITKBIOMECH_HEAVY=full`` adds the locking-free
hexahedral run.
"""

import json

import numpy as np
import pytest

from conftest import shared_data_dir
from itkbiomech.errors import InputError
from itkbiomech.validation.niftysim import MODEL_FILE, run_niftysim_comparison


def niftysim_data():
    folder = shared_data_dir() / "breast_ct_compression"
    if not (folder / MODEL_FILE).is_file():
        pytest.skip(f"breast CT compression data not found in {folder} "
                    f"(set ITKBIOMECH_SHARED_DATA to the folder holding breast_ct_compression/)")
    return folder


def test_missing_data_folder_is_named(tmp_path):
    with pytest.raises(InputError, match="volmesh3-model.xml.*missing in"):
        run_niftysim_comparison(tmp_path)


def test_unknown_element_or_analysis_is_refused(tmp_path):
    with pytest.raises(InputError, match="elements must be"):
        run_niftysim_comparison(tmp_path, elements=("tet8",))
    with pytest.raises(InputError, match="analyses must be"):
        run_niftysim_comparison(tmp_path, analyses=("implicit",))


def test_niftysim_final_state_is_not_a_static_equilibrium():
    """NiftySim's result, under its own model (tet4, its materials, gravity):
    the interior nodes are out of balance by tens of times their weight, and
    whole 40 mm regions by more than their weight, while the plates carry
    about 19 N each against a weight of 2.9 N. A static solution would give
    zero (``test_equilibrium_check_is_zero_at_a_static_solution...``): the
    explicit run (mass damping 0.065 1/s over 1 s) ended in motion."""
    import meshio

    from itkbiomech.mesh.io import read_niftysim_model
    from itkbiomech.validation.niftysim import RESULT_FILE, niftysim_state_check

    data = niftysim_data()
    model = read_niftysim_model(data / MODEL_FILE)
    u = np.asarray(meshio.read(data / RESULT_FILE).point_data["displacements"], float) * 1e-3
    ck = niftysim_state_check(model, u)
    assert ck["load_N"] == pytest.approx(0.599 * 4.905, rel=1e-2)          # 599 cm^3 at 0.5 g
    assert ck["residual_to_load_median"] > 10.0
    assert ck["residual_to_load_block"] > 1.0
    assert min(ck["plate_forces_N"]) > 5 * ck["load_N"]


@pytest.mark.heavy
@pytest.mark.xfail(strict=True, reason=(
    "known (issue 3): measured 2026-12-16, tet4: RMS 7.8 mm after removing a 16.6 mm mean x offset "
    "(18.4 mm before), penetration 0.85 mm per plate (plain penalty, CN = 20 MPa/m); the two chest-wall "
    "x supports hold a 0.36 N couple against the rotation about z that NiftySim's body takes"))
def test_static_solve_reproduces_niftysim_compression(heavy_full, capsys):
    from itkbiomech.cli import main

    data = niftysim_data()
    elements = ["tet4", "hex8"] if heavy_full else ["tet4"]
    argv = ["validate", "niftysim", "--json", "--data", str(data), "--analysis", "static"]
    for e in elements:
        argv += ["--element", e]
    assert main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    runs = {r["element"]: r for r in out["runs"]}
    assert sorted(runs) == sorted(elements)
    ns = out["niftysim"]
    assert ns["mean_displacement_mm"] == pytest.approx(17.4, abs=0.1)     # the data's README
    tet = runs["tet4"]
    # The bound: like for like, the RMS nodal difference is below
    # 2 mm against a mean NiftySim displacement of 17.4 mm.
    assert tet["rms_mm"] < 2.0
    assert tet["compared_nodes"] == ns["nodes"] and tet["nodes_outside_niftysim_mesh"] == 0
    # the plates close the breast to NiftySim's thickness (126.7 -> 65.1 mm)
    # up to the penetration of the penalty contact
    assert tet["thickness_mm"] == pytest.approx(ns["thickness_mm"], abs=0.5)
    assert tet["max_penetration_mm"] < 0.2
    # the two x supports carry (next to) nothing: no load acts along x
    assert tet["x_anchor_reaction_N"] < 1e-3 * tet["plate_force_N"]
    if "hex8" in runs:
        hx = runs["hex8"]
        assert hx["thickness_mm"] == pytest.approx(ns["thickness_mm"], abs=0.5)
        assert np.isfinite(hx["rms_mm"]) and hx["rms_mm"] < 10.0


def test_hex_mesh_of_the_label_image_matches_niftysims_breast():
    """The locking-free run's mesh: the label image meshed at 3.3 mm has
    the tetrahedral mesh's volume (within 0.5 %), its chest-wall nodes on
    z = 0 (to the image's half voxel) held in z, no node beyond a plate, and
    every label takes its NiftySim material."""
    from itkbiomech.itk_adapters import read_image_array
    from itkbiomech.mesh.io import read_niftysim_model
    from itkbiomech.validation.niftysim import LABEL_FILE, niftysim_hex_problem

    data = niftysim_data()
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
