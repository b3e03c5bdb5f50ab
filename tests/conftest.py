import os
from pathlib import Path

import numpy as np
import pytest

from itkbiomech.studies.data import shared_data_dir

os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")


@pytest.fixture(scope="session")
def heavy_full() -> bool:
    """True when ITKBIOMECH_HEAVY=full asks for the full-size heavy cases."""
    return os.environ.get("ITKBIOMECH_HEAVY", "") == "full"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The shared data folder (it may be absent: tests that need a data set skip with its path)."""
    return shared_data_dir()


@pytest.fixture(scope="session")
def niftysim_data(shared_data) -> Path:
    """The breast_ct_compression folder with NiftySim's breast model; the test skips where it is absent."""
    folder = shared_data / "breast_ct_compression"
    if not (folder / "volmesh3-model.xml").is_file():
        pytest.skip(f"breast CT compression data not found in {folder} "
                    f"(set ITKBIOMECH_SHARED_DATA to the folder holding breast_ct_compression/)")
    return folder


@pytest.fixture(scope="session")
def breast_ct_image(shared_data) -> Path:
    """The prone breast CT (nrrd) of breast_ct_compression; the test skips where it is absent."""
    f = shared_data / "breast_ct_compression" / "UncompressedBreast3_resampled.nrrd"
    if not f.is_file():
        pytest.skip(f"the breast CT is not here ({f})")
    return f


def _assert_contact_tangent(st, x, lam, *, h, atol):
    """Each slave node's 3x3 block equals -d(contact force)/dx by central
    differences, and moving one node changes no other node's force."""
    _, blocks = st.evaluate(x, lam)
    assert st.last["active"].any()
    for k, node in enumerate(st.nodes):
        for j in range(3):
            xp, xm = x.copy(), x.copy()
            xp[3 * node + j] += h
            xm[3 * node + j] -= h
            col = -(st.evaluate(xp, lam)[0] - st.evaluate(xm, lam)[0]).reshape(-1, 3) / (2 * h)
            assert np.allclose(col[node], blocks[k][:, j], atol=atol)
            assert np.abs(np.delete(col, node, axis=0)).max() < atol


@pytest.fixture
def assert_contact_tangent():
    """The contact-tangent check (a ContactState's 3x3 blocks against central differences of its forces)."""
    return _assert_contact_tangent
