"""``sortcal commission serve``: the commissioning page (Flask, no frontend build).

:class:`CommissionState` owns the session file: every entry (a touch or a sighting) is
appended to a copy of the document, validated by the session reader
(:func:`calib.session.session_from_dict`, the same messages: file, observation index, field),
and only then written atomically (:mod:`calib.atomic`); a rejected entry changes nothing. The
session also keeps, under the key ``commission`` (unknown keys are kept and ignored by every
reader), the worst bound after each entry and the step each target was placed for, so a
restarted server resumes where it stopped.

Endpoints (JSON unless noted):

- ``GET /`` the page; ``GET /api/state`` advice (``sortcal-advice/1``), counts, history, the
  step in progress;
- ``POST /api/touch``, ``POST /api/sight``: one observation (docs/spec.md §3 fields); 200 with the new
  state, 400 ``{"error": ...}`` if rejected;
- ``GET /plot/belt.svg``, ``/plot/map.png``, ``/plot/history.svg``: the figures;
- ``GET /download/calibration.json``, ``/download/report.html`` (409 until the session can be
  fitted);
- ``GET /api/controller/reading`` (with ``--controller URL``): the robot's joints and TCP and the
  encoder count read from the controller over the link, to fill the touch form
  (:mod:`calib.commission.controller`); 404 without a controller, 503 when none could be read.

Off loopback a token is required (``--token`` or ``SORTCAL_TOKEN``): header
``X-Sortcal-Token`` or query ``token=``; anything else is refused with 401.
"""
from __future__ import annotations

import copy
import hashlib
import hmac
import json
import logging
import os
import re
import signal
import sys
import threading
from pathlib import Path

from calib.errors import InputError
from calib.layout import DEFAULT_SIGHTINGS, DEFAULT_TOLERANCE_MM, GAUGE_BLOCKS_MM
from runtime.hostport import is_loopback, join_hostport, unbracket

log = logging.getLogger(__name__)

TOKEN_ENV = "SORTCAL_TOKEN"


def _host_name(host_header: str) -> str:
    """The name of an HTTP Host header without its port (``[::1]:8080`` → ``::1``)."""
    if host_header.startswith("["):
        return host_header[1:].split("]", 1)[0]
    return host_header.rsplit(":", 1)[0] if host_header.count(":") == 1 else host_header


