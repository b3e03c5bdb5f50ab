"""Mesh files: volumetric meshes through meshio, and NiftySim XML models.

Files on disk are in millimetres unless told otherwise (``length_unit``); the
:class:`~itkbiomech.mesh.core.Mesh` they become is in metres. The conversion
happens here and nowhere else.

NiftySim models (``<Model>`` XML, as written for the NiftySim GPU solver) use
mm, kg and s throughout, so their stresses are in kPa (kg/(mm s^2)), their
densities in kg/mm^3 and their accelerations in mm/s^2. :func:`read_niftysim_model`
returns everything in SI units.
"""

from __future__ import annotations

import warnings
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping

import meshio
import numpy as np

from ..errors import InputError, MeshError
from ..units import length_scale
from .core import Mesh

__all__ = [
    "LABEL_FIELDS",
    "NiftySimConstraint",
    "NiftySimMaterial",
    "NiftySimModel",
    "NiftySimPlate",
    "read_mesh",
    "read_niftysim_model",
    "write_mesh",
]

VOLUME_CELLS = ("hexahedron", "tetra", "tetra10")
"""meshio cell types that :func:`read_mesh` turns into a :class:`Mesh`."""

# Volumetric meshio types that exist but the Mesh cannot hold: named in errors
# rather than dropped silently as if they were surface cells.
_UNSUPPORTED_VOLUME_CELLS = frozenset({
    "wedge", "wedge12", "wedge15", "wedge18", "pyramid", "pyramid13", "pyramid14",
    "hexahedron20", "hexahedron24", "hexahedron27", "tetra4", "tetra20", "tetra35",
    "tetra56", "hexahedron64", "hexahedron125", "polyhedron", "VTK_LAGRANGE_HEXAHEDRON",
    "VTK_LAGRANGE_TETRAHEDRON", "VTK_LAGRANGE_WEDGE", "VTK_LAGRANGE_PYRAMID",
})

LABEL_FIELDS = ("materials", "labels", "label", "material", "gmsh:physical",
                "CellEntityIds", "tissue")
"""Cell-data names searched, in order, for element labels by :func:`read_mesh`."""

# Swapping corner nodes 1 and 2 of a VTK tetra10 maps edge (0,1) <-> (0,2),
# i.e. local 4 <-> 6, and (1,3) <-> (2,3), i.e. 8 <-> 9; edges (1,2) and (0,3)
# map to themselves.
_FLIP = {
    "tetra": np.array([0, 2, 1, 3]),
    "tetra10": np.array([0, 2, 1, 3, 6, 5, 4, 7, 9, 8]),
}


def _metres_per_unit(length_unit: str) -> float:
    try:
        return length_scale(length_unit)
    except ValueError as exc:
        raise InputError(f"length_unit: {exc}") from None


# ------------------------------------------------------------------ geometry
def _signed_corner_volumes(nodes: np.ndarray, elements: np.ndarray) -> np.ndarray:
    """Signed volume of the corner tetrahedron (nodes 0..3) of each element."""
    p = nodes[elements[:, :4]]
    a, b, c = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0], p[:, 3] - p[:, 0]
    return np.einsum("ij,ij->i", np.cross(a, b), c) / 6.0


def _orient_elements(nodes: np.ndarray, elements: np.ndarray, cell: str,
                     source: str) -> np.ndarray:
    """Return ``elements`` with negatively oriented tetrahedra flipped.

    Tetrahedra (linear or quadratic) with a negative corner volume have their
    corner nodes 1 and 2 swapped, and for tetra10 the edge nodes with them.
    Hexahedra are not repaired: an inverted hexahedron raises
    :class:`MeshError`, since no single node swap is right for every way a hex
    can be mis-ordered.
    """
    if cell in _FLIP:
        vol = _signed_corner_volumes(nodes, elements)
        scale = np.abs(vol).max()
        flat = np.flatnonzero(np.abs(vol) <= 1e-12 * scale)
        if flat.size:
            raise MeshError(
                f"{source}: {flat.size} of {len(elements)} {cell} elements have zero "
                f"volume (degenerate), e.g. elements {flat[:10].tolist()}")
        neg = vol < 0
        if neg.any():
            elements = elements.copy()
            elements[neg] = elements[neg][:, _FLIP[cell]]
            warnings.warn(
                f"{source}: reoriented {int(neg.sum())} of {len(elements)} {cell} "
                f"elements with negative volume (swapped nodes 1 and 2)",
                stacklevel=3)
    mesh = Mesh(nodes=nodes, elements=elements, cell=cell)
    # Catches inverted hexahedra and badly curved tetra10 edges.
    mesh.check_elements(what=source)
    return elements


