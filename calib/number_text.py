"""The number grammar of sortcal's text fields: CSV cells and number lists on the command line
(docs/spec.md §3, "Numbers in text").

ASCII only: an optional sign, digits with an optional decimal point (``5``, ``5.``, ``.5``,
``5.25``), an optional exponent (``1e-3``), or ``nan`` / ``inf`` / ``infinity`` in any case (the
reader then says whether it takes them). Python's ``float`` accepts more, and each of its extras
is a typo in a file: ``1_05`` would read as 105, ``١٠`` (Arabic-Indic digits) as 10, ``0x10`` is
not a float anyway. Surrounding blanks are ignored.
"""
from __future__ import annotations

import math
import re

_UNSIGNED_DECIMAL = r"(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?"
_DECIMAL = re.compile(r"[+-]?" + _UNSIGNED_DECIMAL)
# a command-line word that is a negative number of the grammar, not an option: argparse's own
# test ('^-\d+$|^-\d*\.\d+$') takes `--belt-y -1e9 1e9` for an option '-1e9', and `-inf`
# too (then "expected 2 arguments"; the option's type refuses it by name instead)
NEGATIVE_DECIMAL = re.compile(r"^-(?:" + _UNSIGNED_DECIMAL + "|(?i:nan|inf|infinity))$")
_WORD = re.compile(r"[+-]?(?:nan|inf|infinity)", re.IGNORECASE)
_INTEGER = re.compile(r"[+-]?[0-9]+")
MAX_INTEGER_DIGITS = 30       # far past 64 bits, far below Python's 4,300-digit limit
# the blanks around a number: Python's whitespace but the information separators U+001C–U+001F,
# which ``str.strip`` removes and ``float`` refuses (in a file they are garbage, not blanks)
BLANKS = "".join(chr(c) for c in range(0x3001) if chr(c).isspace() and not 0x1C <= c <= 0x1F)


def parse_float(text: str) -> float:
    """The float a text field holds; ValueError when it is not in the grammar."""
    body = text.strip(BLANKS)
    if _DECIMAL.fullmatch(body) or _WORD.fullmatch(body):
        return float(body)
    raise ValueError(f"not a number: {text!r}")


def finite_float(text: str) -> float | None:
    """The finite float a text field holds, or None when it is not in the grammar or is
    nan / inf (for readers that take finite numbers only and say so in their own words)."""
    try:
        value = parse_float(text)
    except ValueError:
        return None
    return value if math.isfinite(value) else None


def parse_int(text: str) -> int:
    """The integer a text field holds: digits (exactly; OverflowError past
    :data:`MAX_INTEGER_DIGITS`), or a decimal of the grammar
    whose value is a whole number (``1e3``, ``12.0``: other programs write counts so)."""
    body = text.strip(BLANKS)
    if _INTEGER.fullmatch(body):
        if len(body.lstrip("+-")) > MAX_INTEGER_DIGITS:
            raise OverflowError(f"{len(body)} digits: beyond any counter")
        return int(body)
    value = parse_float(body)
    if value != value or value in (float("inf"), float("-inf")) or not value.is_integer():
        raise ValueError(f"not an integer: {text!r}")
    return int(value)


def is_ascii_integer(text: str) -> bool:
    """Whether ``text`` is ASCII digits with an optional sign (``int()`` also reads Unicode
    digits and '_', which in a file or option are typos)."""
    return _INTEGER.fullmatch(text) is not None


def is_finite_json_number(value) -> bool:
    """Whether a parsed JSON value is a number sortcal can use as a finite float: not a bool,
    a float that is finite, or an integer inside the float range (``10**400`` is valid JSON and
    makes ``math.isfinite`` raise OverflowError)."""
    if type(value) is int:
        return abs(value) < 1e308
    return type(value) is float and math.isfinite(value)


def option_float(text: str) -> float:
    """argparse ``type`` for a float option: the grammar above (argparse names the option);
    ``nan`` and the infinities are read, then refused by name (``calib.cli``)."""
    return parse_float(text)


def option_int(text: str) -> int:
    """argparse ``type`` for an integer option: ASCII digits with an optional sign."""
    body = text.strip(BLANKS)
    if not is_ascii_integer(body):
        raise ValueError(f"not an integer: {text!r}")
    return int(body)


option_float.__name__, option_int.__name__ = "float", "int"    # argparse: "invalid float value"
