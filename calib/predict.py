"""``sortcal predict``: held-out sightings → targets in the robot frame and commands (docs/spec.md §5).

Input CSV columns: ``id, encoder_seen, encoder_now``, optional ``height`` (mm, default 0), and
either ``u, v`` (pixels) or ``cam_x, cam_y, cam_z`` (camera frame, mm) on each row.
Output CSV columns: ``id, x, y, z`` (target in the calibrated robot frame at ``encoder_now``),
``cmd_x, cmd_y, cmd_z`` (command for the nominal-model controller), ``reachable``,
``u95_mm`` (95 % radius of the position uncertainty; empty where the calibration has no
covariance).
"""
from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from calib.atomic import write_text_atomic
from calib.calfile import Calibration
from calib.errors import InputError
from calib.number_text import parse_float, parse_int
from calib.session import (MIN_SIGHTING_RANGE_MM, check_header, decode_csv, encoder_range,
                           height_reason, heights_in_metres, lens_region_text, max_height_mm,
                           metres_height_reason, read_bytes, short_repr)

OUTPUT_COLUMNS = ("id", "x", "y", "z", "cmd_x", "cmd_y", "cmd_z", "reachable", "u95_mm")


@dataclass
class SightingRows:
    """Held-out sightings, N rows; pixel or camera_xyz is NaN where the row uses the other."""

    ids: list
    encoder_seen: np.ndarray   # (N,) int64
    encoder_now: np.ndarray    # (N,) int64
    height_mm: np.ndarray      # (N,)
    pixel: np.ndarray          # (N,2)
    camera_xyz: np.ndarray     # (N,3)
    source: str = "<sightings>"
    row: np.ndarray | None = None   # (N,) CSV data row (1-based) of each entry

    @property
    def is_pixel(self):
        return np.isfinite(self.pixel[:, 0])

    @classmethod
    def from_dicts(cls, rows: list[dict], source: str = "<sightings>") -> "SightingRows":
        n = len(rows)
        pixel, xyz = np.full((n, 2), np.nan), np.full((n, 3), np.nan)
        for i, r in enumerate(rows):
            if "u" in r:
                pixel[i] = r["u"], r["v"]
            else:
                xyz[i] = r["cam_x"], r["cam_y"], r["cam_z"]
        return cls([r["id"] for r in rows],
                    np.array([r["encoder_seen"] for r in rows], dtype=np.int64),
                    np.array([r["encoder_now"] for r in rows], dtype=np.int64),
                    np.array([r.get("height", 0.0) for r in rows], dtype=float), pixel, xyz,
                    source, np.array([r.get("row", i + 1) for i, r in enumerate(rows)], dtype=int))

    def subset(self, idx) -> "SightingRows":
        idx = np.asarray(idx)
        return SightingRows([self.ids[i] for i in idx], self.encoder_seen[idx], self.encoder_now[idx],
                            self.height_mm[idx], self.pixel[idx], self.camera_xyz[idx], self.source,
                            None if self.row is None else self.row[idx])


PREDICT_COLUMNS = ("id", "encoder_seen", "encoder_now", "height", "u", "v", "cam_x", "cam_y", "cam_z")


