"""The benchmark's per-lump error table (studies.bench.perception.lump_row) against the truth."""
import numpy as np
import pytest

from perception.evaluate import match_lumps
from perception.lumps import detect_lumps
from perception.render import conditions, render_belt_frame


@pytest.fixture(scope="module")
def rows():
    from studies.bench.perception import lump_row
    out = []
    for seed, name in ((102, "default"), (103, "uneven")):
        frame = render_belt_frame(seed, 12, appearance=conditions(name), touching_fraction=0.3)
        matches, _ = match_lumps(frame, detect_lumps(frame.image))
        out += [(frame, m, lump_row(frame, m, seed)) for m in matches
                if m.truth is not None and not m.truth.cut]
    return out


def test_rows_name_the_lump_and_its_error(rows):
    assert len(rows) >= 10
    kinds = {r["kind"] for _, _, r in rows}
    assert "touching" in kinds and kinds <= {"plain", "veined", "touching"}
    for frame, m, r in rows:
        t = frame.lumps[r["lump"]]
        assert t is m.truth and r["veined"] == t.textured and r["class"] == t.cls
        assert r["error_px"] == pytest.approx(np.hypot(*r["error_uv"]), abs=2e-3)
        assert r["error_px"] == pytest.approx(m.centroid_error_px, abs=1e-3)


def test_shifts_of_missed_and_extra_pixels_add_up_to_the_error(rows):
    # the mask's error is the sum of what it missed and what it added: the two shifts and the
    # weights' add up to the error vector, up to the masks' own pixel steps against the
    # polygon (up to ≈ 0.04 px on these frames) and the area in the denominator (the truth's,
    # not the detection's)
    for _, _, r in rows:
        total = np.add(np.add(r["shift_missed"], r["shift_extra"]), r["shift_weights"])
        assert np.abs(total - r["error_uv"]).max() <= 0.05 + 0.1 * r["error_px"], r
