"""itkbiomech: finite-element soft-tissue mechanics as priors for ITK image registration.

This module is the public API. The package is layered; each layer imports
only those above it in this list (``tests/test_layering.py`` checks it):

1. ``errors``, ``units``, ``rotations``: exceptions, mm/m conversion, rotations;
2. ``mesh``: meshes (m), label images to hexahedra, surfaces, meshio I/O;
3. ``mechanics``: materials, elements, loading, contact, Newton and explicit
   solvers, the unloaded state (SI units, numpy/numba; never imports ITK);
4. ``model`` (a study's set-up as a Problem, solved) and ``itk_adapters``
   (ITK images in and out, mm);
5. ``transform``, ``warp``: FE fields as ITK transforms, warping;
6. ``registration`` (elastix), ``metrics`` (block matching, similarity,
   landmarks, statistics), ``results``;
7. ``drr``: pseudo X-rays and pose estimation;
8. ``studies``: study folders and digital phantoms;
9. ``validation`` (outside data), ``verification`` (closed forms), ``report``;
10. ``diagnosis``: error field to ranked causes, extended model and gain;
11. ``benchmarks``, then ``cli``.

Imports sit at module top, except the heavy optional ones (itk, SimpleITK,
distributed, pyvista, matplotlib, and the solver backends pypardiso and
pymetis), which the functions that need them import, so that
``import itkbiomech`` stays fast and the mechanics core runs without ITK.
"""

from .errors import (
    InputError,
    ItkBiomechError,
    MaterialError,
    MeshError,
    RegistrationError,
    SingularSystemError,
    SolverError,
)
from .mechanics import (
    Displacement,
    Gravity,
    Hyperelastic,
    NeoHookean,
    NewtonSettings,
    NodalForce,
    NodalSpring,
    Problem,
    Solution,
    SurfaceTraction,
    TransverselyIsotropic,
    fixed,
    prescribed,
    solve,
)
from .mechanics.contact import Contact, Frictional, Frictionless, RigidPlate, Tied
from .mechanics.surface import RigidSurface
from .mesh.core import Mesh
from .registration import fem_registration, ffd_registration, hybrid_registration
from .transform import fe_displacement_field, fe_transform, map_points
from .warp import jacobian_determinant, warp_image, warp_labels, warp_mask

__version__ = "0.1.0"

__all__ = [
    "Mesh", "NeoHookean", "Hyperelastic", "TransverselyIsotropic", "Problem", "Displacement", "fixed", "prescribed", "Gravity",
    "NodalForce", "NodalSpring", "SurfaceTraction", "NewtonSettings", "Solution", "solve",
    "ItkBiomechError", "InputError", "MeshError", "MaterialError", "SolverError",
    "SingularSystemError", "Contact", "RigidPlate", "Frictionless", "Frictional", "Tied", "RigidSurface",
    "RegistrationError", "fe_displacement_field", "fe_transform", "map_points", "warp_image", "warp_labels",
    "warp_mask", "jacobian_determinant", "ffd_registration", "fem_registration", "hybrid_registration",
]
