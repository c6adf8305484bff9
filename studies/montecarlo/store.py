"""The results file of a study: rows appended as cells finish, read back, resumed."""
from __future__ import annotations

import csv
import math
import os
import time
import uuid
from pathlib import Path

import numpy as np

from studies.montecarlo.conditions import BIN_COLUMNS, COLUMNS


def result_key(condition, seed, method):
    """(condition, seed, method): what one row is about, as compared when resuming."""
    return (str(condition), int(seed), str(method))


class ResultStore:
    """Rows appended as cells finish; ``done()`` tells a restarted study what to skip.

    ``*.csv``: one file, header once, every cell's rows appended, flushed and fsynced; a line
    cut by a crash (no final newline) is dropped on reopening. ``*.parquet``: a directory of
    ``part-*.parquet`` files, one written (atomically) every ``parquet_every`` cells or
    ``parquet_seconds`` seconds and at the end; a crash loses at most the unwritten part.
    """

    def __init__(self, path, parquet_every: int = 25, parquet_seconds: float = 30.0):
        self.path = Path(path)
        self.parquet = self.path.suffix.lower() in (".parquet", ".pq")
        self.parquet_every, self.parquet_seconds = parquet_every, parquet_seconds
        self._buffer: list[dict] = []
        self._buffer_cells = 0
        self._last_flush = time.monotonic()
        self._fh = None
        if not self.parquet:
            self._repair_csv()

    # reading
    def _repair_csv(self):
        if not self.path.exists() or self.path.stat().st_size == 0:
            return
        data = self.path.read_bytes()
        if not data.endswith(b"\n"):
            cut = data.rfind(b"\n") + 1
            with open(self.path, "r+b") as fh:
                fh.truncate(cut)
        with open(self.path, newline="", encoding="utf-8") as fh:
            header = next(csv.reader(fh), None)
        if header is not None and tuple(header) != COLUMNS:
            from calib.errors import InputError
            raise InputError("results file has other columns than this version writes; "
                             "use a new file", source=str(self.path))

    def read_rows(self) -> list[dict]:
        if self.parquet:
            if not self.path.is_dir():
                return []
            import pyarrow.parquet as pq
            out = []
            for part in sorted(self.path.glob("part-*.parquet")):
                out.extend(pq.read_table(part).to_pylist())
            return out
        if not self.path.exists():
            return []
        with open(self.path, newline="", encoding="utf-8") as fh:
            return list(csv.DictReader(fh))

    def done(self) -> set:
        return {result_key(r["condition"], r["seed"], r["method"]) for r in self.read_rows()}

    # writing
    def append(self, rows: list[dict]) -> None:
        if self.parquet:
            self._buffer.extend(rows)
            self._buffer_cells += 1
            if (self._buffer_cells >= self.parquet_every
                    or time.monotonic() - self._last_flush > self.parquet_seconds):
                self.flush()
            return
        if self._fh is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            new = not self.path.exists() or self.path.stat().st_size == 0
            self._fh = open(self.path, "a", newline="", encoding="utf-8")
            self._writer = csv.DictWriter(self._fh, fieldnames=COLUMNS, lineterminator="\n",
                                          extrasaction="ignore")
            if new:
                self._writer.writeheader()
        for r in rows:
            self._writer.writerow({k: _csv_value(r.get(k)) for k in COLUMNS})
        self._fh.flush()
        os.fsync(self._fh.fileno())

    def flush(self) -> None:
        if self.parquet and self._buffer:
            import pyarrow as pa
            import pyarrow.parquet as pq
            self.path.mkdir(parents=True, exist_ok=True)
            table = pa.Table.from_pylist([{k: _parquet_value(k, r.get(k)) for k in COLUMNS}
                                          for r in self._buffer], schema=_parquet_schema())
            name = f"part-{time.strftime('%Y%m%dT%H%M%S')}-{uuid.uuid4().hex[:8]}.parquet"
            tmp = self.path / f".{name}.tmp"
            pq.write_table(table, tmp)
            os.replace(tmp, self.path / name)
            self._buffer, self._buffer_cells = [], 0
        self._last_flush = time.monotonic()

    def close(self) -> None:
        self.flush()
        if self._fh is not None:
            self._fh.close()
            self._fh = None


def _csv_value(v):
    if v is None:
        return ""
    if isinstance(v, float):
        return "" if not math.isfinite(v) else repr(round(v, 6))
    if isinstance(v, (bool, np.bool_)):
        return "true" if v else "false"
    return v


_STRING_COLUMNS = {"condition", "group", "method", "reason", "touch_heights_mm"}
_INT_COLUMNS = {"seed", "n_targets", "n_touches", "n_heldout", "n_missing", "worker_pid"} | {
    c for c in BIN_COLUMNS if c.startswith("bin_n_")}


def _parquet_schema():
    import pyarrow as pa
    fields_ = []
    for k in COLUMNS:
        if k in _STRING_COLUMNS:
            t = pa.string()
        elif k == "ok":
            t = pa.bool_()
        elif k in _INT_COLUMNS:
            t = pa.int64()
        else:
            t = pa.float64()
        fields_.append(pa.field(k, t))
    return pa.schema(fields_)


def _parquet_value(k, v):
    if v is None:
        return None
    if k in _STRING_COLUMNS:
        return str(v)
    if k == "ok":
        return bool(v)
    if k in _INT_COLUMNS:
        return int(v)
    v = float(v)
    return v if math.isfinite(v) else None


def read_results(path):
    """The results file as a pandas DataFrame (CSV file or Parquet directory/file)."""
    import pandas as pd
    p = Path(path)
    if p.suffix.lower() in (".parquet", ".pq"):
        df = pd.read_parquet(p)
    else:
        df = pd.read_csv(p, dtype={"touch_heights_mm": str, "reason": str})
    missing = [c for c in COLUMNS if c not in df.columns]    # as a resumed store requires
    if missing:
        raise ValueError(f"no column(s) {', '.join(missing[:4])}{' …' if len(missing) > 4 else ''}"
                         " (the output of sortcal study montecarlo)")
    if df["ok"].dtype != bool:
        df["ok"] = df["ok"].astype(str).str.lower().isin(("true", "1"))
    df["reason"] = df["reason"].fillna("")
    return df
