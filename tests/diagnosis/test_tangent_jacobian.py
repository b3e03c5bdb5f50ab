"""The diagnosis' fits with Jacobians from the tangent, against re-solves and the finite-difference fits."""

import dataclasses

import numpy as np
import pytest

from itkbiomech.diagnosis.candidates import Candidate, _linearised_optimum, fit_candidate
from itkbiomech.diagnosis.evidence import Correspondences
from itkbiomech.errors import InputError
from itkbiomech.mesh.locate import PointLocator, interpolate_at
from itkbiomech.model import baseline_spec, flat_planes, model_mesh, sensitivities_apply, simulate
from itkbiomech.studies.phantoms import PhantomSpec, recorded_setup
from itkbiomech.units import M_TO_MM

GLOBAL = Candidate("global_stiffness", ("log_c1_factor",), (0.0,), (np.log(0.2),), (np.log(5.0),), (0.1,), warm=True)


@pytest.fixture(scope="module")
def twin():
    """The small compression phantom's recorded set-up on a 20 mm model; "measured" pairs from C1 x0.7."""
    study, lab, grid = recorded_setup(PhantomSpec(kind="compression", seed=3))
    mesh = model_mesh(lab, grid, 20.0, study.chest_wall, planes=flat_planes(study))
    spec = baseline_spec(study)
    target = study.targets[0]
    x_true = simulate(mesh, spec.scaled_c1(0.7), study, target)
    x_base = simulate(mesh, spec, study, target)
    # one pair per element centre
    centres = mesh.nodes[mesh.elements].mean(axis=1) * M_TO_MM
    el, xi = PointLocator(mesh).locate(centres / M_TO_MM)
    ok = el >= 0
    el, xi, centres = el[ok], xi[ok], centres[ok]
    n = len(el)
    corr = Correspondences(target.name, centres, interpolate_at(mesh, x_true * M_TO_MM, el, xi), el, xi,
                           np.ones(n, bool), np.full(n, np.inf), np.ones(n, int))
    return study, mesh, spec, target, corr, x_base


def test_the_tangent_sensitivities_of_simulate_match_central_re_solves(twin):
    study, mesh, spec, target, corr, _ = twin

    def spec_of(th):
        return spec.scaled_c1(float(np.exp(th[0])))

    d = {}
    simulate(mesh, spec, study, target, details=d, check_stability=False,
             sensitivity=(spec_of, np.zeros(1), np.array([1e-4])))
    assert d["back_substitutions"] == 1
    h = 0.02
    fd = (simulate(mesh, spec_of([h]), study, target) - simulate(mesh, spec_of([-h]), study, target)) / (2 * h)
    s = d["sensitivities"][0]
    assert np.linalg.norm(s - fd) / np.linalg.norm(fd) < 1e-2
    assert np.abs(fd).max() * M_TO_MM > 1.0        # the derivative is material: a check that can fail


def test_a_model_whose_state_depends_on_its_path_is_refused(twin):
    study, mesh, spec, target, _, _ = twin
    assert sensitivities_apply(spec) is None
    assert sensitivities_apply(spec.with_unloading()) is None          # the unloaded state's tangent gives it
    assert "frictional" in sensitivities_apply(spec.with_friction(0.5, 1e5))
    # a scan that records its own friction (the twin's AP plates, mu 0.95) is frictional whatever the model's law
    assert "frictional" in sensitivities_apply(spec, (dataclasses.replace(target, contact="frictional", mu=0.95),))
    with pytest.raises(InputError, match="frictional"):
        simulate(mesh, spec.with_friction(0.5, 1e5), study, target, sensitivity=(lambda th: spec, [0.0], [1e-3]))


