"""Large-deformation finite elasticity (numpy/numba, SI units; never imports ITK)."""

from .contact import Contact, Frictional, Frictionless, RigidPlate, Tied
from .linear import make_linear_solver
from .materials import LAWS, Hyperelastic, NeoHookean, TransverselyIsotropic
from .problem import Displacement, Gravity, NodalForce, NodalSpring, Problem, SurfaceTraction, fixed, prescribed
from .solver import NewtonSettings, Solution, StepRecord, solve, solve_by_nodal_pressure_continuation

__all__ = ["NeoHookean", "Hyperelastic", "LAWS", "TransverselyIsotropic", "Problem", "Displacement", "fixed", "prescribed", "Gravity",
           "NodalForce", "NodalSpring", "SurfaceTraction", "NewtonSettings", "Solution", "StepRecord",
           "solve", "solve_by_nodal_pressure_continuation", "make_linear_solver", "Contact", "RigidPlate", "Frictionless", "Frictional", "Tied"]
