"""The population twin: the similarity law its grid relies on, its frames, the placement and the grid."""

import dataclasses

import numpy as np
import pytest
from population_files import three_volunteers, write_table

from itkbiomech.errors import InputError
from itkbiomech.model import simulate
from itkbiomech.population.data import read_landmarks
from itkbiomech.population.twin import (
    TwinSettings,
    breast_depth_mm,
    build_twin,
    inclination_deg,
    place_landmarks,
    response_surface,
)

SMALL = TwinSettings(depth_mm=60.0, inclination_deg=25.0, element_mm=15.0, voxel_mm=3.0,
                     unloading_tolerance_mm=0.05, c1_grid_pa=(150.0, 300.0, 600.0), ct_grid_pa_per_m=(2.0e4,))


@pytest.fixture(scope="module")
def small_twin():
    return build_twin(None, SMALL)


@pytest.mark.parametrize("ct", [None, 2.0e4])
def test_a_larger_breast_deforms_as_the_scaled_twin_with_c1_over_the_scale(small_twin, ct):
    """Similarity: depth x s with C1 equals s x (the twin with C1 / s), same CT, through the unloaded state.

    Checked on the FE solves themselves (the grid's whole premise): the twin's
    mesh scaled by 1.5, its tolerance too, against the twin at C1 / 1.5.
    """
    s = 1.5
    a = small_twin
    big = dataclasses.replace(a, mesh=a.mesh.with_nodes(s * a.mesh.nodes), depth_mm=s * a.depth_mm,
                              settings=dataclasses.replace(SMALL, depth_mm=s * SMALL.depth_mm))
    comp = 0.0 if ct is None else 1.0 / ct
    xa = simulate(a.mesh, a.spec(300.0 / s, comp), a.study, a.study.targets[0], unloading_tolerance_mm=0.05)
    xb = simulate(big.mesh, big.spec(300.0, comp), big.study, big.study.targets[0], unloading_tolerance_mm=0.05 * s)
    ua, ub = xa - a.mesh.nodes, xb - big.mesh.nodes
    assert np.abs(ub).max() > 0.03                       # tens of mm: the law is checked at large strain
    assert np.abs(ub - s * ua).max() < 1e-4 * np.abs(ub).max()
    # and the law is not trivially true: the same C1 on the larger breast deforms it differently
    xc = simulate(big.mesh, big.spec(300.0 / s, comp), big.study, big.study.targets[0], unloading_tolerance_mm=0.05 * s)
    assert np.abs((xc - big.mesh.nodes) - s * ua).max() > 0.05 * np.abs(ub).max()


def test_the_twin_axes_are_orthonormal_and_mirror_between_breasts(small_twin):
    L, R = small_twin.basis("L"), small_twin.basis("R")
    for B in (L, R):
        assert np.allclose(B @ B.T, np.eye(3))
    assert np.linalg.det(L) == pytest.approx(1.0) and np.linalg.det(R) == pytest.approx(-1.0)
    a = np.deg2rad(25.0)
    # the wall normal points anterior (-y) and to the breast's side; supine gravity (+y) pushes
    # it towards the wall and to the side, as the twin's supine load does
    assert np.allclose(L[0], (np.sin(a), -np.cos(a), 0.0)) and np.allclose(R[0], (-np.sin(a), -np.cos(a), 0.0))
    g = np.array([0.0, 9.81, 0.0])
    assert np.allclose(L @ g, small_twin.study.targets[0].gravity)
    assert np.allclose(R @ g, small_twin.study.targets[0].gravity)
    assert np.allclose(L @ -g, small_twin.study.source.gravity)


def test_landmarks_are_placed_at_their_measured_depths_scaled_to_their_breast(tmp_path):
    d = read_landmarks(write_table(tmp_path / "t.csv", three_volunteers()))
    twin = build_twin(d, dataclasses.replace(SMALL, depth_mm=None, inclination_deg=None, element_mm=12.0))
    assert twin.depth_mm == pytest.approx(np.median(breast_depth_mm(d)))
    assert twin.inclination_deg == pytest.approx(inclination_deg(d))
    pl = place_landmarks(twin, d)
    assert np.allclose(pl.scale, breast_depth_mm(d) / twin.depth_mm)
    # every landmark but the central one (on the axis, 55 mm under the skin instead of 30) is where
    # its distances say
    assert pl.clipped.tolist() == [False, False, True, False, False, False]
    ok = ~pl.clipped
    assert np.allclose(pl.rib_mm[ok], d.prone_rib_mm[ok])
    assert np.abs(pl.skin_mm[ok] - d.prone_skin_mm[ok]).max() < 1.5 * SMALL.voxel_mm * pl.scale.max()
    assert (pl.element >= 0).all()
    # the central landmark lies on the breast's axis; a 10:00 one on the right breast is lateral (+y) and up
    assert np.allclose(pl.points_mm[2, 1:], 0.0)
    assert pl.points_mm[1, 1] > 0 and pl.points_mm[1, 2] > 0


