"""The commissioning page's readings from the controller (issue 16, the link part): ``sortcal
commission serve --controller URL`` reads the robot's joints and TCP and the encoder from the
controller-sim over the link to fill the touch form; the touch is accepted like a typed one."""
from __future__ import annotations

import json
import os
import shutil
import threading

import pytest

from tests.test_commission_server import CHROMIUM, cell, session_path  # noqa: F401  (fixtures)

pytest.importorskip("flask")


@pytest.fixture
def controller(cell, tmp_path):   # noqa: F811
    """A controller-sim of the session's cell on a free loopback port (TCP)."""
    from studies.bench.line import start_controller
    from studies.controller_sim import load_cell
    (tmp_path / "truth.json").write_text(json.dumps(cell.truth_dict()))
    ctl, url, stop, th = start_controller(load_cell(tmp_path / "truth.json"), "tcp")
    ctl.stop = lambda: (stop.set(), th.join(10))
    yield ctl, url
    stop.set()
    th.join(10)


def jog(url, **pose):
    """The simulated pendant: put the controller-sim's robot (and belt) where a touch was."""
    from runtime.link import connect
    link = connect(url)
    try:
        assert link.wait_connected(5) and link.send({"type": "jog", **pose})
        assert link.read(0.0, 5.0) is not None        # handled after the jog (same connection)
    finally:
        link.close()


def test_reading_endpoint_fills_from_the_controller_and_says_why_not(session_path, controller):  # noqa: F811
    from calib.commission.controller import ControllerReadings
    from calib.commission.server import CommissionState, create_app
    path, touch = session_path
    ctl, url = controller
    state = CommissionState(path)
    assert create_app(state).test_client().get("/api/controller/reading").status_code == 404
    jog(url, joints=touch["joints_deg"], encoder=touch["encoder"])
    readings = ControllerReadings(url, timeout_s=0.5)
    try:
        client = create_app(state, controller=readings).test_client()
        assert client.get("/api/state").json["controller"] == url
        r = client.get("/api/controller/reading")
        assert r.status_code == 200
        g = r.json["reading"]
        assert g["joints_deg"] == pytest.approx(touch["joints_deg"], abs=1e-3)
        assert g["encoder"] == touch["encoder"]
        assert g["tcp"] == pytest.approx(ctl.robot.fk_nominal(touch["joints_deg"]), abs=1e-3)
        # the touch from the reading is validated and stored like a typed one
        before = path.read_bytes()
        bad = client.post("/api/touch", json={"target": touch["target"], "height": touch["height"],
                                              "encoder": g["encoder"], "joints_deg": g["joints_deg"],
                                              "tcp": [v + 1.0 for v in g["tcp"]]})
        assert bad.status_code == 400 and "disagree" in bad.json["error"] and path.read_bytes() == before
        ok = client.post("/api/touch", json={"target": touch["target"], "height": touch["height"],
                                             "encoder": g["encoder"], "joints_deg": g["joints_deg"],
                                             "tcp": g["tcp"]})
        assert ok.status_code == 200 and ok.json["touches"] == 14
        # the controller gone: a clear 503 that names it
        ctl.stop()
        r = client.get("/api/controller/reading")
        assert r.status_code == 503 and url in r.json["error"]
    finally:
        readings.close()


BROWSER_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking",
                "--disable-component-update", "--disable-sync", "--no-first-run"]


def _read_and_accept_a_touch(page, port, touch):
    """In the page: the target typed, *read from controller* fills the form, *add touch*."""
    page.goto(f"http://127.0.0.1:{port}/")
    page.wait_for_selector("#status", timeout=60_000)
    worst_before, counts_before = page.inner_text("#worst"), page.inner_text("#counts")
    form = page.locator("#touch")
    form.locator("input[name=target]").fill(touch["target"])
    form.locator("input[name=height]").fill(str(touch["height"]))
    page.locator("#read_ctl").click()
    page.wait_for_function("document.querySelector('#touch input[name=encoder]').value !== ''",
                           timeout=30_000)
    assert int(form.locator("input[name=encoder]").input_value()) == touch["encoder"]
    j2 = float(form.locator("input[name=j2]").input_value())
    assert j2 == pytest.approx(touch["joints_deg"][1], abs=1e-3)
    assert form.locator("input[name=z]").input_value() != ""
    form.locator("button[type=submit]").click()
    page.wait_for_function(f"document.getElementById('counts').textContent !== {json.dumps(counts_before)}",
                           timeout=60_000)
    assert "14 touches" in page.inner_text("#counts")
    assert page.inner_text("#worst") != worst_before            # the advice changed
    assert page.inner_text("#error") == ""


@pytest.mark.skipif(not os.path.exists(CHROMIUM) or shutil.which(CHROMIUM) is None,
                    reason="Debian's chromium is not installed at /usr/bin/chromium")
def test_page_reads_the_controller_in_a_real_browser(session_path, controller):  # noqa: F811
    """Connect (the page started with a controller), read, accept the touch, see the advice
    change."""
    sync_api = pytest.importorskip("playwright.sync_api")
    from calib.commission.controller import ControllerReadings
    from calib.commission.server import CommissionState, make_server
    path, touch = session_path
    _, url = controller
    jog(url, joints=touch["joints_deg"], encoder=touch["encoder"])
    readings = ControllerReadings(url)
    server = make_server(CommissionState(path), "127.0.0.1", 0, None, readings)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        with sync_api.sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=BROWSER_ARGS)
            try:
                _read_and_accept_a_touch(browser.new_page(), server.server_port, touch)
            finally:
                browser.close()
    finally:
        server.shutdown()
        thread.join(5)
        readings.close()
    saved = json.loads(path.read_text())
    assert saved["observations"][-1]["encoder"] == touch["encoder"]
    assert saved["observations"][-1]["joints_deg"] == pytest.approx(touch["joints_deg"], abs=1e-3)
