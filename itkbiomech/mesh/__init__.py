"""Meshes: the Mesh type, reference cells, generators, file I/O, meshes from label images."""

from .cells import CELL_TYPES, HEX8, TET4, TET10, cell_type
from .core import Mesh
from .from_labels import hex_mesh_from_labels
from .generators import (
    box_mesh,
    hemisphere_mesh,
    quad_slab_mesh,
    quadratic_tetrahedra,
    sphere_octant_shell_mesh,
    tetrahedralize,
)
from .io import read_mesh, read_niftysim_model, write_mesh
from .smoothing import smooth_surface

__all__ = ["Mesh", "CELL_TYPES", "HEX8", "TET4", "TET10", "cell_type", "box_mesh",
           "hemisphere_mesh", "quad_slab_mesh", "quadratic_tetrahedra", "sphere_octant_shell_mesh",
           "tetrahedralize", "read_mesh", "write_mesh", "read_niftysim_model", "hex_mesh_from_labels",
           "smooth_surface"]
