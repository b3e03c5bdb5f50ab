"""FE deformations as ITK transforms: fields, points, warping, Jacobians, files, bad input."""

import numpy as np
import pytest
from scipy import ndimage
from scipy.spatial import cKDTree

from itkbiomech.errors import InputError, MeshError
from itkbiomech.itk_adapters import ImageGrid, image_from_array, vector_image_from_array
from itkbiomech.mesh import box_mesh, quadratic_tetrahedra, tetrahedralize
from itkbiomech.transform import (
    displacement_field_transform,
    fe_displacement_field,
    map_points,
    mask_path,
    read_displacement_field,
    read_transform,
    write_displacement_field,
    write_transform,
)
from itkbiomech.units import MM
from itkbiomech.verification import transforms as vt
from itkbiomech.warp import jacobian_determinant, warp_image, warp_labels, warp_mask

itk = pytest.importorskip("itk")


def _affine_case():
    """A block under an affine map x = A X + c, and an oblique grid over the deformed body."""
    mesh = box_mesh((4, 4, 3), (0.04, 0.04, 0.03))
    A = np.array([[1.1, 0.1, 0.0], [-0.05, 0.9, 0.12], [0.02, 0.0, 0.8]])
    c = np.array([3.0, -2.0, 1.0])                 # mm
    x = (mesh.nodes / MM) @ A.T + c
    grid = vt.grid_around(x.min(axis=0), x.max(axis=0), 1.25, direction=vt.rotation((1, -1, 2), 0.5),
                          margin_mm=3.0)
    return mesh, x * MM, A, c, grid


@pytest.mark.parametrize("case", ["homogeneous_fe_warp", "pullback_inverse", "roundtrip_files"])
def test_transform_verification_cases(case):
    for r in vt.run_transforms_verification([case]):
        assert r.passed, r


def test_pullback_and_pushforward_of_an_affine_map():
    mesh, x, A, c, grid = _affine_case()
    fe = fe_displacement_field(mesh, x, grid)
    P = grid.physical_points()
    inside = fe.mask_array()
    assert 0.1 < inside.mean() < 0.9
    expected = (P - c) @ np.linalg.inv(A).T - P
    assert np.abs(fe.array()[inside] - expected[inside]).max() < 1e-9
    assert np.all(fe.array()[~inside] == 0.0)           # policy "zero"
    # push-forward on a grid over the reference body
    ref_grid = vt.grid_around(np.zeros(3), [40, 40, 30], 1.5, margin_mm=2.0)
    push = fe_displacement_field(mesh, x, ref_grid, direction="pushforward", outside="nearest")
    Q = ref_grid.physical_points()
    ins = push.mask_array()
    assert np.abs(push.array()[ins] - (Q @ A.T + c - Q)[ins]).max() < 1e-9
    # "nearest": an outside voxel carries the displacement of the nearest inside
    # voxel (a KD-tree in physical space; equidistant ties may pick another)

    _, nearest = cKDTree(Q[ins]).query(Q[~ins])
    match = np.all(np.abs(push.array()[~ins] - push.array()[ins][nearest]) < 1e-12, axis=1)
    assert match.mean() > 0.9


def test_field_transform_itk_and_simpleitk_agree_with_exact_point_map():
    mesh = quadratic_tetrahedra(tetrahedralize(box_mesh((3, 3, 2), (0.03, 0.03, 0.02))))
    x = vt.bent_configuration(mesh)
    x_mm = x / MM
    grid = vt.grid_around(x_mm.min(axis=0), x_mm.max(axis=0), 1.0, margin_mm=2.0)
    fe = fe_displacement_field(mesh, x, grid)
    P = grid.physical_points()[fe.mask_array()][::13]
    exact = map_points(mesh, x, P, direction="inverse")
    # At grid points the ITK transform returns the exact inverse map.
    got = np.array([fe.transform.TransformPoint([float(v) for v in p]) for p in P])
    assert np.abs(got - exact).max() < 1e-9
    st = fe.to_simpleitk()
    got_s = np.array([st.TransformPoint(tuple(float(v) for v in p)) for p in P])
    assert np.abs(got_s - exact).max() < 1e-9
    # forward then inverse: the identity
    assert np.abs(map_points(mesh, x, exact) - P).max() < 1e-9


