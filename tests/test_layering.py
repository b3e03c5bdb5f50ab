"""The package's layers import only downward (the layers of the package docstring of ``itkbiomech``).

The import graph is read from the sources (every ``import`` statement, at
module top or inside a function), so a lazy import cannot hide an upward
dependency; a subprocess then checks that the mechanics core really runs
without ITK in the process.
"""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "itkbiomech"

#: Rank of each top-level unit of the package: a unit imports only units of lower rank.
RANKS = {
    "errors": 0, "units": 0, "rotations": 0,
    "mesh": 1,
    "mechanics": 2,
    "model": 3, "itk_adapters": 3, "specimen": 3,
    "transform": 4,
    "warp": 5,
    "registration": 6, "metrics": 6, "results": 6,
    "drr": 7,
    "studies": 8,
    "population": 8.5,           # above the studies (their folder format), below validation
    "mammogram": 8.5,            # above the ray caster, below validation
    "ladder": 8.5,               # above the studies and the registration, below the report
    "validation": 9, "verification": 9, "report": 9,
    "diagnosis": 10,
    "benchmarks": 11,
    "cli": 12,
}
#: The public API (``itkbiomech/__init__.py``) and ``python -m itkbiomech`` may import anything.
EXEMPT = {"__init__", "__main__"}
HEAVY = {"itk", "SimpleITK", "itk_elastix", "pyvista", "matplotlib", "distributed", "dask"}


def _imports():
    """(importing unit, imported module) for every import statement of the package."""
    out = []
    for f in PACKAGE.rglob("*.py"):
        rel = f.relative_to(PACKAGE.parent).with_suffix("").parts
        pkg = list(rel[:-1])
        unit = rel[1] if len(rel) > 1 else "__init__"
        for n in ast.walk(ast.parse(f.read_text(encoding="utf-8"))):
            if isinstance(n, ast.ImportFrom):
                if n.level:
                    base = pkg[:len(pkg) - (n.level - 1)]
                    mod = ".".join(base + ([n.module] if n.module else []))
                    out += [(unit, mod)] if n.module else [(unit, f"{mod}.{a.name}") for a in n.names]
                else:
                    out.append((unit, n.module or ""))
            elif isinstance(n, ast.Import):
                out += [(unit, a.name) for a in n.names]
    return out


def test_every_unit_has_a_rank():
    units = {p.stem if p.is_file() else p.name for p in PACKAGE.iterdir()
             if (p.suffix == ".py" or (p.is_dir() and (p / "__init__.py").exists()))}
    assert units - EXEMPT - set(RANKS) == set(), "give the new module or package a rank in RANKS"


def test_units_import_only_downward():
    upward = []
    for unit, mod in _imports():
        parts = mod.split(".")
        if parts[0] != "itkbiomech" or unit in EXEMPT:
            continue
        target = parts[1] if len(parts) > 1 else "__init__"
        if target == unit:
            continue
        if target in EXEMPT or RANKS[target] >= RANKS[unit]:
            upward.append(f"{unit} imports {mod}")
    assert upward == []


def test_nothing_but_the_cli_and_the_benchmarks_imports_diagnosis():
    users = {unit for unit, mod in _imports() if mod.startswith("itkbiomech.diagnosis") and unit != "diagnosis"}
    assert users <= {"cli", "benchmarks"}


@pytest.mark.parametrize("unit", ["mechanics", "mesh", "model"])
def test_the_mechanics_layers_never_import_itk(unit):
    heavy = sorted({mod for u, mod in _imports() if u == unit and mod.split(".")[0] in HEAVY})
    assert heavy == []


def test_the_mechanics_core_solves_without_itk_in_the_process():
    code = ("import sys\n"
            "import itkbiomech as ib\n"
            "from itkbiomech.mesh import box_mesh\n"
            "import itkbiomech.model, itkbiomech.mechanics.explicit, itkbiomech.mechanics.inverse\n"
            "m = box_mesh((1, 1, 1), (0.01, 0.01, 0.01))\n"
            "s = ib.solve(ib.Problem(m, ib.NeoHookean(c1=1000.0), [ib.fixed('zmin')], [ib.Gravity((0, 0, -9.81))]),"
            " n_steps=1)\n"
            "assert s.displacement[:, 2].min() < 0\n"
            "print(sorted(k for k in sys.modules if k.split('.')[0] in "
            f"{sorted(HEAVY)!r}))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout
