"""Score `predict` output against the truth (``sortcal study score TRUTH.json PREDICTIONS.csv``).

For each held-out id the real robot, driven by a nominal-model controller to ``cmd``, reaches
``FK_true(IK_nominal(cmd))``; the error is its distance to the target's true position
(``truth.json`` of ``sortcal simulate``). Rows without a command count as misses.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from calib.errors import InputError
from kinematics.delta import DeltaGeometry
from studies.evaluate import summarize


def score(truth_path, predictions_path) -> dict:
    truth_path, predictions_path = Path(truth_path), Path(predictions_path)
    try:
        truth = json.loads(truth_path.read_text())
        true_robot = DeltaGeometry.from_dict(truth["robot"]["true"])
        nominal = DeltaGeometry.from_dict(truth["robot"]["nominal"])
        targets = {v["id"]: np.array(v["target_robot"]) for v in truth["validation"]}
    except (OSError, ValueError, KeyError) as exc:
        raise InputError(f"not a sortcal truth file: {exc}", source=str(truth_path)) from None
    from calib.session import decode_csv, read_bytes    # UTF-8 (BOM allowed), errors named
    table = decode_csv(read_bytes(predictions_path), str(predictions_path))
    header = [h.strip() for h in table[0]] if table else []
    rows = [dict(zip(header, r, strict=False)) for r in table[1:] if any(f.strip() for f in r)]
    ids, cmds, u95 = [], [], []
    for number, row in enumerate(rows, start=1):
        if row.get("id") not in targets:
            raise InputError(f"id {row.get('id')!r} is not a held-out target of the truth file",
                             source=str(predictions_path), row=number, field="id")
        try:
            cmd = [float(row[c]) if row[c] != "" else math.nan for c in ("cmd_x", "cmd_y", "cmd_z")]
            u = float(row["u95_mm"]) if row.get("u95_mm") else math.nan
        except (KeyError, ValueError) as exc:
            raise InputError(f"bad value: {exc}", source=str(predictions_path), row=number) from None
        ids.append(row["id"])
        cmds.append(cmd)
        u95.append(u)
    cmds = np.array(cmds, dtype=float).reshape(-1, 3)
    reached = true_robot.fk(nominal.ik(cmds))
    err = np.linalg.norm(reached - np.array([targets[i] for i in ids]), axis=1)
    u95 = np.array(u95)
    out = summarize(err)
    known = np.isfinite(u95) & np.isfinite(err)
    out["u95_coverage"] = float(np.mean(err[known] <= u95[known])) if known.any() else None
    return out
