"""Holes of the lumps of a touching pair: belt-grey veins inside a lump, left on no lump by the
split, are the lump's own; the gap between the two lumps is nobody's."""
import numpy as np
import pytest

from perception.lumps.refine import fill_part_holes


def _pair_with_a_hole():
    parts = np.zeros((100, 150), np.uint8)
    parts[20:80, 20:75] = 1                       # lump 1 ...
    parts[40:55, 35:50] = 0                       # ... with a vein inside it on no lump
    parts[20:80, 75:130] = 2                      # lump 2, touching it along u = 75
    parts[20:30, 70:80] = 0                       # the belt wedge either side of the contact
    parts[70:80, 70:80] = 0
    parts[45:50, 74:76] = 0                       # a gap along the contact, enclosed by both
    return parts


def test_a_hole_inside_a_lump_of_a_pair_becomes_its_own():
    parts = _pair_with_a_hole()
    before = parts.copy()
    fill_part_holes(parts)
    assert (parts[40:55, 35:50] == 1).all()
    assert (parts[before == 2] == 2).all() and (parts == 2).sum() == (before == 2).sum()
    assert (parts[20:30, 70:80] == before[20:30, 70:80]).all()    # the wedges stay belt
    assert (parts[70:80, 70:80] == before[70:80, 70:80]).all()
    assert (parts[45:50, 74:76] == 0).all()       # inside neither lump's own outline
    assert (parts[:20] == 0).all() and (parts[80:] == 0).all()


def test_a_lump_without_holes_is_left_alone():
    parts = _pair_with_a_hole()
    parts[40:55, 35:50] = 1
    before = parts.copy()
    fill_part_holes(parts)
    np.testing.assert_array_equal(parts, before)


@pytest.mark.slow
def test_veined_lumps_of_pairs_keep_their_inner_veins(monkeypatch):
    """Rendered uneven belt, two veined lumps of touching pairs whose veins inside the outline
    were left as holes: 0.59 and 0.46 px off without the filling, ≤ 0.25 px with it."""
    import perception.lumps.refine as refine
    from perception.background import BeltBackground
    from perception.evaluate import match_lumps
    from perception.lumps import detect_lumps
    from perception.render import conditions, render_belt_frame, render_empty_belt
    look = conditions("uneven")
    model = BeltBackground.learn(render_empty_belt(900 + i, appearance=look) for i in range(6))
    frames = [(render_belt_frame(seed, 12, appearance=look, touching_fraction=0.1), lump)
              for seed, lump in ((108, 10), (102, 6))]

    def errors():
        out = []
        for frame, lump in frames:
            matches, _ = match_lumps(frame, detect_lumps(frame.image, background=model,
                                                         learn=False))
            out += [m.centroid_error_px for m in matches
                    if m.truth is not None and m.truth.index == lump]
        return out

    with_holes_filled = errors()
    monkeypatch.setattr(refine, "fill_part_holes", lambda parts: None)
    without = errors()
    assert len(with_holes_filled) == len(without) == 2
    assert min(without) > 0.4
    assert max(with_holes_filled) <= 0.25
