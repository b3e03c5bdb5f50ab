"""Results tables of the docs/ pages, generated from the diagnoses' JSON (never retyped).

    # keep a diagnosis as a record (the numbers a table needs, with the command and commit)
    python docs/tables.py record itkbiomech-demo/diagnosis --truth itkbiomech-demo/study/truth/truth.json \
        --command "itkbiomech demo" --version $(git rev-parse --short HEAD) --out docs/data/demo-small.json

    # keep the record of a validate-silicone run
    python docs/tables.py silicone silicone.json --command "itkbiomech validate silicone --json" \
        --version $(git rev-parse --short HEAD) --out docs/data/silicone.json

    # keep the record of a validate-prone-supine run, and draw its figures from the record
    python docs/tables.py prone-supine prone-supine.json --command "itkbiomech validate prone-supine --json" \
        --version $(git rev-parse --short HEAD) --out docs/data/prone-supine.json --figures docs/figures

    # keep the record of a validate-digibreast run, and draw its figures from the run's images.npz
    python docs/tables.py digibreast digibreast.json --images db/images.npz --figures docs/figures \
        --command "itkbiomech validate digibreast --report db/ --json" --version $(git rev-parse --short HEAD) \
        --out docs/data/digibreast.json

    # keep the record of an `itkbiomech register` folder, and of the X-ray pose example's --json
    python docs/tables.py register demo/register --name "compression (demo)" \
        --command "itkbiomech register ..." --version $(git rev-parse --short HEAD) --out docs/data/register-demo.json
    python docs/tables.py pose pose.json --command "python examples/mri_to_mammogram.py --json pose.json" \
        --version $(git rev-parse --short HEAD) --out docs/data/pose-estimation.json

    # print the table of some records, or rewrite the tables of a page in place
    python docs/tables.py render docs/data/demo-small.json
    python docs/tables.py update docs/diagnosis.md

``update`` rewrites every block of a page that lies between
``<!-- table: a.json b.json -->`` and ``<!-- /table -->`` (paths relative to
``docs/data``; ``<!-- table: orders a.json b.json -->`` gives the registration
ladders' orders instead of their measures) with the table of those records; ``tests/report/test_tables.py``
checks that the committed pages are what ``update`` would write.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

from itkbiomech.report.tables import (
    diagnosis_record,
    diagnosis_table,
    digibreast_record,
    digibreast_table,
    ladder_orders_table,
    ladder_record,
    ladder_table,
    pose_table,
    prone_supine_record,
    prone_supine_table,
    silicone_record,
    silicone_table,
)

DATA = Path(__file__).resolve().parent / "data"
BLOCK = re.compile(r"(<!-- table: (?P<files>[^>]*?) -->\n)(?P<body>.*?)(<!-- /table -->)", re.S)


def render_block(files: str) -> str:
    """The table of the records named in a block's opening marker."""
    records = [json.loads((DATA / f).read_text()) for f in files.split() if f != "orders"]
    return render_records(records, orders=files.split()[0] == "orders")


def render_records(records: list, *, orders: bool = False) -> str:
    """The table of some records, by their kind (``orders``: the registration ladders' orders)."""
    if len(records) == 1 and records[0].get("kind") == "silicone":
        return silicone_table(records[0]) + "\n"
    if len(records) == 1 and records[0].get("kind") == "prone-supine":
        return prone_supine_table(records[0]) + "\n"
    if len(records) == 1 and records[0].get("kind") == "digibreast":
        return digibreast_table(records[0]) + "\n"
    if len(records) == 1 and records[0].get("kind") == "pose-estimation":
        return pose_table(records[0]) + "\n"
    if records and all(r.get("kind") == "register" for r in records):
        return (ladder_orders_table(records) if orders else ladder_table(records)) + "\n"
    return diagnosis_table(records) + "\n"


def updated(text: str) -> str:
    """A page with every table block regenerated from its records."""
    return BLOCK.sub(lambda m: m.group(1) + render_block(m.group("files")) + m.group(4), text)


