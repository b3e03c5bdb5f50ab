"""The self-diagnosing study: hidden effects must be found, named, fitted and shown to help.

The end-to-end cases generate a phantom study whose "measured" images hide
one effect (a finer truth mesh, MR-like texture, bias and Rician noise that
the model does not share), run :func:`itkbiomech.diagnosis.diagnose`, and
pass only if the top claimed cause is the hidden effect, the measured gain
is significant (p < 0.01, block matching on the warped images) and the
re-estimated parameter lands near the truth; with no effect nothing may be
claimed. CI runs the README's demo (hidden chest-wall sliding, the thesis'
chapter 4 finding), the no-effect case and chest-wall sliding in the
prone-to-supine phantom at the small size; ``ITKBIOMECH_HEAVY=full`` runs
every effect of both phantom kinds over two seeds and a combined case each.
"""

import dataclasses
import json
import os
from types import SimpleNamespace

import meshio
import numpy as np
import pytest
from scipy import optimize

import itkbiomech.diagnosis.candidates as candidates
import itkbiomech.diagnosis.run as run
import itkbiomech.studies.phantoms as phantoms
from itkbiomech.cli import main
from itkbiomech.diagnosis import DiagnosisSettings, diagnose
from itkbiomech.diagnosis.candidates import Candidate, _standard_errors, fit_candidate, with_joint_c1
from itkbiomech.diagnosis.evidence import independent_blocks
from itkbiomech.diagnosis.run import (
    _absorbed,
    _ComparisonMeshes,
    _discretisation_floor,
    _unclaimed_evidence,
    _with_force_floor,
    cannot_be_seen,
    plate_force_record,
)
from itkbiomech.errors import InputError, SolverError
from itkbiomech.itk_adapters import ImageGrid, image_from_array, read_image_array
from itkbiomech.mechanics import solve
from itkbiomech.mesh.generators import box_mesh
from itkbiomech.model import (
    ModelSpec,
    baseline_spec,
    build_problem,
    chest_wall_nodes,
    flat_planes,
    model_mesh,
    simulate,
    solver_settings,
    supports_beyond_plates,
    unloaded_warning,
    wall_signed_distance_mm,
)
from itkbiomech.report import _floor_sentence, _unexplained_sentence
from itkbiomech.studies.folder import ChestWall, Plate, plate_at_full_load
from itkbiomech.studies.phantoms import (
    BREAST_CT_FILE,
    EFFECTS,
    MUSCLE_MM,
    PLATE_EFFECTS,
    SEMI_AXES_MM,
    PhantomSpec,
    _targets,
    _truth_spec,
    generate_phantom,
    parse_effects,
    recorded_setup,
)
from itkbiomech.transform import map_points

FULL = os.environ.get("ITKBIOMECH_HEAVY", "") == "full"


def test_parse_effects():
    assert parse_effects("global_stiffness+plate_friction") == ("global_stiffness", "plate_friction")
    with pytest.raises(InputError, match="unknown effect"):
        parse_effects("gravity_wrong")
    with pytest.raises(InputError, match="cannot be combined"):
        parse_effects("none+anisotropy")
    with pytest.raises(InputError, match="twice"):
        parse_effects("anisotropy+anisotropy")


def test_generator_rejects_bad_requests(tmp_path):
    with pytest.raises(InputError, match="kind must be one of"):
        generate_phantom(tmp_path, PhantomSpec(kind="ribcage"))
    with pytest.raises(InputError, match="'plate_pose' needs plates"):
        generate_phantom(tmp_path, PhantomSpec(kind="chest-wall", effect="global_stiffness+plate_pose"))
    with pytest.raises(InputError, match="cannot be hidden in the chest-wall phantom"):
        generate_phantom(tmp_path, PhantomSpec(kind="chest-wall", effect="unloaded_reference"))
    with pytest.raises(InputError, match="size"):
        generate_phantom(tmp_path, PhantomSpec(size="huge"))
    for level in (0, 6, 2.5):
        with pytest.raises(InputError, match="compression levels 1-5"):
            generate_phantom(tmp_path, PhantomSpec(level=level))
    with pytest.raises(InputError, match="for kind 'chest-wall'"):
        generate_phantom(tmp_path, PhantomSpec(kind="chest-wall", level=2))


def _centre_gap(scan):
    """Gap (mm) between a device target's plates at full load, on the line through the lower plate's point
    along its normal (the body's centre line)."""
    (xt, nt), (xl, nl) = (plate_at_full_load(p) for p in scan.plates)
    return float((xt - xl) @ nt / (nl @ nt))


def test_compression_levels_are_the_thesis_ones():
    """Above the body's centre line the top plate closes the body's width w
    to w (1 - c), with c the thesis' AP levels 24, 29, 34, 37, 46 % and CC
    levels 27, 32, 37, 39, 49 % (or the size's default: small CC 32 %, full
    AP 37 % and CC 49 %), pivoting about a hinge 280 mm from that line."""
    lo, hi = np.array([0.0, -60.0, -38.0]), np.array([100.0, 60.0, 45.0])
    thesis = {"ap": (24, 29, 34, 37, 46), "cc": (27, 32, 37, 39, 49)}
    width = {"ap": 100.0, "cc": 83.0}
    for level in range(1, 6):
        for t in _targets("full", (lo, hi), level=level):
            assert _centre_gap(t) == pytest.approx(width[t.name] * (1 - thesis[t.name][level - 1] / 100))
            top = t.plates[0]
            centre = 0.5 * (lo + hi)
            arm = np.asarray(top.point_mm) - np.asarray(top.pivot_mm)
            assert np.linalg.norm(arm) == pytest.approx(280.0) and abs(arm @ top.normal) < 1e-9
            assert np.allclose(np.cross(np.asarray(top.point_mm) - centre, top.normal), 0.0)
    defaults = {t.name: 1 - _centre_gap(t) / width[t.name] for t in _targets("full", (lo, hi))}
    assert defaults == pytest.approx({"ap": 0.37, "cc": 0.49})
    # on the small phantom's own body (its rendered labels, cut flat at z = -38 mm)
    study, labels, grid = recorded_setup(PhantomSpec(size="small", level=2))
    zs = np.flatnonzero((labels > 0).any(axis=(1, 2)))          # labels are (z, y, x)
    body_h = (zs.max() - zs.min() + 1) * grid.spacing[2]
    assert body_h == pytest.approx(83.0, abs=1.0)
    assert _centre_gap(study.target("cc")) == pytest.approx(body_h * (1 - 0.32), abs=0.5)