# ------------------------------------------------------------------ meshio
def _integer_labels(values: np.ndarray, name: str, source: str) -> np.ndarray:
    values = np.asarray(values)
    if values.ndim == 2 and values.shape[1] == 1:
        values = values[:, 0]
    if values.ndim != 1:
        raise MeshError(
            f"{source}: cell data {name!r} must hold one label per cell, got shape {values.shape}")
    if values.dtype.kind in "iub":
        return values.astype(np.int64)
    if values.dtype.kind != "f" or not np.all(np.isfinite(values)) \
            or not np.array_equal(values, np.round(values)):
        raise MeshError(f"{source}: cell data {name!r} is not integer-valued, so it cannot be "
                        f"used as element labels")
    return values.astype(np.int64)


def read_mesh(path, *, length_unit: str = "mm", label_field: str | None = None) -> Mesh:
    """Read a volumetric mesh file (any format meshio reads).

    Parameters
    ----------
    path : str or path-like
        Mesh file: VTK legacy (``.vtk``), VTU, XDMF, Gmsh, Abaqus, ...
    length_unit : {"mm", "m", "cm"}, keyword-only
        Unit of the coordinates in the file (default mm); the returned mesh is
        in m.
    label_field : str, optional, keyword-only
        Cell-data field holding the element labels. By default the first of
        :data:`LABEL_FIELDS` present is used, and all labels are 1 when none is.

    Returns
    -------
    Mesh
        Nodes in m (every point of the file, in file order, so point data
        read separately lines up), elements in VTK order, ``cell`` one of
        ``"hexahedron"``, ``"tetra"``, ``"tetra10"``. Surface and line cells
        in the file are ignored; blocks of the volumetric type are
        concatenated in file order. Tetrahedra with negative volume are
        reoriented (nodes 1 and 2 swapped, with a warning).

    Raises
    ------
    MeshError
        If the file is missing or unreadable, holds no volumetric cells, mixes
        volumetric cell types, has degenerate or inverted hexahedra, or the
        label field is missing or not integer-valued.
    InputError
        If ``length_unit`` is unknown.
    """
    scale = _metres_per_unit(length_unit)
    path = Path(path)
    source = f"mesh file {str(path)!r}"
    if not path.is_file():
        raise MeshError(f"{source} does not exist or is not a file")
    try:
        raw = meshio.read(path)
    except Exception as exc:  # meshio raises many types (ReadError, KeyError, ...)
        raise MeshError(f"{source} could not be read by meshio: {exc}") from exc

    types_found = sorted({block.type for block in raw.cells})
    volume_types = sorted({t for t in types_found if t in VOLUME_CELLS})
    unsupported = sorted(set(types_found) & _UNSUPPORTED_VOLUME_CELLS)
    if unsupported:
        raise MeshError(f"{source} holds volumetric cells of types {unsupported}, which are not "
                        f"supported; expected only one of {list(VOLUME_CELLS)}")
    if not volume_types:
        raise MeshError(f"{source} holds no volumetric cells (found cell types {types_found}); "
                        f"expected one of {list(VOLUME_CELLS)}")
    if len(volume_types) > 1:
        raise MeshError(f"{source} mixes volumetric cell types {volume_types}; a Mesh holds "
                        f"one cell type")
    cell = volume_types[0]
    blocks = [i for i, block in enumerate(raw.cells) if block.type == cell]
    elements = np.concatenate([np.asarray(raw.cells[i].data, dtype=np.int64) for i in blocks])

    if label_field is None:
        label_field = next((n for n in LABEL_FIELDS if n in raw.cell_data), None)
    elif label_field not in raw.cell_data:
        raise MeshError(f"{source} has no cell data {label_field!r}; it has "
                        f"{sorted(raw.cell_data)}")
    labels = None
    if label_field is not None:
        labels = np.concatenate([_integer_labels(raw.cell_data[label_field][i], label_field, source)
                                 for i in blocks])

    nodes = np.asarray(raw.points, dtype=np.float64)
    if nodes.ndim != 2 or nodes.shape[1] not in (2, 3):
        raise MeshError(f"{source}: points have shape {nodes.shape}, expected (n, 3)")
    if nodes.shape[1] == 2:
        raise MeshError(f"{source}: points are two-dimensional, a volumetric mesh needs 3")
    nodes = nodes * scale
    if elements.min() < 0 or elements.max() >= len(nodes):
        raise MeshError(f"{source}: {cell} connectivity refers to points outside "
                        f"0..{len(nodes) - 1}")
    elements = _orient_elements(nodes, elements, cell, source)
    return Mesh(nodes=nodes, elements=elements, cell=cell, element_labels=labels)


