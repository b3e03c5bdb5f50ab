"""A breast-shaped phantom compressed between plates, from its unloaded state.

The thesis' phantom experiment (chapter 3): a 12 cm x 10 cm x 9 cm
half-ellipsoid imaged while resting on the bottom plate under gravity. Its
stress-free (unloaded) state is computed first, *with* the bottom-plate
contact in the inverse step (the thesis had to fix those nodes instead);
then gravity acts again, and the top plate rotates down about a pivot 280 mm
from the front to 46 % compression, once with frictional plates (mu = 0.95,
CT = 29 kPa/m, CN = 50 MPa/m; the thesis' unlubricated AP set-up) and once
frictionless. Writes VTU files (mm) with the contact pressure and a PNG.

Run:  python examples/phantom_compression.py --out out/phantom_compression
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path

import numpy as np

from itkbiomech import Contact, Frictional, Frictionless, Gravity, NeoHookean, Problem, RigidPlate, fixed
from itkbiomech.mechanics.inverse import reload, unloaded_reference
from itkbiomech.mesh import hemisphere_mesh, write_mesh
from itkbiomech.results import to_pyvista

SEMI_AXES = (0.06, 0.05, 0.09)      # m: 12 cm long, 10 cm wide, 9 cm high
PIVOT_DISTANCE = 0.28               # m from the front of the phantom
CN, CT, MU = 50e6, 29e3, 0.95       # Pa/m, Pa/m, -


def phantom_mesh(n):
    """Half-ellipsoid on z = 0 (node set ``base``, surfaces ``base`` and ``dome``)."""
    m = hemisphere_mesh(1.0, n, dome="up")
    return m.with_nodes(m.nodes * np.array(SEMI_AXES))


def supports(mesh):
    """Hold the base centre in x, y and a base node on the x axis in y: stops the
    phantom sliding off, as the thesis' few fixed nodes did."""
    base = mesh.node_set("base")
    xb = mesh.nodes[base]
    centre = base[np.argmin(np.linalg.norm(xb[:, :2], axis=1))]
    on_axis = base[np.argmin(np.abs(xb[:, 1]) + np.abs(xb[:, 0] - 0.5 * SEMI_AXES[0]))]
    return [fixed([centre], "xy"), fixed([on_axis], "y")]


def run(out_dir, *, n=8, c1=1070.0, compression=0.46, render=True, progress=True):
    """Unloaded state, then gravity and plate compression, frictional and frictionless.

    Returns a dict with the unloaded state and the two compressed solutions.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    imaged = phantom_mesh(n)                   # the shape seen on the plate, loaded by gravity
    mat = NeoHookean(c1=c1, density=1000.0)    # joint AP+CC fit of the thesis: C1 = 1.07 kPa
    gravity = Gravity((0.0, 0.0, -9.81))
    bottom_plate = RigidPlate((0.0, 0.0, 0.0), (0.0, 0.0, 1.0))
    bottom = Contact(bottom_plate, Frictional(cn=CN, ct=CT, mu=MU, onset=1e-6), slave="base", name="bottom")
    loaded = Problem(imaged, mat, supports(imaged), [gravity], contacts=[bottom])
    # 0.05 mm: far below the MR voxel (0.68 mm). With a penalty support the
    # iteration stalls near the penalty's own penetration (~0.02 mm here).
    state = unloaded_reference(loaded, tolerance=5e-5, max_iterations=15, progress=progress)

    # without gravity the phantom stands taller than imaged: the top plate
    # starts at the unloaded apex and comes down by `compression` of it
    height = float(state.mesh.nodes[:, 2].max())
    drop = compression * height
    angle = math.atan(drop / PIVOT_DISTANCE)   # front of the phantom at x = 0
    top_plate = RigidPlate((0.0, 0.0, height), (0.0, 0.0, -1.0),
                           pivot=(-PIVOT_DISTANCE, 0.0, height), axis=(0.0, 1.0, 0.0),
                           rotation=angle, ramp=(0.3, 1.0))
    staged_gravity = Gravity((0.0, 0.0, -9.81), ramp=(0.0, 0.3))
    results = {"unloaded": state}
    for name, law in (("frictional", Frictional(cn=CN, ct=CT, mu=MU, onset=1e-6)),
                      ("frictionless", Frictionless(cn=CN, onset=1e-6))):
        contacts = [Contact(bottom_plate, law, slave="base", name="bottom"),
                    Contact(top_plate, law, slave="dome", name="top")]
        sol = reload(state, loads=[staged_gravity], contacts=contacts, n_steps=10, progress=progress)
        results[name] = sol
        pressure = np.zeros(state.mesh.n_nodes)
        status = np.zeros(state.mesh.n_nodes)
        for c in sol.contact.values():
            pressure[c["nodes"]] = np.maximum(pressure[c["nodes"]], c["pressure"])
            status[c["nodes"]] = np.maximum(status[c["nodes"]], c["status"])
        write_mesh(out / f"phantom_{name}.vtu", state.mesh, displacement=sol.displacement,
                   point_data={"contact_pressure_Pa": pressure, "contact_status": status})
        results[f"{name}_pressure"] = pressure
    write_mesh(out / "phantom_unloaded.vtu", state.mesh,
               displacement=imaged.nodes - state.mesh.nodes)
    if render:
        results["png"] = render_pressure(state.mesh, results, out / "phantom_compression.png")
    return results


def render_pressure(mesh, results, png):
    os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
    import pyvista as pv

    pv.OFF_SCREEN = True
    pl = pv.Plotter(off_screen=True, shape=(1, 2), window_size=(1400, 600))
    for k, name in enumerate(("frictional", "frictionless")):
        grid = to_pyvista(mesh, results[name].positions)
        grid.point_data["contact pressure (Pa)"] = results[f"{name}_pressure"]
        pl.subplot(0, k)
        pl.add_mesh(grid, scalars="contact pressure (Pa)", cmap="magma", show_edges=True)
        pl.add_text(f"{name}: 46 % compression", font_size=11)
        pl.view_xz()
        pl.camera.elevation = 25
    pl.screenshot(str(png))
    pl.close()
    return Path(png)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="out/phantom_compression")
    ap.add_argument("--n", type=int, default=8, help="elements across the base")
    ap.add_argument("--no-render", action="store_true")
    args = ap.parse_args(argv)
    res = run(args.out, n=args.n, render=not args.no_render)
    st = res["unloaded"]
    print(f"unloaded state: {len(st.history)} iterations, max error {st.max_error * 1e3:.4f} mm")
    for name in ("frictional", "frictionless"):
        sol = res[name]
        top = sol.contact["top"]
        print(f"{name}: max displacement {np.linalg.norm(sol.displacement, axis=1).max() * 1e3:.1f} mm, "
              f"top-plate contact nodes {(top['status'] > 0).sum()}, "
              f"max pressure {top['pressure'].max():.0f} Pa")
    return 0


if __name__ == "__main__":
    sys.exit(main())
