"""Pseudo X-rays: geometry, exact path lengths, ITK's ray caster, Beer-Lambert, presentation, alignment."""

import numpy as np
import pytest
from scipy import ndimage

from itkbiomech.drr.align import resample_on_detector, rigid_2d
from itkbiomech.drr.geometry import ProjectionGeometry, VolumePose, rotation_matrix
from itkbiomech.drr.project import (
    _rays,
    detector_image,
    itk_ray_cast_drr,
    project_intensity,
    project_labels,
    pseudo_xray,
)
from itkbiomech.drr.raycast import line_integrals
from itkbiomech.errors import InputError
from itkbiomech.itk_adapters import ImageGrid, image_from_array
from itkbiomech.metrics.landmarks import mask_measures
from itkbiomech.studies.mammography import BreastPhantom, CompressionView, estimate_pose, simulate_view
from itkbiomech.verification.drr import _smooth_volume, analytic_ellipsoid, beer_lambert, itk_agreement, pose_recovery


def _box_labels(h=0.5):
    n = (int(40 / h), int(36 / h), int(20 / h))
    grid = ImageGrid(n, np.full(3, h), np.array([-20.0, -18.0, -10.0]) + 0.5 * h, np.eye(3))
    P = grid.physical_points()
    lo, hi = np.array([-12.0, -9.0, -6.0]), np.array([10.0, 11.0, 7.0])     # on voxel boundaries
    lab = np.all((P > lo) & (P < hi), axis=-1).astype(np.uint8) * 5
    return image_from_array(lab, grid), lo, hi


def test_geometry_projects_pixel_centres_onto_their_detector_coordinates():
    g = ProjectionGeometry(800.0, 600.0, (7, 5), (1.5, 2.0), isocentre_mm=(3.0, -2.0, 10.0),
                           beam_axis=(0.2, -0.1, 1.0), detector_u=(1.0, 0.3, 0.0), detector_offset_mm=(4.0, -1.0))
    assert np.allclose(np.cross(g.u, g.v), g.w) and abs(g.u @ g.w) < 1e-12
    uv = g.project_points(g.pixel_centres().reshape(-1, 3)).reshape(5, 7, 2)
    u0, v0 = g.detector_origin_2d()
    np.testing.assert_allclose(uv[0, :, 0], u0 + 1.5 * np.arange(7), atol=1e-9)
    np.testing.assert_allclose(uv[:, 0, 1], v0 + 2.0 * np.arange(5), atol=1e-9)
    # A point at the isocentre, offset by d in the plane, lands at M d on the detector.
    p = np.asarray(g.isocentre_mm) + 3.0 * g.u - 2.0 * g.v
    np.testing.assert_allclose(g.project_points(p[None])[0], g.magnification * np.array([3.0, -2.0]))
    pose = VolumePose(rotation_matrix((1, 2, 3), 17.0), np.array([1.0, -2.0, 3.0]), np.array([0.5, 0.0, -1.0]))
    x = np.random.default_rng(0).standard_normal((4, 3))
    np.testing.assert_allclose(pose.inverse_apply(pose.apply(x)), x, atol=1e-12)
    Q = rotation_matrix(g.w, 5.0)
    moved = pose.compose_in_beam(Q, np.array([1.0, 0.0, 0.0]), g.source)
    np.testing.assert_allclose(moved.apply(x), (pose.apply(x) - g.source) @ Q.T + g.source + [1.0, 0, 0],
                               atol=1e-12)


@pytest.mark.parametrize("kwargs, match", [
    (dict(source_to_detector_mm=0.0, source_to_isocentre_mm=1.0), "positive distance"),
    (dict(source_to_detector_mm=500.0, source_to_isocentre_mm=600.0), "source_to_isocentre_mm"),
    (dict(source_to_detector_mm=500.0, source_to_isocentre_mm=-1.0), "source_to_isocentre_mm"),
    (dict(source_to_detector_mm=500.0, source_to_isocentre_mm=300.0, detector_pixels=(0, 4)), "detector_pixels"),
    (dict(source_to_detector_mm=500.0, source_to_isocentre_mm=300.0, pixel_spacing_mm=(1.0, -1.0)), "pixel_spacing"),
    (dict(source_to_detector_mm=500.0, source_to_isocentre_mm=300.0, detector_u=(0.0, 0.0, 2.0)), "parallel"),
])
def test_bad_geometry_is_named(kwargs, match):
    with pytest.raises(InputError, match=match):
        ProjectionGeometry(**kwargs)