def _check_field(name, values, n: int, what: str) -> np.ndarray:
    if not isinstance(name, str) or not name:
        raise InputError(f"{what} names must be non-empty strings, got {name!r}")
    arr = np.asarray(values)
    if arr.ndim not in (1, 2) or arr.shape[0] != n:
        raise InputError(f"{what} {name!r} must have shape ({n},) or ({n}, k), got {arr.shape}")
    if arr.dtype.kind not in "biuf":
        raise InputError(f"{what} {name!r} must be numeric, got dtype {arr.dtype}")
    return arr


def write_mesh(path, mesh: Mesh, *, point_data: Mapping[str, np.ndarray] | None = None,
               cell_data: Mapping[str, np.ndarray] | None = None, length_unit: str = "mm",
               displacement: np.ndarray | None = None) -> Path:
    """Write a mesh, with fields, to any format meshio writes (by extension).

    Parameters
    ----------
    path : str or path-like
        Output file; the extension picks the format (``.vtu`` for ParaView).
    mesh : Mesh
        The mesh; its nodes are in m.
    point_data : mapping of str to ndarray, optional, keyword-only
        Nodal fields, each of shape (n_nodes,) or (n_nodes, k), written as
        they are (no unit conversion).
    cell_data : mapping of str to ndarray, optional, keyword-only
        Element fields, each of shape (n_elements,) or (n_elements, k).
        The element labels are always written as ``"label"``.
    length_unit : {"mm", "m", "cm"}, keyword-only
        Unit of the coordinates in the file (default mm).
    displacement : ndarray, shape (n_nodes, 3), optional, keyword-only
        Nodal displacement in m, written as point data ``"displacement"`` in
        ``length_unit`` so that ParaView's Warp By Vector (scale 1) shows the
        deformed shape.

    Returns
    -------
    Path
        The file written.

    Raises
    ------
    InputError
        If a field has the wrong shape or a clashing name, ``length_unit`` is
        unknown, the folder does not exist or meshio cannot write the format.

    Notes
    -----
    Node sets and surfaces are not written.
    """
    scale = _metres_per_unit(length_unit)
    if not isinstance(mesh, Mesh):
        raise InputError(f"write_mesh needs a Mesh, got {type(mesh).__name__}")
    path = Path(path)
    if not path.parent.is_dir():
        raise InputError(f"cannot write {str(path)!r}: folder {str(path.parent)!r} does not exist")

    pdata = {name: _check_field(name, v, mesh.n_nodes, "point data")
             for name, v in (point_data or {}).items()}
    if displacement is not None:
        if "displacement" in pdata:
            raise InputError("point data 'displacement' given twice: both in point_data and "
                             "as displacement=")
        u = np.asarray(displacement, dtype=np.float64)
        if u.shape != (mesh.n_nodes, 3):
            raise InputError(f"displacement must have shape ({mesh.n_nodes}, 3) in m, "
                             f"got {u.shape}")
        pdata["displacement"] = u / scale

    cdata = {name: _check_field(name, v, mesh.n_elements, "cell data")
             for name, v in (cell_data or {}).items()}
    if "label" in cdata:
        raise InputError("cell data 'label' is reserved for the element labels, which are "
                         "always written; rename the field")
    cdata["label"] = mesh.element_labels

    out = meshio.Mesh(points=mesh.nodes / scale, cells=[(mesh.cell, mesh.elements)],
                      point_data=pdata, cell_data={k: [v] for k, v in cdata.items()})
    try:
        meshio.write(path, out)
    except Exception as exc:  # unknown extension, format limits, ...
        raise InputError(f"meshio could not write {str(path)!r}: {exc}") from exc
    return path


# ------------------------------------------------------------------ NiftySim
_KPA = 1.0e3            # Pa per kPa (= kg/(mm s^2))
_KG_PER_MM3 = 1.0e9     # (kg/m^3) per (kg/mm^3)
_MM = length_scale("mm")


@dataclass(frozen=True)
class NiftySimMaterial:
    """One NiftySim element set and its constitutive model.

    Attributes
    ----------
    element_set : ndarray of int
        Element indices (0-based) of the set.
    model : str
        NiftySim material type, e.g. ``"NH"`` (neo-Hookean).
    mu : float
        Shear modulus in Pa.
    kappa : float
        Bulk modulus in Pa.
    """

    element_set: np.ndarray
    model: str
    mu: float
    kappa: float


@dataclass(frozen=True)
class NiftySimConstraint:
    """A NiftySim ``Fix`` constraint: one degree of freedom held at zero.

    Attributes
    ----------
    kind : str
        ``"fix"``.
    nodes : ndarray of int
        Constrained nodes (0-based).
    dof : int
        Constrained displacement component: 0 (x), 1 (y) or 2 (z).
    """

    kind: str
    nodes: np.ndarray
    dof: int


@dataclass(frozen=True)
class NiftySimPlate:
    """A rigid NiftySim contact plate, the triangle a, b, c moved by ``displacement``.

    Attributes
    ----------
    a, b, c : ndarray, shape (3,)
        Corners of the plate in m.
    displacement : ndarray, shape (3,)
        Total plate displacement in m over the simulation.
    slave_nodes : ndarray of int
        Nodes tested for contact with the plate.
    """

    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    displacement: np.ndarray
    slave_nodes: np.ndarray

    @property
    def normal(self) -> np.ndarray:
        """Unit normal ((b - a) x (c - a)) / |...|, shape (3,).

        In NiftySim's convention it points from the plate towards the side
        that the slave nodes may occupy.
        """
        n = np.cross(self.b - self.a, self.c - self.a)
        return n / np.linalg.norm(n)

    @property
    def point(self) -> np.ndarray:
        """A point of the plate's plane (corner ``a``) in m, shape (3,)."""
        return self.a


@dataclass(frozen=True)
class NiftySimModel:
    """A NiftySim model in SI units.

    Attributes
    ----------
    mesh : Mesh
        Nodes in m; ``element_labels`` are the material index + 1 (file
        order); node sets ``"fixed_x"``/``"fixed_y"``/``"fixed_z"`` (from
        ``Fix`` constraints) and ``"plate0_slave"``, ``"plate1_slave"``, ...
    materials : list of NiftySimMaterial
        In file order; moduli in Pa.
    constraints : list of NiftySimConstraint
        ``Fix`` constraints in file order.
    gravity : ndarray, shape (3,)
        Gravitational acceleration (direction times magnitude) in m/s^2;
        zero when the model has no gravity load.
    gravity_nodes : ndarray of int
        Nodes that gravity acts on.
    gravity_load_shape : str
        NiftySim load curve of the gravity load (e.g. ``"RAMP"``), or ``""``.
    density : float
        Mass density in kg/m^3 (NaN when the file gives none).
    plates : list of NiftySimPlate
        Contact plates in file order.
    time_step : float
        Explicit time step in s.
    total_time : float
        Simulated time in s.
    damping : float
        NiftySim mass-proportional damping coefficient in 1/s.
    """

    mesh: Mesh
    materials: list
    constraints: list
    gravity: np.ndarray
    gravity_nodes: np.ndarray
    gravity_load_shape: str
    density: float
    plates: list = field(default_factory=list)
    time_step: float = float("nan")
    total_time: float = float("nan")
    damping: float = 0.0


