"""Can an exit 0 be trusted? The silently-wrong cases of issue 11, measured against the truth.

    python -m studies.bench.trust [--seeds 3] [--json FILE]

Each case is a session from the virtual cell (studies/cell.py) with one defect: a corrupted
encoder reading, collinear targets at one height, few touched targets, duplicated sightings.
For each: the exit status ``sortcal calibrate`` would give (2 refused input, 3 untrusted,
0 written), what it says (warnings and problems), and the held-out command error against the
cell's truth, ``|FK_true(IK_nominal(cmd)) − truth|``, with the u95 coverage. A case is *silent*
when it exits 0, says nothing, and its worst held-out error is above 1.5 mm.
"""
from __future__ import annotations

import argparse
import copy
import io
import json
import logging
import os

import numpy as np

log = logging.getLogger(__name__)

SILENT_MM = 1.5
CORRUPTIONS = {"small int": lambda e: 1000, "large int": lambda e: 2 ** 32 - 5,
               "sign flip": lambda e: 2 ** 32 - e}


def _corrupted(doc, kind, how):
    doc = copy.deepcopy(doc)
    i = [k for k, o in enumerate(doc["observations"]) if o["type"] == kind][3]
    doc["observations"][i]["encoder"] = CORRUPTIONS[how](doc["observations"][i]["encoder"])
    return doc


def _two_touched(doc):
    doc = copy.deepcopy(doc)
    doc["observations"] = [o for o in doc["observations"]
                           if o["type"] == "touch" and o["target"] in ("T000", "T001")]
    return doc


def _sightings_twice(doc):
    doc = copy.deepcopy(doc)
    doc["observations"] += [o for o in doc["observations"] if o["type"] == "sight"]
    return doc


def cases(seeds: int):
    """(name, seed, cell, session dict) for every case."""
    from studies.cell import make_cell

    for seed in range(seeds):
        cell = make_cell(seed=seed)
        yield "clean", seed, cell, cell.session
        for kind in ("touch", "sight"):
            for how in CORRUPTIONS:
                yield f"encoder {how} ({kind})", seed, cell, _corrupted(cell.session, kind, how)
        yield "sightings twice", seed, cell, _sightings_twice(cell.session)
        yield "two touched targets, no sightings", seed, cell, _two_touched(cell.session)
        flat = make_cell(seed=seed, belt_width_mm=101.0, target_margin_mm=50.0,
                         touch_heights_mm=(0.0,))
        yield "collinear targets, one height", seed, flat, flat.session


def _status(cal) -> tuple[int, str]:
    try:
        from calib.verdict import report
    except ImportError:           # before issue 11: calibrate always wrote and exited 0
        return 0, ""
    out = io.StringIO()
    return report(cal, stream=out), out.getvalue().strip()


def run_case(cell, doc) -> dict:
    from calib.errors import InputError
    from calib.joint import solve_joint
    from calib.session import session_from_dict
    from studies.evaluate import physical_errors_mm

    try:
        result = solve_joint(session_from_dict(doc))
    except InputError as exc:
        return {"exit": 2, "said": str(exc)}
    code, said = _status(result.calibration)
    row = {"exit": code, "said": said}
    cal = result.calibration
    if cal.camera_to_belt is None:   # a touch-only fit: score it through the true camera
        from dataclasses import replace
        cal = replace(cal, camera_to_belt=cell.camera_to_belt, camera=cell.camera, covariance=None)
        row["scored_with_true_camera"] = True
    try:
        out = physical_errors_mm(cal, cell)
    except Exception as exc:      # the old code could not even score some results
        return dict(row, error=f"{type(exc).__name__}: {exc}")
    err = out["error_mm"]
    u95 = np.asarray([np.nan] * len(err) if out["u95_mm"] is None else out["u95_mm"], dtype=float)
    row.update(mean_mm=float(np.nanmean(err)), max_mm=float(np.nanmax(err)),
               coverage=float(np.mean(err <= u95)) if np.any(np.isfinite(u95)) else None)
    return row


def main(argv=None) -> int:
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    p = argparse.ArgumentParser(prog="python -m studies.bench.trust")
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--json", metavar="FILE")
    a = p.parse_args(argv)
    logging.disable(logging.WARNING)
    rows = []
    for name, seed, cell, doc in cases(a.seeds):
        r = dict(run_case(cell, doc), case=name, seed=seed)
        r["silent"] = bool(r["exit"] == 0 and not r["said"] and r.get("max_mm", 0) > SILENT_MM)
        rows.append(r)
        print(f"{name:<38} seed {seed}  exit {r['exit']}  "
              + (f"mean {r['mean_mm']:8.3f}  max {r['max_mm']:9.3f}  u95 cover "
                 + ("  – " if r["coverage"] is None else f"{r['coverage']:.2f}")
                 if "mean_mm" in r else f"{r.get('error', 'no held-out score'):<40}")
              + ("  SILENT" if r["silent"] else "")
              + (f"  | {r['said'].splitlines()[0][:90]}" if r["said"] else ""))
    print(f"silent cases (exit 0, nothing said, max error > {SILENT_MM} mm): "
          f"{sum(r['silent'] for r in rows)} of {len(rows)}")
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(rows, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
