"""Colour option of the renderer, colour features of lumps, colour models and their refusals."""
import json

import numpy as np
import pytest

from perception.camera import DEMO_DIST, Camera, default_camera
from perception.classify import (COLOUR_FEATURES, GREY_FEATURES, UNKNOWN, FeatureMismatch,
                                 GaussianClassifier, held_out_d2, leave_one_out_d2, lump_features)
from perception.colour import COLOUR_FEATURE_NAMES, colour_features, is_colour, to_grey
from perception.evaluate_colour import jpeg
from perception.render import (COAL, ColourLook, colour_scene, conditions, render_belt_frame,
                               render_empty_belt)


def small_camera() -> Camera:
    """The demo camera's scale (0.27 mm/px) on a quarter of its sensor: fast test frames."""
    cam = default_camera(DEMO_DIST)
    K = cam.K.copy()
    K[0, 2], K[1, 2] = 648.0, 512.0
    return Camera(K, cam.dist, (1296, 1024))


def render_small(seed, n_lumps, **kw):
    """A belt frame of :func:`small_camera` (lumps placed within its field of view)."""
    return render_belt_frame(seed, n_lumps, camera=small_camera(), belt_half_width_mm=135.0,
                             **kw)


def region_of(frame, t):
    """(mask, origin) of true lump ``t`` from the label image."""
    v, u = np.nonzero(frame.labels == t.index + 1)
    x0, y0 = int(u.min()), int(v.min())
    mask = np.zeros((int(v.max()) - y0 + 1, int(u.max()) - x0 + 1), np.uint8)
    mask[v - y0, u - x0] = 255
    return mask, (x0, y0)


def test_grey_rendering_is_unchanged_by_the_colour_option():
    for name in ("default", "uneven", "dark"):
        kw = dict(appearance=conditions(name), touching_fraction=0.2, camera=small_camera())
        grey = render_belt_frame(7, 10, **kw)
        both = render_belt_frame(7, 10, colour=ColourLook(), **kw)
        assert grey.colour is None
        np.testing.assert_array_equal(grey.image, both.image)
        np.testing.assert_array_equal(grey.labels, both.labels)
        assert [t.centroid_px for t in grey.lumps] == [t.centroid_px for t in both.lumps]
        assert both.colour.shape == grey.image.shape + (3,) and both.colour.dtype == np.uint8


def test_colour_frames_keep_the_grey_and_vary_in_white_balance():
    look, clook = colour_scene("colour")
    frames = [render_small(s, 10, appearance=look, colour=clook)
              for s in range(3)]
    for f in frames:
        luma = to_grey(f.colour).astype(float)
        belt = f.labels == 0
        # white balance moves R and B by ≤ 12 %: their luma weights 0.30 + 0.11 → ≤ 5 % of the grey
        assert abs(np.median(luma[belt] / np.maximum(f.image[belt], 1)) - 1) < 0.06
    belt_rb = [np.median(f.colour[f.labels == 0][:, 2] / f.colour[f.labels == 0][:, 0].clip(1))
               for f in frames]
    assert np.ptp(belt_rb) > 0.03                     # the belt's R/B differs from frame to frame
    assert is_colour(frames[0].colour) and not is_colour(np.dstack([frames[0].image] * 3))


def test_colour_features_ignore_white_balance_and_separate_the_classes():
    look, clook = colour_scene("overlap")
    by_class = {"coal": [], "gangue": []}
    for seed in (3, 4):
        frame = render_small(seed, 12, appearance=look, colour=clook)
        shifted = np.clip(frame.colour * np.array([0.8, 1.0, 1.2]), 0, 255).astype(np.uint8)
        for t in frame.complete_lumps:
            mask, origin = region_of(frame, t)
            f = colour_features(frame.colour, mask, origin, frame.labels > 0)
            g = colour_features(shifted, mask, origin, frame.labels > 0)   # B −20 %, R +20 %
            np.testing.assert_allclose(f[:2], g[:2], atol=1.0)      # a*, b* move < 1 unit
            by_class[t.cls].append(f)
    assert by_class["coal"] and by_class["gangue"]
    coal_b = max(f[1] for f in by_class["coal"])
    gangue_b = min(f[1] for f in by_class["gangue"])
    assert gangue_b > coal_b                      # brown gangue is yellower than coal
    belt = render_empty_belt(4, appearance=look, colour=clook, camera=small_camera())
    assert belt.shape == (1024, 1296, 3)
    mask = np.full((200, 260), 255, np.uint8)
    f = colour_features(belt, mask, (500, 400))
    assert np.all(np.abs(f[:2]) < 1.0)            # belt, normalised by itself: neutral