class _XmlReader:
    """Small helpers that parse NiftySim elements with errors naming the file."""

    def __init__(self, path: Path):
        self.source = f"NiftySim model {str(path)!r}"

    def fail(self, message: str) -> MeshError:
        return MeshError(f"{self.source}: {message}")

    def child(self, parent, tag: str, where: str):
        node = parent.find(tag)
        if node is None:
            raise self.fail(f"<{where}> has no <{tag}>")
        return node

    def numbers(self, elem, dtype, what: str) -> np.ndarray:
        text = elem.text or ""
        try:
            return np.array(text.split(), dtype=dtype)
        except ValueError:
            kind = "integers" if np.dtype(dtype).kind == "i" else "numbers"
            raise self.fail(f"<{what}> must hold {kind}") from None

    def vector(self, parent, tag: str, where: str) -> np.ndarray:
        v = self.numbers(self.child(parent, tag, where), float, f"{where}/{tag}")
        if v.shape != (3,):
            raise self.fail(f"<{where}/{tag}> must hold 3 numbers, got {v.size}")
        return v

    def scalar(self, parent, tag: str, where: str, default=None) -> float:
        node = parent.find(tag) if parent is not None else None
        if node is None:
            if default is None:
                raise self.fail(f"<{where}> has no <{tag}>")
            return default
        v = self.numbers(node, float, f"{where}/{tag}")
        if v.size != 1:
            raise self.fail(f"<{where}/{tag}> must hold one number, got {v.size}")
        return float(v[0])

    def count(self, elem, attr: str, what: str) -> int | None:
        value = elem.get(attr)
        if value is None:
            return None
        try:
            return int(value)
        except ValueError:
            raise self.fail(f"<{what}> attribute {attr}={value!r} is not an integer") from None

    def node_ids(self, elem, n_nodes: int, what: str, expected: int | None) -> np.ndarray:
        ids = self.numbers(elem, np.int64, what)
        if expected is not None and ids.size != expected:
            raise self.fail(f"<{what}> declares {expected} nodes but lists {ids.size}")
        if ids.size and (ids.min() < 0 or ids.max() >= n_nodes):
            raise self.fail(f"<{what}> refers to nodes outside 0..{n_nodes - 1} "
                            f"(found {ids.min()}..{ids.max()})")
        return ids


_NIFTYSIM_CELLS = {"T4": "tetra", "T4ANP": "tetra"}
_NIFTYSIM_IGNORED = {"Output", "SystemParams", "Nodes", "Elements", "ElementSet",
                     "Constraint", "ContactPlate"}


