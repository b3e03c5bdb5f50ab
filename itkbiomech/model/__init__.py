"""The study-to-model layer: a study's recorded set-up (or an extension of it) as an FE problem, solved.

Layers, bottom up (each imports only those before it):

- :mod:`~itkbiomech.model.spec`: :class:`ModelSpec`, the frozen parameters
  of a model (C1 per label, fibres, chest-wall condition, plate law and
  pose, unloading), and :func:`baseline_spec`, the set-up a study records;
- :mod:`~itkbiomech.model.chest_wall`: the chest wall as a rigid master and
  its mesh nodes;
- :mod:`~itkbiomech.model.mesh`: :func:`model_mesh`, the hexahedral mesh of
  the source labels with its back on the chest wall;
- :mod:`~itkbiomech.model.problem`: :func:`build_problem`, one scan's FE
  problem, and :func:`supports_beyond_plates`, a check of the set-up;
- :mod:`~itkbiomech.model.solve`: :func:`simulate`, the target positions
  of the mesh nodes (unloaded state first where the source is loaded), and
  with ``sensitivity=`` their derivatives with respect to model parameters
  from the converged tangent.

The diagnosis, the digital phantoms, the validations and the benchmarks all
build their models here; this package imports the mechanics and mesh layers
and nothing above them. Units: the study in mm, the mesh and the mechanics in
SI (m).
"""

from .chest_wall import chest_wall_faces, chest_wall_nodes, wall_master, wall_signed_distance_mm
from .mesh import block_edge_mm, body_signed_distance, flat_planes, model_mesh
from .problem import PLATE_CN, build_problem, plate_law, plate_pose_axes, support_nodes, supports_beyond_plates
from .solve import sensitivities_apply, simulate, solver_settings, unloaded_warning
from .spec import SILICONE_OGDEN_ALPHA, ModelSpec, baseline_spec, resolve_chest_wall

__all__ = ["SILICONE_OGDEN_ALPHA", "ModelSpec", "baseline_spec", "resolve_chest_wall", "wall_master", "wall_signed_distance_mm",
           "chest_wall_nodes", "chest_wall_faces", "model_mesh", "flat_planes", "body_signed_distance", "block_edge_mm",
           "PLATE_CN", "build_problem", "plate_law", "plate_pose_axes", "support_nodes", "supports_beyond_plates", "simulate", "sensitivities_apply", "solver_settings",
           "unloaded_warning"]
