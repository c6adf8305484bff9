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
    assert lumps and all(d.cls == "gangue" and d.score == 0.5 for d in lumps)


# ---------------------------------------------------------------- real-belt conditions

def _learned(look):
    from perception.background import BeltBackground
    from perception.render import render_empty_belt
    return BeltBackground.learn(render_empty_belt(900 + i, appearance=look) for i in range(6))


@pytest.mark.parametrize("name", ["uneven", "dark"])
def test_uneven_light_and_dark_belt_with_a_learned_background(name):
    from perception.render import conditions
    look = conditions(name)
    model = _learned(look)
    plain = []
    for seed in range(110, 113):
        frame = render_belt_frame(seed, 12, appearance=look)
        matches, missed = match_lumps(frame, detect_lumps(frame.image, background=model))
        assert all(m.truth is not None for m in matches), "no false lumps"
        assert not [t for t in missed if not t.cut], "every complete lump found"
        plain += [m.centroid_error_px for m in matches
                  if not m.truth.cut and not m.truth.textured]
    assert len(plain) >= 8
    assert max(plain) <= 0.3
    assert model.frames == 6 + 3                   # learned, then updated by every frame


def test_touching_pairs_are_split():
    from perception.render import conditions
    look = conditions("uneven")
    model = _learned(look)
    pairs = split = 0
    errors = []
    for seed in (120, 121):
        frame = render_belt_frame(seed, 12, appearance=look, touching_fraction=0.3)
        matches, _ = match_lumps(frame, detect_lumps(frame.image, background=model))
        hit = {m.truth.index for m in matches if m.truth is not None}
        for t in frame.lumps:
            if t.touching is not None and t.index < t.touching:
                pairs += 1
                split += t.index in hit and t.touching in hit
        errors += [m.centroid_error_px for m in matches if m.truth is not None
                   and not m.truth.cut and m.truth.touching is not None]
    assert pairs >= 3 and split == pairs
    # the split follows the grey boundary between the two lumps (the straight line between
    # the neck notches was off by up to 3 px)
    assert len(errors) >= 6 and max(errors) <= 0.3


def test_veins_reaching_the_outline_stay_lump():
    import dataclasses

    from perception.render import conditions
    look = dataclasses.replace(conditions("uneven"), textured_fraction=1.0)
    model = _learned(look)
    errors = []
    for seed in (120, 121):
        frame = render_belt_frame(seed, 12, appearance=look)
        matches, _ = match_lumps(frame, detect_lumps(frame.image, background=model))
        errors += [m.centroid_error_px for m in matches if m.truth is not None
                   and not m.truth.cut and m.truth.textured]
    # veins close to the belt's grey that reach the outline cut notches out of a lump
    # (errors up to 1.5 px before); the benchmark's p95 over veined lumps is in
    # docs/bench-perception.md
    assert len(errors) >= 8
    assert np.median(errors) <= 0.2 and max(errors) <= 0.5


def test_complete_lump_near_the_image_edge_is_not_flagged_border():
    # issue-6 benchmark frame 17: a complete lump whose outline ends 5.6 px from the right
    # edge. A closing that took the outside of the image as material filled the belt between
    # it and the edge: flagged border, centroid 0.38 px off.
    frame = render_belt_frame(17, 12)
    matches, _ = match_lumps(frame, detect_lumps(frame.image))
    m = next(m for m in matches if m.truth is not None and m.truth.index == 8)
    assert not m.truth.cut and not m.lump.border
    assert m.centroid_error_px <= 0.1


def test_closing_does_not_grow_towards_the_image_edge():
    from perception.lumps.masks import close_within
    mask = np.zeros((20, 20), np.uint8)
    mask[5:15, 5:17] = 255                   # 3 px from the right edge
    mask[5:15, 0:3] = 255                    # reaches the left edge
    mask[9:11, 8:12] = 0                     # a hole
    out = close_within(mask, np.ones((7, 7), np.uint8))
    assert not out[:, 17:].any()             # not bridged to the right edge
    assert out[5:15, 0].all()                # the region at the left edge keeps its pixels
    assert out[9:11, 8:12].all()             # the hole is closed


