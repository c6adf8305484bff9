"""``sortcal simulate``, ``sortcal demo`` and the ``sortcal study ...`` group."""
from __future__ import annotations

import importlib
import json
from dataclasses import fields

from calib.errors import InputError

# study subcommands living in their own modules, each with add_parser(study_subparsers)
STUDY_MODULES = ["studies.cli"]


def _config_arguments(p) -> None:
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--targets", type=int, dest="n_targets", help="calibration targets (25)")
    p.add_argument("--touches", type=int, dest="n_touches", help="touches in all (55)")
    p.add_argument("--validation", type=int, dest="n_validation", help="held-out targets (200)")
    p.add_argument("--sighting", choices=("pixel", "camera_xyz", "both"))
    p.add_argument("--wrap", action="store_true", dest="encoder_wrap",
                   help="start the 32-bit encoder just below 2^32 so it wraps mid-session")
    p.add_argument("--delta-error-scale", type=float, dest="delta_error_scale",
                   help="multiply the Delta's manufacturing errors (1 = mm level, 0 = none)")
    p.add_argument("--touch-noise", type=float, dest="touch_noise_mm", help="σ per axis, mm (0.25)")
    p.add_argument("--pixel-noise", type=float, dest="pixel_noise_px", help="σ, px (0.3)")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="any other CellConfig field, value in JSON (repeatable), "
                        "e.g. --set belt_yaw_deg=2.5")


def cell_config_from_args(args):
    from studies.cell import CellConfig

    known = {f.name for f in fields(CellConfig)}
    values = {"seed": args.seed}
    for name in ("n_targets", "n_touches", "n_validation", "sighting", "delta_error_scale",
                 "touch_noise_mm", "pixel_noise_px"):
        if getattr(args, name, None) is not None:
            values[name] = getattr(args, name)
    if getattr(args, "encoder_wrap", False):
        values["encoder_wrap"] = True
    for item in args.set:
        name, _, text = item.partition("=")
        if name not in known:
            raise InputError(f"unknown cell figure {name!r}", field="--set")
        try:
            values[name] = json.loads(text)
        except json.JSONDecodeError:
            raise InputError(f"value for {name!r} is not JSON: {text!r}", field="--set") from None
    return CellConfig(**values)


def add_parser(sub) -> None:
    p = sub.add_parser("simulate", help="simulate a cell: session, held-out sightings, truth",
                       description="Simulate a calibration cell with known truth (docs/spec.md §7). "
                                   "Writes DIR/session.json (sortcal-session/1), "
                                   "DIR/sightings.csv (held-out targets, `sortcal predict` "
                                   "input) and DIR/truth.json.")
    p.add_argument("-o", "--output", required=True, metavar="DIR")
    _config_arguments(p)
    p.set_defaults(func=run_simulate)

    p = sub.add_parser("demo", help="simulate a cell, calibrate it every way, score against truth",
                       description="The main job on built-in example data: simulate a cell, "
                                   "calibrate it with every method and print the held-out "
                                   "physical command error against the truth.")
    p.add_argument("-o", "--output", metavar="DIR", help="also keep the files here")
    _config_arguments(p)
    p.set_defaults(func=run_demo)

    p = sub.add_parser("study", help="studies: table1, score, montecarlo, figures, crb",
                       description="Comparison studies.")
    study_sub = p.add_subparsers(dest="study", metavar="STUDY")
    study_sub.required = True
    for name in STUDY_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:
                continue
            raise
        module.add_parser(study_sub)


def write_cell(cell, out_dir) -> None:
    """session.json, sightings.csv and truth.json, each written atomically."""
    import csv
    import io
    from pathlib import Path

    from calib.atomic import write_json_atomic, write_text_atomic

    out = Path(out_dir)
    write_json_atomic(out / "session.json", cell.session)
    rows = cell.sightings_rows()
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(rows[0].keys()), lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    write_text_atomic(out / "sightings.csv", buf.getvalue())
    write_json_atomic(out / "truth.json", cell.truth_dict())


def run_simulate(args) -> int:
    from studies.cell import make_cell

    cell = make_cell(cell_config_from_args(args))
    write_cell(cell, args.output)
    n = len(cell.session["observations"])
    print(f"wrote {args.output}/session.json ({n} observations), sightings.csv "
          f"({len(cell.validation['id'])} held-out targets), truth.json")
    return 0


def run_demo(args) -> int:
    import os
    import time
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    from calib.session import session_from_dict
    from studies.cell import make_cell
    from studies.evaluate import physical_errors_mm, summarize
    from studies.methods import calibrate_method, METHODS

    cell = make_cell(cell_config_from_args(args))
    if args.output:
        write_cell(cell, args.output)
    session = session_from_dict(cell.session, "<simulated session>")
    c = session.counts()
    print(f"simulated cell seed {cell.config.seed}: {c['targets']} targets, {c['touch']} touches, "
          f"{c['sight_pixel'] + c['sight_camera_xyz']} sightings; "
          f"{len(cell.validation['id'])} held-out targets at heights 0-150 mm")
    print("held-out physical command error |FK_true(IK_nominal(cmd)) - truth| (mm):")
    print(f"  {'method':<12} {'mean':>7} {'p95':>7} {'max':>7} {'fit s':>7}")
    for method in METHODS:
        t0 = time.perf_counter()
        try:
            cal = calibrate_method(session, method)
        except InputError as exc:
            print(f"  {method:<12} not applicable: {exc.reason}")
            continue
        dt = time.perf_counter() - t0
        if args.output:
            cal.save(os.path.join(args.output, f"calibration-{method}.json"))
        s = summarize(physical_errors_mm(cal, cell)["error_mm"])
        print(f"  {method:<12} {s['mean_mm']:7.3f} {s['p95_mm']:7.3f} {s['max_mm']:7.3f} {dt:7.2f}")
    s = summarize(physical_errors_mm(cell.truth_calibration(), cell)["error_mm"])
    print(f"  {'(truth)':<12} {s['mean_mm']:7.3f} {s['p95_mm']:7.3f} {s['max_mm']:7.3f}"
          "   <- floor set by the held-out sightings' own noise")
    return 0
