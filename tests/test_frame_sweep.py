"""Faults the frame sweep (``python -m studies.bench.frame_sweep``) found in lump detection on
frames unlike ours, each on a small rendered frame."""
import copy

import numpy as np
import pytest

from perception.background import BeltBackground, light_gain, reduce
from perception.camera import Camera
from perception.evaluate import match_lumps
from perception.lumps import detect_lumps
from perception.render import Appearance, render_belt_frame, render_empty_belt


def camera(w: int, h: int) -> Camera:
    f = 3333.3 * w / 2592
    return Camera(np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]]), (0, 0, 0, 0, 0), (w, h))


def test_sides_not_multiples_of_the_cell_are_detected():
    """A 1281 × 1023 frame (before: an OpenCV broadcast error from the refine step, a
    traceback from ``sortcal detect``): the lumps found, centroids as on whole cells."""
    cam = camera(1281, 1023)
    frame = render_belt_frame(3, 10, camera=cam)
    belt = BeltBackground.learn([render_empty_belt(50 + i, camera=cam) for i in range(2)])
    lumps = detect_lumps(frame.image, background=belt)
    matches, missed = match_lumps(frame, lumps)
    assert all(m.truth is not None for m in matches) and len(matches) >= 5
    assert not [t for t in missed if not t.cut]
    errors = [m.centroid_error_px for m in matches if not m.truth.cut]
    assert max(errors) < 0.3
    w, h = cam.image_size
    for m in matches:
        lo, hi = m.truth.polygon_px.min(axis=0), m.truth.polygon_px.max(axis=0)
        inside = lo.min() > 3 and hi[0] < w - 5 and hi[1] < h - 5     # clear of the margin
        assert not (inside and m.lump.border) and not (m.truth.cut and not m.lump.border)


@pytest.fixture(scope="module")
def small_cell():
    """A 1280 × 1024 view of the reference belt and its background learned at full light."""
    cam = camera(1280, 1024)
    return cam, BeltBackground.learn([render_empty_belt(60 + i, camera=cam) for i in range(2)])


@pytest.mark.parametrize("gain", [0.8, 1.2])
def test_light_changed_since_the_belt_was_learned(small_cell, gain, caplog):
    """The light 20 % lower or higher than the learned belt's: before, the whole belt was
    material (one region, 10 of 48 lumps found, centroid p95 600 px, exit 0); now the gain
    is taken out, said in a warning, and the model stays in its own light."""
    cam, belt = small_cell
    belt = copy.deepcopy(belt)
    before = belt.mean.copy()
    frame = render_belt_frame(4, 10, camera=cam, appearance=Appearance(light_gain=gain))
    lumps = detect_lumps(frame.image, background=belt)
    matches, missed = match_lumps(frame, lumps)
    assert all(m.truth is not None for m in matches) and not [t for t in missed if not t.cut]
    assert max(m.centroid_error_px for m in matches if not m.truth.cut) < 0.3
    assert "light is" in caplog.text and f"{100 * (gain - 1):+.0f}" in caplog.text
    assert abs(float(np.median(belt.mean / before)) - 1.0) < 0.01


def test_light_gain_follows_rolling_shutter_bands_and_is_off_on_our_frames(small_cell):
    cam, belt = small_cell
    ours = render_belt_frame(5, 10, camera=cam)
    assert light_gain(reduce(ours.image, 4), belt.mean, 0.12) is None
    look = Appearance(flicker_rows=0.08, flicker_period_px=400.0)
    banded = render_belt_frame(5, 10, camera=cam, appearance=look)
    gain = light_gain(reduce(banded.image, 4), belt.mean, 0.12)
    rows = np.arange(0, 1024, 4) + 1.5
    # the bands' phase is the renderer's draw: fit amplitude and phase
    s, c = np.sin(2 * np.pi * rows / 400), np.cos(2 * np.pi * rows / 400)
    A = np.column_stack([np.ones_like(rows), s, c])
    coef, *_ = np.linalg.lstsq(A, gain[:, 0], rcond=None)
    assert np.hypot(coef[1], coef[2]) == pytest.approx(0.08, abs=0.01)
    off = A @ coef - gain[:, 0]      # within 2 % of the bands anywhere (the cut is at 12 %);
    assert np.sqrt(np.mean(off ** 2)) < 0.01 and np.abs(off).max() < 0.02   # (belt mottle)