def test_the_grid_is_exact_at_its_nodes_and_close_between_them(small_twin, tmp_path):
    twin = small_twin
    pts = np.array([[10.0, 5.0, 0.0], [25.0, -8.0, 6.0], [40.0, 0.0, -5.0]])
    from itkbiomech.mesh.locate import PointLocator
    from itkbiomech.population.twin import Placement
    elem, xi = PointLocator(twin.mesh).locate(pts * 1e-3)
    pl = Placement(np.ones(3), pts, pts[:, 0], np.zeros(3), np.zeros(3, bool), elem, xi)
    surf = response_surface(twin, pl, cache_dir=tmp_path)
    assert all(s["ok"] for s in surf.solves)
    assert list(tmp_path.glob("twin-*.npz"))                     # cached, and read back unchanged
    again = response_surface(twin, pl, cache_dir=tmp_path)
    assert np.array_equal(again.displacement_mm, surf.displacement_mm)
    u, out = surf.at(300.0, 1.0 / 2.0e4)
    assert not out.any() and np.allclose(u, surf.displacement_mm[1, 1])
    # between the nodes: against a direct solve at C1 212 Pa (the geometric mean of the
    # first two) on a wall of CT 4e4 (half way in compliance)
    x = simulate(twin.mesh, twin.spec(212.0, 1.0 / 4.0e4), twin.study, twin.study.targets[0],
                 unloading_tolerance_mm=SMALL.unloading_tolerance_mm, unloading_iterations=SMALL.unloading_iterations)
    from itkbiomech.mesh.locate import interpolate_at
    direct = interpolate_at(twin.mesh, (x - twin.mesh.nodes) * 1e3, elem, xi)
    u, out = surf.at(212.0, 1.0 / 4.0e4)
    assert not out.any()
    assert np.linalg.norm(u - direct, axis=1).max() < 0.1 * np.linalg.norm(direct, axis=1).max()
    _, out = surf.at(2000.0, 0.0)
    assert out.all()                                             # beyond the grid: flagged, never extrapolated


def test_bad_twin_settings_are_refused():
    with pytest.raises(InputError, match="c1_grid_pa"):
        TwinSettings(c1_grid_pa=(300.0, 100.0))
    with pytest.raises(InputError, match="ct_grid_pa_per_m"):
        TwinSettings(ct_grid_pa_per_m=(1e3, 1e4))
    with pytest.raises(InputError, match="element_mm"):
        TwinSettings(element_mm=0.0)
    with pytest.raises(InputError, match="depth_mm and inclination_deg"):
        build_twin(None, TwinSettings())


def test_the_curved_twin_sits_on_its_chest_and_places_landmarks_at_their_distances(tmp_path):
    from itkbiomech.model.chest_wall import chest_wall_nodes, wall_signed_distance_mm

    d = read_landmarks(write_table(tmp_path / "t.csv", three_volunteers()))
    st = dataclasses.replace(SMALL, chest_wall="curved", depth_mm=None, inclination_deg=None, element_mm=12.0)
    twin = build_twin(d, st, workdir=tmp_path)
    plane = build_twin(d, dataclasses.replace(st, chest_wall="plane"))
    # the same breast axis: the curved chest's normal at the nipple offset is the plane's normal
    assert twin.inclination_deg == pytest.approx(plane.inclination_deg)
    assert np.allclose(twin.basis("L"), np.eye(3)) and np.allclose(twin.basis("R"), np.diag([-1.0, 1.0, 1.0]))
    wall = twin.study.chest_wall
    nodes = chest_wall_nodes(twin.mesh, wall)
    assert nodes.size > 10
    assert np.abs(wall_signed_distance_mm(wall, twin.mesh.nodes[nodes] * 1e3)).max() < 0.5
    # no tissue behind the chest: every node on the body's side of the wall
    assert wall_signed_distance_mm(wall, twin.mesh.nodes * 1e3).min() > -0.5
    pl = place_landmarks(twin, d)
    assert pl.clipped.tolist() == [False, False, True, False, False, False]
    ok = ~pl.clipped
    assert np.abs(pl.rib_mm[ok] - d.prone_rib_mm[ok]).max() < 0.1
    assert np.abs(pl.skin_mm[ok] - d.prone_skin_mm[ok]).max() < 1.5 * st.voxel_mm * pl.scale.max()
