"""Where the outside data sets are read from: ``$ITKBIOMECH_SHARED_DATA`` or ``../shared/data`` beside the checkout.

The data are never copied into the repository; the readers take a folder
argument and default to these locations.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["shared_data_dir", "breast_ct_data_dir"]


def shared_data_dir() -> Path:
    """``$ITKBIOMECH_SHARED_DATA``, or ``../shared/data`` beside the checkout."""
    env = os.environ.get("ITKBIOMECH_SHARED_DATA")
    return Path(env) if env else Path(__file__).resolve().parents[3] / "shared" / "data"


def breast_ct_data_dir() -> Path:
    """The ``breast_ct_compression`` folder (NiftySim's breast model and the prone breast CT)."""
    return shared_data_dir() / "breast_ct_compression"
