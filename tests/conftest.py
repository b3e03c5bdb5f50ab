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


def _data_set(shared_data: Path, name: str, probe: str, what: str) -> Path:
    """``shared_data / name``, or skip the test with where it was looked for (``probe`` marks it present)."""
    folder = shared_data / name
    if not (folder / probe).exists():
        pytest.skip(f"{what} data not found in {folder} "
                    f"(set ITKBIOMECH_SHARED_DATA to the folder holding {name}/)")
    return folder


@pytest.fixture(scope="session")
def silicone_data(shared_data) -> Path:
    """The silicone_phantoms folder (measured compression tests); the test skips where it is absent."""
    return _data_set(shared_data, "silicone_phantoms", "EF10_100T", "silicone compression")


@pytest.fixture(scope="session")
def niftysim_data(shared_data) -> Path:
    """The breast_ct_compression folder with NiftySim's breast model; the test skips where it is absent."""
    return _data_set(shared_data, "breast_ct_compression", "volmesh3-model.xml", "breast CT compression")


@pytest.fixture(scope="session")
def prone_supine_data(shared_data) -> Path:
    """The prone_supine_landmarks folder (measured landmark motion in volunteers); the test skips where it is absent."""
    return _data_set(shared_data, "prone_supine_landmarks", "landmarks.csv", "prone-to-supine landmark")


@pytest.fixture(scope="session")
def digibreast_data(shared_data) -> Path:
    """The digibreast folder (a measured CC mammogram and its breast mesh); the test skips where it is absent."""
    return _data_set(shared_data, "digibreast", "DigiBreast_source.mat", "DigiBreast mammogram")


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


# ------------------------------------------------------------------ a small study folder (20 x 18 x 16 voxels)
def _write_small_study_images(root, *, target_origin=(0.0, 0.0, 0.0), labels_values=(1, 2), label_grid=None):
    import itk

    from itkbiomech.itk_adapters import ImageGrid, image_from_array
    from itkbiomech.studies.folder import write_landmarks

    grid = ImageGrid((20, 18, 16), np.array([1.0, 1.2, 1.5]), np.zeros(3), np.eye(3))
    rng = np.random.default_rng(0)
    itk.imwrite(image_from_array(rng.random(grid.shape).astype(np.float32), grid), str(root / "source.nrrd"))
    lab = np.zeros(grid.shape, np.uint8)
    lab[4:12, 4:14, 4:16] = labels_values[0]
    lab[6:9, 6:9, 6:9] = labels_values[1]
    itk.imwrite(image_from_array(lab, label_grid or grid), str(root / "labels.nrrd"))
    tgrid = ImageGrid(grid.size, grid.spacing, np.asarray(target_origin, dtype=float), np.eye(3))
    itk.imwrite(image_from_array(rng.random(grid.shape).astype(np.float32), tgrid), str(root / "cc.nrrd"))
    write_landmarks(root / "lm_source.csv", {"nipple": (10.0, 11.0, 12.0), "lesion": (7.5, 8.0, 9.0)})


def _small_study(root, **changes):
    from itkbiomech.studies.folder import ChestWall, Plate, Scan, Study, Tissue

    s = Study(root, "phantom-01", "compression",
              Scan("source", "source.nrrd", (0.0, 0.0, -9.81), labels="labels.nrrd", landmarks="lm_source.csv"),
              (Scan("cc", "cc.nrrd", (0.0, 0.0, -9.81), contact="frictionless",
                    plates=(Plate((0.0, 0.0, 0.0), (0.0, 0.0, 1.0)),
                            Plate((0.0, 0.0, 24.0), (0.0, 0.0, -1.0), (0.0, 0.0, -10.0), (-280.0, 0.0, 24.0),
                                  (0.0, 1.0, 0.0), 2.0))),),
              (Tissue("bulk", 1, 1070.0, 1000.0, 79.0), Tissue("solid", 2, None, 1040.0, 104.0)),
              ChestWall("tied", (0.0, 0.0, 0.0), (1.0, 0.0, 0.0), ct_pa_per_m=1e4))
    return Study(**{**s.__dict__, **changes})


@pytest.fixture
def study_images():
    """Writes the small study's images into a folder: ``study_images(root, target_origin=, labels_values=, label_grid=)``."""
    return _write_small_study_images


@pytest.fixture
def small_study():
    """The small study's description for a folder: ``small_study(root, **changed_fields)`` (a Study)."""
    return _small_study


@pytest.fixture
def small_study_folder(tmp_path):
    """A valid small study folder (images and study.toml) in ``tmp_path / "study"``."""
    from itkbiomech.studies.folder import write_study

    root = tmp_path / "study"
    root.mkdir()
    _write_small_study_images(root)
    write_study(_small_study(root))
    return root
