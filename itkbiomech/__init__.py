"""itkbiomech: finite-element soft-tissue mechanics as priors for ITK image registration.

The public API. The mechanics core (``itkbiomech.mechanics``, ``itkbiomech.mesh``)
works in SI units and never imports ITK; ``itkbiomech.itk_adapters``,
``itkbiomech.transform``, ``itkbiomech.warp`` and ``itkbiomech.registration``
convert to and from ITK images (mm) at the boundary and import ITK only
inside their functions, so ``import itkbiomech`` stays fast.
"""

from .errors import (InputError, ItkBiomechError, MaterialError, MeshError, RegistrationError,
                     SingularSystemError, SolverError)
from .mechanics import (Displacement, Gravity, NeoHookean, NewtonSettings, NodalForce, NodalSpring,
                        Problem, Solution, SurfaceTraction, TransverselyIsotropic, fixed,
                        prescribed, solve)
from .mechanics.contact import Contact, Frictional, Frictionless, RigidPlate, Tied
from .mechanics.surface import RigidSurface
from .mesh.core import Mesh
from .registration import ffd_registration, fem_registration, hybrid_registration
from .transform import fe_displacement_field, fe_transform, map_points
from .warp import jacobian_determinant, warp_image, warp_labels, warp_mask

__version__ = "0.1.0"

__all__ = [
    "Mesh", "NeoHookean", "TransverselyIsotropic", "Problem", "Displacement", "fixed", "prescribed", "Gravity",
    "NodalForce", "NodalSpring", "SurfaceTraction", "NewtonSettings", "Solution", "solve",
    "ItkBiomechError", "InputError", "MeshError", "MaterialError", "SolverError",
    "SingularSystemError", "Contact", "RigidPlate", "Frictionless", "Frictional", "Tied", "RigidSurface",
    "RegistrationError", "fe_displacement_field", "fe_transform", "map_points", "warp_image", "warp_labels",
    "warp_mask", "jacobian_determinant", "ffd_registration", "fem_registration", "hybrid_registration",
]
