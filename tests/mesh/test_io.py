"""Mesh file I/O: meshio round trips, units, orientation repair, NiftySim models.

Each file written here is read back through meshio directly (not only through
our own reader), and the NiftySim reader is checked against the independent
legacy VTK export of the same breast mesh.
"""

from __future__ import annotations

import meshio
import numpy as np
import pytest

from itkbiomech.errors import InputError, MeshError
from itkbiomech.mesh.core import Mesh
from itkbiomech.mesh.io import read_mesh, read_niftysim_model, write_mesh


# --------------------------------------------------------------- fixtures
def hex_block(n=2, h=0.01):
    """An n x n x n block of cubes of side ``h`` m, VTK hexahedron order."""
    g = np.arange(n + 1)
    x, y, z = np.meshgrid(g, g, g, indexing="ij")
    nodes = np.column_stack([x.ravel(), y.ravel(), z.ravel()]) * h
    idx = lambda i, j, k: (i * (n + 1) + j) * (n + 1) + k  # noqa: E731
    elements = [[idx(i, j, k), idx(i + 1, j, k), idx(i + 1, j + 1, k), idx(i, j + 1, k),
                 idx(i, j, k + 1), idx(i + 1, j, k + 1), idx(i + 1, j + 1, k + 1), idx(i, j + 1, k + 1)]
                for i in range(n) for j in range(n) for k in range(n)]
    labels = np.arange(n ** 3) % 3 + 1
    return Mesh(nodes=nodes, elements=np.array(elements), cell="hexahedron", element_labels=labels)


def cube_tets(side):
    """Unit cube (scaled by ``side``) split into 6 positively oriented tets (Kuhn)."""
    corners = np.array([[i, j, k] for k in (0, 1) for j in (0, 1) for i in (0, 1)], float) * side
    c = lambda i, j, k: i + 2 * j + 4 * k  # noqa: E731
    tets = []
    for path in ([0, 1, 2], [0, 2, 1], [1, 0, 2], [1, 2, 0], [2, 0, 1], [2, 1, 0]):
        p = [0, 0, 0]
        chain = [c(*p)]
        for axis in path:
            p[axis] = 1
            chain.append(c(*p))
        tets.append(chain)
    tets = np.array(tets)
    v = signed_volumes(corners, tets)
    tets[v < 0] = tets[v < 0][:, [0, 2, 1, 3]]
    return corners, tets


def signed_volumes(nodes, tets):
    p = nodes[tets[:, :4]]
    return np.einsum("ij,ij->i", np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), p[:, 3] - p[:, 0]) / 6


TET10_EDGES = [(0, 1), (1, 2), (0, 2), (0, 3), (1, 3), (2, 3)]


def to_tet10(nodes, tets):
    """Straight-sided tetra10 elements, with the mid-edge nodes in VTK order."""
    mids, index, conn = [], {}, []
    for t in tets:
        row = list(t)
        for a, b in TET10_EDGES:
            key = tuple(sorted((t[a], t[b])))
            if key not in index:
                index[key] = len(nodes) + len(mids)
                mids.append(0.5 * (nodes[t[a]] + nodes[t[b]]))
            row.append(index[key])
        conn.append(row)
    return np.vstack([nodes, mids]), np.array(conn)