def test_the_compression_twin_is_the_thesis_device():
    """No wall behind the body; each target's gravity towards the lower plate
    it rests on; AP (full size) on the flat back with the thesis' measured
    friction (mu 0.95) and no supports, CC on the flat side with oiled plates,
    the back held along x only and its central disc along y. The CC baseline
    on a 10 mm model: a stable equilibrium, nothing held beyond a plate, no
    node through a plate, the resting face on its plate, and supports that
    carry nothing along y (no load acts along y: plates tilt about y, gravity
    is along z) while the resting plate carries the weight and the top
    plate's push; the predictions move by under 0.7 mm (mean) when the mesh
    is refined to 8 mm (measured: 0.45 mm; with one node held along y
    instead of the disc, 1.2-2.2 mm between 10, 8 and 6 mm meshes)."""
    study = recorded_setup(PhantomSpec(size="full"))[0]
    assert study.chest_wall is None
    ap, cc = study.target("ap"), study.target("cc")
    assert ap.gravity == (-9.81, 0.0, 0.0) and cc.gravity == (0.0, 0.0, -9.81)
    assert study.source.gravity == cc.gravity and not study.source.loaded
    assert [p.rests for p in ap.plates] == [False, True] and [p.rests for p in cc.plates] == [False, True]
    assert (ap.contact, ap.mu, ap.ct_pa_per_m, ap.supports) == ("frictional", 0.95, 2.9e4, ())
    assert cc.contact == "frictionless" and cc.mu is None
    assert [(s.components, s.normal) for s in cc.supports] == [("x", (1.0, 0.0, 0.0)), ("y", (1.0, 0.0, 0.0))]
    assert baseline_spec(study).plate_law == "frictionless"          # the AP law is the scan's own
    with pytest.raises(InputError, match="needs a chest wall"):
        PhantomSpec(effect="chest_wall_sliding")

    study, lab, grid = recorded_setup(PhantomSpec(size="small", seed=1))
    mesh = model_mesh(lab, grid, 10.0, None, planes=flat_planes(study))
    spec = baseline_spec(study)
    assert supports_beyond_plates(mesh, spec, study) == []
    prob = build_problem(mesh, spec, study.target("cc"), None)
    sol = solve(prob, n_steps=6, settings=solver_settings(check_stability=True))
    assert sol.negative_eigenvalues == 0
    x = sol.positions
    for plate in (c.master for c in prob.contacts):
        _, _, gap, _ = plate.project(x, 1.0)
        assert gap.min() > -0.5e-3                                    # penalty: less than 0.5 mm through
    held_x = prob.constraints[0].nodes
    assert np.all(np.abs(x[held_x, 0]) < 1e-12) and len(held_x) > 20
    lower = prob.contacts[1].master
    assert lower.project(x, 1.0)[2].min() < 0.3e-3                    # the flat side still on its plate
    weight = sum(float(np.sum(mesh.element_volumes()[mesh.element_labels == lab_]) * 1000.0 * 9.81)
                 for lab_ in np.unique(mesh.element_labels))
    f_plate = sol.contact_forces.sum(axis=0)
    f_support = sol.reaction_forces.sum(axis=0)
    assert abs(f_support[1]) < 1e-3 * np.linalg.norm(f_plate)
    assert f_plate[2] + f_support[2] == pytest.approx(weight, rel=0.02)
    # mesh convergence of the predictions inside the body
    a = np.array(SEMI_AXES_MM)
    pts = np.mgrid[5:95:6, -50:50:6, -32:40:6].reshape(3, -1).T.astype(float)
    pts = pts[np.sum((pts / a) ** 2, axis=1) < 0.85]
    fine = model_mesh(lab, grid, 8.0, None, planes=flat_planes(study))
    x8 = simulate(fine, spec, study, study.target("cc"))
    moved = np.linalg.norm(map_points(fine, x8, pts, outside="nearest") - map_points(mesh, x, pts, outside="nearest"),
                           axis=1)
    assert moved.mean() < 0.7, moved.mean()


def test_a_truth_without_solution_is_the_generators_error(tmp_path, monkeypatch):
    """A hidden truth the FE solve cannot reach names the seed and writes no study."""
    def no_equilibrium(*args, **kwargs):
        raise SolverError("Newton failed at load step 9 (load factor 0.9757)")

    monkeypatch.setattr(phantoms, "simulate", no_equilibrium)
    with pytest.raises(SolverError, match=r"compression anisotropy seed 2: the truth has no solution for target "
                                          r"'cc' on the 7.0 mm truth mesh \(Newton failed"):
        generate_phantom(tmp_path / "s", PhantomSpec(effect="anisotropy", seed=2))
    assert not (tmp_path / "s" / "study.toml").exists()


def test_soft_chest_wall_truths_stay_below_the_supine_limit_point(tmp_path):
    """The chest-wall kind's prior is 300 Pa; a truth softer than about x0.6
    sags 80 mm in the supine scan and its load meets a limit point (measured
    on seed 1's anatomy: x0.46 failed at 81 % of gravity, x0.556 at 97.5 %).
    Softer draws there are x1/1.6-1/1.4; stiffer ones, and both directions
    of the compression kind, x1.6-2.2. Seed 1 drew x0.46 before and failed;
    now its truth solves."""
    for kind, soft in (("compression", (1 / 2.2, 1 / 1.6)), ("chest-wall", (1 / 1.6, 1 / 1.4))):
        study = recorded_setup(PhantomSpec(kind=kind, seed=0))[0]
        factors = [_truth_spec(("global_stiffness",), np.random.default_rng(s), study, kind)[1]["c1_factor"]
                   for s in range(40)]
        lo = [f for f in factors if f < 1]
        hi = [f for f in factors if f > 1]
        assert lo and hi, kind
        assert soft[0] <= min(lo) and max(lo) <= soft[1], (kind, lo)
        assert 1.6 <= min(hi) and max(hi) <= 2.2, (kind, hi)
        assert baseline_spec(study).c1_of(1) == pytest.approx(300.0 if kind == "chest-wall" else 1000.0)
    _, truth = generate_phantom(tmp_path / "cw", PhantomSpec(kind="chest-wall", effect="global_stiffness",
                                                             seed=1))
    assert 1 / 1.6 <= truth.parameters["c1_factor"] <= 1 / 1.4


def test_independent_blocks_do_not_overlap():
    block = np.array([10.0, 10.0, 10.0])
    g = np.stack(np.meshgrid(*[np.arange(6) * 5.0] * 3, indexing="ij"), -1).reshape(-1, 3) + 3.0
    keep = independent_blocks(g, block)
    c = g[keep]
    assert keep.sum() == 27
    d = np.abs(c[:, None, :] - c[None, :, :]).max(axis=-1)
    np.fill_diagonal(d, np.inf)
    assert d.min() >= 10.0          # no two kept blocks share a voxel


def test_standard_errors_match_ordinary_least_squares():
    """On a linear model the fit's standard errors are the textbook OLS ones, inflated for overlapping blocks."""
    rng = np.random.default_rng(0)
    X = rng.normal(size=(300, 2))
    y = X @ np.array([1.5, -0.7]) + rng.normal(scale=0.3, size=300)
    r = optimize.least_squares(lambda b: X @ b - y, np.zeros(2), jac=lambda b: X)
    resid = X @ r.x - y
    ols = np.sqrt(np.diag(resid @ resid / (300 - 2) * np.linalg.inv(X.T @ X)))
    # 100 correspondences (3 rows each); all independent, then one in four
    every = [SimpleNamespace(independent=np.ones(100, bool))]
    quarter = [SimpleNamespace(independent=np.arange(100) % 4 == 0)]
    rows = [np.ones(100, bool)]
    np.testing.assert_allclose(_standard_errors(r, every, rows), ols, rtol=1e-10)
    np.testing.assert_allclose(_standard_errors(r, quarter, rows), 2.0 * ols, rtol=1e-10)


