"""``sortcal commission serve``: entries validated and saved atomically, resume, token, browser."""
from __future__ import annotations

import copy
import json
import os
import shutil
import subprocess
import sys
import threading
import urllib.request

import pytest

pytest.importorskip("flask")

CHROMIUM = "/usr/bin/chromium"


@pytest.fixture(scope="module")
def cell():
    from studies.cell import make_cell
    return make_cell(seed=3, n_targets=8, n_touches=14)


@pytest.fixture
def session_path(cell, tmp_path):
    """A fittable session with its last touch left out (to be entered through the page)."""
    doc = copy.deepcopy(cell.session)
    last = doc["observations"].pop()
    assert last["type"] == "touch"
    path = tmp_path / "session.json"
    path.write_text(json.dumps(doc))
    return path, {k: v for k, v in last.items() if k != "type"}


def test_a_bad_entry_changes_nothing_and_a_good_one_is_saved_and_resumed(session_path):
    from calib.commission.server import CommissionState, create_app
    path, touch = session_path
    client = create_app(CommissionState(path)).test_client()
    before = path.read_bytes()
    r = client.post("/api/touch", json={**touch, "encoder": "twelve"})
    assert r.status_code == 400
    assert "observation 21" in r.json["error"] and "'encoder'" in r.json["error"]
    r = client.post("/api/touch", json={**touch, "joints_deg": [0, 0]})
    assert r.status_code == 400 and "joints_deg" in r.json["error"]
    assert path.read_bytes() == before                       # nothing half-written
    w0 = client.get("/api/state").json["advice"]["worst_u95_mm"]
    r = client.post("/api/touch", json=touch)
    assert r.status_code == 200 and r.json["touches"] == 14
    assert r.json["advice"]["worst_u95_mm"] != w0
    saved = json.loads(path.read_text())
    assert saved["observations"][-1]["joints_deg"] == touch["joints_deg"]
    # a restarted server resumes: same session, the bound history kept
    again = CommissionState(path).state()
    assert again["touches"] == 14
    assert [h["touches"] for h in again["history"]] == [13, 14]
    for url in ("/plot/belt.svg", "/plot/map.png", "/plot/history.svg",
                "/download/calibration.json", "/download/report.html"):
        assert client.get(url).status_code == 200, url
    cal = json.loads(client.get("/download/calibration.json").data)
    assert cal["format"] == "sortcal-calibration/1"


def test_a_step_with_several_sightings_is_followed_on_the_page(session_path):
    """--sightings 3: the advice says where to sight, the page keeps the sightings still to
    take and then the touches, and the session reader takes the three sightings of one target."""
    from calib.commission.server import CommissionState, create_app
    path, _ = session_path
    state = CommissionState(path, sightings=3)
    client = create_app(state).test_client()
    adv = client.get("/api/state").json["advice"]
    sx, tx = adv["sight_x_belt_mm"], adv["touch_x_belt_mm"]
    assert len(sx) == 3 and sx == sorted(sx)
    camera = state.session.camera
    for i, (u, enc) in enumerate(((300.0, 5000), (1300.0, 10000), (2300.0, 15000))):
        r = client.post("/api/sight", json={"target": "C100", "encoder": enc, "height":
                                            adv["place"]["height_mm"], "pixel": [u, 1000.0]})
        assert r.status_code == 200, r.json
        g = r.json["in_progress"]
        assert g["target"] == "C100" and g["sightings_done"] == i + 1
        assert g["sight_x_belt_mm"] == sx[i + 1:] and g["touch_x_belt_mm"] == tx
    assert camera is not None and r.json["sightings"] == len(state.session.sightings)
    assert int((state.session.sightings.target == state.session.target_ids.index("C100")).sum()) == 3
    assert "sight_x_belt_mm" in json.loads(path.read_text())["commission"]["steps"]["C100"]
    assert b"sight here" in client.get("/plot/belt.svg").data


