"""studies.bench.lumps_stages: the stage timers see the detector's calls, change none of its
results, and leave its functions in place."""
import cv2
import numpy as np

import perception.lumps.bands as bands
import perception.lumps.refine as refine
from perception.background import BeltBackground
from perception.lumps import detect_lumps
from studies.bench.lumps_stages import STAGES, stage_times, stage_timers


def _touching_pair():
    image = np.full((512, 640), 160, np.uint8)
    cv2.circle(image, (230, 256), 90, 60, -1)
    cv2.circle(image, (408, 256), 90, 70, -1)           # touching the first one
    cv2.circle(image, (200, 240), 20, 120, -1)          # a light vein inside it
    image = cv2.GaussianBlur(image, (0, 0), 1.2)
    noise = np.random.default_rng(3).normal(0, 2, image.shape)
    return np.clip(image + noise, 0, 255).astype(np.uint8)


def test_stage_timers_change_nothing_and_are_removed():
    image = _touching_pair()
    originals = (refine.refine_group, refine.split_into_lumps, bands.with_outline_veins,
                 BeltBackground.update)
    plain = detect_lumps(image)
    totals, counts = {n: 0.0 for _, _, n in STAGES}, {n: 0 for _, _, n in STAGES}
    with stage_timers(totals, counts):
        timed = detect_lumps(image)
    assert (refine.refine_group, refine.split_into_lumps, bands.with_outline_veins,
            BeltBackground.update) == originals
    assert len(plain) == len(timed) == 2
    for a, b in zip(plain, timed, strict=True):
        assert (a.u, a.v, a.area_px) == (b.u, b.v, b.area_px)
    assert counts["refine_group"] == 1 and counts["split_into_lumps"] == 1
    assert counts["cut_at_neck"] == 1 and counts["measure_parts"] == 1
    assert counts["BeltBackground.update"] == 0        # no background, nothing learnt


def test_stage_times_are_per_frame_and_within_the_frame():
    image = _touching_pair()
    model = BeltBackground.learn([np.full((512, 640), 160, np.uint8)] * 2)
    result = stage_times([(image, model), (image, model)], runs=2)
    frame, calls = result["frame"]
    assert calls == 1 and frame > 0
    top = [name for depth, _, name in STAGES if depth == 0]
    assert sum(result[n][0] for n in top) <= frame
    assert result["refine_group"][1] == 1 and result["BeltBackground.update"][1] == 1
    assert all(0 <= result[n][0] <= frame for _, _, n in STAGES)
    assert model.frames == 2                    # each run detected from a copy of the model