def test_a_trial_point_without_solution_is_a_rejected_step(monkeypatch):
    """The fit survives FE solves that fail at trial points (too soft to solve here) and ends at the truth."""
    def simulate(mesh, spec, study, target, *, warm=None, n_steps=6, details=None, check_stability=None):
        c = spec.c1_of(1) / 1000.0
        if c < 0.45:
            raise SolverError(f"no equilibrium at C1 x{c:.3f}")
        return np.full((4, 3), 1.0 / c ** 2)     # strongly nonlinear: Gauss-Newton overshoots

    class Corr:
        target = "t"
        independent = np.ones(4, bool)

        def __len__(self):
            return 4

        def residuals(self, mesh, x):
            return x - 4.0                        # the truth: C1 x0.5

    monkeypatch.setattr(candidates, "simulate", simulate)
    spec = ModelSpec(c1=((1, 1000.0),), density=((1, 1000.0),))
    c = Candidate("global_stiffness", ("log_c1_factor",), (0.0,), (np.log(0.2),), (np.log(5.0),), (0.1,))
    study = SimpleNamespace(targets=[SimpleNamespace(name="t")])
    fit = fit_candidate(c, spec, None, study, [Corr()], {}, max_nfev=12, jacobian="finite-difference")
    assert fit.error is None, fit.error
    assert any(e["failed"] for e in fit.evaluations), fit.evaluations       # it did step into the gap
    assert fit.parameters["c1_factor"] == pytest.approx(0.5, rel=0.02)
    assert fit.unloaded == {}                     # no unloaded state in this model
    # a start without solution is still a failed fit, with its message
    bad = fit_candidate(c, spec, None, study, [Corr()], {}, x0=[np.log(0.3)], jacobian="finite-difference")
    assert bad.error is not None and "no equilibrium" in bad.error


def test_parameter_intervals_widen_to_the_discretisation_floor():
    """An insensitive parameter (mu of sticking plates) is reported as not identifiable, however small its SE."""
    c = Candidate("plate_friction", ("mu", "log10_ct"), (0.8, 5.0), (0.0, 3.5), (1.5, 6.7), (0.15, 0.2))
    # mu moves the predictions 0.06 mm per unit, CT 1.2 mm per decade; floor 0.3 mm
    u = c.uncertainty([0.86, 6.0], se=[0.066, 0.05], sensitivity=[0.06, 1.2], resolution_mm=0.3)
    assert u["mu"]["interval"] == [0.0, 1.5] and not u["mu"]["identifiable"]
    np.testing.assert_allclose(u["ct_pa_per_m"]["interval"], [10 ** 5.75, 10 ** 6.25])
    assert u["ct_pa_per_m"]["identifiable"]
    # a well-resolved stiffness: the statistical interval wins (1.96 x 0.05 > 0.3 / 10)
    g = Candidate("global_stiffness", ("log_c1_factor",), (0.0,), (np.log(0.2),), (np.log(5.0),), (0.1,))
    v = g.uncertainty([np.log(0.5)], se=[0.05], sensitivity=[10.0], resolution_mm=0.3)["c1_factor"]
    np.testing.assert_allclose(v["interval"], 0.5 * np.exp([-0.098, 0.098]))
    assert v["identifiable"]


def test_a_gain_taken_over_by_a_later_cause_is_reported():
    """A candidate claimable in round 1 but not after the claimed cause joined is 'explained by' that cause."""
    rounds = [{"round": 1, "candidates": [{"effect": "global_stiffness", "gain_mm": 7.1, "p_value": 0.0,
                                           "claimable": True},
                                          {"effect": "plate_friction", "gain_mm": 1.6, "p_value": 0.0,
                                           "claimable": True},
                                          {"effect": "plate_pose", "gain_mm": 0.02, "p_value": 0.3,
                                           "claimable": False}]},
              {"round": 2, "candidates": [{"effect": "plate_friction", "gain_mm": -0.16, "p_value": 1.0,
                                           "claimable": False},
                                          {"effect": "plate_pose", "gain_mm": 0.01, "p_value": 0.4,
                                           "claimable": False}]}]
    causes = [{"effect": "global_stiffness", "claimed": True, "round": 1}]
    by, text = _absorbed(rounds[1]["candidates"][0], rounds, causes)
    assert by == ["global_stiffness"] and "1.60 mm in round 1" in text and "-0.16 mm" in text
    assert _absorbed(rounds[1]["candidates"][1], rounds, causes) == ([], None)


def test_model_spec_extensions_return_new_models():
    s = ModelSpec(c1=((1, 1000.0), (2, 1000.0)), density=((1, 1000.0), (2, 1000.0)))
    t = s.scaled_c1(2.0).with_friction(0.7).with_tied_chest_wall(3e4).with_unloading()
    assert s.c1_of(1) == 1000.0 and s.plate_law == "frictionless" and not s.loaded
    assert t.c1_of(2) == 2000.0 and t.plate_mu == 0.7 and t.chest_wall == "tied" and t.loaded
    with pytest.raises(InputError, match="label 7"):
        s.with_c1({7: 10.0})
    with pytest.raises(InputError, match="positive"):
        s.with_c1({1: -1.0})


def test_an_ogden_model_keeps_the_small_strain_stiffness():
    """material_law: every tissue a one-term Ogden law whose initial shear modulus is 2 C1."""
    from itkbiomech.model.problem import _materials

    s = ModelSpec(c1=((1, 1000.0), (2, 3000.0)), density=((1, 1000.0), (2, 1000.0))).with_material_law(5.5)
    mats = _materials(s)
    assert [mats[k].law for k in (1, 2)] == ["ogden", "ogden"]
    assert [mats[k].mu for k in (1, 2)] == pytest.approx([2000.0, 6000.0])
    assert s.describe()["ogden_alpha"] == 5.5
    with pytest.raises(InputError, match="not supported"):
        _materials(s.with_fibre((1, 0, 0), 2.0))
    with pytest.raises(InputError, match="positive"):
        s.with_material_law(-1.0)
    with pytest.raises(InputError, match="cannot be combined"):
        parse_effects("anisotropy+material_law")


def test_joint_c1_refit_scales_the_bulk_before_the_inclusions():
    """The joint candidate's last parameter scales every C1; the inclusions are set relative to the new bulk."""
    s = ModelSpec(c1=((1, 1000.0), (2, 1000.0), (3, 1000.0)), density=((1, 1e3), (2, 1e3), (3, 1e3)))
    inc = Candidate("inclusion_stiffness", ("log_c1_factor_2", "log_c1_factor_3"), (0.0, 0.0), (-3.0, -3.0),
                    (3.0, 3.0), (0.15, 0.15), options=(("bulk", 1),), warm=True)
    j = with_joint_c1(inc)
    assert j.names[-1] == "log_c1_rescale" and len(j.x0) == len(j.lower) == len(j.upper) == len(j.step) == 3
    t = j.apply(s, [np.log(4.0), np.log(0.25), np.log(0.8)])
    assert [t.c1_of(k) for k in (1, 2, 3)] == pytest.approx([800.0, 3200.0, 200.0])
    assert j.physical([np.log(4.0), np.log(0.25), np.log(0.8)]) == pytest.approx(
        {"c1_factor_2": 4.0, "c1_factor_3": 0.25, "c1_rescale": 0.8})
    assert set(j.uncertainty([0.0, 0.0, 0.0], [0.1] * 3, [5.0] * 3, 0.3)) == {"c1_factor_2", "c1_factor_3",
                                                                              "c1_rescale"}
    # a screened candidate keeps its screening points, at the current C1
    law = with_joint_c1(Candidate("material_law", ("ogden_alpha",), (2.0,), (0.5,), (12.0,), (0.2,), warm=True,
                                  sweep=((5.5,),)))
    assert law.sweep == ((5.5, 0.0),)
    m = law.apply(s, law.sweep[0])
    assert m.ogden_alpha == 5.5 and m.c1_of(1) == pytest.approx(1000.0)


