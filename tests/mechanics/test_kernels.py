"""Element kernels against finite differences of themselves at a random state:
the residual is the gradient of the strain energy and the tangent the
Jacobian of the residual (consistent linearisation: quadratic Newton)."""

import numpy as np
import pytest

from itkbiomech.errors import InputError
from itkbiomech.mechanics.assembly import Assembler
from itkbiomech.mesh.generators import box_mesh, quadratic_tetrahedra, tetrahedralize


def _meshes():
    hexm = box_mesh((2, 1, 1), (1.0, 0.7, 0.6))
    return {"hexahedron": hexm, "tetra": tetrahedralize(hexm),
            "tetra10": quadratic_tetrahedra(tetrahedralize(hexm))}


def _check_against_finite_differences(asm, mesh, rng):
    """At a random strained state: residual = energy gradient, tangent =
    residual Jacobian (central differences), tangent symmetric. Returns the
    finite-difference tangent."""
    F = np.array([[1.3, 0.2, 0.0], [-0.1, 0.8, 0.15], [0.05, 0.0, 1.1]])
    x = (mesh.nodes @ F.T + 0.02 * rng.standard_normal(mesh.nodes.shape)).ravel()
    r, K, W, bad = asm.assemble(x)
    assert bad.size == 0
    h = 1e-6
    Kfd = np.empty((asm.n_dof, asm.n_dof))
    grad = np.empty(asm.n_dof)
    for j in range(asm.n_dof):
        xp, xm = x.copy(), x.copy()
        xp[j] += h
        xm[j] -= h
        rp, _, Wp, _ = asm.assemble(xp, tangent=False)
        rm, _, Wm, _ = asm.assemble(xm, tangent=False)
        Kfd[:, j] = (rp - rm) / (2 * h)
        grad[j] = (Wp - Wm) / (2 * h)
    Kd = K.toarray()
    assert np.abs(grad - r).max() < 1e-7 * np.abs(r).max()
    assert np.abs(Kd - Kfd).max() < 1e-6 * np.abs(Kfd).max()
    assert np.abs(Kd - Kd.T).max() < 1e-12 * np.abs(Kd).max()
    return Kfd


@pytest.mark.parametrize("cell", ["hexahedron", "tetra", "tetra10"])
@pytest.mark.parametrize("mean_dilatation", [True, False])
@pytest.mark.parametrize("fibres", [False, True])
def test_tangent_and_residual_are_consistent(cell, mean_dilatation, fibres):
    mesh = _meshes()[cell]
    ng = mesh.cell_type.n_gauss
    rng = np.random.default_rng(1)
    shape = (mesh.n_elements, ng)
    c1 = rng.uniform(0.5, 2.0, shape)                        # heterogeneous per Gauss point
    kappa = rng.uniform(20.0, 60.0, shape)
    c2 = fibre = None
    if fibres:                                               # transversely isotropic points
        c2 = rng.uniform(0.5, 3.0, shape)
        fibre = rng.standard_normal(shape + (3,))
        fibre /= np.linalg.norm(fibre, axis=2, keepdims=True)
    asm = Assembler(mesh, c1, kappa, mean_dilatation=mean_dilatation, c2=c2, fibre=fibre)
    _check_against_finite_differences(asm, mesh, rng)


def test_reference_state_is_stress_free():
    mesh = box_mesh((2, 2, 2), (1.0, 1.0, 1.0))
    asm = Assembler(mesh, np.ones((8, 8)), np.full((8, 8), 1e3))
    r, K, W, bad = asm.assemble(mesh.nodes)
    assert np.abs(r).max() < 1e-12 and W == pytest.approx(0.0, abs=1e-12)


def test_inverted_state_is_flagged_not_nan():
    mesh = box_mesh((1, 1, 1), (1.0, 1.0, 1.0))
    asm = Assembler(mesh, np.ones((1, 8)), np.full((1, 8), 1e3))
    x = mesh.nodes.copy()
    x[:, 2] *= -1.0                                          # mirror: det F < 0
    r, K, W, bad = asm.assemble(x)
    assert bad.tolist() == [0] and K is None and W == np.inf


