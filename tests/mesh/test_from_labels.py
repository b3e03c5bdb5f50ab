"""Label image -> hexahedral mesh: geometry, orientation, Voronoi tissue fractions,
surface smoothing, errors and the ITK / SimpleITK adapters.

Every expectation is computed here from the image geometry formula
``physical = origin + direction @ (spacing * index)`` (or by ITK's own
index-to-point transform), never from the mesher's output.
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from itkbiomech.errors import InputError, MeshError
from itkbiomech.itk_adapters import ImageGrid, label_geometry, mesh_from_label_image
from itkbiomech.mesh.cells import HEX8
from itkbiomech.mesh.from_labels import hex_mesh_from_labels
from itkbiomech.mesh.smoothing import smooth_surface, snap_to_surface
from itkbiomech.model import body_signed_distance
from itkbiomech.units import MM

# ITK's SWIG wrappers warn about their own types on import (Python >= 3.11).
pytestmark = pytest.mark.filterwarnings("ignore:builtin type (Swig|swig)")


# --------------------------------------------------------------- helpers
def rotation(axis, angle):
    """Rodrigues rotation matrix."""
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


ROT = rotation([1.0, 2.0, 3.0], 0.7)
DIRECTIONS = {
    "identity": np.eye(3),
    "rotation": ROT,
    "rotation+flip": ROT @ np.diag([1.0, -1.0, 1.0]),
    "swap-xy": np.array([[0.0, 1, 0], [1, 0, 0], [0, 0, 1]]),
}


def to_index(points_m, spacing, origin, direction):
    """Continuous (x, y, z) voxel index of physical points given in m."""
    return np.linalg.solve(direction, (points_m / MM - origin).T).T / spacing


def gauss_points_physical(mesh):
    """Physical Gauss point positions (m), shape (n_el, 8, 3)."""
    n = HEX8.shape(HEX8.gauss_points)                       # (8 gp, 8 nodes)
    return np.einsum("gn,end->egd", n, mesh.nodes[mesh.elements])


def divergence_volume(nodes, faces):
    """Enclosed volume by the divergence theorem over quads split in two triangles."""
    p = nodes[faces]
    v = 0.0
    for a, b, c in ((0, 1, 2), (0, 2, 3)):
        v += np.einsum("ij,ij->i", p[:, a], np.cross(p[:, b], p[:, c])).sum() / 6.0
    return v


def box_labels():
    """8 x 6 x 4 voxels (x, y, z) of label 1 at index offset (2, 2, 2), array [z, y, x]."""
    lab = np.zeros((8, 10, 12), dtype=np.uint8)
    lab[2:6, 2:8, 2:10] = 1
    return lab


# --------------------------------------------------------------- geometry
@pytest.mark.parametrize("block", [1, 2])
def test_box_extent_volume_and_count(block):
    """A box of voxels: the mesh covers exactly the voxels, element count = voxels / block^3."""
    spacing = np.array([0.5, 1.0, 2.0])
    origin = np.array([10.0, -20.0, 5.0])
    mesh = hex_mesh_from_labels(box_labels(), spacing, origin, block=block)

    lo = (origin + spacing * (np.array([2, 2, 2]) - 0.5)) * MM
    hi = (origin + spacing * (np.array([10, 8, 6]) - 0.5)) * MM
    np.testing.assert_allclose(mesh.nodes.min(axis=0), lo, rtol=0, atol=1e-15)
    np.testing.assert_allclose(mesh.nodes.max(axis=0), hi, rtol=0, atol=1e-15)

    n_vox = 8 * 6 * 4
    voxel_volume = 0.5 * 1.0 * 2.0 * MM ** 3
    assert mesh.n_elements == n_vox // block ** 3
    assert mesh.element_volumes().sum() == pytest.approx(n_vox * voxel_volume, rel=1e-12)
    mesh.check_elements()
    assert mesh.n_nodes == (8 // block + 1) * (6 // block + 1) * (4 // block + 1)

    # Outer surface: all faces of the box, outward (signed volume = volume).
    faces = mesh.surface("boundary")
    assert len(faces) == 2 * (8 * 6 + 6 * 4 + 8 * 4) // block ** 2
    assert divergence_volume(mesh.nodes, faces) == pytest.approx(n_vox * voxel_volume, rel=1e-12)
    on_box_surface = np.isclose(mesh.nodes, lo, atol=1e-12).any(axis=1) | \
        np.isclose(mesh.nodes, hi, atol=1e-12).any(axis=1)
    np.testing.assert_array_equal(mesh.node_set("boundary"), np.flatnonzero(on_box_surface))
    np.testing.assert_array_equal(mesh.node_set("label_1"), np.arange(mesh.n_nodes))
    assert mesh.tissue_labels == (1,)
    np.testing.assert_array_equal(mesh.gauss_fractions, 1.0)


def test_padding_and_min_fraction():
    """A 3^3 cube with block 2 is padded to 4^3: the 8 blocks hold 8, 4, 4, 4, 2, 2, 2, 1 voxels."""
    lab = np.ones((3, 3, 3), dtype=np.int32)
    expected = {1.0: 1, 0.5: 4, 0.25: 7, 0.1: 8}
    for mf, n in expected.items():
        mesh = hex_mesh_from_labels(lab, (1, 1, 1), block=2, min_fraction=mf)
        assert mesh.n_elements == n, mf
        mesh.check_elements()
        # Gauss points in the padding got no foreground: they take the element's label.
        np.testing.assert_array_equal(mesh.gauss_fractions, 1.0)
    with pytest.raises(MeshError, match="min_fraction"):
        hex_mesh_from_labels(np.pad(lab[:1, :1, :1], ((0, 1), (0, 1), (0, 1))), (1, 1, 1),
                             block=2, min_fraction=0.5)


@pytest.mark.parametrize("name", list(DIRECTIONS))
def test_direction_node_positions(name):
    """Nodes are the physical voxel corners for any direction, elements stay positive."""
    d = DIRECTIONS[name]
    spacing = np.array([0.7, 1.1, 1.6])
    origin = np.array([-3.0, 4.0, 12.0])
    rng = np.random.default_rng(1)
    lab = (rng.random((5, 6, 7)) < 0.6).astype(np.int16) * rng.integers(1, 4, (5, 6, 7))
    mesh = hex_mesh_from_labels(lab, spacing, origin, d)

    # Analytic corner set of the foreground voxels, as half-integer (x, y, z) indices.
    k, j, i = np.nonzero(lab)
    corners = {(2 * i[n] + dx, 2 * j[n] + dy, 2 * k[n] + dz)
               for n in range(len(i)) for dx in (-1, 1) for dy in (-1, 1) for dz in (-1, 1)}
    idx2 = 2 * to_index(mesh.nodes, spacing, origin, d)
    np.testing.assert_allclose(idx2, np.round(idx2), atol=1e-9)
    assert {tuple(r) for r in np.round(idx2).astype(int)} == corners
    assert mesh.n_nodes == len(corners)

    # Same check forward: the corner at index (-0.5, -0.5, -0.5) of voxel 0 maps as ITK says.
    forward = (origin + d @ (spacing * np.round(idx2[0]) / 2)) * MM
    np.testing.assert_allclose(mesh.nodes[0], forward, atol=1e-15)

    assert mesh.n_elements == np.count_nonzero(lab)
    assert (mesh.gauss_jacobians() > 0).all()
    voxel_volume = np.prod(spacing) * abs(np.linalg.det(d)) * MM ** 3
    np.testing.assert_allclose(mesh.element_volumes(), voxel_volume, rtol=1e-12)
    assert divergence_volume(mesh.nodes, mesh.surface("boundary")) == pytest.approx(
        mesh.n_elements * voxel_volume, rel=1e-12)


@pytest.mark.parametrize("name", list(DIRECTIONS))
def test_gauss_point_labels_follow_physical_position(name):
    """With block 2 each Gauss point owns one voxel: the one its physical position lies in."""
    d = DIRECTIONS[name]
    spacing = np.array([0.9, 1.3, 0.6])
    origin = np.array([1.0, 2.0, 3.0])
    rng = np.random.default_rng(7)
    lab = rng.integers(1, 4, (4, 6, 8)).astype(np.uint16)   # all foreground, labels 1..3
    mesh = hex_mesh_from_labels(lab, spacing, origin, d, block=2)
    assert mesh.n_elements == 2 * 3 * 4

    idx = np.round(to_index(gauss_points_physical(mesh).reshape(-1, 3), spacing, origin, d)).astype(int)
    expected = lab[idx[:, 2], idx[:, 1], idx[:, 0]].reshape(mesh.n_elements, 8)
    fr = mesh.gauss_fractions
    assert set(np.unique(fr)) <= {0.0, 1.0}
    got = np.asarray(mesh.tissue_labels)[fr.argmax(axis=2)]
    np.testing.assert_array_equal(got, expected)


# --------------------------------------------------------------- Voronoi fractions
@pytest.mark.parametrize("flip", [False, True])
def test_voronoi_halves(flip):
    """One 4^3-voxel element, x index < 2 label 1, else label 2: each Gauss point is pure."""
    lab = np.full((4, 4, 4), 2, dtype=np.uint8)
    lab[:, :, :2] = 1
    d = np.diag([-1.0, 1.0, 1.0]) if flip else np.eye(3)
    mesh = hex_mesh_from_labels(lab, (1, 1, 1), (0, 0, 0), d, block=4)
    assert mesh.n_elements == 1 and mesh.tissue_labels == (1, 2)
    fr = mesh.gauss_fractions[0]
    xi_neg = HEX8.gauss_points[:, 0] < 0
    # Without the flip reference xi runs along index x; with it, against it.
    low_index_side = ~xi_neg if flip else xi_neg
    np.testing.assert_array_equal(fr[low_index_side], [[1.0, 0.0]] * 4)
    np.testing.assert_array_equal(fr[~low_index_side], [[0.0, 1.0]] * 4)
    # Physically: with the flip, the Gauss points at xi < 0 lie at x < 0 (index x > 0 side).
    gx = gauss_points_physical(mesh)[0, :, 0] / MM
    assert np.all((gx < np.mean(gx)) == xi_neg)


def test_voronoi_centre_voxel_shared_by_eight():
    """block 3: the centre voxel (xi = 0 in all directions) is split over the 8 Gauss points.

    In one direction a Gauss point owns voxel 0 fully and voxel 1 by half: weight 3/2,
    so 27/8 per Gauss point, of which the centre voxel carries (1/2)^3 = 1/8.
    """
    lab = np.ones((3, 3, 3), dtype=np.int64)
    lab[1, 1, 1] = 2
    mesh = hex_mesh_from_labels(lab, (1, 1, 1), block=3)
    share = (1 / 8) / (3 / 2) ** 3
    np.testing.assert_allclose(mesh.gauss_fractions[0, :, 1], share, rtol=1e-14)
    np.testing.assert_allclose(mesh.gauss_fractions[0, :, 0], 1 - share, rtol=1e-14)
    assert share == pytest.approx(1 / 27)
    assert mesh.element_labels.tolist() == [1]

    # A mid-plane slab (x index 1) of label 2: half of 9 voxels' weight 9/4 each side.
    lab = np.ones((3, 3, 3), dtype=np.int64)
    lab[:, :, 1] = 2
    mesh = hex_mesh_from_labels(lab, (1, 1, 1), block=3)
    np.testing.assert_allclose(mesh.gauss_fractions[0, :, 1], (0.5 * 9 / 4) / (27 / 8), rtol=1e-14)


def test_fractions_ignore_background_and_given_tissue_order():
    """Background voxels are not tissue: a Gauss point's fractions are over foreground only."""
    lab = np.zeros((2, 2, 2), dtype=np.int32)
    lab[0, 0, 0] = 5                  # gp 0 owns only this voxel
    lab[1, 1, 1] = 3                  # gp 7
    lab[0, 0, 1] = 3                  # gp 1
    lab[0, 1, 0] = 3                  # gp 2
    mesh = hex_mesh_from_labels(lab, (1, 1, 1), block=2, min_fraction=0.5,
                                tissue_labels=[5, 3, 9])
    assert mesh.tissue_labels == (5, 3, 9)
    fr = mesh.gauss_fractions[0]
    np.testing.assert_array_equal(fr.sum(axis=1), 1.0)
    np.testing.assert_array_equal(fr[[0]], [[1, 0, 0]])
    np.testing.assert_array_equal(fr[[1, 2, 7]], [[0, 1, 0]] * 3)
    # Majority 3 (3 voxels to 1); Gauss points without foreground take it.
    assert mesh.element_labels.tolist() == [3]
    np.testing.assert_array_equal(fr[[3, 4, 5, 6]], [[0, 1, 0]] * 4)
    assert mesh.node_set("label_9").size == 0
    assert mesh.node_set("label_5").size == 0
    assert mesh.node_set("label_3").size == 8

    # Tie 2:2 goes to the first label in tissue order.
    lab[0, 1, 0] = 5
    mesh = hex_mesh_from_labels(lab, (1, 1, 1), block=2, tissue_labels=[3, 5])
    assert mesh.element_labels.tolist() == [3]


