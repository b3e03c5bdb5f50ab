"""Block matching, similarity, landmark measures and statistics.

Checks against known synthetic deformations (sub-voxel and integer
translations), ITK's own BlockMatchingImageFilter, an independent FFT
implementation of the NCC surfaces, numpy/scipy formulas and published R
outputs (through the verification cases).
"""

import meshio
import numpy as np
import pytest
from scipy import ndimage

from itkbiomech.errors import InputError
from itkbiomech.itk_adapters import ImageGrid, image_from_array
from itkbiomech.metrics import (
    BlockMatchingMetric,
    block_matching,
    compare_models,
    format_comparison,
    ncc,
    ncc2,
    nmi,
    ssd,
)
from itkbiomech.metrics import _bmkernels as K
from itkbiomech.metrics._bmkernels import _eig_ratio3, _solve3
from itkbiomech.metrics.blockmatching import _ncc_surfaces, itk_block_matching, itk_safe_points
from itkbiomech.studies.texture import textured_image
from itkbiomech.verification.blockmatching import interior_mask, landmarks_analytic, ncc2_meaning, stats_reference
from itkbiomech.warp import warp_image


@pytest.fixture(scope="module")
def texture_pair():
    """A textured volume on an anisotropic grid and its exact sub-voxel translation."""
    import itk

    grid = ImageGrid((40, 36, 30), np.array([1.0, 1.1, 1.5]), np.array([-5.0, 2.0, 7.0]), np.eye(3))
    moving = textured_image(grid, correlation_mm=2.0, seed=11)
    shift = np.array([0.4, -1.3, 1.9])
    t = itk.TranslationTransform[itk.D, 3].New()
    t.SetOffset([float(v) for v in shift])
    fixed = warp_image(moving, t, interpolator="bspline")     # fixed(x) = moving(x + shift)
    return grid, fixed, moving, shift


def _interior(grid, margin_mm):
    return interior_mask(grid, margin_mm)


def test_subvoxel_translation_recovered(texture_pair):
    grid, fixed, moving, shift = texture_pair
    field = block_matching(fixed, moving, fixed_mask=_interior(grid, 5.0))
    assert len(field) > 500
    err_vox = np.abs(field.vectors[field.valid] - shift) / grid.spacing
    assert err_vox.max() < 0.1
    assert np.allclose(field.vectors[field.valid].mean(axis=0), shift, atol=2e-3)
    # Every block is accounted for: valid or dropped for a named reason.
    assert len(field) + sum(field.reasons.values()) == len(field.valid)
    assert np.all(np.isfinite(field.vectors)) and np.all(field.vectors[~field.valid] == 0)
    assert np.all((field.ncc2 >= 0) & (field.ncc2 <= 1 + 1e-12))
    assert field.ncc2[field.valid].min() > 0.99          # NCC^2 at the refined peak of an exact shift


def test_direct_ncc_surfaces_match_fft():
    """The compiled direct correlation and the batched FFT one are independent implementations."""
    rng = np.random.default_rng(0)
    M = ndimage.gaussian_filter(rng.standard_normal((30, 32, 34)), 1.5)
    F = ndimage.shift(M, (0.3, -0.7, 1.2), order=3)
    n, r = np.array([5, 4, 6]), np.array([2, 3, 1])
    starts = np.stack(np.meshgrid(*[np.arange(6, 20, 4)] * 3, indexing="ij"), -1).reshape(-1, 3)
    wstart = starts - r
    P = n + 2 * r
    T = np.stack([F[s[0]:s[0] + n[0], s[1]:s[1] + n[1], s[2]:s[2] + n[2]] for s in starts])
    W = np.stack([M[w[0]:w[0] + P[0], w[1]:w[1] + P[1], w[2]:w[2] + P[2]] for w in wstart])
    direct = K.ncc_surfaces_direct(F, M, starts, wstart, n, 2 * r + 1)
    fft = _ncc_surfaces(T, W, tuple(n))
    assert direct.shape == fft.shape
    np.testing.assert_allclose(direct, fft, atol=1e-10)


