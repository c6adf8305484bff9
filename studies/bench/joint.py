"""Benchmarks of the joint calibration (issue: joint least-squares calibration).

    python -m studies.bench.joint accuracy --seeds 10     # methods side by side, held-out error
    python -m studies.bench.joint robustness --seeds 10   # a 20 mm mis-placed touch; encoder wrap
    python -m studies.bench.joint speed                   # solve time from 100 to 10,000 observations

Accuracy is the physical error of the command on held-out targets against the cell's truth,
``|FK_true(IK_nominal(cmd)) − truth|``, never a residual.
"""
from __future__ import annotations

import os

if __name__ == "__main__":   # the benchmark's own process: one BLAS thread, before numpy loads
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import json
import time

import numpy as np
from tqdm import tqdm

from calib.errors import InputError
from calib.session import session_from_dict
from studies.cell import make_cell
from studies.evaluate import physical_errors_mm, summarize
from studies.methods import calibrate_method

GOAL_P95_MM, GOAL_MAX_MM = 0.4, 0.6
ACCURACY_METHODS = ("joint", "joint-rigid", "paper-lsq", "traditional", "paper")


def accuracy(seeds: int, sightings=("pixel", "camera_xyz"), methods=ACCURACY_METHODS) -> dict:
    """Per (sighting, method): pooled and per-cell held-out errors over ``seeds`` cells."""
    out = {}
    for kind in sightings:
        per = {m: {"cells": [], "errors": [], "failed": 0, "seconds": []} for m in methods}
        for seed in tqdm(range(seeds), desc=f"accuracy ({kind})", leave=False):
            cell = make_cell(seed=seed, sighting=kind)
            session = session_from_dict(cell.session, f"<cell {seed}>")
            for m in methods:
                t0 = time.perf_counter()
                try:
                    cal = calibrate_method(session, m)
                except InputError:
                    per[m]["failed"] += 1
                    continue
                per[m]["seconds"].append(time.perf_counter() - t0)
                err = physical_errors_mm(cal, cell)["error_mm"]
                per[m]["errors"].append(err)
                per[m]["cells"].append(summarize(err))
        out[kind] = {}
        for m, d in per.items():
            if not d["cells"]:
                out[kind][m] = {"failed": d["failed"]}
                continue
            pooled = summarize(np.concatenate(d["errors"]))
            cells = d["cells"]
            out[kind][m] = {
                "pooled": pooled,
                "worst_cell_p95_mm": max(c["p95_mm"] for c in cells),
                "worst_cell_max_mm": max(c["max_mm"] for c in cells),
                "cells_meeting_goal": sum(c["p95_mm"] <= GOAL_P95_MM and c["max_mm"] <= GOAL_MAX_MM
                                          for c in cells),
                "cells": len(cells), "failed": d["failed"],
                "median_fit_s": float(np.median(d["seconds"])),
            }
    return out


def robustness(seeds: int) -> dict:
    """One touch mis-placed by 20 mm vs the clean session; the same session with a wrapping
    32-bit encoder."""
    rows = []
    for seed in tqdm(range(seeds), desc="robustness", leave=False):
        clean = make_cell(seed=seed)
        dirty = make_cell(seed=seed, misplaced_touches=1)
        res = {}
        for name, cell in (("clean", clean), ("misplaced", dirty)):
            cal = calibrate_method(session_from_dict(cell.session), "joint")
            res[name] = summarize(physical_errors_mm(cal, cell)["error_mm"])
            if name == "misplaced":
                flagged = [o["observation"] for o in cal.residuals["outliers"]]
                res["flagged"] = flagged
                res["caught"] = set(cell.misplaced) <= set(flagged)
        wrap = wrapped_session(clean.session)
        cal_a = calibrate_method(session_from_dict(clean.session), "joint")
        cal_b = calibrate_method(session_from_dict(wrap), "joint")
        res["wrap_max_command_change_mm"] = _max_command_change(cal_a, cal_b, clean)
        rows.append(res)
    ratio_mean = [r["misplaced"]["mean_mm"] / r["clean"]["mean_mm"] for r in rows]
    ratio_p95 = [r["misplaced"]["p95_mm"] / r["clean"]["p95_mm"] for r in rows]
    return {"cells": seeds,
            "misplaced_touch_flagged": sum(r["caught"] for r in rows),
            "false_flags_per_cell": float(np.mean([len(r["flagged"]) - r["caught"] for r in rows])),
            "mean_ratio_worst": max(ratio_mean), "p95_ratio_worst": max(ratio_p95),
            "mean_ratio_median": float(np.median(ratio_mean)),
            "wrap_max_command_change_mm": max(r["wrap_max_command_change_mm"] for r in rows)}


