"""``sortcal commission next`` and ``sortcal commission serve`` (docs/spec.md §11)."""
from __future__ import annotations

import json
import logging
import math
import sys

from calib.errors import InputError
from calib.option_range import declare_ranges

log = logging.getLogger(__name__)


def parse_heights(text: str) -> tuple:
    """Gauge heights (mm) from ``"0,50,100,150"``: finite, ≥ 0, at least one."""
    from calib.number_text import parse_float
    out = []
    for part in str(text).split(","):
        try:
            v = parse_float(part)
        except ValueError:
            raise InputError(f"not a number: {part.strip()!r}", field="--heights") from None
        if not math.isfinite(v) or v < 0:
            raise InputError(f"a gauge height must be a finite number ≥ 0 mm, got {part.strip()}",
                             field="--heights")
        out.append(v + 0.0)                 # -0 is the 0 mm block
    return tuple(sorted(set(out)))


def check_heights_reachable(heights: tuple, session) -> None:
    """Each gauge height within the session's robot's reach, as ``check`` refuses an
    observation's height (a block taller than the arms was advised on, exit 0)."""
    from calib.session import height_reason
    for h in heights:
        reason = height_reason(h, session.nominal)
        if reason:
            raise InputError(reason, field="--heights")


MAX_TOLERANCE_MM = 1000.0      # no gripper tolerates a metre: beyond it is a mistyped option
# both ends included: the tolerance (inf was ``done`` at once and ``--json`` printed
# ``Infinity``, which is not JSON; 1e-300 could never be met), sightings per target, the port
SETTING_RANGES = {"tolerance": (0.01, MAX_TOLERANCE_MM), "sightings": (1, 9)}
PORT_RANGE = (0, 65535)


def check_options(args) -> tuple:
    """The options of ``next`` and ``serve``, before the session is read: the gauge heights
    (returned; the numeric options' ranges, :data:`SETTING_RANGES` and :data:`PORT_RANGE`, are checked by
    ``calib.cli``)."""
    return parse_heights(args.heights)


def noise_of(args):
    """The noise model of ``--touch-noise`` and ``--pixel-noise`` (as ``sortcal calibrate``'s)."""
    from calib.noise import NoiseModel
    d = NoiseModel()
    return NoiseModel(touch_mm=getattr(args, "touch_noise", d.touch_mm),
                      pixel_px=getattr(args, "pixel_noise", d.pixel_px))


NEXT_DESCRIPTION = ("Where to place the next target and touch it; done when the worst 95 % "
                    "grasp-error bound is within the tolerance.")
SERVE_DESCRIPTION = ("A web page: the next step on a belt diagram, the grasp-error maps, the bound "
                     "against touches, forms to enter touches and sightings (saved to SESSION "
                     "atomically), the calibration to download when done.")


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "commission", help="guided commissioning: where to place and touch next, a live page",
        description="Guided commissioning (docs/spec.md §11): the next step to a tolerance, from an "
                    "empty session on.")
    sub = p.add_subparsers(dest="commission_command", metavar="SUBCOMMAND")
    sub.required = True
    n = sub.add_parser("next", help="print the next step (sortcal-advice/1 with --json)",
                       description=NEXT_DESCRIPTION)
    _common(n)
    n.add_argument("--json", action="store_true", help="print the sortcal-advice/1 object")
    n.set_defaults(func=run_next)
    s = sub.add_parser("serve", help="a local web page that guides the commissioning",
                       description=SERVE_DESCRIPTION)
    _common(s)
    s.add_argument("--port", type=int, required=True, help="TCP port (0: any free port)")
    s.add_argument("--host", default="127.0.0.1",
                   help="address to listen on (default 127.0.0.1; any other needs a token)")
    s.add_argument("--token", help="access token, required off loopback (or SORTCAL_TOKEN)")
    s.add_argument("--controller", metavar="URL", help="read the robot's joints/TCP and the encoder "
                   "from the controller over the link (tcp://HOST:PORT or opc.tcp://HOST:PORT)")
    s.add_argument("--pki", metavar="DIR", help="OPC UA controller: client.pem, client-key.pem, server.pem")
    declare_ranges(s, {"port": PORT_RANGE})
    s.set_defaults(func=run_serve)


def _common(p) -> None:
    p.add_argument("session", metavar="SESSION", help="session file (sortcal-session/1)")
    from calib.layout import DEFAULT_SIGHTINGS, DEFAULT_TOLERANCE_MM, GAUGE_BLOCKS_MM
    p.add_argument("--tolerance", type=float, default=DEFAULT_TOLERANCE_MM, metavar="MM",
                   help="done when the worst 95 %% grasp-error bound is within this (default %(default)s)")
    p.add_argument("--heights", default=",".join(f"{h:g}" for h in GAUGE_BLOCKS_MM), metavar="LIST",
                   help="gauge blocks available, mm, comma-separated (default %(default)s)")
    p.add_argument("--sightings", type=int, default=DEFAULT_SIGHTINGS, metavar="N",
                   help="sightings per new target, spread over the camera's view (1–9; default "
                        "%(default)s; 1: one anywhere in the view, no sight_x_belt_mm; "
                        "docs/spec.md §11)")
    p.add_argument("--touch-noise", type=float, default=0.25, metavar="MM",
                   help="σ of a touch per axis, as for 'sortcal calibrate' (default 0.25 mm)")
    p.add_argument("--pixel-noise", type=float, default=0.3, metavar="PX",
                   help="σ of a pixel sighting, as for 'sortcal calibrate' (default 0.3 px): "
                        "a camera that scatters more than 4× the assumed σ is never done "
                        "until it is told")
    from calib.cli.calibrate import FIT_SETTING_RANGES
    declare_ranges(p, {**SETTING_RANGES,
                       **{k: FIT_SETTING_RANGES[k] for k in ("touch_noise", "pixel_noise")}})