def read_niftysim_model(path) -> NiftySimModel:  # noqa: C901 (one branch per XML section of the format)
    """Read a NiftySim XML model (mm, kg, s) into SI units.

    Supported content: ``SystemParams`` (TimeStep, TotalTime, DampingCoeff,
    Density), ``Nodes`` (DOF 3), ``Elements`` of type T4/T4ANP, ``ElementSet``
    with a neo-Hookean (``NH``) ``Material``, ``Constraint`` of types ``Fix``
    and ``Gravity``, and ``ContactPlate``. ``Output`` is ignored; any other
    section raises, so nothing in the model is silently dropped.

    Parameters
    ----------
    path : str or path-like
        The ``.xml`` model file.

    Returns
    -------
    NiftySimModel
        Lengths in m, moduli in Pa, density in kg/m^3, gravity in m/s^2.

    Raises
    ------
    MeshError
        For a missing or malformed file: counts that do not match the values
        present, node or element ids out of range, elements in no element set
        or in several, degenerate plates, unsupported sections or types. The
        message names the file.
    """
    path = Path(path)
    rd = _XmlReader(path)
    if not path.is_file():
        raise MeshError(f"{rd.source} does not exist or is not a file")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise rd.fail(f"not well-formed XML: {exc}") from None
    if root.tag != "Model":
        raise rd.fail(f"root element is <{root.tag}>, expected <Model>")
    unknown = sorted({c.tag for c in root} - _NIFTYSIM_IGNORED)
    if unknown:
        raise rd.fail(f"sections {unknown} are not supported")

    # --- system parameters
    sp = root.find("SystemParams")
    time_step = rd.scalar(sp, "TimeStep", "SystemParams", float("nan"))
    total_time = rd.scalar(sp, "TotalTime", "SystemParams", float("nan"))
    damping = rd.scalar(sp, "DampingCoeff", "SystemParams", 0.0)
    density = rd.scalar(sp, "Density", "SystemParams", float("nan")) * _KG_PER_MM3

    # --- nodes
    xn = rd.child(root, "Nodes", "Model")
    if xn.get("DOF", "3") != "3":
        raise rd.fail(f"<Nodes> has DOF={xn.get('DOF')!r}; only 3-D models (DOF 3) are supported")
    coords = rd.numbers(xn, float, "Nodes")
    declared = rd.count(xn, "NumNodes", "Nodes")
    if coords.size % 3:
        raise rd.fail(f"<Nodes> holds {coords.size} numbers, not a multiple of 3")
    n_nodes = coords.size // 3
    if declared is not None and declared != n_nodes:
        raise rd.fail(f"<Nodes> declares NumNodes={declared} but holds {n_nodes} nodes")
    nodes = coords.reshape(-1, 3) * _MM

    # --- elements
    xe = rd.child(root, "Elements", "Model")
    etype = xe.get("Type")
    if etype not in _NIFTYSIM_CELLS:
        raise rd.fail(f"<Elements> Type={etype!r} is not supported; expected one of "
                      f"{sorted(_NIFTYSIM_CELLS)}")
    cell = _NIFTYSIM_CELLS[etype]
    npe = 4
    conn = rd.numbers(xe, np.int64, "Elements")
    if conn.size % npe:
        raise rd.fail(f"<Elements> holds {conn.size} node ids, not a multiple of {npe}")
    n_el = conn.size // npe
    declared = rd.count(xe, "NumEls", "Elements")
    if declared is not None and declared != n_el:
        raise rd.fail(f"<Elements> declares NumEls={declared} but holds {n_el} elements")
    if n_el == 0:
        raise rd.fail("<Elements> is empty")
    elements = conn.reshape(-1, npe)
    if elements.min() < 0 or elements.max() >= n_nodes:
        raise rd.fail(f"<Elements> refers to nodes outside 0..{n_nodes - 1} "
                      f"(found {elements.min()}..{elements.max()})")

    # --- element sets and materials
    materials = []
    labels = np.zeros(n_el, dtype=np.int64)
    for k, xs in enumerate(root.findall("ElementSet")):
        what = f"ElementSet[{k}]"
        size = xs.get("Size")
        if size == "all":
            ids = np.arange(n_el)
        else:
            ids = rd.numbers(xs, np.int64, what)
            declared = rd.count(xs, "Size", what)
            if declared is not None and declared != ids.size:
                raise rd.fail(f"<{what}> declares Size={declared} but lists {ids.size} elements")
            if ids.size and (ids.min() < 0 or ids.max() >= n_el):
                raise rd.fail(f"<{what}> refers to elements outside 0..{n_el - 1} "
                              f"(found {ids.min()}..{ids.max()})")
        if np.any(labels[ids] != 0) or np.unique(ids).size != ids.size:
            raise rd.fail(f"<{what}> lists elements that are already in a set")
        labels[ids] = k + 1
        xm = rd.child(xs, "Material", what)
        model = xm.get("Type")
        if model != "NH":
            raise rd.fail(f"<{what}/Material> Type={model!r} is not supported; expected 'NH'")
        params = rd.numbers(rd.child(xm, "ElasticParams", f"{what}/Material"), float,
                            f"{what}/Material/ElasticParams")
        if params.size != 2:
            raise rd.fail(f"<{what}/Material/ElasticParams> must hold 2 values (mu, kappa "
                          f"in kPa) for NH, got {params.size}")
        if not np.all(np.isfinite(params)) or np.any(params <= 0):
            raise rd.fail(f"<{what}/Material/ElasticParams> must be positive, got {params.tolist()}")
        materials.append(NiftySimMaterial(element_set=ids, model=model,
                                          mu=float(params[0]) * _KPA,
                                          kappa=float(params[1]) * _KPA))
    if not materials:
        raise rd.fail("has no <ElementSet>, so no element has a material")
    orphans = np.flatnonzero(labels == 0)
    if orphans.size:
        raise rd.fail(f"{orphans.size} elements are in no <ElementSet>, e.g. "
                      f"{orphans[:10].tolist()}")

    # --- constraints
    constraints = []
    gravity = np.zeros(3)
    gravity_nodes = np.zeros(0, dtype=np.int64)
    load_shape = ""
    for k, xc in enumerate(root.findall("Constraint")):
        kind = xc.get("Type")
        what = f"Constraint[{k}]"
        ids = rd.node_ids(rd.child(xc, "Nodes", what), n_nodes, f"{what}/Nodes",
                          rd.count(xc, "NumNodes", what))
        if kind == "Fix":
            dof = xc.get("DOF")
            if dof not in ("0", "1", "2"):
                raise rd.fail(f"<{what}> (Fix) has DOF={dof!r}; expected 0, 1 or 2")
            constraints.append(NiftySimConstraint(kind="fix", nodes=ids, dof=int(dof)))
        elif kind == "Gravity":
            if load_shape:
                raise rd.fail("has more than one Gravity constraint")
            magnitude = rd.scalar(xc, "AccelerationMagnitude", what)
            direction = rd.vector(xc, "AccelerationDirection", what)
            norm = np.linalg.norm(direction)
            if norm == 0:
                raise rd.fail(f"<{what}/AccelerationDirection> is the zero vector")
            gravity = direction / norm * magnitude * _MM
            gravity_nodes = ids
            load_shape = xc.get("LoadShape", "RAMP")
        else:
            raise rd.fail(f"<{what}> Type={kind!r} is not supported; expected 'Fix' or 'Gravity'")

    # --- plates
    plates = []
    for k, xp in enumerate(root.findall("ContactPlate")):
        what = f"ContactPlate[{k}]"
        a, b, c = (rd.vector(xp, t, what) * _MM for t in ("a", "b", "c"))
        spread = np.linalg.norm(b - a) ** 2 + np.linalg.norm(c - a) ** 2
        if not np.linalg.norm(np.cross(b - a, c - a)) > 1e-12 * spread:
            raise rd.fail(f"<{what}> corners a, b, c are collinear: the plate has no normal")
        xs = rd.child(xp, "SlvNodes", what)
        slaves = rd.node_ids(xs, n_nodes, f"{what}/SlvNodes", rd.count(xs, "NumNodes", what))
        plates.append(NiftySimPlate(a=a, b=b, c=c, displacement=rd.vector(xp, "Disp", what) * _MM,
                                    slave_nodes=slaves))

    node_sets = {}
    for con in constraints:
        name = f"fixed_{'xyz'[con.dof]}"
        node_sets[name] = np.union1d(node_sets.get(name, []), con.nodes).astype(np.int64)
    for k, plate in enumerate(plates):
        node_sets[f"plate{k}_slave"] = np.unique(plate.slave_nodes)

    elements = _orient_elements(nodes, elements, cell, rd.source)
    mesh = Mesh(nodes=nodes, elements=elements, cell=cell, element_labels=labels,
                node_sets=node_sets)
    return NiftySimModel(mesh=mesh, materials=materials, constraints=constraints,
                         gravity=gravity, gravity_nodes=gravity_nodes,
                         gravity_load_shape=load_shape, density=density, plates=plates,
                         time_step=time_step, total_time=total_time, damping=damping)
