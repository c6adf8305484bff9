"""Checks of the line's command-line inputs (``sortcal run``, ``sortcal controller-sim``),
before any socket is opened: certificate folders, HTTP ports, the true belt's CSV file.

Each check raises :class:`calib.errors.InputError` naming the option (or file), the CSV row and
the column, so that a mistyped option is exit status 2 instead of a traceback from deep inside
the link, or a silent run on a value nothing can use.
"""
from __future__ import annotations

import math
import re
from pathlib import Path

from calib.errors import InputError

CLIENT_PKI = ("client.pem", "client-key.pem", "server.pem")      # the sorter's side
SERVER_PKI = ("server.pem", "server-key.pem", "trusted")          # the controller's side
_INTEGER = re.compile(r"[+-]?[0-9]+")                             # ASCII digits only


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
    """``HOST:PORT`` with PORT an integer 0–65535 (other forms are left to the server)."""
    _, sep, port = hostport.rpartition(":")
    if sep and port.isdigit() and int(port) > 65535:
        raise InputError(f"port {port} outside 0–65535", field=option)


def check_positive(value, option: str, highest: float = math.inf) -> None:
    """A finite number in (0, ``highest``]."""
    if value is not None and not (0 < value <= highest and math.isfinite(value)):
        raise InputError(f"must be a finite number in (0, {highest:g}], got {value!r}",
                         field=option)


def check_belt_csv(path: str) -> None:
    """``belt.csv`` of ``simulate-stream``: header with ``t_s`` and ``encoder``, two or more
    rows, ``t_s`` finite and increasing, ``encoder`` an integer reading."""
    from calib.number_text import parse_float
    from calib.session import decode_csv, read_bytes
    rows = decode_csv(read_bytes(Path(path)), path)
    header = [h.strip() for h in rows[0]] if rows else []
    for name in ("t_s", "encoder"):
        if name not in header:
            raise InputError(f"no {name!r} column (a belt table: t_s, travel_mm, encoder)",
                             source=path, field=name)
    col = {n: header.index(n) for n in ("t_s", "encoder")}
    last = -math.inf
    data = [r for r in rows[1:] if any(f.strip() for f in r)]
    for row, fields in enumerate(data, start=1):
        cells = {n: fields[i].strip() if i < len(fields) else "" for n, i in col.items()}
        try:
            t = parse_float(cells["t_s"])
        except ValueError:
            raise InputError(f"expected a number, got {cells['t_s']!r}", source=path, row=row,
                             field="t_s") from None
        if not math.isfinite(t) or t <= last:
            raise InputError(f"{cells['t_s']!r}: times must be finite and increasing",
                             source=path, row=row, field="t_s")
        last = t
        if "travel_mm" in header:
            i = header.index("travel_mm")
            travel = fields[i].strip() if i < len(fields) else ""
            try:
                ok = math.isfinite(parse_float(travel))
            except ValueError:
                ok = False
            if not ok:
                raise InputError(f"expected a finite number, got {travel!r}", source=path,
                                 row=row, field="travel_mm")
        if not (_INTEGER.fullmatch(cells["encoder"]) and len(cells["encoder"]) <= 20):
            raise InputError(f"expected an integer reading, got {cells['encoder']!r}",
                             source=path, row=row, field="encoder")
    if len(data) < 2:
        raise InputError("the belt needs two or more rows", source=path)
