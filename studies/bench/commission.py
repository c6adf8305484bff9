"""Benchmark of guided commissioning: ``python -m studies.bench.commission [options]``.

On ``--seeds`` default virtual cells (:func:`studies.cell.make_cell`), from an empty session,
the simulated operator (:mod:`studies.operator`) adds steps chosen three ways:

- ``advice``: what ``sortcal commission next`` says, until the tool says done at the smallest
  ``--tolerances`` and the held-out goal is met, or ``--max-touches``;
- ``random``: random places and touches (the virtual cell's own way) up to ``--random-touches``;
- ``paper``: the paper's procedure once (4 targets, 5 touches), fitted by ``--method paper``
  and by the joint fit.

After every step the session is fitted (joint) and scored on the cell's 200 held-out targets
at heights 0–150 mm against the truth (``studies.evaluate.physical_errors_mm``), never on
residuals. Figures: touches until held-out p95 ≤ ``--goal-p95`` and max ≤ ``--goal-max``; for
each tolerance T, the share of cells whose held-out max is ≤ T when the tool first says done;
the wall time of ``sortcal commission next`` on a 40-touch session (``--timing``).
Cells run in ``--workers`` processes. ``--json FILE`` saves the figures and every history.
"""
from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import json
import logging
import subprocess
import sys
import tempfile
import time

import numpy as np

log = logging.getLogger(__name__)

GOAL_P95_MM, GOAL_MAX_MM = 0.4, 0.6


def heldout(cal, cell) -> dict:
    """Held-out p95 and max (mm) of the physical command error against the cell's truth. The
    covariance is dropped: only the estimate matters here (and ``predict``'s u95 fails on a
    held-out target outside the estimate's reach)."""
    from dataclasses import replace

    from studies.evaluate import physical_errors_mm
    pe = physical_errors_mm(replace(cal, covariance=None), cell)
    e = pe["error_mm"][pe["reachable"] & np.isfinite(pe["error_mm"])]
    if len(e) == 0:
        return {"heldout_p95_mm": None, "heldout_max_mm": None}
    return {"heldout_p95_mm": float(np.percentile(e, 95)), "heldout_max_mm": float(e.max())}


def _state_record(op, cell, advice=None) -> dict:
    """Touches so far, the tool's worst bound and the held-out errors of the joint fit."""
    from calib.commission.advice import fit_basis
    from calib.commission.design import Layout, workspace_map
    from calib.session import session_from_dict

    rec = {"touches": op.n_touches, "targets": op.n_targets, "worst_u95_mm": None,
           "heldout_p95_mm": None, "heldout_max_mm": None}
    if advice is not None:
        basis = advice.basis if advice.basis.fitted else None
        rec["worst_u95_mm"] = advice.worst_u95_mm
    else:
        basis = fit_basis(session_from_dict(op.doc))
        if basis is not None:
            rec["worst_u95_mm"] = float(workspace_map(basis, Layout()).u95_mm.max())
    if basis is not None:
        rec.update(heldout(basis.calibration, cell))
    return rec


def goal_met(rec, p95=GOAL_P95_MM, mx=GOAL_MAX_MM) -> bool:
    return (rec["heldout_max_mm"] is not None and rec["heldout_p95_mm"] <= p95
            and rec["heldout_max_mm"] <= mx)


def run_advice(seed, max_touches, tolerances, heights, design=None,
               pixel_correlation: float = 0.0) -> list:
    """The operator following the advice on cell ``seed``; ``design`` (dict) is passed to
    :func:`calib.commission.advice.advise` (``score``, ``sighting``, ``sightings``)."""
    from calib.commission.advice import advise
    from calib.session import session_from_dict
    from studies.cell import make_cell
    from studies.operator import Operator

    cell = make_cell(seed=seed)
    op = Operator(cell, seed, pixel_correlation=pixel_correlation)
    history = []
    for _ in range(3 * max_touches):                  # steps (a step can fail to touch)
        t0 = time.perf_counter()
        a = advise(session_from_dict(op.doc), tolerance_mm=min(tolerances), heights_mm=heights,
                   **(design or {}))
        rec = _state_record(op, cell, a)
        rec["advise_s"] = time.perf_counter() - t0
        rec["status"] = a.status
        history.append(rec)
        if op.n_touches >= max_touches or (a.status == "done" and any(map(goal_met, history))):
            break
        if a.status == "done":     # the tool is done; go on only to find the held-out goal
            a = advise(session_from_dict(op.doc), tolerance_mm=1e-3, heights_mm=heights,
                       **(design or {}))
        rec["step"] = {**a.place, "sight_x_belt_mm": a.sight_x_belt_mm,
                       "touch_x_belt_mm": a.touch_x_belt_mm}
        op.step(a.place["y_belt_mm"], a.place["height_mm"], a.touch_x_belt_mm, a.sight_x_belt_mm)
    return history


