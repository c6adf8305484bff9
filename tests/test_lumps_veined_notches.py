"""A veined lump's narrow notches are its veins (:func:`perception.lumps.veins.vein_patches`
with ``veined``): rendered dark-belt lumps against their truth, and the rule on a drawn lump."""
import copy
import dataclasses

import numpy as np

from perception.lumps import DetectorSettings, detect_lumps
from perception.render import render_belt_frame
from tests.test_perception_lumps import dark_belt  # noqa: F401  (the fixture: learned model)


def _lump_error(frame, model, index, settings, margin=60):
    """Centroid error (px) of lump ``index`` detected in a crop of ``frame`` around it (on
    whole cells of the model's grid, the model cropped alike: the detection of a lump depends
    on its neighbourhood only), and the detection (u, v, area)."""
    sc = model.scale
    ys, xs = np.nonzero(frame.labels == index + 1)
    y0, x0 = max(0, (ys.min() - margin) // sc * sc), max(0, (xs.min() - margin) // sc * sc)
    y1, x1 = -(-(ys.max() + margin) // sc) * sc, -(-(xs.max() + margin) // sc) * sc
    cells = np.s_[y0 // sc:y1 // sc, x0 // sc:x1 // sc]
    local = dataclasses.replace(copy.deepcopy(model), mean=model.mean[cells].copy(),
                                var=model.var[cells].copy(),
                                weight=np.asarray(model.weight)[cells].copy()
                                if np.ndim(model.weight) else model.weight)
    image = np.ascontiguousarray(frame.image[y0:y1, x0:x1])
    lumps = detect_lumps(image, settings, background=local, learn=False)
    tu, tv = frame.lumps[index].centroid_px
    lump = min(lumps, key=lambda d: np.hypot(d.u + x0 - tu, d.v + y0 - tv))
    return float(np.hypot(lump.u + x0 - tu, lump.v + y0 - tv)), (lump.u, lump.v, lump.area_px)


def test_a_veined_coal_lump_keeps_its_belt_grey_vein_pockets(dark_belt):  # noqa: F811
    # dark belt, frame 113: lump 1 (veined coal) has vein pockets at its outline whose grey is
    # within 1–3 levels of the belt's (the grey test rejected them: 0.77 px); lumps 3 and 7
    # are plain coal (no veins inside: their notches keep the grey test, results identical)
    look, model = dark_belt
    frame = render_belt_frame(113, 12, appearance=look, touching_fraction=0.1)
    assert frame.lumps[1].textured and not frame.lumps[1].cut
    # (before: the wide pockets' smooth-outline fill off too, or it takes these pockets)
    before, _ = _lump_error(frame, model, 1, DetectorSettings(veined_notches=False,
                                                              notch_fit_order=0))
    now, _ = _lump_error(frame, model, 1, DetectorSettings())
    assert before > 0.7 and now < 0.65
    for plain in (3, 7):
        assert not frame.lumps[plain].textured and frame.lumps[plain].touching is None
        off = _lump_error(frame, model, plain, DetectorSettings(veined_notches=False))
        assert _lump_error(frame, model, plain, DetectorSettings()) == off
        assert off[0] < 0.15


def test_a_veined_coal_lump_keeps_two_vein_pockets(dark_belt):  # noqa: F811
    # dark belt, frame 100 lump 3: two round vein pockets (107 and 148 px, 0.8–1.3 levels
    # under the belt's grey: 2.4 and 3.2 standard errors, under the test's 5) at its outline
    look, model = dark_belt
    frame = render_belt_frame(100, 12, appearance=look, touching_fraction=0.1)
    assert frame.lumps[3].textured and frame.lumps[3].touching is None
    before, _ = _lump_error(frame, model, 3, DetectorSettings(veined_notches=False,
                                                              notch_fit_order=0))
    now, _ = _lump_error(frame, model, 3, DetectorSettings())
    assert before > 0.27 and now < 0.22


def _notched_lump(notch_grey, noise=2.0, seed=0):
    """A coal lump (grey 45, a disc of 40 px) on a belt of grey 80 with a notch 12 px wide and
    14 px deep at its outline of grey ``notch_grey``, with pixel noise; the lump's mask
    without the notch."""
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:128, 0:128]
    disc = np.hypot(u - 64, v - 64) <= 40
    notch = disc & (np.abs(u - 64) <= 6) & (v >= 64 + 40 - 14)
    grey = np.where(disc, 45.0, 80.0)
    grey[notch] = notch_grey
    roi = np.clip(np.rint(grey + rng.normal(0, noise, grey.shape)), 0, 255).astype(np.uint8)
    refined = ((disc & ~notch) * 255).astype(np.uint8)
    return roi, refined, notch


def test_vein_patches_takes_a_belt_grey_notch_of_a_veined_lump():
    from perception.lumps.veins import vein_patches
    grown = np.full((128, 128), 255, np.uint8)
    belt = np.full((32, 32), 80.0, np.float32)
    lump = np.full((32, 32), 45.0, np.float32)

    def found(notch_grey, veined):
        roi, refined, notch = _notched_lump(notch_grey)
        return vein_patches(roi, refined, grown, belt, lump, 4, 2.0, 16.0, 5.0,
                            veined=veined) > 0, notch
    grey_test, notch = found(70.0, False)       # 10 levels off the belt: a vein by its grey
    assert grey_test.sum() > 0.6 * notch.sum() and not (grey_test & ~notch).any()
    belt_grey, _ = found(79.0, False)           # 1 level off: not enough for the grey test
    assert not belt_grey.any()
    veined, _ = found(79.0, True)               # a veined lump's: the same notch, any grey
    assert np.array_equal(veined, grey_test)


def test_a_view_one_lump_fills_is_not_a_change_of_light(dark_belt):  # noqa: F811
    """In a crop around one lump its few belt cells scatter by 3–4 % per band of rows: that was
    taken for a change of light (the veined lumps above: 0.20 → 0.27 px). A band is off only
    beyond 3 standard errors of its level; the same crop 12 % darker or brighter is found."""
    from perception.background import light_gain, reduce
    look, model = dark_belt
    sc = model.scale
    for seed, index in ((100, 3), (113, 1)):
        frame = render_belt_frame(seed, 12, appearance=look, touching_fraction=0.1)
        ys, xs = np.nonzero(frame.labels == index + 1)
        y0, x0 = max(0, (ys.min() - 60) // sc * sc), max(0, (xs.min() - 60) // sc * sc)
        y1, x1 = -(-(ys.max() + 60) // sc) * sc, -(-(xs.max() + 60) // sc) * sc
        mean = model.mean[y0 // sc:y1 // sc, x0 // sc:x1 // sc]
        image = frame.image[y0:y1, x0:x1].astype(float)
        assert light_gain(reduce(image.astype(np.uint8), sc), mean, 0.12) is None
        for gain in (0.88, 1.12):
            lit = reduce(np.clip(np.rint(image * gain), 0, 255).astype(np.uint8), sc)
            g = light_gain(lit, mean, 0.12)
            assert g is not None and abs(float(np.median(g)) - gain) < 0.03
