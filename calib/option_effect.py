"""Options that act only together with another option's value: given without it they were
ignored (``replay --dedup paper --min-hits 3``, ``controller-sim --drop-for 5`` without
``--drop-at``, ``simulate-stream --stop-s 5`` without ``--stop-every-s``), exit 0 as if the
user's setting had been used. Each command declares a table of :class:`Needs`; the check
refuses such an option naming it, exit 2, before any work.

An option counts as given when its value differs from its default (argparse keeps no other
record), so the option repeated at its default value passes.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from calib.errors import InputError


@dataclass(frozen=True)
class Needs:
    dest: str                       # the option that acts only with …
    default: object                 # … (its default: the option left out)
    other: str                      # … this other option's value …
    acts: Callable[[object], bool]  # … when this holds for it,
    needed: str                     # said so: "--dedup paper"


def check_needs(args, table) -> None:
    """InputError naming the first option of ``table`` given where it has no effect."""
    for n in table:
        if getattr(args, n.dest) != n.default and not n.acts(getattr(args, n.other)):
            raise InputError(f"has no effect unless {n.needed}", field=option_name(n.dest))


def option_name(dest: str) -> str:
    return "--" + dest.replace("_", "-")
