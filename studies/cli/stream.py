"""``sortcal simulate-stream -o DIR [--lumps N] [--seed S] ...``: a detection stream from the
virtual cell (:mod:`studies.stream`) with ground truth.

Writes ``DIR/stream.csv`` (the STREAM format of ``sortcal replay`` with ``t_s``, plus a
``truth_id`` column: the lump each detection came from, −1 for a spurious blob),
``DIR/truth.csv`` (``lump, encoder, x_belt, y_belt, radius_mm, height_mm, class``: the lump's
true top centre in belt coordinates at that reading), ``DIR/belt.csv`` (``t_s, travel_mm,
encoder``: the true belt against time) and ``DIR/calibration.json`` (the cell's true
calibration), so that ``sortcal replay DIR/calibration.json DIR/stream.csv -o targets.csv
--picks picks.csv`` works end to end. Belt profiles: steady, ramps, stops, reversals of any
length (with an acceleration limit), encoder glitches.
"""
from __future__ import annotations

import argparse
import json

from calib.option_effect import Needs, check_needs


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("simulate-stream", help="simulate a detection stream with truth",
                              description=__doc__.split("\n\n")[0] + "\n\n" + __doc__.split("\n\n")[1],
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("-o", "--output", required=True, metavar="DIR")
    p.add_argument("--lumps", type=int, default=1000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--belt-speed-mm-s", type=float, default=500.0)
    p.add_argument("--fps", type=float, default=7.0)
    p.add_argument("--p-miss", type=float, default=0.03, help="probability a detection is missed")
    p.add_argument("--spurious-per-frame", type=float, default=0.1, help="mean spurious blobs per frame")
    p.add_argument("--pixel-sigma-px", type=float, default=1.0)
    p.add_argument("--jitter-counts", type=float, default=10.0, help="encoder latch jitter σ")
    p.add_argument("--p-touch", type=float, default=0.25, help="probability a lump touches the previous one")
    p.add_argument("--gap-mean-mm", type=float, default=60.0)
    p.add_argument("--stop-every-s", type=float, default=0.0, help="belt stops every … s (0: never)")
    p.add_argument("--reverse-every-s", type=float, default=0.0, help="short reversal every … s")
    p.add_argument("--reverse-mm", type=float, default=100.0, help="length of each reversal (mm)")
    p.add_argument("--stop-s", type=float, default=2.0, help="length of each stop (s)")
    p.add_argument("--accel-mm-s2", type=float, default=0.0,
                   help="belt acceleration limit for stops, starts, reversals (0: at once)")
    p.add_argument("--ramp-to-mm-s", type=float, default=0.0,
                   help="> 0: the speed ramps between --belt-speed-mm-s and this, and back")
    p.add_argument("--ramp-period-s", type=float, default=20.0, help="period of the ramp (s)")
    p.add_argument("--p-glitch", type=float, default=0.0,
                   help="probability a frame's encoder latch is garbage (a random reading)")
    p.add_argument("--k1", type=float, default=0.0, help="radial distortion of the camera")
    p.add_argument("--from-cell", action="store_true",
                   help="take the true calibration from studies.cell (the virtual calibration "
                        "cell, seeded with --seed) instead of this module's fixed layout")
    from calib.option_range import declare_ranges
    declare_ranges(p, SETTING_RANGES)
    p.set_defaults(func=run)
    from studies.cli.line import extend_replay     # `sortcal replay --picks` (the line simulator)
    extend_replay(subparsers)


# plausible ranges of the simulation's settings, both ends included
SETTING_RANGES = {"lumps": (1, 10_000_000), "seed": (0, 2**63 - 1),
                  "belt_speed_mm_s": (1.0, 10_000.0), "fps": (0.1, 1000.0),
                  "p_miss": (0.0, 1.0), "spurious_per_frame": (0.0, 100.0),
                  "pixel_sigma_px": (0.0, 100.0), "jitter_counts": (0.0, 1e6), "p_touch": (0.0, 1.0),
                  "gap_mean_mm": (0.0, 1e5), "stop_every_s": (0.0, 1e6), "reverse_every_s": (0.0, 1e6),
                  "reverse_mm": (0.0, 1e5), "stop_s": (0.0, 1e4), "accel_mm_s2": (0.0, 1e6),
                  "ramp_to_mm_s": (0.0, 1e4), "ramp_period_s": (1e-3, 1e6), "p_glitch": (0.0, 1.0),
                  "k1": (-1.0, 1.0)}


def _positive(v) -> bool:
    return v > 0


# an option that shapes a profile only when another is > 0; given alone it was silently ignored
DEPENDENT_OPTIONS = (Needs("stop_s", 2.0, "stop_every_s", _positive, "--stop-every-s is > 0"),
                     Needs("reverse_mm", 100.0, "reverse_every_s", _positive,
                           "--reverse-every-s is > 0"),
                     Needs("ramp_period_s", 20.0, "ramp_to_mm_s", _positive,
                           "--ramp-to-mm-s is > 0"))


def check_dependent_options(args) -> None:
    from calib.errors import InputError
    check_needs(args, DEPENDENT_OPTIONS)
    if args.from_cell and args.k1 != 0.0:
        raise InputError("has no effect with --from-cell (the cell's own lens is used)",
                         field="--k1")


PROFILE_CHECK_S = 600.0      # the belt profile is judged over its first ten minutes
MIN_MEAN_SPEED = 0.05        # … and must carry the lumps at 5 % of --belt-speed-mm-s or more


def check_belt_moves(cfg) -> None:
    """Stops longer than their period, reversals that undo the travel between them, or an
    acceleration limit the belt never gets going with: the simulation looped forever waiting
    for the belt to carry the lumps through the view (a hang)."""
    from calib.errors import InputError
    from studies.stream import belt_motion_truth
    if cfg.stop_every_s > 0 and cfg.stop_s >= cfg.stop_every_s:
        raise InputError(f"stops of {cfg.stop_s:g} s every {cfg.stop_every_s:g} s "
                         "(--stop-every-s): the belt never moves", field="--stop-s")
    if cfg.reverse_every_s > 0 and 2 * cfg.reverse_mm >= cfg.belt_speed_mm_s * cfg.reverse_every_s:
        raise InputError(f"reversals of {cfg.reverse_mm:g} mm every {cfg.reverse_every_s:g} s "
                         f"(--reverse-every-s) at {cfg.belt_speed_mm_s:g} mm/s undo the travel "
                         "between them",
                         field="--reverse-mm")
    t, travel = belt_motion_truth(cfg, PROFILE_CHECK_S)
    mean = travel[-1] / t[-1]
    if mean < MIN_MEAN_SPEED * cfg.belt_speed_mm_s:
        raise InputError(f"with these settings the belt averages {mean:.3g} mm/s over its first "
                         f"{PROFILE_CHECK_S:g} s (< {100 * MIN_MEAN_SPEED:g} % of "
                         "--belt-speed-mm-s): it would carry the lumps nowhere",
                         field="--accel-mm-s2" if cfg.accel_mm_s2 > 0 else "--stop-s")


def run(args) -> int:
    from studies.stream import StreamConfig, simulate_stream, write_stream

    check_dependent_options(args)
    cfg = StreamConfig(lumps=args.lumps, seed=args.seed, belt_speed_mm_s=args.belt_speed_mm_s,
                       fps=args.fps, p_miss=args.p_miss, spurious_per_frame=args.spurious_per_frame,
                       pixel_sigma_px=args.pixel_sigma_px, jitter_counts=args.jitter_counts,
                       p_touch=args.p_touch, gap_mean_mm=args.gap_mean_mm,
                       stop_every_s=args.stop_every_s, reverse_every_s=args.reverse_every_s,
                       reverse_mm=args.reverse_mm, k1=args.k1, stop_s=args.stop_s,
                       accel_mm_s2=args.accel_mm_s2, ramp_to_mm_s=args.ramp_to_mm_s,
                       ramp_period_s=args.ramp_period_s, p_glitch=args.p_glitch)
    check_belt_moves(cfg)
    cal = None
    if args.from_cell:
        from studies.cell import CellConfig, make_cell   # optional: another module's cell
        cal = make_cell(CellConfig(seed=args.seed)).truth_calibration()
    info = write_stream(simulate_stream(cfg, cal=cal), args.output)
    print(json.dumps(info))
    return 0
