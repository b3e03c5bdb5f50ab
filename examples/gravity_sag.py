"""A hemispherical "breast" hanging under gravity (prone), base fixed at the chest wall.

Solves large-deformation nearly incompressible neo-Hookean elasticity with
itkbiomech's Newton solver, writes the result to VTU (open it in ParaView or
3D Slicer, coordinates in mm) and renders the reference and deformed shapes
offscreen to PNG with pyvista.

Run:  python examples/gravity_sag.py --out out/gravity_sag
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np

from itkbiomech import Gravity, NeoHookean, Problem, fixed, solve
from itkbiomech.mesh import hemisphere_mesh, write_mesh
from itkbiomech.results import to_pyvista


def run(out_dir, *, radius_mm=60.0, n=12, c1=150.0, density=1000.0, render=True, progress=True):
    """Solve the sag problem; return (solution, paths written)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    mesh = hemisphere_mesh(radius_mm * 1e-3, n)                 # base at z = 0, tissue below
    problem = Problem(mesh, NeoHookean(c1=c1, density=density),
                      constraints=[fixed("base")],               # chest wall
                      loads=[Gravity((0.0, 0.0, -9.81))])        # prone: gravity pulls away from the wall
    sol = solve(problem, n_steps=4, progress=progress)
    u = sol.displacement
    mag_mm = np.linalg.norm(u, axis=1) * 1e3
    vtu = out / "gravity_sag.vtu"
    write_mesh(vtu, mesh, displacement=u, point_data={"displacement_magnitude_mm": mag_mm})
    paths = {"vtu": vtu}
    if render:
        paths["png"] = render_sag(mesh, sol, out / "gravity_sag.png")
    return sol, paths


def render_sag(mesh, sol, png_path):
    """Reference (wireframe) and deformed (coloured by |u| in mm) side by side, offscreen."""
    os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
    import pyvista as pv

    pv.OFF_SCREEN = True
    ref = to_pyvista(mesh)
    dfm = to_pyvista(mesh, sol.positions)
    dfm.point_data["displacement (mm)"] = np.linalg.norm(sol.displacement, axis=1) * 1e3
    pl = pv.Plotter(off_screen=True, window_size=(1000, 700))
    pl.add_mesh(ref, style="wireframe", color="grey", opacity=0.35, label="reference")
    pl.add_mesh(dfm, scalars="displacement (mm)", cmap="viridis", show_edges=True, label="deformed")
    pl.add_text("Gravity sag, C1 = %.0f Pa: max displacement %.1f mm"
                % (sol.problem.material_map()[mesh.tissue_labels[0]].c1,
                   dfm.point_data["displacement (mm)"].max()), font_size=12)
    pl.view_xz()
    pl.camera.elevation = 10
    pl.screenshot(str(png_path))
    pl.close()
    return Path(png_path)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="out/gravity_sag", help="output folder")
    ap.add_argument("--n", type=int, default=12, help="elements across the diameter")
    ap.add_argument("--c1", type=float, default=150.0, help="neo-Hookean C1 in Pa")
    ap.add_argument("--radius", type=float, default=60.0, help="hemisphere radius in mm")
    ap.add_argument("--no-render", action="store_true", help="skip the PNG")
    args = ap.parse_args(argv)
    sol, paths = run(args.out, radius_mm=args.radius, n=args.n, c1=args.c1, render=not args.no_render)
    d = np.linalg.norm(sol.displacement, axis=1) * 1e3
    print(f"max displacement {d.max():.2f} mm, Newton iterations per step {sol.newton_iterations}")
    for k, p in paths.items():
        print(f"wrote {k}: {p}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