def test_token_is_required_off_loopback(session_path, tmp_path):
    from calib.commission.server import CommissionState, create_app, make_server
    from calib.errors import InputError
    path, _ = session_path
    state = CommissionState(path)
    with pytest.raises(InputError, match="token"):
        make_server(state, "0.0.0.0", 0, None)
    client = create_app(state, token="s3cret").test_client()
    assert client.get("/api/state").status_code == 401
    assert client.get("/api/state?token=wrong").status_code == 401
    assert client.post("/api/touch", json={}).status_code == 401
    assert client.get("/api/state", headers={"X-Sortcal-Token": "s3cret"}).status_code == 200
    assert client.get("/plot/map.png?token=s3cret").status_code == 200
    env = {k: v for k, v in os.environ.items() if k != "SORTCAL_TOKEN"}
    p = subprocess.run([sys.executable, "-m", "calib.cli", "commission", "serve", str(path),
                        "--port", "0", "--host", "0.0.0.0"], capture_output=True, text=True,
                       env=env, timeout=60)
    assert p.returncode == 2 and "token" in p.stderr and "Traceback" not in p.stderr


@pytest.fixture
def live_server(session_path):
    from calib.commission.server import CommissionState, make_server
    path, touch = session_path
    server = make_server(CommissionState(path), "127.0.0.1", 0, None)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{server.server_port}/", touch, path
    server.shutdown()
    thread.join(5)


@pytest.mark.skipif(not os.path.exists(CHROMIUM) or shutil.which(CHROMIUM) is None,
                    reason="Debian's chromium is not installed at /usr/bin/chromium "
                           "(.ci/run installs it with apt)")
def test_page_in_a_real_browser(live_server):
    """Load the page, enter a touch in the form, see the advice and the map change."""
    sync_api = pytest.importorskip("playwright.sync_api")
    url, touch, path = live_server
    with sync_api.sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=[
            "--no-sandbox", "--disable-gpu", "--disable-background-networking",
            "--disable-component-update", "--disable-sync", "--no-first-run"])
        try:
            page = browser.new_page()
            page.goto(url)
            page.wait_for_selector("#status", timeout=60_000)
            advice = json.loads(urllib.request.urlopen(url + "api/state", timeout=60).read())["advice"]
            want = ", ".join(f"{x:.0f}" for x in advice["sight_x_belt_mm"])   # default: 3
            assert page.inner_text("#sightx") == want
            worst_before = page.inner_text("#worst")
            map_before = page.get_attribute("#map", "src")
            counts_before = page.inner_text("#counts")
            page.wait_for_function("document.getElementById('map').naturalWidth > 0",
                                   timeout=60_000)
            # a wrong entry: a clear message, the form keeps what was typed
            form = page.locator("#touch")
            form.locator("input[name=target]").fill(touch["target"])
            form.locator("input[name=encoder]").fill("not a count")
            form.locator("input[name=height]").fill(str(touch["height"]))
            for name, v in zip(("j1", "j2", "j3"), touch["joints_deg"], strict=True):
                form.locator(f"input[name={name}]").fill(str(v))
            form.locator("button").click()
            page.wait_for_function("document.getElementById('error').textContent.includes('encoder')",
                                   timeout=60_000)
            assert form.locator("input[name=j1]").input_value() == str(touch["joints_deg"][0])
            form.locator("input[name=encoder]").fill(str(touch["encoder"]))
            form.locator("button").click()
            page.wait_for_function(
                f"document.getElementById('counts').textContent !== {json.dumps(counts_before)}",
                timeout=60_000)
            assert "14 touches" in page.inner_text("#counts")
            assert page.inner_text("#worst") != worst_before
            assert page.get_attribute("#map", "src") != map_before
            page.wait_for_function("document.getElementById('map').naturalWidth > 0",
                                   timeout=60_000)
            assert page.inner_text("#error") == ""
        finally:
            browser.close()
    saved = json.loads(path.read_text())
    assert saved["observations"][-1]["encoder"] == touch["encoder"]
