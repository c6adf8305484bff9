"""The plant status endpoint (token beyond loopback) and the drift watch."""
import json
import urllib.error
import urllib.request

import pytest

from calib.errors import InputError
from runtime.status_http import StatusServer


def get(url, token=None):
    req = urllib.request.Request(url)
    if token:
        req.add_header("Authorization", f"Bearer {token}")
    with urllib.request.urlopen(req, timeout=5) as r:
        return r.status, json.loads(r.read())


def test_status_endpoint_and_token():
    st = {"frames": 3, "link": {"connected": True}, "drift": {"alarms": []}}
    srv = StatusServer("127.0.0.1:0", lambda: st)
    try:
        assert get(srv.url) == (200, st)
        assert get(srv.url.replace("/status", "/health")) == (200, {"ok": True})
    finally:
        srv.close()
    with pytest.raises(InputError):
        StatusServer("0.0.0.0:0", lambda: st)            # beyond loopback without a token
    srv = StatusServer("127.0.0.1:0", lambda: st, token="s3cret")
    try:
        for bad in (None, "wrong"):
            with pytest.raises(urllib.error.HTTPError) as e:
                get(srv.url, bad)
            assert e.value.code == 401
        assert get(srv.url, "s3cret") == (200, st)
    finally:
        srv.close()


def test_drift_watch_finds_an_encoder_scale_drift_and_stays_quiet_before():
    from studies.drift_study import detection_run
    r, watch = detection_run("scale", ref_min=3.0, after_min=3.0, seed=4)
    assert r["alarms_before_onset"] == 0
    assert r["detected_after_s"] is not None and r["detected_after_s"] < 600
    first = watch.alarms[0]
    assert first["channel"] == "encoder_scale"
    assert abs(first["change"] - 0.3) < max(0.1, first["ci95"] * 2)


@pytest.mark.slow
@pytest.mark.parametrize("kind,channel,size", [("yaw", "camera_yaw", -0.1), ("shift", "camera_shift_x", 1.0)])
def test_drift_watch_finds_camera_moves(kind, channel, size):
    from studies.drift_study import detection_run
    r, watch = detection_run(kind, ref_min=10.0, after_min=10.0, seed=1)
    assert r["alarms_before_onset"] == 0 and r["detected_after_s"] < 600
    first = watch.alarms[0]
    assert first["channel"] == channel and abs(first["change"] - size) < 0.3 * abs(size)
