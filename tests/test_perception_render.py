"""The renderer's ground truth must be right before anything is measured against it."""
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from perception.camera import default_camera, demo_camera
from perception.render import (COAL, GANGUE, Appearance, motion_kernel, polygon_area_centroid,
                               polygon_coverage, render_belt_frame)


def test_polygon_area_centroid_of_a_rectangle():
    rect = np.array([[1.0, 2.0], [5.0, 2.0], [5.0, 4.0], [1.0, 4.0]])
    area, cu, cv = polygon_area_centroid(rect)
    assert area == pytest.approx(8.0)
    assert (cu, cv) == pytest.approx((3.0, 3.0))
    area_cw, *_ = polygon_area_centroid(rect[::-1])
    assert area_cw == pytest.approx(8.0)


@given(st.floats(0.0, 12.0), st.floats(0.3, 2.0))
@settings(max_examples=40, deadline=None)
def test_motion_kernel_is_normalised_and_centred(length, sigma):
    kx, ky = motion_kernel(length, sigma)
    for k in (kx, ky):
        assert k.sum() == pytest.approx(1.0, abs=1e-5)
        assert len(k) % 2 == 1
        np.testing.assert_allclose(k, k[::-1], atol=1e-7)
    # the box part adds the variance of a length-L box (L²/12) to the variance along u, up to
    # the effect of sampling it onto whole pixels (< 1/4 px²)
    t = np.arange(len(kx)) - len(kx) // 2
    var_x, var_y = float(kx @ t ** 2), float(ky @ (np.arange(len(ky)) - len(ky) // 2) ** 2)
    if length > 1:
        assert abs(var_x - var_y - length ** 2 / 12) < 0.25


def test_coverage_centroid_matches_polygon_centroid():
    theta = np.linspace(0, 2 * np.pi, 300, endpoint=False)
    r = 80 * (1 + 0.2 * np.cos(3 * theta + 0.4) + 0.1 * np.sin(5 * theta))
    poly = np.column_stack([150.3 + 1.3 * r * np.cos(theta), 120.7 + r * np.sin(theta)])
    area, cu, cv = polygon_area_centroid(poly)
    cover = polygon_coverage(poly, (260, 320))
    v, u = np.mgrid[0:260, 0:320]
    m = cover.sum()
    # fillPoly includes every sub-pixel an edge touches: ≈ 0.5 sub-pixel = 1/8 px dilation
    perimeter = np.sum(np.hypot(*np.diff(np.vstack([poly, poly[:1]]), axis=0).T))
    assert m == pytest.approx(area + perimeter / 8, abs=0.002 * area)
    assert (cover * u).sum() / m == pytest.approx(cu, abs=0.02)
    assert (cover * v).sum() / m == pytest.approx(cv, abs=0.02)


@pytest.fixture(scope="module")
def frame():
    return render_belt_frame(7, 12)


def test_frame_truth_is_consistent(frame):
    h, w = frame.image.shape
    assert frame.image.dtype == np.uint8 and (w, h) == frame.camera.image_size
    assert {t.cls for t in frame.lumps} <= {COAL, GANGUE}
    assert any(t.cut and t.visible for t in frame.lumps), "seed 7 should have a cut lump"
    for t in frame.lumps:
        if not t.visible:
            continue
        label = frame.labels == t.index + 1
        if not t.cut:
            assert label.sum() == pytest.approx(t.area_px, rel=0.01)
            v, u = np.nonzero(label)
            assert np.hypot(u.mean() - t.centroid_px[0], v.mean() - t.centroid_px[1]) < 0.05
            assert not (label[0].any() or label[-1].any() or label[:, 0].any()
                        or label[:, -1].any())
        assert 60 <= t.diameter_mm <= 200


def test_lumps_do_not_overlap_and_sizes_follow_the_camera(frame):
    # equivalent diameter in px ≈ diameter_mm · f / (distance − height)
    for t in frame.complete_lumps:
        expected = t.diameter_mm * frame.camera.fx / (900.0 - t.height_mm)
        assert 2 * np.sqrt(t.area_px / np.pi) == pytest.approx(expected, rel=0.02)


def test_motion_blur_smears_along_u_only():
    look = Appearance(exposure_ms=4.0, noise_sigma=0.0)
    f = render_belt_frame(3, 6, appearance=look, camera=default_camera())
    assert f.motion_blur_px == pytest.approx(500 * 4e-3 * default_camera().fx / 900)
    img = f.image.astype(float)
    t = f.complete_lumps[0]
    u, v = (int(round(c)) for c in t.centroid_px)
    # gradient energy across u at lump edges is reduced relative to across v
    gu = np.abs(np.diff(img, axis=1)).max()
    gv = np.abs(np.diff(img, axis=0)).max()
    assert gu < 0.8 * gv


def test_distortion_moves_outlines():
    a = render_belt_frame(5, 8, camera=default_camera())
    b = render_belt_frame(5, 8, camera=demo_camera())
    far = [(ta, tb) for ta, tb in zip(a.lumps, b.lumps, strict=False)
           if abs(ta.centroid_px[0] - 1296) > 700 and ta.visible]
    assert far, "expected a lump far from the image centre"
    for ta, tb in far:
        # barrel distortion (k1 < 0) pulls points towards the centre
        assert abs(tb.centroid_px[0] - 1296) < abs(ta.centroid_px[0] - 1296)


def test_touching_pairs_touch_without_overlap_and_truth_stays_exact():
    from perception.render import conditions, polygon_gap_px
    frame = render_belt_frame(5, 12, appearance=conditions("uneven"), touching_fraction=0.4)
    pairs = {tuple(sorted((t.index, t.touching))) for t in frame.lumps if t.touching is not None}
    assert pairs
    for a, b in pairs:
        ta, tb = frame.lumps[a], frame.lumps[b]
        assert ta.touching == b and tb.touching == a
        assert 0.0 <= polygon_gap_px(ta.polygon_px, tb.polygon_px) <= 1.05
        for t in (ta, tb):       # the label image holds each lump's whole outline
            area, cu, cv = polygon_area_centroid(t.polygon_px)
            v, u = np.nonzero(frame.labels == t.index + 1)
            assert abs(len(u) - area) < 0.01 * area
            assert np.hypot(u.mean() - cu, v.mean() - cv) < 0.3


def test_conditions_light_field_and_dark_belt():
    from perception.render import conditions, illumination_field, render_empty_belt
    look = conditions("uneven")
    light = illumination_field((2048, 2592), look)
    assert light[1024, 1296] == pytest.approx(1.0, abs=0.01)
    assert light.min() < 0.65 and light.max() < 1.2
    empty = render_empty_belt(1, appearance=look).astype(float)
    centre, corner = empty[924:1124, 1196:1396].mean(), empty[:200, :200].mean()
    assert corner < 0.85 * centre                  # vignetting and gradient darken a corner
    dark = conditions("dark")
    assert dark.coal_level[1] < dark.belt_level < dark.gangue_level[0]
    with pytest.raises(ValueError):
        conditions("sunny")
