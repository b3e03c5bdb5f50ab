"""Exceptions raised by itkbiomech.

Every exception names the offending input and what was expected, so that a
user can act on the message without reading the source.
"""

from __future__ import annotations


class ItkBiomechError(Exception):
    """Base class of all itkbiomech errors."""


class InputError(ItkBiomechError, ValueError):
    """An input (array, parameter, file) is not what the function expects."""


class MeshError(InputError):
    """A mesh is empty, degenerate or inverted."""


class MaterialError(InputError):
    """A material parameter is missing, non-finite or non-positive."""


class SolverError(ItkBiomechError, RuntimeError):
    """The nonlinear solve failed.

    Attributes
    ----------
    last_converged : object or None
        The last converged :class:`~itkbiomech.mechanics.Solution` (load
        factor and nodal positions), so no computed work is lost.
    failed_step : int or None
        Index of the load step that failed (0-based).
    """

    def __init__(self, message, *, last_converged=None, failed_step=None):
        super().__init__(message)
        self.last_converged = last_converged
        self.failed_step = failed_step


class SingularSystemError(SolverError):
    """The tangent is singular, typically from unconstrained rigid-body motion."""


class RegistrationError(ItkBiomechError, RuntimeError):
    """elastix (or another registration stage) failed.

    Attributes
    ----------
    log : str
        The registration log up to the failure.
    """

    def __init__(self, message, *, log: str = ""):
        super().__init__(message)
        self.log = log