def _record_parser(sub, name: str, help: str, source: str):
    """A sub-command that keeps a record: its input, and the command, commit and file of the record."""
    q = sub.add_parser(name, help=help)
    q.add_argument(source)
    q.add_argument("--command", default="")
    q.add_argument("--version", default="")
    q.add_argument("--out", required=True)
    return q


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="what", required=True)
    rec = _record_parser(sub, "record", "extract a record from a diagnosis folder (summary.json)", "diagnosis")
    rec.add_argument("--truth", help="the phantom's truth.json")
    sil = _record_parser(sub, "silicone", "extract the record of a `validate silicone --json` output", "validation")
    sil.add_argument("--reports", help="the --reports folder of the run (its FE checks join the record)")
    ps = _record_parser(sub, "prone-supine", "extract the record of a `validate prone-supine --json` output",
                        "validation")
    ps.add_argument("--figures", help="draw the record's figures here (prone-supine-*.png)")
    db = _record_parser(sub, "digibreast", "extract the record of a `validate digibreast --json` output",
                        "validation")
    db.add_argument("--images", help="the run's images.npz (its --report folder): the figures are drawn from it")
    db.add_argument("--figures", help="draw the figures here (digibreast-*.png)")
    reg = _record_parser(sub, "register", "extract the record of an `itkbiomech register` folder (summary.json)",
                         "ladder")
    reg.add_argument("--name", required=True, help="the twin's name in the table")
    _record_parser(sub, "pose", "keep the JSON of examples/mri_to_mammogram.py --json as a record", "result")
    ren = sub.add_parser("render", help="print the table of records")
    ren.add_argument("records", nargs="+")
    upd = sub.add_parser("update", help="regenerate the table blocks of pages in place")
    upd.add_argument("pages", nargs="+")
    args = ap.parse_args(argv)
    if args.what == "record":
        summary = json.loads((Path(args.diagnosis) / "summary.json").read_text())
        truth = json.loads(Path(args.truth).read_text()) if args.truth else None
        record = diagnosis_record(summary, truth, command=args.command, version=args.version)
        Path(args.out).write_text(json.dumps(record, indent=2) + "\n")
    elif args.what == "silicone":
        out = json.loads(Path(args.validation).read_text())
        if args.reports:          # the FE checks of the phantoms' reports
            for r in out["phantoms"]:
                f = Path(args.reports) / r["name"] / "summary.json"
                if f.is_file() and "fe_checks" not in r:
                    r["fe_checks"] = json.loads(f.read_text()).get("fe_checks")
        record = silicone_record(out, command=args.command, version=args.version)
        Path(args.out).write_text(json.dumps(record, indent=2) + "\n")
    elif args.what == "prone-supine":
        record = prone_supine_record(json.loads(Path(args.validation).read_text()), command=args.command,
                                     version=args.version)
        Path(args.out).write_text(json.dumps(record, indent=1) + "\n")
        if args.figures:
            from itkbiomech.population.report import population_figures

            population_figures(record, args.figures, prefix="prone-supine-")
    elif args.what == "digibreast":
        record = digibreast_record(json.loads(Path(args.validation).read_text()), command=args.command,
                                   version=args.version)
        Path(args.out).write_text(json.dumps(record, indent=1) + "\n")
        if args.figures and args.images:
            import shutil
            import tempfile

            import numpy as np

            from itkbiomech.mammogram.report import mammogram_figures

            with tempfile.TemporaryDirectory() as tmp:
                for f in mammogram_figures(dict(np.load(args.images)), tmp, title=f"DigiBreast at {args.version}"):
                    shutil.copy(f, Path(args.figures) / f"digibreast-{Path(f).name}")
    elif args.what == "register":
        summary = json.loads((Path(args.ladder) / "summary.json").read_text())
        record = ladder_record(summary, name=args.name, command=args.command, version=args.version)
        Path(args.out).write_text(json.dumps(record, indent=1) + "\n")
    elif args.what == "pose":
        record = {**json.loads(Path(args.result).read_text()), "command": args.command, "version": args.version}
        Path(args.out).write_text(json.dumps(record, indent=1) + "\n")
    elif args.what == "render":
        print(render_records([json.loads(Path(f).read_text()) for f in args.records]), end="")
    else:
        for page in args.pages:
            p = Path(page)
            p.write_text(updated(p.read_text()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