def test_model_mesh_puts_the_back_face_on_the_chest_wall():
    grid = ImageGrid((20, 10, 10), np.full(3, 2.0), np.array([-9.0, -9.0, -9.0]), np.eye(3))
    lab = np.zeros((10, 10, 20), np.uint8)
    lab[2:8, 2:8, 5:15] = 1                          # x from 0 to 20 mm
    wall = ChestWall("fixed", (0.0, 0.0, 0.0), (1.0, 0.0, 0.0))
    mesh = model_mesh(lab, grid, 4.0, wall)
    nodes = chest_wall_nodes(mesh, wall)
    assert np.allclose(mesh.nodes[nodes, 0], 0.0)
    assert len(nodes) == 16                          # the 4 x 4 node grid of the 12 x 12 mm back face
    lab[2:8, 2:8, 3] = 1                             # tissue behind the wall
    with pytest.raises(InputError, match="behind the chest-wall plane"):
        model_mesh(lab, grid, 4.0, wall)


def test_the_plate_force_shows_the_stiffness_that_the_images_cannot(tmp_path):
    """A C1 x1.96 (seed 3) in the CC compression: the plates prescribe the
    deformation, so C1 acts through gravity alone and the images barely show
    it (at C1 x2 the 10 mm model's predictions move by about the claim
    threshold; measured: 0.55 against 0.46 mm, nothing claimed). The recorded
    top-plate force (the truth's, with a 2 % load cell) is more than twice the
    recorded model's. Taken affine in C1 (the model solved at C1 and at 2 C1:
    gravity takes a part off the top plate's force that does not scale with
    C1), it asks for C1 within 10 % of the truth's factor; the plain ratio
    of the forces errs high. The forces balance: the lower plate carries the
    weight and the top plate's vertical push (the supports hold x and y
    only). The evidence says why a cause cannot be seen, and what the force
    says."""
    study, truth = generate_phantom(tmp_path / "s", PhantomSpec(effect="global_stiffness", seed=3))
    cc = study.target("cc")
    top, lower = cc.plates
    exact = json.loads((tmp_path / "s" / "truth" / "truth.json").read_text())["truth_plate_forces_n"]["cc"]
    assert lower.force_n is None and top.force_sd_n == pytest.approx(0.02 * exact[0])
    assert abs(top.force_n / exact[0] - 1) < 0.08                               # within 4 sd of the load cell
    mesh = model_mesh(*recorded_setup(PhantomSpec(seed=3))[1:], 10.0, None, planes=flat_planes(study))
    d, d2 = {}, {}
    simulate(mesh, baseline_spec(study), study, cc, details=d)
    simulate(mesh, baseline_spec(study).scaled_c1(2.0), study, cc, details=d2)
    weight = float(mesh.element_volumes().sum() * 1000.0 * 9.81)
    n_top = plate_at_full_load(top)[1]
    assert d["plate_forces_n"][1] == pytest.approx(weight + d["plate_forces_n"][0] * abs(n_top[2]), rel=0.01)
    rec = plate_force_record(cc, d["plate_forces_n"], d2["plate_forces_n"])
    assert [(r["target"], r["plate"]) for r in rec] == [("cc", 0)]
    assert rec[0]["c1_factor"] == pytest.approx(truth.parameters["c1_factor"], rel=0.1)
    ratio = plate_force_record(cc, d["plate_forces_n"])[0]["c1_factor"]
    assert ratio == pytest.approx(top.force_n / d["plate_forces_n"][0])
    assert ratio > 1.1 * truth.parameters["c1_factor"]              # gravity's share: the ratio errs high
    forces = _with_force_floor(rec, {"cc": [1.05 * rec[0]["model_n"], 0.0]})
    assert forces[0]["discretisation_n"] == pytest.approx(0.05 * rec[0]["model_n"])
    assert forces[0]["z"] < -10
    reach = {"log_c1_factor": {"change": "C1 x2", "mm": 0.3}}
    entry = {"effect": "global_stiffness", "gain_mm": 0.0, "p_value": 0.5, "visible": False, "reach": reach}
    text = _unclaimed_evidence(entry, 0.46, study, forces)
    assert ("it cannot be seen here: C1 x2 moves the predicted correspondences by 0.30 mm on average, under the "
            "0.46 mm claim threshold (the plates prescribe the deformation, so the tissue's stiffness acts through "
            "gravity alone)") in text
    assert f"which asks for C1 x{forces[0]['c1_factor']:.3g}" in text
    no_force = dataclasses.replace(study, targets=(dataclasses.replace(
        cc, plates=tuple(dataclasses.replace(p, force_n=None, force_sd_n=None) for p in cc.plates)),))
    assert "a measured plate force would show it" in _unclaimed_evidence(entry, 0.46, no_force, [])
    assert "plate force" not in _unclaimed_evidence({**entry, "visible": True}, 0.46, study, [])
    probe = {"probe": {"change": "unloaded state", "mm": 0.06}}
    assert "the sag the unloaded state removes is in every scan" in cannot_be_seen("unloaded_reference", probe, 0.46,
                                                                                    study)


def test_an_unexplained_residual_is_said_so():
    """The final model's error against the floors: within min_gain_mm of them the data are explained;
    within the model mesh's own error (the floor's move extrapolated for an error falling with h^2:
    0.4 mm from 10 to 8 mm is 1.11 mm) a finer model would tell; beyond it (another solver's study left
    1.3-1.6 mm against 0.4-0.9 mm floors) it is an unexplained residual, with where it lies."""
    rng = np.random.default_rng(0)
    n = 400
    src = rng.uniform(0, 50, (n, 3))
    corr = [SimpleNamespace(target="cc", source_mm=src, target_mm=src + 1.0, wall_distance_mm=np.full(n, np.inf),
                            label=np.where(np.arange(n) < 300, 1, 4), independent=np.ones(n, bool))]
    err = np.zeros((n, 3))
    err[:, 0] = np.where(np.arange(n) < 300, 1.4, 2.2)                  # 1.6 mm mean, larger in label 4
    base = SimpleNamespace(correspondences=corr, noise_floor_mm=0.1,
                           discretisation={"mean_mm": 0.4, "element_mm": 10.0, "compared_element_mm": 8.0})
    settings = DiagnosisSettings()

    def unexplained(scale):
        return run._unexplained(settings, base, SimpleNamespace(steps=[{"name": "baseline",
                                                                         "residuals": {"cc": scale * err}}],
                                                                  rounds=[]))

    un = unexplained(1.0)
    assert un["mean_mm"] == pytest.approx(1.6) and un["floor_mm"] == pytest.approx(np.hypot(0.1, 0.4))
    assert un["mesh_error_mm"] == pytest.approx(0.4 / 0.36)
    assert un["verdict"] == "unexplained" and not un["explained"]
    assert un["regional"]["by_label"]["4"]["mean_mm"] == pytest.approx(2.2)
    text = _unexplained_sentence(un)
    assert text.startswith("**Unexplained residual**: the baseline model misses the data by 1.60 mm on average, "
                           "1.19 mm above the noise and discretisation floors (0.41 mm combined), more than the "
                           "model mesh's own error extrapolated to a fine mesh (1.11 mm)")
    assert "label 4 2.20 mm (n = 100), label 1 1.40 mm (n = 300)" in text
    assert unexplained(1.0 / 1.6)["verdict"] == "mesh"                  # 1.0 mm: within 1.12 + 0.15
    assert "a finer model would tell" in _unexplained_sentence(unexplained(1.0 / 1.6))
    assert unexplained(0.5 / 1.6)["verdict"] == "explained"