def wrapped_session(session: dict, bits: int = 32) -> dict:
    """The same session with every reading shifted so the counter wraps mid-session."""
    obs = session["observations"]
    enc = np.array([o["encoder"] for o in obs], dtype=np.int64)
    mid = (int(enc.min()) + int(enc.max())) // 2
    shift = (1 << bits) - mid
    out = json.loads(json.dumps(session))
    for o in out["observations"]:
        o["encoder"] = int((o["encoder"] + shift) % (1 << bits))
    readings = [o["encoder"] for o in out["observations"]]
    assert min(readings) < (1 << 20) and max(readings) > (1 << bits) - (1 << 24), "no wrap"
    return out


def _max_command_change(cal_a, cal_b, cell) -> float:
    from calib.predict import SightingRows, predict
    rows = SightingRows.from_dicts(cell.sightings_rows())
    a = predict(cal_a, rows)["cmd"]
    # the wrapped calibration sees the same held-out rows with shifted readings: only
    # differences of readings matter, so the unshifted rows are valid for it as well
    b = predict(cal_b, rows)["cmd"]
    return float(np.nanmax(np.linalg.norm(a - b, axis=1)))


def speed(sizes=(100, 300, 1000, 3000, 10000), repeats: int = 3) -> list[dict]:
    """Joint solve time vs number of observations (about 2.3 touches and 1 sighting a target)."""
    from calib.joint import JointProblem
    from calib.paper import calibrate_paper

    out = []
    for n_obs in tqdm(sizes, desc="speed", leave=False):
        n_targets = max(4, int(round(n_obs / 3.2)))
        n_touches = n_obs - n_targets
        cell = make_cell(seed=1, n_targets=n_targets, n_touches=n_touches, n_validation=10)
        session = session_from_dict(cell.session)
        times, init_times = [], []
        for _ in range(repeats):
            t0 = time.perf_counter()
            initial = calibrate_paper(session, "paper-lsq")
            t1 = time.perf_counter()
            JointProblem(session, initial).optimize()
            t2 = time.perf_counter()
            init_times.append(t1 - t0)
            times.append(t2 - t0)
        out.append({"observations": session.n_observations, "targets": n_targets,
                    "total_s": min(times), "init_s": min(init_times)})
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m studies.bench.joint")
    p.add_argument("what", choices=("accuracy", "robustness", "speed", "all"))
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--json", metavar="FILE", help="also write the figures here")
    a = p.parse_args(argv)
    figures = {}
    if a.what in ("accuracy", "all"):
        figures["accuracy"] = acc = accuracy(a.seeds)
        print(f"held-out physical command error over {a.seeds} cells (mm; goal p95 <= "
              f"{GOAL_P95_MM}, max <= {GOAL_MAX_MM} per cell)")
        for kind, per in acc.items():
            print(f"\nsightings: {kind}")
            print(f"  {'method':<12}{'mean':>8}{'p95':>8}{'max':>8}{'worst p95':>11}"
                  f"{'worst max':>11}{'cells ok':>10}{'fit s':>8}")
            for m, d in per.items():
                if "pooled" not in d:
                    print(f"  {m:<12} failed on all {d['failed']} cells")
                    continue
                q = d["pooled"]
                print(f"  {m:<12}{q['mean_mm']:8.3f}{q['p95_mm']:8.3f}{q['max_mm']:8.3f}"
                      f"{d['worst_cell_p95_mm']:11.3f}{d['worst_cell_max_mm']:11.3f}"
                      f"{d['cells_meeting_goal']:>6}/{d['cells']:<3}{d['median_fit_s']:8.2f}"
                      + (f"  ({d['failed']} failed)" if d["failed"] else ""))
    if a.what in ("robustness", "all"):
        figures["robustness"] = r = robustness(a.seeds)
        print(f"\nrobustness over {r['cells']} cells:")
        print(f"  20 mm mis-placed touch flagged in {r['misplaced_touch_flagged']}/{r['cells']} "
              f"cells; other observations flagged per cell {r['false_flags_per_cell']:.2f}")
        print(f"  error ratio mis-placed/clean: mean worst {r['mean_ratio_worst']:.3f} "
              f"(median {r['mean_ratio_median']:.3f}), p95 worst {r['p95_ratio_worst']:.3f} "
              f"(goal within 1.10)")
        print(f"  32-bit encoder wrapping mid-session: largest command change "
              f"{r['wrap_max_command_change_mm']:.2e} mm")
    if a.what in ("speed", "all"):
        figures["speed"] = sp = speed()
        print("\njoint solve time (paper-lsq start + robust solve + refit + covariance + "
              "identifiability):")
        for row in sp:
            print(f"  {row['observations']:>6} observations ({row['targets']:>5} targets): "
                  f"{row['total_s']:.3f} s (start {row['init_s']:.3f} s)")
        if len(sp) > 1:
            k = np.polyfit(np.log([r["observations"] for r in sp]), np.log([r["total_s"] for r in sp]), 1)[0]
            print(f"  growth exponent (log time vs log observations): {k:.2f}")
    if a.json:
        from calib.atomic import write_json_atomic
        write_json_atomic(a.json, figures)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
