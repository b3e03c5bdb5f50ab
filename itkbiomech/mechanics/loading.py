"""Load histories: ramps of loads, prescribed motions and plates on the load-factor axis.

Every load, prescribed displacement and plate motion of a
:class:`~itkbiomech.mechanics.problem.Problem` carries a ``ramp = (start,
end)`` on the one load-factor axis of the load steps (0 to 1), like FEBio's
load curves: gravity over (0, 0.3), then the plates over (0.3, 1), is staged
loading. This module sits below ``problem``, ``contact`` and ``surface``,
which all read ramps.
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError

__all__ = ["ramp_factor", "check_ramp", "LoadHistory"]


def ramp_factor(ramp, lam: float) -> float:
    """Load-curve value at global load factor ``lam`` for ``ramp = (start, end)``.

    0 before ``start``, 1 after ``end``, linear in between: staged loading
    (gravity over (0, 0.3), then the plates over (0.3, 1)) is a set of ramps
    on one load-factor axis, like FEBio's load curves.
    """
    a, b = float(ramp[0]), float(ramp[1])
    if b <= a:
        return 1.0 if lam >= b else 0.0
    return min(1.0, max(0.0, (lam - a) / (b - a)))


def check_ramp(ramp, what: str) -> None:
    """Refuse a ramp that is not ``(start, end)`` load factors with ``0 <= start <= end <= 1``; ``what`` names the owner."""
    try:
        a, b = (float(v) for v in ramp)
    except (TypeError, ValueError):
        raise InputError(f"{what}.ramp must be (start, end) load factors, got {ramp!r}") from None
    if not (0.0 <= a <= b <= 1.0):
        raise InputError(f"{what}.ramp must satisfy 0 <= start <= end <= 1, got {ramp!r}")


class LoadHistory:
    """Vectors scaled by their ramps: ``at(lam) = sum_i ramp_i(lam) v_i``."""

    def __init__(self, n: int):
        self.parts = []
        self.n = n

    def add(self, vector, ramp=(0.0, 1.0)):
        self.parts.append((np.asarray(vector, dtype=float), tuple(ramp)))

    def at(self, lam: float) -> np.ndarray:
        out = np.zeros(self.n)
        for v, r in self.parts:
            f = ramp_factor(r, lam)
            if f:
                out = out + f * v
        return out

