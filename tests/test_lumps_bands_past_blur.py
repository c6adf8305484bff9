"""A single lump's outline bands kept only past its own edge blur
(:func:`perception.lumps.bands.half_bands_past_blur`): a drawn lump under motion blur with one
real band, and two rendered dark-belt lumps against their truth."""
import cv2
import numpy as np

from perception.lumps import DetectorSettings
from perception.lumps.bands import half_bands_past_blur
from perception.render import render_belt_frame
from tests.test_lumps_veined_notches import _lump_error
from tests.test_perception_lumps import dark_belt  # noqa: F401  (the fixture: learned model)


def _blurred_lump(band: bool, seed: int = 0):
    """A half-resolution lump as :func:`.veins.outline_veins` sees it: the fraction from belt
    (0) to lump (1) of a disc of radius 50 px smeared along u (a box of 5 px, the motion
    blur, and a Gaussian of 0.6 px), noise 0.02; with ``band``, a belt-grey vein along its
    outline below it (3 px wide, fraction 0.35, over 60°). Returns (fraction, the lump's mask
    (the half-height cut), the band's true pixels, the candidate bands: the pixels 1–3 px
    outside the cut above a tenth of the way on its right side (±35°, where its blurred edge
    faces u) and below it (±30°), as the half-resolution test finds them)."""
    h = w = 160
    v, u = np.mgrid[:h, :w]
    r, angle = np.hypot(u - 80.0, v - 80.0), np.degrees(np.arctan2(v - 80.0, u - 80.0))
    truth = (r <= 50).astype(np.float32)
    vein = (r > 50) & (r <= 53) & (np.abs(angle - 90) < 30) if band else np.zeros_like(r, bool)
    truth[vein] = 0.35
    box = np.ones((1, 5), np.float32) / 5
    frac = cv2.GaussianBlur(cv2.filter2D(truth, -1, box), (0, 0), 0.6)
    frac += np.random.default_rng(seed).normal(0, 0.02, frac.shape).astype(np.float32)
    lump = ((frac > 0.5) * 255).astype(np.uint8)
    ring = cv2.subtract(cv2.dilate(lump, np.ones((7, 7), np.uint8)), lump)
    sides = (np.abs(angle) < 35) | (np.abs(angle - 90) < 30)
    bands = cv2.bitwise_and(ring, ((sides & (frac > 0.1)) * 255).astype(np.uint8))
    return frac, lump, vein, bands, np.abs(angle) < 35


def test_the_blurred_edge_along_u_is_no_band_and_a_vein_along_the_outline_is():
    for seed in range(3):
        frac, lump, _, bands, right = _blurred_lump(band=False, seed=seed)
        assert np.count_nonzero(bands) > 100      # what the half-resolution test alone adds
        assert half_bands_past_blur(bands, lump, np.full_like(lump, 255), frac, 0.02,
                                    0.1) is None
        frac, lump, vein, bands, right = _blurred_lump(band=True, seed=seed)
        kept = half_bands_past_blur(bands, lump, np.full_like(lump, 255), frac, 0.02, 0.1)
        assert kept is not None
        kept = kept > 0
        assert np.count_nonzero(kept & vein) >= 0.9 * np.count_nonzero(vein & (bands > 0))
        assert not (kept & right).any()


def test_veined_lumps_lose_the_bands_of_their_blurred_edge(dark_belt):  # noqa: F811
    # dark belt, frames 125 lump 1 and 124 lump 2 (veined single lumps): bands of their
    # blurred edge on the u-facing sides taken for veins (0.50 / 0.32 px in the crop)
    look, model = dark_belt
    for seed, index, before_px, now_px in ((125, 1, 0.4, 0.2), (124, 2, 0.28, 0.15)):
        frame = render_belt_frame(seed, 12, appearance=look, touching_fraction=0.1)
        assert frame.lumps[index].textured and frame.lumps[index].touching is None
        before, _ = _lump_error(frame, model, index, DetectorSettings(bands_past_blur=False))
        now, _ = _lump_error(frame, model, index, DetectorSettings())
        assert before > before_px and now < now_px