# --------------------------------------------------------------- round trip
@pytest.mark.parametrize("suffix", [".vtu", ".vtk"])
def test_hex_round_trip_keeps_nodes_connectivity_labels_and_fields(tmp_path, suffix):
    mesh = hex_block()
    rng = np.random.default_rng(0)
    temperature = rng.random(mesh.n_nodes)
    stress = rng.random((mesh.n_elements, 6))
    u = 1e-3 * rng.standard_normal((mesh.n_nodes, 3))
    path = write_mesh(tmp_path / f"block{suffix}", mesh, point_data={"temperature": temperature},
                      cell_data={"stress": stress}, displacement=u)

    back = read_mesh(path)
    assert back.cell == "hexahedron"
    np.testing.assert_allclose(back.nodes, mesh.nodes, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(back.elements, mesh.elements)
    np.testing.assert_array_equal(back.element_labels, mesh.element_labels)

    raw = meshio.read(path)
    np.testing.assert_allclose(raw.point_data["temperature"], temperature, rtol=1e-12)
    np.testing.assert_allclose(raw.cell_data["stress"][0], stress, rtol=1e-12)
    np.testing.assert_array_equal(np.ravel(raw.cell_data["label"][0]), mesh.element_labels)
    # Displacement in the file's length unit (mm), so Warp By Vector needs no scale.
    np.testing.assert_allclose(raw.point_data["displacement"], u * 1e3, rtol=1e-12)


def test_write_in_mm_scales_coordinates_by_1000(tmp_path):
    mesh = hex_block(n=1, h=0.02)
    write_mesh(tmp_path / "mm.vtu", mesh)
    write_mesh(tmp_path / "m.vtu", mesh, length_unit="m")
    np.testing.assert_allclose(meshio.read(tmp_path / "mm.vtu").points, mesh.nodes * 1000, rtol=1e-15)
    np.testing.assert_allclose(meshio.read(tmp_path / "m.vtu").points, mesh.nodes, rtol=1e-15)
    # Reading back with the matching unit gives metres again.
    np.testing.assert_allclose(read_mesh(tmp_path / "m.vtu", length_unit="m").nodes, mesh.nodes)
    assert read_mesh(tmp_path / "mm.vtu").bounding_box_diagonal() == pytest.approx(0.02 * 3 ** 0.5)


def test_write_rejects_fields_of_the_wrong_shape_naming_them(tmp_path):
    mesh = hex_block()
    with pytest.raises(InputError, match="'pressure'"):
        write_mesh(tmp_path / "a.vtu", mesh, point_data={"pressure": np.zeros(mesh.n_nodes - 1)})
    with pytest.raises(InputError, match="'strain'"):
        write_mesh(tmp_path / "a.vtu", mesh, cell_data={"strain": np.zeros((mesh.n_nodes, 6))})
    with pytest.raises(InputError, match="displacement"):
        write_mesh(tmp_path / "a.vtu", mesh, displacement=np.zeros((mesh.n_nodes, 2)))
    with pytest.raises(InputError, match="'label'"):
        write_mesh(tmp_path / "a.vtu", mesh, cell_data={"label": mesh.element_labels})
    with pytest.raises(InputError, match="length_unit"):
        write_mesh(tmp_path / "a.vtu", mesh, length_unit="inch")
    with pytest.raises(InputError, match="does not exist"):
        write_mesh(tmp_path / "nowhere" / "a.vtu", mesh)


# --------------------------------------------------------------- orientation
def test_inverted_tet_is_reoriented_and_volume_is_the_cube(tmp_path):
    side = 0.01  # m
    nodes, tets = cube_tets(side)
    tets[2] = tets[2][[0, 2, 1, 3]]
    assert (signed_volumes(nodes, tets) < 0).sum() == 1
    meshio.write(tmp_path / "tets.vtu", meshio.Mesh(nodes * 1e3, [("tetra", tets)],
                                                    cell_data={"tissue": [np.arange(6) + 10]}))
    with pytest.warns(UserWarning, match="reoriented 1 of 6"):
        mesh = read_mesh(tmp_path / "tets.vtu")
    assert np.all(signed_volumes(mesh.nodes, mesh.elements) > 0)
    assert mesh.element_volumes().sum() == pytest.approx(side ** 3, rel=1e-12)
    np.testing.assert_array_equal(mesh.element_labels, np.arange(6) + 10)
    # Same vertex set per element: only the order changed.
    np.testing.assert_array_equal(np.sort(mesh.elements, axis=1), np.sort(tets, axis=1))


def test_inverted_tet10_is_reoriented_with_its_edge_nodes(tmp_path):
    side = 0.01
    nodes, tets = cube_tets(side)
    nodes10, tets10 = to_tet10(nodes, tets)
    # Invert element 4 as a mesher with the opposite orientation would write
    # it: corners 1 and 2 swapped, and the mid-edge nodes with them.
    tets10[4] = tets10[4][[0, 2, 1, 3, 6, 5, 4, 7, 9, 8]]
    meshio.write(tmp_path / "t10.vtu", meshio.Mesh(nodes10 * 1e3, [("tetra10", tets10)]))
    with pytest.warns(UserWarning, match="reoriented 1 of 6 tetra10"):
        mesh = read_mesh(tmp_path / "t10.vtu")
    assert mesh.cell == "tetra10"
    assert np.all(mesh.gauss_jacobians() > 0)
    assert mesh.element_volumes().sum() == pytest.approx(side ** 3, rel=1e-12)
    # Every mid-edge node sits at the middle of the VTK edge it stands for.
    for k, (a, b) in enumerate(TET10_EDGES):
        np.testing.assert_allclose(mesh.nodes[mesh.elements[:, 4 + k]],
                                   0.5 * (mesh.nodes[mesh.elements[:, a]] + mesh.nodes[mesh.elements[:, b]]),
                                   atol=1e-15)


def test_inverted_hex_raises(tmp_path):
    mesh = hex_block(n=1)
    bad = mesh.elements.copy()[:, [4, 5, 6, 7, 0, 1, 2, 3]]   # mirrored in z
    meshio.write(tmp_path / "bad.vtu", meshio.Mesh(mesh.nodes * 1e3, [("hexahedron", bad)]))
    with pytest.raises(MeshError, match="inverted"):
        read_mesh(tmp_path / "bad.vtu")


# --------------------------------------------------------------- errors
def test_missing_file_names_the_path(tmp_path):
    path = tmp_path / "no_such_mesh.vtu"
    with pytest.raises(MeshError, match="no_such_mesh.vtu"):
        read_mesh(path)


def test_surface_only_mesh_is_rejected(tmp_path):
    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
    tri = np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]])
    meshio.write(tmp_path / "skin.vtu", meshio.Mesh(pts, [("triangle", tri)]))
    with pytest.raises(MeshError, match="no volumetric cells.*triangle"):
        read_mesh(tmp_path / "skin.vtu")


