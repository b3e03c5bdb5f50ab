"""Image registration: the elastix FFD stage, FEM alone and hybrid FEM+FFD."""

from .elastix import (
    RegistrationResult,
    fem_registration,
    ffd_registration,
    hybrid_registration,
    parameter_object,
    parse_iteration_log,
)
from .parameters import available_parameter_files, load_parameter_map, parameter_file_path

__all__ = ["RegistrationResult", "ffd_registration", "fem_registration", "hybrid_registration",
           "parameter_object", "parse_iteration_log", "available_parameter_files", "load_parameter_map",
           "parameter_file_path"]
