"""Rigid triangulated surfaces: exact closest points, agreement with the
analytic plane, orientation checks."""

import numpy as np
import pytest

from itkbiomech import (
    Contact,
    Frictionless,
    Gravity,
    InputError,
    NeoHookean,
    Problem,
    RigidPlate,
    Tied,
    fixed,
    prescribed,
    solve,
)
from itkbiomech.mechanics.contact import ContactState
from itkbiomech.mechanics.surface import RigidSurface, closest_points
from itkbiomech.mesh.generators import box_mesh


def _sphere_surface(radius=0.05, n=12):
    """Triangulated sphere (latitude-longitude), outward normals."""
    th = np.linspace(0, np.pi, n + 1)[1:-1]
    ph = np.linspace(0, 2 * np.pi, 2 * n, endpoint=False)
    T, P = np.meshgrid(th, ph, indexing="ij")
    v = np.column_stack([np.sin(T).ravel() * np.cos(P).ravel(), np.sin(T).ravel() * np.sin(P).ravel(),
                         np.cos(T).ravel()])
    v = np.vstack([[0, 0, 1], v, [0, 0, -1]]) * radius
    m = 2 * n
    idx = lambda i, j: 1 + i * m + (j % m)
    tris = [(0, idx(0, j), idx(0, j + 1)) for j in range(m)]
    for i in range(n - 2):
        for j in range(m):
            tris += [(idx(i, j), idx(i + 1, j), idx(i + 1, j + 1)), (idx(i, j), idx(i + 1, j + 1), idx(i, j + 1))]
    last = len(v) - 1
    tris += [(last, idx(n - 2, j + 1), idx(n - 2, j)) for j in range(m)]
    return v, np.array(tris)


def _brute_force(surface, p):
    t = len(surface.triangles)
    ptr = np.arange(len(p) + 1) * t
    cand = np.tile(np.arange(t), len(p))
    return closest_points(np.ascontiguousarray(p), surface.vertices, surface.triangles, ptr, cand)


def test_closest_points_match_brute_force_on_a_sphere():
    v, t = _sphere_surface()
    s = RigidSurface(v, t)
    rng = np.random.default_rng(3)
    p = rng.normal(size=(400, 3))
    p *= (rng.uniform(0.2, 2.0, 400) * 0.05 / np.linalg.norm(p, axis=1))[:, None]
    cp, n, g, _ = s.project(p, 0.0)
    cp_bf, _ = _brute_force(s, p)
    assert np.allclose(cp, cp_bf, atol=1e-14)
    # outward normals: the gap is the signed distance, positive outside, for
    # points whose closest point lies inside a facet
    dist = np.linalg.norm(p - cp, axis=1)
    r = np.linalg.norm(p, axis=1)
    assert np.all(np.sign(g[np.abs(r - 0.05) > 0.005]) == np.sign(r - 0.05)[np.abs(r - 0.05) > 0.005])
    assert np.all(np.abs(g) <= dist + 1e-15)


def test_inconsistent_normals_are_rejected():
    v, t = _sphere_surface(n=6)
    t = t.copy()
    t[5] = t[5][[0, 2, 1]]
    with pytest.raises(InputError, match="inconsistent"):
        RigidSurface(v, t)


def _square(z=0.0, half=0.1, flip=False, **kw):
    v = np.array([[-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]])
    return RigidSurface(v, np.array([[0, 1, 2], [0, 2, 3]]), flip=flip, **kw)


@pytest.mark.parametrize("law", [Frictionless(1e8), Tied(1e8, 1e6)])
def test_triangulated_plane_equals_rigid_plate(law):
    """The same problem with the master as an analytic plate and as two triangles."""
    L = 0.02
    mesh = box_mesh((3, 3, 3), (L, L, L), origin=(-L / 2, -L / 2, 0.0))
    top = [fixed("zmax", "xy"), prescribed("zmax", -0.2 * L, "z")]      # pressed down 20 %
    results = []
    for master in (RigidPlate((0, 0, 0), (0, 0, 1)), _square()):
        c = Contact(master, law, slave="zmin")
        prob = Problem(mesh, NeoHookean(c1=1e3), top, contacts=[c])
        results.append(solve(prob, n_steps=3).positions)
    assert np.abs(results[0] - results[1]).max() < 1e-10


