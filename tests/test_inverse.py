"""Unloaded reference state: round trips from a known reference, the prone ->
unloaded -> supine chain against the direct solve, and the failure mode."""

import dataclasses

import numpy as np
import pytest

from itkbiomech import Gravity, SolverError, solve
from itkbiomech.mechanics.inverse import reload, unloaded_reference
from itkbiomech.verification import contact as vc


@pytest.mark.parametrize("make", [vc._gravity_sag_problem, vc._resting_on_plate_problem,
                                  vc._tied_chest_wall_problem],
                         ids=["fixed_base", "resting_on_plate", "tied_chest_wall"])
def test_roundtrip_recovers_reference(make):
    assert vc.inverse_recovery_mm(make()) < 0.1


def test_prone_unloaded_supine_chain_matches_direct_solve():
    """Prone (gravity away from the chest wall) -> unloaded -> supine (gravity
    towards it) equals the supine solve from the true reference."""
    truth = vc._gravity_sag_problem(c1=300.0, n=6)
    prone = solve(truth, n_steps=4)
    imaged = truth.with_mesh(truth.mesh.with_nodes(prone.positions))
    state = unloaded_reference(imaged, tolerance=1e-7)
    supine_chain = reload(state, loads=[Gravity((0.0, 0.0, 9.81))], n_steps=4)
    supine_direct = solve(dataclasses.replace(truth, loads=(Gravity((0.0, 0.0, 9.81)),)), n_steps=4)
    diff = np.abs(supine_chain.positions - supine_direct.positions).max()
    moved = np.abs(supine_direct.positions - prone.positions).max()
    assert moved > 5e-3          # the two postures differ by millimetres
    assert diff < 1e-5           # the chain reproduces the direct answer to 0.01 mm


def test_non_convergence_keeps_best_state():
    imaged_truth = vc._gravity_sag_problem(c1=300.0, n=6)
    fwd = solve(imaged_truth, n_steps=4)
    imaged = imaged_truth.with_mesh(imaged_truth.mesh.with_nodes(fwd.positions))
    with pytest.raises(SolverError, match="did not reach") as info:
        unloaded_reference(imaged, tolerance=1e-12, max_iterations=2)
    best = info.value.last_converged
    assert best is not None and len(best.history) == 2
    # the kept state is the better one, and the iteration made real progress
    assert best.max_error == min(h["max_error"] for h in best.history)
    assert best.max_error < 0.2 * best.history[0]["max_error"]
