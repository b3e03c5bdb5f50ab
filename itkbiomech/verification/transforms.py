"""Transform verification: FE fields against analytic maps, files, elastix.

Each case builds its own data and compares with something independent of
the code under test: a closed-form deformation, the exact FE point map run
through a second code path, ITK's and SimpleITK's own file readers, a
B-spline deformation made with ITK's ``BSplineTransform`` (not elastix's),
or a known synthetic truth.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
from scipy import ndimage, optimize

from ..itk_adapters import ImageGrid, image_from_array, image_grid, vector_image_from_array
from ..mechanics import NeoHookean, Problem, fixed, prescribed, solve
from ..mesh.generators import box_mesh, quadratic_tetrahedra, tetrahedralize
from ..mesh.locate import PointLocator
from ..metrics import ncc
from ..registration import fem_registration, ffd_registration, hybrid_registration
from ..studies.texture import textured_image
from ..transform import (
    displacement_field_transform,
    fe_displacement_field,
    map_points,
    read_displacement_field,
    read_transform,
    write_displacement_field,
    write_transform,
)
from ..units import MM
from ..warp import transform_to_field, warp_image
from .common import CaseResult, run_flat, timed

__all__ = ["run_transforms_verification", "CASES", "grid_around"]


def rotation(axis, angle):
    """Rotation matrix about a unit ``axis`` by ``angle`` (rad)."""
    a = np.asarray(axis, dtype=float)
    a = a / np.linalg.norm(a)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def grid_around(lo_mm, hi_mm, spacing_mm, *, direction=None, margin_mm=5.0) -> ImageGrid:
    """An image grid (any direction) that covers the box [lo, hi] (mm) with a margin."""
    d = np.eye(3) if direction is None else np.asarray(direction, dtype=float)
    sp = np.full(3, float(spacing_mm)) if np.isscalar(spacing_mm) else np.asarray(spacing_mm, dtype=float)
    lo, hi = np.asarray(lo_mm, dtype=float), np.asarray(hi_mm, dtype=float)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    local = corners @ np.linalg.inv(d).T          # coordinates along the grid axes
    l0 = local.min(axis=0) - margin_mm
    l1 = local.max(axis=0) + margin_mm
    size = tuple(int(v) for v in np.ceil((l1 - l0) / sp) + 1)
    return ImageGrid(size, sp, d @ l0, d)


def _lateral_stretch(stretch: float, c1: float, kappa: float) -> float:
    """Lateral stretch of uniaxial loading with traction-free sides.

    Decoupled neo-Hookean ``C1 (I1bar - 3) + kappa/2 (J - 1)^2``: the lateral
    Cauchy stress ``2 C1 / J * J^(-2/3) (mu^2 - l^2) / 3 + kappa (J - 1)``
    vanishes, with ``J = l mu^2``.
    """
    def sigma_lateral(mu):
        J = stretch * mu * mu
        return 2.0 * c1 / J * J ** (-2.0 / 3.0) * (mu * mu - stretch * stretch) / 3.0 + kappa * (J - 1.0)

    guess = stretch ** -0.5
    return optimize.brentq(sigma_lateral, 0.5 * guess, 2.0 * guess, xtol=1e-15, rtol=1e-15)


def _body_mask(grid: ImageGrid, lo_mm, hi_mm) -> np.ndarray:
    p = grid.physical_points()
    return np.all((p >= np.asarray(lo_mm)) & (p <= np.asarray(hi_mm)), axis=-1)


@timed
def homogeneous_fe_warp(stretch: float = 0.7, *, n: int = 4, edge_mm: float = 40.0,
                        spacing_mm: float = 1.0):
    """FE uniaxial compression of a block, as a field on an oblique grid, vs the analytic map.

    Two rows: the largest pull-back field error inside the body (mm, must be
    below 1e-6 mm) and the NCC of the FE-warped image with the analytically
    resampled one (an ``itk.AffineTransform``), which must exceed 0.999.
    """
    import itk

    c1, ratio = 1.0e3, 1.0e3
    L = edge_mm * MM
    mesh = box_mesh((n, n, n), (L, L, L))
    prob = Problem(mesh, NeoHookean(c1=c1, kappa_ratio=ratio),
                   [fixed("xmin", "x"), fixed("ymin", "y"), fixed("zmin", "z"),
                    prescribed("zmax", (stretch - 1.0) * L, "z")])
    sol = solve(prob, n_steps=4)
    mu = _lateral_stretch(stretch, c1, ratio * c1)
    F = np.diag([mu, mu, stretch])
    # An oblique, left-handed-looking (LPS-like) grid: the direction matrix must be honoured.
    direction = rotation((1, 2, 3), 0.35) @ np.diag([-1.0, -1.0, 1.0])
    hi_def = edge_mm * np.array([mu, mu, stretch])
    grid = grid_around(np.zeros(3), hi_def, spacing_mm, direction=direction, margin_mm=4.0)
    fe = fe_displacement_field(mesh, sol, grid)
    inside = fe.mask_array()
    P = grid.physical_points()
    X = P @ np.linalg.inv(F).T
    err = np.linalg.norm(P + fe.array() - X, axis=-1)[inside].max()

    src_grid = grid_around(np.zeros(3), np.full(3, edge_mm), spacing_mm, margin_mm=4.0)
    source = textured_image(src_grid, correlation_mm=2.5, seed=1,
                            body=_body_mask(src_grid, np.zeros(3), np.full(3, edge_mm)))
    warped = warp_image(source, fe.transform, reference_image=grid)
    affine = itk.AffineTransform[itk.D, 3].New()
    affine.SetMatrix(itk.matrix_from_array(np.linalg.inv(F)))
    analytic = warp_image(source, affine, reference_image=grid)
    score = ncc(warped, analytic, inside)
    dofs = 3 * mesh.n_nodes
    details = {"lateral_stretch": mu, "inside_voxels": int(inside.sum()), "grid_size": list(grid.size)}
    return [
        CaseResult.compare("homogeneous_fe_warp", 0.0, err, tolerance=1e-6, dofs=dofs, unit="mm",
                           description="max |pull-back - analytic inverse map| inside the body",
                           details=details),
        CaseResult.compare("homogeneous_fe_warp_ncc", 1.0, score, tolerance=1e-3, dofs=dofs,
                           description="NCC(FE-warped image, analytically resampled image)"),
    ]


def bent_configuration(mesh, amplitude=0.12):
    """A smooth non-affine map of the nodes (bend + twist + bulge), in the mesh unit."""
    X = mesh.nodes
    c = X.mean(axis=0)
    L = np.ptp(X, axis=0).max()
    s = (X - c) / L
    ang = amplitude * 3.0 * s[:, 2]
    cos, sin = np.cos(ang), np.sin(ang)
    x = X.copy()
    x[:, 0] = c[0] + (s[:, 0] * cos - s[:, 1] * sin) * L
    x[:, 1] = c[1] + (s[:, 0] * sin + s[:, 1] * cos) * L
    x[:, 0] += amplitude * L * s[:, 2] ** 2
    x[:, 2] += amplitude * 0.5 * L * np.sin(np.pi * s[:, 0]) * (1.0 + s[:, 1])
    return x


@timed
def pullback_inverse(*, n_points: int = 2000, seed: int = 0):
    """Push-forward then pull-back of random interior points (hex8 and curved tet10).

    Two code paths must agree: the exact point map (binned location) both
    ways, and the dense pull-back field (element-wise rasterisation) at grid
    points pushed forward again. Largest error (mm) over both meshes.
    """
    rng = np.random.default_rng(seed)
    L = 0.05
    worst_points = worst_grid = 0.0
    n_dofs = disagree = 0
    for kind in ("hexahedron", "tetra10"):
        mesh = box_mesh((6, 5, 4), (L, 0.8 * L, 0.6 * L))
        if kind == "tetra10":
            mesh = quadratic_tetrahedra(tetrahedralize(box_mesh((4, 3, 3), (L, 0.8 * L, 0.6 * L))))
        x = bent_configuration(mesh)
        X_mm = mesh.nodes / MM
        lo, hi = X_mm.min(axis=0), X_mm.max(axis=0)
        pts = lo + (hi - lo) * rng.uniform(0.02, 0.98, (n_points, 3))
        fwd = map_points(mesh, x, pts)
        back = map_points(mesh, x, fwd, direction="inverse")
        worst_points = max(worst_points, np.abs(back - pts).max())
        x_mm = x / MM
        grid = grid_around(x_mm.min(axis=0), x_mm.max(axis=0), 1.5, direction=rotation((0, 1, 1), 0.3),
                           margin_mm=2.0)
        fe = fe_displacement_field(mesh, x, grid)
        inside = fe.mask_array()
        P = grid.physical_points()[inside]
        Xg = P + fe.array()[inside]
        again = map_points(mesh, x, Xg)
        worst_grid = max(worst_grid, np.abs(again - P).max())
        # The two location paths must agree on which grid points are inside.
        elem, _ = PointLocator(mesh, x_mm).locate(grid.physical_points().reshape(-1, 3))
        disagree += int(np.count_nonzero((elem.reshape(grid.shape) >= 0) != inside))
        n_dofs += 3 * mesh.n_nodes
    res = CaseResult.compare("pullback_inverse", 0.0, max(worst_points, worst_grid), tolerance=1e-6,
                             dofs=n_dofs, unit="mm",
                             description="phi(phi^-1(p)) - p for scattered points and grid points",
                             details={"points_mm": worst_points, "grid_mm": worst_grid,
                                      "inside_disagreements": disagree})
    res.passed = bool(res.passed and disagree == 0)
    return res


@timed
def roundtrip_files(*, tmpdir=None):
    """Write and read the FE transform as .h5/.tfm and as .nii.gz/.nrrd/.mha images.

    Read back by ITK and by SimpleITK; largest difference of the vectors,
    the geometry and ``TransformPoint`` at interior points (mm).
    """
    import itk
    import SimpleITK as sitk

    mesh = quadratic_tetrahedra(tetrahedralize(box_mesh((3, 3, 2), (0.03, 0.03, 0.02))))
    x = bent_configuration(mesh)
    x_mm = x / MM
    grid = grid_around(x_mm.min(axis=0), x_mm.max(axis=0), (1.0, 1.2, 1.5),
                       direction=rotation((1, 0, 1), -0.4), margin_mm=2.0)
    fe = fe_displacement_field(mesh, x, grid, outside="nearest")
    ref = fe.array()
    inside = fe.mask_array()
    probe = grid.physical_points()[inside][::7][:300]
    expect = np.array([fe.transform.TransformPoint([float(v) for v in p]) for p in probe])
    per_format = {}
    with tempfile.TemporaryDirectory(dir=tmpdir) as d:
        for ext in ("h5", "tfm", "nii.gz", "nrrd", "mha"):
            path = Path(d) / f"fe.{ext}"
            if ext in ("h5", "tfm"):
                write_transform(fe, path)
                t = read_transform(path)
                field = itk.DisplacementFieldTransform[itk.D, 3].cast(t).GetDisplacementField()
                st = sitk.ReadTransform(str(path))
            else:
                write_displacement_field(fe, path)
                field, t = read_displacement_field(path)
                simg = sitk.ReadImage(str(path), sitk.sitkVectorFloat64)
                st = sitk.DisplacementFieldTransform(simg)
            g = image_grid(field)
            e_geom = max(np.abs(g.spacing - grid.spacing).max(), np.abs(g.origin - grid.origin).max(),
                         np.abs(g.direction - grid.direction).max(), 0.0 if g.size == grid.size else np.inf)
            e_vec = np.abs(itk.array_from_image(field) - ref).max()
            got = np.array([t.TransformPoint([float(v) for v in p]) for p in probe])
            got_s = np.array([st.TransformPoint(tuple(float(v) for v in p)) for p in probe])
            e_pt = max(np.abs(got - expect).max(), np.abs(got_s - expect).max())
            per_format[ext] = float(max(e_geom, e_vec, e_pt))
    exact = {k: v for k, v in per_format.items() if k != "nii.gz"}
    dofs = 3 * mesh.n_nodes
    return [
        CaseResult.compare("roundtrip_files", 0.0, max(exact.values()), tolerance=1e-9, dofs=dofs, unit="mm",
                           description="write/read with ITK and SimpleITK: .h5 .tfm .nrrd .mha",
                           details=per_format),
        # NIfTI keeps the vectors in float64 but its geometry (qform/sform)
        # in float32: origins of ~100 mm round-trip to ~1e-5 mm.
        CaseResult.compare("roundtrip_files_nifti", 0.0, per_format["nii.gz"], tolerance=1e-5, dofs=dofs,
                           unit="mm", description="the same through .nii.gz (float32 header geometry)"),
    ]


def _random_bspline(grid: ImageGrid, *, control_mm: float, amplitude_mm: float, seed: int):
    """An ``itk.BSplineTransform`` (ITK's, independent of elastix) with random interior coefficients."""
    import itk

    lo_idx = np.zeros(3)
    extent = (np.asarray(grid.size) - 1) * grid.spacing
    mesh_size = [max(1, int(round(e / control_mm))) for e in extent]
    t = itk.BSplineTransform[itk.D, 3, 3].New()
    t.SetTransformDomainOrigin(itk.Point[itk.D, 3]([float(v) for v in grid.index_to_physical_points(lo_idx[None])[0]]))
    t.SetTransformDomainPhysicalDimensions([float(v) for v in extent])
    t.SetTransformDomainMeshSize(mesh_size)
    t.SetTransformDomainDirection(itk.matrix_from_array(np.ascontiguousarray(grid.direction)))
    n_per = int(np.prod([m + 3 for m in mesh_size]))
    rng = np.random.default_rng(seed)
    coef = rng.normal(0.0, amplitude_mm, (3,) + tuple(m + 3 for m in mesh_size[::-1]))
    # Zero the outer ring of coefficients: the deformation fades at the border.
    coef[:, [0, 1, -2, -1], :, :] = 0
    coef[:, :, [0, 1, -2, -1], :] = 0
    coef[:, :, :, [0, 1, -2, -1]] = 0
    params = t.GetParameters()
    flat = coef.reshape(3, n_per).ravel()
    for i, v in enumerate(flat):
        params.SetElement(i, float(v))
    t.SetParameters(params)
    return t


@timed
def ffd_recovers_bspline(*, size: int = 48, spacing_mm: float = 2.0, amplitude_mm: float = 12.0, seed: int = 3):
    """elastix's multi-level FFD recovers a known ITK B-spline deformation of a textured volume.

    Mean vector error (mm) over the volume away from the border, must be
    below half a voxel.
    """
    grid = ImageGrid((size,) * 3, np.full(3, spacing_mm), np.full(3, -0.5 * (size - 1) * spacing_mm),
                     rotation((0, 0, 1), 0.2))
    truth = _random_bspline(grid, control_mm=40.0, amplitude_mm=amplitude_mm, seed=seed)
    moving = textured_image(grid, correlation_mm=2.0 * spacing_mm, seed=seed)
    fixed_img = warp_image(moving, truth, interpolator="bspline")
    res = ffd_registration(fixed_img, moving)
    d_true = transform_to_field(truth, grid)
    d_est = transform_to_field(res.transform, grid)
    border = int(np.ceil(10.0 / spacing_mm))
    core = np.zeros(grid.shape, dtype=bool)
    core[border:-border, border:-border, border:-border] = True
    err = np.linalg.norm(d_est - d_true, axis=-1)[core]
    true_mag = np.linalg.norm(d_true, axis=-1)[core]
    return CaseResult.below("ffd_recovers_bspline", 0.5 * spacing_mm, float(err.mean()), dofs=0, unit="mm",
                            description="mean |elastix FFD - true B-spline| (bound: half a voxel)",
                            details={"true_mean_mm": float(true_mag.mean()), "true_max_mm": float(true_mag.max()),
                                     "error_p95_mm": float(np.percentile(err, 95)),
                                     "elastix_s": res.wall_s, "final_metric": res.final_metric})


def hybrid_pair(*, spacing_mm: float = 1.5, bump_mm: float = 3.0, push_mm=(8.0, 0.0, -12.0), seed: int = 5):
    """A digital image pair whose truth is an FE deformation plus a local perturbation.

    The "measured" deformation is an FE solution on a *fine quadratic
    tetrahedral* mesh (a block, 60 x 50 x 40 mm, bottom fixed, top pushed
    down 12 mm and sideways 8 mm) followed by a Gaussian bump of
    ``bump_mm``; the model that the registrations get is a *coarse hex* FE
    solution of the same loading, so the model never sees its own output.

    Returns
    -------
    dict
        ``fixed``, ``moving`` (itk images), ``fe_model`` (FEDisplacementField,
        pull-back on the fixed grid), ``truth`` (the true pull-back
        displacement (mm) on the fixed grid), ``body`` (deformed-body mask on
        the fixed grid), ``grid``, ``dofs``.
    """
    import itk

    size = np.array([60.0, 50.0, 40.0])
    L = size * MM
    push = np.asarray(push_mm, dtype=float) * MM

    def solve_block(mesh):
        top = mesh.select_nodes_on_plane((0, 0, L[2]), (0, 0, 1))
        bottom = mesh.select_nodes_on_plane((0, 0, 0), (0, 0, 1))
        prob = Problem(mesh, NeoHookean(c1=1.0e3, kappa_ratio=1.0e3),
                       [fixed(bottom, "xyz"), prescribed(top, np.tile(push, (len(top), 1)), "xyz")])
        return solve(prob, n_steps=4)

    fine = quadratic_tetrahedra(tetrahedralize(box_mesh((6, 5, 4), L)))
    coarse = box_mesh((6, 5, 4), L)
    sol_fine = solve_block(fine)
    sol_coarse = solve_block(coarse)

    src_grid = grid_around(np.zeros(3), size, spacing_mm, margin_mm=12.0)
    body_ref = _body_mask(src_grid, np.zeros(3), size)
    moving = textured_image(src_grid, correlation_mm=2.0 * spacing_mm, seed=seed, body=body_ref)

    grid = src_grid   # the same field of view in both set-ups, as for two scans
    P = grid.physical_points().reshape(-1, 3)
    # Bump in the deformed space, centred in the upper half of the body.
    centre = np.array([0.55 * size[0] + 0.75 * push_mm[0], 0.5 * size[1], 0.55 * (size[2] + push_mm[2])])
    sigma = 7.0
    r2 = ((P - centre) ** 2).sum(axis=1) / sigma ** 2
    bump = bump_mm * np.exp(-0.5 * r2)[:, None] * np.array([0.6, 0.8, 0.0])
    # Truth pull-back: x -> phi_fine^-1(x + b(x)) (the bump acts in the deformed space).
    Xt = map_points(fine, sol_fine.positions, P + bump, direction="inverse", outside="keep")
    truth = (Xt - P).reshape(grid.shape + (3,))
    fe_truth = fe_displacement_field(fine, sol_fine.positions, grid)
    body = fe_truth.mask_array()
    warped = warp_image(moving, displacement_field_transform(vector_image_from_array(truth, grid)),
                        reference_image=grid)
    # Outside the deformed body is air: background, not a ghost of the source.
    fixed_img = image_from_array(np.where(body, itk.array_from_image(warped), 0.0).astype(np.float32), grid)
    fe_model = fe_displacement_field(coarse, sol_coarse.positions, grid, outside="nearest")
    return {"fixed": fixed_img, "moving": moving, "fe_model": fe_model, "truth": truth, "body": body,
            "grid": grid, "dofs": 3 * (fine.n_nodes + coarse.n_nodes)}


def registration_errors(result, pair, metric_mask=None) -> dict:
    """Vector error (mm) against the truth inside the deformed body, and NCC.

    ``ncc_body`` is over the deformed body, ``ncc_mask`` over
    ``metric_mask`` (the region the registration optimised), when given.
    """
    est = transform_to_field(result.transform, pair["grid"])
    err = np.linalg.norm(est - pair["truth"], axis=-1)[pair["body"]]
    out = {"mean_mm": float(err.mean()), "p95_mm": float(np.percentile(err, 95)),
           "max_mm": float(err.max()), "ncc_body": ncc(result.warped, pair["fixed"], pair["body"]),
           "wall_s": float(result.wall_s)}
    if metric_mask is not None:
        out["ncc_mask"] = ncc(result.warped, pair["fixed"], metric_mask)
    return out


@timed
def hybrid_beats_both(*, spacing_mm: float = 1.5):
    """FEM+FFD has a lower residual than FEM alone and FFD alone (thesis tables 3-4 ordering).

    Residual: mean vector error (mm) against the known truth inside the
    deformed body; passes when hybrid < min(FEM, FFD). NCC over the body
    and over the registration mask are reported beside it.
    """
    pair = hybrid_pair(spacing_mm=spacing_mm)
    region = ndimage.binary_dilation(pair["body"], iterations=3)
    mask = image_from_array(region.astype(np.uint8), pair["grid"])
    runs = {
        "fem": fem_registration(pair["fixed"], pair["moving"], pair["fe_model"]),
        "ffd": ffd_registration(pair["fixed"], pair["moving"], fixed_mask=mask),
        "fem+ffd": hybrid_registration(pair["fixed"], pair["moving"], pair["fe_model"], fixed_mask=mask),
    }
    errors = {k: registration_errors(r, pair, region) for k, r in runs.items()}
    best_single = min(errors["fem"]["mean_mm"], errors["ffd"]["mean_mm"])
    return CaseResult.below("hybrid_beats_both", best_single, errors["fem+ffd"]["mean_mm"], dofs=pair["dofs"],
                            unit="mm", description="mean vector error: FEM+FFD below min(FEM, FFD)",
                            details=errors)


CASES = {
    "homogeneous_fe_warp": homogeneous_fe_warp,
    "pullback_inverse": pullback_inverse,
    "roundtrip_files": roundtrip_files,
    "ffd_recovers_bspline": ffd_recovers_bspline,
    "hybrid_beats_both": hybrid_beats_both,
}


def run_transforms_verification(names=None, *, progress=None):
    """Run the transform verification cases; returns a flat list of CaseResults."""
    return run_flat(CASES, names, suite="transforms", progress=progress)