def test_map_points_outside_policies():
    mesh, x, A, c, _ = _affine_case()
    pts = np.array([[10.0, 10.0, 10.0], [500.0, 0.0, 0.0]])
    with pytest.raises(InputError, match=r"1 of 2 points lie outside the reference body"):
        map_points(mesh, x, pts)
    kept = map_points(mesh, x, pts, outside="keep")
    assert np.allclose(kept[0], A @ pts[0] + c) and np.allclose(kept[1], pts[1])
    near = map_points(mesh, x, pts, outside="nearest")
    assert not np.allclose(near[1], pts[1])
    assert np.allclose(map_points(mesh, x, pts[0]), A @ pts[0] + c)     # one point in, one out


def test_fe_field_bad_input():
    mesh, x, A, c, grid = _affine_case()
    far = ImageGrid((10, 10, 10), np.ones(3), np.array([1000.0, 0, 0]), np.eye(3))
    with pytest.raises(InputError, match="do not overlap"):
        fe_displacement_field(mesh, x, far)
    # a mesh given in mm but declared in m: the hint names the unit
    with pytest.raises(InputError, match="is the mesh unit"):
        fe_displacement_field(mesh.with_nodes(mesh.nodes / MM), x / MM, grid)
    inverted = x.copy()
    inverted[:, 2] *= -1.0
    with pytest.raises(MeshError, match="no pull-back field exists"):
        fe_displacement_field(mesh, inverted, grid)
    with pytest.raises(InputError, match="direction must be one of"):
        fe_displacement_field(mesh, x, grid, direction="forward")
    with pytest.raises(InputError, match="outside must be one of"):
        fe_displacement_field(mesh, x, grid, outside="extrapolate")
    with pytest.raises(InputError, match=r"shape \(%d, 3\)" % mesh.n_nodes):
        fe_displacement_field(mesh, x[:-1], grid)
    bad = x.copy()
    bad[0, 0] = np.nan
    with pytest.raises(InputError, match="non-finite"):
        fe_displacement_field(mesh, bad, grid)
    f32 = itk.Image[itk.Vector[itk.F, 3], 3].New()
    f32.SetRegions([4, 4, 4])
    f32.Allocate()
    with pytest.raises(InputError, match="float64"):
        displacement_field_transform(f32)


def test_jacobian_determinant_affine_and_itk_reference():
    # Analytic: an affine displacement field on an oblique grid, det(A) everywhere.
    grid = ImageGrid((20, 18, 16), np.array([1.0, 1.5, 2.0]), np.array([5.0, -3.0, 2.0]),
                     vt.rotation((1, 2, 0), 0.6))
    A = np.array([[1.2, 0.1, 0.0], [0.0, 0.9, 0.2], [0.1, 0.0, 1.1]])
    P = grid.physical_points()
    field = vector_image_from_array(P @ (A - np.eye(3)).T, grid)
    J = itk.array_from_image(jacobian_determinant(field))
    assert np.abs(J - np.linalg.det(A)).max() < 1e-10
    # Same value through the transform and an explicit reference grid (ITK's
    # TransformToDisplacementFieldFilter path, float32).
    t = displacement_field_transform(field)
    sub = ImageGrid((10, 9, 8), grid.spacing * 1.3, grid.origin + grid.direction @ (3 * grid.spacing),
                    grid.direction)
    J2 = itk.array_from_image(jacobian_determinant(t, sub))
    assert np.abs(J2 - np.linalg.det(A))[1:-1, 1:-1, 1:-1].max() < 1e-4
    # ITK's own DisplacementFieldJacobianDeterminantFilter on an identity-direction
    # grid with a smooth non-linear field (it is wrapped for float fields only).
    g = ImageGrid((24, 22, 20), np.array([1.0, 1.0, 1.5]), np.zeros(3), np.eye(3))
    Q = g.physical_points()
    d = np.stack([2.0 * np.sin(Q[..., 1] / 6.0), 1.5 * np.cos(Q[..., 2] / 7.0), 0.05 * Q[..., 0] ** 1.5 / 3], -1)
    ours = itk.array_from_image(jacobian_determinant(vector_image_from_array(d, g)))
    fvt = itk.Image[itk.Vector[itk.F, 3], 3]
    ff = fvt.New()
    ff.SetRegions([int(n) for n in g.size])
    ff.Allocate()
    itk.array_view_from_image(ff)[...] = d.astype(np.float32)
    ff.SetSpacing([float(v) for v in g.spacing])
    jf = itk.DisplacementFieldJacobianDeterminantFilter[fvt, itk.F].New(ff)
    jf.SetUseImageSpacing(True)
    jf.Update()
    theirs = itk.array_from_image(jf.GetOutput())
    assert np.abs(ours - theirs)[1:-1, 1:-1, 1:-1].max() < 1e-4
    # FE pull-back of the affine test case: 1 / det(A) inside the body
    mesh, x, A2, c, grid2 = _affine_case()
    fe = fe_displacement_field(mesh, x, grid2)

    core = ndimage.binary_erosion(fe.mask_array(), iterations=2)
    Jfe = itk.array_from_image(jacobian_determinant(fe))
    assert np.abs(Jfe[core] - 1.0 / np.linalg.det(A2)).max() < 1e-9


