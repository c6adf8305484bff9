"""The commissioning page's readings from the controller over OPC UA (issue 16, the link part).

The processes as an engineer starts them: ``sortcal controller-sim --listen opc.tcp://… --pki``
and ``sortcal commission serve … --controller opc.tcp://… --pki`` (SignAndEncrypt, the
controller's trust list, the pinned server certificate; runtime.link's public API only). The
page in Debian's chromium reads the robot and the encoder from the controller and the touch is
stored like a typed one; a client the controller does not trust gets no reading and a message
that names the controller. Every wait is bounded.
"""
from __future__ import annotations

import json
import os
import queue
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request

import pytest

from tests.test_commission_server import CHROMIUM, cell, session_path  # noqa: F401  (fixtures)
from tests.test_line_commission_readings import BROWSER_ARGS, _read_and_accept_a_touch

pytest.importorskip("flask")
pytest.importorskip("asyncua")

START_S = 60.0          # a process must say where it listens within this


@pytest.fixture(scope="module")
def stranger_pki(pki, tmp_path_factory):
    """The same controller pinned, but a client certificate not in the controller's trust list."""
    d = tmp_path_factory.mktemp("stranger")
    shutil.copy(os.path.join(pki, "server.pem"), d / "server.pem")
    shutil.copy(os.path.join(pki, "stranger.pem"), d / "client.pem")
    shutil.copy(os.path.join(pki, "stranger-key.pem"), d / "client-key.pem")
    return str(d)


class Process:
    """A ``sortcal`` subprocess; the loopback address in its first ``stream`` line with
    ``marker`` is where it listens."""

    def __init__(self, args, stream: str, marker: str):
        self.proc = subprocess.Popen([sys.executable, "-m", "calib.cli", *args], text=True,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     env={**os.environ, "OPENBLAS_NUM_THREADS": "1"})
        self.lines: queue.Queue = queue.Queue()
        self.seen: list[str] = []
        for name in ("stdout", "stderr"):
            pipe = getattr(self.proc, name)
            target = self.lines if name == stream else None
            threading.Thread(target=self._pump, args=(pipe, target), daemon=True).start()
        self.address = self._wait_for(marker)

    def _pump(self, pipe, target):
        for line in pipe:
            self.seen.append(line)
            if target is not None:
                target.put(line)

    def _wait_for(self, marker: str) -> str:
        t_end = time.monotonic() + START_S
        while time.monotonic() < t_end:
            try:
                line = self.lines.get(timeout=0.5)
            except queue.Empty:
                if self.proc.poll() is not None:
                    break
                continue
            found = re.search(r"(opc\.tcp|http)://127\.0\.0\.1:\d+", line)
            if marker in line and found:
                return found.group(0)
        self.stop()
        raise AssertionError(f"no '{marker}' within {START_S:.0f} s: {''.join(self.seen)[-2000:]}")

    def stop(self, timeout_s: float = 20.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        return self.proc.returncode


@pytest.fixture
def opcua_controller(cell, tmp_path, pki):  # noqa: F811
    """``sortcal controller-sim`` of the session's cell on OPC UA (a free loopback port)."""
    (tmp_path / "truth.json").write_text(json.dumps(cell.truth_dict()))
    ctl = Process(["controller-sim", "--listen", "opc.tcp://127.0.0.1:0", "--cell",
                   str(tmp_path / "truth.json"), "--pki", pki], "stdout", "listening on ")
    yield ctl
    ctl.stop()


def jog(url, pki_dir, **pose):
    """The simulated pendant: put the controller-sim's robot (and belt) where a touch was."""
    from runtime.link import connect
    link = connect(url, pki_dir=pki_dir)
    try:
        assert link.wait_connected(20), f"no OPC UA session with {url}"
        assert link.send({"type": "jog", **pose})
        assert link.read(time.monotonic(), 10.0) is not None     # handled after the jog
    finally:
        link.close()


def page(session, url, pki_dir) -> Process:
    return Process(["commission", "serve", str(session), "--port", "0", "--controller", url,
                    "--pki", pki_dir], "stderr", "serving ")


def get(url, timeout_s=30.0):
    try:
        with urllib.request.urlopen(url, timeout=timeout_s) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as exc:
        return exc.code, json.loads(exc.read())


@pytest.mark.skipif(not os.path.exists(CHROMIUM) or shutil.which(CHROMIUM) is None,
                    reason="Debian's chromium is not installed at /usr/bin/chromium")
def test_page_reads_the_controller_over_opcua_in_a_real_browser(session_path, opcua_controller,  # noqa: F811
                                                                 pki):
    sync_api = pytest.importorskip("playwright.sync_api")
    path, touch = session_path
    url = opcua_controller.address
    assert url.startswith("opc.tcp://127.0.0.1:")
    jog(url, pki, joints=touch["joints_deg"], encoder=touch["encoder"])
    srv = page(path, url, pki)
    try:
        base = srv.address
        status, state = get(base + "/api/state")
        assert status == 200 and state["controller"] == url
        status, body = get(base + "/api/controller/reading")
        assert status == 200, body
        assert body["reading"]["joints_deg"] == pytest.approx(touch["joints_deg"], abs=1e-3)
        assert body["reading"]["encoder"] == touch["encoder"]
        port = int(base.rsplit(":", 1)[1])
        with sync_api.sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=BROWSER_ARGS)
            try:
                _read_and_accept_a_touch(browser.new_page(), port, touch)
            finally:
                browser.close()
        # the controller gone: a clear 503 naming it, within the reading's timeout
        assert opcua_controller.stop() == 0
        t0 = time.monotonic()
        status, body = get(base + "/api/controller/reading")
        assert status == 503 and url in body["error"] and time.monotonic() - t0 < 15
    finally:
        assert srv.stop() == 0
    saved = json.loads(path.read_text())
    assert saved["observations"][-1]["encoder"] == touch["encoder"]
    assert saved["observations"][-1]["joints_deg"] == pytest.approx(touch["joints_deg"], abs=1e-3)


def test_a_client_the_controller_does_not_trust_gets_no_reading(session_path, opcua_controller,  # noqa: F811
                                                                stranger_pki):
    path, _ = session_path
    url = opcua_controller.address
    srv = page(path, url, stranger_pki)
    try:
        t0 = time.monotonic()
        status, body = get(srv.address + "/api/controller/reading")
        assert status == 503 and url in body["error"], body
        assert time.monotonic() - t0 < 15
        status, state = get(srv.address + "/api/state")       # the page itself still works
        assert status == 200 and state["touches"] == 13
    finally:
        assert srv.stop() == 0