class _Row:
    """One data row of the predict input; every value checked with file, row and column."""

    def __init__(self, source, number, row):
        self.source, self.number, self.row = source, number, row

    def error(self, col, message):
        return InputError(message, source=self.source, row=self.number, field=col)

    def value(self, col, integer=False):
        txt = self.row.get(col, "")
        if txt == "":
            return None
        try:
            v = parse_int(txt) if integer else parse_float(txt)
        except OverflowError:
            raise self.error(col, f"{short_repr(txt)} does not fit in 64 bits") from None
        except ValueError:
            v = None
        if v is None or not math.isfinite(v):
            kind = "an integer" if integer else "a finite number"
            raise self.error(col, f"expected {kind}, got {short_repr(txt)}")
        if integer and abs(v) >= 1 << 63:
            raise self.error(col, f"{short_repr(txt)} does not fit in 64 bits")
        return v

    def parse(self, header, has_px, has_xyz) -> dict:
        out = {"id": self.row.get("id", ""), "row": self.number}
        if out["id"] == "":
            raise self.error("id", "empty")
        for col in ("encoder_seen", "encoder_now"):
            out[col] = self.value(col, integer=True)
            if out[col] is None:
                raise self.error(col, "empty")
        h = self.value("height") if "height" in header else None
        out["height"] = 0.0 if h is None else h
        if out["height"] < 0:
            raise self.error("height", "height must be >= 0 mm")
        px = [self.value(c) for c in ("u", "v")] if has_px else [None, None]
        xyz = [self.value(c) for c in ("cam_x", "cam_y", "cam_z")] if has_xyz else [None] * 3
        if all(v is not None for v in px):
            out["u"], out["v"] = px
        elif all(v is not None for v in xyz):
            out["cam_x"], out["cam_y"], out["cam_z"] = xyz
            if xyz[2] <= 0:
                raise self.error("cam_z", "point must be in front of the camera (cam_z > 0)")
            if math.hypot(*xyz) < MIN_SIGHTING_RANGE_MM:
                raise self.error("cam_z", f"{xyz} lies {math.hypot(*xyz):.3g} mm from the camera: "
                                          "not a sighting (is the file in metres? sortcal files "
                                          "use millimetres)")
        else:
            raise self.error("u" if has_px else "cam_x", "row needs u, v or cam_x, cam_y, cam_z")
        return out


def read_sightings_csv(path) -> SightingRows:
    """Read and validate a predict input file; errors name the file, row and column."""
    path = Path(path)
    table = decode_csv(read_bytes(path), str(path))
    header = [h.strip() for h in table[0]] if table else []
    check_header(header, str(path), PREDICT_COLUMNS)
    for col in ("id", "encoder_seen", "encoder_now"):
        if col not in header:
            raise InputError("missing column", source=str(path), field=col)
    has_px = "u" in header and "v" in header
    has_xyz = all(c in header for c in ("cam_x", "cam_y", "cam_z"))
    if not (has_px or has_xyz):
        raise InputError("needs columns u, v or cam_x, cam_y, cam_z", source=str(path), field="u")
    rows, row_of_id = [], {}
    for number, fields in enumerate(table[1:], start=1):
        if not any(f.strip() for f in fields):
            continue
        row = dict(zip(header, (f.strip() for f in fields), strict=False))
        rows.append(_Row(str(path), number, row).parse(header, has_px, has_xyz))
        first = row_of_id.setdefault(rows[-1]["id"], number)
        if first != number:     # the output would carry two rows a reader joining on id mixes up
            raise InputError(f"{short_repr(rows[-1]['id'])} is the id of row {first} too: ids "
                             "must be unique", source=str(path), row=number, field="id")
    if not rows:        # a header only (or blank rows): the wrong file, not a run with no target
        raise InputError("no sightings: a header only (predict needs at least one row)",
                         source=str(path), row=1, field="id")
    return SightingRows.from_dicts(rows, str(path))