def test_warp_labels_preserve_labels_and_masks():
    mesh, x, A, c, grid = _affine_case()
    fe = fe_displacement_field(mesh, x, grid)
    src = vt.grid_around(np.zeros(3), [40, 40, 30], 1.0, margin_mm=3.0)
    P = src.physical_points()
    lab = np.zeros(src.shape, dtype=np.uint8)
    body = np.all((P >= 0) & (P <= [40, 40, 30]), axis=-1)
    lab[body] = 2
    lab[body & (P[..., 0] > 20)] = 7
    lab[body & (np.linalg.norm(P - [12, 20, 15], axis=-1) < 6)] = 5
    labels = image_from_array(lab, src)
    for method in ("nearest", "vote"):
        out = itk.array_from_image(warp_labels(labels, fe.transform, reference_image=grid, method=method,
                                               mask=fe.mask))
        assert set(np.unique(out)) <= {0, 2, 5, 7}
        assert set(np.unique(out)) == {0, 2, 5, 7}
        # volume is kept by the FE map (det A != 1 here, so scale by it)
        vol_src = (lab == 5).sum() * np.prod(src.spacing)
        vol_out = (out == 5).sum() * np.prod(grid.spacing)
        assert vol_out == pytest.approx(vol_src * np.linalg.det(A), rel=0.08)
        # a label is where the map sends it: centroid of label 7
        cen_src = P[lab == 7].mean(axis=0)
        cen_out = grid.physical_points()[out == 7].mean(axis=0)
        assert np.linalg.norm(cen_out - (A @ cen_src + c)) < 1.0
    mask = warp_mask(image_from_array((lab > 0).astype(np.uint8), src), fe.transform, reference_image=grid,
                     body=fe.mask)
    m = itk.array_from_image(mask).astype(bool)
    assert (m == fe.mask_array()).mean() > 0.99
    # without the body mask, the "zero" outside policy shows the source in place
    ghost = itk.array_from_image(warp_labels(labels, fe.transform, reference_image=grid))
    assert np.count_nonzero(ghost[~fe.mask_array()]) > 0
    # bspline warp of an integer image stays in range
    img = image_from_array((lab * 30).astype(np.uint8), src)
    w = itk.array_from_image(warp_image(img, fe.transform, reference_image=grid, interpolator="bspline"))
    assert w.dtype == np.uint8 and w.max() <= 255
    with pytest.raises(InputError, match="interpolator must be one of"):
        warp_image(img, fe.transform, interpolator="cubic")
    with pytest.raises(InputError, match="integer pixel type"):
        warp_labels(image_from_array(lab.astype(np.float32), src), fe.transform)


def test_transform_files_bad_input(tmp_path):
    mesh, x, A, c, grid = _affine_case()

    fe = fe_displacement_field(mesh, x, grid)
    with pytest.raises(InputError, match="transform files end in"):
        write_transform(fe, tmp_path / "t.nii.gz")
    with pytest.raises(InputError, match="displacement-field images end in"):
        write_displacement_field(fe, tmp_path / "t.h5")
    with pytest.raises(InputError, match="does not exist"):
        read_transform(tmp_path / "missing.h5")
    with pytest.raises(InputError, match="does not exist"):
        read_displacement_field(tmp_path / "missing.nrrd")


def test_a_field_file_comes_with_its_body_mask(tmp_path):
    """Tools that read only the field (ANTs, Slicer) need the mask to keep the outside at background."""
    mesh, x, A, c, grid = _affine_case()
    fe = fe_displacement_field(mesh, x, grid)
    for name in ("fe.nii.gz", "fe.nrrd"):
        path = write_displacement_field(fe, tmp_path / name)
        assert mask_path(path) == tmp_path / name.replace("fe.", "fe_mask.")
        mask = itk.imread(str(mask_path(path)))
        np.testing.assert_array_equal(itk.array_from_image(mask), itk.array_from_image(fe.mask))
        assert 0 < itk.array_from_image(mask).sum() < itk.array_from_image(mask).size
    write_displacement_field(fe, tmp_path / "only.nrrd", write_mask=False)
    assert not (tmp_path / "only_mask.nrrd").exists()