# --------------------------------------------------------------- smoothing
def sphere_labels(r, n):
    g = np.arange(n) - (n - 1) / 2
    z, y, x = np.meshgrid(g, g, g, indexing="ij")
    return (x * x + y * y + z * z <= r * r).astype(np.uint8)


def test_smoothing_removes_staircase_of_a_sphere():
    """Taubin smoothing brings the surface nodes of a voxel sphere at least 2x closer
    (RMS) to the analytic sphere, without shrinking it and without inverting elements."""
    r_vox, n, h = 6.0, 16, 0.8
    origin = np.full(3, -(n - 1) / 2 * h)
    lab = sphere_labels(r_vox, n)
    raw = hex_mesh_from_labels(lab, (h, h, h), origin)
    smooth = hex_mesh_from_labels(lab, (h, h, h), origin, smoothing_iterations=10)

    def rms(mesh):
        p = mesh.nodes[mesh.node_set("boundary")] / MM
        return np.sqrt(np.mean((np.linalg.norm(p, axis=1) - r_vox * h) ** 2))

    assert rms(smooth) <= rms(raw) / 2
    smooth.check_elements()
    v_raw, v_smooth = raw.element_volumes().sum(), smooth.element_volumes().sum()
    assert abs(v_smooth - v_raw) / v_raw < 0.03
    # Interior label data untouched, same topology.
    np.testing.assert_array_equal(smooth.elements, raw.elements)
    np.testing.assert_array_equal(smooth.gauss_fractions, raw.gauss_fractions)
    np.testing.assert_array_equal(smooth.nodes, smooth_surface(raw, iterations=10).nodes)


