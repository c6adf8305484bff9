"""``sortcal simulate``, ``sortcal demo`` and the ``sortcal study ...`` group."""
from __future__ import annotations

import json
from dataclasses import fields

from calib.errors import InputError
from calib.option_range import SEED_RANGE, declare_ranges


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
    declare_ranges(p, SIMULATE_RANGES)          # the options; --set's values: cell_config_from_args


# what a simulated cell can be asked for (larger cells take minutes; 2,500 targets and 7,500
# touches make the 10,000-observation benchmark session)
SIMULATE_RANGES = {"n_targets": (2, 20_000), "n_touches": (2, 60_000), "n_validation": (1, 100_000),
                   "touch_noise_mm": (0, 100), "pixel_noise_px": (0, 100), "delta_error_scale": (0, 100),
                   "seed": SEED_RANGE}
OPTION_NAMES = {"n_targets": "targets", "n_touches": "touches", "n_validation": "validation",
                "touch_noise_mm": "touch-noise", "pixel_noise_px": "pixel-noise",
                "delta_error_scale": "delta-error-scale", "seed": "seed"}
TOUCHES_PER_TARGET = 55 / 25        # the default cell's ratio (CellConfig: 25 targets, 55 touches)
TOUCHES_DEFAULT = 55
# what ``--set`` may give the other figures of a cell (both ends included; a list's every
# number): NaN, 1e300, a camera below the belt, a lens of 0 µm pixels or negative gauge blocks
# built a cell (or a traceback) instead of a refusal. The trust bench's field cells and the
# Monte Carlo conditions lie well inside.
CELL_FIGURE_RANGES = {
    "belt_yaw_deg": (-360, 360), "belt_pitch_deg": (-45, 45), "belt_roll_deg": (-45, 45),
    "belt_z_mm": (-5000, -1), "belt_center_y_mm": (-5000, 5000), "belt_width_mm": (10, 5000),
    "target_margin_mm": (0, 1000), "encoder_scale_spread": (0, 0.5),
    "camera_upstream_mm": (-20_000, 20_000), "camera_height_mm": (1, 20_000),
    "camera_position_sigma_mm": (0, 1000), "camera_rotation_sigma_deg": (0, 90),
    "camera_roll_deg": (-360, 360), "focal_mm": (0.1, 1000), "pixel_um": (0.1, 100),
    "image_size": (16, 100_000), "dist": (-100, 100), "radius_sigma_mm": (0, 100),
    "upper_arm_sigma_mm": (0, 100), "forearm_sigma_mm": (0, 100), "azimuth_sigma_deg": (0, 90),
    "joint_offset_sigma_deg": (0, 90), "tool_sigma_mm": (0, 100), "joint_margin_deg": (0, 90),
    "touch_heights_mm": (0, 1000), "sightings_per_target": (1, 100),
    "xyz_noise_lateral_mm": (0, 100), "xyz_noise_depth_mm": (0, 100),
    "joint_resolution_deg": (0, 10), "noise_seed": SEED_RANGE, "misplaced_touches": (0, 60_000),
    "misplace_mm": (0, 10_000), "validation_height_mm": (0, 1000)}


