"""The ``sortcal`` subcommands of ``perception``, one module per command:
:mod:`perception.cli.train` (``train-classifier``), :mod:`perception.cli.detect` (``detect``),
:mod:`perception.cli.intrinsics` (``intrinsics``). Argument definitions only; each command
imports its work (OpenCV, numpy) when it runs.
"""
from __future__ import annotations


def add_parser(subparsers) -> None:
    """Register the perception commands, in their ``sortcal --help`` order."""
    from perception.cli import detect, intrinsics, train

    train.add_parser(subparsers)
    detect.add_parser(subparsers)
    intrinsics.add_parser(subparsers)