def check_rows(cal: Calibration, rows: SightingRows) -> None:
    """Refuse what the calibration's sensors cannot give: encoder readings outside the
    counter's range (docs/spec.md §1), pixels outside the image. Errors name the file, row, column."""
    lo, hi = encoder_range(cal.encoder_bits, cal.encoder_signed)
    where = "signed" if cal.encoder_signed else "unsigned"
    for col in ("encoder_seen", "encoder_now"):
        e = getattr(rows, col)
        bad = (e < lo) | (e >= hi)
        if np.any(bad):
            i = int(np.argmax(bad))
            raise InputError(f"reading {int(e[i])} outside the calibration's {cal.encoder_bits}-bit "
                             f"{where} counter range [{lo}, {hi})", source=rows.source,
                             row=int(rows.row[i]), field=col)
    flat = heights_in_metres(rows.height_mm, distinct=2)
    if flat is not None:
        raise InputError(metres_height_reason(float(rows.height_mm[flat])), source=rows.source,
                         row=int(rows.row[flat]), field="height")
    tall = rows.height_mm > max_height_mm(cal.nominal)
    if np.any(tall):
        i = int(np.argmax(tall))
        raise InputError(height_reason(float(rows.height_mm[i]), cal.nominal), source=rows.source,
                         row=int(rows.row[i]), field="height")
    px = rows.is_pixel
    if np.any(px) and cal.camera is not None:
        bad = px & ~cal.camera.in_valid_region(np.where(px[:, None], rows.pixel, 0.0))
        if np.any(bad):
            i = int(np.argmax(bad))
            raise InputError(f"{rows.pixel[i].tolist()} lies outside {lens_region_text(cal.camera)}",
                             source=rows.source, row=int(rows.row[i]), field="u")


def check_covariance_names(cal: Calibration, source: str) -> None:
    """Every covariance name must be a parameter of :mod:`calib.params`."""
    from calib.params import INDEX

    for i, name in enumerate(cal.covariance["names"]):
        if name not in INDEX:
            raise InputError(f"unknown parameter {short_repr(name)} (known: see calib/params.py)",
                             source=source, field=f"covariance.names[{i}]")


def targets_robot(cal: Calibration, rows: SightingRows) -> np.ndarray:
    """Target positions (N,3) in the calibrated robot frame at each row's ``encoder_now``."""
    n = len(rows.ids)
    p_belt = np.full((n, 3), np.nan)
    px = rows.is_pixel
    if np.any(px):
        p_belt[px] = cal.sightings_to_belt(rows.height_mm[px], pixels=rows.pixel[px])
    if np.any(~px):
        p_belt[~px] = cal.sightings_to_belt(rows.height_mm[~px], camera_xyz=rows.camera_xyz[~px])
    travel = cal.belt_travel_mm(rows.encoder_now, rows.encoder_seen)
    return cal.belt_to_robot_points(p_belt, travel)


def predict(cal: Calibration, rows: SightingRows) -> dict:
    """Targets, commands, reachability and u95 (None where unknown) for each row."""
    target = targets_robot(cal, rows)
    reachable = cal.reachable(target)
    cmd = cal.command(target)
    cmd[~reachable] = np.nan
    u95 = None
    if cal.covariance is not None:       # only where the robot can go (a lump still upstream is not)
        u95 = np.full(len(rows.ids), np.nan)
        if np.any(reachable):
            u95[reachable] = _u95_mm(cal, rows.subset(np.flatnonzero(reachable)))
    return {"id": rows.ids, "target": target, "cmd": cmd, "reachable": reachable, "u95_mm": u95}


def _u95_mm(cal: Calibration, rows: SightingRows) -> np.ndarray:
    """u95 per row; NaN (written empty) where the chain has no answer for a perturbed
    calibration (a target at the very edge of the reach)."""
    from calib.propagate import grasp_error_covariance, radius95

    cov = grasp_error_covariance(cal, rows)
    finite = np.all(np.isfinite(cov), axis=(1, 2))
    out = np.full(len(cov), np.nan)
    if np.any(finite):
        out[finite] = radius95(cov[finite])
    return out


def format_predictions(result: dict) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(OUTPUT_COLUMNS)

    def f(v):
        return "" if v is None or not np.isfinite(v) else f"{v:.4f}"

    for i, rid in enumerate(result["id"]):
        t, c = result["target"][i], result["cmd"][i]
        u = None if result["u95_mm"] is None else result["u95_mm"][i]
        w.writerow([rid, f(t[0]), f(t[1]), f(t[2]), f(c[0]), f(c[1]), f(c[2]),
                    "true" if result["reachable"][i] else "false", f(u)])
    return buf.getvalue()


def write_predictions(path, result: dict) -> None:
    write_text_atomic(path, format_predictions(result))