def run_random(seed, max_touches, heights) -> list:
    from calib.commission.design import Layout
    from studies.cell import make_cell
    from studies.operator import Operator

    cell = make_cell(seed=seed)
    op = Operator(cell, seed)
    history = []
    for _ in range(3 * max_touches):
        history.append(_state_record(op, cell))
        if op.n_touches >= max_touches:
            break
        op.random_step(Layout().y_range(), heights)
    return history


def run_paper(seed) -> dict:
    from calib.commission.design import Layout
    from calib.paper import calibrate_paper
    from calib.session import session_from_dict
    from studies.cell import make_cell
    from studies.operator import Operator

    cell = make_cell(seed=seed)
    op = Operator(cell, seed)
    op.paper_procedure(Layout().y_range())
    session = session_from_dict(op.doc)
    out = {"touches": op.n_touches, "targets": op.n_targets}
    try:
        out["paper"] = heldout(calibrate_paper(session, "paper"), cell)
    except Exception as exc:                          # noqa: BLE001 — reported, not hidden
        out["paper"] = {"error": str(exc)}
    out["joint"] = _state_record(op, cell)
    return out


def run_cell(job) -> dict:
    """All three strategies on one cell; a strategy that fails is recorded with its error."""
    seed, opts = job
    runs = {"advice": lambda: run_advice(seed, opts["max_touches"], opts["tolerances"],
                                         opts["heights"], opts.get("design"),
                                         opts.get("pixel_correlation", 0.0)),
            "random": lambda: run_random(seed, opts["random_touches"], opts["heights"]),
            "paper": lambda: run_paper(seed)}
    out = {"seed": seed, "errors": {}}
    for name, run in runs.items():
        if name not in opts.get("strategies", runs):
            continue
        try:
            out[name] = run()
        except Exception as exc:                      # noqa: BLE001 — counted in the summary
            log.error("seed %d, %s: %s", seed, name, exc)
            out["errors"][name] = f"{type(exc).__name__}: {exc}"
    from studies.bench.commission_field import write_progress
    write_progress(opts.get("progress"), out)
    return out


# --- figures -----------------------------------------------------------------------------
def first(history, test):
    return next((r for r in history if test(r)), None)


def _touches_to_goal(histories):
    return np.array([(r["touches"] if r else np.inf) for r in
                     (first(h, goal_met) for h in histories)], float)


def _median(values):
    v = np.asarray(values, float)
    return float(np.median(v)) if len(v) else None


