"""A long contact between two touching lumps bows off the chord between their neck notches
(:func:`perception.lumps.pairs.contact_path`'s strip widened with the chord): rendered
dark-belt lumps against their truth."""
import functools

import perception.lumps.pairs as lump_pairs
from perception.lumps import DetectorSettings
from perception.render import render_belt_frame
from tests.test_perception_lumps import _centroid_error
from tests.test_perception_lumps import dark_belt  # noqa: F401  (the fixture: learned model)


def test_a_bowed_contact_is_cut_along_it_not_along_a_vein(dark_belt, monkeypatch):  # noqa: F811
    # dark belt, frame 102: lump 11 (plain coal) touches lump 7 (veined, lighter) along a
    # 117 px chord; the contact lies more than 12 px off the chord, so a 12 px strip held a
    # belt-grey vein of lump 7 instead, and lump 11 took the strip of lump 7 inside it
    # (here 0.99 → 0.55 px; the benchmark's background, updated by every frame: 1.11 → 0.55)
    look, model = dark_belt
    frame = render_belt_frame(102, 12, appearance=look, touching_fraction=0.1)
    assert frame.lumps[11].touching == 7 and frame.lumps[7].textured
    now = _centroid_error(frame, model, 11, DetectorSettings())
    other = _centroid_error(frame, model, 7, DetectorSettings())
    monkeypatch.setattr(lump_pairs, "contact_path",
                        functools.partial(lump_pairs.contact_path, bow=0.0))
    before = _centroid_error(frame, model, 11, DetectorSettings())
    other_before = _centroid_error(frame, model, 7, DetectorSettings())
    assert before > 0.9 and now < 0.65
    assert other < other_before - 0.05        # lump 7 (0.31 → 0.24 px) loses that strip no more