def test_closed_form_3x3_helpers():
    rng = np.random.default_rng(3)
    for _ in range(20):
        A = rng.standard_normal((3, 3))
        H = A @ A.T + 1e-3 * np.eye(3)
        b = rng.standard_normal(3)
        x = np.empty(3)
        assert _solve3(H, b, x)
        np.testing.assert_allclose(x, np.linalg.solve(H, b), rtol=1e-8, atol=1e-8)
        ev = np.linalg.eigvalsh(H)
        assert abs(_eig_ratio3(H) - ev[0] / ev[2]) < 1e-9
    assert not _solve3(np.ones((3, 3)), np.ones(3), np.empty(3))
    assert _eig_ratio3(np.diag([1.0, 0.0, 0.0])) == pytest.approx(0.0, abs=1e-12)


def test_agrees_with_itk_filter_at_integer_shift():
    import itk

    grid = ImageGrid((36, 34, 30), np.array([1.0, 1.2, 1.5]), np.array([3.0, -2.0, 1.0]), np.eye(3))
    moving = textured_image(grid, correlation_mm=2.0, seed=3)
    M = itk.array_from_image(moving).astype(np.float64)
    fixed = image_from_array(np.roll(M, (2, -1, 3), axis=(0, 1, 2)), grid)   # d = -(3, -1, 2) voxels
    field = block_matching(fixed, moving, fixed_mask=_interior(grid, 5.0))
    keep = field.valid & itk_safe_points(fixed, field.centres, 2, 4)
    assert keep.sum() > 50
    d_itk, sim, _ = itk_block_matching(fixed, moving, field.centres[keep], block_radius=2, search_radius=4)
    truth = -np.array([3, -1, 2]) * grid.spacing
    np.testing.assert_allclose(d_itk, np.broadcast_to(truth, d_itk.shape), atol=1e-4)
    np.testing.assert_allclose(field.vectors[keep], d_itk, atol=1e-4)
    assert sim.min() > 0.999
    with pytest.raises(InputError, match="border"):
        itk_block_matching(fixed, moving, grid.index_to_physical_points(np.zeros((1, 3))))


def test_bad_input_is_named():
    grid = ImageGrid((20, 20, 20), np.ones(3), np.zeros(3), np.eye(3))
    rng = np.random.default_rng(0)
    a = image_from_array(rng.standard_normal(grid.shape), grid)
    other = image_from_array(rng.standard_normal(grid.shape),
                             ImageGrid((20, 20, 20), np.full(3, 2.0), np.zeros(3), np.eye(3)))
    with pytest.raises(InputError, match="same grid"):
        block_matching(a, other)
    with pytest.raises(InputError, match="empty"):
        block_matching(a, a, fixed_mask=image_from_array(np.zeros(grid.shape, np.uint8), grid))
    with pytest.raises(InputError, match="constant"):
        block_matching(image_from_array(np.ones(grid.shape), grid), a)
    with pytest.raises(InputError, match="larger than the image"):
        block_matching(a, a, final_block_mm=30.0)
    with pytest.raises(InputError, match="unknown block-matching setting"):
        block_matching(a, a, block_size=3)
    nan = rng.standard_normal(grid.shape)
    nan[3, 4, 5] = np.nan
    with pytest.raises(InputError, match="non-finite"):
        block_matching(image_from_array(nan, grid), a)