def summarize(all_rows, tolerances) -> dict:
    rows = [r for r in all_rows if not r["errors"]]
    if not rows:
        raise RuntimeError(f"every cell failed: {[r['errors'] for r in all_rows]}")
    adv = [r["advice"] for r in rows]
    out = {"cells": len(rows), "cells_failed": {str(r["seed"]): r["errors"] for r in all_rows
                                                if r["errors"]}}
    for name in ("advice", "random"):
        if name not in rows[0]:
            continue
        hs = [r[name] for r in rows]
        t = _touches_to_goal(hs)
        out[name] = {"touches_to_goal_median": _median(t),
                     "touches_to_goal_per_seed": {str(r["seed"]): (None if np.isinf(v) else int(v))
                                                  for r, v in zip(rows, t, strict=True)},
                     "cells_reaching_goal": int(np.isfinite(t).sum()),
                     "touches_to_goal_p90": float(np.percentile(t, 90))}
        for n in (20, 40, 55):
            recs = [first(h[::-1], lambda r, n=n: r["touches"] <= n) for h in hs]
            recs = [r for r in recs if r and r["heldout_max_mm"] is not None]
            if recs:
                out[name][f"at_{n}_touches"] = {
                    "heldout_p95_median_mm": _median([r["heldout_p95_mm"] for r in recs]),
                    "heldout_max_median_mm": _median([r["heldout_max_mm"] for r in recs]),
                    "cells_max_over_goal": int(sum(r["heldout_max_mm"] > GOAL_MAX_MM
                                                   for r in recs)),
                    "cells": len(recs)}
    honest = {}
    for T in tolerances:
        # at the loop's own tolerance, the tool's `done` (it also asks the bound at the assumed
        # noise and calibrate's trust); at the others, the worst bound within T
        said = ((lambda r: r["status"] == "done") if T == min(tolerances) and "status" in adv[0][0]
                else (lambda r, T=T: r["worst_u95_mm"] is not None and r["worst_u95_mm"] <= T))
        at = [first(h, said) for h in adv]
        at = [r for r in at if r is not None]
        honest[str(T)] = {"cells_done": len(at),
                          "share_heldout_max_within": (float(np.mean([r["heldout_max_mm"] <= T
                                                                      for r in at]))
                                                       if at else None),
                          "touches_median": _median([r["touches"] for r in at]),
                          "heldout_max_median_mm": _median([r["heldout_max_mm"] for r in at])}
    out["advice"]["done"] = honest
    # a default cell reaches the goal: `cannot_reach` said on one is a false alarm
    out["advice"]["cells_said_cannot_reach"] = int(sum(any(r.get("status") == "cannot_reach"
                                                           for r in h) for h in adv))
    out["advice"]["advise_s_max"] = float(max(r["advise_s"] for h in adv for r in h))
    if "paper" not in rows[0]:
        return out
    pp = [r["paper"] for r in rows]
    ok = [p["paper"] for p in pp if "heldout_max_mm" in p["paper"]]
    out["paper"] = {"touches": _median([p["touches"] for p in pp]),
                    "paper_heldout_p95_median_mm": _median([o["heldout_p95_mm"] for o in ok]),
                    "paper_heldout_max_median_mm": _median([o["heldout_max_mm"] for o in ok]),
                    "paper_failed_cells": len(pp) - len(ok)}
    jj = [p["joint"] for p in pp if p["joint"]["heldout_max_mm"] is not None]
    out["paper"]["joint_heldout_p95_median_mm"] = _median([j["heldout_p95_mm"] for j in jj])
    out["paper"]["joint_heldout_max_median_mm"] = _median([j["heldout_max_mm"] for j in jj])
    return out


def timing_session(n_touches: int = 40, sightings: int = 1, seed: int = 7) -> dict:
    """A session of ``n_touches`` touches on cell ``seed``: the operator places targets at
    random (1–3 touches each), each sighted ``sightings`` times spread over the view."""
    from calib.commission.design import Layout
    from calib.layout import GAUGE_BLOCKS_MM
    from studies.cell import make_cell
    from studies.operator import Operator
    cell = make_cell(seed=seed)
    op = Operator(cell, seed)
    x_cam = float(cell.camera_to_belt[0, 3])
    sights = None if sightings == 1 else list(x_cam + np.linspace(-240.0, 240.0, sightings))
    while op.n_touches < n_touches:
        y = float(op.rng.uniform(*Layout().y_range()))
        h = float(op.rng.choice(GAUGE_BLOCKS_MM))
        lo, hi = op.reach_span(y, h)
        n = min(int(op.rng.integers(1, 4)), n_touches - op.n_touches)
        op.step(y, h, np.sort(op.rng.uniform(lo, hi, n)), sights)
    return op.doc


