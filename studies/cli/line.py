"""``sortcal replay … --picks PICKS.csv [--robots N --spacing-mm D]``: the replay command with
the line simulator (:mod:`studies.line`).

The ``replay`` command itself lives in :mod:`runtime.cli` (the product package, which imports
nothing from ``studies``); :func:`extend_replay` adds the line options to its parser and runs
the simulator when ``--picks`` is given. Truth for the grippers: ``truth.csv`` and ``belt.csv``
beside STREAM.csv (as ``sortcal simulate-stream`` writes them) or ``--truth DIR``.
"""
from __future__ import annotations

import sys
from pathlib import Path


def extend_replay(subparsers) -> None:
    """Add the line simulator's options to ``sortcal replay`` (registered before)."""
    p = subparsers.choices.get("replay")
    if p is None:
        return
    g = p.add_argument_group("line simulation (with --picks)")
    g.add_argument("--picks", metavar="PICKS.csv", help="run the line simulator, write its picks")
    g.add_argument("--robots", type=int, default=1, help="robots along the belt (default 1)")
    g.add_argument("--spacing-mm", type=float, default=1200.0,
                   help="distance between neighbouring robots along the belt (mm)")
    g.add_argument("--controller", choices=("tracking", "ptp"), default="tracking",
                   help="tracking: follows the belt (pick form A, default); ptp: goes to the "
                        "command at the planned intercept (form B)")
    g.add_argument("--scheduler", choices=("horizon", "urgent"), default="horizon",
                   help="horizon: best sequence over the next picks (default); urgent: most "
                        "urgent first")
    g.add_argument("--tolerance-mm", type=float, default=15.0, help="gripper tolerance")
    g.add_argument("--truth", metavar="DIR", help="directory with truth.csv and belt.csv "
                   "(default: STREAM.csv's directory)")
    from calib.option_range import declare_ranges
    declare_ranges(p, LINE_SETTING_RANGES)
    plain = p.get_default("func")
    p.set_defaults(func=lambda args: run(args, plain))


# plausible ranges of the line simulator's settings, both ends included
LINE_SETTING_RANGES = {"robots": (1, 20), "spacing_mm": (1.0, 1e5), "tolerance_mm": (0.01, 1000.0)}
LINE_DEFAULTS = {"robots": 1, "spacing_mm": 1200.0, "controller": "tracking", "scheduler": "horizon",
                 "tolerance_mm": 15.0, "truth": None}


MAX_CLOCK_DISAGREEMENT_MM = 50.0    # median |stream reading − truth's reading at its t_s|


def check_one_run(stream: dict, truth, belt_csv) -> None:
    """The stream and its truth must come from one run: at each frame's ``t_s`` the true belt
    (``belt.csv``) reads what the frame latched, to the latch jitter (median over frames, so
    that encoder glitches do not count). Another run's truth, or a stream whose clock was
    shifted or rescaled (ms), gave 0 picks with exit 0."""
    import numpy as np

    from calib.errors import InputError
    from kinematics.belt import encoder_delta
    travel = np.interp(np.asarray(stream["t_s"], float), truth.t_s, truth.travel_mm)
    expected = (truth.enc0 + np.round(travel / truth.f).astype(np.int64)
                - truth.lost_at(np.asarray(stream["t_s"], float))) % (1 << truth.bits)
    off = np.abs(encoder_delta(stream["encoder"], expected, truth.bits))
    median_mm = float(np.median(off)) * truth.f if len(off) else 0.0
    if median_mm > MAX_CLOCK_DISAGREEMENT_MM:
        raise InputError(f"the stream's readings are {median_mm:.0f} mm (median) off this belt at "
                         "their t_s: the stream and the truth are not one run (another run's "
                         "truth, or t_s shifted or not in seconds?)", source=str(belt_csv),
                         field="t_s")


def run(args, plain) -> int:
    if not args.picks:
        from calib.errors import InputError
        given = [k for k, v in LINE_DEFAULTS.items() if getattr(args, k) != v]
        if given:
            raise InputError("a line-simulator option: it needs --picks PICKS.csv",
                             field="--" + given[0].replace("_", "-"))
        return plain(args)
    from calib.calfile import flagged_exit, load_calibration, warn_flagged_calibration
    from calib.errors import InputError
    from runtime.cli import REPLAY_NEEDS
    settings = [(n.dest, n.default) for n in REPLAY_NEEDS] + [("dedup", "track"), ("sieve", "bbox")]
    given = [d for d, default in settings if getattr(args, d) != default]
    if given:                           # the line simulator's own tracker ignored them
        raise InputError("has no effect with --picks (the line simulator tracks with the "
                         "default tracker and sieve)", field="--" + given[0].replace("_", "-"))
    from runtime.cli import check_runtime_calibration
    from runtime.picks import write_picks
    from runtime.replay import check_encoder_range, read_stream, write_targets
    from studies.line import LineConfig, read_truth, run_line, summary

    cal = load_calibration(args.calibration)
    flagged = warn_flagged_calibration(cal, args.calibration)
    check_runtime_calibration(cal, args.calibration)
    stream = read_stream(args.stream)
    check_encoder_range(stream, int(cal.encoder_bits), bool(cal.encoder_signed))
    if "t_s" not in stream:
        raise InputError("picks need time stamps: the stream has no t_s column",
                         source=args.stream, field="t_s")
    if "truth_id" not in stream:
        raise InputError("the line simulator judges picks against truth: no truth_id column",
                         source=args.stream, field="truth_id")
    d = Path(args.truth) if args.truth else Path(args.stream).parent
    if args.truth and not d.is_dir():
        raise InputError("is not a directory: --truth names the folder that holds truth.csv "
                         "and belt.csv", source=args.truth, field="--truth")
    for name in ("truth.csv", "belt.csv"):
        if not (d / name).is_file():
            raise InputError(f"{name} not found (the simulator's truth; see --truth)",
                             source=str(d / name))
    truth = read_truth(d / "truth.csv", d / "belt.csv", cal)
    check_one_run(stream, truth, d / "belt.csv")
    cfg = LineConfig(robots=args.robots, spacing_mm=args.spacing_mm, tolerance_mm=args.tolerance_mm,
                     controller=args.controller, scheduler=args.scheduler)
    res = run_line(cal, stream, truth, cfg)
    write_targets(args.output, res.replay["targets"], stream["class_names"])
    write_picks(args.picks, res.picks, stream["class_names"])
    s = summary(res, truth, stream)
    print(f"sortcal replay: {stream['n_frames']} frames, {len(res.replay['targets'])} targets; "
          f"{s['dispatched']} picks: {s['success']} success, {s['miss']} miss, "
          f"{s['cancelled']} cancelled; {s['already_picked']} of an already-picked lump, "
          f"{s['outside_workspace']} outside the workspace", file=sys.stderr)
    from runtime.cli import (encoder_slip, internal_errors, no_pick, not_one_scene,
                             reading_offset, small_reading_offset)
    return (internal_errors(res.replay["dropped"], "replay") or reading_offset(res.sorter, "replay")
            or small_reading_offset(res.sorter, "replay") or not_one_scene(res.sorter, "replay")
            or encoder_slip(res.sorter, "replay")
            or no_pick(s["pick_class_lumps_seen"], s["dispatched"], res.sorter, "replay")
            or flagged_exit(flagged, "replay"))

