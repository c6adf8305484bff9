"""Guided commissioning on cells unlike ours: ``python -m studies.bench.commission --field``.

The field cells are the trust bench's (:data:`studies.bench.trust.FIELD_CELLS`: a small and a
large Delta, belts at other yaws or tilted, a far, high, tilted or rolled camera, other
encoders, a noisy pendant or camera, a strong lens, larger Delta errors, a camera block that
is another camera's). Cells that differ only in the session the virtual engineer collected
(how many targets, touches in one corner, …) are left out: the guided loop collects its own.

For each cell and seed, from an empty session that carries the cell's ``layout`` block (what
the engineer measures with a tape: the belt's height, centre, width and direction, where the
camera hangs, the encoder's nominal scale; docs/spec.md §11), the simulated operator
(:mod:`studies.operator`) follows ``sortcal commission next`` (:func:`calib.commission.advice.advise`)
until it says ``done`` at the tolerance T or the touch budget is spent (``tell_noise``: the
advice is given the cell's pendant and pixel σ, ``--touch-noise``/``--pixel-noise``; else it
assumes docs/spec.md §7's 0.25 mm and 0.3 px). Every advised step is
checked against the cell's truth before the operator carries it out:

- the place off the belt (its belt y beyond the true belt's edges);
- a height that is not a gauge block, or a touch the true robot cannot reach (every joint
  inside its range);
- a sighting the true camera does not see (inside the image), or a touch upstream of it.

Figures per cell: touches to ``done``; the held-out p95 / max against the truth
(:func:`studies.bench.commission.heldout`) when it says done; whether ``done`` was honest
(held-out max ≤ T); cells not done within the budget, or said ``cannot_reach`` (and the figure
it says it can reach), and the tool's last ``why``; impossible advice; tracebacks.
"""
from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import logging
import time
import traceback

import numpy as np

log = logging.getLogger(__name__)

# FIELD_CELLS keys that only change the session the cell's own engineer collected: the guided
# loop collects its own, so those cells are the default cell here
SESSION_ONLY = {"n_targets", "n_touches", "touches_in", "touch_heights_mm",
                "sightings_per_target"}
SESSION_EDITS = {"touches twice", "heights in metres"}   # edits of observations, not of the cell
STALL_STEPS = 6     # steps in a row that give no touch: the loop is stuck


def field_names() -> list[str]:
    """The field cells the guided loop can meet (see the module docstring)."""
    from studies.bench.trust import FIELD_CELLS
    return [n for n, fig in FIELD_CELLS.items()
            if not (set(fig) & SESSION_ONLY) and fig.get("edit") not in SESSION_EDITS]


def cell_names(text: str) -> list[str]:
    """An argparse type: a comma list of :func:`field_names` (a name may hold a comma itself:
    "belt pitch 5, roll 4")."""
    import argparse
    known, out, held = set(field_names()), [], ""
    for part in (p.strip() for p in text.split(",")):
        held = f"{held}, {part}" if held else part
        if held in known:
            out.append(held)
            held = ""
    if held or not out:
        raise argparse.ArgumentTypeError(f"unknown {held or text!r} (one of "
                                         f"{'; '.join(field_names())})")
    return out


def layout_of(config) -> dict:
    """The session's ``layout`` block for a cell (docs/spec.md §11): the figures an engineer
    measures with a tape and a protractor — the design's, angles to the whole degree (the
    truth's small errors are left to the fit)."""
    return {"belt_z_mm": config.belt_z_mm, "belt_center_y_mm": config.belt_center_y_mm,
            "belt_width_mm": config.belt_width_mm, "edge_margin_mm": config.target_margin_mm,
            "camera_upstream_mm": config.camera_upstream_mm,
            "camera_height_mm": config.camera_height_mm,
            "encoder_mm_per_count": config.encoder_scale_mm_per_count,
            "belt_yaw_deg": round(config.belt_yaw_deg), "belt_pitch_deg": round(config.belt_pitch_deg),
            "belt_roll_deg": round(config.belt_roll_deg),
            "camera_roll_deg": round(config.camera_roll_deg)}


def field_cell(name: str, seed: int):
    """(cell, the empty session dict the guided loop starts from) of field cell ``name``."""
    from studies.bench.trust import field_case
    cell, doc = field_case(name, seed)
    start = dict(doc, observations=[], layout=layout_of(cell.config))
    return cell, start


