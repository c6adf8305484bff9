"""``sortcal check``, ``calibrate`` and ``predict`` (docs/spec.md §5)."""
from __future__ import annotations

import sys

from calib.errors import InputError
from calib.layout import LINE_TOLERANCE_MM
from calib.option_range import declare_ranges

METHOD_CHOICES = ("joint", "joint-rigid", "paper", "paper-lsq", "traditional")


def add_parser(sub) -> None:
    p = sub.add_parser("check", help="validate a session and print what it holds",
                       description="Validate a sortcal-session/1 file or CSV directory; print "
                                   "counts per observation type and the largest disagreement "
                                   "between joints and pendant TCP under the nominal model.")
    p.add_argument("session", help="session JSON file or directory (session.json + CSV files)")
    p.set_defaults(func=run_check)

    p = sub.add_parser("calibrate", help="calibrate belt, camera, encoder (and robot) from a session",
                       description="Calibrate from a session and write a sortcal-calibration/1 "
                                   "file. 'joint' (default) fits belt, camera, encoder scale and "
                                   "the Delta's geometric errors in one least-squares problem; "
                                   "'joint-rigid' the same without the Delta errors; 'paper', "
                                   "'paper-lsq' and 'traditional' are the paper's methods.")
    p.add_argument("session")
    p.add_argument("-o", "--output", required=True, help="calibration file to write")
    p.add_argument("--method", choices=METHOD_CHOICES, default="joint")
    p.add_argument("--loss", choices=("huber", "cauchy", "linear"), default="huber",
                   help="robust loss of the joint fit (default huber)")
    p.add_argument("--touch-noise", type=float, default=0.25, metavar="MM",
                   help="σ of a touch per axis (default 0.25 mm)")
    p.add_argument("--pixel-noise", type=float, default=0.3, metavar="PX",
                   help="σ of a pixel sighting (default 0.3 px)")
    p.add_argument("--xyz-noise", type=float, nargs=2, default=(0.1, 0.4),
                   metavar=("LATERAL_MM", "DEPTH_MM"),
                   help="σ of a camera_xyz sighting across and along the view ray (0.1 0.4)")
    p.add_argument("--prior-length", type=float, default=2.0, metavar="MM",
                   help="manufacturing tolerance (1σ) of radii and arm lengths (default 2 mm)")
    p.add_argument("--prior-angle", type=float, default=0.5, metavar="DEG",
                   help="tolerance (1σ) of motor azimuths and joint zeros (default 0.5 deg)")
    p.add_argument("--tolerance-mm", type=float, default=LINE_TOLERANCE_MM, metavar="MM",
                   help="exit 3 (nothing written) when the 95 %% grasp-error bound exceeds this "
                        "over more than 5 %% of the workspace (default %(default)g mm, as "
                        "'sortcal uncertainty')")
    p.add_argument("--belt-y", type=float, nargs=2, metavar=("MIN", "MAX"),
                   help="belt y range of the workspace the check covers (default: the span of "
                        "the session's targets)")
    p.add_argument("--quiet", action="store_true", help="print nothing but errors")
    declare_ranges(p, FIT_SETTING_RANGES)
    p.set_defaults(func=run_calibrate)

    p = sub.add_parser("predict", help="sightings → robot targets and commands",
                       description="Predict robot-frame targets and nominal-controller commands "
                                   "for sightings. Input columns: id, encoder_seen, encoder_now, "
                                   "[height], and u, v or cam_x, cam_y, cam_z. Output columns: "
                                   "id, x, y, z, cmd_x, cmd_y, cmd_z, reachable, u95_mm.")
    p.add_argument("calibration")
    p.add_argument("sightings", help="CSV of sightings")
    p.add_argument("-o", "--output", help="CSV to write (default: standard output)")
    p.set_defaults(func=run_predict)


def camera_flags(session) -> list | None:
    """The reasons a camera pasted from a ``sortcal intrinsics`` file that exited 3 carries
    (``trusted: false``, ``warnings``); None for a camera not flagged."""
    camera = session.raw.get("camera") if isinstance(session.raw, dict) else None
    if not isinstance(camera, dict):
        return None
    reasons = camera.get("warnings")
    reasons = [str(r) for r in reasons] if isinstance(reasons, list) else []
    if camera.get("trusted") is False or reasons:
        return reasons or ["trusted: false"]
    return None


def warn_flagged_camera(session) -> None:
    """A flagged camera (:func:`camera_flags`) is used, but never silently: its reasons go to
    stderr (docs/spec.md §13)."""
    from calib.calfile import flag_text
    reasons = camera_flags(session)
    if reasons:
        print("warning: the session's camera was flagged by sortcal intrinsics (exit 3): "
              + flag_text(reasons)
              + " — check the intrinsics before trusting what the camera sees", file=sys.stderr)


