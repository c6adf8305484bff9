"""``sortcal run --calibration CAL --source SOURCE --controller URL [--realtime]`` (spec §12).

The sorter as a long-running process: frames from SOURCE through the runtime, one target per
lump over the link to the controller, outcomes back. SOURCE is a detection stream (STREAM.csv,
with ``t_s`` or paced by ``--fps``), a directory of images with ``frames.csv``
(``image, encoder[, t_s]``; detected by ``perception``), a video file or ``camera:N``
(OpenCV VideoCapture; encoder readings then come from ``--encoder-csv``). Without
``--realtime`` it runs as fast as it can on the stream's clock. SIGTERM/SIGINT: stop taking
frames, finish the targets still reachable, write the log, exit 0.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys

log = logging.getLogger(__name__)


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("run", help="the sorter on the line: frames in, targets to the controller",
                              description=__doc__.split("\n\n")[1],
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
                   help="serve counters and health as JSON on http://HOST:PORT/status")
    p.add_argument("--status-token", metavar="TOKEN",
                   help="bearer token the status endpoint requires (needed beyond 127.0.0.1)")
    p.add_argument("--pki", metavar="DIR", help="OPC UA: client certificate client.pem/.key, "
                   "server certificate server.pem")
    p.add_argument("--drift", action="store_true", help="run the drift watch")
    p.add_argument("--encoder-csv", metavar="CSV", help="camera/video: encoder readings per frame")
    p.set_defaults(func=run)


def run(args) -> int:
    import signal

    from calib.calfile import load_calibration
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
    if not args.fps > 0:
        raise InputError("must be > 0", field="--fps")
    cal = load_calibration(args.calibration)
    if cal.camera_to_belt is None or cal.camera is None:
        raise InputError("the calibration has no camera_to_belt/camera", source=args.calibration,
                         field="camera_to_belt")
    source = open_source(args.source, cal, fps=args.fps, encoder_csv=args.encoder_csv)
    conveyor = {"mm_per_count": float(cal.encoder_scale_mm_per_count), "bits": int(cal.encoder_bits),
                "signed": bool(cal.encoder_signed),
                "belt_dir": [float(x) for x in cal.belt_to_robot[:3, 0]]}
    options = {"conveyor": conveyor}
    if scheme == "opc.tcp":
        options["pki_dir"] = args.pki
    drift = None
    if args.drift:
        from runtime.drift import DriftWatch
        drift = DriftWatch(cal)
    link = linkmod.connect(args.controller, **options)
    proc = LineProcess(cal, link, source.class_names, pick_class=args.pick_class,
                       realtime=args.realtime, log_path=args.log, drift=drift,
                       status_every_s=args.status_every_s, status_out=sys.stderr)
    http = None
    if args.status_http:
        from runtime.status_http import StatusServer
        http = StatusServer(args.status_http, proc.status, token=args.status_token)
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
    return 0