def test_leave_one_out_and_held_out_distances_are_exact():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(60, 4))
    clf = GaussianClassifier.fit(np.vstack([X, X + 5]), ["a"] * 60 + ["b"] * 60, ridge=0.0,
                                 feature_names=("w", "x", "y", "z"))
    loo = leave_one_out_d2(clf.mahalanobis2(X)[:, 0], 60)
    for i in (0, 13, 59):
        rest = np.delete(X, i, axis=0)
        d = X[i] - rest.mean(axis=0)
        assert loo[i] == pytest.approx(d @ np.linalg.solve(np.cov(rest, rowvar=False), d))
    groups = np.repeat(np.arange(12), 5)        # 48 lumps per training fold ≥ 3 × (4 + 1)
    held = held_out_d2(X, np.array(["a"] * 60), ("a",), groups, np.zeros((4, 4)))
    assert held[0].shape == (60,) and np.all(held[0] > 0)
    assert np.median(held[0]) > np.median(clf.mahalanobis2(X)[:, 0])   # out-of-sample: further


def test_colour_model_records_its_features_and_refuses_grey_images(tmp_path):
    rng = np.random.default_rng(1)
    X = np.vstack([rng.normal(0, 1, (80, 10)), rng.normal(3, 1, (80, 10))])
    clf = GaussianClassifier.fit(X, ["coal"] * 80 + ["gangue"] * 80)
    assert clf.feature_names == COLOUR_FEATURES and clf.uses_colour
    clf.save(tmp_path / "m.json")
    saved = json.loads((tmp_path / "m.json").read_text())
    assert saved["feature_names"][-4:] == list(COLOUR_FEATURE_NAMES)
    assert GaussianClassifier.load(tmp_path / "m.json").uses_colour
    saved["feature_names"][-1] = "hue"
    (tmp_path / "bad.json").write_text(json.dumps(saved))
    with pytest.raises(ValueError, match="retrain"):
        GaussianClassifier.load(tmp_path / "bad.json")
    frame = render_small(2, 8)
    from perception.lumps import detect_lumps
    lumps = detect_lumps(frame.image)
    assert lumps
    with pytest.raises(FeatureMismatch, match="grey"):
        lump_features(frame.image, lumps, colour=True)
    assert lump_features(frame.image, lumps, colour=False).shape == (len(lumps), len(GREY_FEATURES))


@pytest.mark.slow
def test_colour_features_tell_same_grey_coal_and_gangue_apart():
    """The overlap scene: coal and gangue of the same grey. Trained on 40 frames, scored on 8
    others: grey features near chance, colour features ≥ 90 %; belt regions → unknown."""
    from perception.evaluate_colour import belt_regions, scene_features
    kw = dict(n_lumps=10, touching=0.0)
    import perception.evaluate_colour as ev
    real_render = ev.render_scene

    def small(scene, seed, n_lumps, touching=0.0):
        look, clook = colour_scene(scene)
        frame = render_small(seed, n_lumps, appearance=look, colour=clook,
                             touching_fraction=touching)
        return frame, frame.colour

    ev.render_scene = small
    try:
        train = scene_features(["overlap"], range(100, 140), **kw)[None]
        test = scene_features(["overlap"], range(200, 208), **kw)[None]
        belt = belt_regions(["overlap"], range(3), per_frame=4)[None]
    finally:
        ev.render_scene = real_render
    assert len(test.labels) >= 20
    acc = {}
    for colour in (False, True):
        model = GaussianClassifier.fit(train.features(colour), train.labels,
                                       groups=train.frame)
        labels = np.array(model.classify(test.features(colour))[0])
        acc[colour] = float(np.mean(labels == np.array(test.labels)))
        belt_labels = np.array(model.classify(belt.features(colour))[0])
        assert np.mean(belt_labels == UNKNOWN) >= 0.95
    assert acc[True] >= 0.9 and acc[True] >= acc[False] + 0.1, acc


def test_jpeg_round_trip_keeps_shape():
    frame = render_small(1, 4, colour=ColourLook())
    for img in (frame.image, frame.colour):
        out = jpeg(img, 75)
        assert out.shape == img.shape and out.dtype == np.uint8
        assert 0 < np.mean(np.abs(out.astype(int) - img)) < 5
    assert COAL == "coal"


@pytest.mark.slow
def test_colour_benchmark_goals():
    """The figures of docs/bench-perception.md (colour subsection) on 15 frames per scene."""
    from studies.bench.perception import bench_colour
    r = bench_colour(15, folds=5)
    assert r["grey/grey-features"]["accuracy"] >= 0.90
    assert r["colour/colour-features"]["accuracy"] >= r["colour/grey-features"]["accuracy"]
    assert (r["overlap/colour-features"]["accuracy"]
            >= r["overlap/grey-features"]["accuracy"] + 0.1)
    for key in ("grey/grey-features", "colour/colour-features"):
        assert (r[f"{key}/jpeg75-after"]["accuracy"]
                >= r[f"{key}/jpeg75-before"]["accuracy"])
    for key, row in r.items():
        if isinstance(row, dict):
            assert row["belt_unknown"] >= 0.95, key