def test_smoothing_fixed_nodes_and_inversion():
    h = 1.0
    lab = sphere_labels(5.0, 13)
    mesh = hex_mesh_from_labels(lab, (h, h, h))
    bottom = mesh.select_nodes(lambda x: x[:, 2] < mesh.nodes[:, 2].min() + 2.5 * h * MM,
                               boundary_only=True)
    mesh = mesh.with_node_set("bottom", bottom)
    s = smooth_surface(mesh, iterations=10, fixed_nodes="bottom")
    np.testing.assert_array_equal(s.nodes[bottom], mesh.nodes[bottom])
    moved = np.setdiff1d(mesh.node_set("boundary"), bottom)
    assert (np.linalg.norm(s.nodes[moved] - mesh.nodes[moved], axis=1) > 0).mean() > 0.5
    s2 = smooth_surface(mesh, iterations=10, fixed_nodes=bottom)
    np.testing.assert_array_equal(s2.nodes, s.nodes)

    # Random voxels (edge- and vertex-touching cubes) with aggressive factors invert
    # elements; the retry with half the steps succeeds, no retry raises.
    rng = np.random.default_rng(0)
    noisy = hex_mesh_from_labels((rng.random((6, 6, 6)) < 0.5).astype(np.uint8), (1, 1, 1))
    with pytest.raises(MeshError, match="smooth_surface inverts elements"):
        smooth_surface(noisy, iterations=10, lam=0.9, mu=-0.95, max_retries=0)
    smooth_surface(noisy, iterations=10, lam=0.9, mu=-0.95).check_elements()
    with pytest.raises(MeshError, match="node set 'nope'"):
        smooth_surface(mesh, fixed_nodes="nope")
    with pytest.raises(InputError, match="mu"):
        smooth_surface(mesh, lam=0.5, mu=-0.4)