def test_rigid_rotation_gives_no_stress():
    mesh = box_mesh((2, 2, 1), (1.0, 1.0, 0.5))
    asm = Assembler(mesh, np.ones((4, 8)), np.full((4, 8), 1e3))
    t = 0.7
    R = np.array([[np.cos(t), -np.sin(t), 0], [np.sin(t), np.cos(t), 0], [0, 0, 1]])
    r, _, W, _ = asm.assemble(mesh.nodes @ R.T + 0.3)
    assert np.abs(r).max() < 1e-10 and abs(W) < 1e-10


@pytest.mark.parametrize("fibres,weight", [(False, 1.0), (True, 1.0), (False, 0.4)])
def test_average_nodal_pressure_tangent_and_residual_are_consistent(fibres, weight):
    """ANP tetrahedra: residual = energy gradient, tangent = residual Jacobian,
    and the tangent really reaches beyond the element graph (two-ring); also
    for a blend with the standard element (``nodal_weight`` < 1)."""
    mesh = tetrahedralize(box_mesh((3, 2, 2), (1.0, 0.7, 0.6)))
    rng = np.random.default_rng(2)
    shape = (mesh.n_elements, 1)
    c1 = rng.uniform(0.5, 2.0, shape)
    kappa = rng.uniform(20.0, 60.0, shape)                  # heterogeneous: nodal kappa is a volume mean
    c2 = fibre = None
    if fibres:
        c2 = rng.uniform(0.5, 3.0, shape)
        fibre = rng.standard_normal(shape + (3,))
        fibre /= np.linalg.norm(fibre, axis=2, keepdims=True)
    asm = Assembler(mesh, c1, kappa, formulation="average_nodal_pressure", c2=c2, fibre=fibre,
                    nodal_weight=weight)
    Kfd = _check_against_finite_differences(asm, mesh, rng)
    # node pairs that share no element but a neighbour carry stiffness
    one_ring = Assembler(mesh, c1, kappa, formulation="standard")
    ring = np.zeros((mesh.n_nodes, mesh.n_nodes), dtype=bool)
    for a in range(mesh.n_nodes):
        ring[a, one_ring.node_cols[one_ring.node_rowptr[a]:one_ring.node_rowptr[a + 1]]] = True
    blocks = np.abs(Kfd).reshape(mesh.n_nodes, 3, mesh.n_nodes, 3).max(axis=(1, 3))
    assert blocks[~ring].max() > 1e-3 * blocks.max()


def test_average_nodal_pressure_matches_the_standard_element_for_uniform_strain():
    """Under a homogeneous deformation every nodal J equals the element J, so
    ANP and the standard tetrahedron give the same forces and energy."""
    mesh = tetrahedralize(box_mesh((2, 2, 2), (1.0, 1.0, 1.0)))
    c1 = np.ones((mesh.n_elements, 1))
    kappa = np.full((mesh.n_elements, 1), 50.0)
    F = np.array([[1.2, 0.1, 0.0], [0.0, 0.9, 0.1], [0.05, 0.0, 1.05]])
    x = (mesh.nodes @ F.T).ravel()
    r_std, _, W_std, _ = Assembler(mesh, c1, kappa, formulation="standard").assemble(x)
    for w in (1.0, 0.3):
        r_anp, _, W_anp, _ = Assembler(mesh, c1, kappa, formulation="average_nodal_pressure",
                                       nodal_weight=w).assemble(x)
        assert np.abs(r_anp - r_std).max() < 1e-12 * np.abs(r_std).max()
        assert W_anp == pytest.approx(W_std, rel=1e-12)


def test_average_nodal_pressure_is_refused_for_hexahedra():
    mesh = box_mesh((1, 1, 1), (1.0, 1.0, 1.0))
    with pytest.raises(InputError, match="linear tetrahedra"):
        Assembler(mesh, np.ones((1, 8)), np.ones((1, 8)), formulation="average_nodal_pressure")


