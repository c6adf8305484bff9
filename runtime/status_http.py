"""The sorter's status for the plant: counters and health as JSON on ``GET /status``
(standard library only, so a line computer needs nothing more; works with either transport).

Listens on 127.0.0.1 unless told otherwise (``[::1]:PORT`` is loopback too); anywhere else it
requires a bearer token (``Authorization: Bearer TOKEN``) and answers 401 to requests without
it. ``GET /health`` gives ``{"ok": bool}`` (link up, no drift alarm) under the same rule.
"""
from __future__ import annotations

import hmac
import json
import logging
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

log = logging.getLogger(__name__)


class StatusServer:
    """``status``: a callable returning a JSON-able dict."""

    def __init__(self, hostport: str, status, token: str | None = None):
        from calib.errors import InputError
        from runtime.hostport import address_family, is_loopback, join_hostport, split_hostport
        try:
            host, port = split_hostport(hostport)
        except ValueError as exc:
            raise InputError(str(exc), field="--status-http") from None
        if not is_loopback(host) and not token:
            raise InputError("a status endpoint beyond loopback (127.0.0.1, [::1]) needs "
                             "--status-token", field="--status-http")
        self.token, self.status = token, status
        server_class = type("StatusHTTPServer", (ThreadingHTTPServer,),
                            {"address_family": address_family(host)})
        self.httpd = server_class((host, port), self._handler())
        self.url = f"http://{join_hostport(host, self.httpd.server_address[1])}/status"
        self.port = self.httpd.server_address[1]
        self._thread = threading.Thread(target=self.httpd.serve_forever, name="sortcal-status", daemon=True)
        self._thread.start()

    def _handler(self):
        server = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):       # no stderr line per request
                pass

            def _send(self, code, body):
                data = json.dumps(body, default=str).encode()
                self.send_response(code)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

            def do_GET(self):                   # noqa: N802 — http.server's name
                if server.token is not None:
                    got = self.headers.get("Authorization", "")
                    if not hmac.compare_digest(got.encode(), f"Bearer {server.token}".encode()):
                        self._send(401, {"error": "unauthorized"})
                        return
                if self.path == "/status":
                    self._send(200, server.status())
                elif self.path == "/health":
                    st = server.status()
                    ok = bool(st.get("link", {}).get("connected")) and not st.get("drift", {}).get("alarms")
                    self._send(200, {"ok": ok})
                else:
                    self._send(404, {"error": "not found"})

        return Handler

    def close(self):
        self.httpd.shutdown()
        self.httpd.server_close()
