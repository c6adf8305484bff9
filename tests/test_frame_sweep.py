"""Faults the frame sweep (``python -m studies.bench.frame_sweep``) found in lump detection on
frames unlike ours, each on a small rendered frame."""
import numpy as np

from perception.background import BeltBackground
from perception.camera import Camera
from perception.evaluate import match_lumps
from perception.lumps import detect_lumps
from perception.render import render_belt_frame, render_empty_belt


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
