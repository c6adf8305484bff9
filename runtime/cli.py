"""``sortcal replay CAL STREAM.csv -o TARGETS.csv [--dedup paper|track]``; ``sortcal run`` (the
sorter on the line, :data:`RUN_DESCRIPTION`).

Replays a recorded (or simulated) detection stream through the runtime — validation, sieving,
transform to belt coordinates with parallax correction, de-duplication — and writes one row per
lump.

STREAM.csv (input), one row per detection, header required, columns in any order, extra
columns ignored (e.g. ``truth_id`` of ``sortcal simulate-stream``):

====================  ====================================================================
``frame``             frame number (integer); rows of a frame are contiguous, frames ascend
``encoder``           the raw encoder reading latched with the frame (integer counts; the
                      calibration's ``encoder.bits`` say where it wraps); same on all rows of
                      a frame
``u``, ``v``          blob centroid, pixels (OpenCV convention). Empty on the one row of a
                      frame without detections
``radius_px``         blob *extent* radius, pixels: the largest distance from the centroid to
                      a pixel of the blob (so the blob lies inside centroid ± radius_px)
``height``            estimated height of the lump's top surface above the belt, mm (the
                      pixel is back-projected onto the plane at this height)
``class``             class label (e.g. ``coal``, ``gangue``); may be empty
``t_s``               optional: the frame's capture time, seconds on a monotonic clock (the
                      same on every row of a frame, never decreasing). Belt speed is measured
                      from encoder readings and these times only: without them belt positions
                      are exact but no pick intercept can be planned
====================  ====================================================================

TARGETS.csv (output), one row per lump (``--dedup track``: per confirmed track, i.e. seen at
least ``--min-hits`` times; ``--dedup paper``: per detection that Eq. 18 did not discard),
sorted by ``target``:

====================  ====================================================================
``target``            target id (integer, in order of first sighting)
``frame``, ``encoder``  the frame and reading of the lump's last sighting
``x_belt``, ``y_belt``  belt-frame position of the lump's top centre at that reading, mm
                      (track: the fused estimate of all sightings; paper: its one sighting)
``height``            top-surface height, mm (track: mean of the sightings)
``sightings``         number of detections fused into the target (paper: 1)
``class``             majority class of the sightings
====================  ====================================================================

A lump's belt position at a later reading E is ``x_belt + f·Δ(E, encoder)`` (docs/spec.md §1).
Numeric values that parse but are unusable (NaN, outside the image, radius ≤ 0, negative
height) are dropped and counted on stderr; text that does not parse, missing columns, frames
out of order or an encoder that changes within a frame are errors naming the row and field
(exit status 2). The output is written atomically.

With ``--picks PICKS.csv`` the stream also runs through the line simulator (``studies.line``:
virtual Deltas, grippers judged against the stream's truth) and the picks are written (format
in docs/spec.md §10); see ``--robots``, ``--spacing-mm``, ``--controller``, ``--scheduler``.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys

from calib.option_effect import Needs, check_needs

log = logging.getLogger(__name__)

# ``sortcal run --calibration CAL --source SOURCE --controller URL [--realtime]`` (spec §12)
RUN_DESCRIPTION = """\
The sorter as a long-running process: frames from SOURCE through the runtime, one target per
lump over the link to the controller, outcomes back. SOURCE is a detection stream (STREAM.csv,
with ``t_s`` or paced by ``--fps``), a directory of images with ``frames.csv``
(``image, encoder[, t_s]``; detected by ``perception``), a video file or ``camera:N``
(OpenCV VideoCapture; encoder readings then come from ``--encoder-csv``). Without
``--realtime`` it runs as fast as it can on the stream's clock. SIGTERM/SIGINT: stop taking
frames, finish the targets still reachable, write the log, exit 0.
"""


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "replay", help="replay a detection stream: one target row per lump",
        description=__doc__.split("\n\n")[1],
        epilog=__doc__[__doc__.index("STREAM.csv (input)"):],
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("calibration", metavar="CAL", help="sortcal-calibration/1 file")
    p.add_argument("stream", metavar="STREAM.csv", help="detections (see the format below)")
    p.add_argument("-o", "--output", required=True, metavar="TARGETS.csv")
    p.add_argument("--dedup", choices=("track", "paper"), default="track",
                   help="track: our belt tracker (default); paper: Eq. 18 of the paper")
    p.add_argument("--sieve", choices=("bbox", "paper"), default="bbox",
                   help="bbox: drop blobs touching the image ends (default); paper: centroid "
                        "in [r, L - r]")
    p.add_argument("--delta-mm", type=float, default=10.0, help="Eq. 18 tolerance (paper mode)")
    p.add_argument("--r-max-mm", type=float, default=100.0, help="largest lump radius (paper sieve)")
    p.add_argument("--gate-mm", type=float, default=None, help="smallest association gate (track)")
    p.add_argument("--min-hits", type=int, default=None, help="sightings to confirm a lump (track)")
    from calib.option_range import declare_ranges
    declare_ranges(p, SETTING_RANGES)
    p.set_defaults(func=run_replay)
    add_run_parser(subparsers)        # sortcal run (spec §12)


# plausible ranges of replay's settings, both ends included
SETTING_RANGES = {"delta_mm": (1e-3, 1000.0), "r_max_mm": (1.0, 5000.0),
                  "gate_mm": (1e-3, 5000.0), "min_hits": (1, 1000)}


def _is(value):
    return lambda v: v == value


# replay's settings act with one de-duplication or sieve only (the other's were ignored)
REPLAY_NEEDS = (Needs("delta_mm", 10.0, "dedup", _is("paper"), "--dedup paper"),
                Needs("r_max_mm", 100.0, "sieve", _is("paper"), "--sieve paper"),
                Needs("gate_mm", None, "dedup", _is("track"), "--dedup track (the default)"),
                Needs("min_hits", None, "dedup", _is("track"), "--dedup track (the default)"))


def run_replay(args) -> int:
    from calib.calfile import flagged_exit, load_calibration, warn_flagged_calibration
    from runtime.replay import check_encoder_range, read_stream, replay, write_targets
    from runtime.tracker_config import GATE_MAX_MM

    check_needs(args, REPLAY_NEEDS)
    cal = load_calibration(args.calibration)
    flagged = warn_flagged_calibration(cal, args.calibration)
    check_runtime_calibration(cal, args.calibration, picks=False)    # belt positions only
    stream = read_stream(args.stream)
    check_encoder_range(stream, int(cal.encoder_bits), bool(cal.encoder_signed))
    overrides = {}
    if args.gate_mm is not None:
        overrides["gate_min_mm"] = args.gate_mm
        overrides["gate_max_mm"] = max(args.gate_mm, GATE_MAX_MM)
    if args.min_hits is not None:
        overrides["min_hits"] = args.min_hits
    result = replay(cal, stream, dedup=args.dedup, sieve=args.sieve, delta_mm=args.delta_mm,
                    r_max_mm=args.r_max_mm, tracker_overrides=overrides)
    check_min_hits_honoured(args.min_hits, result["sorter"])
    write_targets(args.output, result["targets"], stream["class_names"])
    dropped = {k: v for k, v in result["dropped"].items() if v}
    print(f"sortcal replay: {stream['n_frames']} frames, {stream['n_detections']} detections, "
          f"{len(result['targets'])} targets; dropped {dropped or 'none'}; "
          f"{result['seconds']:.2f} s (tracker: {result['sorter'].tracker.backend})", file=sys.stderr)
    return (internal_errors(result["dropped"], "replay") or not_one_scene(result["sorter"], "replay")
            or encoder_slip(result["sorter"], "replay")
            or no_target(stream["n_detections"], result, "replay") or flagged_exit(flagged, "replay"))


def check_min_hits_honoured(min_hits, sorter) -> None:
    """``--min-hits N`` asked for N sightings before a lump is a target; where the belt moves
    so far per frame that the largest lump is seen fewer times in full view, the runtime
    confirms on what it gets (right for its default, a belt too fast for the frame rate: lumps
    would be lost otherwise). An N asked for and not honoured is refused, exit 2, before
    TARGETS.csv is written (before: ``--min-hits 1000`` on 79 frames wrote targets confirmed on
    5 sightings, exit 0 with a warning that blamed the belt)."""
    from calib.errors import InputError
    got = sorter.fast["confirmed_on"]
    if min_hits is None or got is None:
        return
    raise InputError(f"{min_hits} sightings asked for, but the belt moves up to "
                     f"{sorter.fast['step_mm']:.0f} mm per frame and the largest lump is seen only "
                     f"{got} time(s) in full view: at most {got} can be honoured on this stream",
                     field="--min-hits")


def check_runtime_calibration(cal, path, picks: bool = True) -> None:
    """The runtime needs a camera and, to plan ``picks``, one looking upstream of the robot
    along X_C: exit 2 otherwise (belt positions, TARGETS.csv, are right either way).
    A cell whose encoder counts down as the belt runs has X_C pointing upstream (docs/spec.md
    §1 defines it by the count); the runtime carries lumps along +X_C and, before, tracked
    every lump and picked none, exit 0."""
    from calib.errors import InputError
    from runtime.transform import FrameTransform
    if cal.camera_to_belt is None or cal.camera is None:
        raise InputError("the calibration has no camera_to_belt/camera: it cannot use pixel "
                         "detections", source=str(path), field="camera_to_belt")
    past = FrameTransform(cal).view_downstream_of_robot() if picks else None
    if past is not None:
        raise InputError(f"the camera sees belt x {past[0]:.0f} to {past[1]:.0f} mm, past the robot "
                         "(belt x 0) along X_C: lumps reach the robot only while the encoder "
                         "counts down, and the runtime carries them the way the count grows "
                         "(docs/spec.md §1, §10.2): reverse the encoder's count direction (swap "
                         "its A and B channels) and calibrate again", source=str(path),
                         field="camera_to_belt")


PUSH_PERIOD_MS_DEFAULT = 20.0
PUSH_PERIOD_MS = (1.0, 1000.0)    # a controller pushing faster floods the link; slower is stale


def add_run_parser(subparsers) -> None:
    p = subparsers.add_parser("run", help="the sorter on the line: frames in, targets to the controller",
                              description=RUN_DESCRIPTION,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--calibration", required=True, metavar="CAL", help="sortcal-calibration/1 file")
    p.add_argument("--source", required=True, metavar="SOURCE",
                   help="STREAM.csv | IMAGE_DIR | VIDEO | camera:N")
    p.add_argument("--controller", required=True, metavar="URL",
                   help="tcp://HOST:PORT or opc.tcp://HOST:PORT")
    p.add_argument("--realtime", action="store_true", help="pace frames on the wall clock")
    p.add_argument("--fps", type=float, default=7.0, help="frame rate when frames carry no t_s (7)")
    p.add_argument("--pick-class", default="gangue", help="class to pick (gangue)")
    p.add_argument("--log", metavar="LOG.jsonl", help="JSON-lines event log")
    p.add_argument("--status-every-s", type=float, default=5.0, help="status line period (5 s)")
    p.add_argument("--status-http", metavar="HOST:PORT",
                   help="serve counters and health as JSON on http://HOST:PORT/status "
                        "(IPv6: [::1]:PORT)")
    p.add_argument("--status-token", metavar="TOKEN",
                   help="bearer token the status endpoint requires (needed beyond loopback)")
    p.add_argument("--pki", metavar="DIR", help="OPC UA: client certificate client.pem/.key, "
                   "server certificate server.pem")
    p.add_argument("--drift", action="store_true", help="run the drift watch")
    p.add_argument("--encoder-csv", metavar="CSV", help="camera/video: encoder readings per frame")
    p.add_argument("--encoder", choices=("stream", "controller", "pushed"), default="stream",
                   help="the robot's encoder reading when a pick is planned: predicted from the last "
                        "frame's (stream, default), read from the controller over the link with its "
                        "time stamp and the robot's state (controller: a round trip per pick), or the "
                        "latest of the readings the controller pushes (pushed: no round trip)")
    p.add_argument("--push-period-ms", type=float, default=None, metavar="MS",
                   help="--encoder pushed: the period the controller pushes its readings at "
                        f"({PUSH_PERIOD_MS[0]:g}–{PUSH_PERIOD_MS[1]:g} ms, default "
                        f"{PUSH_PERIOD_MS_DEFAULT:g}; a reading older than 3 periods, at least 50 "
                        "ms, is stale)")
    from calib.option_range import declare_ranges
    declare_ranges(p, RUN_SETTING_RANGES)
    p.set_defaults(func=run_line)


# both ends included: a frame every 10 s at the slowest, a status line at most 10 times a second
RUN_SETTING_RANGES = {"fps": (0.1, 1000.0), "status_every_s": (0.1, 1e6),
                      "push_period_ms": PUSH_PERIOD_MS}


def run_line(args) -> int:
    import signal

    from calib.calfile import flagged_exit, load_calibration, warn_flagged_calibration
    from calib.errors import InputError
    from runtime import link as linkmod
    from runtime.run import LineProcess
    from runtime.sources import open_source

    try:
        scheme, _, _ = linkmod.parse_url(args.controller)
    except ValueError as exc:
        raise InputError(str(exc), field="--controller") from None
    if scheme == "opc.tcp" and not args.pki:
        raise InputError("an OPC UA controller needs --pki DIR (client.pem, client-key.pem, "
                         "server.pem)", field="--pki")
    check_run_options(args, scheme)
    cal = load_calibration(args.calibration)
    flagged = warn_flagged_calibration(cal, args.calibration)
    check_runtime_calibration(cal, args.calibration)
    source = open_source(args.source, cal, fps=args.fps, encoder_csv=args.encoder_csv)
    names = tuple(getattr(source, "class_names", ()) or ())
    if names and args.pick_class not in names:        # was a warning: nothing picked, exit 0
        raise InputError(f"{args.pick_class!r}: the source has no such class (it has "
                         f"{', '.join(names)}): nothing would be picked", field="--pick-class")
    conveyor = {"mm_per_count": float(cal.encoder_scale_mm_per_count), "bits": int(cal.encoder_bits),
                "signed": bool(cal.encoder_signed),
                "belt_dir": [float(x) for x in cal.belt_to_robot[:3, 0]]}
    options = {"conveyor": conveyor, "wall_clock": bool(args.realtime)}
    if args.encoder == "pushed":
        options["push_period_s"] = (args.push_period_ms or PUSH_PERIOD_MS_DEFAULT) / 1e3
    if scheme == "opc.tcp":
        options["pki_dir"] = args.pki
    drift = None
    if args.drift:
        from runtime.drift import DriftWatch
        drift = DriftWatch(cal)
    link = linkmod.connect(args.controller, **options)
    proc = LineProcess(cal, link, source.class_names, pick_class=args.pick_class,
                       realtime=args.realtime, log_path=args.log, drift=drift,
                       status_every_s=args.status_every_s, status_out=sys.stderr, encoder=args.encoder)
    http = None
    if args.status_http:
        from runtime.status_http import StatusServer
        try:
            http = StatusServer(args.status_http, proc.status, token=args.status_token)
        except OSError as exc:
            link.close()
            raise InputError(f"cannot listen on {args.status_http}: {exc.strerror or exc} "
                             "(another program on the port? port 0 lets the system choose)",
                             field="--status-http") from None
        print(f"status on {http.url}", file=sys.stderr, flush=True)
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: proc.stop.set())
    if not link.wait_connected(10.0):
        print("sortcal run: controller not reachable yet; running, targets queued", file=sys.stderr)
    try:
        summary = proc.run(source, fps=args.fps)
    finally:
        link.close()
        if http is not None:
            http.close()
    print(json.dumps(summary), flush=True)
    return (never_reached(summary, args.controller) or controller_faults(summary, args.controller)
            or no_readings(summary, args.encoder)
            or log_lost(proc.log) or internal_errors(summary.get("dropped"), "run")
            or reading_offset(proc.sorter, "run") or small_reading_offset(proc.sorter, "run")
            or not_one_scene(proc.sorter, "run") or encoder_slip(proc.sorter, "run")
            or no_pick(summary.get("expired_in_queue", 0), summary.get("targets", 0), proc.sorter,
                       "run")
            or flagged_exit(flagged, "run", "targets sent"))


def log_lost(log) -> int:
    """Exit 3 when the ``--log`` the run was asked to keep stopped part way (a full disk)."""
    if log.failed is None:
        return 0
    print(f"sortcal run: {log.path}: the log is incomplete ({log.failed}) (exit 3)",
          file=sys.stderr)
    return 3


def check_run_options(args, scheme: str) -> None:
    """``sortcal run``'s options that the link or the source would otherwise trip over late
    (a traceback, a hang) or ignore: exit 2 naming the option."""
    import os

    from calib.errors import InputError
    from runtime.options import CLIENT_PKI, check_pki, check_port
    _check_push_period(args)
    if args.status_http:
        check_port(args.status_http, "--status-http")
    elif args.status_token:
        raise InputError("only with --status-http HOST:PORT (there is no endpoint to protect)",
                         field="--status-token")
    if args.pki and scheme != "opc.tcp":
        raise InputError("certificates are for an opc.tcp:// controller; a tcp:// link has none",
                         field="--pki")
    if args.pki:
        check_pki(args.pki, CLIENT_PKI)
    if not args.source.startswith("camera:") and not os.path.exists(args.source):
        raise InputError("no such file or directory (a STREAM.csv, an image directory, a "
                         "video, or camera:N)", source=args.source, field="--source")
    video = args.source.startswith("camera:") or (os.path.isfile(args.source)
                                                  and not args.source.lower().endswith(".csv"))
    if video or os.path.isdir(args.source):
        import cv2  # noqa: F401  (images are detected: the 'perception' extra, before connecting)
    if args.encoder_csv and not video:
        raise InputError("only for a camera or video source (a STREAM.csv or an image "
                         "directory's frames.csv carries its own encoder readings)",
                         field="--encoder-csv")


def _check_push_period(args) -> None:
    """``--push-period-ms`` (in :data:`PUSH_PERIOD_MS`: inf broke the link's hello in its
    thread, and the run then planned nothing, exit 0) only with ``--encoder pushed``."""
    from calib.errors import InputError
    if args.push_period_ms is not None and args.encoder != "pushed":
        raise InputError(f"only with --encoder pushed (this run's encoder is {args.encoder})",
                         field="--push-period-ms")


def no_readings(summary: dict, encoder: str) -> int:
    """3 (with the reason on stderr) when ``--encoder controller|pushed`` never got a reading
    to plan from: no pick was planned, which is not a usable run; else 0."""
    counts = summary.get("encoder_readings") or {}
    if encoder == "stream" or counts.get("used", 1) or not counts.get("missing"):
        return 0
    how = "pushed" if encoder == "pushed" else "answered"
    print(f"sortcal run: the controller {how} no encoder reading the sorter could use "
          f"({counts['missing']} picks not planned; --encoder {encoder}): nothing was "
          "picked (exit 3)", file=sys.stderr)
    return 3


def reading_offset(sorter, command: str) -> int:
    """3 when the robot's encoder readings stood off the camera's latches by a constant
    (:class:`runtime.belt_motion.ReadingOffset`): the picks were planned, but every lump
    position is off by up to that much (before: a camera latching 20 ms late made no pick and
    exit 0, or picks all missing by 20 mm); else 0."""
    off = sorter.reading_offset.worst_mm
    if off is None:
        return 0
    print(f"sortcal {command}: the robot's encoder readings stood {off:+.1f} mm off the camera's "
          "encoder latches (a latch delay or a clock offset between camera and controller): "
          "lump positions are off by as much, the picks are not to be trusted (exit 3)",
          file=sys.stderr)
    return 3


def small_reading_offset(sorter, command: str) -> int:
    """Warn when the robot's readings the belt motion accepted stand off the frames' latches
    on average (an offset under the 4 mm a single reading may show:
    :meth:`runtime.belt_motion.ReadingOffset.small_offset`); the picks are usable (a 3.5 mm
    offset: 100 % success, pick error p50 3.6 → 5.0 mm): 0."""
    found = sorter.reading_offset.small_offset()
    if found is not None and sorter.reading_offset.worst_mm is None:
        v = abs(sorter.belt_speed_mm_s or 0.0)
        ms = f", ≥ {1e3 * abs(found[0]) / v:.0f} ms of belt at {v:.0f} mm/s" if v > 1 else ""
        print(f"sortcal {command}: WARNING: the robot's encoder readings stand {found[0]:+.2f} ± "
              f"{found[1]:.2f} mm on average off the camera's encoder latches{ms} (a latch delay "
              "or a clock offset, under the 4 mm one reading may show; the offset itself is "
              "larger, about 1.6× this): lump positions are off by about as much", file=sys.stderr)
    return 0


def encoder_slip(sorter, command: str) -> int:
    """The encoder's wheel slipped (:mod:`runtime.slip`): measured by the camera and carried
    through (the lumps' travel taken from it while they disagreed) — a warning with what was
    measured, 0; a slip that went on while no lump seen before it could show how far (the
    view emptied): the lumps' positions after it are not known, 3. (Before: a 30 % slip over
    60 frames lost 13 of 300 lumps, one in two targets, exit 3.)"""
    sl = sorter.slip
    if not sl.frames:
        return 0
    eps = ", ".join(f"frames {a}–{b}: {mm:+.0f} mm" for a, b, mm in sl.episodes[:5])
    said = (f"the encoder's count fell behind the belt by {sl.correction_mm:+.0f} mm in all "
            f"({eps}; up to {sl.largest_mm:.1f} mm in one frame), measured on the lumps in view "
            "and taken into their positions")
    if not sl.unbridged:
        print(f"sortcal {command}: WARNING: {said}: the encoder's wheel slips", file=sys.stderr)
        return 0
    print(f"sortcal {command}: {said}; but for {sl.unbridged} frames it slipped with no lump in "
          f"view to show how far (about {sl.unbridged_mm:.0f} mm guessed from its rate): the "
          "lumps' positions after it are not known, targets and picks are not to be trusted "
          "(exit 3)", file=sys.stderr)
    return 3


def not_one_scene(sorter, command: str) -> int:
    """3 when known lumps in view went unseen in most of their chances for a while
    (:meth:`runtime.pipeline.Sorter._unseen_share`: two cameras interleaved, an encoder not on
    this belt or slipping): targets and picks cannot be trusted (before: two cameras on one
    frame counter, 557 targets of 300 lumps, 51 of 101 picks missed, exit 0); else 0."""
    n = sorter.flagged.get("unseen_lumps", 0)
    if not n:
        return 0
    print(f"sortcal {command}: known lumps in view went unseen in most of their chances over "
          f"{n} frames: the frames are not one camera's view of this belt (two cameras or streams "
          "interleaved? an encoder not on this belt, or slipping?): targets and picks are not to "
          "be trusted (exit 3)", file=sys.stderr)
    return 3


def no_target(detections: int, result: dict, command: str) -> int:
    """3 when the stream had detections but not one target came of them: an empty targets file
    is no usable replay (before: detections at the image's border only, every one dropped by the
    sieve, gave an empty file with exit 0); else 0."""
    if result["targets"] or not detections:
        return 0
    dropped = {k: n for k, n in result["dropped"].items() if n}
    print(f"sortcal {command}: no target from {detections} detections (dropped: "
          f"{dropped or 'none'}; a lump becomes a target once tracked over enough frames): "
          "the targets file is empty (exit 3)", file=sys.stderr)
    return 3


def no_pick(wanted: int, sent: int, sorter, command: str) -> int:
    """3 when ``wanted`` lumps of the picked class were seen (queued) but not one pick was
    sent: an empty picks file is no usable run (before: a 5 m/s belt, whose lumps cross the
    workspace faster than the robot moves, gave 0 picks of 127 gangue lumps, exit 0); else 0."""
    if sent or not wanted:
        return 0
    if sorter.tracker.next_id == 0:       # not a lump tracked: the detections, not the robot
        dropped = {k: n for k, n in sorter.dropped.items() if n}
        print(f"sortcal {command}: no pick sent of the {wanted} lumps of the picked class seen: "
              f"no lump was tracked, every detection was dropped ({dropped or 'none'}) (exit 3)",
              file=sys.stderr)
        return 3
    v = sorter.belt_speed_mm_s
    speed = "unknown" if v is None else f"{abs(v):.0f} mm/s"
    refused = {k: n for k, n in sorter.plan_stats.items() if n}
    print(f"sortcal {command}: no pick sent of the {wanted} lumps of the picked class seen: none "
          f"could be intercepted in the workspace (belt {speed}; plan calls refused: "
          f"{refused or 'none'}) (exit 3)", file=sys.stderr)
    return 3


def internal_errors(dropped: dict, command: str) -> int:
    """3 when the sorter counted internal errors (frames it dropped on a bug of its own: the
    line goes on, but the output misses them and is not to be trusted); else 0."""
    n = int((dropped or {}).get("internal", 0))
    if n:
        print(f"sortcal {command}: {n} frame(s) dropped on an internal error of the sorter (its "
              "log has the first traceback): the output misses them (exit 3)", file=sys.stderr)
        return 3
    return 0


def never_reached(summary: dict, url: str) -> int:
    """3 (with the reason on stderr) when targets were made but the controller was never
    connected: nothing reached the robot, which is not a usable run; else 0."""
    link = summary.get("link") or {}
    if summary.get("targets", 0) and not link.get("connects", 1):
        why = (f" ({link['refused_connects']} connections refused as a link, the last: "
               f"{link['refusal']})" if link.get("refusal") else "")
        print(f"sortcal run: the controller at {url} was never reached{why}: "
              f"{summary['targets']} targets not delivered (exit 3)", file=sys.stderr)
        return 3
    return 0


def controller_faults(summary: dict, url: str) -> int:
    """3 naming the controller's faults when its word on the picks is not the run's (spec
    §12.4): it refused picks, reported outcomes of targets this run never sent, kept targets
    it was sent without an outcome, or its encoder readings had stopped when the run ended
    (before: each of these was exit 0; phantom outcomes were even counted as successes)."""
    link = summary.get("link") or {}
    faults = []
    if summary.get("refused"):
        reasons = "; ".join(f"{n} × {why}" for why, n in (summary.get("refusals") or {}).items())
        faults.append(f"refused {summary['refused']} of {summary.get('targets', 0)} picks "
                      f"({reasons})")
    if link.get("unknown_outcomes"):
        faults.append(f"reported {link['unknown_outcomes']} outcomes of targets this run never "
                      "sent (not counted; another sorter on this controller?)")
    if link.get("outbox"):
        faults.append(f"gave no outcome for {link['outbox']} targets sent to it (lost, or still "
                      "queued: e.g. to a restart it did not announce, with no outcome after it)")
    failing = (summary.get("encoder_readings") or {}).get("failing")
    if failing:
        faults.append(f"had stopped giving usable encoder readings when the run ended ({failing}; "
                      f"{summary.get('expired_in_queue', 0)} lumps passed unpicked in the queue)")
    drops = f" (the link dropped {link['disconnects']} times)" if link.get("disconnects") else ""
    if faults and link.get("bad_messages"):
        drops += (f" ({link['bad_messages']} of its lines were no message of ours, the last: "
                  f"{link.get('bad_message')})")
    if summary.get("refused_retry"):
        reasons = "; ".join(f"{n} × {why}" for why, n in summary["refusals_retried"].items())
        print(f"sortcal run: WARNING: the controller at {url} refused {summary['refused_retry']} "
              f"picks for now ({reasons}): their lumps were planned again after the wait it "
              "asked for", file=sys.stderr)
    if not faults:
        if link.get("expired_unsent"):
            print(f"sortcal run: WARNING: {link['expired_unsent']} targets never reached the "
                  f"controller at {url} before their deadline{drops}", file=sys.stderr)
        return 0
    print(f"sortcal run: the controller at {url} {'; '.join(faults)}{drops}: the run's picks are "
          "not the plan's (exit 3)", file=sys.stderr)
    return 3
