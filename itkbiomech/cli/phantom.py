"""``itkbiomech phantom``: write a digital-phantom study folder with a hidden effect."""

from __future__ import annotations

from ..studies.phantoms import ANATOMIES, EFFECTS, SIZES, TEXTURE, PhantomSpec, generate_phantom
from ..studies.truth import TRUTH_METHODS
from .common import count, output_folder, progress, report_errors

NAME = "phantom"
HELP = "write a digital-phantom study folder with a hidden effect"


def add_phantom_options(q, *, truth: str | None = "model") -> None:
    """The options that pick a phantom (``phantom`` and ``demo``); ``truth``: the default truth method
    (None: ``demo``'s, independent for the compression kind, the model's for the chest-wall kind)."""
    q.add_argument("--kind", default="compression",
                   help="compression (the phantom in the compression device) or chest-wall (prone to supine)")
    q.add_argument("--anatomy", choices=ANATOMIES, default="parametric",
                   help="the breast: the analytic half-ellipsoid (default) or, for the chest-wall kind, the "
                        "real prone breast CT of shared/data/breast_ct_compression")
    q.add_argument("--level", type=int, choices=range(1, 6), metavar="1-5",
                   help="compression kind: every target at the thesis' compression level 1-5 (AP 24, 29, 34, "
                        "37, 46 %%; CC 27, 32, 37, 39, 49 %%) instead of the size's default (small: CC 32 %%; "
                        "full: AP 37 %%, CC 49 %%)")
    q.add_argument("--no-plate-force", dest="plate_force", action="store_false",
                   help="compression kind: leave the top plates' measured force out of study.toml")
    q.add_argument("--texture", type=float, default=TEXTURE,
                   help=f"relative amplitude of the tissue texture (default {TEXTURE:g}; lower: a more homogeneous "
                        "body, like the thesis' gel phantom)")
    q.add_argument("--truth", choices=TRUTH_METHODS, default=truth,
                   help=f"how the hidden truth is solved (default "
                        f"{truth or 'independent for the compression kind, model for the chest-wall kind'}): 'model' "
                        "(the model's own mesher, problem "
                        "builder and contact on a finer hexahedral mesh) or 'independent' (quadratic tetrahedra on "
                        "a conforming mesh, augmented-Lagrangian plates, the set-up read from study.toml: a set-up "
                        "bug of the model shows instead of cancelling out; plane chest walls only)")
    q.add_argument("--data", help="the breast_ct_compression folder for --anatomy breast-ct (default "
                                  "../shared/data/breast_ct_compression beside the checkout, or "
                                  "$ITKBIOMECH_SHARED_DATA/breast_ct_compression)")


def add_arguments(ph) -> None:
    add_phantom_options(ph)
    ph.add_argument("--effect", default="none", help=f"one of {', '.join(EFFECTS)}, or several joined by '+'")
    ph.add_argument("--seed", type=count(0), default=0, help="picks the anatomy and the effect's size and location")
    ph.add_argument("--size", choices=sorted(SIZES), default="small")
    ph.add_argument("--wall", default="plane",
                    help="chest-wall kind: the plane x = 0 (default) or 'ribs', a curved rib surface "
                         "written as chest_wall.vtk")
    ph.add_argument("--out", required=True, help="the study folder to write")
    ph.add_argument("--force", action="store_true", help="replace a study already in --out")


def run(args) -> int:
    def write():
        spec = PhantomSpec(kind=args.kind, effect=args.effect, seed=args.seed, size=args.size, wall=args.wall,
                           anatomy=args.anatomy, level=args.level, data_dir=args.data, texture=args.texture,
                           plate_force=args.plate_force, truth=args.truth)
        out = output_folder(args.out, kind="study")
        generate_phantom(out, spec, progress=progress, replace=args.force)
        print(f"study folder written to {args.out} (truth in {args.out}/truth/truth.json)")
        return 0
    return report_errors(write)