def test_siddon_path_lengths_are_exact_for_a_box():
    labels, lo, hi = _box_labels()
    g = ProjectionGeometry(700.0, 500.0, (40, 36), (1.2, 1.2), beam_axis=(0.1, 0.05, 1.0))
    pose = VolumePose(rotation_matrix((1.0, -1.0, 0.3), 10.0), np.array([1.0, -0.5, 2.0]), np.zeros(3))
    L, names = project_labels(labels, g, pose=pose)
    assert names == [5]
    src = pose.inverse_apply(g.source[None])[0]
    tgt = pose.inverse_apply(g.pixel_centres().reshape(-1, 3))
    d = tgt - src
    t1, t2 = (lo - src) / d, (hi - src) / d
    a0 = np.maximum(np.minimum(t1, t2).max(axis=1), 0.0)
    a1 = np.minimum(np.maximum(t1, t2).min(axis=1), 1.0)
    ref = np.clip(a1 - a0, 0.0, None) * np.linalg.norm(d, axis=1)
    assert (ref > 1).sum() > 500
    np.testing.assert_allclose(L[..., 0].ravel(), ref, atol=1e-9)


def test_intensity_drr_matches_itk_ray_caster():
    results = itk_agreement()
    assert all(r.passed for r in results), [(r.name, r.computed) for r in results]
    # the same sampling: agreement to float32; the shear-warp adds a 2-D interpolation
    assert max(r.computed for r in results if not r.name.endswith("_warp")) < 1e-6
    assert 1e-7 < next(r.computed for r in results if r.name.endswith("_warp")) < 2e-3


def test_beer_lambert_slabs_and_analytic_ellipsoid():
    r = beer_lambert()
    assert r.passed and r.computed < 1e-9
    res = analytic_ellipsoid()
    assert all(x.passed for x in res), [(x.name, x.computed) for x in res]


def test_plane_sum_and_fine_midpoint_rule_agree():
    """Two quadratures of the same interpolant: one sample per voxel plane, and a 0.02 mm midpoint rule."""
    grid = ImageGrid((30, 32, 24), np.array([1.0, 1.0, 1.5]), np.zeros(3), np.eye(3))
    P = grid.physical_points()
    vol = np.exp(-(((P - [15.0, 16.0, 17.0]) / [7.0, 8.0, 9.0]) ** 2).sum(-1))     # smooth, ~0 at the border
    src = np.array([14.0, 15.0, -300.0])
    tgt = np.array([[15.5, 16.5, 200.0], [4.0, 25.0, 200.0], [30.0, 5.0, 150.0]])
    a = line_integrals(vol, grid, src, tgt)
    b = line_integrals(vol, grid, src, tgt, step_mm=0.02)
    assert np.all(b > 0.5)
    np.testing.assert_allclose(a, b, rtol=2e-3)


def test_effective_mu_and_presentation():
    from itkbiomech.drr.xray import attenuation_from_tissues, beer_lambert, effective_mu, for_presentation

    # Monoenergetic: exactly mu; two energies: the closed form; beam hardening.
    assert effective_mu([5.0], [0.8], 1.02, 0.03) == pytest.approx(0.8 * 1.02 * 100)
    mu1, mu2 = 0.9 * 100, 0.5 * 100
    x = 0.04
    ref = -np.log(0.5 * np.exp(-mu1 * x) + 0.5 * np.exp(-mu2 * x)) / x
    assert effective_mu([1, 1], [0.9, 0.5], 1.0, x) == pytest.approx(ref)
    assert effective_mu([1, 1], [0.9, 0.5], 1.0, 0.08) < effective_mu([1, 1], [0.9, 0.5], 1.0, 0.02)
    mu = attenuation_from_tissues({1: "adipose", 2: "carcinoma"})
    assert mu == {1: 73.0, 2: 109.0}
    I = beer_lambert(np.array([[[10.0, 5.0]]]), [1, 2], mu)
    assert I[0, 0] == pytest.approx(np.exp(-(0.073 * 10 + 0.109 * 5)))
    with pytest.raises(InputError, match="no attenuation"):
        attenuation_from_tissues({3: "bone"})
    with pytest.raises(InputError, match="no attenuation"):
        beer_lambert(np.ones((2, 2, 2)), [1, 7], mu)
    # Presentation: -log, and unsharp masking leaves a flat image alone.
    flat = np.full((20, 30), 0.25)
    y = for_presentation(flat, (1.0, 1.0), equalise_sigma_mm=None)
    np.testing.assert_allclose(y, -np.log(0.25))
    ramp = np.exp(-np.linspace(0.1, 2.0, 30))[None, :].repeat(20, 0)
    eq = for_presentation(ramp, (1.0, 1.0), unsharp_amount=0.0, equalise_sigma_mm=5.0)
    assert np.ptp(eq[5:15, 8:22]) < 0.2 * np.ptp(-np.log(ramp[5:15, 8:22]))
    with pytest.raises(InputError, match="positive"):
        for_presentation(np.zeros((4, 4)), (1.0, 1.0))


def test_projection_bad_input():
    labels, _, _ = _box_labels(1.0)
    with pytest.raises(InputError, match="outside the beam"):
        project_labels(labels, ProjectionGeometry(700.0, 500.0, (8, 8), (1.0, 1.0), isocentre_mm=(300.0, 0, 0)))
    with pytest.raises(InputError, match="inside the volume"):
        project_labels(labels, ProjectionGeometry(700.0, 5.0, (8, 8), (1.0, 1.0)))
    with pytest.raises(InputError, match="detector plane cuts the volume"):
        project_labels(labels, ProjectionGeometry(505.0, 500.0, (8, 8), (1.0, 1.0)))

    far = ProjectionGeometry(700.0, 500.0, (8, 8), (1.0, 1.0), isocentre_mm=(300.0, 0, 0))
    for method in ("auto", "rays"):
        with pytest.raises(InputError, match="outside the beam"):
            project_intensity(labels, far, method=method)
    with pytest.raises(InputError, match=r"labels \[5\]"):
        pseudo_xray(labels, ProjectionGeometry(700.0, 500.0, (8, 8), (1.0, 1.0)), {1: 80.0})


def test_rigid_2d_recovers_a_known_motion_and_the_pose_loop_converges():
    g = ProjectionGeometry(700.0, 600.0, (90, 80), (1.0, 1.0))
    rng = np.random.default_rng(4)
    img = ndimage.gaussian_filter(rng.random((80, 90)), 3.0)
    yy, xx = np.mgrid[:80, :90]
    img *= np.exp(-((xx - 45) ** 2 / 900 + (yy - 40) ** 2 / 700))
    moved = resample_on_detector(img, g, (2.5, -1.5, 3.0))          # moved(x) = img(T x)
    T = rigid_2d(moved, img, g)
    assert T.tu_mm == pytest.approx(2.5, abs=0.1) and T.tv_mm == pytest.approx(-1.5, abs=0.1)
    assert T.angle_deg == pytest.approx(3.0, abs=0.1)
    res = pose_recovery()
    assert all(r.passed for r in res), [(r.name, r.computed) for r in res]


def test_mask_measures_of_two_discs():
    sp = (0.1, 0.1)
    yy, xx = np.mgrid[:400, :400] * 0.1
    R, d = 8.0, 3.0
    a = (xx - 20) ** 2 + (yy - 20) ** 2 <= R * R
    b = (xx - 20 - d) ** 2 + (yy - 20) ** 2 <= R * R
    m = mask_measures(a, b, sp)
    lens = 2 * R * R * np.arccos(d / (2 * R)) - 0.5 * d * np.sqrt(4 * R * R - d * d)
    assert m["cent_mm"] == pytest.approx(d, abs=0.05)
    assert m["dice"] == pytest.approx(lens / (np.pi * R * R), abs=0.01)
    assert 0 < m["smad_mm"] < d


def test_detector_image_has_detector_spacing_and_origin():
    g = ProjectionGeometry(700.0, 600.0, (6, 4), (0.5, 0.25), detector_offset_mm=(1.0, 2.0))
    img = detector_image(np.arange(24.0).reshape(4, 6), g)
    assert tuple(img.GetSpacing()) == (0.5, 0.25)
    assert np.allclose(tuple(img.GetOrigin()), g.detector_origin_2d())
    with pytest.raises(InputError, match="rows, columns"):
        detector_image(np.zeros((6, 4)), g)


def test_separable_plane_sums_equal_the_ray_kernel():
    """Two implementations of the same plane sums: separable (aligned detector) and per ray."""
    grid = ImageGrid((40, 36, 30), np.array([1.0, 1.1, 1.2]), np.array([-20.0, -20.0, -18.0]), np.eye(3))
    vol = _smooth_volume(grid).astype(np.float32)
    img = image_from_array(vol, grid)
    for g, pose in (
            (ProjectionGeometry(700.0, 500.0, (50, 44), (1.0, 1.0), isocentre_mm=(0.0, -3.0, 0.0)), None),
            (ProjectionGeometry(700.0, 500.0, (50, 44), (0.7, 1.3), beam_axis=(1, 0, 0), detector_u=(0, 0, -1),
                                detector_offset_mm=(3, -4)), VolumePose(np.eye(3), np.array([1.0, 2.0, -1.0]))),
            (ProjectionGeometry(700.0, 500.0, (50, 44), (1.0, 1.0)),                # rotated: the ray kernel
             VolumePose(rotation_matrix((0, 0, 1), 10.0), np.zeros(3)))):
        fast = project_intensity(img, g, pose=pose)
        src, tgt = _rays(grid, g, pose)
        ref = line_integrals(vol, grid, src, tgt).reshape(fast.shape)
        assert ref.max() > 1.0
        np.testing.assert_allclose(fast, ref, rtol=1e-6, atol=1e-9 * ref.max())