class CommissionState:
    """The session on disk, its advice, and the entries made through the page."""

    def __init__(self, path, tolerance_mm: float = DEFAULT_TOLERANCE_MM, heights_mm=GAUGE_BLOCKS_MM,
                 sightings: int = DEFAULT_SIGHTINGS, noise=None):
        from calib.session import _read_json
        self.path = Path(path)
        if self.path.is_dir():
            raise InputError("the page edits a session JSON file, not a CSV directory",
                             source=str(self.path))
        self.tolerance_mm, self.heights_mm = float(tolerance_mm), tuple(heights_mm)
        self.sightings, self.noise = int(sightings), noise
        self.lock = threading.Lock()
        doc, _ = _read_json(self.path)
        from calib.commission.cli import check_heights_reachable
        session = self._check(doc)
        check_heights_reachable(self.heights_mm, session)
        from calib.cli.calibrate import warn_flagged_camera
        warn_flagged_camera(session)
        check_notes(doc.get("commission"), str(self.path))
        self.doc = doc
        self.refresh()

    def _check(self, doc):
        from calib.session import session_from_dict
        return session_from_dict(doc, source=str(self.path))

    @property
    def meta(self) -> dict:
        return self.doc.setdefault("commission", {"history": [], "steps": {}})

    def refresh(self) -> None:
        """Advice on the current session; the history gets the current worst bound."""
        from calib.commission.advice import advise
        self.session = self._check(self.doc)
        self.advice = advise(self.session, self.tolerance_mm, self.heights_mm,
                             sightings=self.sightings, noise=self.noise)
        n = len(self.session.touches)
        hist = [h for h in self.meta.get("history", []) if h.get("touches") != n]
        hist.append({"touches": n, "worst_u95_mm": self.advice.worst_u95_mm})
        self.meta["history"] = sorted(hist, key=lambda h: h["touches"])

    def add(self, kind: str, obs) -> None:
        """Validate and store one observation; InputError (nothing changed) if it is refused."""
        from calib.atomic import write_json_atomic
        if not isinstance(obs, dict):
            raise InputError("the entry must be a JSON object", source=str(self.path))
        _check_storable(obs, str(self.path), len(self.doc.get("observations", [])))
        with self.lock:
            new = copy.deepcopy(self.doc)
            new.setdefault("observations", []).append({**obs, "type": kind})
            self._check(new)          # the session reader's messages, before anything changes
            target = str(obs.get("target"))
            steps = new.setdefault("commission", {"history": [], "steps": {}}).setdefault("steps", {})
            if kind == "sight" and target not in steps and self.advice.place is not None \
                    and target not in self.session.target_ids:
                steps[target] = self.advice.document()
            old = (self.doc, self.session, self.advice)
            self.doc = new
            try:
                self.refresh()
                write_json_atomic(self.path, self.doc)
            except BaseException:         # the advice or the write failed (a full disk: the
                self.doc, self.session, self.advice = old   # page showed it as stored)
                raise
            log.info("stored a %s of target %s (%d observations)", kind, target,
                     len(self.doc["observations"]))

    def in_progress(self) -> dict | None:
        """The step of the newest target placed through the page, with sightings (when the
        step asked for several) or touches still to do."""
        steps = self.meta.get("steps", {})
        s = self.session
        for target in reversed(s.target_ids):
            if target in steps:
                k = s.target_ids.index(target)
                done = len(s.touches_of(k))
                seen = int((s.sightings.target == k).sum())
                sights = steps[target].get("sight_x_belt_mm") or []
                todo_sight = sights[seen:] if done == 0 else []
                todo = steps[target].get("touch_x_belt_mm", [])[done:]
                if not (todo or todo_sight):
                    return None
                return {"target": target, "sightings_done": seen, "sight_x_belt_mm": todo_sight,
                        "touches_done": done, "touch_x_belt_mm": todo}
        return None

    def state(self) -> dict:
        s = self.session
        return {"advice": self.advice.document(), "touches": len(s.touches),
                "sightings": len(s.sightings), "targets": len(s.target_ids),
                "observations": s.n_observations, "fitted": bool(self.advice.basis.fitted),
                "history": self.meta.get("history", []), "in_progress": self.in_progress(),
                "next_target": f"C{len(s.target_ids) + 1:03d}", "session": str(self.path)}

    def refusal(self) -> str | None:
        """Why the calibration cannot be downloaded yet, or None: not fitted yet, or a fit
        that ``sortcal calibrate`` would refuse (:func:`calib.verdict.assess`, e.g. directions
        the data do not pin down yet; :func:`calib.precision.problem`, too coarse for the
        workspace at calibrate's default tolerance)."""
        if not self.advice.basis.fitted:
            return "the session cannot be fitted yet"
        from calib.layout import LINE_TOLERANCE_MM
        from calib.precision import problem
        from calib.verdict import assess
        cal = self.advice.basis.calibration
        problems = assess(cal).problems
        if not problems and (coarse := problem(self.session, cal, LINE_TOLERANCE_MM)):
            problems = [coarse]
        return f"the calibration cannot be trusted yet: {'; '.join(problems)}" if problems else None

    def calibration_doc(self) -> dict | None:
        if self.refusal() is not None:
            return None
        from calib.calfile import _jsonable
        cal = self.advice.basis.calibration
        doc = cal.to_dict()
        sha = hashlib.sha256(self.path.read_bytes()).hexdigest()
        doc["provenance"] = {**doc.get("provenance", {}), "session_sha256": sha}
        return _jsonable(doc)


def _check_storable(obs: dict, source: str, index: int) -> None:
    """Every value of an entry must be one the session file can hold: an unknown key with
    -Infinity (the request's JSON parser reads it) was kept, then the write failed after the
    page had taken the entry (a 500, and every later entry failed the same way)."""
    import json
    for key, value in obs.items():
        try:
            json.dumps(value, allow_nan=False)
        except (ValueError, TypeError):
            raise InputError("not storable in a JSON file (NaN or Infinity)", source=source,
                             index=index, field=str(key)) from None