def test_belt_edge_and_conveyor_frame_in_view(caplog):
    """The belt's edges and the conveyor's frame in view, the belt swaying ± 8 mm: before,
    the frame beyond the edges was never learned (not belt in the first frame's estimate, so
    never updated) and every frame reported it as two lumps 2592 px long (11 false in 6
    frames, exit 0). Now the fixed structure is learned, and what the sway uncovers, a band
    across the whole view, is left out with a warning."""
    cam = camera(1280, 1024)
    look = Appearance(belt_edge_mm=230.0, belt_sway_mm=8.0)
    belts = [render_empty_belt(70 + i, camera=cam, appearance=look) for i in range(4)]
    belt = BeltBackground.learn(belts)
    frame_grey = belt.mean[:8].mean()          # the top rows: the conveyor's frame (grey 60)
    assert abs(frame_grey - 60) < 10
    false = 0
    for seed in (1, 2):
        frame = render_belt_frame(seed, 10, camera=cam, appearance=look, belt_half_width_mm=215)
        matches, missed = match_lumps(frame, detect_lumps(frame.image, background=belt))
        false += sum(m.truth is None for m in matches)
        assert not [t for t in missed if not t.cut]
    assert false == 0
    assert "band across the whole view" in caplog.text


def test_a_band_across_the_view_keeps_the_lump_on_it():
    """A dark seam across the view through a lump: the seam is left out, the lump kept with
    its centroid (before: one region, the lump's centroid pulled along the seam)."""
    cam = camera(1280, 1024)
    frame = render_belt_frame(8, 1, camera=cam, appearance=Appearance())
    t = frame.lumps[0]
    assert t.visible and not t.cut
    img = frame.image.astype(np.float32)
    u = int(t.centroid_px[0])
    img[:, u - 2:u + 3] *= 0.7                 # a seam 5 px wide, 30 % darker, through the lump
    img = np.clip(img, 0, 255).astype(np.uint8)
    belt = BeltBackground.learn([render_empty_belt(80 + i, camera=cam) for i in range(2)])
    lumps = detect_lumps(img, background=belt)
    assert len(lumps) == 1
    assert np.hypot(lumps[0].u - t.centroid_px[0], lumps[0].v - t.centroid_px[1]) < 1.0


def test_lumps_below_the_least_area_are_said(caplog):
    """A 640 × 480 sensor over the same belt (1.08 mm/px): the default least area of 8000 px²
    is a 100 mm lump there, so most lumps went unreported with nothing said; now a warning
    names the regions left out. Our frames say nothing."""
    cam = camera(640, 480)
    frame = render_belt_frame(2, 14, camera=cam)
    lumps = detect_lumps(frame.image)
    in_view = sum(t.visible for t in frame.lumps)
    assert len(lumps) < in_view / 2 and "smaller than the least area" in caplog.text
    caplog.clear()
    detect_lumps(render_belt_frame(2, 12).image)
    assert "smaller than the least area" not in caplog.text


def test_lumps_covering_most_of_the_view_are_not_taken_for_a_light_change(small_cell):
    """Lumps of 300–500 mm cover most of the view: the light is the learned belt's, so no
    gain is taken out (a median of the frame / model ratios read −36 … −67 % there and cut
    the lumps into 63 pieces), and a lump cut by two edges of the image is no band."""
    cam, belt = small_cell
    frame = render_belt_frame(0, 4, camera=cam, size_range_mm=(300.0, 500.0))
    assert np.mean(frame.labels > 0) > 0.5
    assert light_gain(reduce(frame.image, 4), belt.mean, 0.12) is None
    matches, missed = match_lumps(frame, detect_lumps(frame.image, background=copy.deepcopy(belt)))
    assert all(m.truth is not None for m in matches) and not missed
    assert len({m.truth.index for m in matches}) == len(matches)


def test_water_streaks_since_the_belt_was_learned_are_light_not_lumps():
    """The frame sweep's `streaks` case (6 streaks along the belt, rows ± 6–12 %, not on the
    learned belt): round 10's significance test took each band's error from its own spread,
    which a streak across part of the band widens, so the light was left as it was and
    streaks became lumps (3 false in 6 frames, centroid p95 4.1 px, exit 0). A band's error
    is now one cell's noise (neighbours along a row) / √n."""
    from studies.bench.frame_sweep import CASES, PLACE, camera_of
    cam = camera_of(CASES["streaks"])
    belt = BeltBackground.learn([render_belt_frame(5000 + i, 0, camera=cam).image
                                 for i in range(2)])
    for seed in (0, 1):
        frame = render_belt_frame(seed, camera=cam, appearance=Appearance(belt_streaks=6), **PLACE)
        assert light_gain(reduce(frame.image, 4), belt.mean, 0.12) is not None
        matches, missed = match_lumps(frame, detect_lumps(frame.image, background=belt))
        assert not [m for m in matches if m.truth is None], seed          # no false lump
        assert not [t for t in missed if not t.cut], seed