# --------------------------------------------------------------- errors
@pytest.mark.parametrize("kwargs, exc, match", [
    (dict(labels=np.zeros((3, 3, 3), np.uint8)), InputError, r"no foreground voxels \(all equal to background 0\)"),
    (dict(labels=np.full((3, 3, 3), 4, np.uint8), background=4), InputError, "background 4"),
    (dict(labels=np.ones((3, 3), np.uint8)), InputError, "labels must be a 3-D array"),
    (dict(labels=np.ones((3, 3, 3))), InputError, "labels must be an integer array"),
    (dict(labels=np.ones((0, 3, 3), np.uint8)), InputError, "labels is empty"),
    (dict(spacing=(1.0, 0.0, 1.0)), InputError, "spacing must be three positive"),
    (dict(spacing=(1.0, 1.0)), InputError, "spacing"),
    (dict(direction=np.diag([1.0, 1.0, 0.0])), InputError, "direction matrix is singular"),
    (dict(origin=(0.0, np.nan, 0.0)), InputError, "origin"),
    (dict(tissue_labels=[1]), InputError, r"label\(s\) \[2\] that are not in tissue_labels"),
    (dict(tissue_labels=[0, 1, 2]), InputError, "tissue_labels must not contain the background"),
    (dict(block=0), InputError, "block must be a positive integer"),
    (dict(min_fraction=0.0), InputError, "min_fraction"),
    (dict(block=3, min_fraction=1.0), MeshError, "no element passes min_fraction"),
])
def test_errors_name_the_input(kwargs, exc, match):
    lab = np.zeros((4, 4, 4), np.uint8)
    lab[1:3, 1:3, 1:3] = 1
    lab[1, 1, 1] = 2
    args = dict(labels=lab, spacing=(1.0, 1.0, 1.0))
    args.update(kwargs)
    with pytest.raises(exc, match=match):
        hex_mesh_from_labels(args.pop("labels"), args.pop("spacing"), **args)