def check_notes(notes, source: str) -> None:
    """The page's own notes in the session (``commission``: ``history``, ``steps``), as the
    page writes them; a hand-edited block that is not is refused naming the field (it made
    the page start with a traceback, or answer 500 after storing an entry)."""
    if notes is None:
        return
    def bad(field, why):
        return InputError(why, source=source, field=f"commission{field}")
    if not isinstance(notes, dict):
        raise bad("", "expected an object with 'history' and 'steps'")
    history, steps = notes.get("history", []), notes.get("steps", {})
    if not isinstance(history, list):
        raise bad(".history", "expected a list")
    for i, h in enumerate(history):
        if not (isinstance(h, dict) and _count(h.get("touches"))
                and (h.get("worst_u95_mm") is None or _number(h.get("worst_u95_mm")))):
            raise bad(f".history[{i}]", "expected {\"touches\": N, \"worst_u95_mm\": mm or null}")
    if not isinstance(steps, dict):
        raise bad(".steps", "expected an object: target id → the advice it was placed for")
    for target, step in steps.items():
        xs = [step.get(k) or [] for k in ("sight_x_belt_mm", "touch_x_belt_mm")] \
            if isinstance(step, dict) else None
        if xs is None or not all(isinstance(x, list) and all(map(_number, x)) for x in xs):
            raise bad(f".steps.{target}", "expected an advice object (sortcal-advice/1)")


def _number(v) -> bool:
    from calib.number_text import is_finite_json_number
    return is_finite_json_number(v)


def _count(v) -> bool:
    return type(v) is int and v >= 0


MAX_ENTRY_BYTES = 1 << 20     # an observation is a few hundred bytes


def create_app(state: CommissionState, token: str | None = None, controller=None):
    """The Flask application over ``state``; ``token`` (if any) is required on every request;
    ``controller``: a :class:`calib.commission.controller.ControllerReadings` (or None)."""
    from flask import Flask, Response, jsonify, request

    from calib.commission.page import PAGE_HTML

    app = Flask("sortcal-commission")
    app.config["MAX_CONTENT_LENGTH"] = MAX_ENTRY_BYTES    # larger: 413, never read

    @app.before_request
    def _auth():
        if token is None:             # on loopback: a page another site's name points here
            if not is_loopback(_host_name(request.host)):   # (DNS rebinding) writes nothing
                return jsonify({"error": "open the page as http://127.0.0.1:PORT/ (or give "
                                         "the server a --token)"}), 403
            return None
        given = request.headers.get("X-Sortcal-Token") or request.args.get("token") or ""
        if not hmac.compare_digest(given.encode(), token.encode()):
            return jsonify({"error": "a valid token is required"}), 401
        return None

    @app.get("/")
    def page():
        return Response(PAGE_HTML, mimetype="text/html")

    @app.get("/api/state")
    def api_state():
        return jsonify({**state.state(), "controller": controller.url if controller else None})

    @app.get("/api/controller/reading")
    def api_reading():
        from calib.commission.controller import ControllerUnavailable
        if controller is None:
            return jsonify({"error": "no controller: start the page with --controller URL"}), 404
        try:
            return jsonify({"reading": controller.read()})
        except ControllerUnavailable as exc:
            return jsonify({"error": str(exc)}), 503

    def _entry(kind):
        from calib.commission.design import GeometryError
        from calib.session import parse_json_bytes
        try:                         # JSON only (a cross-site form cannot send it); nesting
            obs = parse_json_bytes(request.get_data(), "the entry") if request.is_json else None
            state.add(kind, obs)     # too deep was a RecursionError: a 500
        except InputError as exc:
            return jsonify({"error": str(exc)}), 400
        except GeometryError as exc:     # the entry would leave a fit without a workspace,
            return jsonify({"error": _entry_refusal(exc)}), 422   # or one not of one cell
        return jsonify(state.state())

    app.post("/api/touch")(lambda: _entry("touch"))
    app.add_url_rule("/api/sight", "sight", lambda: _entry("sight"), methods=["POST"])

    _add_figures(app, state)
    _add_downloads(app, state)
    return app


def _entry_refusal(exc) -> str:
    """The 422 words for an entry after which no advice could rest on the session."""
    from calib.commission.advice import InconsistentSession
    if isinstance(exc, InconsistentSession):
        return ("with this entry the observations would not describe one cell (check it: "
                f"its encoder reading, height, joints or pixel): {exc}")
    return str(exc)


