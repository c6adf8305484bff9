"""The motion blur measured in the frame itself (round 11, blur14): ``perception.blur`` against
the renderer's true smear, and ``sortcal detect`` flagging an untold blur above 12 px (before:
37 px of blur nobody reported gave centroids off by 2.45 px p95 with exit 0)."""
import json

import cv2
import numpy as np
import pytest

from calib.cli import main
from perception.blur import estimate_motion_blur, step_response
from perception.camera import Camera
from perception.cli.detect import DEFOCUS_SIGMA_PX, MAX_MOTION_BLUR_PX
from perception.lumps import detect_lumps
from perception.render import Appearance, conditions, motion_blur_px, render_belt_frame
from perception.camera import looking_down

WIDTH, HEIGHT = 1280, 1024
CAMERA = Camera(np.array([[3333.3 * WIDTH / 2592, 0, WIDTH / 2], [0, 3333.3 * WIDTH / 2592,
                                                                   HEIGHT / 2], [0, 0, 1.0]]),
                (0, 0, 0, 0, 0), (WIDTH, HEIGHT))
PX_PER_MS = motion_blur_px(CAMERA, looking_down(), Appearance(exposure_ms=1.0))


def frame_with(blur_px: float, condition: str = "default", seed: int = 2, **look):
    appearance = conditions(condition)
    for k, v in {"exposure_ms": max(blur_px, 1e-3) / PX_PER_MS, **look}.items():
        setattr(appearance, k, v)
    frame = render_belt_frame(seed, 12, camera=CAMERA, appearance=appearance)
    assert frame.motion_blur_px == pytest.approx(blur_px, abs=1e-2)
    return frame


def estimate(frame):
    lumps = detect_lumps(frame.image)
    return estimate_motion_blur(frame.image, [d.contour for d in lumps if not d.border])


def test_step_response_is_the_box_and_gaussian_of_an_edge():
    s = np.arange(-30, 31, dtype=float)
    ramp = step_response(s, 20.0, 1e-3)           # a box alone: a straight ramp 20 px long
    assert ramp[19] == pytest.approx(0.0, abs=1e-6) and ramp[41] == pytest.approx(1.0, abs=1e-6)
    assert ramp[30] == pytest.approx(0.5) and ramp[35] == pytest.approx(0.75, abs=1e-4)
    edge = step_response(s, 0.0, 2.0)              # a Gaussian alone: Φ(s / σ)
    assert edge[32] == pytest.approx(0.8413, abs=1e-4)
    assert np.gradient(step_response(s, 12.0, 1.0)).sum() == pytest.approx(1.0, abs=1e-3)


@pytest.mark.parametrize("blur_px, condition", [(0.0, "default"), (6.0, "dark"),
                                                 (20.0, "uneven")])
def test_the_estimate_follows_the_true_smear(blur_px, condition):
    """Small frames (1280 × 1024, 5–8 lumps): within 1.5 px of the truth, the optics' blur
    (σ 0.8 px plus the pixels) found as what every edge has."""
    est = estimate(frame_with(blur_px, condition))
    assert min(est.profiles) >= 12
    assert est.motion_px == pytest.approx(blur_px, abs=1.5)
    assert 0.6 < est.sigma_px < 1.6


def test_a_smear_longer_than_the_profiles_is_read_with_longer_ones():
    """70 px: the usual 97 px profiles lose the edges across u (no estimate, no flag before
    the second look); profiles twice as long read it."""
    est = estimate(frame_with(70.0))
    assert est.motion_px is not None and 55.0 < est.motion_px < 80.0


def test_defocus_widens_every_edge_and_is_not_motion_blur():
    est = estimate(frame_with(0.0, optical_sigma_px=3.2))
    assert est.motion_px < 5.0                     # not motion blur (the flag is at 12 px)
    assert est.sigma_px == pytest.approx(3.2, abs=0.5) and est.sigma_px > DEFOCUS_SIGMA_PX


def test_no_lumps_no_estimate():
    frame = render_belt_frame(1, 0, camera=CAMERA)
    est = estimate_motion_blur(frame.image, [])
    assert est.motion_px is None and est.sigma_px is None and est.profiles == (0, 0)
    assert estimate(frame).motion_px is None
    flat = np.full((400, 400), 128, np.uint8)         # an outline with no edge under it
    t = np.linspace(0, 2 * np.pi, 600, endpoint=False)
    ring = np.round(np.column_stack([200 + 120 * np.cos(t), 200 + 120 * np.sin(t)]))
    assert estimate_motion_blur(flat, [ring.astype(np.int32)]).profiles == (0, 0)


def _detect(tmp_path, capsys, frame, *options):
    path = tmp_path / "frame.png"
    assert cv2.imwrite(str(path), frame.image)
    status = main(["detect", str(path), "--json", "--no-classify", *options])
    captured = capsys.readouterr()
    return status, json.loads(captured.out.strip().splitlines()[-1]), captured.err


def test_detect_flags_an_untold_heavy_blur(tmp_path, capsys):
    """37 px of smear, no ``--motion-blur-px``: estimated, flagged, exit 3, and told how."""
    status, record, err = _detect(tmp_path, capsys, frame_with(37.0))
    assert 37.0 > MAX_MOTION_BLUR_PX and status == 3
    assert record["centroid_trusted"] is False and "motion_blur_px" not in record
    assert record["motion_blur_px_estimated"] == pytest.approx(37.0, abs=4.0)
    assert "estimated from the image" in err and "--motion-blur-px" in err


def test_detect_trusts_a_moderate_untold_blur(tmp_path, capsys):
    status, record, err = _detect(tmp_path, capsys, frame_with(6.0))
    assert status == 0 and record["centroid_trusted"] is True
    assert record["motion_blur_px_estimated"] == pytest.approx(6.0, abs=1.5) and not err


def test_a_told_blur_stands_and_a_contradiction_is_warned(tmp_path, capsys, caplog):
    """Told 4 px of a 30 px smear: the told figure decides (exit 0), with a warning."""
    status, record, _ = _detect(tmp_path, capsys, frame_with(30.0), "--motion-blur-px", "4")
    assert status == 0 and record["centroid_trusted"] is True and record["motion_blur_px"] == 4
    assert record["motion_blur_px_estimated"] > 25 and "--motion-blur-px 4, but" in caplog.text
