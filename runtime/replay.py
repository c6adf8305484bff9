"""Reading STREAM files, replaying them through a :class:`runtime.pipeline.Sorter`, writing
TARGETS files (formats: :mod:`runtime.cli`, docs/spec.md §10)."""
from __future__ import annotations

import logging
import time

import numpy as np

from calib.errors import InputError
from calib.number_text import parse_float, parse_int

STREAM_COLUMNS = ("frame", "encoder", "u", "v", "radius_px", "height", "class")
TARGET_COLUMNS = ("target", "frame", "encoder", "x_belt", "y_belt", "height", "sightings", "class")
KNOWN_CLASSES = ("coal", "gangue")

log = logging.getLogger(__name__)


def _plain(values) -> bool:
    """ASCII without '_': where Python's float/int read exactly the number grammar
    (calib/number_text.py), so a column can take the fast path."""
    joined = "".join(values)
    return joined.isascii() and "_" not in joined


def _floats(values, rows, name, source):
    if _plain(values):
        try:
            return np.array([float(x) if x != "" else np.nan for x in values])
        except ValueError:
            pass                         # the loop below names the row
    out = np.empty(len(values))
    for i, x in enumerate(values):
        try:
            out[i] = parse_float(x) if x != "" else np.nan
        except ValueError:
            raise InputError(f"not a number: {x!r}", source=source, row=rows[i], field=name) from None
    return out


def _ints(values, rows, name, source):
    if _plain(values):
        try:
            return np.array([int(x) for x in values], dtype=np.int64)
        except (ValueError, OverflowError):
            pass                         # the loop below: '12.0', or names the row
    out = np.empty(len(values), dtype=np.int64)
    for i, x in enumerate(values):
        try:
            out[i] = parse_int(x)
        except ValueError:
            raise InputError(f"not an integer: {x!r}", source=source, row=rows[i], field=name) from None
        except OverflowError:
            raise InputError(f"integer out of range: {x!r}", source=source, row=rows[i],
                             field=name) from None
    return out


def _ignorable_ints(values) -> np.ndarray:
    """An optional column (``truth_id``): what does not parse as a 64-bit integer is −1."""
    out = np.full(len(values), -1, dtype=np.int64)
    for i, x in enumerate(values):
        try:
            v = int(x)
        except ValueError:          # text, a float, too many digits
            continue
        if -(1 << 63) <= v < (1 << 63):
            out[i] = v
    return out


def check_encoder_range(stream: dict, bits: int, signed: bool) -> None:
    """Every frame's reading must be one a ``bits``-bit counter can give (docs/spec.md §1)."""
    lo, hi = (-(1 << bits - 1), 1 << bits - 1) if signed else (0, 1 << bits)
    enc = stream["encoder"]
    bad = np.nonzero((enc < lo) | (enc >= hi))[0]
    if len(bad):
        k = int(bad[0])
        raise InputError(f"reading {int(enc[k])} outside the {bits}-bit "
                         f"{'signed' if signed else 'unsigned'} counter's range [{lo}, {hi})",
                         source=stream["source"], row=int(stream["frame_row"][k]), field="encoder")


CHUNK_ROWS = 1 << 13     # rows parsed to numbers at a time: the text is never held as rows
CUT_FILE = ("the file ends without a line end: cut while it was written (a recording stopped?), "
            "its last row may be cut inside its last field (a class label, a truth id, a number "
            "short of digits); nothing used — if the row is whole, end the file with a line break")


def _data_rows(path, source):
    """The file's rows (:class:`calib.csv_rows.CsvRows`: row 0 the header), read as they go."""
    from calib.csv_rows import CsvRows
    from calib.session import MAX_INPUT_BYTES

    try:
        fh = open(path, "rb", buffering=0)
    except IsADirectoryError:
        raise InputError("is a directory, expected a file", source=source) from None
    except OSError as exc:
        raise InputError(f"cannot read: {exc.strerror or exc}", source=source) from None
    return fh, CsvRows(fh, source, MAX_INPUT_BYTES)