def impossible(cell, step: dict, heights_mm) -> list[str]:
    """What of an advised ``step`` (its place, sightings and touches in belt coordinates) the
    true cell cannot do (see the module docstring); empty when all of it can be done."""
    y, h = step["y_belt_mm"], step["height_mm"]
    out = []
    centre = float(_robot_to_belt(cell, [0.0, cell.config.belt_center_y_mm,
                                         cell.config.belt_z_mm])[1])
    if abs(y - centre) > cell.config.belt_width_mm / 2:
        out.append(f"place y {y:.0f} mm off the belt ({centre - cell.config.belt_width_mm / 2:.0f}"
                   f"…{centre + cell.config.belt_width_mm / 2:.0f} mm)")
    if not any(abs(h - g) < 1e-6 for g in heights_mm):
        out.append(f"height {h:g} mm is no gauge block")
    xs = np.asarray(step["touch_x_belt_mm"], float)
    pts = np.column_stack([xs, np.full_like(xs, y), np.full_like(xs, h)])
    H = cell.belt_to_robot
    reach = cell.true_robot.reachable(pts @ H[:3, :3].T + H[:3, 3])
    if not reach.all():
        out.append(f"touch at belt x {', '.join(f'{x:.0f}' for x in xs[~reach])} mm out of reach")
    sights = step.get("sight_x_belt_mm")
    if sights:
        sx = np.asarray(sights, float)
        seen = _in_view(cell, np.column_stack([sx, np.full_like(sx, y), np.full_like(sx, h)]))
        if not seen.all():
            out.append(f"sighting at belt x {', '.join(f'{x:.0f}' for x in sx[~seen])} mm "
                       "out of the camera's view")
        if len(xs) and xs.min() < sx.max():
            out.append("a touch upstream of the last sighting")
    return out


def _robot_to_belt(cell, p):
    H = cell.belt_to_robot
    return (np.asarray(p, float) - H[:3, 3]) @ H[:3, :3]


def _in_view(cell, belt_pts) -> np.ndarray:
    Hinv = np.linalg.inv(cell.camera_to_belt)
    pc = belt_pts @ Hinv[:3, :3].T + Hinv[:3, 3]
    return cell.camera.in_image(cell.camera.project(pc)) & (pc[:, 2] > 0)


def run_field(job) -> dict:
    """One field cell and seed: the guided loop to ``done`` or the budget (module docstring)."""
    name, seed, opts = job
    out = {"cell": name, "seed": seed, "history": [], "impossible": [], "error": None}
    t0 = time.perf_counter()
    try:
        _loop(name, seed, opts, out)
    except Exception as exc:                          # noqa: BLE001 — the figure is the traceback
        out["error"] = f"{type(exc).__name__}: {exc}"
        out["traceback"] = traceback.format_exc()
        log.error("%s seed %d: %s", name, seed, out["error"])
    out["seconds"] = time.perf_counter() - t0
    write_progress(opts.get("progress"), out)
    return out


def write_progress(path: str | None, out: dict) -> None:
    """One line per run as it ends (JSON), appended to ``path`` when given: a long study
    survives a stop."""
    if not path:
        return
    import json

    from calib.calfile import _jsonable
    with open(path, "a") as fh:
        fh.write(json.dumps(_jsonable(out)) + "\n")


def _loop(name, seed, opts, out) -> None:
    from calib.commission.advice import advise
    from calib.session import session_from_dict
    from studies.bench.commission import heldout
    from studies.operator import Operator

    cell, start = field_cell(name, seed)
    op = Operator(cell, seed)
    op.doc = start
    T, heights = opts["tolerance"], opts["heights"]
    noise = None
    if opts.get("tell_noise"):        # the engineer gives the pendant's and the camera's σ
        from calib.noise import NoiseModel
        noise = NoiseModel(touch_mm=cell.config.touch_noise_mm,
                           pixel_px=cell.config.pixel_noise_px)
    stalled = 0
    while True:
        a = advise(session_from_dict(op.doc), tolerance_mm=T, heights_mm=heights, noise=noise)
        rec = {"touches": op.n_touches, "targets": op.n_targets, "status": a.status,
               "worst_u95_mm": a.worst_u95_mm, "why": a.why}
        if a.basis is not None and a.basis.fitted:
            rec.update(heldout(a.basis.calibration, cell))
        if a.status == "done":
            rec["u95_coverage"] = u95_coverage(a.basis.calibration, cell)
        if a.status == "cannot_reach":
            rec["reachable_u95_mm"] = a.reachable_u95_mm
        out["history"].append(rec)
        if a.status in ("done", "cannot_reach") or op.n_touches >= opts["max_touches"] \
                or stalled >= STALL_STEPS:
            out["stalled"] = stalled >= STALL_STEPS
            return
        step = {**a.place, "sight_x_belt_mm": a.sight_x_belt_mm,
                "touch_x_belt_mm": a.touch_x_belt_mm}
        rec["step"] = step
        if bad := impossible(cell, step, heights):
            out["impossible"].append({"touches": op.n_touches, "step": step, "why": bad})
        made = op.step(step["y_belt_mm"], step["height_mm"], step["touch_x_belt_mm"],
                       step["sight_x_belt_mm"])
        stalled = 0 if made else stalled + 1