def test_plates_that_pass_held_chest_wall_nodes_are_reported():
    """The old compression set-up, built by hand: the whole back held on a
    wall at x = 0 and plates normal to y closing to 42 mm from the midline
    (30 % of 120 mm plus the 8 mm clearance) while the back's rim reaches
    60 mm: held nodes lie up to 18 mm beyond each plate. A tied wall holds
    nothing; the rebuilt twin (no wall) nothing either."""
    study, lab, grid = recorded_setup(PhantomSpec(kind="compression", seed=3))
    wall = ChestWall("fixed", (0.0, 0.0, 0.0), (1.0, 0.0, 0.0))
    stop_mm = SEMI_AXES_MM[1] + 8.0 - (0.5 * 0.30 * 2 * SEMI_AXES_MM[1] + 8.0)
    travel = 0.5 * 0.30 * 2 * SEMI_AXES_MM[1] + 8.0
    plates = (Plate((50.0, 68.0, 0.0), (0.0, -1.0, 0.0), (0.0, -travel, 0.0)),
              Plate((50.0, -68.0, 0.0), (0.0, 1.0, 0.0), (0.0, travel, 0.0)))
    old = dataclasses.replace(study, chest_wall=wall,
                              targets=(dataclasses.replace(study.targets[0], name="ap", plates=plates, supports=()),))
    mesh = model_mesh(lab, grid, 10.0, wall)
    spec = baseline_spec(old)
    found = supports_beyond_plates(mesh, spec, old)
    assert [(b["target"], b["plate"]) for b in found] == [("ap", 0), ("ap", 1)]
    y = mesh.nodes[chest_wall_nodes(mesh, wall), 1] * 1e3
    for b, side in zip(found, (1.0, -1.0)):
        assert b["max_depth_mm"] == pytest.approx(SEMI_AXES_MM[1] - stop_mm, abs=0.5)
        assert b["nodes"] == int(np.count_nonzero(side * y > stop_mm + 1.0))
    assert supports_beyond_plates(mesh, spec.with_tied_chest_wall(30e3), old) == []
    assert supports_beyond_plates(mesh, baseline_spec(study), study) == []


def test_discretisation_floor_falls_back_to_a_coarser_mesh(monkeypatch):
    """A refined mesh whose solve fails does not end the diagnosis: the floor
    is measured on the coarsened mesh (here a synthetic prediction 0.5 mm off
    the model's, which linear interpolation reproduces exactly), and where no
    mesh converges it is reported as not measured, with the failures kept."""
    refined = box_mesh((4, 4, 4), (0.04, 0.04, 0.04))
    coarsened = box_mesh((2, 2, 2), (0.04, 0.04, 0.04))
    src = np.random.default_rng(0).uniform(5.0, 35.0, (50, 3))
    d_model, d_other = np.array([1.0, 0.0, 0.0]), np.array([1.0, 0.3, 0.4])     # mm
    corr = [SimpleNamespace(target="ap", source_mm=src, target_mm=src + 2.0)]
    residuals = {"ap": src + d_model - (src + 2.0)}
    study = SimpleNamespace(target=lambda name: name)
    failing = {id(refined)}

    def fake_simulate(mesh, spec, study, target, **kw):
        if id(mesh) in failing:
            raise SolverError("Newton failed at load factor 0.89")
        return mesh.nodes + (d_other * 1e-3)[None, :]

    monkeypatch.setattr(run, "simulate", fake_simulate)
    checks = [("refined", 3.5, lambda: refined), ("coarsened", 7.0, lambda: coarsened)]
    warnings = []
    floor = _discretisation_floor(None, study, corr, residuals, checks, 5.0, warnings)
    assert floor["comparison"] == "coarsened" and floor["compared_element_mm"] == 7.0
    assert floor["mean_mm"] == pytest.approx(0.5, abs=1e-9) and floor["n"] == 50
    assert [f["comparison"] for f in floor["failed"]] == ["refined"] and "0.89" in floor["failed"][0]["error"]
    assert len(warnings) == 1 and "refined 3.5 mm mesh failed" in warnings[0]

    # a comparison mesh that cannot be built (a rib surface cutting coarse elements) is skipped the same way
    def cannot_build():
        raise InputError("the surface cuts the back elements")

    cut = [("coarsened", 14.0, cannot_build)]
    after_cut = _discretisation_floor(None, study, corr, residuals, cut + checks[1:2], 5.0, [])
    assert after_cut["compared_element_mm"] == 7.0 and after_cut["failed"][0]["compared_element_mm"] == 14.0
    assert _discretisation_floor(None, study, corr, residuals, cut, 5.0, [])["failed"][0]["error"] == \
        "the surface cuts the back elements"
    assert "coarsened" in _floor_sentence(floor)

    failing.add(id(coarsened))
    floor = _discretisation_floor(None, study, corr, residuals, checks, 5.0, warnings)
    assert floor["mean_mm"] is None and len(floor["failed"]) == 2 and len(warnings) == 3
    assert "not measured" in _floor_sentence(floor)

    # the comparison edges are whole voxel blocks: 2 mm voxels, 10 mm elements -> 8 mm and 14 mm
    grid = ImageGrid((10, 10, 10), np.full(3, 2.0), np.zeros(3), np.eye(3))
    assert _ComparisonMeshes(None, grid, None, 10.0)._edges == {"refined": 8.0, "coarsened": 14.0}


def test_diagnose_refuses_a_broken_study(tmp_path, capsys):
    (tmp_path / "s").mkdir()
    (tmp_path / "s" / "study.toml").write_text(
        '[study]\nname = "x"\n[source]\nimage = "missing.nii.gz"\nlabels = "l.nii.gz"\n'
        '[tissues.bulk]\nlabel = 1\nc1 = 100.0\n[[targets]]\nname = "t"\nimage = "t.nii.gz"\n')
    assert main(["diagnose", str(tmp_path / "s"), "--out", str(tmp_path / "d")]) == 2
    assert "missing file" in capsys.readouterr().err
    assert main(["diagnose", str(tmp_path / "s"), "--out", str(tmp_path / "d"), "--fit-evaluations", "0"]) == 2
    assert "argument --fit-evaluations: must be at least 1, got 0" in capsys.readouterr().err
    assert main(["phantom", "--kind", "compression", "--wall", "ribs", "--out", str(tmp_path / "p")]) == 2
    assert "'ribs' for the chest-wall kind" in capsys.readouterr().err
    assert main(["phantom", "--anatomy", "breast-ct", "--out", str(tmp_path / "p")]) == 2
    assert "breast-ct anatomy is for the chest-wall kind" in capsys.readouterr().err
    assert main(["phantom", "--kind", "chest-wall", "--anatomy", "breast-ct", "--data", str(tmp_path),
                 "--out", str(tmp_path / "p")]) == 2
    assert "needs UncompressedBreast3_resampled.nrrd" in capsys.readouterr().err
    assert not (tmp_path / "p").exists()


