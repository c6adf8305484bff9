"""The range of every numeric command-line option, declared with the option.

A command declares a table of ``dest -> (lowest, highest)`` for its parser with
:func:`declare_ranges`: each option's argparse ``type`` becomes :func:`ranged`, and its
``--help`` shows the range. The type reads the value by the number grammar
(:mod:`calib.number_text`) and carries its range; :func:`check_number_options` (run by
``calib.cli.main`` before any work) refuses a value outside it naming the option, exit 2 — so
the range lives in one place, and the same message and ``--json`` error object come out of
every subcommand. Ranges are closed: an open end at 0 would take 1e-300 (a frame rate of
1e-300 fps is no frame rate), so each option says the smallest value it can use. No option
takes 1e300 or 2**63 (``tests/test_option_ranges.py`` walks the parser: a new numeric option
without a range fails it).
"""
from __future__ import annotations

import argparse
import math

from calib.errors import InputError
from calib.number_text import option_float, option_int

SEED_RANGE = (0, 2**32 - 1)        # numpy's seeds (-1 was a ValueError traceback)


def ranged(kind, lowest: float, highest: float):
    """An argparse type: a ``kind`` (``float`` or ``int``) of the grammar, in [lowest, highest]
    (checked by :func:`check_number_options`, naming the option)."""
    read = {float: option_float, int: option_int}[kind]

    def parse(text: str):
        return read(text)
    parse.__name__ = kind.__name__          # argparse: "invalid float value"; the checks' key
    parse.bounds = (lowest, highest)
    return parse


def declare_ranges(parser: argparse.ArgumentParser, ranges: dict) -> None:
    """Give each option of ``parser`` whose dest is in ``ranges`` its range (its ``type``,
    ``float`` or ``int``, becomes :func:`ranged`)."""
    actions = {a.dest: a for a in parser._actions}
    for dest, (lo, hi) in ranges.items():
        action = actions[dest]
        kind = {"float": float, "int": int}[getattr(action.type, "__name__", "")]
        action.type = ranged(kind, lo, hi)
        if action.help != argparse.SUPPRESS:
            action.help = f"{action.help or ''} [{range_text(action)}]".lstrip()


def range_text(action) -> str:
    """``0.1 … 1000``: the declared range as ``--help`` and docs/spec.md show it."""
    lo, hi = bounds_of(action)
    return f"{_shown(lo)} … {_shown(hi)}"


def bounds_of(action) -> tuple | None:
    """The declared range of a numeric option, or None."""
    return getattr(action.type, "bounds", None)


def check_number_options(actions, args) -> None:
    """Every numeric option given (or defaulted) is finite and inside its declared range:
    InputError naming the option otherwise."""
    for action in actions:
        if getattr(action.type, "__name__", "") not in ("float", "int") or not action.option_strings:
            continue
        value = getattr(args, action.dest, None)
        option = action.option_strings[-1]
        for v in value if isinstance(value, (list, tuple)) else [value]:
            if not isinstance(v, (int, float)) or isinstance(v, bool):
                continue
            if isinstance(v, float) and not math.isfinite(v):
                raise InputError(f"expected a finite number, got {v}", field=option)
            bounds = bounds_of(action)
            if bounds is not None and not bounds[0] <= v <= bounds[1]:
                raise InputError(f"{_shown(v)} outside the plausible range [{_shown(bounds[0])}, "
                                 f"{_shown(bounds[1])}]", field=option)


def _shown(x) -> str:
    return str(x) if isinstance(x, int) else f"{x:g}"


def range_table(parser: argparse.ArgumentParser) -> str:
    """The markdown table of docs/spec.md §5.1: every numeric option's declared range."""
    rows = {}

    def walk(p, words):
        for a in p._actions:
            if isinstance(a, argparse._SubParsersAction):
                for name, child in a.choices.items():
                    walk(child, words + [name])
            elif a.option_strings and bounds_of(a) is not None:
                rows.setdefault(" ".join(words), []).append(
                    f"`{a.option_strings[-1]}` {range_text(a)}")
    walk(parser, [])
    lines = ["| command | options and their ranges (both ends included) |", "|---|---|"]
    lines += [f"| `{cmd}` | {', '.join(opts)} |" for cmd, opts in rows.items()]
    return "\n".join(lines)
