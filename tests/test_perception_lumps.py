"""Lump detection measured against the renderer's ground truth."""
import numpy as np
import pytest

from perception.evaluate import match_lumps
from perception.lumps import FEATURE_NAMES, detect_lumps
from perception.render import Appearance, belt_background, render_belt_frame, finish_image

SEEDS = range(100, 106)   # not the benchmark's seeds (0…59) nor the training seeds (1000…)


@pytest.fixture(scope="module")
def scored():
    out = []
    for seed in SEEDS:
        frame = render_belt_frame(seed, 12)
        lumps = detect_lumps(frame.image)
        out.append((frame, lumps, *match_lumps(frame, lumps)))
    return out


def test_complete_lumps_centroid_within_goal(scored):
    errors = [m.centroid_error_px for _, _, matches, _ in scored for m in matches
              if m.truth is not None and not m.truth.cut]
    assert len(errors) >= 25
    assert max(errors) <= 0.3          # issue goal
    assert np.median(errors) <= 0.1


def test_no_cut_lump_reported_complete(scored):
    n_cut = 0
    for _, _, matches, _ in scored:
        for m in matches:
            if m.truth is not None and m.truth.cut:
                n_cut += 1
                assert m.lump.border
    assert n_cut >= 5


def test_every_complete_lump_found_once_and_no_false_positives(scored):
    for _frame, _lumps, matches, missed in scored:
        assert all(m.truth is not None for m in matches)
        assert not [t for t in missed if not t.cut]
        assert len({m.truth.index for m in matches}) == len(matches)


def test_area_and_radius_match_truth(scored):
    for _, _, matches, _ in scored:
        for m in matches:
            if not m.truth.cut:
                poly = m.truth.polygon_px - m.truth.centroid_px
                assert m.lump.extent_px == pytest.approx(np.hypot(*poly.T).max(), abs=2.0)
                assert m.lump.area_px == pytest.approx(m.truth.area_px, rel=0.01)
                assert m.lump.radius_px == pytest.approx(np.sqrt(m.truth.area_px / np.pi),
                                                         rel=0.005)


def test_features_shape_and_record(scored):
    lump = scored[0][1][0]
    assert lump.features.shape == (len(FEATURE_NAMES),)
    d = lump.as_dict()
    assert set(d) == {"u", "v", "area_px", "radius_px", "extent_px", "border", "class", "score"}
    assert d["class"] == "unknown" and d["score"] is None


def test_empty_belt_gives_nothing():
    rng = np.random.default_rng(0)
    look = Appearance()
    img = finish_image(belt_background((2048, 2592), look, rng), look, 1.85, rng)
    assert detect_lumps(img) == []


def test_lumps_brighter_than_the_belt_are_found():
    look = Appearance(belt_level=60.0, coal_level=(150.0, 190.0), gangue_level=(150.0, 190.0))
    frame = render_belt_frame(11, 8, appearance=look)
    matches, missed = match_lumps(frame, detect_lumps(frame.image))
    complete = [m for m in matches if not m.truth.cut]
    assert complete and not [t for t in missed if not t.cut]
    assert max(m.centroid_error_px for m in complete) <= 0.3


def test_rejects_colour_images():
    with pytest.raises(ValueError):
        detect_lumps(np.zeros((10, 10, 3), np.uint8))


def test_plugged_in_classifier_is_used():
    class Constant:
        def classify(self, features):
            return ["gangue"] * len(features), np.full(len(features), 0.5)

    frame = render_belt_frame(3, 6)
    lumps = detect_lumps(frame.image, classifier=Constant())
    assert lumps and all(l.cls == "gangue" and l.score == 0.5 for l in lumps)
