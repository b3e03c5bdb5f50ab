"""The exact tetrahedral projector against closed forms: chords of a box and integrals of a linear field."""

import numpy as np
import pytest

from itkbiomech.drr import ProjectionGeometry
from itkbiomech.drr.tetra import project_tetrahedra
from itkbiomech.errors import InputError
from itkbiomech.mesh import box_mesh
from itkbiomech.mesh.generators import tetrahedralize


def _box(shape=(7, 5, 3), size_mm=(70.0, 50.0, 30.0)):
    m = tetrahedralize(box_mesh(shape, tuple(s / 1000 for s in size_mm)))
    return m.nodes * 1000.0 - np.asarray(size_mm) / 2, m.elements


def _closed_form(geom, lo, hi, field):
    """Chord of every pixel ray in the box [lo, hi] and the integral of the linear ``field`` along it."""
    s = geom.source
    d = geom.pixel_centres() - s
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (lo - s) / d, (hi - s) / d
    tmin = np.nanmax(np.minimum(t1, t2), axis=-1)
    tmax = np.nanmin(np.maximum(t1, t2), axis=-1)
    chord = np.clip(tmax - tmin, 0, None) * np.linalg.norm(d, axis=-1)
    mid = s + 0.5 * (tmin + tmax)[..., None] * d
    return chord, chord * field(mid)


def field(x):
    return 0.3 + 0.01 * x[..., 0] - 0.02 * x[..., 1] + 0.005 * x[..., 2]


@pytest.mark.parametrize("axis", [(0.0, 0.0, 1.0), (0.1, 0.05, 1.0)])
def test_chords_and_linear_field_integrals_match_the_box_closed_form(axis):
    X, tets = _box()
    geom = ProjectionGeometry(600.0, 550.0, detector_pixels=(90, 70), pixel_spacing_mm=(1.0, 1.0), beam_axis=axis)
    L, V = project_tetrahedra(X, tets, geom, values=field(X))
    chord, integral = _closed_form(geom, X.min(0), X.max(0), field)
    # the source moves by 0.1 micrometre to break ties with faces; everything else is exact
    assert (chord > 0).sum() > 2000
    assert np.abs(L - chord).max() < 2e-3
    assert np.abs(V - integral).max() < 2e-3


def test_rays_in_the_plane_of_shared_faces_are_counted_once():
    # beam along z through the mesh's mid-plane x = 0, which holds element faces: the pixel row on the
    # axis sees rays lying in those faces
    X, tets = _box(shape=(6, 4, 3))
    geom = ProjectionGeometry(600.0, 580.0, detector_pixels=(81, 61), pixel_spacing_mm=(1.0, 1.0))
    L, _ = project_tetrahedra(X, tets, geom)
    chord, _ = _closed_form(geom, X.min(0), X.max(0), field)
    assert np.abs(L - chord).max() < 2e-3


def test_bad_input_is_refused():
    X, tets = _box(shape=(2, 2, 2))
    geom = ProjectionGeometry(600.0, 550.0, detector_pixels=(40, 40))
    with pytest.raises(InputError, match="one value per node"):
        project_tetrahedra(X, tets, geom, values=np.ones(3))
    with pytest.raises(InputError, match="node indices"):
        project_tetrahedra(X, tets + len(X), geom)
    flat = X.copy()
    flat[:, 2] = 0.0
    with pytest.raises(InputError, match="zero volume"):
        project_tetrahedra(flat, tets, geom)
    with pytest.raises(InputError, match="misses the detector"):
        project_tetrahedra(X + np.array([500.0, 0.0, 0.0]), tets, geom)
    with pytest.raises(InputError, match="behind the source"):
        project_tetrahedra(X - np.array([0.0, 0.0, 700.0]), tets, geom)
