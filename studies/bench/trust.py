"""Can an exit 0 be trusted? The silently-wrong cases of issue 11, measured against the truth.

    python -m studies.bench.trust [--seeds 3] [--json FILE]
    python -m studies.bench.trust --field [--cells yaw180,pixel2] [--seeds 3]   # other cells

``--field``: cells unlike the default (:data:`FIELD_CELLS`: a small and a large Delta, a belt
square to robot y or running backwards along x, a tilted belt, a far, high or tilted camera,
other encoders, few touches or touches in one corner, a noisy pendant or camera, a strongly
distorted lens), each clean, judged the same way; *dishonest* when it exits 0 and u95 covers
less than 90 % of its held-out errors.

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


SMALL_DELTA = {"base_radius": 100.0, "platform_radius": 30.0, "upper_arm": 200.0,
               "forearm": 480.0, "azimuth_deg": [0.0, 120.0, 240.0], "tool": [0.0, 0.0, -30.0]}
LARGE_DELTA = {"base_radius": 330.0, "platform_radius": 80.0, "upper_arm": 650.0,
               "forearm": 1500.0, "azimuth_deg": [0.0, 120.0, 240.0], "tool": [0.0, 0.0, -80.0]}
# name → studies.cell.CellConfig overrides (and "touches_in", a corner of the touches kept)
FIELD_CELLS = {
    "default": {},
    "small Delta": dict(nominal=SMALL_DELTA, belt_z_mm=-500.0, belt_center_y_mm=60.0,
                        belt_width_mm=250.0, target_margin_mm=25.0, camera_upstream_mm=700.0,
                        camera_height_mm=500.0),
    "large Delta": dict(nominal=LARGE_DELTA, belt_z_mm=-1400.0, belt_center_y_mm=300.0,
                        belt_width_mm=900.0, camera_upstream_mm=2500.0, camera_height_mm=1400.0),
    "belt yaw 30": dict(belt_yaw_deg=30.0),
    "belt along robot y": dict(belt_yaw_deg=90.0, belt_center_y_mm=0.0),
    "belt backwards along x": dict(belt_yaw_deg=180.0),
    "belt pitch 5, roll 4": dict(belt_pitch_deg=5.0, belt_roll_deg=4.0),
    "camera 4 m upstream": dict(camera_upstream_mm=4000.0),
    "camera 2 m high": dict(camera_height_mm=2000.0),
    "camera tilted 8 deg": dict(camera_rotation_sigma_deg=8.0),
    "encoder 0.001 mm/count": dict(encoder_scale_mm_per_count=0.001),
    "encoder 1 mm/count": dict(encoder_scale_mm_per_count=1.0),
    "16-bit encoder 0.5 mm/count": dict(encoder_bits=16, encoder_scale_mm_per_count=0.5),
    "encoder off by 10 %": dict(encoder_scale_spread=0.10),
    "6 targets, 8 touches": dict(n_targets=6, n_touches=8),
    "touches in one half": dict(touches_in=(0.5, 0.0)),
    "touches in one quadrant": dict(touches_in=(0.5, 0.5)),
    "pendant 0.1 mm": dict(touch_noise_mm=0.1),
    "pendant 2 mm": dict(touch_noise_mm=2.0),
    "camera 0.6 px": dict(pixel_noise_px=0.6),
    "camera 2 px": dict(pixel_noise_px=2.0),
    "lens k1 -0.35": dict(dist=(-0.35, 0.15, 0.0, 0.0, -0.03)),
    "Delta errors x3": dict(delta_error_scale=3.0),
    # round 10 (cells12): more of what a plant has
    "camera rolled 90 deg": dict(camera_roll_deg=90.0),
    "camera rolled 180 deg": dict(camera_roll_deg=180.0),
    "touches at one height": dict(touch_heights_mm=(0.0,)),
    "one touch per target": dict(n_touches=25),
    "3 sightings per target": dict(sightings_per_target=3),
    "every touch twice": dict(edit="touches twice"),
    "heights in metres": dict(edit="heights in metres"),
    "camera block f 10 % off": dict(edit="focal 10 % off"),
    "camera block f 5 % off": dict(edit="focal 5 % off"),
}
DISHONEST_COVERAGE = 0.90


def _touches_in(doc, qx, qy):
    """Only the touches at or beyond the qx quantile of robot x and the qy quantile of y."""
    doc = copy.deepcopy(doc)
    tcp = np.array([o["tcp"] for o in doc["observations"] if o["type"] == "touch"])
    lo = np.quantile(tcp[:, 0], qx), np.quantile(tcp[:, 1], qy)
    doc["observations"] = [o for o in doc["observations"] if o["type"] != "touch"
                           or (o["tcp"][0] >= lo[0] and o["tcp"][1] >= lo[1])]
    return doc


def _touches_twice(doc):
    doc = copy.deepcopy(doc)
    doc["observations"] += [o for o in doc["observations"] if o["type"] == "touch"]
    return doc


def _heights_in_metres(doc):
    """Every height written in metres (a gauge block of 50 mm as 0.05)."""
    doc = copy.deepcopy(doc)
    for o in doc["observations"]:
        o["height"] = o.get("height", 0.0) / 1000.0
    return doc


def _focal_off(doc, factor):
    """The session's camera block is another camera's: fx, fy × factor."""
    doc = copy.deepcopy(doc)
    doc["camera"]["K"][0][0] *= factor
    doc["camera"]["K"][1][1] *= factor
    return doc


# a session edited after the cell drew it (the truth and held-out set are the cell's)
EDITS = {"touches twice": _touches_twice, "heights in metres": _heights_in_metres,
         "focal 10 % off": lambda doc: _focal_off(doc, 1.10),
         "focal 5 % off": lambda doc: _focal_off(doc, 1.05)}


def field_case(name: str, seed: int):
    """(cell, session dict) of field cell ``name`` (:data:`FIELD_CELLS`) drawn with ``seed``."""
    from studies.cell import make_cell

    figures = dict(FIELD_CELLS[name])
    corner = figures.pop("touches_in", None)
    edit = EDITS[figures.pop("edit")] if "edit" in figures else None
    cell = make_cell(seed=seed, **figures)
    doc = _touches_in(cell.session, *corner) if corner else cell.session
    return cell, (edit(doc) if edit else doc)


def field_cases(seeds: int, names=None):
    """(name, seed, cell, session dict) for every field cell."""
    for name in names or FIELD_CELLS:
        for seed in range(seeds):
            yield name, seed, *field_case(name, seed)


def _status(cal, session) -> tuple[int, str]:
    """What ``sortcal calibrate`` (default options) would say and exit with."""
    try:
        from calib.verdict import report
    except ImportError:           # before issue 11: calibrate always wrote and exited 0
        return 0, ""
    out = io.StringIO()
    code = report(cal, stream=out)
    try:
        from calib.layout import LINE_TOLERANCE_MM
        from calib.precision import problem
    except ImportError:           # before round 10: no workspace check
        return code, out.getvalue().strip()
    if code == 0 and (why := problem(session, cal, LINE_TOLERANCE_MM)):
        print(f"untrusted: {why}", file=out)
        code = 3
    return code, out.getvalue().strip()


def run_case(cell, doc) -> dict:
    from calib.errors import InputError
    from calib.joint import solve_joint
    from calib.session import session_from_dict
    from studies.evaluate import physical_errors_mm

    try:
        session = session_from_dict(doc)
        result = solve_joint(session)
    except InputError as exc:
        return {"exit": 2, "said": str(exc)}
    code, said = _status(result.calibration, session)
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
               p95_mm=float(np.nanpercentile(err, 95)),
               coverage=float(np.mean(err <= u95)) if np.any(np.isfinite(u95)) else None)
    return row


def main(argv=None) -> int:
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    p = argparse.ArgumentParser(prog="python -m studies.bench.trust")
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--json", metavar="FILE")
    p.add_argument("--field", action="store_true", help="the field cells (FIELD_CELLS)")
    p.add_argument("--cells", help="with --field: comma-separated names (default all)")
    a = p.parse_args(argv)
    logging.disable(logging.WARNING)
    names = [n.strip() for n in a.cells.split(",")] if a.cells else None
    if names and (not a.field or set(names) - set(FIELD_CELLS)):
        p.error(f"--cells takes --field and names of {', '.join(FIELD_CELLS)}")
    rows = []
    for name, seed, cell, doc in (field_cases(a.seeds, names) if a.field else cases(a.seeds)):
        r = dict(run_case(cell, doc), case=name, seed=seed)
        r["silent"] = bool(r["exit"] == 0 and not r["said"] and r.get("max_mm", 0) > SILENT_MM)
        r["dishonest"] = bool(r["exit"] == 0 and (r.get("coverage") or 1) < DISHONEST_COVERAGE)
        rows.append(r)
        print(f"{name:<38} seed {seed}  exit {r['exit']}  "
              + (f"p95 {r['p95_mm']:7.3f}  max {r['max_mm']:8.3f}  u95 cover "
                 + ("  – " if r["coverage"] is None else f"{r['coverage']:.2f}")
                 if "mean_mm" in r else f"{r.get('error', 'no held-out score'):<40}")
              + ("  SILENT" if r["silent"] else "") + ("  DISHONEST" if r["dishonest"] else "")
              + (f"  | {r['said'].splitlines()[0][:90]}" if r["said"] else ""))
    print(f"silent cases (exit 0, nothing said, max error > {SILENT_MM} mm): "
          f"{sum(r['silent'] for r in rows)} of {len(rows)}; dishonest (exit 0, u95 covers < "
          f"{DISHONEST_COVERAGE:.0%}): {sum(r['dishonest'] for r in rows)}")
    if a.field:
        _field_summary(rows)
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(rows, fh, indent=1)
    return 0


def _field_summary(rows) -> None:
    """One line per field cell: exits, median p95 and worst max of the exit-0 seeds, coverage
    pooled over them."""
    print(f"\n{'cell':<30}{'exit 0/2/3':>11}{'p95 med':>9}{'max':>8}{'u95 cover':>10}")
    for name in dict.fromkeys(r["case"] for r in rows):
        mine = [r for r in rows if r["case"] == name]
        ok = [r for r in mine if r["exit"] == 0 and "p95_mm" in r]
        exits = "/".join(str(sum(r["exit"] == k for r in mine)) for k in (0, 2, 3))
        if not ok:
            print(f"{name:<30}{exits:>11}")
            continue
        cover = [r["coverage"] for r in ok if r["coverage"] is not None]
        print(f"{name:<30}{exits:>11}{np.median([r['p95_mm'] for r in ok]):9.3f}"
              f"{max(r['max_mm'] for r in ok):8.3f}"
              + (f"{np.mean(cover):10.3f}" if cover else f"{'–':>10}"))


if __name__ == "__main__":
    raise SystemExit(main())
