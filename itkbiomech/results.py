"""Result files: a :class:`~itkbiomech.mechanics.Solution` as VTU (or any meshio format), and strict JSON.

Lengths in the file are in ``length_unit`` (mm by default, like the images);
forces in N, pressures in Pa.
"""

from __future__ import annotations

import json
import math

import numpy as np

from .mesh.io import write_mesh
from .units import length_scale


def strict_json(obj, *, indent: int = 2) -> str:
    """JSON text that any parser reads: NaN and infinity (a number that was not computed) become null, numpy
    scalars and arrays become numbers and lists."""
    def clean(v):
        if isinstance(v, np.ndarray):
            v = v.tolist()
        elif isinstance(v, np.generic):
            v = v.item()
        if isinstance(v, float) and not math.isfinite(v):
            return None
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [clean(x) for x in v]
        return v
    return json.dumps(clean(obj), indent=indent, allow_nan=False)


def solution_point_data(solution, *, length_unit: str = "mm") -> dict:
    """Point fields of a solution: reactions, contact forces and each contact's state.

    Contact fields are named ``<contact>_gap``, ``<contact>_pressure_Pa``,
    ``<contact>_slip`` (lengths in ``length_unit``) and ``<contact>_status``
    (0 open, 1 closed/stick, 2 slip; -1 for nodes not on that slave surface).
    """
    s = 1.0 / length_scale(length_unit)
    n = solution.problem.mesh.n_nodes
    data = {"reaction_force_N": solution.reaction_forces}
    if solution.contact_forces is not None:
        data["contact_force_N"] = solution.contact_forces
    for name, c in solution.contact.items():
        if not c:
            continue
        nodes = c["nodes"]
        for key, scale, fill in (("gap", s, np.nan), ("pressure", 1.0, 0.0), ("slip", s, 0.0), ("status", 1, -1)):
            arr = np.full(n, fill, dtype=float)
            arr[nodes] = np.asarray(c[key], dtype=float) * scale
            label = f"{name}_{key}" + ("_Pa" if key == "pressure" else "")
            data[label] = arr
        # NaN marks "not a slave node" for the gap; keep files NaN-free for viewers
        data[f"{name}_gap"] = np.nan_to_num(data[f"{name}_gap"], nan=0.0)
    return data


def write_solution(path, solution, *, length_unit: str = "mm", point_data=None, cell_data=None):
    """Write the reference mesh with the displacement and all result fields.

    Open it in ParaView (Warp By Vector on ``displacement``) or 3D Slicer.
    """
    fields = solution_point_data(solution, length_unit=length_unit)
    fields.update(point_data or {})
    write_mesh(path, solution.problem.mesh, displacement=solution.displacement, point_data=fields,
               cell_data=cell_data, length_unit=length_unit)


_VTK_CELL = {"hexahedron": 12, "tetra": 10, "tetra10": 24}


def to_pyvista(mesh, positions=None, *, length_unit: str = "mm"):
    """A ``pyvista.UnstructuredGrid`` of ``mesh`` at ``positions`` (m; default the
    reference nodes), with coordinates in ``length_unit``."""
    import pyvista as pv

    x = mesh.nodes if positions is None else np.asarray(positions, dtype=float)
    k = mesh.elements.shape[1]
    cells = np.hstack([np.full((mesh.n_elements, 1), k), mesh.elements]).ravel()
    types = np.full(mesh.n_elements, _VTK_CELL[mesh.cell], dtype=np.uint8)
    return pv.UnstructuredGrid(cells, types, x / length_scale(length_unit))