def test_sensitivities_through_an_unloaded_state_match_central_re_solves():
    """The prone chest-wall phantom (its source loaded: every model computes an unloaded state first) on a
    20 mm model: d x / d log C1 through the unloaded reference's change, against re-solves of the whole chain."""
    study, lab, grid = recorded_setup(PhantomSpec(kind="chest-wall", seed=1))
    mesh = model_mesh(lab, grid, 20.0, study.chest_wall)
    spec = baseline_spec(study)
    assert spec.loaded
    target = study.targets[0]

    def spec_of(th):
        return spec.scaled_c1(float(np.exp(th[0])))

    kw = dict(unloading_tolerance_mm=1e-4, unloading_iterations=100, check_stability=False)
    d = {}
    simulate(mesh, spec, study, target, details=d, sensitivity=(spec_of, np.zeros(1), np.array([1e-4])), **kw)
    assert 0 < d["gmres_iterations"][0] < 30
    h = 0.02
    fd = (simulate(mesh, spec_of([h]), study, target, **kw) - simulate(mesh, spec_of([-h]), study, target, **kw)) / (2 * h)
    s = d["sensitivities"][0]
    assert np.linalg.norm(s - fd) / np.linalg.norm(fd) < 1e-3       # measured 4e-5
    assert np.abs(fd).max() * M_TO_MM > 1.0


def test_tangent_and_finite_difference_fits_reach_the_same_stiffness(twin):
    study, mesh, spec, target, corr, x_base = twin
    warm = {target.name: x_base}
    tan = fit_candidate(GLOBAL, spec, mesh, study, [corr], warm, max_nfev=6)
    fd = fit_candidate(GLOBAL, spec, mesh, study, [corr], warm, max_nfev=6, jacobian="finite-difference")
    assert tan.error is None and fd.error is None
    assert tan.parameters["c1_factor"] == pytest.approx(0.7, rel=0.01)
    assert fd.parameters["c1_factor"] == pytest.approx(0.7, rel=0.01)
    assert tan.jacobian == "tangent" and tan.back_substitutions > 0
    assert fd.jacobian == "finite-difference" and fd.back_substitutions == 0
    assert tan.n_solves < fd.n_solves
    # about the same sensitivity enters the interval: the finite difference is a forward secant over 0.1
    # in log C1, which on the device twin (the body squeezed against its resting plate) differs from the
    # derivative by 16 % (0.75 against 0.87 mm), the tangent's the one checked against central re-solves
    assert tan.uncertainty["c1_factor"]["sensitivity_mm"] == pytest.approx(
        fd.uncertainty["c1_factor"]["sensitivity_mm"], rel=0.2)


def test_the_linearised_screening_predicts_the_fitted_gain(twin):
    """One solve at the start and its tangent predict what a fit of C1 removes."""
    study, mesh, spec, target, corr, x_base = twin
    warm = {target.name: x_base}
    pt = fit_candidate(GLOBAL, spec, mesh, study, [corr], warm, x0=[0.0], max_nfev=0, linearise=True)
    assert pt.n_solves == 1 and pt.back_substitutions == 1
    fit = fit_candidate(GLOBAL, spec, mesh, study, [corr], warm, max_nfev=6)

    def mean(res):
        return float(np.linalg.norm(res[target.name], axis=1).mean())

    cur, pred, got = mean(pt.residuals), mean(pt.linearised), mean(fit.residuals)
    # a gain to predict: 0.22 mm on the device twin, where the plates prescribe the compression and C1
    # acts through gravity alone; the pairs are exact, so it is far above their resolution
    assert cur - got > 0.15 and got < 1e-3
    assert (cur - pred) == pytest.approx(cur - got, rel=0.2)
    assert float(np.exp(pt.linearised_theta[0])) == pytest.approx(0.7, abs=0.1)


def test_the_linearised_optimum_of_a_linear_model_is_exact():
    """A linear residual r(t) = r0 + J t: the prediction is the least-squares optimum within the bounds."""
    rng = np.random.default_rng(0)
    J = rng.normal(size=(30, 2))
    t_true = np.array([0.3, -0.2])
    r0 = -J @ t_true
    c = Candidate("x", ("a", "b"), (0.0, 0.0), (-1.0, -1.0), (1.0, 0.25), (0.1, 0.1))
    res = {"t": r0.reshape(-1, 3)}
    theta, pred = _linearised_optimum(c, np.zeros(2), r0, J, res, [J.reshape(-1, 3, 2)], f_scale=10.0)
    np.testing.assert_allclose(theta, t_true, atol=1e-6)
    assert np.abs(pred["t"]).max() < 1e-6
    # an optimum outside the bounds stops at them
    theta, _ = _linearised_optimum(c, np.zeros(2), -J @ np.array([0.3, 0.5]), J, res, [J.reshape(-1, 3, 2)],
                                   f_scale=10.0)
    assert theta[1] == pytest.approx(0.25)


