"""Errors for bad input: they name the file, the observation and the field."""
from __future__ import annotations


class InputError(ValueError):
    """Bad input from a user file or the command line (exit status 2 on the CLI).

    ``source`` is the file, ``index`` the observation (0-based), ``row`` a CSV data row (1-based,
    header excluded), ``field`` the key or column.
    """

    def __init__(self, message: str, *, source: str | None = None,
                 index: int | None = None, field: str | None = None, row: int | None = None):
        self.source, self.index, self.field, self.row = source, index, field, row
        self.reason = message
        where = []
        if source:
            where.append(str(source))
        if index is not None:
            where.append(f"observation {index}")
        if row is not None:
            where.append(f"row {row}")
        if field:
            where.append(f"field '{field}'")
        super().__init__(": ".join([", ".join(where), message]) if where else message)


def check_increasing_pair(args, name: str) -> None:
    """A (MIN, MAX) option (argparse ``dest`` ``name``, ``nargs=2``) given with MIN below MAX
    (exit status 2); left at ``None`` it is skipped."""
    pair = getattr(args, name, None)
    if pair is not None and not pair[0] < pair[1]:
        raise InputError(f"MIN must be below MAX, got {pair[0]:g} {pair[1]:g}",
                         field="--" + name.replace("_", "-"))