FULL_CASES = ([("compression", e, s) for e in EFFECTS if e not in ("material_law", "chest_wall_sliding")
               for s in (1, 2)]
              + [("compression", "material_law", 1)]
              + [("compression", "global_stiffness+plate_friction", 4),
                 ("compression", "global_stiffness+inclusion_stiffness", 4)]
              + [("chest-wall", e, s) for e in EFFECTS if e not in PLATE_EFFECTS + ("unloaded_reference", "material_law")
                 for s in (1, 2)]
              + [("chest-wall", "material_law", 1)]
              + [("chest-wall", "chest_wall_sliding+inclusion_stiffness", 4)]
              # the chest-wall phantom on its curved rib surface ("kind/wall")
              + [("chest-wall/ribs", "none", 1), ("chest-wall/ribs", "chest_wall_sliding", 1)]
              # the real breast CT on its chest wall ("kind/anatomy"; skipped without shared/data)
              + [("chest-wall/breast-ct", e, s) for e in ("none", "chest_wall_sliding") for s in (1, 2)]
              + [("chest-wall/breast-ct", e, 1) for e in ("global_stiffness", "inclusion_stiffness", "anisotropy")])


# Pairs the small phantom cannot separate, and the diagnosis must say so: one AP
# compression; the fitted C1 (x2.24 against the truth's x2.07) leaves the
# frictional plates -0.16 mm to gain, though friction alone removed 1.61 mm.
CONFOUNDED = {("compression", "global_stiffness+plate_friction", 4): ("global_stiffness", "plate_friction"),
              # one compression level: a stiffening law and a stiffer tissue are nearly one model (round 1:
              # C1 x1.46 gains 3.94 mm, Ogden alpha 5.46 against the truth's 5.21 gains 3.90 mm; after
              # the C1 claim the law gains nothing)
              ("compression", "material_law", 1): ("global_stiffness", "material_law")}


def _near_truth(effect, params, truth, uncertainty=None):
    """The re-estimated parameter of ``effect`` against the generator's truth.

    A parameter the diagnosis itself calls not identifiable (mu of plates
    that mostly stick) must instead hold the truth inside its interval."""
    if effect == "global_stiffness":
        return abs(np.log(params["c1_factor"] / truth["c1_factor"])) < np.log(1.3)
    if effect == "chest_wall_sliding":
        return abs(np.log10(params["ct_pa_per_m"] / truth["chest_wall_ct_pa_per_m"])) < 0.5
    if effect == "plate_friction":
        mu = uncertainty.get("mu") if uncertainty else None
        if mu is not None and not mu["identifiable"]:
            mu_ok = mu["interval"][0] <= truth["plate_mu"] <= mu["interval"][1]
        else:
            mu_ok = abs(params["mu"] - truth["plate_mu"]) < 0.3
        return mu_ok and abs(np.log10(params["ct_pa_per_m"] / truth["plate_ct_pa_per_m"])) < 0.5
    if effect == "plate_pose":
        # the drawn yaw: the truth's largest rotation component, of each target's first plate
        for target, rot in truth["plate_rotation_deg"].items():
            axis = int(np.argmax(np.abs(rot)))
            if abs(params[f"{target}:rot_{'xyz'[axis]} (deg)"] - rot[axis]) >= 2.5:
                return False
        return True
    if effect == "inclusion_stiffness":
        return abs(np.log(params["c1_factor_4"] / truth["c1_factor_per_label"]["4"])) < np.log(2.0)
    if effect == "anisotropy":
        return params["fibre_axis"] == "x" and abs(np.log(params["fibre_ratio"] / truth["fibre_ratio"])) < np.log(2)
    if effect == "material_law":
        return abs(params["ogden_alpha"] - truth["ogden_alpha"]) < 1.0
    return True


def _check(summary, truth_params, hidden):
    claimed = [c["effect"] for c in summary["causes"] if c["claimed"]]
    if hidden == ("none",):
        assert claimed == [], f"claimed {claimed} with no hidden effect"
        return
    assert claimed, f"nothing claimed; candidates {summary['rounds'][0]['candidates']}"
    assert claimed[0] in hidden, f"top cause {claimed[0]} is not the hidden {hidden}"
    assert set(claimed) == set(hidden), f"claimed {claimed}, hidden {hidden}"      # every one, and no other
    assert summary["causes"][0]["p_value"] < 0.01
    assert summary["gain"]["block_matching"]["p"] < 0.01
    assert summary["gain"]["block_matching"]["model_mean_mm"] < summary["gain"]["block_matching"]["baseline_mean_mm"]
    for c in summary["causes"]:
        if c["claimed"] and c["effect"] in hidden:
            assert _near_truth(c["effect"], c["parameters"], truth_params, c.get("uncertainty")), (c, truth_params)


@pytest.mark.heavy
def test_demo_finds_the_hidden_plate_pose(tmp_path, capsys):
    """The README's main job, as CI runs it: the hidden effect must be named, fitted and shown to help."""
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--no-mesh-check"]) == 0
    summary = json.loads((out / "diagnosis" / "summary.json").read_text())
    truth = json.loads((out / "study" / "truth" / "truth.json").read_text())
    for f in ("report.md", "report.html", "candidate_gains.png"):
        assert (out / "diagnosis" / f).is_file(), f
    assert summary["noise_floor_mm"] > 0
    # stable equilibria, of the truth and of the baseline (PARDISO's inertia at convergence)
    assert truth["effects"] == ["plate_pose"] and truth["seed"] == 3
    # the demo's truth shares no set-up code with the model (tet10, augmented-Lagrangian plates)
    assert truth["truth_method"] == "independent" and truth["truth_mesh"]["cell"] == "tetra10"
    assert truth["truth_negative_eigenvalues"] == {"cc": 0}
    assert summary["baseline_negative_eigenvalues"] == {"cc": 0}
    assert not any("beyond" in w for w in summary["warnings"])          # the twin holds nothing past a plate
    _check(summary, truth["parameters"], ("plate_pose",))
    lm = summary["gain"]["landmarks"]
    assert lm["cent_mm"]["final"] < lm["cent_mm"]["baseline"]
    # the 10 mm model's own error no longer cancels against a truth made the same way: the rest is not
    # called explained (measured: 1.34 mm against 0.58 mm floors, within the extrapolated mesh error)
    left = summary["unexplained"]
    assert not left["explained"] and left["excess_mm"] > 0.3, left
    assert "**Unexplained residual**" in (out / "diagnosis" / "report.md").read_text()
    assert "cause: plate_pose" in capsys.readouterr().out


@pytest.fixture(scope="module")
def none_study(tmp_path_factory):
    """The no-effect phantom (seed 3) on the independent truth, generated once for the tests that share it."""
    return generate_phantom(tmp_path_factory.mktemp("none") / "study",
                            PhantomSpec(effect="none", seed=3, truth="independent"))


CI_CASES = [("compression", "none", 3), ("chest-wall", "chest_wall_sliding", 1),
            ("chest-wall/breast-ct", "chest_wall_sliding", 1)]
#: CI's reduced size: the models' element edge (mm) of its cases (the full run keeps each study's default,
#: 10 mm); the breast CT's diagnosis takes about 30 s at 15 mm against 150 s at 10 mm, with the same claim
CI_ELEMENT_MM = {("compression", "none", 3): 20.0, ("chest-wall", "chest_wall_sliding", 1): 15.0,
                 ("chest-wall/breast-ct", "chest_wall_sliding", 1): 15.0}