def _stream_header(first, source) -> list:
    """The header's column names, checked: present, the used ones named once."""
    from calib.session import check_header
    if first is None:
        raise InputError("empty file (a header is required)", source=source)
    header = [h.strip() for h in first[1]]
    check_header(header, source, STREAM_COLUMNS + ("t_s", "truth_id"))
    missing = [c for c in STREAM_COLUMNS if c not in header]
    if missing:
        raise InputError(f"missing column(s) {', '.join(missing)}", source=source,
                         field=missing[0])
    return header


class _Columns:
    """The used columns' text, a block of rows at a time, parsed to numpy arrays."""

    def __init__(self, header, source):
        self.source = source
        names = [c for c in STREAM_COLUMNS + ("t_s", "truth_id") if c in header]
        self.col = [(name, header.index(name)) for name in names]
        self.class_names = list(KNOWN_CLASSES)
        self.codes = {n: i for i, n in enumerate(self.class_names)}
        self.parts = {name: [] for name in names + ["row", "u_empty"]}
        self.buf = {name: [] for name in names}
        self.rows: list = []

    def add(self, i, fields):
        self.rows.append(i)
        for name, j in self.col:
            self.buf[name].append(fields[j].strip())
        if len(self.rows) >= CHUNK_ROWS:
            self.parse()

    def parse(self):
        r, buf, parts, source = self.rows, self.buf, self.parts, self.source
        parts["row"].append(np.asarray(r, dtype=np.int64))
        parts["frame"].append(_ints(buf["frame"], r, "frame", source))
        parts["encoder"].append(_ints(buf["encoder"], r, "encoder", source))
        for name in ("u", "v", "radius_px", "height") + (("t_s",) if "t_s" in buf else ()):
            parts[name].append(_floats(buf[name], r, name, source))
        parts["u_empty"].append(np.array([x == "" for x in buf["u"]], dtype=bool))
        parts["class"].append(self._class_codes(buf["class"]))
        if "truth_id" in buf:
            parts["truth_id"].append(_ignorable_ints(buf["truth_id"]))
        for lst in buf.values():
            lst.clear()
        r.clear()

    def _class_codes(self, labels):
        cls = np.empty(len(labels), dtype=np.int64)
        for i, c in enumerate(labels):
            if c == "":
                cls[i] = -1
                continue
            if c not in self.codes:
                self.codes[c] = len(self.class_names)
                self.class_names.append(c)
            cls[i] = self.codes[c]
        return cls

    def table(self) -> dict:
        if self.rows:
            self.parse()
        table = {name: np.concatenate(chunks) for name, chunks in self.parts.items() if chunks}
        table["cls"] = table.pop("class")
        return table


def _stream_table(path, source):
    """The STREAM columns as numpy arrays (``frame``, ``encoder``, ``u``, ``v``, ``radius_px``,
    ``height``, ``cls``, ``row``, ``u_empty`` and ``t_s``, ``truth_id`` when present) and the
    class names. Rows are parsed :data:`CHUNK_ROWS` at a time: before, the whole file was a
    list of rows of strings, 14 bytes of memory per byte of file (a 13 MB stream took 267 MB,
    a 1 GiB one would have taken 14 GiB); now about 2.5."""
    fh, csv_rows = _data_rows(path, source)
    with fh:
        rows = iter(csv_rows)
        header = _stream_header(next(rows, None), source)
        ncol = len(header)
        cols = _Columns(header, source)
        n = i = 0
        for i, fields in rows:
            if not any(f.strip() for f in fields):
                continue
            if len(fields) != ncol:
                cut = (": the file ends inside this row, without a line end (cut while it was "
                       "written: a recording stopped?)" if csv_rows.last_line_unterminated else "")
                raise InputError(f"expected {ncol} fields, got {len(fields)}{cut}", source=source,
                                 row=i)
            cols.add(i, fields)
            n += 1
    if n and not csv_rows.ends_with_line_end:
        raise InputError(CUT_FILE, source=source, row=i)
    if not n:      # (a frame with no lump is a row with empty u, v: 'no frames' is no run)
        raise InputError("no frames: a header only (a frame without detections is one row "
                         "with empty u, v)", source=source)
    return cols.table(), cols.class_names