def u95_coverage(cal, cell) -> float | None:
    """Share of the cell's held-out targets whose command error is within their own 95 % bound
    (``sortcal predict``'s u95; 0.95 when the bound is honest), or None when it cannot be had."""
    from studies.evaluate import physical_errors_mm
    try:
        pe = physical_errors_mm(cal, cell)
    except (ValueError, np.linalg.LinAlgError) as exc:
        log.info("no u95 on the held-out targets: %s", exc)
        return None
    if pe["u95_mm"] is None:
        return None
    u, e = np.asarray(pe["u95_mm"], float), pe["error_mm"]
    ok = np.isfinite(u) & np.isfinite(e)
    return float(np.mean(e[ok] <= u[ok])) if ok.any() else None


# --- figures -----------------------------------------------------------------------------
def cell_summary(runs: list, tolerance: float) -> dict:
    """Figures of one field cell over its seeds."""
    done = [r["history"][-1] for r in runs if not r["error"] and r["history"]
            and r["history"][-1]["status"] == "done"]
    honest = [d["heldout_max_mm"] <= tolerance for d in done if d.get("heldout_max_mm") is not None]
    not_done = [r for r in runs if not r["error"] and r["history"]
                and r["history"][-1]["status"] != "done"]
    from studies.bench.commission import _median as med
    return {"seeds": len(runs), "done": len(done),
            "touches_to_done": [d["touches"] for d in done],
            "touches_to_done_median": med([d["touches"] for d in done]),
            "heldout_p95_at_done_median_mm": med([d["heldout_p95_mm"] for d in done
                                                  if d.get("heldout_p95_mm") is not None]),
            "heldout_max_at_done_max_mm": (max(d["heldout_max_mm"] for d in done
                                               if d.get("heldout_max_mm") is not None)
                                           if any(d.get("heldout_max_mm") is not None
                                                  for d in done) else None),
            "honest_done": int(sum(honest)),
            "u95_coverage_at_done": [d.get("u95_coverage") for d in done],
            "not_done": [{"seed": r["seed"], "touches": r["history"][-1]["touches"],
                          "stalled": r.get("stalled", False),
                          "cannot_reach": r["history"][-1].get("reachable_u95_mm"),
                          "heldout_max_mm": r["history"][-1].get("heldout_max_mm"),
                          "why": r["history"][-1]["why"]} for r in not_done],
            "impossible_steps": sum(len(r["impossible"]) for r in runs),
            "impossible_first": next((i for r in runs for i in r["impossible"]), None),
            "errors": [{"seed": r["seed"], "error": r["error"]} for r in runs if r["error"]]}


def print_field(summary: dict, tolerance: float, told: bool = False) -> None:
    from studies.bench.commission import _median as med
    print(f"guided commissioning on field cells, done at T = {tolerance} mm; noise "
          + ("told (each cell's pendant and pixel σ)" if told else "assumed 0.25 mm, 0.3 px"))
    print(f"{'cell':<30}{'done':>6}{'touches (median)':>18}{'p95 @done':>10}{'max @done':>10}"
          f"{'honest':>8}{'u95 cover':>10}{'impossible':>11}{'errors':>7}")
    for name, s in summary.items():
        def f(v, w=10):
            return f"{v:{w}.3f}" if v is not None else f"{'–':>{w}}"
        print(f"{name:<30}{s['done']:>3}/{s['seeds']:<2}"
              f"{('–' if s['touches_to_done_median'] is None else s['touches_to_done_median']):>18}"
              f"{f(s['heldout_p95_at_done_median_mm'])}{f(s['heldout_max_at_done_max_mm'])}"
              f"{s['honest_done']:>5}/{s['done']:<2}"
              f"{f(med([c for c in s['u95_coverage_at_done'] if c is not None]))}"
              f"{s['impossible_steps']:>11}"
              f"{len(s['errors']):>7}")
    for name, s in summary.items():
        for nd in s["not_done"]:
            said = ("" if nd.get("cannot_reach") is None else
                    f" (says cannot reach T: {nd['cannot_reach']:.3f} mm)")
            print(f"  {name}, seed {nd['seed']}: not done at {nd['touches']} touches{said}"
                  f"{' (stalled: steps give no touch)' if nd['stalled'] else ''}, held-out max "
                  f"{nd['heldout_max_mm'] or float('nan'):.3f} mm; why: {nd['why'][:160]}")
        if s["impossible_first"]:
            i = s["impossible_first"]
            print(f"  {name}: impossible advice at {i['touches']} touches: {'; '.join(i['why'])}")
        for e in s["errors"]:
            print(f"  {name}, seed {e['seed']}: {e['error']}")


def run(names, seeds: int, first_seed: int, opts: dict, workers: int = 1) -> tuple[dict, list]:
    """(summary per cell, every run) of the field cells ``names``."""
    from studies.bench.uncertainty import _map
    jobs = [(n, s, opts) for n in names for s in range(first_seed, first_seed + seeds)]
    runs = _map(run_field, jobs, workers, "field cells")
    summary = {n: cell_summary([r for r in runs if r["cell"] == n], opts["tolerance"])
               for n in names}
    return summary, runs