def format_advice(doc: dict) -> str:
    worst = doc["worst_u95_mm"]
    now = "not known yet (the session cannot be fitted)" if worst is None else f"{worst:.3f} mm"
    lines = [f"worst 95 % grasp-error bound over the workspace: {now} "
             f"(tolerance {doc['tolerance_mm']} mm)"]
    if doc["status"] == "done":
        lines.append("done: the cell is calibrated within the tolerance "
                     "(run 'sortcal calibrate' for the calibration file)")
    else:
        pl = doc["place"]
        xs = ", ".join(f"{x:.0f}" for x in doc["touch_x_belt_mm"])
        sights = doc.get("sight_x_belt_mm")
        seen = ("let the camera sight it" if not sights else
                "record a sighting when it is at belt x "
                + ", ".join(f"{x:.0f}" for x in sights) + " mm (±20 mm)")
        lines += [f"next: place a target at belt y {pl['y_belt_mm']:.0f} mm on the "
                  f"{pl['height_mm']:.0f} mm gauge block, upstream of the camera",
                  f"      {seen}, then stop the belt at belt x {xs} mm "
                  f"(±20 mm) and touch it" + (" each time" if len(doc["touch_x_belt_mm"]) > 1
                                             else ""),
                  f"expected worst bound after this step: {doc['expected_worst_u95_mm']:.3f} mm"]
    if doc["status"] == "cannot_reach":
        lines.insert(1, f"cannot reach the tolerance: about {doc['reachable_u95_mm']:.3f} mm is what "
                        "this cell can reach (why below); the step still lowers the bound")
    lines.append(f"why: {doc['why']}")
    return "\n".join(lines)


def run_next(args) -> int:
    from calib.commission.advice import advise
    from calib.commission.design import GeometryError
    from calib.session import load_session

    heights = check_options(args)
    session = load_session(args.session)
    check_heights_reachable(heights, session)
    from calib.cli.calibrate import warn_flagged_camera
    warn_flagged_camera(session)
    try:
        advice = advise(session, args.tolerance, heights, sightings=args.sightings,
                        noise=noise_of(args))
    except GeometryError as exc:
        return say_untrusted("next", args.session, exc, as_json=args.json)
    doc = advice.document()
    print(json.dumps(doc) if args.json else format_advice(doc))
    return 0


def say_untrusted(command: str, session: str, exc, as_json: bool = False) -> int:
    """Exit 3 for a session no advice can rest on: each reason on its line (stderr; with
    ``as_json`` also a ``sortcal-error/1`` object on stdout)."""
    from calib.commission.advice import InconsistentSession
    if as_json:
        from calib.cli import json_error
        reasons = list(exc.args) if isinstance(exc, InconsistentSession) else [str(exc)]
        json_error(3, "no advice: the session cannot be trusted", source=session,
                   reasons=[str(r) for r in reasons])
    if isinstance(exc, InconsistentSession):
        print(f"sortcal commission {command}: {session}: the session has enough observations "
              "to be fitted, but they do not describe one cell:", file=sys.stderr)
        for reason in exc.args:
            print(f"untrusted: {reason}", file=sys.stderr)
        print("no advice (exit 3)", file=sys.stderr)
    else:
        print(f"sortcal commission {command}: {session}: {exc}", file=sys.stderr)
    return 3


def check_serve_options(args) -> None:
    """``serve``'s port and controller options, before the session is read and advised on:
    ``--pki`` only with an ``opc.tcp://`` controller (it was silently ignored), a folder with
    the client's certificates; ``--host`` an address or a name (``' 127.0.0.1'`` failed
    inside the server)."""
    from runtime.hostport import check_host
    try:
        check_host(args.host)
    except ValueError as exc:
        raise InputError(str(exc), field="--host") from None
    if not args.controller:
        if args.pki:
            raise InputError("only with --controller opc.tcp://HOST:PORT", field="--pki")
        return
    from runtime import link as linkmod
    from runtime.options import CLIENT_PKI, check_pki
    try:
        scheme, _, _ = linkmod.parse_url(args.controller)
    except ValueError as exc:
        raise InputError(str(exc), field="--controller") from None
    if scheme != "opc.tcp" and args.pki:
        raise InputError("certificates are for an opc.tcp:// controller; a tcp:// link has none",
                         field="--pki")
    if scheme == "opc.tcp":
        if not args.pki:
            raise InputError("an OPC UA controller needs --pki DIR (client.pem, client-key.pem, "
                             "server.pem)", field="--pki")
        check_pki(args.pki, CLIENT_PKI)


def run_serve(args) -> int:
    from calib.commission.server import serve
    check_options(args)
    check_serve_options(args)
    return serve(args)