def run_check(args) -> int:
    from calib.session import load_session

    s = load_session(args.session)
    warn_flagged_camera(s)
    counts = s.counts()
    print(f"session {args.session}: valid sortcal-session/1")
    print(f"  targets            {counts['targets']}")
    print(f"  touch              {counts['touch']}")
    print(f"  sight (pixel)      {counts['sight_pixel']}")
    print(f"  sight (camera_xyz) {counts['sight_camera_xyz']}")
    both = s.touches.with_both
    if both.any():
        gap = s.touch_disagreement_mm()[both]
        print(f"  largest joints/tcp disagreement (nominal model): {gap.max():.4f} mm "
              f"over {int(both.sum())} touches with both")
    else:
        print("  no touch carries both joints_deg and tcp")
    if s.duplicates:
        print(f"  exact duplicates    {len(s.duplicates)} (counted once): "
              + "; ".join(s.duplicates[:3]) + (" …" if len(s.duplicates) > 3 else ""))
    return 0


def run_calibrate(args) -> int:
    try:
        return _calibrate(args)
    except SolverFailure as exc:
        from calib.verdict import EXIT_UNTRUSTED
        for reason in exc.args:
            print(f"untrusted: {reason}", file=sys.stderr)
        print("the calibration cannot be trusted: nothing written (exit 3)", file=sys.stderr)
        return EXIT_UNTRUSTED


def _calibrate(args) -> int:
    import os
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    from calib.session import load_session

    paper_family = args.method in ("paper", "paper-lsq", "traditional")
    if paper_family:
        _check_paper_settings(args)          # options first, before the session is read
    session = load_session(args.session)
    warn_flagged_camera(session)
    result = None
    if paper_family:
        from calib.paper import calibrate_paper
        cal = calibrate_paper(session, args.method)
    else:
        from calib.joint import NoiseModel, solve_joint
        from calib.params import Priors
        _check_fit_settings(args)
        noise = NoiseModel(args.touch_noise, args.pixel_noise, *args.xyz_noise)
        L, A = args.prior_length, args.prior_angle
        def solve(s):
            return solve_joint(s, with_delta=(args.method == "joint"), loss=args.loss,
                               noise=noise, priors=Priors(L, L, L, A, A))
        def fit(s):
            return solve(s).calibration
        result = _numerically(solve, session)
        cal = result.calibration
    from calib.verdict import report     # exit 3, nothing written, when it cannot be trusted
    if status := report(cal, quiet=args.quiet):
        return status
    if args.method in ("joint", "joint-rigid"):
        from calib.intrinsic_uncertainty import add_intrinsic_refits
        # u95 with the camera's covariance, if any
        _numerically(lambda s: add_intrinsic_refits(cal, s, fit), session)
    if why := _imprecise(args, session, cal, result):
        from calib.verdict import EXIT_UNTRUSTED
        print(f"untrusted: {why}", file=sys.stderr)
        print("the calibration cannot be trusted: nothing written (exit 3)", file=sys.stderr)
        return EXIT_UNTRUSTED
    if cal.camera_to_belt is None:
        print("warning: the session has no sightings: the calibration has no camera_to_belt, "
              "so predict, replay and run refuse it (touch-only use)", file=sys.stderr)
    if reasons := camera_flags(session):
        cal.provenance["camera_flagged"] = reasons    # predict, replay and run repeat them
    cal.save(args.output)
    if not args.quiet:
        _print_summary(cal, args.output)
    from calib.calfile import flagged_exit
    from calib.verdict import EXIT_UNTRUSTED
    return flagged_exit(EXIT_UNTRUSTED if reasons else 0, "calibrate")


def _imprecise(args, session, cal, result) -> str | None:
    """Why a trusted joint calibration is too coarse for the workspace (calib.precision), from
    the fit's own uncertainty context (``result``: its :class:`calib.joint.JointResult`)."""
    if args.method not in ("joint", "joint-rigid") or cal.camera_to_belt is None:
        return None
    from calib.precision import problem
    from calib.uncertainty.context import context_from_fit
    return problem(session, cal, args.tolerance_mm, args.belt_y, context_from_fit(result))


class SolverFailure(Exception):
    """The joint fit broke down numerically (exit 3, nothing written); ``args``: the reasons."""


def _numerically(step, session):
    """``step(session)``; a numerical breakdown of the solver (a linear-algebra routine that
    does not converge, on NaN or wildly inconsistent data) becomes the exit-3 verdict."""
    import numpy as np
    try:
        return step(session)
    except (np.linalg.LinAlgError, FloatingPointError) as exc:
        from calib.joint import breakdown_words, start_words
        start = start_words(getattr(exc, "start_problems", None))
        raise SolverFailure(*([start] if start else []), breakdown_words(exc)) from None