def test_the_diagnosis_benchmark_reads_the_rounds_it_compares():
    from itkbiomech.benchmarks.diagnosis import _loop_counts, format_diagnosis_benchmark

    summary = {"rounds": [{"fe_solves": 11, "back_substitutions": 13, "newton_iterations": 200, "seconds": 4.0},
                          {"fe_solves": 5, "back_substitutions": 5, "newton_iterations": 50, "seconds": 1.5}],
               "causes": [{"effect": "a", "claimed": True, "parameters": {"p": 1.0},
                           "uncertainty": {"p": {"interval": [0.9, 1.1]}}},
                          {"effect": "b", "claimed": False, "parameters": {}}]}
    c = _loop_counts(summary)
    assert (c["fe_solves"], c["back_substitutions"], c["newton_iterations"], c["loop_s"]) == (16, 18, 250, 5.5)
    assert c["claimed"] == ["a"] and c["intervals"] == {"a": {"p": [0.9, 1.1]}}
    row = {"name": "x", "wall_s": 10.0, "loop_s": 5.5, **{f"previous_{k}": v for k, v in c.items()},
           "previous_wall_s": 20.0, "ratio_wall": 2.0, **c}
    text = format_diagnosis_benchmark({"cases": [row], "skipped": [{"name": "y", "why": "no data"}]})
    assert "x " in text and "2.00" in text and "y: skipped (no data)" in text


def test_screening_tasks_run_on_a_cluster_through_its_address(twin):
    """The screening's tasks on a separate Dask cluster (``--scheduler ADDRESS``): the same results as in
    process, each task's worker and time recorded."""
    import os

    from distributed import LocalCluster

    from itkbiomech.diagnosis.candidates import candidates_for, screen_candidate, task_record
    from itkbiomech.diagnosis.run import Executor

    study, mesh, spec, target, corr, x_base = twin
    pose = next(c for c in candidates_for(study, spec, mesh) if c.effect == "plate_pose")
    tasks = [(GLOBAL, (0.0,)), (pose, pose.sweep[0]), (pose, pose.sweep[1])]
    warm = {target.name: x_base}
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        ex = Executor(cluster.scheduler_address)
        try:
            assert "(2 workers)" in ex.description
            remote = ex.map(screen_candidate, tasks, spec, mesh, study, [corr], warm, linearise=True)
        finally:
            ex.close()
    local = [screen_candidate(t, spec, mesh, study, [corr], warm, linearise=True) for t in tasks]
    for a, b in zip(remote, local):
        np.testing.assert_allclose(a.residuals[target.name], b.residuals[target.name], atol=1e-6)
    here = f":{os.getpid()}"
    assert all(f.worker and not f.worker.endswith(here) for f in remote)
    assert all(f.worker.endswith(here) for f in local)
    rec = task_record(remote[1], "point")
    assert rec["effect"] == "plate_pose" and rec["start"] == list(pose.sweep[0]) and rec["n_solves"] == 1
    assert rec["seconds"] > 0 and rec["worker"] == remote[1].worker


def test_the_previous_newton_iteration_reaches_the_model_solves_only_inside_its_context():
    """``bench diagnosis`` runs the previous method with the previous Newton
    iteration through ``newton_overrides``: inside it every model solve's
    settings carry it, outside them the defaults; a field NewtonSettings
    does not have is refused."""
    from itkbiomech.benchmarks.contact import PREVIOUS_NEWTON
    from itkbiomech.errors import InputError
    from itkbiomech.model.solve import newton_overrides, solver_settings

    assert solver_settings().mixed_pressure and solver_settings().optimal_iterations == 10
    with newton_overrides(**PREVIOUS_NEWTON):
        st = solver_settings(check_stability=True)
        assert not st.mixed_pressure and st.optimal_iterations is None and st.check_stability
        assert st.rtol == 1e-5
    assert solver_settings().mixed_pressure
    with pytest.raises(InputError, match="not NewtonSettings fields"):
        with newton_overrides(line_serch=False):
            pass