def test_surface_tangent_matches_finite_differences(assert_contact_tangent):
    mesh = box_mesh((2, 2, 1), (0.1, 0.1, 0.05), origin=(-0.05, -0.05, 0.0))
    v, t = _sphere_surface(radius=0.2, n=10)
    surf = RigidSurface(v + np.array([0.0, 0.0, -0.2 + 0.002]), t, translation=(0.01, 0.0, 0.003))
    for law in (Frictionless(10.0), Tied(10.0, 7.0)):
        st = ContactState(Contact(surf, law, slave="zmin"), mesh, mesh.nodes.ravel())
        x = mesh.nodes.ravel() + 0.002 * np.random.default_rng(0).standard_normal(mesh.nodes.size)
        # within a facet the normal is constant: the tangent is exact
        assert_contact_tangent(st, x, 0.5, h=1e-8, atol=1e-6)


def test_flipped_surface_is_reported_as_penetration():
    L = 0.02
    mesh = box_mesh((2, 2, 2), (L, L, L), origin=(-L / 2, -L / 2, 0.001))
    c = Contact(_square(flip=True), Frictionless(1e7), slave="zmin")
    with pytest.raises(InputError, match="penetrates"):
        solve(Problem(mesh, NeoHookean(c1=1e3), [fixed("zmax")], [Gravity((0, 0, -9.81))], contacts=[c]))


def test_tied_to_a_curved_triangulation_matches_the_fixed_base():
    """A block whose base lies on a cylinder (R = 50 mm), tied to that cylinder
    triangulated through the base nodes (every slave node on facet edges, the
    facet normal jumping between neighbours as nodes move), with CT = 1e9 Pa/m:
    under a sideways gravity it matches the block with its base fixed, within
    1 % of the largest displacement (the tied_limits criterion). The springs
    keep each node's starting normal, so facet switches do not stall Newton."""
    L, n, R = 0.02, 4, 0.05
    mesh = box_mesh((n, n, 3), (L, L, L), origin=(-L / 2, -L / 2, 0.0))
    X = mesh.nodes.copy()
    X[:, 2] -= X[:, 0] ** 2 / (2 * R) * (1 - X[:, 2] / L)          # curved base, flat top
    mesh = mesh.with_nodes(X)
    g = np.linspace(-L / 2, L / 2, n + 1)
    gx, gy = np.meshgrid(g, g, indexing="ij")
    v = np.column_stack([gx.ravel(), gy.ravel(), -gx.ravel() ** 2 / (2 * R)])
    idx = np.arange(gx.size).reshape(gx.shape)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[:-1, 1:], idx[1:, 1:]
    tris = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)])
    wall = RigidSurface(v, tris)
    load = [Gravity((60.0, 20.0, -9.81))]
    mat = NeoHookean(c1=1e3)
    fixed_sol = solve(Problem(mesh, mat, [fixed("zmin")], load), n_steps=2)
    tied_sol = solve(Problem(mesh, mat, [], load, contacts=[Contact(wall, Tied(1e9, 1e9), slave="zmin")]),
                     n_steps=2)
    assert tied_sol.converged
    umax = np.linalg.norm(fixed_sol.displacement, axis=1).max()
    assert umax > 0.05 * L
    assert np.abs(tied_sol.positions - fixed_sol.positions).max() < 0.01 * umax
    # A soft tangential spring (CT = 100 kPa/m, CN = 1 GPa/m) and a stronger pull:
    # the base slides over several facets and stays on the curved wall
    # (the analytic cylinder), since the tangent plane follows each node.
    soft = Problem(mesh, mat, [], [Gravity((20.0, 5.0, -9.81))],
                   contacts=[Contact(wall, Tied(1e9, 1e5), slave="zmin")])
    sol = solve(soft, n_steps=2)
    assert sol.converged
    base = mesh.node_set("zmin")
    xb = sol.positions[base]
    assert np.abs(sol.displacement[base, 0]).max() > L / n               # slid past a facet
    inside = np.abs(xb[:, 0]) < L / 2                                    # still over the triangulation
    off = np.abs(xb[inside, 2] + xb[inside, 0] ** 2 / (2 * R))
    assert off.max() < 0.05e-3
