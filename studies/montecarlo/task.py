"""One task of the study: simulate one cell, calibrate it with every method, score each.

:func:`run_cell` never raises for a method or a cell that cannot be done: the row says
``ok=False`` and why (a failure is a result of the study, not a crash).
"""
from __future__ import annotations

import logging
import math
import os
import time
import warnings

import numpy as np

from studies.montecarlo.conditions import (CONDITION_FIELDS, CONDITIONS, N_BINS,
                                           X_BIN_EDGES_MM, cell_config, fmt_value)

log = logging.getLogger(__name__)


REASON_CHARS = 300   # a failure's reason on a row is cut to this length


def _bins(err, x):
    """Held-out error by robot-frame x of the target at the grasp (:data:`X_BIN_EDGES_MM`)."""
    out = {}
    idx = np.clip(np.digitize(x, X_BIN_EDGES_MM) - 1, 0, N_BINS - 1)   # outer bins open
    for k in range(N_BINS):
        e = err[(idx == k) & np.isfinite(err)]
        out[f"bin_n_x{k}"] = int(e.size)
        out[f"bin_mean_x{k}"] = float(e.mean()) if e.size else math.nan
        out[f"bin_rms_x{k}"] = float(np.sqrt(np.mean(e ** 2))) if e.size else math.nan
    return out


def _exc_text(exc) -> str:
    t = type(exc)
    name = t.__name__ if t.__module__ == "builtins" else f"{t.__module__}.{t.__name__}"
    return f"{name}: {exc}"[:REASON_CHARS]


def _fit(session, method):
    """(calibration, "") or (None, the reason the method failed on this session)."""
    from calib.errors import InputError
    from studies.methods import calibrate_method
    try:
        with warnings.catch_warnings():   # e.g. NaN normals: the row records the failure
            warnings.simplefilter("ignore", RuntimeWarning)
            return calibrate_method(session, method), ""
    except InputError as exc:
        return None, exc.reason[:REASON_CHARS]
    except Exception as exc:   # a solver failure is a result of the study, not a crash
        return None, _exc_text(exc)


def _error_figures(err, u95) -> dict:
    """ok, counts, mean/p95/max/RMS error and u95 coverage of one method on one cell."""
    from studies.evaluate import summarize
    s = summarize(err)
    fin = np.isfinite(err)
    out = dict(ok=bool(s["n"] > 0), reason="" if s["n"] else "no reachable held-out target",
               n_heldout=s["n"], n_missing=s["n_missing"], mean_mm=s["mean_mm"],
               p95_mm=s["p95_mm"], max_mm=s["max_mm"],
               rms_mm=float(np.sqrt(np.mean(err[fin] ** 2))) if fin.any() else math.nan)
    if u95 is not None:
        u = np.asarray(u95, dtype=float)
        both = fin & np.isfinite(u)
        if both.any():
            out["coverage_u95"] = float(np.mean(err[both] <= u[both]))
            out["mean_u95_mm"] = float(np.mean(u[both]))
    return out


def _crb_rms_mm(cell, session, finite) -> float | None:
    """The Cramér–Rao prediction of the joint fit's RMS error on the cell's held-out targets;
    None (logged) when it cannot be computed — a by-product, never worth losing the row for."""
    try:
        from studies.crb import crb_prediction
        pred = crb_prediction(cell, session)
        return float(np.sqrt(np.mean(pred["mse_mm2"][finite])))
    except Exception as exc:
        log.warning("no Cramér–Rao prediction for this cell: %s", _exc_text(exc))
        return None


def _score_method(row, cell, session, method, with_crb) -> dict:
    """One method on one cell: fit, then the held-out figures (or why there are none)."""
    from studies.evaluate import physical_errors_mm
    t1 = time.perf_counter()
    cal, reason = _fit(session, method)
    fit_s = round(time.perf_counter() - t1, 4)
    if cal is None:
        return dict(row, ok=False, reason=reason, fit_s=fit_s)
    t2 = time.perf_counter()
    try:
        pe = physical_errors_mm(cal, cell)
    except Exception as exc:
        return dict(row, ok=False, reason="evaluation: " + _exc_text(exc), fit_s=fit_s)
    err = np.asarray(pe["error_mm"], dtype=float)
    row = dict(row, fit_s=fit_s, **_error_figures(err, pe.get("u95_mm")))
    row.update(_bins(err, cell.validation["target_robot"][:, 0]))
    if with_crb and method == "joint":
        crb = _crb_rms_mm(cell, session, np.isfinite(err))
        if crb is not None:
            row["crb_rms_mm"] = crb
    row["eval_s"] = round(time.perf_counter() - t2, 4)
    return row


def run_cell(condition: str, seed: int, methods, with_crb: bool = True) -> list[dict]:
    """Simulate one cell and calibrate it with every method; one result row per method.

    Never raises for a method or a cell that cannot be done: the row says ``ok=False`` and why.
    """
    from kinematics.belt import belt_travel_mm

    cfg = cell_config(condition, seed)
    base = {"condition": condition, "group": CONDITIONS[condition][0], "seed": int(seed),
            "worker_pid": os.getpid()}
    base.update({k: fmt_value(getattr(cfg, k)) for k in CONDITION_FIELDS})
    t0 = time.perf_counter()
    try:
        from calib.session import session_from_dict
        from studies.cell import make_cell
        cell = make_cell(cfg)
        session = session_from_dict(cell.session, f"<cell {condition} seed {seed}>")
    except Exception as exc:   # a cell the simulator cannot build (reported, not fatal)
        return [dict(base, method=m, ok=False, reason="cell: " + _exc_text(exc)) for m in methods]
    v = cell.validation
    travel = belt_travel_mm(v["encoder_now"], v["encoder_seen"],
                            cell.encoder_scale_mm_per_count, cfg.encoder_bits)
    base.update(cell_s=round(time.perf_counter() - t0, 4),
                travel_min_mm=float(travel.min()), travel_max_mm=float(travel.max()))
    return [_score_method(dict(base, method=m), cell, session, m, with_crb) for m in methods]
