"""Score a calibration against the virtual cell's truth on held-out targets.

The physical error of a command is where the real robot goes when the nominal-model
controller is sent ``cmd``: ``|FK_true(IK_nominal(cmd)) − truth|`` (mm). A low residual is not
an accurate calibration; this is.
"""
from __future__ import annotations

import numpy as np

from calib.calfile import Calibration
from calib.predict import SightingRows, predict
from studies.cell import Cell


def physical_errors_mm(cal: Calibration, cell: Cell, kind: str | None = None) -> dict:
    """Per-target physical command error (mm) and u95 (mm or None) on the cell's held-out set."""
    rows = SightingRows.from_dicts(cell.sightings_rows(kind))
    result = predict(cal, rows)
    reached = cell.true_robot.fk(cell.nominal.ik(result["cmd"]))
    err = np.linalg.norm(reached - cell.validation["target_robot"], axis=1)
    return {"error_mm": err, "u95_mm": result["u95_mm"], "reachable": result["reachable"]}


def summarize(err_mm) -> dict:
    """mean, p95 and max (mm) over finite errors, and how many were not finite."""
    e = np.asarray(err_mm, dtype=float)
    ok = np.isfinite(e)
    if not np.any(ok):
        return {"mean_mm": float("nan"), "p95_mm": float("nan"), "max_mm": float("nan"),
                "n": 0, "n_missing": int(e.size)}
    e = e[ok]
    return {"mean_mm": float(e.mean()), "p95_mm": float(np.percentile(e, 95)),
            "max_mm": float(e.max()), "n": int(e.size), "n_missing": int((~ok).sum())}
