"""Argparse types for the benchmarks' options: a bad value is a usage error naming the option
(exit 2) before any cell is built, never a traceback in a worker or a figure of nothing."""
from __future__ import annotations

import argparse
from pathlib import Path


def comma_list(kind, lo: float, hi: float, lo_open: bool = False, hi_open: bool = False):
    """An argparse type: a comma list of ``kind`` (int or float) within [lo, hi] (an end open
    with ``lo_open``/``hi_open``); a bad entry is a usage error naming it (exit 2) before any
    cell is fitted."""
    def parse(text: str) -> list:
        out = []
        for part in text.split(","):
            try:
                v = kind(part)
            except ValueError:
                what = "an integer" if kind is int else "a number"
                raise argparse.ArgumentTypeError(f"{part.strip()!r} is not {what}") from None
            if not ((lo < v if lo_open else lo <= v) and (v < hi if hi_open else v <= hi)):
                ends = f"{'(' if lo_open else '['}{lo:.12g}, {hi:.12g}{')' if hi_open else ']'}"
                raise argparse.ArgumentTypeError(f"{part.strip()} outside {ends}")
            out.append(v)
        return out
    return parse


def one_of(kind, lo: float, hi: float, lo_open: bool = False, hi_open: bool = False):
    """An argparse type: one ``kind`` within the range (as :func:`comma_list`)."""
    many = comma_list(kind, lo, hi, lo_open, hi_open)

    def parse(text: str):
        values = many(text)
        if len(values) != 1:
            raise argparse.ArgumentTypeError(f"one value, got {text!r}")
        return values[0]
    return parse


def names(allowed) -> object:
    """An argparse type: a comma list of names from ``allowed``."""
    def parse(text: str) -> list:
        out = [k.strip() for k in text.split(",") if k.strip()]
        bad = [k for k in out if k not in allowed]
        if bad:
            raise argparse.ArgumentTypeError(f"unknown {bad[0]!r} (one of {', '.join(allowed)})")
        return out
    return parse


def scale(text: str) -> float:
    """A noise scale: one finite number in (0, 100]."""
    return one_of(float, 0.0, 100.0, lo_open=True)(text)


def sweep_parser(doc: str, what: str) -> argparse.ArgumentParser:
    """The options the sweeps share (``stream_sweep``, ``controller_sweep``): ``-o`` folder,
    ``--only`` names (substrings) of ``what``, ``--json`` results, ``--tree`` checkout."""
    ap = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    ap.add_argument("-o", "--out", required=True, type=Path, help="folder for the streams")
    ap.add_argument("--only", nargs="*", help=f"{what} names (substrings)")
    ap.add_argument("--json", type=Path, help="write the results here")
    ap.add_argument("--tree", type=Path, help="run sortcal from this checkout (PYTHONPATH)")
    return ap


def write_results(args, results: dict) -> int:
    """A sweep's end: its results to ``--json`` when asked; 0 (the sweep ran)."""
    import json
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    return 0
