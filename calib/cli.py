"""The ``sortcal`` command line.

Each subcommand lives with the package that does the work; this module only wires them up.
A command module exposes ``add_parser(subparsers)`` which registers one subcommand and sets
``func`` to a callable ``func(args) -> int`` (the exit status). Heavy imports happen inside
``func`` so that ``sortcal --help`` stays fast.

Errors in the user's input are raised as :class:`calib.errors.InputError` and turned into a
message on stderr with exit status 2.
"""
from __future__ import annotations

import argparse
import importlib
import sys

from calib.errors import InputError

# module paths that provide ``add_parser``; order = order in ``--help``
COMMAND_MODULES = [
    "calib.commands",        # check, calibrate, predict
    "studies.commands",      # simulate, study ...
    "calib.uncertainty_cli",  # uncertainty
    "runtime.cli",           # replay
    "studies.stream_cli",    # simulate-stream
    "perception.cli",        # detect
    "calib.commission.cli",  # commission next, commission serve
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="sortcal",
        description="Calibrate and run vision-guided conveyor-tracking Delta robots.")
    from calib import __version__
    parser.add_argument("--version", action="version", version=f"sortcal {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:  # a package still being built is simply absent
            if exc.name == name:
                continue
            raise
        module.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except InputError as exc:
        print(f"sortcal {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
