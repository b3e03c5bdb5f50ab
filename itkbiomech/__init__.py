"""itkbiomech: finite-element soft-tissue mechanics as priors for ITK image registration.

The public API. The mechanics core (``itkbiomech.mechanics``, ``itkbiomech.mesh``)
works in SI units and never imports ITK; ``itkbiomech.itk_adapters`` converts
ITK images (mm) at the boundary.
"""

from .errors import (InputError, ItkBiomechError, MaterialError, MeshError,
                     SingularSystemError, SolverError)
from .mechanics import (Displacement, Gravity, NeoHookean, NewtonSettings, NodalForce,
                        Problem, Solution, SurfaceTraction, TransverselyIsotropic, fixed,
                        prescribed, solve)
from .mechanics.contact import Contact, Frictional, Frictionless, RigidPlate, Tied
from .mechanics.surface import RigidSurface
from .mesh.core import Mesh

__version__ = "0.1.0"

__all__ = [
    "Mesh", "NeoHookean", "TransverselyIsotropic", "Problem", "Displacement", "fixed", "prescribed", "Gravity",
    "NodalForce", "SurfaceTraction", "NewtonSettings", "Solution", "solve",
    "ItkBiomechError", "InputError", "MeshError", "MaterialError", "SolverError",
    "SingularSystemError", "Contact", "RigidPlate", "Frictionless", "Frictional", "Tied", "RigidSurface",
]
