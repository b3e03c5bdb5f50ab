"""``itkbiomech demo``, the main job: a phantom study with a hidden effect, its diagnosis and the report."""

from __future__ import annotations

import json
from pathlib import Path

from ..diagnosis import diagnose
from ..studies.phantoms import EFFECTS, SIZES, PhantomSpec, generate_phantom
from .common import (
    add_diagnosis_options,
    count,
    diagnosis_settings,
    output_folder,
    print_outcome,
    progress,
    report_errors,
)
from .phantom import add_phantom_options

NAME = "demo"
HELP = "the main job: generate a phantom study with a hidden effect, diagnose it, write the report"


def add_arguments(d) -> None:
    d.add_argument("--out", default="itkbiomech-demo", help="output folder (default ./itkbiomech-demo)")
    d.add_argument("--size", choices=sorted(SIZES), default="small")
    d.add_argument("--effect", default="plate_pose",
                   help=f"the hidden effect: one of {', '.join(EFFECTS)} or several joined by '+'")
    d.add_argument("--seed", type=count(0), default=3, help="picks the anatomy and the effect size (default 3)")
    add_phantom_options(d, truth=None)
    add_diagnosis_options(d)


def run(args) -> int:
    out = Path(args.out)
    study_dir = out / "study"
    what = {"compression": "compression phantom", "chest-wall": "prone-to-supine phantom"}.get(args.kind, args.kind)
    if args.anatomy == "breast-ct":
        what += " of the real breast CT"
    print(f"itkbiomech demo: a {args.size} {what} with a hidden effect (seed {args.seed}); the "
          "diagnosis does not know which. Study in", study_dir, flush=True)

    if args.size == "small" and not args.max_causes:
        # one rung keeps the default demo inside 10 minutes on 2 cores; the
        # full size (and `diagnose`) climb the ladder while the gain holds
        args.max_causes = 1

    def demonstrate():
        output_folder(out, kind="demo")
        if (study_dir / "study.toml").exists() or (out / "diagnosis" / "summary.json").exists():
            print(f"replacing the previous demo in {out}", flush=True)
        # the compression twin's truth shares no set-up code with the model; the chest-wall kind's keeps
        # the model's (its tied wall on the independent path is not yet measured)
        truth = args.truth or ("independent" if args.kind == "compression" else "model")
        spec = PhantomSpec(kind=args.kind, effect=args.effect, seed=args.seed, size=args.size, anatomy=args.anatomy,
                           level=args.level, data_dir=args.data, texture=args.texture,
                           plate_force=args.plate_force, truth=truth)
        # the demo owns its two sub-folders: a second demo replaces the first, never mixes with it
        generate_phantom(study_dir, spec, progress=progress, replace=True)
        d = diagnose(study_dir, out / "diagnosis", settings=diagnosis_settings(args),
                     scheduler=args.scheduler or "local", progress=progress, n_workers=args.workers, replace=True)
        print_outcome(d)
        truth = json.loads((study_dir / "truth" / "truth.json").read_text())
        print(f"hidden effect (from {study_dir / 'truth' / 'truth.json'}): {'+'.join(truth['effects'])} "
              f"{truth['parameters']}")
        return 0
    return report_errors(demonstrate)
