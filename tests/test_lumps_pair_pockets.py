"""The vein pockets of a touching pair's veined lumps filled up to the smooth fit of each lump's
outline, not the belt wedges beside the contact
(:func:`perception.lumps.smooth_outline.fill_pair_pockets`): two drawn touching discs, and a
rendered dark-belt pair against its truth."""
import cv2
import numpy as np

from perception.lumps import DetectorSettings
from perception.lumps.bands import group_halves
from perception.lumps.smooth_outline import WEDGE_PX, fill_pair_pockets
from perception.render import render_belt_frame
from tests.test_perception_lumps import _centroid_error, dark_belt  # noqa: F401  (fixture)


def _pair(veins: bool = True):
    """Two discs of radius 150 px touching at (300, 160) (labels 1, 2), a vein pocket (half an
    ellipse 36 px wide, 10 px deep) cut into lump 1's outline at its top; ``veins``: belt-grey
    patches in both interiors (the pixels past the cut, ``edge``, less them). Returns
    (parts, core, edge, grown, the pocket's pixels)."""
    h, w = 320, 600
    parts = np.zeros((h, w), np.uint8)
    cv2.circle(parts, (150, 160), 150, 1, -1)
    cv2.circle(parts, (450, 160), 150, 2, -1)
    v, u = np.mgrid[0:h, 0:w]
    pocket = (parts == 1) & (((u - 150) / 18.0) ** 2 + ((v - 10) / 10.0) ** 2 <= 1)
    parts[pocket] = 0
    inside = cv2.erode((parts > 0).astype(np.uint8) * 255, np.ones((17, 17), np.uint8))
    edge = (parts > 0).astype(np.uint8) * 255
    if veins:
        for x in (100, 200, 400, 500):
            edge[150:158, x:x + 8] = 0
    return parts, inside, edge, np.full((h, w), 255, np.uint8), pocket


def test_a_pair_lumps_pocket_is_filled_and_the_wedges_beside_the_contact_are_not():
    parts, core, edge, grown, pocket = _pair()
    before = parts.copy()
    fill_pair_pockets(parts, 2, group_halves(core, edge), grown, DetectorSettings())
    assert np.count_nonzero(parts[pocket] == 1) >= 0.8 * np.count_nonzero(pocket)
    gained = (parts > 0) & (before == 0)
    assert gained.sum() == np.count_nonzero(gained & pocket)     # nothing but the pocket
    near = cv2.dilate((before == 2).astype(np.uint8), np.ones((2 * WEDGE_PX + 1,) * 2, np.uint8))
    assert not (gained & (near > 0)).any()                      # no wedge beside the contact
    assert np.array_equal(parts == 2, before == 2)


def test_plain_lumps_of_a_pair_keep_their_pockets():
    parts, core, edge, grown, pocket = _pair(veins=False)
    before = parts.copy()
    fill_pair_pockets(parts, 2, group_halves(core, edge), grown, DetectorSettings())
    assert np.array_equal(parts, before)


def test_a_veined_lump_of_a_dark_belt_pair(dark_belt):  # noqa: F811
    # dark belt, frame 706: lump 8 (veined coal) touches lump 9; its vein pockets at the
    # outline were left out (0.38 px with the test's learned model) → 0.15 px; lump 9 0.23 → 0.25
    look, model = dark_belt
    frame = render_belt_frame(706, 12, appearance=look, touching_fraction=0.1)
    assert frame.lumps[8].textured and frame.lumps[8].touching == 9
    before = _centroid_error(frame, model, 8, DetectorSettings(pair_pockets=False))
    now = _centroid_error(frame, model, 8, DetectorSettings())
    assert before > 0.3 and now < 0.2
    assert _centroid_error(frame, model, 9, DetectorSettings()) < 0.3