def _touch_counts(values: dict) -> None:
    """--targets alone → touches in the default ratio; --touches alone → enough targets;
    both → they must satisfy targets <= touches <= 3·targets (1–3 touches per target)."""
    n_t, n_touch = values.get("n_targets"), values.get("n_touches")
    if not all(isinstance(v, int) and not isinstance(v, bool) for v in (n_t, n_touch) if v is not None):
        raise InputError("targets and touches are whole numbers", field="--set")
    if n_t is not None and n_t < 2:
        raise InputError(f"at least 2 calibration targets are needed, got {n_t}", field="--targets")
    if n_touch is not None and n_touch < 2:
        raise InputError(f"at least 2 touches are needed, got {n_touch}", field="--touches")
    if n_t is not None and n_touch is None:
        values["n_touches"] = max(n_t, min(3 * n_t, round(TOUCHES_PER_TARGET * n_t)))
    elif n_touch is not None and n_t is None:
        values["n_targets"] = max(2, -(-n_touch // 3), round(n_touch / TOUCHES_PER_TARGET))
        values["n_targets"] = min(values["n_targets"], n_touch)
    elif n_t is not None and not n_t <= n_touch <= 3 * n_t:
        raise InputError(f"{n_touch} touches for {n_t} targets: each target is touched 1–3 times, "
                         f"so --touches must lie in [{n_t}, {3 * n_t}]", field="--touches")


def _check_kind(name: str, value) -> None:
    """A ``--set`` value of the kind the cell figure has (a list for a tuple, a number for a
    number, ...): the cell's own errors for the wrong kind name numpy's internals, not it."""
    import dataclasses

    from studies.cell import CellConfig
    f = next(f for f in fields(CellConfig) if f.name == name)
    default = f.default if f.default is not dataclasses.MISSING else (
        f.default_factory() if f.default_factory is not dataclasses.MISSING else None)
    if default is None:
        return
    number = lambda v: isinstance(v, (int, float)) and not isinstance(v, bool)  # noqa: E731
    kinds = [(lambda d: isinstance(d, bool), lambda v: isinstance(v, bool), "true or false"),
             (number, number, "a number"),
             (lambda d: isinstance(d, (tuple, list)),
              lambda v: isinstance(v, list) and len(v) > 0, "a non-empty JSON list"),
             (lambda d: isinstance(d, str), lambda v: isinstance(v, str), "a string"),
             (lambda d: isinstance(d, dict), lambda v: isinstance(v, dict), "a JSON object")]
    for is_kind, ok, what in kinds:
        if is_kind(default):
            if not ok(value):
                raise InputError(f"value for {name!r} must be {what} (default {default!r}), "
                                 f"got {value!r}", field="--set")
            break
    whole = isinstance(default, int) or (isinstance(default, (tuple, list)) and default
                                         and all(isinstance(d, int) for d in default))
    if whole and not all(isinstance(v, int) for v in _numbers(value)):
        raise InputError(f"value for {name!r} must be whole numbers, got {value!r}", field="--set")


def _numbers(value) -> list:
    """The numbers of a ``--set`` value (itself, or a list's)."""
    items = value if isinstance(value, list) else [value]
    return [v for v in items if isinstance(v, (int, float)) and not isinstance(v, bool)]


def _check_figure_range(name: str, value) -> None:
    """Each number of a ``--set`` figure finite and inside :data:`CELL_FIGURE_RANGES`."""
    import math
    bounds = CELL_FIGURE_RANGES.get(name)
    for v in _numbers(value):
        if not math.isfinite(v) or (bounds and not bounds[0] <= v <= bounds[1]):
            where = f" [{bounds[0]:g}, {bounds[1]:g}]" if bounds else " (a finite number)"
            raise InputError(f"value for {name!r}: {v!r} outside the plausible range{where}",
                             field="--set")
    if name == "validation_height_mm" and not value[0] <= value[-1]:
        raise InputError(f"validation_height_mm is [lowest, highest], got {value!r}",
                         field="--set")


def _check_readable(name: str, value) -> None:
    """A ``--set`` figure the files of the cell could not carry: the session and calibration
    readers would refuse them (a counter wider than they read, a scale ≤ 0 against docs/spec.md §1)."""
    from calib.session import MAX_ENCODER_BITS
    if name == "encoder_bits" and not 1 <= value <= MAX_ENCODER_BITS:
        raise InputError(f"encoder_bits must be 1–{MAX_ENCODER_BITS} (what the session reader "
                         f"reads), got {value!r}", field="--set")
    if name == "encoder_scale_mm_per_count" and not 0 < value <= 1000:
        raise InputError("encoder_scale_mm_per_count must be > 0 (X_C points where the belt "
                         f"moves, docs/spec.md §1) and at most 1000 mm per count, got {value!r}",
                         field="--set")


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
    given = set(values) - {"seed"}            # the options' figures (the seed's --set wins)
    for item in args.set:
        name, _, text = item.partition("=")
        if name not in known:
            raise InputError(f"unknown cell figure {name!r}", field="--set")
        if name in given:                      # the last one was taken silently
            raise InputError(f"{name!r} given twice (by its option and --set, or by two --set): "
                             "which one did you mean?", field="--set")
        given.add(name)
        try:
            values[name] = json.loads(text)
        except (ValueError, RecursionError):
            raise InputError(f"value for {name!r} is not JSON: {text[:60]!r}", field="--set") from None
        _check_kind(name, values[name])
        _check_readable(name, values[name])
        _check_figure_range(name, values[name])
    _touch_counts(values)
    misplaced = values.get("misplaced_touches", 0)
    if misplaced > values.get("n_touches", TOUCHES_DEFAULT):   # 100 of 14 made 14, exit 0
        raise InputError(f"misplaced_touches {misplaced} of {values.get('n_touches', TOUCHES_DEFAULT)} "
                         "touches", field="--set")
    from_set = {i.partition("=")[0] for i in args.set}
    for name, (lo, hi) in SIMULATE_RANGES.items():
        v = values.get(name)
        if v is not None and not (isinstance(v, (int, float)) and lo <= v <= hi):
            raise InputError(f"{v!r} outside [{lo:g}, {hi:g}]",
                             field="--set" if name in from_set else "--" + OPTION_NAMES[name])
    return CellConfig(**values)


def simulated_cell(args):
    """The cell the arguments describe; figures it cannot be built with are bad input."""
    from studies.cell import make_cell

    config = cell_config_from_args(args)
    try:
        return make_cell(config)
    except (ValueError, TypeError, KeyError, IndexError, RuntimeError, OverflowError) as exc:
        raise InputError(f"the simulated cell cannot be built with these figures: {exc}",
                         field="--set" if args.set else None) from None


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
    from studies.cli import study        # light: argument definitions only
    study.add_parser(study_sub)


CELL_FILES = ("session.json", "sightings.csv", "truth.json")


def write_cell(cell, out_dir) -> None:
    """session.json, sightings.csv and truth.json into ``out_dir`` (each file atomically)."""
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
    """The run's files appear together: built in a temporary folder next to DIR, then renamed
    (calib.atomic.directory_atomic: DIR missing, empty, or holding a previous run's files)."""
    from calib.atomic import directory_atomic

    cell = simulated_cell(args)
    with directory_atomic(args.output, CELL_FILES) as tmp:
        write_cell(cell, tmp)
    n = len(cell.session["observations"])
    print(f"wrote {args.output}/session.json ({n} observations), sightings.csv "
          f"({len(cell.validation['id'])} held-out targets), truth.json")
    return 0


def run_demo(args) -> int:
    """Simulate, calibrate every way, print held-out errors; with -o DIR the cell and the
    calibrations appear together in DIR when the demo ends (one unit, as simulate)."""
    import contextlib
    import os
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    from calib.atomic import directory_atomic
    from calib.session import session_from_dict
    from studies.methods import METHODS

    cell = simulated_cell(args)
    own = CELL_FILES + tuple(f"calibration-{m}.json" for m in METHODS)
    with (directory_atomic(args.output, own) if args.output else contextlib.nullcontext()) as out:
        if out is not None:
            write_cell(cell, out)
        session = session_from_dict(cell.session, "<simulated session>")
        c = session.counts()
        print(f"simulated cell seed {cell.config.seed}: {c['targets']} targets, {c['touch']} "
              f"touches, {c['sight_pixel'] + c['sight_camera_xyz']} sightings; "
              f"{len(cell.validation['id'])} held-out targets at heights 0-150 mm")
        _demo_table(cell, session, out)
    return 0


def _demo_table(cell, session, out) -> None:
    import time

    from studies.evaluate import physical_errors_mm, summarize
    from studies.methods import calibrate_method, METHODS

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
        if out is not None:
            cal.save(out / f"calibration-{method}.json")
        s = summarize(physical_errors_mm(cal, cell)["error_mm"])
        print(f"  {method:<12} {s['mean_mm']:7.3f} {s['p95_mm']:7.3f} {s['max_mm']:7.3f} {dt:7.2f}")
    s = summarize(physical_errors_mm(cell.truth_calibration(), cell)["error_mm"])
    print(f"  {'(truth)':<12} {s['mean_mm']:7.3f} {s['p95_mm']:7.3f} {s['max_mm']:7.3f}"
          "   <- floor set by the held-out sightings' own noise")