def read_stream(path) -> dict:
    """Parse a STREAM CSV. Returns dict with per-frame ``frame``, ``encoder`` (F,), ``starts``
    (F+1,) row offsets into the detection columns ``u, v, radius_px, height`` (float),
    ``cls`` (int codes, −1 empty), ``class_names``, and any ``truth_id`` column."""
    source = str(path)
    tb, names = _stream_table(path, source)
    row_no, frame, encoder, u, v = tb["row"], tb["frame"], tb["encoder"], tb["u"], tb["v"]
    if len(frame) > 1 and np.any(np.diff(frame) < 0):
        bad = int(np.nonzero(np.diff(frame) < 0)[0][0]) + 1
        raise InputError("frames must ascend (rows of a frame contiguous)", source=source,
                         row=int(row_no[bad]), field="frame")
    # a frame's rows: one placeholder row with empty u, v when nothing was detected
    change = np.nonzero(np.diff(frame))[0] + 1
    first = np.concatenate([[0], change]).astype(np.int64)
    same_enc = encoder == np.repeat(encoder[first], np.diff(np.concatenate([first, [len(frame)]])))
    if not same_enc.all():
        bad = int(np.nonzero(~same_enc)[0][0])
        raise InputError("encoder differs between rows of the same frame", source=source,
                         row=int(row_no[bad]), field="encoder")
    keep = ~(np.isnan(u) & np.isnan(v) & tb["u_empty"])
    det_frame_index = np.cumsum(np.isin(np.arange(len(frame)), first)) - 1
    F = len(first)
    starts = np.searchsorted(det_frame_index[keep], np.arange(F + 1))
    out = {"frame": frame[first], "encoder": encoder[first], "starts": starts,
           "frame_row": row_no[first],
           "u": u[keep], "v": v[keep], "radius_px": tb["radius_px"][keep],
           "height": tb["height"][keep], "cls": tb["cls"][keep],
           "class_names": names, "n_frames": F, "n_detections": int(keep.sum()),
           "row": row_no[keep], "source": source}
    _check_heights_not_metres(out)
    if "truth_id" in tb:
        out["truth_id"] = tb["truth_id"][keep]
    if "t_s" in tb:              # docs/spec.md §10: the frame's time on a monotonic clock
        out["t_s"] = _frame_times(tb["t_s"], first, row_no, source)
    return out


def _check_heights_not_metres(stream: dict) -> None:
    """Lumps' heights written in metres (0.05 for 50 mm) read as lumps flat on the belt: every
    position then off by the parallax of the true height (tens of mm), exit 0. Refused when
    they vary and none reaches 1 mm (:func:`calib.session.heights_in_metres`)."""
    from calib.session import heights_in_metres, metres_height_reason
    k = heights_in_metres(stream["height"], distinct=2)
    if k is not None:
        raise InputError(metres_height_reason(float(stream["height"][k])),
                         source=stream["source"], row=int(stream["row"][k]), field="height")


def _frame_times(t, first, row_no, source):
    """Per-frame ``t_s`` (F,): finite, the same on every row of a frame, non-decreasing."""
    bad = np.nonzero(~np.isfinite(t))[0]
    if len(bad):
        raise InputError("t_s must be a finite number (seconds)", source=source,
                         row=int(row_no[int(bad[0])]), field="t_s")
    per_frame = t[first]
    counts = np.diff(np.concatenate([first, [len(t)]]))
    same = t == np.repeat(per_frame, counts)
    if not same.all():
        raise InputError("t_s differs between rows of the same frame", source=source,
                         row=int(row_no[int(np.nonzero(~same)[0][0])]), field="t_s")
    back = np.nonzero(np.diff(per_frame) < 0)[0]
    if len(back):
        raise InputError("t_s must not decrease (a monotonic clock)", source=source,
                         row=int(row_no[int(first[back[0] + 1])]), field="t_s")
    _check_frame_interval(per_frame, source)
    return per_frame


MAX_FRAME_INTERVAL_S = 2.0     # a camera tracking lumps on a belt frames more often than this