def timing(n_touches: int = 40, repeats: int = 3, sightings: int | None = None) -> dict:
    """Wall and CPU time of ``sortcal commission next --sightings K`` (a fresh process) on a
    40-touch session (:func:`timing_session`) whose targets were sighted K times."""
    from calib.layout import DEFAULT_SIGHTINGS
    k = DEFAULT_SIGHTINGS if sightings is None else sightings
    doc = timing_session(n_touches, k)
    walls, cpus = [], []
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "session.json")
        with open(path, "w") as fh:
            json.dump(doc, fh)
        for _ in range(repeats):
            t0, c0 = time.perf_counter(), os.times()
            p = subprocess.run([sys.executable, "-m", "calib.cli", "commission", "next", path,
                                "--json", "--sightings", str(k)], capture_output=True, text=True)
            walls.append(time.perf_counter() - t0)
            c1 = os.times()
            cpus.append((c1.children_user - c0.children_user) + (c1.children_system - c0.children_system))
            if p.returncode != 0:
                raise RuntimeError(f"commission next failed: {p.stderr}")
    return {"touches": n_touches, "sightings_per_target": k, "wall_s": walls,
            "max_wall_s": max(walls), "cpu_s": cpus, "load_average": os.getloadavg()[0]}


def print_summary(s: dict) -> None:
    a, r, p = s["advice"], s.get("random"), s.get("paper")
    print(f"{s['cells']} cells, from an empty session; held-out goal p95 ≤ {GOAL_P95_MM} mm "
          f"and max ≤ {GOAL_MAX_MM} mm (heights 0–150 mm)")
    print(f"{'':8s} {'touches to goal (median)':>26s} {'cells reaching':>15s} "
          f"{'p95 @20':>8s} {'max @20':>8s} {'max @55':>8s}")
    for name, d in (("advice", a), ("random", r)):
        if d is None:
            continue

        def at(n, key, d=d):
            v = d.get(f"at_{n}_touches", {}).get(key)
            return f"{v:8.3f}" if v is not None else f"{'–':>8s}"
        print(f"{name:8s} {d['touches_to_goal_median']:>26} {d['cells_reaching_goal']:>15d} "
              f"{at(20, 'heldout_p95_median_mm')} {at(20, 'heldout_max_median_mm')} "
              f"{at(55, 'heldout_max_median_mm')}")
    if p is not None:
        print(f"paper    {p['touches']} touches: paper method p95 {p['paper_heldout_p95_median_mm']}, "
              f"max {p['paper_heldout_max_median_mm']} mm; joint on the same data p95 "
              f"{p['joint_heldout_p95_median_mm']}, max {p['joint_heldout_max_median_mm']} mm")
    per_seed = a["touches_to_goal_per_seed"]
    print("advice touches to goal per seed: "
          + " ".join("–" if v is None else str(v) for v in per_seed.values()))
    for T, d in a["done"].items():
        print(f"done at T = {T} mm: {d['cells_done']} cells, held-out max ≤ T on "
              f"{d['share_heldout_max_within']} of them (goal ≥ 0.9), median touches "
              f"{d['touches_median']}")
    print(f"slowest advice step in the loop: {a['advise_s_max']:.2f} s")
    print(f"cells where the tool said cannot_reach (false alarms on the default cell): "
          f"{a['cells_said_cannot_reach']}")
    for seed, err in s["cells_failed"].items():
        print(f"seed {seed} left out: {err}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m studies.bench.commission",
                                 description=__doc__.split("\n\n")[0])
    from calib.commission.design import SIGHTING, STEP_SCORE, STEP_SCORES
    from studies.bench.commission_field import cell_names
    from studies.bench.options import comma_list, names, one_of
    ap.add_argument("--seeds", type=one_of(int, 1, 10000), default=25)
    ap.add_argument("--first-seed", type=one_of(int, 0, 2 ** 32 - 1), default=0)
    ap.add_argument("--max-touches", type=one_of(int, 1, 1000), default=40)
    ap.add_argument("--random-touches", type=one_of(int, 1, 1000), default=55)
    ap.add_argument("--tolerances", default="0.6,0.8", type=comma_list(float, 0, 1000, True))
    ap.add_argument("--heights", default="0,50,100,150", type=comma_list(float, 0, 1000))
    ap.add_argument("--workers", type=one_of(int, 1, 64), default=2)
    ap.add_argument("--score", default=None, choices=tuple(STEP_SCORES),
                    help="step score of the advice (default: the tool's)")
    ap.add_argument("--sighting", default=None, choices=("centre", "view"),
                    help="where one sighting is credited (default: the tool's)")
    ap.add_argument("--sightings", type=one_of(int, 1, 9), default=None,
                    help="sightings per target the advice asks for (default: the tool's)")
    ap.add_argument("--pixel-correlation", type=one_of(float, 0, 1, hi_open=True), default=0.0,
                    metavar="RHO", help="the simulated camera's pixel errors correlated by RHO "
                    "between one target's sightings (the fit assumes 0)")
    ap.add_argument("--strategies", default="advice,random,paper",
                    type=names(("advice", "random", "paper")),
                    help="which of advice, random, paper to run (comma list)")
    ap.add_argument("--timing", action="store_true", help="also time `commission next` at 40 touches")
    ap.add_argument("--json", help="write the figures and histories to this file")
    ap.add_argument("--field", action="store_true",
                    help="the guided loop on the field cells (studies.bench.commission_field), "
                    "done at the smallest --tolerances")
    ap.add_argument("--cells", type=cell_names, default=None,
                    help="with --field: comma list of field cells (default all)")
    ap.add_argument("--tell-noise", action="store_true",
                    help="with --field: give the advice each cell's pendant and pixel σ")
    a = ap.parse_args(argv)
    if (a.cells or a.tell_noise) and not a.field:
        ap.error("--cells and --tell-noise take --field")
    if a.json:
        from calib.atomic import check_writable_parent
        from calib.errors import InputError
        try:
            check_writable_parent(a.json, "--json")
        except InputError as exc:
            ap.error(str(exc))
    if a.field:
        return _main_field(a)
    from studies.bench.uncertainty import _map
    opts = {"max_touches": a.max_touches, "random_touches": a.random_touches,
            "tolerances": a.tolerances, "heights": a.heights,
            "design": {k: v for k, v in (("score", a.score), ("sighting", a.sighting),
                                         ("sightings", a.sightings)) if v is not None},
            "pixel_correlation": a.pixel_correlation, "strategies": a.strategies,
            "progress": a.json and a.json + ".runs.jsonl"}
    if "advice" not in opts["strategies"]:
        ap.error("--strategies must include advice")
    t0 = time.perf_counter()
    jobs = [(s, opts) for s in range(a.first_seed, a.first_seed + a.seeds)]
    rows = _map(run_cell, jobs, a.workers, "commissioning cells")
    summary = summarize(rows, opts["tolerances"])
    from calib.layout import DEFAULT_SIGHTINGS
    summary["design"] = {"score": STEP_SCORE, "sighting": SIGHTING,
                         "sightings": DEFAULT_SIGHTINGS, **opts["design"],
                         "pixel_correlation": a.pixel_correlation}
    summary["seconds"] = time.perf_counter() - t0
    summary["load_average"] = os.getloadavg()[0]
    if a.timing:
        summary["timing"] = timing(sightings=a.sightings)
    print_summary(summary)
    if "timing" in summary:
        t = summary["timing"]
        print(f"commission next at {t['touches']} touches ({t['sightings_per_target']} sightings "
              f"per target): max {t['max_wall_s']:.2f} s wall, {max(t['cpu_s']):.2f} s CPU "
              f"(load {t['load_average']:.1f}); goal ≤ 5 s")
    if a.json:
        from calib.atomic import write_json_atomic
        from calib.calfile import _jsonable
        write_json_atomic(a.json, _jsonable({"summary": summary, "cells": rows}))
    return 0


def _main_field(a) -> int:
    """``--field``: the guided loop on the field cells, figures per cell."""
    from studies.bench.commission_field import field_names, print_field, run
    T = min(a.tolerances)
    opts = {"tolerance": T, "heights": a.heights, "max_touches": a.max_touches,
            "progress": a.json and a.json + ".runs.jsonl", "tell_noise": a.tell_noise}
    t0 = time.perf_counter()
    summary, runs = run(a.cells or field_names(), a.seeds, a.first_seed, opts, a.workers)
    print_field(summary, T, a.tell_noise)
    print(f"{time.perf_counter() - t0:.0f} s, load {os.getloadavg()[0]:.1f}")
    if a.json:
        from calib.atomic import write_json_atomic
        from calib.calfile import _jsonable
        write_json_atomic(a.json, _jsonable({"summary": summary, "runs": runs, "options": opts}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
