"""Unit conversion at the boundary between images/files (mm) and mechanics (SI).

ITK physical space, image spacing, mesh files and everything a user sees are
in millimetres; the mechanics core works in SI units (m, Pa, N, kg/m^3,
m/s^2). Conversions happen here and only at adapter boundaries: write
``x_m = x_mm * MM`` and ``x_mm = x_m * M_TO_MM`` rather than the literals
1e-3 and 1e3.
"""

MM = 1.0e-3
"""One millimetre in metres."""

M_TO_MM = 1.0e3
"""Millimetres per metre: ``x_mm = x_m * M_TO_MM``."""

LENGTH_UNITS = {"m": 1.0, "mm": MM, "cm": 1.0e-2}


def length_scale(unit: str) -> float:
    """Metres per ``unit`` (``"m"``, ``"cm"`` or ``"mm"``)."""
    try:
        return LENGTH_UNITS[unit]
    except KeyError:
        raise ValueError(
            f"length unit {unit!r} is not known; expected one of {sorted(LENGTH_UNITS)}"
        ) from None
