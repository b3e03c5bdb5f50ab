"""elastix parameter files: shipped ones by name, overrides as plain dicts.

The files live in the top-level ``transforms/`` folder of the repository and
ship in the wheel as the data package ``itkbiomech.parameter_files``.
"""

from __future__ import annotations

from pathlib import Path

from ..errors import InputError

__all__ = ["parameter_files_folder", "available_parameter_files", "parameter_file_path",
           "load_parameter_map", "format_parameter_value"]


def parameter_files_folder() -> Path:
    """The folder of the shipped parameter files."""
    try:
        from importlib.resources import files

        folder = Path(str(files("itkbiomech.parameter_files")))
        if folder.is_dir():
            return folder
    except ModuleNotFoundError:
        pass
    # An editable install (or a source checkout) maps no data package: use
    # the repository's folder.
    folder = Path(__file__).resolve().parents[2] / "transforms"
    if not folder.is_dir():
        raise InputError(f"the elastix parameter files are missing: neither the package "
                         f"itkbiomech.parameter_files nor {folder} exists; reinstall itkbiomech")
    return folder


def available_parameter_files() -> list[str]:
    """Names of the shipped parameter files (without ``.txt``)."""
    return sorted(p.stem for p in parameter_files_folder().glob("*.txt"))


def parameter_file_path(name) -> Path:
    """Path of a shipped parameter file (``"bspline_ffd"``) or of a user file (a path)."""
    p = Path(name)
    if p.suffix == ".txt" and p.is_file():
        return p
    if p.suffix or len(p.parts) > 1:
        if not p.is_file():
            raise InputError(f"parameter file {p} does not exist")
        return p
    path = parameter_files_folder() / f"{name}.txt"
    if not path.is_file():
        raise InputError(f"no shipped elastix parameter file named {name!r}; available: "
                         f"{available_parameter_files()} (or pass the path of your own file)")
    return path


def format_parameter_value(value) -> list[str]:
    """elastix's string list for a Python value (bool -> "true"/"false", lists element-wise)."""
    if isinstance(value, (list, tuple)):
        out = []
        for v in value:
            out.extend(format_parameter_value(v))
        return out
    if isinstance(value, bool):
        return ["true" if value else "false"]
    if isinstance(value, (int, float, str)):
        return [repr(float(value)) if isinstance(value, float) else str(value)]
    try:  # numpy scalars
        return format_parameter_value(value.item())
    except AttributeError:
        raise InputError(f"elastix parameter values must be str, bool, int, float or lists of them, "
                         f"got {type(value).__name__}") from None


def load_parameter_map(name, overrides: dict | None = None) -> dict[str, list[str]]:
    """Read a parameter file into a plain dict, with optional overrides.

    Parameters
    ----------
    name : str or Path
        Shipped file name (``"rigid"``, ``"affine"``, ``"bspline_ffd"``) or a path.
    overrides : dict, optional
        ``{key: value}``; values as in :func:`format_parameter_value`.

    Returns
    -------
    dict of str to list of str
        elastix's own representation of a parameter map.
    """
    import itk

    path = parameter_file_path(name)
    po = itk.ParameterObject.New()
    try:
        po.ReadParameterFile(str(path))
    except RuntimeError as exc:
        raise InputError(f"elastix could not read parameter file {path}: {exc}") from None
    pmap = {k: list(v) for k, v in po.GetParameterMap(0).items()}
    for key, value in (overrides or {}).items():
        if not isinstance(key, str) or not key:
            raise InputError(f"parameter override keys must be elastix parameter names, got {key!r}")
        pmap[key] = format_parameter_value(value)
    return pmap
