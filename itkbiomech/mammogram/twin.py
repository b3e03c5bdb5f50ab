"""A synthetic twin of a measured mammogram case, with a hidden X-ray effect and an independent truth.

The twin is a compressed breast (a half-elliptic slab of linear tetrahedra
with a smooth random glandular fraction) and its "measured" CC mammogram.
The truth image does not come from the chain's projector: the placed mesh
is rasterised onto a voxel grid of attenuation (FE point location,
:func:`itkbiomech.mesh.locate.rasterize_nodal_field`) and ray cast with the
voxel line-integral kernel (the sampler that matches ITK's ray caster),
scatter is added by an FFT convolution, and pixel noise and a grey scale
are applied. A hidden effect changes X-ray parameters of the truth
(``scatter``: the scatter-to-primary ratio; ``attenuation``: the glandular /
adipose ratio; ``presentation``: the processing; ``truth=`` sets any other
parameter of :data:`~itkbiomech.mammogram.chain.BASELINE`); the diagnosis,
which starts from the thesis' values, should find it.
"""

from __future__ import annotations

import numpy as np
from scipy import signal

from ..drr.raycast import line_integrals
from ..drr.xray import for_presentation
from ..errors import InputError
from ..mesh import Mesh, box_mesh
from ..mesh.generators import tetrahedralize
from ..mesh.locate import rasterize_nodal_field
from .chain import BASELINE, ChainModel, _params
from .data import MammogramCase

__all__ = ["TWIN_EFFECTS", "synthetic_mammogram_case", "voxel_projection", "VoxelGrid"]

#: Hidden effects of the twin: the truth's parameters that differ from the baseline.
TWIN_EFFECTS = {
    None: {},
    "scatter": {"spr": 0.4, "scatter_sigma_mm": 20.0},
    "attenuation": {"ratio": 1.8},
    "presentation": {"equalise": 0.0, "unsharp": 0.0},
}


#: The twin's grey scale: measured = offset + gain x presentation value (no pixel clips at the thesis'
#: processing, whose unsharp mask overshoots at the skin line).
GREY_OFFSET, GREY_GAIN = 4000.0, 400.0


class VoxelGrid:
    """A minimal axis-aligned voxel grid (what the voxel ray caster needs): origin, spacing, (nz, ny, nx)."""

    def __init__(self, origin, spacing, shape_zyx):
        self.origin = np.asarray(origin, dtype=float)
        self.spacing = np.asarray(spacing, dtype=float)
        self.shape = tuple(int(v) for v in shape_zyx)

    def physical_to_index(self, x):
        return (np.asarray(x, dtype=float) - self.origin) / self.spacing


def voxel_projection(chain: ChainModel, params: dict, values, *, voxel_mm: float = 0.5) -> list:
    """Line integrals of nodal fields through the placed mesh by another path than the chain's projector.

    The mesh is rasterised onto voxels (FE point location, the fields
    interpolated linearly) and ray cast with the voxel line-integral kernel
    (one sample per voxel plane, as ITK's ray caster). The voxel faces are
    put on the plates (the lowest and highest heights), where the
    interpolated field would otherwise reach half a voxel beyond the tissue.

    Parameters
    ----------
    values : array (n_nodes, k)
        Nodal fields (per mm of path: an attenuation in 1/mm, 1 for the path length).

    Returns
    -------
    list of k arrays (rows, cols)
    """
    X = chain.placed_nodes(params)
    lo = X.min(0) - 1.5 * voxel_mm
    n = np.ceil((X.max(0) - lo) / voxel_mm).astype(int) + 2
    n[2] = int(round((X[:, 2].max() - X[:, 2].min()) / voxel_mm)) + 3
    mesh = Mesh(chain.case.nodes_mm, chain.case.tets, "tetra")
    v = np.asarray(values, dtype=float).reshape(len(X), -1)
    field, _ = rasterize_nodal_field(mesh, (X - lo) / voxel_mm, v, tuple(n[::-1]))
    geom = chain.geometry(params)
    grid = VoxelGrid(lo, (voxel_mm,) * 3, n[::-1])
    P = geom.pixel_centres().reshape(-1, 3)
    return [line_integrals(np.ascontiguousarray(field[..., k]), grid, geom.source, P).reshape(chain.case.shape)
            for k in range(v.shape[1])]


def _slab_mesh(semi_lateral_mm, depth_mm, thickness_mm, n=(24, 13, 5), chest_slab=0.15) -> Mesh:
    """A half-elliptic slab: chest wall at y = 0, nipple at y = depth, plates at z = 0 and thickness (mm).

    Like DigiBreast's mesh it goes on beyond the chest wall (``chest_slab`` x depth), out of the image.
    """
    m = box_mesh(n, (2.0, 1.0 + chest_slab, 1.0), origin=(-1.0, -chest_slab, 0.0))
    s, t, w = m.nodes.T
    # the square-to-disc map on the half square [-1, 1] x [0, 1]: no degenerate element
    x = s * np.sqrt(1.0 - 0.5 * t ** 2)
    y = t * np.sqrt(1.0 - 0.5 * s ** 2)
    nodes = np.stack([semi_lateral_mm * x, depth_mm * y, thickness_mm * w], axis=1)
    return tetrahedralize(m.with_nodes(nodes))


