"""Checks of the line's command-line inputs (``sortcal run``, ``sortcal controller-sim``),
before any socket is opened: certificate folders, HTTP ports, the true belt's CSV file.

Each check raises :class:`calib.errors.InputError` naming the option (or file), the CSV row and
the column, so that a mistyped option is exit status 2 instead of a traceback from deep inside
the link, or a silent run on a value nothing can use.
"""
from __future__ import annotations

import math
from pathlib import Path

from calib.errors import InputError
from calib.number_text import is_ascii_integer

CLIENT_PKI = ("client.pem", "client-key.pem", "server.pem")      # the sorter's side
SERVER_PKI = ("server.pem", "server-key.pem", "trusted")          # the controller's side


def check_pki(directory: str, needed: tuple[str, ...], option: str = "--pki") -> None:
    """``directory`` exists and holds ``needed`` (``trusted`` is a folder, the rest files)."""
    d = Path(directory)
    if not d.is_dir():
        raise InputError("not a directory (certificates: "
                         f"{', '.join(needed)}; see runtime.link.certs)", source=directory,
                         field=option)
    missing = [n for n in needed if not ((d / n).is_dir() if n == "trusted" else (d / n).is_file())]
    if missing:
        raise InputError(f"missing {', '.join(missing)} (needs {', '.join(needed)})",
                         source=directory, field=option)


def check_port(hostport: str, option: str) -> None:
    """``HOST:PORT`` or ``[IPV6]:PORT`` with PORT an integer 0–65535, ASCII digits."""
    from runtime.hostport import split_hostport
    try:
        split_hostport(hostport)
    except ValueError as exc:
        raise InputError(str(exc), field=option) from None


def check_belt_csv(path: str, bits: int | None = None, signed: bool = False) -> tuple[list, list]:
    """``belt.csv`` of ``simulate-stream``: header with ``t_s`` and ``encoder``, two or more
    rows, ``t_s`` finite and increasing, ``encoder`` an integer reading (inside the ``bits``-bit
    counter when given). Returns the (t_s, encoder) columns: what the controller then uses, so
    that a file this check passes is the file it reads (BOM, quotes, extra columns)."""
    table = belt_columns(path, bits, signed)
    return table["t_s"], table["encoder"]


def belt_columns(path: str, bits: int | None = None, signed: bool = False,
                 need_travel: bool = False) -> dict:
    """The checked columns of a belt table (:func:`check_belt_csv`): ``t_s``, ``encoder`` and,
    when the file has it (``need_travel``: it must), ``travel_mm`` (finite numbers); ``row``:
    each one's data row (from 1)."""
    from calib.session import check_header, decode_csv, encoder_range, read_bytes
    rows = decode_csv(read_bytes(Path(path)), path)
    header = [h.strip() for h in rows[0]] if rows else []
    check_header(header, path, ("t_s", "encoder", "travel_mm"))
    for name in ("t_s", "encoder") + (("travel_mm",) if need_travel else ()):
        if name not in header:
            raise InputError(f"no {name!r} column (a belt table: t_s, travel_mm, encoder)",
                             source=path, field=name)
    col = {n: header.index(n) for n in ("t_s", "encoder", "travel_mm") if n in header}
    lo, hi = encoder_range(bits, signed) if bits else (-(1 << 63), 1 << 63)
    out = {n: [] for n in col} | {"row": []}
    for row, fields in enumerate(rows[1:], start=1):
        if not any(f.strip() for f in fields):
            continue
        out["row"].append(row)
        cells = {n: fields[i].strip() if i < len(fields) else "" for n, i in col.items()}
        out["t_s"].append(_belt_time(cells["t_s"], out["t_s"][-1] if out["t_s"] else -math.inf,
                                     path, row))
        if "travel_mm" in cells:
            out["travel_mm"].append(_belt_travel(cells["travel_mm"], path, row))
        out["encoder"].append(_belt_reading(cells["encoder"], lo, hi, path, row))
    if len(out["t_s"]) < 2:
        raise InputError("the belt needs two or more rows", source=path)
    return out


def _belt_time(text: str, last: float, path: str, row: int) -> float:
    from calib.number_text import parse_float
    try:
        t = parse_float(text)
    except ValueError:
        raise InputError(f"expected a number, got {text!r}", source=path, row=row,
                         field="t_s") from None
    if not math.isfinite(t) or t <= last:
        raise InputError(f"{text!r}: times must be finite and increasing", source=path, row=row,
                         field="t_s")
    return t


def _belt_travel(text: str, path: str, row: int) -> float:
    from calib.number_text import finite_float
    value = finite_float(text)
    if value is None:
        raise InputError(f"expected a finite number, got {text!r}", source=path, row=row,
                         field="travel_mm")
    return value


def _belt_reading(text: str, lo: int, hi: int, path: str, row: int) -> int:
    if not (is_ascii_integer(text) and len(text) <= 20):
        raise InputError(f"expected an integer reading, got {text!r}", source=path, row=row,
                         field="encoder")
    if not lo <= int(text) < hi:
        raise InputError(f"reading {text} outside the counter's range [{lo}, {hi})", source=path,
                         row=row, field="encoder")
    return int(text)
