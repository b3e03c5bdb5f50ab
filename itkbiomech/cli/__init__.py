"""Command line: ``itkbiomech {demo,phantom,diagnose,register,verify,validate,bench} ...`` (also ``python -m itkbiomech``).

One module per command, each with ``NAME``, ``HELP``, ``add_arguments(parser)``
and ``run(args) -> int`` (the exit status); :data:`COMMANDS` is the registry
the parser is built from. Exit status: 0 done (for ``verify``, every case
passed), 2 bad input (a study, option or file that cannot be used, with its
message), 3 a simulation or registration that failed (with the value, step or
the end of elastix's log), 1 a failed verification case or a defect of
itkbiomech (its traceback, and a request to report it).
"""

from __future__ import annotations

import argparse
import logging
import sys

from . import bench, demo, diagnose, phantom, register, validate, verify

__all__ = ["COMMANDS", "build_parser", "main"]

#: The commands, in the order ``--help`` lists them.
COMMANDS = (demo, phantom, diagnose, register, verify, validate, bench)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="itkbiomech", description=__doc__.split("\n\n")[0])
    p.add_argument("-v", "--verbose", action="count", default=0,
                   help="log each load step (-v) or every Newton iteration with its residual (-vv)")
    sub = p.add_subparsers(dest="command", required=True)
    for command in COMMANDS:
        q = sub.add_parser(command.NAME, help=command.HELP)
        command.add_arguments(q)
        q.set_defaults(func=command.run)
    return p


def main(argv=None) -> int:
    """Run one command; returns its exit status (see :mod:`itkbiomech.cli.common`: 0, 1, 2 or 3)."""
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:               # argparse: --help (0) or a bad option (2), message printed
        return int(exc.code or 0)
    level = {0: logging.WARNING, 1: logging.INFO}.get(args.verbose, logging.DEBUG)
    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s", stream=sys.stderr)
    logging.getLogger("itkbiomech").setLevel(level)
    return int(args.func(args) or 0)
