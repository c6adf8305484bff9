"""Single lumps: the edge cut where glints lift a coal lump's local grey past the belt's, and
outline bands kept only past the lump's own edge blur."""
import numpy as np
import pytest

from perception import lumps


def _glinted_coal(seed: int, density: float, at: tuple[int, int]):
    """A coal lump (grey 40, radius 70 px) on a belt (80), with a cluster of glints (grey
    200, ``density`` of the pixels within 22 px of ``at``) inside its outline near it;
    blurred σ 0.8 px, noise σ 2. Returns the image and the true centroid."""
    import cv2
    rng = np.random.default_rng(seed)
    H, W = 256, 320
    truth = np.zeros((H, W), np.uint8)
    cv2.circle(truth, (160, 128), 70, 1, -1)
    img = np.where(truth > 0, 40.0, 80.0).astype(np.float32)
    yy, xx = np.mgrid[:H, :W]
    near = (truth > 0) & ((xx - at[0]) ** 2 + (yy - at[1]) ** 2 < 22 ** 2)
    img[near & (rng.random((H, W)) < density)] = 200.0
    img = cv2.GaussianBlur(img, (0, 0), 0.8)
    img = np.clip(img + rng.normal(0, 2.0, img.shape), 0, 255).astype(np.uint8)
    m = cv2.moments(truth, binaryImage=True)
    return img, (m["m10"] / m["m00"], m["m01"] / m["m00"])


@pytest.mark.parametrize("seed,density,at", [(0, 0.3, (160, 73)), (1, 0.3, (160, 73)),
                                             (0, 0.5, (112, 160)), (1, 0.5, (112, 160))])
def test_glints_near_the_outline_do_not_turn_the_cut_round(seed, density, at):
    # the cells under the glints average lighter than the belt: a cut half way to that
    # mean took the dark surface between the glints for belt (0.5–0.8 px off before)
    img, (u, v) = _glinted_coal(seed, density, at)
    found = lumps.detect_lumps(img, lumps.DetectorSettings(belt_level=80.0))
    assert len(found) == 1
    assert np.hypot(found[0].u - u, found[0].v - v) < 0.2


def test_wrong_side_cells_are_found_only_where_the_grey_crossed_the_belt():
    region = np.zeros((20, 20), np.uint8)
    region[4:16, 4:16] = 255
    belt = np.full((20, 20), 80.0, np.float32)
    small = np.where(region > 0, 40.0, 80.0).astype(np.float32)
    lump = small.copy()
    assert lumps.wrong_side_cells(lump, small, region, region, belt) is None
    lump[8:10, 14:16] = 90.0                      # lifted past the belt by glints
    half, cells = lumps.wrong_side_cells(lump, small, region, region, belt)
    assert (cells[8:10, 14:16] > 0).all() and cells[4:7].max() == 0
    assert half[8, 15] == pytest.approx(20.0)     # half the lump's own contrast, 80 − 40


def _edge(band: bool, seed: int = 3):
    """A lump (60) on a belt (140), blurred (σ 1.28 px along u, 0.8 along v), noise σ 2;
    with ``band`` a vein band 3 px wide at 70 % of the way to the belt along its top."""
    import cv2
    rng = np.random.default_rng(seed)
    truth = np.zeros((160, 160), np.float32)
    cv2.circle(truth, (80, 80), 45, 1.0, -1)
    if band:
        cv2.ellipse(truth, (80, 80), (47, 47), 0, 230, 310, 0.3, 3)
    img = cv2.GaussianBlur(140.0 - 80.0 * truth, (0, 0), sigmaX=1.28, sigmaY=0.8)
    img = np.clip(img + rng.normal(0, 2.0, img.shape), 0, 255).astype(np.uint8)
    mine = np.zeros((160, 160), np.uint8)
    cv2.circle(mine, (80, 80), 45, 255, -1)
    top = np.zeros_like(mine)
    cv2.ellipse(top, (80, 80), (49, 49), 0, 235, 305, 255, -1)
    added = cv2.bitwise_and(cv2.subtract(cv2.dilate(mine, np.ones((9, 9), np.uint8)), mine),
                            top)                  # a band 1…4 px out along the top
    return img, mine, added


@pytest.mark.parametrize("band", [True, False])
def test_a_single_lumps_band_is_kept_only_past_its_edge_blur(band, monkeypatch):
    import cv2
    img, mine, added = _edge(band)

    def bands(refined, *args):      # the half-resolution search: the band's pixels
        return cv2.bitwise_or(refined, added)
    monkeypatch.setattr(lumps, "with_outline_veins", bands)
    coarse = lumps.Coarse(None, None, None, None, scale=4, pixel_noise=2.0)
    core = cv2.erode(mine, np.ones((9, 9), np.uint8))
    grown = np.full(mine.shape, 255, np.uint8)
    belt = np.full((40, 40), 140.0, np.float32)
    lump = np.full((40, 40), 60.0, np.float32)
    out = lumps.with_single_outline_veins(mine.copy(), img, core, mine, grown, belt, lump,
                                          coarse, lumps.DetectorSettings())
    gained = cv2.countNonZero(cv2.subtract(out, mine))
    assert gained == (cv2.countNonZero(added) if band else 0)
    assert cv2.countNonZero(cv2.subtract(mine, out)) == 0