@pytest.mark.heavy
@pytest.mark.parametrize("kind,effect,seed", FULL_CASES if FULL else CI_CASES)
def test_hidden_effect_is_found(tmp_path, kind, effect, seed, request):
    """CI: the no-effect case on the independent truth (nothing may be claimed, the rest is not called explained) and prone-to-supine sliding on the chest wall,
    of the parametric breast and of the real breast CT (where shared/data has it), on the coarser
    models of CI_ELEMENT_MM; ITKBIOMECH_HEAVY=full, on the studies' 10 mm models: every effect of both phantom kinds, two seeds, and a pair each;
    the chest-wall phantom on its rib surface, without an effect and with sliding; and the
    breast-CT chest-wall phantom's effects."""
    if (kind, effect, seed) == ("compression", "none", 3):
        study, truth = request.getfixturevalue("none_study")
    else:
        phantom, _, variant = kind.partition("/")
        anatomy = variant if variant == "breast-ct" else "parametric"
        if anatomy == "breast-ct":
            request.getfixturevalue("breast_ct_image")
        spec = PhantomSpec(kind=phantom, effect=effect, seed=seed, wall="ribs" if variant == "ribs" else "plane",
                           anatomy=anatomy)
        study, truth = generate_phantom(tmp_path / "study", spec)
    # one rung in CI (the claim rule decides on the first); the full run climbs the ladder
    element_mm = None if FULL else CI_ELEMENT_MM.get((kind, effect, seed))
    diagnose(study, tmp_path / "diag", settings=DiagnosisSettings(mesh_check=False, max_causes=3 if FULL else 1,
                                                                  element_mm=element_mm))
    summary = json.loads((tmp_path / "diag" / "summary.json").read_text())
    assert (tmp_path / "diag" / "report.md").is_file() and (tmp_path / "diag" / "report.html").is_file()
    assert summary["noise_floor_mm"] > 0
    if (kind, effect, seed) in CONFOUNDED:
        found, hidden_too = CONFOUNDED[(kind, effect, seed)]
        _check(summary, truth.parameters, (found,))
        other = next(c for c in summary["causes"] if c["effect"] == hidden_too)
        assert not other["claimed"] and other["absorbed_by"] == [found], other
        assert f"Explained by a claimed cause*: **{hidden_too}**" in (tmp_path / "diag" / "report.md").read_text()
        return
    _check(summary, truth.parameters, parse_effects(effect))
    if (kind, effect, seed) == ("compression", "none", 3):
        # on a truth that shares no set-up code with it, the 10 mm model misses by more than its floors
        # (the 10 mm model: 1.37 mm against 0.57 mm) and the summary does not call that explained
        left = summary["unexplained"]
        assert left["verdict"] in ("mesh", "unexplained") and left["excess_mm"] > 0.3, left
        # part of it lies beyond every candidate's direction (10 mm model: 0.68 of 1.39 mm, a floor of
        # 0.37 mm beyond the 0.57 mm discretisation floor, which stays the threshold; on CI's 20 mm model
        # the discretisation floor covers all of it and the model-error floor is 0)
        floor = left["model_error_floor"]
        assert 0.3 * floor["current_mm"] < floor["beyond_candidates_mm"] < floor["current_mm"], floor
        assert summary["rounds"][0]["threshold_mm"] >= floor["mm"] >= 0


@pytest.mark.heavy
def test_a_failed_diagnosis_keeps_what_it_computed(none_study, tmp_path, monkeypatch):
    """An error in the candidate rounds (after the baseline, the noise floor and the
    discretisation floor are known) re-raises, and summary.json keeps those
    results with the error (a coarse 20 mm model keeps this test short)."""
    def broken(*args, **kwargs):
        raise RuntimeError("candidate generation broke")

    monkeypatch.setattr(run, "candidates_for", broken)
    study, _ = none_study
    with pytest.raises(RuntimeError, match="candidate generation broke"):
        diagnose(study, tmp_path / "diag", scheduler="sync",
                 settings=DiagnosisSettings(mesh_check=False, max_causes=1, element_mm=20.0))
    partial = json.loads((tmp_path / "diag" / "summary.json").read_text())
    assert partial["status"] == "failed" and "candidate generation broke" in partial["error"]
    assert partial["mesh"]["element_mm"] == 20.0
    assert partial["noise_floor_mm"] > 0
    bm = partial["baseline_block_matching"]["cc"]
    assert bm["n"] > 100 and bm["mean"] > partial["noise_floor_mm"]
    assert partial["discretisation_floor"]["mean_mm"] > 0
    assert partial["baseline_negative_eigenvalues"] == {"cc": 0}
    assert partial["rounds"] == [] and partial["causes"] == []


def test_breast_ct_anatomy_keeps_the_breast(breast_ct_image, tmp_path):
    """The breast-CT anatomy against the CT's own label image: the tissue volume,
    the fibroglandular (dense) volume, the depth from the wall and the extents
    (CT x -> y, CT y -> z), the muscle layer as the CT's footprint on the wall
    times its 8 mm, and lesions inside the tissue; the anatomy is refused where
    it does not fit, and a missing CT is named."""
    ct, g = read_image_array(breast_ct_image)
    h = float(g.spacing[0])
    body_ct = ct > 0
    v_ct = h ** 3 * 1e-3                                           # cm^3 per CT voxel
    study, lab, grid = recorded_setup(PhantomSpec(kind="chest-wall", anatomy="breast-ct", seed=2))
    v = float(np.prod(grid.spacing)) * 1e-3
    assert study.source.loaded and study.chest_wall.condition == "fixed"
    muscle = (lab == 5).sum() * v
    breast = ((lab > 0) & (lab != 5)).sum() * v
    assert breast == pytest.approx(body_ct.sum() * v_ct, rel=0.01)
    assert muscle == pytest.approx(body_ct[0].sum() * h ** 2 * MUSCLE_MM * 1e-3, rel=0.02)
    lesions = ((lab == 2) | (lab == 3)).sum() * v
    assert (lab == 4).sum() * v == pytest.approx((ct == 2).sum() * v_ct - lesions, rel=0.05)
    for lbl in (2, 3):
        assert (lab == lbl).sum() * v > 0.9            # two whole spheres of radius >= 5 mm: >= 1.05 cm^3
    ext = [np.flatnonzero((ct > 0).any(axis=tuple(a for a in range(3) if a != ax))) for ax in range(3)]
    depth, cc, lateral = [(e.max() - e.min() + 1) * h for e in ext]          # CT z, y, x
    X = [grid.origin[i] + grid.spacing[i] * np.arange(grid.size[i]) for i in range(3)]
    ours = [X[i][(lab > 0).any(axis=tuple(a for a in range(3) if a != 2 - i))] for i in range(3)]
    assert ours[0].min() == pytest.approx(0.5 * grid.spacing[0])              # against the wall
    for got, want in zip(ours, (depth + MUSCLE_MM, lateral, cc)):
        assert got.max() - got.min() + grid.spacing[0] == pytest.approx(want, abs=1.5)
    with pytest.raises(InputError, match="chest-wall kind on its plane wall"):
        recorded_setup(PhantomSpec(kind="compression", anatomy="breast-ct"))
    with pytest.raises(InputError, match="UncompressedBreast3_resampled.nrrd"):
        recorded_setup(PhantomSpec(kind="chest-wall", anatomy="breast-ct", data_dir=tmp_path))


