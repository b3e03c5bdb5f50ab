"""Compression-test files in the database's layout, for the specimen tests."""

import numpy as np

HEADER = ["{name}", "Compression test;", "Cylinder Diameter: 50mm;", "Cylinder Height: 30mm;",
          "Speed (mm/min): 10;", "Machine: INSTRON 5900;", "Load cell: 1kN;"]
COLUMNS = ("Time (s),Compression (mm),Load (N),Engineering Strain [-],Engineering Stress (kPa),"
           "True Strain [-],True Stress (kPa)")
AREA_MM2 = np.pi * 25.0 ** 2


def database_file(path, *, n=200, scale=1.0, stress_factor=1.0, compression=None, header=None, columns=COLUMNS):
    """A test file in the database's layout (compression positive, strains and stresses negative)."""
    c = np.linspace(0.0, 20.0, n) if compression is None else np.asarray(compression, float)
    e = c / 30.0
    stress = scale * 7.0 * e * (1 + 3 * e ** 2)               # kPa, stiffening
    load = stress * AREA_MM2 * 1e-3                          # N
    rows = [f"{0.1 * i:.3f},{c[i]:.6f},{load[i]:.6f},{-e[i]:.6f},{-stress[i] * stress_factor:.6f},"
            f"{np.log(max(1 - e[i], 1e-6)):.6f},{-stress[i] * (1 - e[i]):.6f}" for i in range(len(c))]
    lines = [h.format(name=path.stem) for h in (HEADER if header is None else header)] + [columns] + rows
    path.write_text("\n".join(lines) + "\n")
    return path