def test_error_field_summaries_regions_and_exports(texture_pair, tmp_path):
    grid, fixed, moving, shift = texture_pair
    field = block_matching(fixed, moving, fixed_mask=_interior(grid, 5.0))
    m = field.magnitudes
    s = field.summary()
    assert s["n"] == len(m)
    assert s["mean"] == pytest.approx(m.mean())
    assert s["se"] == pytest.approx(m.std(ddof=1) / np.sqrt(len(m)))
    assert s["median"] == pytest.approx(np.median(m))
    assert s["p95"] == pytest.approx(np.percentile(m, 95))

    # Regional subsets: a half-space label and the distance to a plane.
    P = grid.physical_points()
    xmid = float(np.median(field.centres[:, 0]))
    labels = image_from_array((P[..., 0] > xmid).astype(np.uint8) + 1, grid)
    left, right = field.in_label(labels, 1), field.in_label(labels, 2)
    assert len(left) + len(right) == len(field)
    assert np.all(left.centres[:, 0] <= xmid + 0.5 * grid.spacing[0])
    plane = np.stack(np.meshgrid(np.linspace(-5, 40, 46), np.linspace(0, 45, 46), indexing="ij"), -1).reshape(-1, 2)
    zc = float(np.median(field.centres[:, 2]))
    plane_pts = np.column_stack([plane, np.full(len(plane), zc)])
    near = field.near_surface(plane_pts, 3.0)
    assert len(near) > 0 and np.all(np.abs(near.centres[near.valid][:, 2] - zc) <= 3.0 + 1e-9)
    vn, vt = field.normal_tangential(plane_pts, np.tile([0.0, 0.0, 1.0], (len(plane_pts), 1)))
    np.testing.assert_allclose(vn, field.vectors[field.valid][:, 2])
    np.testing.assert_allclose(vt, np.linalg.norm(field.vectors[field.valid][:, :2], axis=1))

    csv = tmp_path / "errors.csv"
    field.to_csv(csv)
    data = np.loadtxt(csv, delimiter=",", skiprows=1)
    assert data.shape == (len(field.valid), 9)
    np.testing.assert_allclose(data[field.valid, 3:6], field.vectors[field.valid], atol=1e-5)
    vtk = tmp_path / "errors.vtu"
    field.to_vtk(vtk)
    back = meshio.read(vtk)
    np.testing.assert_allclose(back.point_data["error_mm"], field.vectors[field.valid])
    png = tmp_path / "errors.png"
    field.plot(background=fixed, path=png, title="test")
    assert png.stat().st_size > 10_000

    metric = BlockMatchingMetric(fixed, moving, fixed_mask=_interior(grid, 5.0))
    assert metric.get_value() == pytest.approx(m.mean())
    with pytest.raises(InputError, match="set the fixed and the moving image"):
        BlockMatchingMetric().get_value()


def test_similarity_measures_against_formulas():
    rng = np.random.default_rng(5)
    a = rng.standard_normal((12, 13, 14))
    b = 0.5 * a + rng.standard_normal(a.shape)
    mask = np.zeros(a.shape, np.uint8)
    mask[2:10, 3:11, 1:12] = 1
    x, y = a[mask > 0], b[mask > 0]
    assert ncc(a, b, mask) == pytest.approx(np.corrcoef(x, y)[0, 1])
    assert ncc2(a, -b) == pytest.approx(np.corrcoef(a.ravel(), b.ravel())[0, 1] ** 2)
    assert ssd(a, b, mask) == pytest.approx(np.mean((x - y) ** 2))
    assert nmi(a, a) == pytest.approx(2.0)
    assert 1.0 <= nmi(a, b, mask) < nmi(a, 2 * a + 1)
    with pytest.raises(InputError, match="constant"):
        ncc(np.ones(a.shape), b)
    with pytest.raises(InputError, match="share a grid"):
        ssd(a, b[:-1])
    with pytest.raises(InputError, match="mask is empty"):
        ncc(a, b, np.zeros(a.shape))


def test_landmarks_and_statistics_verification_cases():
    for case in (landmarks_analytic, ncc2_meaning, stats_reference):
        results = case()
        assert results and all(r.passed for r in results), [(r.name, r.computed) for r in results]


def test_compare_models_chooses_and_reports_the_test():
    rng = np.random.default_rng(2)
    fem = rng.normal(3.0, 1.0, 60)
    hybrid = fem - rng.normal(0.8, 0.3, 60)
    r = compare_models({"FEM": fem, "FEM+FFD": hybrid}, paired=True)
    assert r["test"] == "paired t-test" and r["p"] < 1e-10
    skewed = compare_models({"A": rng.exponential(1.0, 80), "B": rng.exponential(1.5, 80)})
    assert skewed["test"] == "Mann-Whitney U"
    three = compare_models({"a": rng.normal(0, 1, 40), "b": rng.normal(0, 1, 40), "c": rng.normal(1.5, 1, 40)})
    assert three["test"].startswith("one-way ANOVA") and three["p"]["a vs c"] < 1e-3
    text = format_comparison(r)
    assert "paired t-test" in text and "FEM+FFD" in text
    with pytest.raises(InputError):
        compare_models({"only": fem})
