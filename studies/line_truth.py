"""The checked reader of ``truth.csv`` of ``sortcal simulate-stream`` (the lumps' true top
centres), as every other CSV reader: UTF-8 (BOM, quotes, CRLF), each cell parsed by the number
grammar, a bad cell an :class:`calib.errors.InputError` naming the file, row and column."""
from __future__ import annotations

from pathlib import Path

from calib.errors import InputError

LUMP_COLUMNS = ("lump", "encoder", "x_belt", "y_belt", "height_mm", "class")


def read_lumps(path: str, bits: int, signed: bool) -> dict:
    """Columns of ``truth.csv``: ``lump`` numbered 0, 1, … in row order (a stream's ``truth_id``
    is that number), ``encoder`` a reading of the ``bits``-bit counter, ``x_belt``, ``y_belt``
    finite, ``height_mm`` finite and ≥ 0, ``class`` any text."""
    from calib.session import check_header, decode_csv, encoder_range, read_bytes
    table = decode_csv(read_bytes(Path(path)), path)
    header = [h.strip() for h in table[0]] if table else []
    check_header(header, path, LUMP_COLUMNS)
    missing = [c for c in LUMP_COLUMNS if c not in header]
    if missing:
        raise InputError(f"missing column(s) {', '.join(missing)}", source=path, field=missing[0])
    col = {n: header.index(n) for n in LUMP_COLUMNS}
    lo, hi = encoder_range(bits, signed)
    out = {n: [] for n in LUMP_COLUMNS}
    rows = []
    for row, fields in enumerate(table[1:], start=1):
        if not any(f.strip() for f in fields):
            continue
        if len(fields) != len(header):
            raise InputError(f"expected {len(header)} fields (the header's), got {len(fields)}",
                             source=path, row=row)
        cells = {n: fields[i].strip() for n, i in col.items()}
        _lump_row(cells, len(out["lump"]), (lo, hi), out, _Cell(path, row))
        rows.append(row)
    if not out["lump"]:
        raise InputError("no lumps (a header and one row per lump)", source=path)
    _heights_not_metres(out["height_mm"], rows, path)
    return out


def _heights_not_metres(heights: list, rows: list, path: str) -> None:
    """True heights in metres: every sorted lump judged against a lump flat on the belt."""
    from calib.session import heights_in_metres, metres_height_reason
    k = heights_in_metres(heights, distinct=2)
    if k is not None:
        raise InputError(metres_height_reason(heights[k]), source=path, row=rows[k],
                         field="height_mm")


class _Cell:
    """Where a cell is: the file and data row (errors name them and the column)."""

    def __init__(self, path: str, row: int):
        self.path, self.row = path, row

    def error(self, name: str, message: str) -> InputError:
        return InputError(message, source=self.path, row=self.row, field=name)


def _lump_row(cells: dict, expected: int, counter: tuple, out: dict, where: _Cell) -> None:
    lump = _integer(cells["lump"], "lump", where)
    if lump != expected:
        raise where.error("lump", f"expected lump {expected}, got {lump}: lumps are numbered 0, "
                                  "1, 2, … in row order (a stream's truth_id refers to them)")
    reading = _integer(cells["encoder"], "encoder", where)
    if not counter[0] <= reading < counter[1]:
        raise where.error("encoder", f"reading {reading} outside the counter's range "
                                     f"[{counter[0]}, {counter[1]})")
    height = _number(cells["height_mm"], "height_mm", where)
    if height < 0:
        raise where.error("height_mm", f"{height:g} mm: a lump's top is not below the belt")
    out["lump"].append(lump)
    out["encoder"].append(reading)
    out["x_belt"].append(_number(cells["x_belt"], "x_belt", where))
    out["y_belt"].append(_number(cells["y_belt"], "y_belt", where))
    out["height_mm"].append(height)
    out["class"].append(cells["class"])


def _number(text: str, name: str, where: _Cell) -> float:
    from calib.number_text import finite_float
    from calib.session import short_repr
    value = finite_float(text)
    if value is None:
        raise where.error(name, f"expected a finite number, got {short_repr(text)}")
    return value


def _integer(text: str, name: str, where: _Cell) -> int:
    from calib.number_text import is_ascii_integer
    from calib.session import short_repr
    if not (is_ascii_integer(text) and len(text.lstrip("+-")) <= 20):
        raise where.error(name, f"expected an integer, got {short_repr(text)}")
    return int(text)
