"""Reading STREAM files, replaying them through a :class:`runtime.pipeline.Sorter`, writing
TARGETS files (formats: :mod:`runtime.cli`, docs/spec.md §10)."""
from __future__ import annotations

import logging
import time
from pathlib import Path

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


def read_stream(path) -> dict:
    """Parse a STREAM CSV. Returns dict with per-frame ``frame``, ``encoder`` (F,), ``starts``
    (F+1,) row offsets into the detection columns ``u, v, radius_px, height`` (float),
    ``cls`` (int codes, −1 empty), ``class_names``, and any ``truth_id`` column."""
    from calib.session import check_header, decode_csv, read_bytes
    source = str(path)
    table = decode_csv(read_bytes(Path(path)), source)     # BOM, quotes, CRLF as any CSV
    if not table:
        raise InputError("empty file (a header is required)", source=source)
    header = [h.strip() for h in table[0]]
    check_header(header, source, STREAM_COLUMNS + ("t_s", "truth_id"))
    missing = [c for c in STREAM_COLUMNS if c not in header]
    if missing:
        raise InputError(f"missing column(s) {', '.join(missing)}", source=source,
                         field=missing[0])
    col = {name: header.index(name) for name in header}
    ncol = len(header)
    rows = []
    for i, parts in enumerate(table[1:], start=1):
        if not any(p.strip() for p in parts):
            continue
        if len(parts) != ncol:
            raise InputError(f"expected {ncol} fields, got {len(parts)}", source=source, row=i)
        rows.append((i, parts))
    if not rows:         # (a frame with no lump is a row with empty u, v: 'no frames' is no run)
        raise InputError("no frames: a header only (a frame without detections is one row "
                         "with empty u, v)", source=source)
    row_no = [r for r, _ in rows]
    get = lambda name: [p[col[name]].strip() for _, p in rows]   # noqa: E731
    frame = _ints(get("frame"), row_no, "frame", source)
    encoder = _ints(get("encoder"), row_no, "encoder", source)
    u = _floats(get("u"), row_no, "u", source)
    v = _floats(get("v"), row_no, "v", source)
    r = _floats(get("radius_px"), row_no, "radius_px", source)
    h = _floats(get("height"), row_no, "height", source)
    names = list(KNOWN_CLASSES)
    codes = {n: i for i, n in enumerate(names)}
    cls = np.empty(len(rows), dtype=np.int64)
    for i, c in enumerate(get("class")):
        if c == "":
            cls[i] = -1
            continue
        if c not in codes:
            codes[c] = len(names)
            names.append(c)
        cls[i] = codes[c]
    if len(frame) > 1 and np.any(np.diff(frame) < 0):
        bad = int(np.nonzero(np.diff(frame) < 0)[0][0]) + 1
        raise InputError("frames must ascend (rows of a frame contiguous)", source=source,
                         row=row_no[bad], field="frame")
    # a frame's rows: one placeholder row with empty u, v when nothing was detected
    change = np.nonzero(np.diff(frame))[0] + 1 if len(frame) else np.empty(0, dtype=np.int64)
    first = np.concatenate([[0], change]).astype(np.int64) if len(frame) else np.empty(0, dtype=np.int64)
    same_enc = encoder == np.repeat(encoder[first], np.diff(np.concatenate([first, [len(frame)]])))
    if not same_enc.all():
        bad = int(np.nonzero(~same_enc)[0][0])
        raise InputError("encoder differs between rows of the same frame", source=source,
                         row=row_no[bad], field="encoder")
    placeholder = np.isnan(u) & np.isnan(v) & (np.array([p[col["u"]].strip() == "" for _, p in rows])
                                               if rows else np.zeros(0, dtype=bool))
    keep = ~placeholder
    frame_of_row = frame
    det_frame_index = np.cumsum(np.isin(np.arange(len(frame)), first)) - 1
    F = len(first)
    starts = np.searchsorted(det_frame_index[keep], np.arange(F + 1)) if F else np.zeros(1, dtype=np.int64)
    out = {"frame": frame[first], "encoder": encoder[first], "starts": starts,
           "frame_row": np.asarray(row_no, dtype=np.int64)[first],
           "u": u[keep], "v": v[keep], "radius_px": r[keep], "height": h[keep], "cls": cls[keep],
           "class_names": names, "n_frames": F, "n_detections": int(keep.sum()),
           "row": np.asarray(row_no, dtype=np.int64)[keep], "source": source}
    if "truth_id" in col:
        t = get("truth_id")
        out["truth_id"] = _ignorable_ints(t)[keep]
    del frame_of_row
    if "t_s" in col:              # docs/spec.md §10: the frame's time on a monotonic clock
        out["t_s"] = _frame_times(_floats(get("t_s"), row_no, "t_s", source), first, row_no, source)
    return out


def _frame_times(t, first, row_no, source):
    """Per-frame ``t_s`` (F,): finite, the same on every row of a frame, non-decreasing."""
    bad = np.nonzero(~np.isfinite(t))[0]
    if len(bad):
        raise InputError("t_s must be a finite number (seconds)", source=source,
                         row=row_no[int(bad[0])], field="t_s")
    per_frame = t[first]
    counts = np.diff(np.concatenate([first, [len(t)]]))
    same = t == np.repeat(per_frame, counts)
    if not same.all():
        raise InputError("t_s differs between rows of the same frame", source=source,
                         row=row_no[int(np.nonzero(~same)[0][0])], field="t_s")
    back = np.nonzero(np.diff(per_frame) < 0)[0]
    if len(back):
        raise InputError("t_s must not decrease (a monotonic clock)", source=source,
                         row=row_no[int(first[back[0] + 1])], field="t_s")
    return per_frame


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