def test_split_region_two_discs_versus_one_irregular_lump():
    from perception.lumps.coarse import split_region
    v, u = np.mgrid[0:120, 0:200]
    pair = (((u - 60) ** 2 + (v - 60) ** 2 < 45 ** 2)
            | ((u - 128) ** 2 + (v - 60) ** 2 < 24 ** 2)).astype(np.uint8) * 255
    labels, n = split_region(pair, 0.75)
    assert n == 2
    assert {labels[60, 60], labels[60, 135]} == {1, 2}
    theta = np.arctan2(v - 60, u - 100)
    r = 50 * (1 + 0.1 * np.cos(3 * theta) + 0.05 * np.sin(5 * theta))
    blob = (np.hypot((u - 100) / 1.5, v - 60) < r).astype(np.uint8) * 255
    assert split_region(blob, 0.75)[1] == 1


def test_background_model_learns_the_light_and_follows_it():
    from perception.background import reduce
    from perception.render import conditions, illumination_field, render_empty_belt
    look = conditions("uneven")
    model = _learned(look)
    light = reduce((illumination_field((2048, 2592), look) * 100).astype(np.uint8), 4) / 100
    ratio = model.mean / (look.belt_level * light)
    assert np.percentile(np.abs(ratio - 1), 95) < 0.03      # the flat field, to 3 %
    brighter = np.clip(render_empty_belt(950, appearance=look).astype(float) * 1.1, 0, 255)
    before = float(model.mean.mean())
    for _ in range(20):
        model.update(reduce(brighter.astype(np.uint8), 4), np.zeros(model.mean.shape, np.uint8))
    assert model.mean.mean() > before * 1.05                 # slow, but it follows


@pytest.fixture(scope="module")
def dark_belt():
    from perception.render import conditions
    look = conditions("dark")
    return look, _learned(look)


def _centroid_error(frame, model, index, settings):
    import copy
    lumps = detect_lumps(frame.image, settings, background=copy.deepcopy(model), learn=False)
    matches, _ = match_lumps(frame, lumps)
    return next(m.centroid_error_px for m in matches
                if m.truth is not None and m.truth.index == index)


@pytest.mark.parametrize("seed, index, bound_px", [(117, 9, 0.25), (100, 3, 0.35)])
def test_belt_grey_veins_along_the_outline_stay_lump(dark_belt, seed, index, bound_px,
                                                     monkeypatch):
    # dark belt: a veined gangue (117/9) and coal (100/3) lump whose veins, a few grey
    # levels off the belt, run along the outline as bands 1–6 px wide and reach it in wide
    # notches (the 16 px closing on the grid does not see them; their mean grey is within
    # the belt's noise of it). Kept now by the lump's own veins (outline_veins) and by
    # their grain (the texture test): 0.62 / 0.55 px before, 0.15 / 0.28 px now.
    import perception.lumps.veins as lump_veins
    from perception.lumps import DetectorSettings
    look, model = dark_belt
    frame = render_belt_frame(seed, 12, appearance=look, touching_fraction=0.1)
    assert frame.lumps[index].textured and not frame.lumps[index].cut
    now = _centroid_error(frame, model, index, DetectorSettings())
    monkeypatch.setattr(lump_veins, "VEIN_TEXTURE", 0.0)
    before = _centroid_error(frame, model, index, DetectorSettings(vein_band_px=0,
                                                                   veined_notches=False,
                                                                   notch_fit_order=0))
    assert before > 0.45            # what the bands cost without either test (or the notches
                                    # and the wide pockets' fill)
    assert now < bound_px


def test_outline_veins_leave_plain_lumps_alone():
    # has_veins keeps lumps without veins out of outline_veins: a default frame's lumps are
    # the same to the last bit with and without it
    from perception.lumps import DetectorSettings
    frame = render_belt_frame(101, 12)
    with_bands = detect_lumps(frame.image, DetectorSettings())
    without = detect_lumps(frame.image, DetectorSettings(vein_band_px=0))
    assert len(with_bands) == len(without) >= 5
    for a, b in zip(with_bands, without, strict=True):
        assert (a.u, a.v, a.area_px) == (b.u, b.v, b.area_px)