def _element_pressure_assemblers():
    """One pressure per element: Q1/P0 hexahedra (neo-Hookean, with fibres,
    and the general-law kernel with an Ogden law) and the standard linear
    tetrahedron."""
    from itkbiomech import Hyperelastic, Problem

    hexm, tet = _meshes()["hexahedron"], _meshes()["tetra"]
    rng = np.random.default_rng(3)
    out = {}
    for name, mesh, md in (("hexahedron", hexm, True), ("tetra", tet, False)):
        shape = (mesh.n_elements, mesh.cell_type.n_gauss)
        out[name] = Assembler(mesh, rng.uniform(0.5, 2.0, shape), rng.uniform(20.0, 60.0, shape),
                              mean_dilatation=md)
    shape = (hexm.n_elements, hexm.cell_type.n_gauss)
    fib = rng.standard_normal(shape + (3,))
    out["hexahedron-fibres"] = Assembler(hexm, np.ones(shape), np.full(shape, 40.0), c2=np.full(shape, 2.0),
                                         fibre=fib / np.linalg.norm(fib, axis=2, keepdims=True))
    prob = Problem(hexm, Hyperelastic(law="ogden", parameters=(1.0, 4.0, -0.1, -3.0), kappa=40.0))
    c1, kappa, _ = prob.gauss_point_properties()
    out["hexahedron-ogden"] = Assembler(hexm, c1, kappa, law_terms=prob.gauss_point_laws())
    return out


@pytest.mark.parametrize("name", ["hexahedron", "tetra", "hexahedron-fibres", "hexahedron-ogden"])
def test_mixed_pressure_tangent_against_the_volume_hessian(name):
    """The tangent of the mixed (u, p) iteration: with the element pressures
    given (``pressure=``) forces and energy are those of the element's own
    formulation, the geometric pressure gives back its tangent, and another
    pressure changes the tangent by (p' - p) d2v_e/dx2, here against central
    differences of dv_e/dx from ``element_volumes`` (another kernel).
    ``linearised_pressure``'s change along dx is the derivative of the
    geometric pressure kappa_e (v_e / V_e - 1) along dx."""
    from itkbiomech.mechanics import kernels

    asm = _element_pressure_assemblers()[name]
    mesh = asm.mesh
    rng = np.random.default_rng(4)
    F = np.array([[1.2, 0.1, 0.0], [-0.1, 0.85, 0.1], [0.05, 0.0, 1.05]])
    x = (mesh.nodes @ F.T + 0.02 * rng.standard_normal(mesh.nodes.shape)).ravel()
    dx = 0.05 * rng.standard_normal(x.size)
    p, p_lin = asm.linearised_pressure(x, dx)
    h = 1e-6
    pp, _ = asm.linearised_pressure(x + h * dx, dx)
    pm, _ = asm.linearised_pressure(x - h * dx, dx)
    np.testing.assert_allclose(p_lin - p, (pp - pm) / (2 * h), rtol=1e-6, atol=1e-9 * np.abs(p).max())
    r0, K0, W0, _ = asm.assemble(x)
    rg, Kg, Wg, _ = asm.assemble(x, pressure=p)
    assert np.abs((Kg - K0).toarray()).max() < 1e-12 * np.abs(K0.toarray()).max()
    q = p + rng.uniform(-5.0, 5.0, p.shape)
    r1, K1, W1, _ = asm.assemble(x, pressure=q)
    np.testing.assert_array_equal(r1, r0)
    assert W1 == W0
    # (K(q) - K(p)) w = sum_e (q_e - p_e) d/dx (dv_e/dx) w
    w = rng.standard_normal(x.size)
    conn = mesh.elements
    ne, ng, nn = conn.shape[0], asm.dNdX.shape[1], asm.dNdX.shape[2]

    def gv(y):
        out = (np.empty(ne), np.empty((ne, nn, 3)), np.empty((ne, ng, nn, 3)), np.empty((ne, ng)))
        kernels.element_volumes(y.reshape(-1, 3), conn, asm.dNdX, asm.w0, *out)
        return out[1]

    dG = (gv(x + h * w) - gv(x - h * w)) / (2 * h)
    expect = np.zeros_like(mesh.nodes)
    np.add.at(expect, conn.ravel(), ((q - p)[:, None, None] * dG).reshape(-1, 3))
    got = (K1 - K0) @ w
    assert np.abs(got - expect.ravel()).max() < 1e-6 * np.abs(expect).max()
    with pytest.raises(ValueError, match="pressure must have shape"):
        asm.assemble(x, pressure=q[:-1])


def test_linearised_pressure_is_refused_without_one_pressure_per_element():
    hexm = _meshes()["hexahedron"]
    shape = (hexm.n_elements, hexm.cell_type.n_gauss)
    asm = Assembler(hexm, np.ones(shape), np.full(shape, 40.0), mean_dilatation=False)
    assert not asm.element_pressure
    with pytest.raises(InputError, match="one pressure per element"):
        asm.linearised_pressure(hexm.nodes.ravel(), np.zeros(3 * hexm.n_nodes))