def test_mixed_volumetric_types_are_rejected_naming_them(tmp_path):
    mesh = hex_block(n=1)
    tet = np.array([[0, 1, 2, 4]])
    meshio.write(tmp_path / "mixed.vtu",
                 meshio.Mesh(mesh.nodes, [("hexahedron", mesh.elements), ("tetra", tet)]))
    with pytest.raises(MeshError, match=r"mixed\.vtu.*\['hexahedron', 'tetra'\]"):
        read_mesh(tmp_path / "mixed.vtu")


def test_surface_cells_are_ignored_and_blocks_concatenated(tmp_path):
    nodes, tets = cube_tets(1.0)
    tri = np.array([[0, 1, 2]])
    meshio.write(tmp_path / "gmsh_like.vtu", meshio.Mesh(
        nodes, [("triangle", tri), ("tetra", tets[:2]), ("tetra", tets[2:])],
        cell_data={"gmsh:physical": [np.array([99]), np.array([1, 1]), np.array([2, 2, 2, 2])]}))
    mesh = read_mesh(tmp_path / "gmsh_like.vtu", length_unit="m")
    np.testing.assert_array_equal(mesh.elements, tets)
    np.testing.assert_array_equal(mesh.element_labels, [1, 1, 2, 2, 2, 2])
    with pytest.raises(MeshError, match="no cell data 'regions'"):
        read_mesh(tmp_path / "gmsh_like.vtu", label_field="regions")


def test_labels_default_to_one(tmp_path):
    nodes, tets = cube_tets(1.0)
    meshio.write(tmp_path / "plain.vtu", meshio.Mesh(nodes, [("tetra", tets)]))
    np.testing.assert_array_equal(read_mesh(tmp_path / "plain.vtu").element_labels, np.ones(6))


# --------------------------------------------------------------- NiftySim, synthetic
def niftysim_xml(nodes_mm, tets, *, sets=None, num_nodes=None, extra=""):
    sets = sets if sets is not None else [list(range(len(tets)))]
    n = len(nodes_mm) if num_nodes is None else num_nodes
    body = ['<Model><SystemParams><TimeStep>0.0001</TimeStep><TotalTime>2</TotalTime>'
            '<DampingCoeff>0.5</DampingCoeff><Density>0.00000104</Density></SystemParams>',
            f'<Nodes DOF="3" NumNodes="{n}">{" ".join(map(str, np.ravel(nodes_mm)))}</Nodes>',
            f'<Elements Type="T4" NumEls="{len(tets)}">{" ".join(map(str, np.ravel(tets)))}</Elements>']
    for k, s in enumerate(sets):
        body.append(f'<ElementSet Size="{len(s)}">{" ".join(map(str, s))}<Material Type="NH">'
                    f'<ElasticParams NumParams="2">{0.1 * (k + 1)} {50.0 * (k + 1)}</ElasticParams>'
                    f'</Material></ElementSet>')
    body.append(extra + "</Model>")
    return "".join(body)


