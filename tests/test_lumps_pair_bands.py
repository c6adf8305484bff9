"""Outline bands of the lumps of touching pairs: pieces a vein cuts off joined again, and
bands kept only where the lump's own edge blur does not explain them."""
import numpy as np

from perception.lumps.at_pixels import FractionGiven
from perception.lumps.bands import _band_box, bands_past_blur, edge_spread
from perception.lumps.pairs import join_pieces
from perception.lumps.veins import _fraction_half


def _ring_cut_piece():
    parts = np.zeros((120, 160), np.uint8)
    parts[20:100, 20:90] = 1                      # lump 1 ...
    parts[20:40, 40:70] = 0                       # ... a vein 3 px wide runs round a piece
    parts[20:37, 43:67] = 1                       # at its outline (the top): a piece apart
    parts[20:100, 102:150] = 2                    # lump 2, 12 px away
    return parts


def test_a_piece_a_thin_vein_cuts_off_is_joined_again():
    parts = _ring_cut_piece()
    grown = np.full(parts.shape, 255, np.uint8)
    before = parts.copy()
    join_pieces(parts, 2, grown)
    import cv2
    n, _ = cv2.connectedComponents((parts == 1).astype(np.uint8), connectivity=8)
    assert n == 2                                 # one piece (and the background)
    assert (parts[37:40, 43:67] == 1).all()       # the vein under the piece is lump 1's
    assert (parts[:, 90:102] == 0).all()          # the gap between the two lumps is not
    assert (parts[before == 2] == 2).all() and (parts == 2).sum() == (before == 2).sum()
    assert (parts[:20] == 0).all()                # nothing above the outline


def test_one_piece_is_left_alone():
    parts = _ring_cut_piece()
    parts[20:37, 43:67] = 0                       # no piece apart: a notch stays a notch
    before = parts.copy()
    join_pieces(parts, 2, np.full(parts.shape, 255, np.uint8))
    np.testing.assert_array_equal(parts, before)


def _edge_frame(band: bool, seed: int = 3):
    """A lump (grey 60) on a belt (140), blurred (σ 0.8 px, 1 px more along u), noise σ 2;
    with ``band``, a vein band 3 px wide at 70 % of the way to the belt along its top."""
    import cv2
    rng = np.random.default_rng(seed)
    H = W = 160
    truth = np.zeros((H, W), np.float32)
    cv2.circle(truth, (80, 80), 45, 1.0, -1)
    if band:
        cv2.ellipse(truth, (80, 80), (47, 47), 0, 230, 310, 0.3, 3)   # 1 - 0.7: frac 0.3
    img = 140.0 - 80.0 * truth
    img = cv2.GaussianBlur(img, (0, 0), sigmaX=1.28, sigmaY=0.8)
    img = np.clip(img + rng.normal(0, 2.0, img.shape), 0, 255).astype(np.uint8)
    mine = np.zeros((H, W), np.uint8)
    cv2.circle(mine, (80, 80), 45, 255, -1)
    ring = cv2.subtract(cv2.dilate(mine, np.ones((9, 9), np.uint8)), mine)
    top = np.zeros_like(mine)
    cv2.ellipse(top, (80, 80), (49, 49), 0, 235, 305, 255, -1)
    added = cv2.bitwise_and(ring, top)            # candidate band pixels 1…4 px out, on top
    core = cv2.erode(mine, np.ones((9, 9), np.uint8))
    belt = np.full((H // 4, W // 4), 140.0, np.float32)
    lump = np.full((H // 4, W // 4), 60.0, np.float32)
    return img, mine, core, added, belt, lump


def test_a_band_is_kept_and_a_blurred_edge_is_not():
    free = np.full((160, 160), 255, np.uint8)
    for band in (True, False):
        img, mine, core, added, belt, lump = _edge_frame(band)
        assert np.count_nonzero(added) > 100
        kept = bands_past_blur(added, mine, core, free, img, belt, lump, 4, 2.0)
        if band:
            assert np.count_nonzero(kept) == np.count_nonzero(added)
        else:
            assert not kept.any()


def test_the_edge_spread_is_measured_along_each_axis():
    import cv2
    img, mine, *_, belt, lump = _edge_frame(False)
    frac, _ = _fraction_half(img, belt, lump, 8)
    du, dv = (cv2.dilate(mine, np.ones(k, np.uint8)) for k in ((1, 3), (3, 1)))
    ring_u, ring_v = cv2.subtract(du, dv), cv2.subtract(dv, du)
    m01 = cv2.min(mine, 1)
    su = edge_spread(FractionGiven(frac), m01, 1.0, cv2.findNonZero(ring_u).reshape(-1, 2), True)
    sv = edge_spread(FractionGiven(frac), m01, 1.0, cv2.findNonZero(ring_v).reshape(-1, 2),
                     False)
    assert su > sv and 1.0 <= su <= 1.5 and 0.6 <= sv <= 1.0


def test_the_band_box_holds_the_lump_with_the_band_margin():
    mask = np.zeros((200, 160), np.uint8)
    mask[60:101, 50:91] = 255
    (y0, y1, x0, x1), cells = _band_box(mask, 4, 6)
    reach = (2 * 2 + 2) * 4                       # twice the band's 2 cells and two cells, px
    assert (y0, x0) == (60 - reach, 48 - reach) and (y1, x1) == (104 + reach, 92 + reach)
    assert cells == np.s_[y0 // 4:y1 // 4, x0 // 4:x1 // 4]