def test_breast_ct_anatomy_refuses_a_foreign_label_image(tmp_path):
    """Another label image passed as the breast CT: classes it does not know, and a breast
    larger than the field of view (which would be cut off), are named."""
    import itk

    lab = np.zeros((20, 50, 50), np.uint8)                 # 5 mm voxels: 250 x 250 x 100 mm
    lab[:12, 15:35, 15:35] = 1                             # a 100 mm wide and high, 60 mm deep breast
    grid = ImageGrid((50, 50, 20), np.full(3, 5.0), np.zeros(3), np.eye(3))
    too_high = (slice(0, 12), slice(0, 50), slice(15, 35))          # 250 mm high: CT y is the phantom's z
    for name, edit, match in (("classes", lambda a: a.__setitem__((3, 10, 10), 7), r"found \[7\] too"),
                              ("big", lambda a: a.__setitem__(too_high, 1), "does not fit the phantom's field")):
        d = tmp_path / name
        d.mkdir()
        a = lab.copy()
        edit(a)
        itk.imwrite(image_from_array(a, grid), str(d / BREAST_CT_FILE))
        with pytest.raises(InputError, match=match):
            recorded_setup(PhantomSpec(kind="chest-wall", anatomy="breast-ct", data_dir=d))


def test_model_mesh_on_a_curved_chest_wall_surface(tmp_path):
    """A chest wall given as a surface file (the chest-wall phantom's rib surface):
    the mesh's back nodes lie on the surface, nothing inverts, and the tied wall
    (CT 30 kPa/m) holds the supine breast in a converged solve in which it slides
    along the wall; a surface whose normals face away from the body is refused."""
    study, lab, grid = recorded_setup(PhantomSpec(kind="chest-wall", wall="ribs", seed=1))
    mesh = model_mesh(lab, grid, 10.0, study.chest_wall)
    mesh.check_elements()
    wall = chest_wall_nodes(mesh, study.chest_wall)
    assert wall.size > 50
    assert np.abs(wall_signed_distance_mm(study.chest_wall, mesh.nodes[wall] * 1e3)).max() < 1e-6
    assert mesh.nodes[wall, 0].min() < -0.005                 # the wall curves back behind x = 0
    spec = baseline_spec(study).with_tied_chest_wall(3e4)
    sol = solve(build_problem(mesh, spec, study.targets[0], study.chest_wall), n_steps=4, settings=solver_settings())
    assert sol.converged
    slide = np.linalg.norm(sol.displacement[wall], axis=1).max()
    assert slide > 1e-3
    m = meshio.read(study.chest_wall.surface)
    flipped = tmp_path / "flipped.vtk"
    meshio.write(flipped, meshio.Mesh(m.points, [("triangle", m.cells_dict["triangle"][:, ::-1])]))
    with pytest.raises(InputError, match="face away from the body"):
        model_mesh(lab, grid, 10.0, ChestWall("fixed", surface=str(flipped)))


def test_an_unloaded_state_that_did_not_converge_is_reported():
    """The prone chest-wall phantom's loaded source with one unloading iteration and a tolerance no
    iteration can reach: ``simulate`` says so (and checks stability only when asked), the warning gives
    the size of the miss, and a candidate fit keeps it per target."""
    study, lab, grid = recorded_setup(PhantomSpec(kind="chest-wall", seed=1))
    mesh = model_mesh(lab, grid, 20.0, study.chest_wall)
    spec = baseline_spec(study)
    assert spec.loaded
    d = {}
    simulate(mesh, spec, study, study.targets[0], details=d, unloading_iterations=1, unloading_tolerance_mm=1e-6,
             check_stability=False)
    assert d["unloaded_converged"] is False and d["unloaded_max_error_mm"] > 1e-6
    assert "negative_eigenvalues" not in d
    w = unloaded_warning(d, "the baseline for target 'supine'")
    assert w.startswith("the unloaded state of the baseline for target 'supine' did not converge")
    assert f"{d['unloaded_max_error_mm']:.2f} mm" in w
    assert unloaded_warning({"unloaded_converged": True}, "x") is None and unloaded_warning({}, "x") is None


@pytest.mark.heavy
def test_an_unconverged_baseline_unloading_is_a_warning_in_the_summary(none_study, tmp_path, monkeypatch):
    """A baseline whose unloaded state did not converge (simulate's report, faked here with the identity
    as the solution) is a warning in summary.json and in the report, not only in the log."""
    def fake(mesh, spec, study, target, *, details=None, **kw):
        if details is not None:
            details.update(negative_eigenvalues=0, unloaded_converged=False, unloaded_max_error_mm=3.3,
                           unloaded_rms_error_mm=1.25)
        return mesh.nodes.copy()

    monkeypatch.setattr(run, "simulate", fake)
    monkeypatch.setattr(run, "candidates_for", lambda *a, **k: [])
    study, _ = none_study
    diagnose(study, tmp_path / "diag", scheduler="sync",
             settings=DiagnosisSettings(mesh_check=False, max_causes=1, element_mm=20.0))
    summary = json.loads((tmp_path / "diag" / "summary.json").read_text())
    said = [w for w in summary["warnings"] if "unloaded state of the baseline for target 'cc' did not converge" in w]
    assert len(said) == 1 and "3.30 mm (RMS 1.25 mm)" in said[0]
    assert said[0] in (tmp_path / "diag" / "report.md").read_text()


@pytest.mark.heavy
def test_the_model_error_floor_keeps_an_absorbed_error_out(none_study, tmp_path, monkeypatch):
    """No hidden effect, a truth that shares no code with the model (20 mm model), the discretisation
    floor taken out of the claim rule and its other material-gain parts relaxed (no fraction of the
    error, 0.05 mm): the best candidate is significant and above them, but it removes less than the
    error that the data show beyond every candidate's direction, and is not claimed."""
    screen = run._screen_round

    def without_discretisation_floor(*args, **kwargs):
        return screen(*args[:10], 0.0, *args[11:], **kwargs)

    monkeypatch.setattr(run, "_screen_round", without_discretisation_floor)
    study, _ = none_study
    s = DiagnosisSettings(mesh_check=False, max_causes=1, element_mm=20.0, min_gain_fraction=0.0, min_gain_mm=0.05)
    diagnose(study, tmp_path / "diag", scheduler="sync", settings=s)
    summary = json.loads((tmp_path / "diag" / "summary.json").read_text())
    rnd = summary["rounds"][0]
    floor = rnd["model_error_floor"]
    assert floor["sets_threshold"] and rnd["threshold_mm"] == pytest.approx(floor["mm"])
    assert 0 < floor["beyond_candidates_mm"] < floor["current_mm"] and floor["directions"] >= 3
    top = rnd["candidates"][0]
    rest_of_rule = max(s.min_gain_mm, s.min_gain_fraction * rnd["current_mean_mm"])
    assert top["p_value"] < s.alpha and top["gain_mm"] >= rest_of_rule, top
    assert not any(c["claimed"] for c in summary["causes"])
    said = next(c for c in summary["causes"] if c["effect"] == top["effect"])["evidence"]
    assert "model-error floor" in said
    assert summary["unexplained"]["model_error_floor"] == floor
