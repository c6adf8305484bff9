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

    @property
    def is_pixel(self):
        return np.isfinite(self.pixel[:, 0])

    @classmethod
    def from_dicts(cls, rows: list[dict]) -> "SightingRows":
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
                    np.array([r.get("height", 0.0) for r in rows], dtype=float), pixel, xyz)


def read_sightings_csv(path) -> SightingRows:
    """Read and validate a predict input file; errors name the file, row and column."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise InputError(f"cannot read: {exc.strerror}", source=str(path)) from None
    reader = csv.DictReader(io.StringIO(text))
    header = [h.strip() for h in (reader.fieldnames or [])]
    for col in ("id", "encoder_seen", "encoder_now"):
        if col not in header:
            raise InputError("missing column", source=str(path), field=col)
    has_px = "u" in header and "v" in header
    has_xyz = all(c in header for c in ("cam_x", "cam_y", "cam_z"))
    if not (has_px or has_xyz):
        raise InputError("needs columns u, v or cam_x, cam_y, cam_z", source=str(path), field="u")
    rows = []
    for number, raw in enumerate(reader, start=1):
        row = {k.strip(): (v or "").strip() for k, v in raw.items() if k is not None}

        def value(col, integer=False):
            txt = row.get(col, "")
            if txt == "":
                return None
            try:
                v = int(txt) if integer else float(txt)
            except ValueError:
                raise InputError(f"expected {'an integer' if integer else 'a number'}, got {txt!r}",
                                 source=str(path), row=number, field=col) from None
            if not integer and not math.isfinite(v):
                raise InputError(f"expected a finite number, got {txt!r}", source=str(path),
                                 row=number, field=col)
            return v

        out = {"id": row.get("id", "")}
        if out["id"] == "":
            raise InputError("empty", source=str(path), row=number, field="id")
        for col in ("encoder_seen", "encoder_now"):
            out[col] = value(col, integer=True)
            if out[col] is None:
                raise InputError("empty", source=str(path), row=number, field=col)
        h = value("height") if "height" in header else None
        out["height"] = 0.0 if h is None else h
        if out["height"] < 0:
            raise InputError("height must be >= 0 mm", source=str(path), row=number, field="height")
        px = [value(c) for c in ("u", "v")] if has_px else [None, None]
        xyz = [value(c) for c in ("cam_x", "cam_y", "cam_z")] if has_xyz else [None] * 3
        if all(v is not None for v in px):
            out["u"], out["v"] = px
        elif all(v is not None for v in xyz):
            out["cam_x"], out["cam_y"], out["cam_z"] = xyz
            if xyz[2] <= 0:
                raise InputError("point must be in front of the camera (cam_z > 0)",
                                 source=str(path), row=number, field="cam_z")
        else:
            missing = "u" if has_px else "cam_x"
            raise InputError("row needs u, v or cam_x, cam_y, cam_z", source=str(path),
                             row=number, field=missing)
        rows.append(out)
    return SightingRows.from_dicts(rows)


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
    if cal.covariance is not None:
        from calib.propagate import target_u95_mm
        u95 = target_u95_mm(cal, rows)
    return {"id": rows.ids, "target": target, "cmd": cmd, "reachable": reachable, "u95_mm": u95}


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
