import os
from pathlib import Path

import pytest

os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")


def shared_data_dir() -> Path:
    """../shared/data next to the repository, or $ITKBIOMECH_SHARED_DATA."""
    env = os.environ.get("ITKBIOMECH_SHARED_DATA")
    return Path(env) if env else Path(__file__).resolve().parents[2] / "shared" / "data"


@pytest.fixture(scope="session")
def heavy_full() -> bool:
    """True when ITKBIOMECH_HEAVY=full asks for the full-size heavy cases."""
    return os.environ.get("ITKBIOMECH_HEAVY", "") == "full"
