"""The population diagnosis on synthetic volunteers whose truth is solved directly, breast by breast.

The truth does not use the model's shortcuts: each breast is its own twin
at its own depth on a finer mesh (another mesh, no similarity scaling, no
grid interpolation), solved at the hidden parameters; its landmarks'
displacements, with noise, are the "measurement". The model is the
coarse reference twin and its grid.
"""

import dataclasses

import numpy as np
import pytest

from itkbiomech.mesh.locate import interpolate_at
from itkbiomech.model import simulate
from itkbiomech.population.data import LandmarkSet
from itkbiomech.population.diagnosis import PopulationSettings, diagnose_population
from itkbiomech.population.twin import TwinSettings, build_twin, place_landmarks, response_surface

INCLINATION = 25.0
MODEL = TwinSettings(depth_mm=60.0, inclination_deg=INCLINATION, element_mm=15.0, voxel_mm=3.0,
                     c1_grid_pa=(150.0, 300.0, 600.0), ct_grid_pa_per_m=(2.0e4, 1.0e4, 6.67e3))
TRUTH_ELEMENT_MM = 9.0
DEPTHS_MM = (50.0, 60.0, 72.0)
NOISE_MM = 1.5


def _population(rng, depths, per_depth=3):
    """Volunteers (one breast each, both sides) and their landmarks' prone geometry: a LandmarkSet without motion."""
    rows = []
    for i, depth in enumerate(np.repeat(depths, per_depth)):
        side = "L" if i % 2 == 0 else "R"
        for k in range(2):
            rib = rng.uniform(0.1, 0.6) * depth
            rows.append(dict(volunteer=str(i + 1), side=side, depth=depth, rib=rib,
                             skin=rng.uniform(0.1, 0.25) * depth, clock=float(rng.uniform(0, 12)),
                             name=f"lm_{k + 1}"))
    n = len(rows)
    sx = np.array([1.0 if r["side"] == "L" else -1.0 for r in rows])
    sternum = np.tile([0.0, -15.0, 95.0], (n, 1))
    nipple = np.stack([sx * 80.0, sternum[:, 1] - [r["depth"] for r in rows], np.zeros(n)], axis=1)
    arr = lambda key: np.array([r[key] for r in rows])         # noqa: E731
    return LandmarkSet(volunteer=arr("volunteer"), name=arr("name"), kind=np.full(n, "other"), side=arr("side"),
                       quadrant=np.full(n, "UO"), clock_hours=arr("clock"), prone_rib_mm=arr("rib"),
                       prone_skin_mm=arr("skin"), prone_nipple_mm=np.full(n, np.nan), supine_rib_mm=arr("rib"),
                       supine_skin_mm=arr("skin"), prone_mm=np.zeros((n, 3)), supine_mm=np.zeros((n, 3)),
                       sternum_prone_mm=sternum, nipple_prone_mm=nipple, nipple_supine_mm=nipple,
                       bmi=np.full(n, np.nan), alignment_error_mm=np.full(n, 2.0))


def _truth(data, c1_pa, compliance, rng):
    """The landmarks' motion: each breast's own twin (finer mesh) solved directly, plus noise."""
    disp = np.zeros((len(data), 3))
    depth = data.sternum_prone_mm[:, 1] - data.nipple_prone_mm[:, 1]
    for dep in np.unique(depth):
        st = dataclasses.replace(MODEL, depth_mm=float(dep), element_mm=TRUTH_ELEMENT_MM * dep / 60.0,
                                 voxel_mm=2.0 * dep / 60.0, unloading_tolerance_mm=0.05, unloading_iterations=30)
        twin = build_twin(None, st)
        m = depth == dep
        sub = data.subset(m)
        pl = place_landmarks(twin, sub)
        assert np.allclose(pl.scale, 1.0)
        x = simulate(twin.mesh, twin.spec(c1_pa, compliance), twin.study, twin.study.targets[0],
                     unloading_tolerance_mm=st.unloading_tolerance_mm, unloading_iterations=st.unloading_iterations)
        u = interpolate_at(twin.mesh, (x - twin.mesh.nodes) * 1e3, pl.element, pl.xi)
        disp[m] = np.einsum("nij,ni->nj", np.stack([twin.basis(s) for s in sub.side]), u)
    disp += rng.normal(0.0, NOISE_MM, disp.shape)
    return dataclasses.replace(data, supine_mm=data.prone_mm + disp)


@pytest.fixture(scope="module")
def model_grid():
    rng = np.random.default_rng(7)
    geometry = _population(rng, DEPTHS_MM)
    twin = build_twin(None, MODEL)
    pl = place_landmarks(twin, geometry)
    return geometry, twin, pl, response_surface(twin, pl)


@pytest.mark.parametrize("truth_c1, truth_ct, claims", [(300.0, None, []), (300.0, 1.0e4, ["chest_wall_sliding"])])
def test_the_diagnosis_finds_a_sliding_wall_and_claims_nothing_on_a_null_population(model_grid, truth_c1, truth_ct,
                                                                                      claims):
    # (a stiffness factor is not a test case here: these 50-72 mm breasts sag 10-15 mm, and
    # C1 x0.67 or x1.5 moves their landmarks by about 1 mm, under this noise's floor)
    geometry, twin, pl, surf = model_grid
    assert sum(s["ok"] for s in surf.solves) == len(surf.solves)
    data = _truth(geometry, truth_c1, 0.0 if truth_ct is None else 1.0 / truth_ct, np.random.default_rng(11))
    diag = diagnose_population(twin, surf, pl, data, settings=PopulationSettings(floor_mm=2.0))
    assert diag.claimed == claims
    if truth_ct is None:
        # the prior model is the truth: its error is the noise (|N(0, 1.5)^3| ~ 2.4 mm) plus the
        # coarse model's mesh
        assert np.mean(np.linalg.norm(diag.baseline_prediction - data.displacement_mm, axis=1)) < 4.0
        assert diag.heldout["p"] is None
    else:
        ct = 1.0 / diag.final.compliance
        assert 0.8 * truth_ct < ct < 1.25 * truth_ct
        assert diag.heldout["p"] < 0.05
        base = np.linalg.norm(diag.baseline_prediction - data.displacement_mm, axis=1).mean()
        final = np.linalg.norm(diag.final_prediction - data.displacement_mm, axis=1).mean()
        assert final < 0.5 * base
        first = {c["candidate"]: c for c in diag.rounds[0]}
        assert first["chest_wall_sliding"]["claimed"]
        assert first["chest_wall_sliding"]["heldout_gain_mm"] > 3 * first["global_stiffness"]["heldout_gain_mm"]


def test_the_diagnosis_refuses_a_population_too_small_to_leave_one_out(model_grid):
    from itkbiomech.errors import InputError

    geometry, twin, pl, surf = model_grid
    keep = np.isin(geometry.volunteer, ["1", "2"])
    with pytest.raises(InputError, match="leaving one out needs at least 3"):
        diagnose_population(twin, surf, dataclasses.replace(pl, **{f: getattr(pl, f)[keep] for f in
                                                                  ("scale", "points_mm", "rib_mm", "skin_mm",
                                                                   "clipped", "element", "xi")}),
                            geometry.subset(keep))