def _add_figures(app, state: CommissionState) -> None:
    from flask import Response

    from calib.commission import plots

    @app.get("/plot/belt.svg")
    def plot_belt():
        from calib.commission.design import Layout
        svg = plots.belt_diagram(state.advice, Layout.from_session(state.session))
        return Response(svg, mimetype="image/svg+xml")

    @app.get("/plot/map.png")
    def plot_map():
        return Response(plots.error_maps(state.advice), mimetype="image/png")

    @app.get("/plot/history.svg")
    def plot_history():
        return Response(plots.bound_history(state.meta.get("history", []), state.tolerance_mm),
                        mimetype="image/svg+xml")


def _add_downloads(app, state: CommissionState) -> None:
    from flask import Response, jsonify

    from calib.commission import plots
    from calib.commission.page import report_html

    @app.get("/download/calibration.json")
    def download_cal():
        doc = state.calibration_doc()
        if doc is None:
            return jsonify({"error": state.refusal()}), 409
        return Response(json.dumps(doc, indent=2), mimetype="application/json",
                        headers={"Content-Disposition": "attachment; filename=calibration.json"})

    @app.get("/download/report.html")
    def download_report():
        if not state.advice.basis.fitted:
            return jsonify({"error": "the session cannot be fitted yet"}), 409
        return Response(report_html(state, plots), mimetype="text/html")


def check_token(host: str, token: str | None) -> None:
    """A page listening beyond loopback needs a token."""
    if not is_loopback(host) and not token:
        raise InputError(f"listening on {host} (not loopback) needs a token: --token or "
                         f"{TOKEN_ENV}", field="--host")


def make_server(state: CommissionState, host: str, port: int, token: str | None, controller=None):
    """A werkzeug server (not started); refuses a non-loopback host without a token."""
    from werkzeug.serving import make_server as _make
    check_token(host, token)
    import contextlib
    import io
    app = create_app(state, token, controller)
    try:
        with contextlib.redirect_stderr(io.StringIO()):    # werkzeug's own words, then exit 1
            return _make(host, port, app, threaded=True,
                         request_handler=_request_handler(sys.stderr.isatty()))
    except (OSError, SystemExit) as exc:
        why = getattr(exc, "strerror", None) or "address in use or not available"
        raise InputError(f"cannot listen on {join_hostport(host, port)}: {why} (another program "
                         "on the port? --port 0 lets the system choose)", field="--port") from None

_ANSI_STYLE = re.compile("\x1b\\[[0-9;]*m")


def _request_handler(terminal: bool):
    """werkzeug's request handler; off a terminal (a log file, a pipe) its access lines
    without the colour codes werkzeug adds by status (they were escape sequences in the log)."""
    from werkzeug.serving import WSGIRequestHandler

    class PlainLog(WSGIRequestHandler):
        def log(self, type, message, *args):
            plain = tuple(_ANSI_STYLE.sub("", a) if isinstance(a, str) else a for a in args)
            super().log(type, message, *(args if terminal else plain))
    return PlainLog


def _interrupt(*_):
    raise KeyboardInterrupt


def serve(args) -> int:
    token = args.token or os.environ.get(TOKEN_ENV) or None
    from calib.commission.cli import noise_of, parse_heights
    host = unbracket(args.host)
    check_token(host, token)                 # before the session's advice (seconds)
    from calib.commission.design import GeometryError
    try:
        state = CommissionState(args.session, args.tolerance, parse_heights(args.heights),
                                getattr(args, "sightings", DEFAULT_SIGHTINGS), noise_of(args))
    except GeometryError as exc:
        from calib.commission.cli import say_untrusted
        return say_untrusted("serve", args.session, exc)
    controller = None
    if getattr(args, "controller", None):
        from calib.commission.controller import ControllerReadings
        controller = ControllerReadings(args.controller, getattr(args, "pki", None))
    server = make_server(state, host, args.port, token, controller)
    url = f"http://{join_hostport(host, server.server_port)}/"
    print(f"sortcal commission: serving {args.session} on {url}"
          + (" (token required)" if token else ""), file=sys.stderr, flush=True)
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _interrupt)     # SIGTERM stops it like Ctrl-C: exit 0
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
        if controller is not None:
            controller.close()
    return 0
