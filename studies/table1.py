"""``sortcal study table1``: recompute Table 1 of Shang et al. (2020) from its printed coordinates.

Table 1 lists five positions of one belt target in the robot base frame (mm) after 0..4 belt
moves of nominally 150 mm, with the positions predicted by the paper's comprehensive calibration
and by the traditional one, and the error of each. The error is the Euclidean distance (mm)
between actual and predicted position. This module

* recomputes both error columns from the printed coordinates and states every row where the
  recomputed value differs from the printed one by more than the printed rounding (0.0015 mm);
* fits, as our own addition (not in the paper), a straight line of equal steps
  ``p_k = p_0 + k * s * d`` (k = 0..4, ``d`` a unit direction, ``s`` the step length in mm)
  to the five actual positions by least squares, and reports in-sample and leave-one-out errors.

The printed table, with the restored minus sign, is stored in ``studies/data/table1.json``.
docs/spec.md §8 and §9 describe the expected figures and the known defects of the extracted text.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

DATA_PATH = Path(__file__).parent / "data" / "table1.json"
ROUNDING_TOLERANCE_MM = 0.0015   # the table prints three decimals; larger differences are real
LSQ_LABEL = "our least-squares fit on the paper's actual positions (not in the paper)"
ROW_KEYS = ("serial", "comprehensive_error_mm", "traditional_error_mm",
            "printed_comprehensive_error_mm", "printed_traditional_error_mm")


def load_table1(path: Path = DATA_PATH) -> dict:
    """The printed Table 1 as stored data (coordinates in mm, robot base frame)."""
    with open(path, encoding="utf-8") as fh:
        return json.load(fh)


def error_mm(actual_mm, predicted_mm) -> float:
    """Euclidean distance (mm) between an actual and a predicted position."""
    return float(np.linalg.norm(np.asarray(actual_mm, float) - np.asarray(predicted_mm, float)))


def fit_equal_steps(steps, positions_mm) -> dict:
    """Least-squares fit of ``p_k = p_0 + k * v`` to positions (mm) at step indices ``k``.

    The model is linear in ``p_0`` (mm) and ``v = s * d`` (mm per step), so ordinary least
    squares over all coordinates gives the exact minimiser; ``s = |v|`` and ``d = v / s``.
    Returns ``start_mm`` (p_0), ``step_mm`` (s) and ``direction`` (unit d).
    """
    k = np.asarray(steps, float)
    p = np.asarray(positions_mm, float)
    design = np.column_stack([np.ones_like(k), k])          # (n, 2)
    coef, *_ = np.linalg.lstsq(design, p, rcond=None)        # rows: p_0, v
    start_mm, velocity_mm = coef[0], coef[1]
    step_mm = float(np.linalg.norm(velocity_mm))
    return {"start_mm": start_mm, "step_mm": step_mm, "direction": velocity_mm / step_mm}


def predict_mm(fit: dict, step: float) -> np.ndarray:
    """Position (mm) of the fitted line after ``step`` belt moves."""
    return fit["start_mm"] + step * fit["step_mm"] * fit["direction"]


def lsq_fit(actual_mm, text_o5_x_mm: float | None = None,
            nominal_step_mm: float = 150.0) -> dict:
    """Our least-squares line fit to the five actual positions (mm), with leave-one-out errors.

    Row ``i`` (serial ``i + 1``) is taken to be after ``k = i`` belt moves: serial 1 is the
    starting point (both methods reproduce it exactly). If ``text_o5_x_mm`` is given, a note
    says what the fitted step (mm) would be with the section-3.3 text's O5 x instead of the
    table's. ``nominal_step_mm`` is the step the paper states (section 3.3: 150 mm).
    """
    actual_mm = np.asarray(actual_mm, float)
    steps = np.arange(len(actual_mm))
    fit = fit_equal_steps(steps, actual_mm)
    in_sample_error_mm = [error_mm(actual_mm[i], predict_mm(fit, k)) for i, k in enumerate(steps)]
    loo_error_mm = []
    for i, k in enumerate(steps):
        keep = steps != k
        loo_fit = fit_equal_steps(steps[keep], actual_mm[keep])
        loo_error_mm.append(error_mm(actual_mm[i], predict_mm(loo_fit, k)))
    d = fit["direction"]
    x_spacing_mm = np.diff(actual_mm[:, 0])
    notes = [f"The actual x spacing is {', '.join(f'{c:.3f}' for c in x_spacing_mm)} mm: "
             f"the last move is {x_spacing_mm[-1] - np.mean(x_spacing_mm[:-1]):.3f} mm longer "
             f"than the mean of the others ({np.mean(x_spacing_mm[:-1]):.3f} mm); "
             f"none is {nominal_step_mm:g} mm."]
    if text_o5_x_mm is not None:
        alt = actual_mm.copy()
        alt[-1, 0] = text_o5_x_mm
        alt_fit = fit_equal_steps(steps, alt)
        notes.append(f"Sensitivity only: with the text's O5 x = {text_o5_x_mm:.3f} mm instead of "
                     f"the table's {actual_mm[-1, 0]:.3f} mm the fitted step would be "
                     f"{alt_fit['step_mm']:.3f} mm; the figures above use the table.")
    return {
        "label": LSQ_LABEL,
        "model": "p_k = p_0 + k * s * d, k = 0..4 belt moves, d unit vector, s step length (mm)",
        "direction": [float(c) for c in d],
        "angle_to_robot_x_deg": math.degrees(math.acos(min(1.0, abs(d[0])))),
        "azimuth_in_xy_deg": math.degrees(math.atan2(d[1], d[0])),
        "tilt_out_of_xy_deg": math.degrees(math.asin(max(-1.0, min(1.0, d[2])))),
        "step_mm": fit["step_mm"],
        "nominal_step_mm": float(nominal_step_mm),
        "step_minus_nominal_mm": fit["step_mm"] - nominal_step_mm,
        "start_mm": [float(c) for c in fit["start_mm"]],
        "actual_x_spacing_mm": [float(c) for c in x_spacing_mm],
        "in_sample_error_mm": in_sample_error_mm,
        "leave_one_out_error_mm": loo_error_mm,
        "in_sample_max_error_mm": max(in_sample_error_mm),
        "leave_one_out_max_error_mm": max(loo_error_mm),
        "notes": notes,
    }


def compute_table1(path: Path = DATA_PATH) -> dict:
    """Recompute Table 1's error columns (mm) and our least-squares fit; JSON-able dict.

    Keys: ``rows`` (one dict per row with exactly ``ROW_KEYS``), ``notes`` (strings: restored
    signs, text-vs-table conflicts, every recomputed-vs-printed discrepancy above rounding),
    ``lsq_fit`` (see :func:`lsq_fit`).
    """
    table = load_table1(path)
    rows, notes = [], []
    for fix in table.get("restored_signs", []):
        notes.append(f"Row {fix['serial']} {fix['field']}: printed '{fix['printed']}', "
                     f"used {fix['used']} (sign restored: {fix['reason']}).")
    notes.extend(table.get("extraction_notes", []))
    for r in table["rows"]:
        row = {
            "serial": r["serial"],
            "comprehensive_error_mm": error_mm(r["actual_mm"], r["comprehensive_mm"]),
            "traditional_error_mm": error_mm(r["actual_mm"], r["traditional_mm"]),
            "printed_comprehensive_error_mm": r["printed_comprehensive_error_mm"],
            "printed_traditional_error_mm": r["printed_traditional_error_mm"],
        }
        rows.append(row)
        for method in ("comprehensive", "traditional"):
            recomputed = row[f"{method}_error_mm"]
            printed = row[f"printed_{method}_error_mm"]
            if abs(recomputed - printed) > ROUNDING_TOLERANCE_MM:
                notes.append(
                    f"Row {r['serial']} {method} error: recomputed {recomputed:.3f} mm from the "
                    f"printed coordinates, printed {printed:.3f} mm "
                    f"(difference {recomputed - printed:+.3f} mm).")
    # the traditional method advances x only; its printed steps should be the nominal 150 mm
    trad_x_steps_mm = np.diff([r["traditional_mm"][0] for r in table["rows"]])
    nominal_mm = table["nominal_step_mm"]
    if np.any(np.abs(trad_x_steps_mm - nominal_mm) > ROUNDING_TOLERANCE_MM):
        steps_txt = ", ".join(f"{s:.3f}" for s in trad_x_steps_mm)
        notes.append(
            f"The traditional predictions keep row 1's y and z and advance x by ({steps_txt}) mm "
            f"per move, not the stated equal {nominal_mm:.0f} mm; the paper does not say why.")
    actual = [r["actual_mm"] for r in table["rows"]]
    text_o5 = table.get("text_mentions", {}).get("O5_x_mm")
    text_o5_x_mm = float(text_o5.replace("\u2212", "-")) if text_o5 else None
    return {"rows": rows, "notes": notes,
            "lsq_fit": lsq_fit(actual, text_o5_x_mm, float(nominal_mm))}


def _fmt_vec(v, decimals=3) -> str:
    return "(" + ", ".join(f"{c:.{decimals}f}" for c in v) + ")"


def format_table1(result: dict) -> str:
    """Readable text: the error columns (mm) side by side, the notes, and our lsq fit."""
    lines = ["Table 1 of Shang et al. (2020): errors recomputed from the printed coordinates (mm)",
             ""]
    header = ("serial", "comp. recomputed", "comp. printed", "trad. recomputed", "trad. printed")
    widths = [max(len(h), 8) for h in header]
    lines.append("  ".join(h.rjust(w) for h, w in zip(header, widths, strict=False)))
    lines.append("  ".join("-" * w for w in widths))
    for row in result["rows"]:
        cells = [str(row["serial"]),
                 f"{row['comprehensive_error_mm']:.4f}", str(row["printed_comprehensive_error_mm"]),
                 f"{row['traditional_error_mm']:.4f}", str(row["printed_traditional_error_mm"])]
        lines.append("  ".join(c.rjust(w) for c, w in zip(cells, widths, strict=False)))
    lines += ["", "Notes:"]
    lines += [f"  - {n}" for n in result["notes"]]
    fit = result.get("lsq_fit")
    if fit:
        lines += ["", f"Least squares — {fit['label']}:", f"  model: {fit['model']}",
                  f"  direction d = {_fmt_vec(fit['direction'], 5)}",
                  f"  angle to robot x = {fit['angle_to_robot_x_deg']:.3f} deg "
                  f"(azimuth in xy {fit['azimuth_in_xy_deg']:.3f} deg, "
                  f"tilt out of xy {fit['tilt_out_of_xy_deg']:.3f} deg)",
                  f"  step s = {fit['step_mm']:.3f} mm "
                  f"({fit['step_minus_nominal_mm']:+.3f} mm from the stated "
                  f"{fit['nominal_step_mm']:.0f} mm)",
                  f"  actual x spacing = {_fmt_vec(fit['actual_x_spacing_mm'])} mm",
                  "",
                  "  " + "serial".rjust(6) + "  " + "in-sample error".rjust(15) + "  "
                  + "leave-one-out error".rjust(19)]
        for i, (e_in, e_loo) in enumerate(zip(fit["in_sample_error_mm"],
                                              fit["leave_one_out_error_mm"], strict=False)):
            lines.append("  " + str(i + 1).rjust(6) + "  " + f"{e_in:.3f}".rjust(15) + "  "
                         + f"{e_loo:.3f}".rjust(19))
        lines.append("  " + "max".rjust(6) + "  " + f"{fit['in_sample_max_error_mm']:.3f}".rjust(15)
                     + "  " + f"{fit['leave_one_out_max_error_mm']:.3f}".rjust(19))
        lines += [f"  - {n}" for n in fit.get("notes", [])]
    return "\n".join(lines)
