"""``sortcal controller-sim --listen URL --cell CAL_OR_TRUTH.json [--picks PICKS.csv] [faults]``.

A virtual robot controller (spec §12, :mod:`studies.controller_sim`): serves the link until
SIGTERM/SIGINT, then finishes the pick under way, writes its files and exits 0. Prints
``listening on URL`` (the real port when PORT is 0) and, at the end, one JSON summary line.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys

from calib.option_effect import Needs, check_needs
from calib.option_range import SEED_RANGE, declare_ranges

log = logging.getLogger(__name__)


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "controller-sim", help="a virtual robot controller on the link (TCP or OPC UA)",
        description=__doc__.split("\n\n")[1], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--listen", required=True, metavar="URL",
                   help="tcp://127.0.0.1:PORT or opc.tcp://127.0.0.1:PORT (PORT 0: any free port)")
    p.add_argument("--cell", required=True, metavar="CAL_OR_TRUTH.json",
                   help="the true cell: truth.json (sortcal simulate) or a calibration file")
    p.add_argument("--picks", metavar="PICKS.csv", help="write every executed pick (spec §10)")
    p.add_argument("--belt", metavar="BELT.csv",
                   help="the true belt (belt.csv of simulate-stream): the controller's own encoder, for its "
                        "conveyor tracking and its readings (default: the encoder the sorter reports)")
    p.add_argument("--drop-at", type=float, metavar="S", help="drop every connection at S s")
    p.add_argument("--drop-for", type=float, default=2.0, metavar="S",
                   help="refuse new connections for S s after --drop-at (2)")
    p.add_argument("--restart-at", type=float, metavar="S", help="restart (state lost) at S s")
    p.add_argument("--ack-delay-ms", type=float, default=0.0, metavar="MS", help="delay each ack")
    p.add_argument("--duplicate", type=float, default=0.0, metavar="P",
                   help="send each message twice with probability P")
    p.add_argument("--tolerance-mm", type=float, default=15.0, help="gripper tolerance (15)")
    p.add_argument("--seed", type=int, default=0, help="seed of the --duplicate draws")
    p.add_argument("--allow-remote", action="store_true",
                   help="allow a listen address other than 127.0.0.1 (OPC UA only: it authenticates)")
    p.add_argument("--pki", metavar="DIR", help="OPC UA: certificates (server.pem/.key, trusted/)")
    declare_ranges(p, SETTING_RANGES)
    p.set_defaults(func=run)


# --drop-for shapes a drop only (it was ignored without --drop-at)
CONTROLLER_NEEDS = (Needs("drop_for", 2.0, "drop_at", lambda v: v is not None, "--drop-at S"),)


# both ends included: fault times in seconds of the controller's clock, an hour of ack delay
SETTING_RANGES = {"drop_at": (0.0, 1e9), "drop_for": (0.0, 1e9), "restart_at": (0.0, 1e9),
                  "ack_delay_ms": (0.0, 3.6e6), "duplicate": (0.0, 1.0),
                  "tolerance_mm": (0.01, 1000.0), "seed": SEED_RANGE}


def _faults(args):
    from studies.controller_sim import Faults
    return Faults(drop_at_s=args.drop_at, drop_for_s=args.drop_for, restart_at_s=args.restart_at,
                  ack_delay_s=args.ack_delay_ms / 1000.0, duplicate_p=args.duplicate, seed=args.seed)


def run(args) -> int:
    from calib.errors import InputError
    from runtime.link import parse_url
    from studies.controller_sim import Controller, load_cell, serve

    try:
        scheme, host, _port = parse_url(args.listen)
    except ValueError as exc:
        raise InputError(str(exc), field="--listen") from None
    from runtime.hostport import is_loopback
    if not is_loopback(host) and not (args.allow_remote and scheme == "opc.tcp"):
        raise InputError("listens on loopback (127.0.0.1, [::1]) only (an OPC UA server may "
                         "listen further with --allow-remote: it authenticates)", field="--listen")
    if scheme == "opc.tcp" and not args.pki:
        raise InputError("an OPC UA controller needs --pki DIR (server.pem, server-key.pem, "
                         "trusted/)", field="--pki")
    if scheme != "opc.tcp" and args.pki:
        raise InputError("certificates are for an opc.tcp:// server; a tcp:// link has none",
                         field="--pki")
    check_needs(args, CONTROLLER_NEEDS)
    if scheme == "opc.tcp":
        from runtime.options import SERVER_PKI, check_pki
        check_pki(args.pki, SERVER_PKI)
    faults = _faults(args)
    cell = load_cell(args.cell)
    belt = None
    if args.belt:
        import numpy as np

        from runtime.options import check_belt_csv
        t_s, raw = check_belt_csv(args.belt, int(cell.encoder_bits), bool(cell.encoder_signed))
        belt = np.array(t_s, float), np.array(raw, np.int64)
    controller = Controller(cell, faults, tolerance_mm=args.tolerance_mm, belt=belt)
    listening = []

    def on_listening(url):
        listening.append(url)
        print(f"listening on {url}", flush=True)
    try:
        summary = serve(controller, args.listen, pki_dir=args.pki, on_listening=on_listening)
    except OSError as exc:
        if listening:
            raise
        raise InputError(f"cannot listen there: {exc.strerror or exc} (another program on the "
                         "port? port 0 lets the system choose)", field="--listen") from None
    if args.picks:
        from studies.controller_sim import write_picks
        write_picks(args.picks, controller.picks)
    print(json.dumps(summary), flush=True)
    print(f"sortcal controller-sim: {summary['picks']} picks ({summary['picked']} success, "
          f"{summary['missed']} miss), {summary['expired']} expired, "
          f"{summary['duplicate_picks']} duplicate picks", file=sys.stderr)
    return 0