def _glandular_field(nodes, rng, n_blobs=14) -> np.ndarray:
    lo, hi = nodes.min(0), nodes.max(0)
    c = lo + rng.random((n_blobs, 3)) * (hi - lo)
    r = 6.0 + 10.0 * rng.random(n_blobs)
    a = 0.3 + 0.5 * rng.random(n_blobs)
    d2 = ((nodes[:, None, :] - c[None]) ** 2).sum(-1)
    return np.clip(0.12 + (a * np.exp(-0.5 * d2 / r ** 2)).sum(1), 0.0, 1.0)


def synthetic_mammogram_case(effect: str | None = None, *, seed: int = 0, noise_sd: float = 2.0,
                             voxel_mm: float = 0.5, pixel_mm: float = 1.0, truth: dict | None = None) -> tuple:
    """A twin case and its truth: ``(MammogramCase, truth parameters)``.

    Parameters
    ----------
    effect : {None, "scatter", "attenuation", "presentation"}
        The hidden effect (:data:`TWIN_EFFECTS`); None is the null twin.
    seed : int
        Glandular pattern, noise.
    noise_sd : float
        Pixel noise of the grey values (the grey scale is ``GREY_OFFSET + GREY_GAIN y``).
    voxel_mm : float
        Voxel size of the truth's attenuation volume.
    truth : dict, optional
        Further truth parameters (on top of the effect's).
    """
    if effect not in TWIN_EFFECTS:
        raise InputError(f"unknown twin effect {effect!r}; known: {[k for k in TWIN_EFFECTS if k]} or None")
    rng = np.random.default_rng(seed)
    mesh = _slab_mesh(70.0, 80.0, 40.0)
    g = _glandular_field(mesh.nodes, rng)
    shape = (170, 120)                                   # rows (lateral), columns (chest wall at the right)
    # mesh frame -> image: row = 85 + x, column = 119.5 - y (chest wall at the image's right edge)
    R = np.diag([1.0, -1.0, -1.0])                       # proper (det +1): height = 40 - z
    t = np.array([85.0 * pixel_mm, 119.5 * pixel_mm, 40.0])
    keys = np.array([[-40.0, 20.0, 0.0], [40.0, 20.0, 0.0], [0.0, 60.0, 0.0],
                     [-35.0, 10.0, 40.0], [30.0, 40.0, 40.0], [0.0, 75.0, 40.0]])
    keys_image = keys @ R.T + t
    params = _params({**TWIN_EFFECTS[effect], **(truth or {})})
    # A provisional case whose "image" is only the chest-wall edge fixes the geometry the chain will use
    # (the source over the middle of that edge): the truth goes through the same set-up, by another projector.
    stub = np.zeros(shape)
    stub[:, -1] = np.abs(np.arange(shape[0]) * pixel_mm - 85.0) < 65.0
    pre = MammogramCase(stub, (pixel_mm, pixel_mm), mesh.nodes, mesh.elements, g, keys_image, keys)
    chain = ChainModel(pre)
    mu_mm = params["mu_adipose_per_m"] * 1e-3 * (1.0 + (params["ratio"] - 1.0) * g)
    A, L = voxel_projection(chain, params, np.stack([mu_mm, np.ones_like(g)], axis=1), voxel_mm=voxel_mm)
    body = L > 0.5
    Ip = np.where(body, np.exp(-A), 1.0)
    if params["spr"] > 0:
        s = params["scatter_sigma_mm"] / pixel_mm
        r = int(np.ceil(4 * s))
        k1 = np.exp(-0.5 * (np.arange(-r, r + 1) / s) ** 2)
        K = np.outer(k1, k1)
        K /= K.sum()
        num = signal.fftconvolve(np.where(body, Ip, 0.0), K, mode="same")
        den = signal.fftconvolve(body.astype(float), K, mode="same")
        Ip = np.where(body, Ip + params["spr"] * num / np.maximum(den, 1e-12), Ip)
    if params["thickness_eq"] > 0:
        Ip = Ip * np.exp(params["thickness_eq"] * params["mu_adipose_per_m"] * 1e-3 * L)
    if params["response"] != 0:
        Ip = np.exp(-(1.0 - Ip ** params["response"]) / params["response"])
    y = for_presentation(Ip, (pixel_mm, pixel_mm), body=body, unsharp_sigma_mm=params["unsharp_sigma_mm"],
                         unsharp_amount=params["unsharp"], equalise_sigma_mm=params["equalise_sigma_mm"],
                         equalise_strength=params["equalise"])
    measured = np.where(body, GREY_OFFSET + GREY_GAIN * y + noise_sd * rng.standard_normal(shape), 0.0)
    if np.any(measured[body] <= 0):
        raise InputError("the twin's grey scale clips: raise GREY_OFFSET")
    case = MammogramCase(measured, (pixel_mm, pixel_mm), mesh.nodes, mesh.elements, g, keys_image, keys,
                         thickness_mm=np.where(body, L, 0.0), name=f"twin ({effect or 'null'})",
                         source={"effect": effect, "seed": seed, "truth": {k: params[k] for k in BASELINE
                                                                           if params[k] != BASELINE[k]}})
    return case, params
