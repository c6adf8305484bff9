"""Score `predict` output against the truth (``sortcal study score TRUTH.json PREDICTIONS.csv``).

For each held-out id the real robot, driven by a nominal-model controller to ``cmd``, reaches
``FK_true(IK_nominal(cmd))``; the error is its distance to the target's true position
(``truth.json`` of ``sortcal simulate``). Rows without a command count as misses.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from calib.errors import InputError
from studies.evaluate import summarize

COMMAND = ("cmd_x", "cmd_y", "cmd_z")
MAX_COMMAND_MM = 1.0e5      # 100 m: anything farther is not a Delta's command in mm


def read_truth(path: Path) -> tuple:
    """(true robot, nominal robot, {id: target_robot (3,)}) of a ``sortcal-truth/1`` file; every
    field checked as the session reader checks it (InputError naming the file and field)."""
    from calib.session import _Where, parse_geometry, parse_json_bytes, read_bytes
    doc = parse_json_bytes(read_bytes(path), str(path))
    where = _Where(str(path))
    if not isinstance(doc, dict) or not isinstance(doc.get("robot"), dict):
        raise where.error("robot", "not a sortcal truth file (no robot block)")
    true_robot = parse_geometry(doc["robot"].get("true"), where, "robot.true")
    nominal = parse_geometry(doc["robot"].get("nominal"), where, "robot.nominal")
    entries = doc.get("validation")
    if not isinstance(entries, list):
        raise where.error("validation", "missing or not a list")
    targets = {}
    for i, v in enumerate(entries):
        key = f"validation[{i}]"
        if not isinstance(v, dict) or not isinstance(v.get("id"), str):
            raise where.error(f"{key}.id", "expected an object with an id string")
        targets[v["id"]] = np.array(where.vector(v.get("target_robot"), 3, f"{key}.target_robot"))
    return true_robot, nominal, targets


def _cell(row: dict, col: str, path, number: int, optional: bool = False) -> float:
    """A number of the predictions table (empty: NaN, a row without a command)."""
    from calib.number_text import parse_float
    if col not in row and not optional:
        raise InputError("missing column", source=str(path), row=number, field=col)
    text = (row.get(col) or "").strip()
    try:
        return parse_float(text) if text else math.nan
    except ValueError:
        raise InputError(f"expected a number, got {text[:40]!r}", source=str(path), row=number,
                         field=col) from None


def _command(row: dict, col: str, path, number: int) -> float:
    """A command coordinate (mm): empty is no command; beyond :data:`MAX_COMMAND_MM` or not
    finite it is not a position in millimetres (refused, not counted as a miss)."""
    v = _cell(row, col, path, number)
    if not math.isnan(v) and not abs(v) <= MAX_COMMAND_MM:
        raise InputError(f"{v:g} mm is not a robot command (|value| ≤ {MAX_COMMAND_MM:g} mm; "
                         "leave the cell empty for a target without a command)",
                         source=str(path), row=number, field=col)
    return v


def score(truth_path, predictions_path) -> dict:
    truth_path, predictions_path = Path(truth_path), Path(predictions_path)
    true_robot, nominal, targets = read_truth(truth_path)
    from calib.session import check_header, decode_csv, read_bytes   # UTF-8 (BOM allowed)
    table = decode_csv(read_bytes(predictions_path), str(predictions_path))
    if not table:
        raise InputError("empty file (a header is required)", source=str(predictions_path))
    header = [h.strip() for h in table[0]]
    check_header(header, str(predictions_path), ("id", *COMMAND, "u95_mm"))
    missing = [c for c in ("id", *COMMAND) if c not in header]
    if missing:
        raise InputError(f"missing column(s) {', '.join(missing)} (the output of sortcal "
                         "predict)", source=str(predictions_path), field=missing[0])
    rows = [dict(zip(header, r, strict=False)) for r in table[1:] if any(f.strip() for f in r)]
    ids, cmds, u95 = [], [], []
    for number, row in enumerate(rows, start=1):
        if row.get("id") not in targets:
            raise InputError(f"id {row.get('id')!r} is not a held-out target of the truth file",
                             source=str(predictions_path), row=number, field="id")
        cmd = [_command(row, c, predictions_path, number) for c in COMMAND]
        u = _cell(row, "u95_mm", predictions_path, number, optional=True)
        ids.append(row["id"])
        cmds.append(cmd)
        u95.append(u)
    cmds = np.array(cmds, dtype=float).reshape(-1, 3)
    with np.errstate(over="ignore", invalid="ignore"):     # out of reach: NaN, a miss
        reached = true_robot.fk(nominal.ik(cmds))
    truth = np.array([targets[i] for i in ids], dtype=float).reshape(-1, 3)
    err = np.linalg.norm(reached - truth, axis=1)
    u95 = np.array(u95)
    out = summarize(err)
    known = np.isfinite(u95) & np.isfinite(err)
    out["u95_coverage"] = float(np.mean(err[known] <= u95[known])) if known.any() else None
    return out
