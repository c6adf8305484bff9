"""``sortcal replay CAL STREAM.csv -o TARGETS.csv [--dedup paper|track]``.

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
import sys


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
    p.set_defaults(func=run)
    from runtime.run_cli import add_parser as add_run   # sortcal run (spec §12)
    add_run(subparsers)


# plausible ranges of replay's settings, both ends included
SETTING_RANGES = {"delta_mm": (1e-3, 1000.0), "r_max_mm": (1.0, 5000.0),
                  "gate_mm": (1e-3, 5000.0), "min_hits": (1, 1000)}


def run(args) -> int:
    from calib.calfile import load_calibration
    from calib.errors import InputError, check_option_ranges
    from runtime.replay import check_encoder_range, read_stream, replay, write_targets
    from runtime.tracker_config import GATE_MAX_MM

    cal = load_calibration(args.calibration)
    if cal.camera_to_belt is None or cal.camera is None:
        raise InputError("the calibration has no camera_to_belt/camera: it cannot use pixel "
                         "detections", source=args.calibration, field="camera_to_belt")
    stream = read_stream(args.stream)
    check_encoder_range(stream, int(cal.encoder_bits), bool(cal.encoder_signed))
    check_option_ranges(args, SETTING_RANGES)
    overrides = {}
    if args.gate_mm is not None:
        overrides["gate_min_mm"] = args.gate_mm
        overrides["gate_max_mm"] = max(args.gate_mm, GATE_MAX_MM)
    if args.min_hits is not None:
        overrides["min_hits"] = args.min_hits
    result = replay(cal, stream, dedup=args.dedup, sieve=args.sieve, delta_mm=args.delta_mm,
                    r_max_mm=args.r_max_mm, tracker_overrides=overrides)
    write_targets(args.output, result["targets"], stream["class_names"])
    dropped = {k: v for k, v in result["dropped"].items() if v}
    print(f"sortcal replay: {stream['n_frames']} frames, {stream['n_detections']} detections, "
          f"{len(result['targets'])} targets; dropped {dropped or 'none'}; "
          f"{result['seconds']:.2f} s (tracker: {result['sorter'].tracker.backend})", file=sys.stderr)
    return 0