def test_niftysim_synthetic_model_in_si_units(tmp_path):
    nodes, tets = cube_tets(10.0)   # mm
    extra = ('<Constraint DOF="0" Type="Fix" NumNodes="2"><Nodes>0 2</Nodes></Constraint>'
             '<Constraint DOF="0" Type="Fix" NumNodes="1"><Nodes>4</Nodes></Constraint>'
             '<Constraint Type="Gravity" LoadShape="STEP" NumNodes="8"><Nodes>0 1 2 3 4 5 6 7</Nodes>'
             '<AccelerationMagnitude>9810</AccelerationMagnitude>'
             '<AccelerationDirection>0 0 -2</AccelerationDirection></Constraint>'
             '<ContactPlate><a>0 0 12</a><b>0 10 12</b><c>10 0 12</c><Disp>0 0 -3</Disp>'
             '<SlvNodes NumNodes="4">4 5 6 7</SlvNodes></ContactPlate>')
    path = tmp_path / "cube.xml"
    path.write_text(niftysim_xml(nodes, tets, sets=[[0, 1, 2], [3, 4, 5]], extra=extra))
    model = read_niftysim_model(path)
    np.testing.assert_allclose(model.mesh.nodes, nodes * 1e-3)
    np.testing.assert_array_equal(model.mesh.element_labels, [1, 1, 1, 2, 2, 2])
    assert [(m.mu, m.kappa) for m in model.materials] == [pytest.approx((100.0, 5e4)),
                                                          pytest.approx((200.0, 1e5))]
    assert model.density == pytest.approx(1040.0)
    np.testing.assert_allclose(model.gravity, [0, 0, -9.81])
    assert model.gravity_load_shape == "STEP"
    np.testing.assert_array_equal(model.mesh.node_set("fixed_x"), [0, 2, 4])
    np.testing.assert_array_equal(model.mesh.node_set("plate0_slave"), [4, 5, 6, 7])
    plate = model.plates[0]
    np.testing.assert_allclose(plate.point, [0, 0, 0.012])
    np.testing.assert_allclose(plate.normal, [0, 0, -1])   # (b-a) x (c-a) = y x x
    np.testing.assert_allclose(plate.displacement, [0, 0, -0.003])
    assert (model.time_step, model.total_time, model.damping) == (1e-4, 2.0, 0.5)


@pytest.mark.parametrize("case, message", [
    ("num_nodes", "NumNodes=9 but holds 8"),
    ("element_range", "outside 0..7"),
    ("orphan", "1 elements are in no <ElementSet>"),
    ("set_range", "elements outside 0..5"),
    ("twice", "already in a set"),
    ("unknown", r"sections \['ContactCylinder'\] are not supported"),
    ("fix_count", "declares 3 nodes but lists 2"),
])
def test_niftysim_malformed_content_raises_naming_the_file(tmp_path, case, message):
    nodes, tets = cube_tets(10.0)
    kw = {}
    if case == "num_nodes":
        kw["num_nodes"] = 9
    elif case == "element_range":
        tets = tets.copy()
        tets[3, 2] = 8
    elif case == "orphan":
        kw["sets"] = [[0, 1, 2, 3, 4]]
    elif case == "set_range":
        kw["sets"] = [[0, 1, 2, 3, 4, 5, 6]]
    elif case == "twice":
        kw["sets"] = [[0, 1, 2, 3], [3, 4, 5]]
    elif case == "unknown":
        kw["extra"] = "<ContactCylinder/>"
    elif case == "fix_count":
        kw["extra"] = '<Constraint DOF="1" Type="Fix" NumNodes="3"><Nodes>0 1</Nodes></Constraint>'
    path = tmp_path / f"bad_{case}.xml"
    path.write_text(niftysim_xml(nodes, tets, **kw))
    with pytest.raises(MeshError, match=f"bad_{case}.xml") as err:
        read_niftysim_model(path)
    assert err.match(message)


