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


def test_image_directory_source_detects_rendered_lumps(tmp_path):
    """``sortcal run --source IMAGE_DIR``: frames.csv + images → detections through perception
    (the camera and video sources share this code; no camera here: they are untested)."""
    cv2 = pytest.importorskip("cv2")
    from perception.render import render_belt_frame
    from runtime.sources import open_source
    rows = ["image,encoder,t_s"]
    truth = []
    for k in range(3):
        fr = render_belt_frame(seed=k, n_lumps=5)
        cv2.imwrite(str(tmp_path / f"f{k}.png"), fr.image)
        rows.append(f"f{k}.png,{1000 + 2000 * k},{k / 7:.4f}")
        truth.append(len(fr.complete_lumps))
    (tmp_path / "frames.csv").write_text("\n".join(rows) + "\n")
    frames = list(open_source(str(tmp_path), cal=None))
    assert [f[1] for f in frames] == [1000, 3000, 5000]
    for frame, n in zip(frames, truth, strict=True):
        u, r, c = frame[2], frame[4], frame[6]
        assert len(u) >= n and (r > 0).all() and set(c.tolist()) <= {-1, 0, 1}
