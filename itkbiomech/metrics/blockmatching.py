"""Hierarchical block matching: the regional error vector field (thesis 3.1.2).

Given a fixed image (for example the measured, compressed image) and a moving
image on the same grid (for example the FE-warped prediction), block matching
finds for every block of the fixed image the translation ``d`` (mm) with
``fixed(x) ~ moving(x + d)``: the same convention as an ITK resampling
transform. Where a model is right the vectors vanish; their pattern shows
where and how it is wrong.

The algorithm:

1. a global rigid translation: FFT cross-correlation of blurred,
   cosine-tapered images (on the coarsest pyramid level), with sub-voxel
   peak refinement;
2. a hierarchy of 50 %-overlapping 3-D blocks halving in size down to the
   final size (default 5 mm), each level matched on an image pyramid (low-pass
   filtered and subsampled by 2^L, so every level's blocks have the final
   block's voxel count; the last level unfiltered); every block's
   translation is the peak of the normalised cross-correlation (NCC) of the
   fixed block over a search window of the moving image (all integer shifts:
   directly in compiled code for small blocks, by FFT and integral images
   for large ones), started from the translation interpolated from the
   coarser level, and refined to sub-voxel precision by Levenberg-Marquardt
   on cubic B-spline samples of the moving image, invariant to gain and
   offset like the NCC (:mod:`._bmkernels`).

Block and search sizes are set in mm and converted per axis, so anisotropic
voxels are handled. Search windows are clipped to the image. Blocks with too
little foreground in the masks, too little texture, no shift inside the
image, a peak on the edge of the search window, a low NCC or a sub-voxel
refinement that does not converge are dropped and counted by reason, never
returned as zero.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field

import meshio
import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from ..errors import InputError
from ..itk_adapters import image_from_array, image_grid
from . import _bmkernels
from .similarity import as_array
from .statistics import describe

__all__ = ["BlockMatchingSettings", "block_matching", "global_translation", "BlockMatchingMetric",
           "match_blocks", "sample_image", "independent_blocks"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class BlockMatchingSettings:
    """Parameters of :func:`block_matching`.

    Attributes
    ----------
    final_block_mm : float
        Edge of the finest blocks (mm).
    levels : int or None
        Number of levels (block edge doubles per level up); default: as many
        as fit, at most 4, with the coarsest block at most half the smallest
        image extent.
    search_fraction : float
        Search radius at the finer levels as a fraction of the block edge
        (the coarsest level searches half a block).
    min_search_voxels : int
        Smallest search radius (voxels of the level's pyramid image, i.e.
        ``2^L`` voxels of the full image at level L).
    min_foreground : float
        Least fraction of a block inside the fixed mask (and of its window
        inside the moving mask) for the block to count.
    min_texture : float
        Least standard deviation of a fixed block relative to the standard
        deviation of the fixed image inside its mask.
    min_ncc : float
        Least NCC at the peak for a block to be valid.
    min_eigen_ratio : float
        Least ratio of the smallest to the largest eigenvalue of the block's
        structure tensor (sum of gradient outer products): blocks below it
        have nearly one-dimensional structure (the aperture problem) and are
        dropped as "unstable".
    blur_fraction : float
        Gaussian sigma of the low-pass filter at coarse levels as a fraction
        of the block edge (the last level is unblurred). Coarse levels are
        matched on an image pyramid: level L is filtered (sigma at least
        2^(L-1) voxels, the anti-aliasing filter) and subsampled by 2^L, and
        its blocks have the final block's voxel count.
    global_translation : bool
        Start with the global rigid translation.
    max_global_shift_mm : float or None
        Bound on the global translation (default a quarter of the extent).
    chunk_voxels : int
        Work in batches of about this many window voxels (memory bound).
    """

    final_block_mm: float = 5.0
    levels: int | None = None
    search_fraction: float = 0.25
    min_search_voxels: int = 2
    min_foreground: float = 0.5
    min_texture: float = 0.05
    min_ncc: float = 0.2
    min_eigen_ratio: float = 0.01
    blur_fraction: float = 0.1
    global_translation: bool = True
    max_global_shift_mm: float | None = None
    chunk_voxels: int = 20_000_000


@dataclass
class ErrorField:
    """Block-matching result: block centres and error vectors in ITK physical mm.

    Attributes
    ----------
    centres : ndarray (n, 3)
        Block centres (mm) of the final level.
    vectors : ndarray (n, 3)
        Error vectors (mm): ``fixed(c) ~ moving(c + v)``.
    ncc2 : ndarray (n,)
        Squared NCC at the peak (0 for dropped blocks).
    valid : ndarray of bool (n,)
    reasons : dict
        Dropped blocks of the final level by reason.
    block_mm : ndarray (3,)
        Final block edge per axis (x, y, z) in mm, after rounding to voxels.
    levels : list of dict
        Per level: block size (mm), blocks, valid, dropped by reason, mean
        magnitude (mm).
    global_translation : ndarray (3,)
        The global rigid translation (mm).
    """

    centres: np.ndarray
    vectors: np.ndarray
    ncc2: np.ndarray
    valid: np.ndarray
    reasons: dict
    block_mm: np.ndarray
    levels: list = field(default_factory=list)
    global_translation: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __len__(self):
        return int(self.valid.sum())

    @property
    def magnitudes(self) -> np.ndarray:
        """|v| (mm) of the valid blocks."""
        return np.linalg.norm(self.vectors[self.valid], axis=1)

    def summary(self) -> dict:
        """Mean +- standard error of the magnitudes with n, median and 95th percentile (mm)."""
        m = self.magnitudes
        out = describe(m)
        out["dropped"] = dict(self.reasons)
        out["components_mean_mm"] = (self.vectors[self.valid].mean(axis=0).tolist() if len(m) else [np.nan] * 3)
        return out

    def subset(self, keep) -> "ErrorField":
        """The blocks where the boolean array ``keep`` (n,) is true."""
        keep = np.asarray(keep, dtype=bool)
        if keep.shape != self.valid.shape:
            raise InputError(f"keep must have one entry per block ({len(self.valid)}), got {keep.shape}")
        return ErrorField(self.centres[keep], self.vectors[keep], self.ncc2[keep], self.valid[keep],
                          dict(self.reasons), self.block_mm, self.levels, self.global_translation)

    def in_mask(self, mask) -> "ErrorField":
        """Blocks whose centre lies in the non-zero voxels of ``mask`` (an itk image)."""
        return self.subset(sample_image(mask, self.centres, order=0) != 0)

    def in_label(self, label_image, label: int) -> "ErrorField":
        """Blocks whose centre lies in voxels of ``label``."""
        return self.subset(np.rint(sample_image(label_image, self.centres, order=0)) == int(label))

    def near_surface(self, points_mm, within_mm: float) -> "ErrorField":
        """Blocks within ``within_mm`` of a surface given by points (n, 3) mm (e.g. mesh surface nodes)."""
        d, _ = cKDTree(np.asarray(points_mm, dtype=float)).query(self.centres)
        return self.subset(d <= within_mm)

    def normal_tangential(self, points_mm, normals) -> tuple[np.ndarray, np.ndarray]:
        """Error components normal and tangential to a surface, per valid block.

        Each block takes the normal of its nearest surface point. Returns
        ``(normal, tangential)``: signed normal component (mm, along the
        given normals) and tangential magnitude (mm).
        """
        pts = np.asarray(points_mm, dtype=float)
        nrm = np.asarray(normals, dtype=float)
        if nrm.shape != pts.shape:
            raise InputError(f"normals must match points, got {nrm.shape} and {pts.shape}")
        nrm = nrm / np.linalg.norm(nrm, axis=1, keepdims=True)
        _, idx = cKDTree(pts).query(self.centres[self.valid])
        v = self.vectors[self.valid]
        vn = (v * nrm[idx]).sum(axis=1)
        vt = np.linalg.norm(v - vn[:, None] * nrm[idx], axis=1)
        return vn, vt

    def to_csv(self, path) -> None:
        """All blocks: centre, vector, |v| (mm), NCC^2, valid."""
        mag = np.linalg.norm(self.vectors, axis=1)
        data = np.column_stack([self.centres, self.vectors, mag, self.ncc2, self.valid.astype(int)])
        np.savetxt(path, data, delimiter=",", comments="",
                   header="x_mm,y_mm,z_mm,dx_mm,dy_mm,dz_mm,magnitude_mm,ncc2,valid", fmt="%.6g")

    def to_vtk(self, path) -> None:
        """Valid blocks as VTK points with the vectors (for ParaView's Glyph filter)."""
        c = self.centres[self.valid]
        v = self.vectors[self.valid]
        cells = [("vertex", np.arange(len(c))[:, None])]
        meshio.write(str(path), meshio.Mesh(c, cells, point_data={"error_mm": v,
                                                                   "magnitude_mm": np.linalg.norm(v, axis=1),
                                                                   "ncc2": self.ncc2[self.valid]}))

    def plot(self, background=None, path=None, *, slab_mm: float | None = None, title: str = ""):
        """Error vectors over three orthogonal slices, coloured by magnitude (thesis figs 4.10-4.11).

        Parameters
        ----------
        background : itk.Image, optional
            Image shown under the vectors (axial, coronal, sagittal mid slices).
        path : str or Path, optional
            Write a PNG there.
        slab_mm : float
            Vectors within this distance of each slice are drawn (default one block).
        """
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        c = self.centres[self.valid]
        v = self.vectors[self.valid]
        mag = np.linalg.norm(v, axis=1)
        slab = float(slab_mm) if slab_mm is not None else float(self.block_mm.max())
        centre = np.median(c, axis=0) if len(c) else np.zeros(3)
        fig, axes = plt.subplots(1, 3, figsize=(15, 5), constrained_layout=True)
        vmax = max(float(np.percentile(mag, 98)) if len(mag) else 1.0, 1e-6)
        quiv = None
        for ax, (normal, (a, b), name) in zip(axes, ((2, (0, 1), "axial (x-y)"), (1, (0, 2), "coronal (x-z)"),
                                                   (0, (1, 2), "sagittal (y-z)"))):
            if background is not None:
                _show_slice(ax, background, normal, centre[normal], (a, b))
            sel = np.abs(c[:, normal] - centre[normal]) <= 0.5 * slab
            if sel.any():
                quiv = ax.quiver(c[sel, a], c[sel, b], v[sel, a], v[sel, b], mag[sel], cmap="jet",
                                 clim=(0, vmax), angles="xy", scale_units="xy", scale=0.25)
            ax.set_title(f"{name}, {'xyz'[normal]} = {centre[normal]:.1f} mm")
            ax.set_xlabel(f"{'xyz'[a]} (mm)")
            ax.set_ylabel(f"{'xyz'[b]} (mm)")
            ax.set_aspect("equal")
        if quiv is not None:
            fig.colorbar(quiv, ax=axes, shrink=0.8, label="error magnitude (mm); arrows x4")
        if title:
            fig.suptitle(title)
        if path is not None:
            fig.savefig(path, dpi=90)
            plt.close(fig)
        return fig


def _show_slice(ax, image, normal, at_mm, axes2):
    grid = image_grid(image)
    arr = as_array(image)
    if not np.allclose(grid.direction, np.eye(3), atol=1e-6):
        return      # oblique images: vectors only (a slice would not be axis-aligned)
    idx = int(round((at_mm - grid.origin[normal]) / grid.spacing[normal]))
    idx = min(max(idx, 0), grid.size[normal] - 1)
    sl = [slice(None)] * 3
    sl[2 - normal] = idx
    img = arr[tuple(sl)]                      # remaining axes in numpy order (reversed xyz)
    a, b = axes2
    lo = grid.origin
    hi = grid.origin + grid.spacing * (np.asarray(grid.size) - 1)
    ax.imshow(img, cmap="gray", origin="lower", extent=(lo[a], hi[a], lo[b], hi[b]), aspect="auto")


def independent_blocks(centres, block_mm) -> np.ndarray:
    """Every second block of the half-overlapping lattice along each axis: no two share a voxel.

    Statistical tests on block errors need independent samples; the blocks
    of :func:`block_matching` overlap by half a block.
    """
    c = np.asarray(centres, dtype=float)
    if len(c) == 0:
        return np.zeros(0, bool)
    step = 0.5 * np.asarray(block_mm, dtype=float)
    idx = np.rint((c - c.min(axis=0)) / step).astype(int)
    return np.all(idx % 2 == 0, axis=1)


def sample_image(image, points_mm, order: int = 0) -> np.ndarray:
    """Values of an ITK image at physical points (k, 3) in mm: spline ``order`` (0 nearest), 0 outside."""
    grid = image_grid(image)
    arr = as_array(image)
    idx = grid.physical_to_index(points_mm)[:, ::-1].T     # (k, j, i) rows
    return ndimage.map_coordinates(arr, idx, order=order, mode="constant", cval=0.0)


# ----------------------------------------------------------------------------
# numerical core (numpy arrays, [z, y, x] order, voxel units)

def _taper(shape, fraction=0.1):
    """Separable Tukey (cosine) window."""
    w = np.ones(shape)
    for ax, n in enumerate(shape):
        m = max(1, int(round(fraction * n)))
        prof = np.ones(n)
        ramp = 0.5 * (1 - np.cos(np.pi * (np.arange(m) + 0.5) / m))
        prof[:m] = ramp
        prof[n - m:] = ramp[::-1]
        shp = [1, 1, 1]
        shp[ax] = n
        w = w * prof.reshape(shp)
    return w


def _parabolic(cm, c0, cp):
    den = cm - 2.0 * c0 + cp
    off = np.where(den < 0, 0.5 * (cm - cp) / np.where(den < 0, den, -1.0), 0.0)
    return np.clip(off, -0.5, 0.5)


def global_translation(fixed: np.ndarray, moving: np.ndarray, *, fixed_mask=None, moving_mask=None,
                       sigma_voxels=2.0, max_shift_voxels=None) -> np.ndarray:
    """Global translation (voxels, numpy axis order) with fixed(x) ~ moving(x + t).

    FFT cross-correlation of blurred, masked, cosine-tapered, zero-mean
    images, normalised by their energies (NCC^2 is its square); sub-voxel
    by a parabola per axis.
    """
    def prep(a, m):
        b = ndimage.gaussian_filter(a, sigma_voxels)
        if m is not None:
            mean = b[m].mean() if m.any() else 0.0
            b = np.where(m, b, mean)
        b = (b - b.mean()) * _taper(a.shape)
        return b

    f = prep(fixed, fixed_mask)
    g = prep(moving, moving_mask)
    shape = [s * 2 for s in f.shape]
    ax = (0, 1, 2)
    cc = np.fft.irfftn(np.conj(np.fft.rfftn(f, shape, axes=ax)) * np.fft.rfftn(g, shape, axes=ax), shape, axes=ax)
    den = np.sqrt((f * f).sum() * (g * g).sum())
    if den == 0:
        raise InputError("global translation: an image is constant (no texture to correlate)")
    cc /= den
    if max_shift_voxels is not None:
        lim = np.asarray(max_shift_voxels, dtype=float)
        for ax in range(3):
            n = shape[ax]
            s = np.fft.fftfreq(n, 1.0 / n)
            bad = np.abs(s) > lim[ax]
            shp = [1, 1, 1]
            shp[ax] = n
            cc = np.where(bad.reshape(shp), -np.inf, cc)
    peak = np.array(np.unravel_index(np.argmax(cc), cc.shape))
    t = np.empty(3)
    for ax in range(3):
        n = shape[ax]
        i = peak.copy()
        im, ip = i.copy(), i.copy()
        im[ax] = (i[ax] - 1) % n
        ip[ax] = (i[ax] + 1) % n
        vals = [cc[tuple(im)], cc[tuple(i)], cc[tuple(ip)]]
        off = _parabolic(*vals) if np.all(np.isfinite(vals)) else 0.0
        s = peak[ax] if peak[ax] <= n // 2 else peak[ax] - n
        t[ax] = s + float(off)
    return t


def _box_sums(w, n):
    """Sums of every n-box (nz, ny, nx) in each window of the batch w (b, P, P, P)."""
    c = np.cumsum(np.cumsum(np.cumsum(w, axis=1), axis=2), axis=3)
    c = np.pad(c, ((0, 0), (1, 0), (1, 0), (1, 0)))
    nz, ny, nx = n
    return (c[:, nz:, ny:, nx:] - c[:, :-nz, ny:, nx:] - c[:, nz:, :-ny, nx:] - c[:, nz:, ny:, :-nx]
            + c[:, :-nz, :-ny, nx:] + c[:, :-nz, ny:, :-nx] + c[:, nz:, :-ny, :-nx] - c[:, :-nz, :-ny, :-nx])


def _ncc_surfaces(templates, windows, n):
    """NCC of each template at every shift inside its window: (b, 2r+1, ...)."""
    t = templates - templates.mean(axis=(1, 2, 3), keepdims=True)
    tt = (t * t).sum(axis=(1, 2, 3))
    P = windows.shape[1:]
    num = np.fft.irfftn(np.conj(np.fft.rfftn(t, P, axes=(1, 2, 3))) * np.fft.rfftn(windows, P, axes=(1, 2, 3)),
                        P, axes=(1, 2, 3))
    S = tuple(P[a] - n[a] + 1 for a in range(3))
    num = num[:, :S[0], :S[1], :S[2]]
    s1 = _box_sums(windows, n)
    s2 = _box_sums(windows * windows, n)
    var = s2 - s1 * s1 / float(np.prod(n))
    den = np.sqrt(np.maximum(var, 0.0) * tt[:, None, None, None])
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.where(den > 1e-12 * np.maximum(tt[:, None, None, None], 1e-300), num / den, -1.0)
    return out


def match_blocks(fixed, moving, starts, n, radius, init, *, fixed_mask=None, moving_mask=None,
                 min_foreground=0.5, texture_floor=0.0, min_ncc=0.2, chunk_voxels=20_000_000,
                 subvoxel: str = "gauss-newton", min_eigen_ratio: float = 0.01):
    """Translations of blocks (numpy order, voxels) by NCC peaks with sub-voxel refinement.

    Parameters
    ----------
    fixed, moving : ndarray (nz, ny, nx)
    starts : ndarray (b, 3) of int
        Lowest corner of each fixed block.
    n : tuple of 3 int
        Block size (voxels per axis).
    radius : tuple of 3 int
        Search radius (voxels per axis) around the initial translation.
    init : ndarray (b, 3)
        Initial translations (voxels).
    subvoxel : {"gauss-newton", "parabola"}
        Sub-voxel refinement: Levenberg-Marquardt (damped Gauss-Newton) on
        the block (default, unbiased) or a 3-point parabola per axis through
        the NCC peak (biased towards integers, "peak locking").

    Returns
    -------
    d : ndarray (b, 3)
        Translations (voxels), NaN where dropped.
    ncc : ndarray (b,)
        Peak NCC (0 where dropped).
    reason : ndarray of int (b,)
        0 valid, 1 no shift keeps the block inside the image, 2 too little foreground,
        3 too little texture, 4 peak on the edge of the search window,
        5 NCC below ``min_ncc``, 6 unstable sub-voxel refinement.
    """
    starts = np.asarray(starts, dtype=np.int64)
    n = tuple(int(v) for v in n)
    r = tuple(int(v) for v in radius)
    b = len(starts)
    d = np.full((b, 3), np.nan)
    score = np.zeros(b)
    reason = np.zeros(b, dtype=np.int64)
    off = np.rint(np.asarray(init, dtype=float)).astype(np.int64)
    wstart = starts + off - np.asarray(r)
    P = np.asarray(n) + 2 * np.asarray(r)
    fixed = np.ascontiguousarray(fixed, dtype=np.float64)
    moving = np.ascontiguousarray(moving, dtype=np.float64)
    shape = np.asarray(fixed.shape)
    n_arr = np.asarray(n, dtype=np.int64)
    S_arr = (2 * np.asarray(r) + 1).astype(np.int64)
    # Direct correlation costs N * S multiply-adds per block, the FFT about
    # P log P with a larger constant (measured: direct wins below ~16x).
    direct = float(np.prod(n)) * float(np.prod(S_arr)) <= 16.0 * float(np.prod(P)) * np.log2(float(np.prod(P)))
    # Shifts whose moving block leaves the image are excluded rather than the
    # whole block: search windows are read from a zero-padded moving image
    # and the surface is masked to the shifts that stay inside (lo..hi).
    nn = np.asarray(n)
    shift_lo = np.maximum(-wstart, 0)
    shift_hi = np.minimum(2 * np.asarray(r), shape - nn - wstart)
    inside = np.all(shift_lo <= shift_hi, axis=1) & \
        np.all(starts >= 0, axis=1) & np.all(starts + nn <= shape, axis=1)
    reason[~inside] = 1
    pad_lo = np.maximum(-wstart[inside].min(axis=0), 0) if inside.any() else np.zeros(3, int)
    pad_hi = np.maximum((wstart[inside] + P).max(axis=0) - shape, 0) if inside.any() else np.zeros(3, int)
    pad = tuple((int(a), int(b)) for a, b in zip(pad_lo, pad_hi))
    moving_p = np.pad(moving, pad) if any(pad_lo) or any(pad_hi) else moving
    wpad = wstart + pad_lo
    fview = np.lib.stride_tricks.sliding_window_view(fixed, n)
    mview = np.lib.stride_tricks.sliding_window_view(moving_p, tuple(P))
    fmview = np.lib.stride_tricks.sliding_window_view(fixed_mask, n) if fixed_mask is not None else None
    mmview = np.lib.stride_tricks.sliding_window_view(np.pad(moving_mask, pad), tuple(P)) \
        if moving_mask is not None else None
    todo = np.flatnonzero(inside)
    coeffs = None
    per_chunk = max(1, int(chunk_voxels // int(np.prod(P))))
    for c0 in range(0, len(todo), per_chunk):
        idx = todo[c0:c0 + per_chunk]
        s = starts[idx]
        w = wpad[idx]
        if fmview is not None:
            frac = fmview[s[:, 0], s[:, 1], s[:, 2]].mean(axis=(1, 2, 3))
            low = frac < min_foreground
            if mmview is not None:
                low |= mmview[w[:, 0], w[:, 1], w[:, 2]].mean(axis=(1, 2, 3)) < min_foreground
            reason[idx[low]] = 2
            keep = ~low
            idx, s, w = idx[keep], s[keep], w[keep]
        if len(idx) == 0:
            continue
        T = fview[s[:, 0], s[:, 1], s[:, 2]].astype(np.float64)
        sd = T.std(axis=(1, 2, 3))
        flat = sd <= texture_floor
        reason[idx[flat]] = 3
        idx, s, w, T = idx[~flat], s[~flat], w[~flat], T[~flat]
        if len(idx) == 0:
            continue
        if direct:
            surf = _bmkernels.ncc_surfaces_direct(fixed, moving_p, s, w, n_arr, S_arr)
        else:
            W = mview[w[:, 0], w[:, 1], w[:, 2]].astype(np.float64)
            surf = _ncc_surfaces(T, W, n)
        lo_i, hi_i = shift_lo[idx], shift_hi[idx]
        if np.any(lo_i > 0) or np.any(hi_i < 2 * np.asarray(r)):
            for ax in range(3):
                a = np.arange(surf.shape[1 + ax])
                bad = (a[None, :] < lo_i[:, ax:ax + 1]) | (a[None, :] > hi_i[:, ax:ax + 1])
                shp = [len(idx), 1, 1, 1]
                shp[1 + ax] = len(a)
                surf = np.where(bad.reshape(shp), -np.inf, surf)
        flatidx = surf.reshape(len(idx), -1).argmax(axis=1)
        pk = np.stack(np.unravel_index(flatidx, surf.shape[1:]), axis=1)
        best = surf.reshape(len(idx), -1)[np.arange(len(idx)), flatidx]
        # A peak on the edge of the searchable shifts is not a confirmed maximum.
        edge = np.any((pk <= lo_i) | (pk >= hi_i), axis=1)
        sub = np.zeros((len(idx), 3))
        rows = np.arange(len(idx))
        for ax in range(3):
            lo = pk.copy()
            hi = pk.copy()
            lo[:, ax] = np.maximum(pk[:, ax] - 1, 0)
            hi[:, ax] = np.minimum(pk[:, ax] + 1, surf.shape[1 + ax] - 1)
            cm = surf[rows, lo[:, 0], lo[:, 1], lo[:, 2]]
            cp = surf[rows, hi[:, 0], hi[:, 1], hi[:, 2]]
            with np.errstate(invalid="ignore"):          # -inf neighbours of excluded shifts
                sub[:, ax] = np.where(edge, 0.0, _parabolic(cm, best, cp))
        if subvoxel == "gauss-newton" and (~edge).any():
            ne = ~edge
            base = w[ne] - pad_lo + pk[ne]
            if coeffs is None:
                coeffs = np.pad(ndimage.spline_filter(moving, order=3, mode="nearest"), 2, mode="edge")
            sub[ne], well, refined = _bmkernels.refine_lm(fixed, s[ne], coeffs, base.astype(np.float64), sub[ne],
                                                          n_arr, 20, 1e-3, float(min_eigen_ratio))
            # A refinement that does not converge, leaves the integer peak's
            # voxel or has a near-singular normal matrix means the block
            # cannot fix its own translation.
            unstable = np.zeros(len(idx), dtype=bool)
            unstable[ne] = ~well | np.any(np.abs(sub[ne]) > 0.75, axis=1)
            best = best.copy()
            best[ne] = np.maximum(best[ne], refined)      # the NCC at the sub-voxel peak
        else:
            unstable = np.zeros(len(idx), dtype=bool)
        disp = off[idx] - np.asarray(r) + pk + sub
        reason[idx[unstable & ~edge]] = 6
        edge = edge | unstable
        ok = ~edge & (best >= min_ncc)
        reason[idx[edge & ~unstable]] = 4
        reason[idx[~edge & (best < min_ncc)]] = 5
        d[idx[ok]] = disp[ok]
        score[idx[ok]] = best[ok]
    return d, score, reason


REASONS = {1: "outside_image", 2: "foreground", 3: "texture", 4: "search_edge", 5: "low_ncc", 6: "unstable"}


def _check_pair(fixed, moving, fixed_mask, moving_mask):
    gf, gm = image_grid(fixed), image_grid(moving)
    if not gf.same_as(gm):
        raise InputError("fixed and moving images must lie on the same grid (size, spacing, origin, "
                         "direction); resample the moving image onto the fixed grid first (for an FE "
                         "prediction: itkbiomech.warp.warp_image with the FE transform)")
    F, M = as_array(fixed, "fixed"), as_array(moving, "moving")
    for name, a in (("fixed", F), ("moving", M)):
        if not np.all(np.isfinite(a)):
            raise InputError(f"{name} image contains non-finite values")
    masks = []
    for name, m in (("fixed_mask", fixed_mask), ("moving_mask", moving_mask)):
        if m is None:
            masks.append(None)
            continue
        if not image_grid(m).same_as(gf):
            raise InputError(f"{name} must lie on the images' grid")
        mm = as_array(m, name) != 0
        if not mm.any():
            raise InputError(f"{name} is empty (no non-zero voxel)")
        masks.append(mm)
    return gf, F, M, masks[0], masks[1]


def block_matching(fixed, moving, *, fixed_mask=None, moving_mask=None,
                   settings: BlockMatchingSettings = BlockMatchingSettings(), **overrides) -> ErrorField:
    """Hierarchical block matching of two images on the same grid.

    Parameters
    ----------
    fixed, moving : itk.Image or SimpleITK.Image
        Scalar 3-D images on the same grid.
    fixed_mask, moving_mask : image, optional
        Non-zero where blocks may be placed / matched.
    settings : BlockMatchingSettings
    **overrides
        Fields of :class:`BlockMatchingSettings` (e.g. ``final_block_mm=4``).

    Returns
    -------
    ErrorField
    """
    if overrides:
        try:
            settings = dataclasses.replace(settings, **overrides)
        except TypeError as exc:
            raise InputError(f"unknown block-matching setting: {exc}") from None
    s = settings
    grid, F, M, fm, mm = _check_pair(fixed, moving, fixed_mask, moving_mask)
    sp = grid.spacing[::-1]                               # numpy axis order
    shape = np.asarray(F.shape)
    extent_mm = sp * (shape - 1)
    if not np.isfinite(s.final_block_mm) or s.final_block_mm <= 0:
        raise InputError(f"final_block_mm must be a positive length, got {s.final_block_mm!r}")
    # At least 4 voxels per axis: thinner blocks cannot fix a sub-voxel shift.
    n_final = np.maximum(np.rint(s.final_block_mm / sp).astype(int), 4)
    if np.any(n_final > shape):
        raise InputError(f"final blocks of {s.final_block_mm} mm ({n_final[::-1].tolist()} voxels) are larger "
                         f"than the image ({shape[::-1].tolist()} voxels)")
    if s.levels is None:
        levels = 1
        while levels < 4 and np.all(n_final * 2 ** levels * sp <= 0.5 * extent_mm):
            levels += 1
    else:
        levels = int(s.levels)
        if levels < 1:
            raise InputError(f"levels must be >= 1, got {s.levels!r}")
    fstd = F[fm].std() if fm is not None else F.std()
    if fstd == 0:
        raise InputError("fixed image is constant inside its mask: NCC is undefined")
    if np.ptp(M[mm] if mm is not None else M) == 0:
        raise InputError("moving image is constant inside its mask: NCC is undefined")

    def pyramid(L):
        """Level L of the image pyramid: low-pass filtered, then every 2^L-th voxel."""
        f = 2 ** L
        if L == 0:
            return F, M, fm, mm
        # The blur is the level's low-pass filter and the anti-aliasing
        # filter of the subsampling (sigma at least half the factor).
        sigma = np.maximum(s.blur_fraction * n_final * f, 0.5 * f)
        sub = (slice(None, None, f),) * 3
        return (ndimage.gaussian_filter(F, sigma)[sub], ndimage.gaussian_filter(M, sigma)[sub],
                None if fm is None else fm[sub], None if mm is None else mm[sub])

    # Every level matches blocks of n_final voxels on its pyramid level, so
    # a level costs about 1/8 of the next finer one: blocks of 5 * 2^L mm
    # without the cost of correlating (5 * 2^L)^3-voxel blocks.
    cache = {levels - 1: pyramid(levels - 1)}
    fc = 2 ** (levels - 1)
    t0 = np.zeros(3)
    if s.global_translation:
        Fc, Mc, fmc, mmc = cache[levels - 1]
        max_shift = (0.25 * extent_mm if s.max_global_shift_mm is None else np.full(3, s.max_global_shift_mm)) / sp
        # A 2 mm blur (at least a voxel) on the full grid; the coarsest
        # pyramid level is already blurred by half its factor.
        sigma = np.maximum(2.0 / sp, 1.0) if fc == 1 else 2.0 / (sp * fc)
        t0 = fc * global_translation(Fc, Mc, fixed_mask=fmc, moving_mask=mmc, sigma_voxels=sigma,
                                     max_shift_voxels=max_shift / fc)
        log.info("block matching: global translation %s mm", np.round(_to_physical(grid, t0), 3).tolist())

    prev = None
    level_stats = []
    for L in range(levels - 1, -1, -1):
        f = 2 ** L
        Fl, Ml, fml, mml = cache.pop(L) if L in cache else pyramid(L)
        shape_l = np.asarray(Fl.shape)
        n = np.minimum(n_final, shape_l)
        step = np.maximum(n // 2, 1)
        coarsest = L == levels - 1
        radius = np.maximum(np.rint((0.5 if coarsest else s.search_fraction) * n).astype(int),
                            s.min_search_voxels)
        axes = [np.arange(0, shape_l[a] - n[a] + 1, step[a]) for a in range(3)]
        gz, gy, gx = np.meshgrid(*axes, indexing="ij")
        starts = np.stack([gz.ravel(), gy.ravel(), gx.ravel()], axis=1)
        centres = (starts + 0.5 * (n - 1)) * f                 # full-resolution voxels
        init = np.tile(t0, (len(starts), 1)) if prev is None else _interpolate_level(prev, centres, t0)
        d, score, reason = match_blocks(Fl, Ml, starts, n, radius, init / f, fixed_mask=fml, moving_mask=mml,
                                        min_foreground=s.min_foreground, texture_floor=s.min_texture * fstd,
                                        min_ncc=s.min_ncc, chunk_voxels=s.chunk_voxels,
                                        min_eigen_ratio=s.min_eigen_ratio)
        d = d * f
        valid = reason == 0
        counts = {REASONS[k]: int((reason == k).sum()) for k in REASONS}
        mags = np.linalg.norm(_to_physical_vectors(grid, d[valid]), axis=1) if valid.any() else np.array([])
        level_stats.append({"level": int(L), "block_mm": (n * f * sp)[::-1].tolist(),
                            "block_voxels": (n * f)[::-1].tolist(), "downsampling": f,
                            "search_voxels": (radius * f)[::-1].tolist(), "blocks": int(len(starts)),
                            "valid": int(valid.sum()), "dropped": counts,
                            "mean_magnitude_mm": float(mags.mean()) if len(mags) else float("nan")})
        log.info("block matching level %d: %s mm blocks, %d of %d valid, dropped %s", L,
                 np.round((n * f * sp)[::-1], 2).tolist(), valid.sum(), len(starts), counts)
        # Coarse block centres in full-resolution voxels: a*f + 0.5*((n-1)*f).
        prev = ([ax * f for ax in axes], (n - 1) * f + 1, d, valid)

    axes, n, d, valid = prev
    centres_idx = starts + 0.5 * (n - 1)
    centres_mm = grid.index_to_physical_points(centres_idx[:, ::-1])
    vectors = np.zeros((len(d), 3))
    vectors[valid] = _to_physical_vectors(grid, d[valid])
    ncc2 = np.where(valid, score ** 2, 0.0)
    return ErrorField(centres_mm, vectors, ncc2, valid, level_stats[-1]["dropped"],
                      (n * sp)[::-1].astype(float), level_stats, _to_physical(grid, t0))


def _to_physical_vectors(grid, d_numpy_order):
    """Voxel displacements [dz, dy, dx] -> physical mm vectors."""
    d = np.asarray(d_numpy_order, dtype=float)[:, ::-1]
    return d @ grid.index_to_physical.T


def _to_physical(grid, t):
    return _to_physical_vectors(grid, np.asarray(t)[None, :])[0]


def _interpolate_level(prev, centres, t0):
    """Coarse-level translations at finer block centres (trilinear; gaps by nearest valid)."""
    axes, n, d, valid = prev
    dims = tuple(len(a) for a in axes)
    if not valid.any():
        return np.tile(t0, (len(centres), 1))
    vol = d.reshape(dims + (3,))
    ok = valid.reshape(dims)
    if not ok.all():
        nearest = ndimage.distance_transform_edt(~ok, return_distances=False, return_indices=True)
        vol = vol[nearest[0], nearest[1], nearest[2]]
    coarse_centres = [a + 0.5 * (n[i] - 1) for i, a in enumerate(axes)]
    coords = []
    for i in range(3):
        c = coarse_centres[i]
        if len(c) == 1:
            coords.append(np.zeros(len(centres)))
        else:
            coords.append(np.interp(centres[:, i], c, np.arange(len(c))))
    coords = np.array(coords)
    return np.stack([ndimage.map_coordinates(vol[..., k], coords, order=1, mode="nearest") for k in range(3)],
                    axis=1)


def itk_safe_points(image, points_mm, block_radius, search_radius) -> np.ndarray:
    """Which points ``itk.BlockMatchingImageFilter`` can match without reading past the border.

    The filter walks neighbourhoods of ``block_radius + search_radius``
    voxels around each point without a bounds check on the search window
    and crashes (segfault) near the border, so such points must be masked.

    Parameters
    ----------
    image : itk.Image
        The grid of the images.
    points_mm : array_like (n, 3)
        Physical points (mm).
    block_radius, search_radius : int or sequence of 3 int
        Radii in voxels (x, y, z).

    Returns
    -------
    ndarray of bool (n,)
    """
    grid = image_grid(image)
    idx = np.rint(grid.physical_to_index(np.asarray(points_mm, dtype=float))).astype(np.int64)
    margin = np.broadcast_to(np.asarray(block_radius), 3) + np.broadcast_to(np.asarray(search_radius), 3)
    size = np.asarray(grid.size)
    return np.all((idx >= margin + 1) & (idx <= size - 2 - margin), axis=1)


def itk_block_matching(fixed, moving, points_mm, *, block_radius=2, search_radius=3):
    """ITK's ``BlockMatchingImageFilter`` in this module's convention (the reference implementation).

    ITK takes a block around each point in its *moving* image and searches
    for it in its *fixed* image, scoring integer shifts by NCC^2; so it is
    called with the roles swapped, and the result means, as for
    :func:`block_matching`, ``fixed(x) ~ moving(x + d)``. Integer voxels
    only; exhaustive search over ``(2 search_radius + 1)^3`` shifts.

    Parameters
    ----------
    fixed, moving : itk.Image
        Scalar 3-D images on the same grid (cast to float32).
    points_mm : array_like (n, 3)
        Block centres (mm); every point must pass :func:`itk_safe_points`.
    block_radius, search_radius : int or sequence of 3 int
        Radii in voxels (x, y, z): blocks of ``2 block_radius + 1`` voxels.

    Returns
    -------
    displacement : ndarray (n, 3)
        mm, physical axes.
    ncc2 : ndarray (n,)
        ITK's similarity (squared NCC) at the chosen shift.
    points_mm : ndarray (n, 3)
        The points snapped to the nearest voxel centres, where ITK's blocks
        are centred and from where ``displacement`` is measured.
    """
    import itk

    grid, F, M, _, _ = _check_pair(fixed, moving, None, None)
    pts = np.asarray(points_mm, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0 or not np.all(np.isfinite(pts)):
        raise InputError(f"points_mm must be a non-empty finite (n, 3) array, got shape {pts.shape}")
    safe = itk_safe_points(fixed, pts, block_radius, search_radius)
    if not safe.all():
        raise InputError(f"{int((~safe).sum())} of {len(pts)} points lie within block + search radius of the "
                         "image border, where itk.BlockMatchingImageFilter crashes; drop them "
                         "(itk_safe_points)")
    f32 = [image_from_array(a.astype(np.float32), grid) for a in (F, M)]
    IT = type(f32[0])
    # ITK centres each block on the voxel nearest the point but returns the
    # displacement from the point itself: snap the points to voxel centres
    # so that the two agree.
    snapped = grid.index_to_physical_points(np.rint(grid.physical_to_index(pts)))
    ps = itk.PointSet[itk.Matrix[itk.D, 3, 3], 3].New()
    for i, p in enumerate(snapped):
        ps.SetPoint(i, [float(v) for v in p])
    f = itk.BlockMatchingImageFilter[IT].New()
    f.SetFixedImage(f32[1])          # swapped: ITK searches its fixed image for its moving blocks
    f.SetMovingImage(f32[0])
    f.SetFeaturePoints(ps)
    f.SetBlockRadius([int(v) for v in np.broadcast_to(np.asarray(block_radius), 3)])
    f.SetSearchRadius([int(v) for v in np.broadcast_to(np.asarray(search_radius), 3)])
    f.Update()
    disp = f.GetDisplacements().GetPointData()
    sim = f.GetSimilarities().GetPointData()
    d = np.array([[disp.GetElement(i)[k] for k in range(3)] for i in range(len(pts))])
    c = np.array([float(sim.GetElement(i)) for i in range(len(pts))])
    return d, c, snapped


class BlockMatchingMetric:
    """Block matching with ITK's metric vocabulary.

    >>> metric = BlockMatchingMetric(fixed_image=measured, moving_image=predicted)
    >>> metric.set_fixed_mask(body)
    >>> metric.get_value()          # mean error magnitude (mm) over valid blocks
    >>> field = metric.get_error_field()
    """

    def __init__(self, fixed_image=None, moving_image=None, *, fixed_mask=None, moving_mask=None, **settings):
        self.fixed_image = fixed_image
        self.moving_image = moving_image
        self.fixed_mask = fixed_mask
        self.moving_mask = moving_mask
        self.settings = BlockMatchingSettings(**settings)
        self._field = None

    def set_fixed_image(self, image):
        self.fixed_image, self._field = image, None

    def set_moving_image(self, image):
        self.moving_image, self._field = image, None

    def set_fixed_mask(self, mask):
        self.fixed_mask, self._field = mask, None

    def set_moving_mask(self, mask):
        self.moving_mask, self._field = mask, None

    def get_error_field(self) -> ErrorField:
        if self.fixed_image is None or self.moving_image is None:
            raise InputError("set the fixed and the moving image first")
        if self._field is None:
            self._field = block_matching(self.fixed_image, self.moving_image, fixed_mask=self.fixed_mask,
                                         moving_mask=self.moving_mask, settings=self.settings)
        return self._field

    def get_value(self) -> float:
        """Mean error magnitude (mm) over the valid final blocks."""
        f = self.get_error_field()
        if len(f) == 0:
            raise InputError(f"no valid block (dropped: {f.reasons}); check masks and texture")
        return float(f.magnitudes.mean())
