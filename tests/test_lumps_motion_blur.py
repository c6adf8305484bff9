"""Motion blur and the lump centroid (round 10, blur13): the renderer's smear is centred on the
exposure (no shift along the belt), but past ``MAX_MOTION_BLUR_PX`` the half-height cut of a
smeared outline scatters the centroid beyond the 0.3 px goal, so ``sortcal detect`` told the
blur flags the centroids (``centroid_trusted`` false, exit 3)."""
import json

import cv2
import numpy as np
import pytest

from calib.cli import main
from perception.cli.detect import MAX_MOTION_BLUR_PX
from perception.render import Appearance, render_belt_frame

MS_PER_PX = 1.0 / 1.8518518518518519        # demo camera, 500 mm/s: 1 ms of exposure = 1.85 px


def _detect(tmp_path, capsys, blur_px: float, seed: int = 3):
    frame = render_belt_frame(seed, 12, appearance=Appearance(exposure_ms=blur_px * MS_PER_PX))
    assert frame.motion_blur_px == pytest.approx(blur_px)
    path = tmp_path / f"blur{blur_px:g}.png"
    assert cv2.imwrite(str(path), frame.image)
    status = main(["detect", str(path), "--json", "--no-classify",
                   "--motion-blur-px", f"{blur_px:g}"])
    captured = capsys.readouterr()
    record = json.loads(captured.out.strip().splitlines()[-1])
    errors = []
    for d in record["detections"]:
        k = int(frame.labels[int(round(d["v"])), int(round(d["u"]))]) - 1
        if k < 0 or d["border"] or frame.lumps[k].cut:
            continue
        t = frame.lumps[k]
        errors.append((d["u"] - t.centroid_px[0], d["v"] - t.centroid_px[1]))
    return status, record, captured.err, np.array(errors)


def test_moderate_blur_keeps_the_centroid_goal_and_is_trusted(tmp_path, capsys):
    status, record, _, e = _detect(tmp_path, capsys, 10.0)
    assert status == 0 and record["centroid_trusted"] is True and record["motion_blur_px"] == 10
    assert len(e) >= 3 and np.hypot(*e.T).max() < 0.3


def test_heavy_blur_scatters_the_centroid_and_is_flagged(tmp_path, capsys):
    status, record, err, e = _detect(tmp_path, capsys, 37.0)
    assert 37.0 > MAX_MOTION_BLUR_PX
    assert status == 3 and record["centroid_trusted"] is False
    assert "motion blur" in err and "37" in err
    assert len(e) >= 3 and np.hypot(*e.T).max() > 0.3     # off the goal: the flag is earned
    assert abs(e[:, 0].mean()) < 0.5 * np.abs(e[:, 0]).max()   # scatter, not a shift along +u


def test_motion_blur_option_refuses_a_negative_figure(tmp_path, capsys):
    path = tmp_path / "f.png"
    assert cv2.imwrite(str(path), render_belt_frame(1, 2).image)
    assert main(["detect", str(path), "--motion-blur-px", "-1"]) == 2
    assert "--motion-blur-px" in capsys.readouterr().err


@pytest.mark.parametrize("length", [10.0, 20.0, 37.0])
def test_the_rendered_smear_is_centred_on_mid_exposure(length):
    from perception.render import motion_kernel
    kx, _ = motion_kernel(length, 0.8)
    taps = np.arange(len(kx)) - (len(kx) - 1) / 2
    assert float(kx @ taps) == pytest.approx(0.0, abs=1e-6)     # the truth: mid-exposure
    assert (kx > 1e-3).sum() >= length
