"""Belt glints beside a light lump left out of its cut (:mod:`perception.lumps.glints`): a drawn
light lump on a dark belt with a glint beside it, and rendered dark-belt gangue lumps against
their truth."""
import cv2
import numpy as np

from perception.lumps import DetectorSettings
from perception.lumps.glints import belt_glints, glint_level, left_out
from perception.render import render_belt_frame
from tests.test_lumps_veined_notches import _lump_error
from tests.test_perception_lumps import dark_belt  # noqa: F401  (the fixture: learned model)


def _drawn(lump_grey: float, belt_grey: float = 80.0):
    """A disc of radius 40 px (``lump_grey``) on a belt (``belt_grey``), a glint (an ellipse
    12 × 2 px at 240) 4 px off its outline, a bright spot of the lump's own (200) inside it;
    blurred (σ 1 px). Returns (image uint8, the cells' belt and lump greys (scale 4), the
    interior mask as the detector has it (the disc eroded by 8 px), the glint's pixels)."""
    h = w = 120
    img = np.full((h, w), belt_grey, np.float32)
    cv2.circle(img, (60, 60), 40, lump_grey, -1)
    glint = np.zeros((h, w), np.uint8)
    cv2.ellipse(glint, (60, 10), (12, 2), 0, 0, 360, 255, -1)     # 4 px above the outline
    img[glint > 0] = 240.0
    cv2.circle(img, (60, 60), 2, 200.0, -1)
    img = np.clip(cv2.GaussianBlur(img, (0, 0), 1.0), 0, 255).astype(np.uint8)
    belt = np.full((h // 4, w // 4), belt_grey, np.float32)
    lump = np.full_like(belt, lump_grey)
    core = np.zeros((h, w), np.uint8)
    cv2.circle(core, (60, 60), 32, 255, -1)
    return img, belt, lump, core, glint


def test_a_glint_beside_a_light_lump_is_found_and_its_own_bright_spot_is_not():
    img, belt, lump, core, glint = _drawn(140.0)
    found = belt_glints(img, belt, lump, core, 4, 3)
    assert found is not None
    assert np.count_nonzero(found[glint > 0]) == np.count_nonzero(glint)   # all of it
    assert not found[core > 0].any()                                      # not its own spot
    disc = np.zeros_like(core)
    cv2.circle(disc, (60, 60), 40, 255, -1)
    assert not found[disc > 0].any()                  # nothing of the lump (4 px away)
    assert np.array_equal(left_out(disc, found), disc)
    assert belt_glints(img, belt, lump, core, 4, -1) is None              # off


def test_no_glints_where_the_lump_is_darker_than_the_belt_or_nothing_is_that_bright():
    img, belt, lump, core, _ = _drawn(40.0)            # coal on the dark belt
    assert belt_glints(img, belt, lump, core, 4, 3) is None
    assert np.all(glint_level(belt, lump) > 255)
    img, belt, lump, core, _ = _drawn(140.0)
    img = np.minimum(img, 190).astype(np.uint8)       # the lump's grain, no glint
    assert belt_glints(img, belt, lump, core, 4, 3) is None
    # above the lump by its contrast and by half its way to white
    level = glint_level(np.float32([[80.0, 80.0]]), np.float32([[140.0, 110.0]]))
    assert np.allclose(level, [[200.0, 182.5]])


def test_gangue_lumps_with_a_belt_glint_beside_them(dark_belt):  # noqa: F811
    # dark belt, frame 902 lumps 3 and 9 (veined gangue), 924 lump 9 (plain gangue): a belt
    # glint a few px off the outline taken in, and the belt between bridged (by the closing,
    # the vein notches, the pocket fill, the outline bands): 1.68 / 0.90 / 0.49 px in the crop
    # → 0.26 / 0.04 / 0.02
    look, model = dark_belt
    frames = {seed: render_belt_frame(seed, 12, appearance=look, touching_fraction=0.1)
              for seed in (902, 924)}
    for seed, index, before_px, now_px in ((902, 3, 1.2, 0.4), (902, 9, 0.6, 0.15),
                                          (924, 9, 0.35, 0.1)):
        frame = frames[seed]
        assert frame.lumps[index].cls == "gangue" and frame.lumps[index].touching is None
        before, _ = _lump_error(frame, model, index, DetectorSettings(glint_rim_px=-1))
        now, _ = _lump_error(frame, model, index, DetectorSettings())
        assert before > before_px and now < now_px