def test_niftysim_missing_file(tmp_path):
    with pytest.raises(MeshError, match="absent.xml"):
        read_niftysim_model(tmp_path / "absent.xml")


# --------------------------------------------------------------- NiftySim, breast CT data
@pytest.fixture(scope="module")
def breast_model(niftysim_data):
    return read_niftysim_model(niftysim_data / "volmesh3-model.xml")


@pytest.fixture(scope="module")
def breast_vtk(niftysim_data):
    path = niftysim_data / "volmesh3.vtk"
    return read_mesh(path), meshio.read(path)


def test_breast_model_sizes_materials_and_loads(breast_model):
    m = breast_model
    assert (m.mesh.n_nodes, m.mesh.n_elements, m.mesh.cell) == (17595, 95865, "tetra")
    expected = [(1487.66, 743.33e3), (5036.7, 2516.67e3), (6671.1, 3333.33e3)]   # Pa
    assert [(x.mu, x.kappa) for x in m.materials] == [pytest.approx(e, rel=1e-4) for e in expected]
    assert [x.element_set.size for x in m.materials] == [73903, 15119, 6843]
    assert {x.model for x in m.materials} == {"NH"}
    np.testing.assert_allclose(m.gravity, [0.0, 4.905, 0.0])   # 4905 mm/s^2 along +y
    assert m.gravity_load_shape == "RAMP" and m.gravity_nodes.size == 17595
    assert m.density == pytest.approx(1000.0)
    assert (m.time_step, m.total_time, m.damping) == pytest.approx((1e-5, 1.0, 0.065))
    assert np.all(m.mesh.element_volumes() > 0)


def test_breast_model_chest_wall_is_fixed_in_z(breast_model):
    m = breast_model
    assert [(c.kind, c.dof, c.nodes.size) for c in m.constraints] == [("fix", 2, 1171)]
    z = m.mesh.nodes[m.mesh.node_set("fixed_z"), 2]
    # The chest wall is the plane z = 0, but not exactly: 1137 of the fixed
    # nodes lie within 0.1 mm of it, the rest within 1.4 mm.
    assert np.all(np.abs(z) < 1.4e-3)
    assert np.sum(np.abs(z) < 0.1e-3) == 1137
    assert z.min() == pytest.approx(m.mesh.nodes[:, 2].min())


def test_breast_model_plates_bracket_the_breast_in_y(breast_model):
    m = breast_model
    top, bottom = m.plates
    y = m.mesh.nodes[:, 1]
    assert top.point[1] == pytest.approx(0.16666) == pytest.approx(y.max())
    assert bottom.point[1] == pytest.approx(0.039952) == pytest.approx(y.min())
    np.testing.assert_allclose(top.displacement, [0, -0.015, 0], atol=1e-15)
    np.testing.assert_allclose(bottom.displacement, [0, 0.046638, 0], atol=1e-15)
    # Normals point from each plate into the breast, the way each plate moves.
    np.testing.assert_allclose(top.normal, [0, -1, 0], atol=1e-15)
    np.testing.assert_allclose(bottom.normal, [0, 1, 0], atol=1e-15)
    for k in range(len(m.plates)):
        np.testing.assert_array_equal(m.mesh.node_set(f"plate{k}_slave"), np.arange(17595))


def test_breast_model_agrees_with_independent_vtk(breast_model, breast_vtk):
    m = breast_model.mesh
    vtk_mesh, raw = breast_vtk
    # The XML rounds coordinates to 1e-3 mm, the VTK to 6 significant
    # digits: they agree to half a micrometre.
    np.testing.assert_allclose(vtk_mesh.nodes, m.nodes, rtol=0, atol=0.5e-6 + 1e-12)
    np.testing.assert_array_equal(vtk_mesh.elements, m.elements)
    # The VTK's "materials" are the XML's element sets numbered from 1.
    np.testing.assert_array_equal(vtk_mesh.element_labels, m.element_labels)
    marked = np.flatnonzero(np.ravel(raw.point_data["boundaryConditions"]) != 0)
    np.testing.assert_array_equal(m.node_set("fixed_z"), marked)
