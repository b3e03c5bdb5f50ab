"""Unloaded reference state: round trips from a known reference, the prone ->
unloaded -> supine chain against the direct solve, and the failure mode."""

import dataclasses

import numpy as np
import pytest

from itkbiomech import Contact, Frictionless, Gravity, RigidPlate, SolverError, solve
from itkbiomech.errors import InputError
from itkbiomech.mechanics.inverse import (
    _keep_off_walls,
    _update_without_inversion,
    _wall_planes,
    prone_to_supine,
    unload_and_compress,
    unloaded_reference,
)
from itkbiomech.mesh.generators import box_mesh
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
    state, supine_chain = prone_to_supine(imaged, (0.0, 0.0, 9.81), tolerance=1e-7, n_steps=4)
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


def test_unload_and_compress_matches_compression_from_the_true_reference():
    """Imaged on its plate -> unloaded -> gravity then a top plate: equals the
    same staged compression solved from the true reference (within 0.1 mm)."""
    truth = vc._resting_on_plate_problem(c1=300.0, n=6)
    imaged_pos = solve(truth, n_steps=4).positions
    imaged = truth.with_mesh(truth.mesh.with_nodes(imaged_pos))
    R = 0.05
    top = Contact(RigidPlate((0, 0, R), (0, 0, -1), translation=(0, 0, -0.3 * R)),
                  Frictionless(cn=1e7, onset=1e-6), slave="dome", name="top")
    state, chain = unload_and_compress(imaged, [top], tolerance=1e-6, n_steps=6)
    direct = solve(dataclasses.replace(
        truth, loads=(Gravity((0.0, 0.0, -9.81), ramp=(0.0, 0.3)),),
        contacts=truth.contacts + (dataclasses.replace(top, master=dataclasses.replace(top.master, ramp=(0.3, 1.0))),)),
        n_steps=6)
    assert chain.converged and direct.converged
    assert np.abs(chain.positions - direct.positions).max() < 1e-4
    assert -chain.displacement[:, 2].min() > 0.2 * R        # really compressed


def test_fixed_point_update_is_damped_only_where_it_would_fold_elements():
    """An update that folds the elements next to one corner is halved at their
    nodes until no element inverts; every other node takes the full step."""
    mesh = box_mesh((4, 4, 4), (0.04, 0.04, 0.04))
    X = mesh.nodes
    step = np.tile([0.001, 0.0, 0.0], (len(X), 1))            # a uniform shift: never folds
    corner = np.flatnonzero(np.all(X < 0.011, axis=1))         # the 8 nodes of the corner element
    step[corner[np.argmax(X[corner].sum(axis=1))]] = [0.025, 0.025, 0.025]   # folds the corner element
    assert np.any(mesh.gauss_jacobians(X - step) <= 0)
    Xn, damped = _update_without_inversion(mesh, X, step)
    assert np.all(mesh.gauss_jacobians(Xn) > 0)
    assert 0 < damped < len(X) // 4
    untouched = np.linalg.norm(Xn - (X - step), axis=1) == 0
    assert untouched.sum() == len(X) - damped


def test_anderson_mixing_recovers_the_reference_in_fewer_forward_solves():
    """Both accelerations recover a soft block's reference from its own sagged shape; Anderson mixing
    (the default) in no more forward solves than Aitken's relaxation. An unknown one is refused."""
    truth = vc._gravity_sag_problem(c1=150.0, n=6)
    fwd = solve(truth, n_steps=6)
    assert np.abs(fwd.positions - truth.mesh.nodes).max() > 5e-3          # millimetres of sag
    imaged = truth.with_mesh(truth.mesh.with_nodes(fwd.positions))
    its = {}
    for acc in ("anderson", "aitken"):
        state = unloaded_reference(imaged, tolerance=1e-7, max_iterations=40, acceleration=acc)
        assert np.abs(state.mesh.nodes - truth.mesh.nodes).max() < 1e-6, acc
        its[acc] = len(state.history)
    assert its["anderson"] <= its["aitken"], its
    with pytest.raises(InputError, match="acceleration must be one of"):
        unloaded_reference(imaged, acceleration="newton")


def test_the_reference_stays_off_its_wall():
    """A soft hemisphere hanging from its fixed base (the wall z = 0, the body below it): given the
    wall, its unloaded state recovers the true reference as closely as without it, with no node behind
    the wall; a node that an update carries behind the wall is put back onto its plane and the others
    are left alone; a wall that the imaged shape lies behind is refused."""
    truth = vc._gravity_sag_problem(c1=150.0, n=6)
    fwd = solve(truth, n_steps=6)
    imaged = truth.with_mesh(truth.mesh.with_nodes(fwd.positions))
    wall = ((0.0, 0.0, 0.0), (0.0, 0.0, -1.0))
    state = unloaded_reference(imaged, tolerance=1e-7, max_iterations=40, walls=(wall,))
    assert np.abs(state.mesh.nodes - truth.mesh.nodes).max() < 1e-6
    assert state.mesh.nodes[:, 2].max() <= 1e-12
    assert all("wall_nodes" in h for h in state.history[:-1])
    planes = _wall_planes((wall,), imaged.mesh.nodes)
    X = truth.mesh.nodes.copy()
    lowest = int(np.argmin(X[:, 2]))
    X[lowest, 2] = 0.003                        # 3 mm behind the wall
    Xn, moved = _keep_off_walls(X, planes)
    assert moved == 1 and Xn[lowest, 2] == pytest.approx(0.0, abs=1e-15)
    assert np.array_equal(np.delete(Xn, lowest, axis=0), np.delete(X, lowest, axis=0))
    with pytest.raises(InputError, match="behind walls"):
        unloaded_reference(imaged, walls=(((0.0, 0.0, 0.0), (0.0, 0.0, 1.0)),))
    with pytest.raises(InputError, match="non-zero normal"):
        unloaded_reference(imaged, walls=(((0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),))


def test_a_soft_body_that_fails_to_sag_twice_is_unloaded_from_half_its_gravity():
    """A hemisphere so soft that it hangs 67 mm from its 50 mm base (C1 30 Pa): loaded again from its
    imaged shape, its first forward solve fails, and without the continuation so does the unloaded
    state. From the unloaded state under half the gravity it converges to the true reference."""
    truth = vc._gravity_sag_problem(c1=30.0, n=6)
    fwd = solve(truth, n_steps=10)
    assert np.abs(fwd.positions - truth.mesh.nodes).max() > 0.06
    imaged = truth.with_mesh(truth.mesh.with_nodes(fwd.positions))
    with pytest.raises(SolverError, match="forward solve failed at iteration 0"):
        unloaded_reference(imaged, tolerance=1e-6, max_iterations=40, gravity_continuation=0)
    state = unloaded_reference(imaged, tolerance=1e-6, max_iterations=40)
    assert state.converged and "half the gravity" in state.history[0]["note"]
    assert np.abs(state.mesh.nodes - truth.mesh.nodes).max() < 1e-5
    with pytest.raises(InputError, match="gravity_continuation"):
        unloaded_reference(imaged, gravity_continuation=-1)
    with pytest.raises(InputError, match="start must be"):
        unloaded_reference(imaged, start=np.zeros((2, 3)))
