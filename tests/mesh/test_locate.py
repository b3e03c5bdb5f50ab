"""Point location in meshes (no ITK): the exact inverse of the element map."""

import numpy as np
import pytest

from itkbiomech.errors import InputError
from itkbiomech.mesh import Mesh, box_mesh, quadratic_tetrahedra, tetrahedralize
from itkbiomech.mesh.locate import PointLocator, rasterize_nodal_field


def _meshes():
    hexes = box_mesh((4, 3, 3), (1.0, 0.8, 0.6))
    tets = tetrahedralize(hexes)
    return {"hexahedron": hexes, "tetra": tets, "tetra10": quadratic_tetrahedra(tets)}


def _deform(X):
    # smooth, non-affine, orientation preserving
    return X + 0.08 * np.sin(2.5 * X[:, [1, 2, 0]]) + 0.05 * X[:, [2, 0, 1]] ** 2


@pytest.mark.parametrize("kind", ["hexahedron", "tetra", "tetra10"])
def test_locate_inverts_the_element_map(kind):
    mesh = _meshes()[kind]
    x = _deform(mesh.nodes)
    rng = np.random.default_rng(0)
    P = rng.uniform([0.02, 0.02, 0.02], [0.98, 0.78, 0.58], (3000, 3))
    ref = PointLocator(mesh)
    e, xi = ref.locate(P)
    assert (e >= 0).all()
    # the reference map is the identity interpolation of the reference nodes
    assert np.abs(ref.interpolate(mesh.nodes, e, xi) - P).max() < 1e-12
    p = ref.interpolate(x, e, xi)                    # push forward
    loc = PointLocator(mesh, x)
    e2, xi2 = loc.locate(p)
    assert (e2 >= 0).all()
    assert np.abs(loc.interpolate(mesh.nodes, e2, xi2) - P).max() < 1e-10   # pull back


def test_linear_field_is_reproduced_exactly():
    # any isoparametric element interpolates a linear nodal field exactly
    mesh = _meshes()["tetra10"]
    x = _deform(mesh.nodes)
    A = np.array([[1.0, 2.0, -1.0], [0.5, 0.0, 3.0]])
    vals = x @ A.T
    loc = PointLocator(mesh, x)
    P = x[mesh.elements[:, :4]].mean(axis=1)      # straight-tet centroids lie inside curved tets here
    e, xi = loc.locate(P)
    ok = e >= 0
    assert ok.mean() > 0.9
    assert np.abs(loc.interpolate(vals, e[ok], xi[ok]) - P[ok] @ A.T).max() < 1e-10


@pytest.mark.parametrize("kind", ["hexahedron", "tetra10"])
def test_rasterisation_agrees_with_the_point_locator(kind):
    mesh = _meshes()[kind]
    x = _deform(mesh.nodes)
    n = 24
    lo, h = -0.2, 1.5 / (n - 1)
    idx = (x - lo) / h                                  # grid point (i,j,k) at lo + h*(i,j,k)
    field, owner = rasterize_nodal_field(mesh, idx, mesh.nodes, (n, n, n))
    k, j, i = np.meshgrid(np.arange(n), np.arange(n), np.arange(n), indexing="ij")
    P = lo + h * np.stack([i, j, k], axis=-1).reshape(-1, 3)
    loc = PointLocator(mesh, x)
    e, xi = loc.locate(P)
    inside = owner.reshape(-1) >= 0
    assert inside.sum() > 1000
    np.testing.assert_array_equal(inside, e >= 0)
    assert np.abs(field.reshape(-1, 3)[inside] - loc.interpolate(mesh.nodes, e[inside], xi[inside])).max() < 1e-10
    assert np.all(field.reshape(-1, 3)[~inside] == 0)


def test_curved_tetra10_bulging_past_its_nodes_is_found():
    # One quadratic tet with the three mid-edge nodes of its face z = 0 pushed
    # down by d: the face centre bulges to z = -4/3 d, past every node (the
    # lowest node is at -d), so a box of the nodes would miss it.

    corners = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    edges = [(0, 1), (1, 2), (0, 2), (0, 3), (1, 3), (2, 3)]
    nodes = np.vstack([corners] + [0.5 * (corners[a] + corners[b]) for a, b in edges])
    d = 0.1
    nodes[4:7, 2] = -d                       # mid nodes of edges (0,1), (1,2), (0,2)
    mesh = Mesh(nodes, np.arange(10)[None, :], "tetra10")
    p = np.array([[1 / 3, 1 / 3, -1.25 * d]])
    assert p[0, 2] < nodes[:, 2].min()
    e, xi = PointLocator(mesh).locate(p)
    assert e[0] == 0
    # and the rasteriser, in index space with the point on the grid
    h = 0.05 * d
    idx = (nodes - p[0]) / h + 5.0
    _, owner = rasterize_nodal_field(mesh, idx, nodes, (11, 11, 11))
    assert owner[5, 5, 5] == 0
    # below the bulge is outside
    e, _ = PointLocator(mesh).locate(np.array([[1 / 3, 1 / 3, -1.4 * d]]))
    assert e[0] == -1


def test_locate_rejects_bad_points():
    mesh = _meshes()["hexahedron"]
    loc = PointLocator(mesh)
    with pytest.raises(InputError, match=r"shape \(n, 3\)"):
        loc.locate(np.zeros((4, 2)))
    with pytest.raises(InputError, match="non-finite"):
        loc.locate(np.array([[np.nan, 0, 0]]))
    with pytest.raises(InputError, match="one row per mesh node"):
        PointLocator(mesh, np.zeros((3, 3)))
    e, _ = loc.locate(np.array([[5.0, 5.0, 5.0]]))
    assert e[0] == -1
