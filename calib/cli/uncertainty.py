"""``sortcal uncertainty SESSION CAL.json --report DIR``: validated uncertainty of a calibration.

Writes ``DIR/index.html`` (self-contained, plots inlined) and ``DIR/summary.json``; prints the
verdict. See :mod:`calib.uncertainty`.
"""
from __future__ import annotations

import logging

from calib.option_effect import Needs
from calib.option_range import SEED_RANGE, declare_ranges

log = logging.getLogger(__name__)


def add_parser(sub) -> None:
    from calib.layout import LINE_TOLERANCE_MM
    p = sub.add_parser(
        "uncertainty", help="how accurate is this calibration, and where to touch next",
        description="Laplace and MCMC uncertainty of a joint calibration, grasp-error maps over "
                    "the reachable belt area (heights 0/75/150 mm), the next best touches, and "
                    "a comparison with the paper's methods; writes DIR/index.html and "
                    "DIR/summary.json.")
    p.add_argument("session", help="the session the calibration was made from")
    p.add_argument("calibration", help="sortcal-calibration/1 file (method joint or joint-rigid)")
    p.add_argument("--report", required=True, metavar="DIR", help="folder for index.html and "
                   "summary.json")
    p.add_argument("--tolerance-mm", type=float, default=LINE_TOLERANCE_MM,
                   help="go/no-go tolerance on the worst 95 %% grasp error (default 2 mm)")
    p.add_argument("--touches", type=int, default=5, help="next touches to recommend (default 5)")
    p.add_argument("--criterion", choices=("worst", "dopt"), default="worst",
                   help="next-touch criterion: lowest worst-case bound or D-optimal")
    p.add_argument("--no-mcmc", action="store_true", help="Laplace only")
    p.add_argument("--max-mcmc-seconds", type=float, default=35.0,
                   help="stop the sampler after this long (it then says it has not converged)")
    p.add_argument("--heights", type=float, nargs="+", default=[0.0, 75.0, 150.0],
                   metavar="MM", help="map heights above the belt (default 0 75 150)")
    p.add_argument("--map-step-mm", type=float, default=25.0)
    p.add_argument("--belt-y", type=float, nargs=2, metavar=("MIN", "MAX"),
                   help="belt y range of the map (default: the session's targets)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quiet", action="store_true", help="no progress bars, print only the verdict")
    declare_ranges(p, SETTING_RANGES)
    p.set_defaults(func=run_uncertainty)


# plausible ranges of the settings, both ends included (NaN is refused)
SETTING_RANGES = {"tolerance_mm": (1e-3, 1000.0), "touches": (0, 100), "heights": (0.0, 1000.0),
                  "map_step_mm": (1.0, 1000.0), "belt_y": (-1e4, 1e4),
                  "max_mcmc_seconds": (0.1, 1e5), "seed": SEED_RANGE}


def _mcmc_runs(no_mcmc) -> bool:
    return not no_mcmc


# the MCMC's time limit with --no-mcmc was ignored
UNCERTAINTY_NEEDS = (Needs("max_mcmc_seconds", 35.0, "no_mcmc", _mcmc_runs,
                           "the MCMC runs (leave out --no-mcmc)"),)


def run_uncertainty(args) -> int:
    import os
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    from calib.calfile import load_calibration
    from calib.errors import InputError
    from calib.session import load_session
    from calib.uncertainty.analysis import analyse
    from calib.uncertainty.report import write_report

    from calib.errors import check_increasing_pair
    from calib.option_effect import check_needs
    check_needs(args, UNCERTAINTY_NEEDS)
    check_increasing_pair(args, "belt_y")
    session = load_session(args.session)
    from calib.cli.calibrate import warn_flagged_camera
    warn_flagged_camera(session)       # the bound rests on the lens too (never silent)
    cal = load_calibration(args.calibration)
    if cal.camera_to_belt is None:
        raise InputError("the calibration has no camera_to_belt: grasp errors need sightings",
                         source=args.calibration, field="camera_to_belt")
    try:
        res = analyse(session, cal, mcmc=not args.no_mcmc, n_touches=args.touches,
                      tolerance_mm=args.tolerance_mm, heights_mm=tuple(args.heights),
                      map_step_mm=args.map_step_mm, y_range_mm=args.belt_y,
                      max_mcmc_seconds=args.max_mcmc_seconds, seed=args.seed,
                      progress=not args.quiet, criterion=args.criterion)
    except InputError as exc:      # the calibration's method or session: name its file
        if exc.source is not None:
            raise
        session_named = f": {args.session}" if exc.field == "provenance.session_sha256" else ""
        raise InputError(exc.reason + session_named, source=args.calibration,
                         field=exc.field) from None
    paths = write_report(res, args.report)
    s = res.summary
    print(s["verdict"]["headline"])
    print(s["verdict"]["decision"])
    if s.get("mcmc_text"):
        print(s["mcmc_text"])
    for w in s.get("warnings") or []:
        print(f"warning: {w}")
    if not args.quiet:
        if s["flagged_parameters"]:
            print(f"Laplace/MCMC flags on: {', '.join(s['flagged_parameters'])}")
        for i, t in enumerate(s["next_best"]["touches"], 1):
            print(f"  touch {i}: belt x {t['belt_x_mm']:.0f} y {t['belt_y_mm']:.0f} mm, height "
                  f"{t['height_mm']:g} mm -> worst u95 {t['worst_u95_mm_after']:.3f} mm")
        print(f"wrote {paths['html']} and {paths['summary']} "
              f"({s['timings_s']['total_s']:.1f} s)")
    if not s["verdict"]["valid"]:   # the report is written (it says why); the status says so
        import sys
        print("the uncertainty of this calibration is not valid (exit 3): "
              + "; ".join(s["verdict"]["not_valid_because"]), file=sys.stderr)
        return 3
    if not s["verdict"]["go"]:      # a valid bound above the tolerance: not usable on the line
        import sys
        print(f"sortcal uncertainty: NO-GO (exit 3): the worst 95 % grasp error "
              f"{s['verdict']['worst_u95_mm']:.2f} mm is above the {args.tolerance_mm:g} mm "
              "tolerance; touch where the report says next, calibrate and run it again",
              file=sys.stderr)
        return 3
    return 0