def test_mammography_study_bad_input():
    with pytest.raises(InputError, match="compression"):
        simulate_view(BreastPhantom(), CompressionView(compression=1.2))
    ph = BreastPhantom(voxel_mm=3.0, mesh_n=4)
    with pytest.raises(InputError, match="detector"):
        estimate_pose(ph, {"image": np.zeros((5, 5)), "nipple_uv": (0.0, 0.0)}, rolls=(0,), c1_values=(),
                      base_view=CompressionView(pixel_mm=2.0))


def test_resample_method_is_close_to_itk_for_a_rotated_volume():
    grid = ImageGrid((48, 44, 40), np.array([1.0, 1.1, 1.2]), np.array([-24.0, -24.0, -24.0]), np.eye(3))
    img = image_from_array(_smooth_volume(grid).astype(np.float32), grid)
    g = ProjectionGeometry(700.0, 500.0, (60, 56), (1.0, 1.0))
    pose = VolumePose(rotation_matrix((0.2, 1.0, 0.1), 12.0), np.array([2.0, -3.0, 1.0]), np.zeros(3))
    ref = itk_ray_cast_drr(img, g, pose=pose)
    fast = project_intensity(img, g, pose=pose, method="resample")
    m = ref > 0.05 * ref.max()
    rel = np.sqrt(np.mean((fast[m] - ref[m]) ** 2)) / np.sqrt(np.mean(ref[m] ** 2))
    assert 1e-6 < rel < 0.005          # a second interpolation: close, not identical
    with pytest.raises(InputError, match="method"):
        project_intensity(img, g, method="fast")


def test_shear_warp_and_the_per_tissue_plane_mode_are_close_to_itk_for_any_pose():
    grid = ImageGrid((48, 44, 40), np.array([1.0, 1.1, 1.2]), np.array([-24.0, -24.0, -24.0]), np.eye(3))
    vol = _smooth_volume(grid).astype(np.float32)
    img = image_from_array(vol, grid)
    g = ProjectionGeometry(700.0, 500.0, (60, 56), (1.0, 1.0))
    rotated = VolumePose(rotation_matrix((0.2, 1.0, 0.1), 12.0), np.array([2.0, -3.0, 1.0]), np.zeros(3))

    def rel(a, b):
        m = b > 0.05 * b.max()
        return np.sqrt(np.mean((a[m] - b[m]) ** 2)) / np.sqrt(np.mean(b[m] ** 2))

    ref = itk_ray_cast_drr(img, g, pose=rotated)
    warp = project_intensity(img, g, pose=rotated, method="warp")
    assert 1e-7 < rel(warp, ref) < 2e-3            # ITK's samples on the intermediate image, a 2-D warp after
    coarse = project_intensity(img, g, pose=rotated, method="warp", oversample=1.0)
    assert rel(warp, ref) < rel(coarse, ref) < 1e-2
    # per tissue: each label's mask ray cast as ITK does it
    labels = ((1 + (vol > np.median(vol))) * (vol > 0)).astype(np.uint8)
    labels[:3], labels[-3:], labels[:, :3], labels[:, -3:], labels[:, :, :3], labels[:, :, -3:] = 0, 0, 0, 0, 0, 0
    lab = image_from_array(labels, grid)
    for pose, tol in ((None, 1e-6), (rotated, 1e-2)):
        L, names = project_labels(lab, g, pose=pose, method="planes")
        assert names == [1, 2]
        for k, v in enumerate(names):
            mask = image_from_array((labels == v).astype(np.float32), grid)
            assert rel(L[..., k], itk_ray_cast_drr(mask, g, pose=pose)) < tol
        exact, _ = project_labels(lab, g, pose=pose)
        m = exact.sum(-1) > 5.0
        # interpolated masks against exact voxel chords: the totals agree, boundaries differ by partial voxels
        assert np.median(np.abs(L.sum(-1) - exact.sum(-1))[m]) < 1.5
    with pytest.raises(InputError, match="method"):
        project_labels(lab, g, method="fast")
