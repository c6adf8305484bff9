"""Belt noise past a half-height cut near the belt's grey (issue 13, dark belt): dropped
before the outline's closing, so it does not grow a rim of belt along a low-contrast edge."""
import numpy as np
import pytest

from perception.lumps import DetectorSettings, detect_lumps
from perception.lumps.masks import drop_specks

BELT = 56.0


def _reference_specks(mask, neighbours):
    import cv2
    count = cv2.boxFilter((mask > 0).astype(np.uint8), -1, (3, 3), normalize=False,
                          borderType=cv2.BORDER_CONSTANT)
    return np.where((count >= neighbours) & (mask > 0), 255, 0).astype(np.uint8)


@pytest.mark.parametrize("neighbours", [1, 2, 3, 4, 5, 9])
def test_drop_specks_counts_the_3x3_neighbourhood(neighbours):
    rng = np.random.default_rng(neighbours)
    mask = ((rng.random((120, 150)) < 0.35) * 255).astype(np.uint8)
    assert np.array_equal(drop_specks(mask, neighbours), _reference_specks(mask, neighbours))


def test_drop_specks_keeps_an_outline_and_a_one_pixel_line():
    mask = np.zeros((60, 60), np.uint8)
    mask[10:50, 10:30] = 255        # a lump's edge
    mask[30, 35:55] = 255           # a line one pixel wide (a vein's thin bridge)
    mask[5, 45] = mask[52, 5] = 255  # isolated noise
    mask[55, 40:42] = 255           # a pair
    out = drop_specks(mask, 3)
    assert (out[10:50, 10:30] == 255).all()
    assert (out[30, 36:54] == 255).all()
    assert out[5, 45] == 0 and out[52, 5] == 0 and not out[55, 40:42].any()


def _disc(seed, lump, noise=2.5, shape=(600, 600), r=150.0):
    """A blurred elliptic lump of grey ``lump`` on a flat belt with sensor noise; truth from
    its 4× supersampled coverage."""
    import cv2
    rng = np.random.default_rng(seed)
    h, w = shape
    cy, cx = h / 2 + rng.uniform(-5, 5), w / 2 + rng.uniform(-5, 5)
    f, sub = 4, 16
    big = np.zeros((h * f, w * f), np.uint8)
    centre = (int(round(((cx + 0.5) * f - 0.5) * sub)), int(round(((cy + 0.5) * f - 0.5) * sub)))
    cv2.ellipse(big, centre, (int(r * f * sub), int(0.8 * r * f * sub)), rng.uniform(0, 180),
                0, 360, 255, -1, cv2.LINE_8, 4)
    cover = cv2.resize(big, (w, h), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
    img = cv2.GaussianBlur(BELT + cover * (lump - BELT), (0, 0), 1.0)
    img += rng.normal(0.0, noise, img.shape).astype(np.float32)
    m = cv2.moments(cover)
    truth = (m["m10"] / m["m00"], m["m01"] / m["m00"], m["m00"])
    return np.clip(np.rint(img), 0, 255).astype(np.uint8), truth


def _errors(lump, **kw):
    out = []
    for seed in range(8):
        img, (u, v, area) = _disc(seed, lump)
        found = detect_lumps(img, DetectorSettings(belt_level=BELT, **kw))
        assert len(found) == 1
        d = found[0]
        out.append((float(np.hypot(d.u - u, d.v - v)), (d.area_px - area) / area))
    return np.array(out)


def test_low_contrast_edge_grows_no_rim_of_belt():
    # contrast 12 grey levels against a belt noise of 2.5: the half-height cut lies 2.4 σ
    # from the belt's grey, so about 1 % of the belt pixels along the edge cross it
    with_rule = _errors(44.0)
    without = _errors(44.0, edge_neighbours=0)
    assert np.abs(with_rule[:, 1]).mean() <= 0.002 and with_rule[:, 0].max() <= 0.1
    # the rim the closing grows from them without the rule (so this test can fail)
    assert without[:, 1].mean() >= 0.003


def test_high_contrast_edges_are_left_as_they_were():
    # the rule only acts where the cut lies within speck_sigma noise σ of the belt's grey
    assert np.array_equal(_errors(20.0), _errors(20.0, edge_neighbours=0))


@pytest.mark.slow
def test_dark_belt_lump_in_a_dark_corner_keeps_its_outline():
    # dark-belt benchmark frame 17, lump 8: a veined coal lump 9 px from the image's left
    # edge, where light gradient and vignetting leave the belt 10 grey levels above the
    # coal; belt noise past the cut grew a 4 px rim of belt along its left side (1.35 px)
    from perception.evaluate import match_lumps
    from perception.render import conditions, render_belt_frame
    from studies.bench.perception import LUMPS_PER_FRAME, TOUCHING_FRACTION, belt_model
    frame = render_belt_frame(17, LUMPS_PER_FRAME, appearance=conditions("dark"),
                              touching_fraction=TOUCHING_FRACTION)
    errors = {}
    for kw in ({}, {"edge_neighbours": 0}):
        matches, _ = match_lumps(frame, detect_lumps(frame.image, DetectorSettings(**kw),
                                                     background=belt_model("dark")))
        errors[bool(kw)] = {m.truth.index: m.centroid_error_px for m in matches
                            if m.truth is not None and not m.truth.cut}
    assert errors[False][8] <= 0.4
    assert errors[True][8] >= 1.0