def test_mesh_layer_does_not_import_itk():
    code = ("import sys, itkbiomech.mesh.from_labels, itkbiomech.mesh.smoothing, itkbiomech.itk_adapters;"
            "bad = [m for m in ('itk', 'SimpleITK') if m in sys.modules]; assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True)


# --------------------------------------------------------------- ITK adapters
SPACING = np.array([0.8, 1.2, 1.5])
ORIGIN = np.array([-12.0, 30.0, 7.5])
DIRECTION = ROT @ np.diag([1.0, 1.0, -1.0])


@pytest.fixture(scope="module")
def label_array():
    rng = np.random.default_rng(3)
    lab = np.zeros((6, 7, 9), dtype=np.uint8)
    lab[1:5, 1:6, 1:8] = rng.integers(1, 3, (4, 5, 7))
    return lab


@pytest.fixture(scope="module")
def itk_image(label_array):
    itk = pytest.importorskip("itk")
    image = itk.image_from_array(label_array)
    image.SetSpacing(SPACING.tolist())
    image.SetOrigin(ORIGIN.tolist())
    image.SetDirection(itk.matrix_from_array(DIRECTION))
    return image


@pytest.fixture(scope="module")
def sitk_image(label_array):
    sitk = pytest.importorskip("SimpleITK")
    image = sitk.GetImageFromArray(label_array)
    image.SetSpacing(SPACING.tolist())
    image.SetOrigin(ORIGIN.tolist())
    image.SetDirection(DIRECTION.ravel().tolist())
    return image


def assert_same_mesh(a, b):
    np.testing.assert_array_equal(a.nodes, b.nodes)
    np.testing.assert_array_equal(a.elements, b.elements)
    np.testing.assert_array_equal(a.element_labels, b.element_labels)
    np.testing.assert_array_equal(a.gauss_fractions, b.gauss_fractions)
    assert a.tissue_labels == b.tissue_labels
    assert sorted(a.node_sets) == sorted(b.node_sets)
    for k in a.node_sets:
        np.testing.assert_array_equal(a.node_sets[k], b.node_sets[k])


@pytest.mark.parametrize("block", [1, 2])
def test_itk_adapter_matches_numpy_and_itk_geometry(itk_image, label_array, block):
    mesh = mesh_from_label_image(itk_image, block=block)
    expected = hex_mesh_from_labels(label_array, SPACING, ORIGIN, DIRECTION, block=block)
    assert_same_mesh(mesh, expected)
    arr, sp, org, d = label_geometry(itk_image)
    np.testing.assert_array_equal(arr, label_array)
    np.testing.assert_allclose(d, DIRECTION, atol=1e-12)

    # ITK's own transform: every node sits at a block-corner continuous index.
    for p in mesh.nodes[:: max(1, mesh.n_nodes // 60)]:
        ci = np.array(itk_image.TransformPhysicalPointToContinuousIndex((p / MM).tolist()))
        np.testing.assert_allclose((ci + 0.5) / block, np.round((ci + 0.5) / block), atol=1e-9)
    assert (mesh.gauss_jacobians() > 0).all()


def test_simpleitk_adapter_matches_numpy_and_sitk_geometry(sitk_image, label_array):
    mesh = mesh_from_label_image(sitk_image, smoothing_iterations=3)
    expected = hex_mesh_from_labels(label_array, SPACING, ORIGIN, DIRECTION, smoothing_iterations=3)
    assert_same_mesh(mesh, expected)
    raw = mesh_from_label_image(sitk_image)
    corner = np.array(sitk_image.TransformContinuousIndexToPhysicalPoint((0.5, 0.5, 0.5)))
    assert np.min(np.linalg.norm(raw.nodes / MM - corner, axis=1)) < 1e-9


def test_adapter_errors(itk_image):
    import itk

    with pytest.raises(InputError, match="itk.Image or a SimpleITK.Image"):
        mesh_from_label_image(np.ones((2, 2, 2), np.uint8))
    with pytest.raises(InputError, match="integer pixel type"):
        mesh_from_label_image(itk.image_from_array(np.ones((2, 2, 2), np.float32)))
    with pytest.raises(InputError, match="3-D"):
        mesh_from_label_image(itk.image_from_array(np.ones((3, 3), np.uint8)))


def test_snapping_puts_a_block_mesh_of_an_ellipsoid_on_its_surface():
    """Blocks of 5 voxels stand out of, or fall short of, a voxel ellipsoid by up to
    half a block; snapped to the signed distance of its labels, the surface nodes lie
    on the analytic ellipsoid within a third of a voxel (RMS of the radial error),
    nodes on the flat back (held fixed) do not move, and no element inverts. The
    signed distance itself matches the analytic one within a voxel."""
    h, n = 2.0, (40, 40, 30)                        # mm, voxels (x, y, z)
    a = np.array([30.0, 26.0, 18.0])                # semi-axes, mm; the back is the plane x = 0
    origin = np.array([0.5 * h, -(n[1] - 1) / 2 * h, -(n[2] - 1) / 2 * h])
    ax = [origin[i] + h * np.arange(n[i]) for i in range(3)]
    Z, Y, X = np.meshgrid(ax[2], ax[1], ax[0], indexing="ij")
    lab = (((X / a[0]) ** 2 + (Y / a[1]) ** 2 + (Z / a[2]) ** 2 <= 1)).astype(np.uint8)
    grid = ImageGrid(n, np.full(3, h), origin, np.eye(3))
    mesh = hex_mesh_from_labels(lab, (h, h, h), origin, block=5)
    back = np.flatnonzero(np.abs(mesh.nodes[:, 0]) < 1e-9)
    sdf = body_signed_distance(lab, grid)

    def radial_rms_mm(m):
        b = np.unique(m.boundary_faces())
        b = b[m.nodes[b, 0] > 1e-3]
        p = m.nodes[b] / MM
        s = np.sqrt(((p / a) ** 2).sum(axis=1))
        return np.sqrt(np.mean(((s - 1) * np.linalg.norm(p, axis=1) / s) ** 2))

    snapped = snap_to_surface(mesh, sdf, fixed_nodes=back)
    snapped.check_elements()
    assert radial_rms_mm(mesh) > 1.0 * h
    assert radial_rms_mm(snapped) < h / 3
    np.testing.assert_array_equal(snapped.nodes[back], mesh.nodes[back])
    # the signed distance along the x axis, against the analytic distance to the tip
    pts = np.array([[x, 0.0, 0.0] for x in (20.0, 26.0, 34.0, 40.0)]) * MM
    d, g = sdf(pts)
    np.testing.assert_allclose(d / MM, pts[:, 0] / MM - a[0], atol=h)
    assert np.all(g[:, 0] > 0.9 * np.linalg.norm(g, axis=1))