# plausible ranges of the joint fit's settings (σ of a measurement, 1σ tolerances)
FIT_SETTING_RANGES = {"touch_noise": (1e-4, 100.0), "pixel_noise": (1e-4, 100.0),
                      "xyz_noise": (1e-4, 100.0), "prior_length": (1e-4, 1000.0),
                      "prior_angle": (1e-4, 90.0), "tolerance_mm": (1e-3, 1000.0),
                      "belt_y": (-1e4, 1e4)}


JOINT_ONLY = {"loss": "huber", "touch_noise": 0.25, "pixel_noise": 0.3, "xyz_noise": (0.1, 0.4),
              "prior_length": 2.0, "prior_angle": 0.5, "tolerance_mm": LINE_TOLERANCE_MM,
              "belt_y": None}     # the joint fit's settings, defaults


def _check_paper_settings(args) -> None:
    """The paper's methods have no loss, noise or priors: such a setting, given, was ignored."""
    for name, default in JOINT_ONLY.items():
        value = getattr(args, name)
        if (tuple(value) if isinstance(value, list) else value) != default:
            raise InputError(f"only the joint methods use it (--method {args.method} has no "
                             "loss, noise model or priors)", field="--" + name.replace("_", "-"))


def _check_fit_settings(args) -> None:
    """Every noise and prior setting a finite number inside its plausible range."""
    from calib.errors import check_increasing_pair
    check_increasing_pair(args, "belt_y")


def _print_summary(cal, path) -> None:
    import numpy as np
    from kinematics.se3 import orthonormalize, rotation_angle_deg

    H = cal.belt_to_robot
    yaw = np.degrees(np.arctan2(H[1, 0], H[0, 0]))
    tilt = np.degrees(np.arccos(np.clip(H[2, 2], -1, 1)))
    print(f"wrote {path} (method {cal.method})")
    print(f"  belt X_C yaw to robot x {yaw:+.4f} deg, belt normal tilt {tilt:.4f} deg, "
          f"belt plane z at origin {H[2, 3]:.3f} mm")
    print(f"  encoder scale {cal.encoder_scale_mm_per_count:.7f} mm/count")
    if cal.camera_to_belt is not None:
        C = cal.camera_to_belt
        tilt_deg = rotation_angle_deg(orthonormalize(C[:3, :3]) @ np.diag([1, -1, -1]))
        print(f"  camera centre in belt frame {np.round(C[:3, 3], 2).tolist()} mm, "
              f"view axis tilt {tilt_deg:.3f} deg")
    res = cal.residuals or {}
    for key in ("touch_rms_mm", "pixel_rms_px", "camera_xyz_rms_mm"):
        if key in res and res[key] is not None:
            print(f"  {key} {res[key]:.4f}")
    assumed, estimated = res.get("noise_assumed"), res.get("noise_estimated")
    if assumed and estimated:
        pairs = [("touch", "touch_mm", "mm"), ("pixel", "pixel_px", "px"),
                 ("camera_xyz lateral", "xyz_lateral_mm", "mm")]
        text = ", ".join(f"{label} {estimated[k]:.3f} {u} (assumed {assumed[k]:.3f})"
                         for label, k, u in pairs if abs(estimated[k] - assumed[k]) > 1e-12)
        if text:
            print(f"  noise re-estimated from the residuals: {text}")
        worst = max(estimated[k] / assumed[k] for _, k, _ in pairs)
        if worst > 1.3:
            print(f"  warning: residuals {worst:.1f}x larger than the assumed noise: either the "
                  "noise settings are too small or the model does not fit (with "
                  "--method joint-rigid, the robot's own errors are not modelled)")
    flagged = res.get("outliers") or []
    if flagged:
        print(f"  outliers flagged and excluded: {len(flagged)} "
              + ", ".join(f"obs {o['observation']} ({o['type']} {o['target']})" for o in flagged[:10]))


def run_predict(args) -> int:
    from calib.calfile import flagged_exit, load_calibration, warn_flagged_calibration
    from calib.predict import (check_covariance_names, check_rows, format_predictions, predict,
                               read_sightings_csv, write_predictions)

    cal = load_calibration(args.calibration)
    flagged = warn_flagged_calibration(cal, args.calibration)
    if cal.covariance is not None:
        check_covariance_names(cal, args.calibration)
    rows = read_sightings_csv(args.sightings)
    check_rows(cal, rows)
    if cal.camera_to_belt is None:
        raise InputError("calibration has no camera_to_belt: it cannot use sightings",
                         source=args.calibration, field="camera_to_belt")
    if rows.is_pixel.any() and cal.camera is None:
        raise InputError("pixel sightings need camera intrinsics, which this calibration lacks",
                         source=args.calibration, field="camera")
    result = predict(cal, rows)
    if args.output:
        write_predictions(args.output, result)
    else:
        sys.stdout.write(format_predictions(result))
    return flagged_exit(flagged, "predict")