def _check_frame_interval(per_frame, source) -> None:
    """Frames a median ``MAX_FRAME_INTERVAL_S`` or more apart are not a tracking camera's in
    seconds: ``t_s`` in milliseconds (7 fps reads as a frame every 143 s). The belt's speed
    cannot tell (a 0.5 m/s belt in ms reads as a 0.5 mm/s one, and belts that slow are run),
    the frame rate can: a lump crosses the ~0.7 m view in seconds, not in the minutes between
    such frames (before: read as a slow belt, exit 0)."""
    dt = np.diff(per_frame)
    dt = dt[dt > 0]
    if len(dt) < 2:
        return
    median = float(np.median(dt))
    if median >= MAX_FRAME_INTERVAL_S:
        raise InputError(f"frames come every {median:.6g} s (median of {len(dt)} intervals), "
                         f"{1 / median:.3g} frames per second: not a camera tracking a belt — is "
                         f"t_s in milliseconds? (then {1000 / median:.3g} fps); t_s is in seconds "
                         f"(frames at least every {MAX_FRAME_INTERVAL_S:g} s)", source=source,
                         field="t_s")


def replay(cal, stream: dict, dedup: str = "track", sieve: str = "bbox", delta_mm: float = 10.0,
           r_max_mm: float = 100.0, tracker_overrides=None, record: bool = False,
           sorter=None, on_frame=None):
    """Run a parsed stream through a Sorter. Frames carry the stream's ``t_s`` when it has
    one (else no time: belt positions only). ``on_frame(k, t_s, encoder)`` is called after
    each frame (the line simulator plans picks there). Returns dict with ``targets`` (list of
    tuples in TARGETS column order, class as code), ``dropped``, ``seconds``, ``sorter``."""
    from runtime.tracker_config import tracker_config_from_calibration
    from runtime.pipeline import Sorter

    if sorter is None:
        cfg = tracker_config_from_calibration(cal, **(tracker_overrides or {}))
        sorter = Sorter(cal, sieve=sieve, dedup=dedup, tracker_config=cfg, r_max_mm=r_max_mm,
                        paper_delta_mm=delta_mm, with_queue=False, record=record)
    st = stream["starts"]
    u, v, r, h, c = stream["u"], stream["v"], stream["radius_px"], stream["height"], stream["cls"]
    keys = np.arange(len(u))
    frames, encs = stream["frame"], stream["encoder"]
    times = stream.get("t_s")
    retired = []
    t0 = time.perf_counter()
    for k in range(len(frames)):
        a, b = st[k], st[k + 1]
        t_s = None if times is None else float(times[k])
        res = sorter.frame(int(encs[k]), u[a:b], v[a:b], r[a:b], h[a:b], c[a:b],
                           frame=int(frames[k]), t_s=t_s, keys=keys[a:b] if record else None)
        if len(res.retired):
            retired.append(res.retired)
        if on_frame is not None:
            on_frame(k, t_s, int(encs[k]))
    retired = latest_per_id([t for batch in retired for t in batch] + sorter.finish())
    seconds = time.perf_counter() - t0
    if dedup == "track":
        targets = sorted((t.id, t.frame, t.encoder, t.x_belt_mm, t.y_belt_mm, t.height_mm,
                          t.sightings, t.cls) for t in retired)
    else:
        targets = [(lab, fr, enc, x, y, hh, 1, cc) for lab, fr, enc, x, y, hh, _r, cc in sorter.paper_targets]
    return {"targets": targets, "dropped": dict(sorter.dropped), "seconds": seconds,
            "sorter": sorter, "retired": retired}


def latest_per_id(retired):
    """One :class:`runtime.tracks.Retired` per target id, the last (a lump that a belt
    reversal brought back under the camera is retired again when it leaves)."""
    return list({t.id: t for t in retired}.values())


def write_targets(path, targets, class_names) -> None:
    from calib.atomic import write_text_atomic
    lines = [",".join(TARGET_COLUMNS)]
    for tid, fr, enc, x, y, hh, n, cc in targets:
        name = class_names[cc] if 0 <= cc < len(class_names) else ""
        lines.append(f"{tid},{fr},{enc},{x:.3f},{y:.3f},{hh:.2f},{n},{name}")
    write_text_atomic(path, "\n".join(lines) + "\n")
