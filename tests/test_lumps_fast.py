"""The detector's fast paths give what the plain computations give.

Each fast step is checked against a slow, straightforward reference written here (whole-ROI
binary moments, boolean-indexed background update, one defect at a time, cv2's nearest
resize), on rendered belt frames with touching pairs and a learned background.
"""
import copy

import cv2
import numpy as np
import pytest

from perception.background import BeltBackground, reduce
from perception.lumps import Lump, detect_lumps
from perception.lumps import detector as lump_detector
from perception.lumps import pairs as lump_pairs
from perception.lumps import veins as lump_veins
from perception.lumps.coarse import _peaks
from perception.lumps.masks import _up, _upsample, _upsample_window, close_within
from perception.lumps.measure import region_features
from perception.lumps.medians import _mad_of_whole_numbers, _median_of_whole_numbers
from perception.render import conditions, render_belt_frame, render_empty_belt


def _reference_parts(group, coarse, s, image_shape, belt_median):
    """measure_parts' figures from the whole ROI's pixel lists (numpy, no boxes)."""
    H, W = image_shape
    out = []
    labels = (group.refined > 0).astype(np.uint8) if group.parts is None else group.parts
    for label in range(1, group.n_parts + 1):
        rows, cols = np.nonzero(labels == label)
        if rows.size < s.min_area_px:
            continue
        u, v = cols.mean() + group.origin[0], rows.mean() + group.origin[1]
        left, top = cols.min() + group.origin[0], rows.min() + group.origin[1]
        bbox = (left, top, cols.max() - cols.min() + 1, rows.max() - rows.min() + 1)
        edge = s.border_margin_px
        border = (min(left, top) <= edge or left + bbox[2] >= W - edge
                  or top + bbox[3] >= H - edge)
        part = (labels == label).astype(np.uint8) * 255
        contours, _ = cv2.findContours(part, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        outline = max(contours, key=len).reshape(-1, 2) + group.origin
        inside = cv2.bitwise_and(group.core, part)
        belt = float(coarse.belt[min(coarse.belt.shape[0] - 1, int(v // s.scale)),
                                 min(coarse.belt.shape[1] - 1, int(u // s.scale))])
        feats = region_features(group.roi, inside if cv2.countNonZero(inside) >= 16
                                else part, belt, belt_median / max(belt, 1.0))
        out.append((u, v, float(rows.size), bbox, border, feats, outline))
    return out


def _reference_notches(refined, parts, near_px):
    """neck_notches with each defect's distance to the divide taken one at a time."""
    contours, _ = cv2.findContours(refined, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    outline = max(contours, key=len)
    hull = cv2.convexHull(outline, returnPoints=False)
    defects = cv2.convexityDefects(outline, hull)
    if defects is None or len(defects) < 2:
        return None
    divide = (parts == 1) & (cv2.dilate((parts == 2).astype(np.uint8), np.ones((3, 3))) > 0)
    dv, du = np.nonzero(divide)
    if not len(du):
        return None
    notches, wide = [], []
    for _s, _e, far, depth in defects.reshape(-1, 4):
        x, y = outline.reshape(-1, 2)[far]
        d2 = np.min((du - x) ** 2 + (dv - y) ** 2)
        if d2 <= near_px ** 2:
            notches.append((depth, int(x), int(y)))
        elif d2 <= (4 * near_px) ** 2:
            wide.append((depth, int(x), int(y)))
    if len(notches) < 2:
        notches += wide
    if len(notches) < 2:
        return None
    notches.sort(reverse=True)
    return (notches[0][1], notches[0][2]), (notches[1][1], notches[1][2])


def _reference_path(roi, a, b, belt_grey=None, half_px=12.0, step=0.5, level_px=6.0, bend=0.3,
                    bow=1 / 6, half_max_px=20.0):
    """contact_path's dynamic programme written plainly: each sample's best predecessor
    found by indexing every candidate shift (as the detector did before)."""
    (xa, ya), (xb, yb) = a, b
    d = np.array([xb - xa, yb - ya], float)
    length = float(np.hypot(*d))
    if length < 2:
        return np.zeros(max(1, int(length) + 1)), None
    d /= length
    if bow * length > half_px:                  # a long contact's strip: bow × its chord
        half_px = step * round(min(bow * length, half_max_px) / step)
    nrm = np.array([-d[1], d[0]])
    t = np.arange(0.0, length + 1e-9, 1.0)
    n = np.arange(-half_px, half_px + 1e-9, step)
    map_x = (xa + t[:, None] * d[0] + n[None, :] * nrm[0]).astype(np.float32)
    map_y = (ya + t[:, None] * d[1] + n[None, :] * nrm[1]).astype(np.float32)
    strip = cv2.remap(roi, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    grey = cv2.medianBlur(strip, 5).astype(np.float32)
    level_lo = float(np.median(grey[:, n <= -level_px]))
    level_hi = float(np.median(grey[:, n >= level_px]))
    score = np.minimum(np.abs(grey - level_lo), np.abs(grey - level_hi))
    if belt_grey is not None:
        ends = sorted((level_lo, level_hi, belt_grey))
        score[(grey < ends[0]) | (grey > ends[2])] = 0.0
    cost = -score / max(float(np.percentile(score, 95)), 1.0) + 0.05 * (n[None, :] / half_px) ** 2
    k = max(1, int(round(1.0 / step)))
    m = n.size
    start = np.abs(n) <= 2.0
    acc = np.where(start, cost[0], np.inf)
    back = np.zeros(cost.shape, np.int32)
    for i in range(1, t.size):
        new = np.empty(m)
        for j in range(m):
            best, arg = np.inf, j
            for s in range(-k, k + 1):          # first of equal candidates, as argmin
                if 0 <= j + s < m and acc[j + s] + bend * abs(s) < best:
                    best, arg = acc[j + s] + bend * abs(s), j + s
            new[j], back[i, j] = best + cost[i, j], arg
        acc = new
    acc[~start] = np.inf
    j = int(np.argmin(acc))
    path = np.empty(t.size)
    for i in range(t.size - 1, -1, -1):
        path[i] = n[j]
        j = back[i, j]
    return path, (level_lo, level_hi)


@pytest.fixture(scope="module")
def traced():
    """Detections on touching-pair frames, with every measure_parts and neck_notches call's
    inputs and outputs recorded (the learned model updated by each frame)."""
    look = conditions("uneven")
    model = BeltBackground.learn(render_empty_belt(950 + i, appearance=look) for i in range(3))
    calls = {"parts": [], "notches": [], "paths": [], "frames": []}
    real_parts, real_notches = lump_detector.measure_parts, lump_pairs.neck_notches
    real_path = lump_pairs.contact_path

    def parts(group, coarse, s, shape, belt_median):
        got = real_parts(group, coarse, s, shape, belt_median)
        # (copies: the detector then weighs the lumps' edges, in place)
        calls["parts"].append(([copy.copy(lump) for lump in got],
                               _reference_parts(group, coarse, s, shape, belt_median)))
        return got

    def notches(refined, parts_, near_px, within=None, outlines=None):  # boxed, pre-traced
        got = real_notches(refined, parts_, near_px, within, outlines)
        calls["notches"].append((got, _reference_notches(refined, parts_, near_px)))
        return got

    def path(roi, a, b, belt_grey=None):
        got = real_path(roi, a, b, belt_grey)
        calls["paths"].append((got, _reference_path(roi, a, b, belt_grey)))
        return got

    lump_detector.measure_parts, lump_pairs.neck_notches = parts, notches
    lump_pairs.contact_path = path
    try:
        for seed in (310, 311):
            frame = render_belt_frame(seed, 12, appearance=look, touching_fraction=0.4)
            model_before = copy.deepcopy(model)
            calls["frames"].append((frame.image, model_before,
                                    detect_lumps(frame.image, background=model)))
    finally:
        lump_detector.measure_parts, lump_pairs.neck_notches = real_parts, real_notches
        lump_pairs.contact_path = real_path
    return calls


def test_lumps_measured_in_their_box_equal_the_whole_roi(traced):
    n = borders = 0
    for got, ref in traced["parts"]:
        assert len(got) == len(ref)
        for lump, (u, v, area, bbox, border, feats, outline) in zip(got, ref, strict=True):
            assert abs(lump.u - u) < 1e-8 and abs(lump.v - v) < 1e-8
            np.testing.assert_array_equal(lump.contour, outline)   # traced in its box
            assert lump.area_px == area and lump.bbox == bbox and lump.border == border
            np.testing.assert_allclose(lump.features, feats, rtol=1e-9, atol=1e-12)
            n += 1
            borders += lump.border
    assert n >= 15 and 0 < borders < n          # cut lumps at the image edge among them


def test_neck_notches_equal_the_one_defect_at_a_time_reference(traced):
    assert len(traced["notches"]) >= 2          # the frames do hold touching pairs
    for got, ref in traced["notches"]:
        assert got == ref


@pytest.mark.parametrize("scale", [4, 3])
def test_upsampling_equals_nearest_resize(scale):
    rng = np.random.default_rng(scale)
    for h, w in [(1, 1), (7, 13), (40, 33)]:
        cells = rng.integers(0, 256, (h, w), dtype=np.uint8)
        for shape in [(h * scale, w * scale), (h * scale - 2, w * scale - 3)]:
            ref = cv2.resize(cells, (w * scale, h * scale), interpolation=cv2.INTER_NEAREST)
            np.testing.assert_array_equal(_up(cells, scale, shape),
                                          ref[:shape[0], :shape[1]])


def test_distance_peaks_equal_a_per_plateau_scan():
    region = np.zeros((60, 90), np.uint8)
    for x, y, r in [(20, 30, 14), (48, 28, 11), (70, 35, 12), (80, 10, 5)]:
        cv2.circle(region, (x, y), r, 255, -1)
    dist = cv2.distanceTransform(region, cv2.DIST_L2, 3)
    is_max = (dist >= cv2.dilate(dist, np.ones((5, 5), np.uint8))) & (dist >= 3.0)
    n, lab = cv2.connectedComponents(is_max.astype(np.uint8), connectivity=8)
    ref = []
    for k in range(1, n):
        rows, cols = np.nonzero(lab == k)
        ref.append((float(dist[rows[0], cols[0]]), int(rows[0]), int(cols[0])))
    assert len(ref) >= 3
    assert _peaks(dist, 3.0) == sorted(ref, reverse=True)


def _reference_update(model, small, foreground, guard_cells=2):
    """BeltBackground.update written with boolean indexing."""
    k = 2 * guard_cells + 1
    belt = cv2.dilate(foreground, np.ones((k, k), np.uint8)) == 0
    model.weight[belt] = np.minimum(model.weight[belt] + 1.0, 1.0 / model.rate)
    a = np.zeros_like(model.mean)
    a[belt] = 1.0 / model.weight[belt]
    d = cv2.subtract(small, model.mean)
    d2 = cv2.multiply(d, d)
    model.mean += cv2.multiply(a, d)
    first = belt & (model.weight <= 1.0)
    model.var += cv2.multiply(a, cv2.subtract(d2, model.var))
    model.var[first] = np.maximum(model.var[first], d2[first])


def test_background_update_equals_the_boolean_indexing_reference():
    look = conditions("dark")
    smalls = [reduce(render_belt_frame(s, 8, appearance=look).image, 4) for s in (320, 321)]
    fast = BeltBackground.estimate(smalls[0], 4, 0.12)
    fast.weight[:] = 0.0                          # first sight: the spread branch runs too
    slow = BeltBackground(4, fast.mean.copy(), fast.var.copy(), fast.weight.copy())
    for small in smalls * 2:
        fg = fast.foreground(small, 0.12, 4.0)
        fast.update(small, fg)
        _reference_update(slow, small, fg)
        for a, b in [(fast.mean, slow.mean), (fast.var, slow.var), (fast.weight, slow.weight)]:
            np.testing.assert_array_equal(a, b)


def test_window_of_the_belt_upsampling_equals_a_crop_of_the_whole():
    rng = np.random.default_rng(7)
    for _ in range(100):
        h, w = rng.integers(3, 40, 2)
        cells = (rng.random((h, w)) * 200).astype(np.float32)
        shape = (h * 4 - int(rng.integers(0, 4)), w * 4 - int(rng.integers(0, 4)))
        y0, x0 = int(rng.integers(0, shape[0])), int(rng.integers(0, shape[1]))
        y1, x1 = int(rng.integers(y0 + 1, shape[0] + 1)), int(rng.integers(x0 + 1, shape[1] + 1))
        np.testing.assert_array_equal(_upsample_window(cells, 4, shape, (y0, y1, x0, x1)),
                                      _upsample(cells, 4, shape)[y0:y1, x0:x1])


def test_contact_path_equals_the_plain_dynamic_programme(traced):
    assert len(traced["paths"]) >= 2
    for (path, levels), (ref_path, ref_levels) in traced["paths"]:
        np.testing.assert_array_equal(path, ref_path)
        assert levels == ref_levels


def test_contact_path_equals_the_plain_programme_on_noise():
    rng = np.random.default_rng(11)
    roi = cv2.GaussianBlur(rng.integers(0, 256, (90, 120), dtype=np.uint8), (0, 0), 2.0)
    for a, b, belt in [((10, 20), (100, 70), 128.0), ((60, 5), (58, 85), None),
                       ((30, 40), (31, 41), None)]:
        path, levels = lump_pairs.contact_path(roi, a, b, belt)
        ref_path, ref_levels = _reference_path(roi, a, b, belt)
        np.testing.assert_array_equal(path, ref_path)
        assert levels == ref_levels


def test_pair_veins_in_each_lumps_box_equal_the_whole_roi(traced, monkeypatch):
    """Detections with every touching pair's per-lump veins searched over the whole ROI (no
    box) equal those of the detector."""
    monkeypatch.setattr(lump_veins, "_vein_box", lambda *args: None)
    assert len(traced["notches"]) >= 2          # the frames do hold touching pairs
    for image, model, got in traced["frames"]:
        ref = detect_lumps(image, background=copy.deepcopy(model))
        assert len(ref) == len(got)
        for a, b in zip(got, ref, strict=True):
            assert (a.u, a.v, a.area_px, a.bbox, a.border) == (b.u, b.v, b.area_px, b.bbox,
                                                               b.border)
            np.testing.assert_array_equal(a.contour, b.contour)
            np.testing.assert_array_equal(a.features, b.features)


def test_pair_lumps_without_veins_skipped_before_their_band_masks(traced, monkeypatch):
    """A touching pair's lump whose interior holds no veins skips its outline bands' masks
    (its :func:`.veins.veined_interior`, :func:`.bands.part_interior`, is None:
    with_outline_veins would add nothing): the detections equal those that build every
    lump's masks first; the frames hold both kinds."""
    from perception.lumps import bands as lump_bands
    real = lump_bands.part_interior
    seen = []

    def every_lump(mine, origin, halves, scale):    # never skips: the masks built for all (an
        found = real(mine, origin, halves, scale)   # interior without veins: no bands to add)
        seen.append(found is not None)
        return found if found is not None else np.zeros((mine.shape[0] // 2,
                                                         mine.shape[1] // 2), np.uint8)

    monkeypatch.setattr(lump_bands, "part_interior", every_lump)
    for image, model, got in traced["frames"]:
        ref = detect_lumps(image, background=copy.deepcopy(model))
        assert len(ref) == len(got)
        for a, b in zip(got, ref, strict=True):
            assert (a.u, a.v, a.area_px, a.bbox) == (b.u, b.v, b.area_px, b.bbox)
            np.testing.assert_array_equal(a.contour, b.contour)
            np.testing.assert_array_equal(a.features, b.features)
    assert any(seen) and not all(seen)


def test_vein_box_holds_the_lump_with_the_closing_margin():
    mask = np.zeros((200, 160), np.uint8)
    mask[60:101, 50:91] = 255
    (y0, y1, x0, x1), cells = lump_veins._vein_box(mask, 4, 16.0)
    reach = (2 * 4 + 2) * 4                   # twice the 4-cell radius and two cells, px
    assert (y0, x0) == (60 - reach, 48 - reach) and (y1, x1) == (104 + reach, 92 + reach)
    assert cells == np.s_[y0 // 4:y1 // 4, x0 // 4:x1 // 4]
    assert lump_veins._vein_box(mask[:, :-1], 4, 16.0) is None      # not whole cells
    assert lump_veins._vein_box(np.zeros((40, 40), np.uint8), 4, 16.0) is None


def test_freed_memory_is_kept_on_glibc():
    import platform

    from perception.heap import retain_freed_memory
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        pytest.skip("glibc only")
    assert retain_freed_memory() is True and retain_freed_memory() is True


def test_median_of_whole_numbers_equals_numpy():
    rng = np.random.default_rng(3)
    for size in [1, 2, 3, 10, 11, 500, 1301]:
        for dtype in (np.float32, np.float64):
            values = rng.integers(0, 256, size).astype(dtype).reshape(-1, 1)
            assert _median_of_whole_numbers(values) == float(np.median(values))


def test_belt_noise_mad_equals_numpy_medians():
    rng = np.random.default_rng(5)
    for size in [1, 2, 3, 4, 101, 1000, 27001]:
        for spread in (0.4, 3.0, 60.0):
            d = np.clip(np.rint(rng.normal(rng.normal(0, 4), spread, size)), -255, 255)
            d = d.astype(np.int16)
            x = d.astype(np.float32)
            ref = np.median(np.abs(x - np.median(x)))
            got = _mad_of_whole_numbers(d)
            assert got == ref and got.dtype == ref.dtype


def _reference_close_within(mask, kernel):
    """close_within as first written: the closing at a cut edge over the whole array."""
    closed = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, kernel, borderType=cv2.BORDER_CONSTANT,
                              borderValue=0)
    out = cv2.bitwise_or(closed, mask)
    if mask[0].any() or mask[-1].any() or mask[:, 0].any() or mask[:, -1].any():
        rim = mask.copy()
        rim[1:-1, 1:-1] = 0
        near = cv2.dilate(rim, kernel, iterations=2)
        out = cv2.bitwise_or(out, cv2.bitwise_and(cv2.morphologyEx(mask, cv2.MORPH_CLOSE, kernel),
                                                  near))
    return out


def test_closing_at_a_cut_edge_in_strips_equals_the_whole_array():
    rng = np.random.default_rng(9)
    kernels = [np.ones((3, 3), np.uint8), np.ones((5, 5), np.uint8),
               cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (7, 7)),
               cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 9))]
    at_edge = 0
    for _ in range(300):
        h, w = (int(v) for v in rng.integers(1, 90, 2))
        noise = cv2.GaussianBlur(rng.random((h, w)).astype(np.float32), (0, 0),
                                 float(rng.choice([0.7, 1.5, 3.0])))
        mask = (noise > rng.uniform(0.4, 0.6)).astype(np.uint8) * 255
        at_edge += bool(mask[0].any() or mask[-1].any() or mask[:, 0].any()
                        or mask[:, -1].any())
        for kernel in kernels:
            np.testing.assert_array_equal(close_within(mask, kernel),
                                          _reference_close_within(mask, kernel))
    assert at_edge > 200          # most masks reach an edge: the strips are exercised


def test_the_ab_comparison_names_every_difference():
    from studies.bench.lumps_ab import differences
    one = Lump(10.0, 20.0, 9000.0, 53.5, False, (1, 2, 3, 4), np.arange(6.0),
               np.zeros((5, 2), np.int32))
    assert differences([one], [copy.deepcopy(one)]) == ([], 0.0)
    moved = copy.deepcopy(one)
    moved.u += 1e-6
    moved.features[2] += 1e-15
    moved.contour[0, 0] = 1
    found, worst = differences([one], [moved])
    assert worst == pytest.approx(1e-6) and len(found) == 3
    assert differences([one], [])[0] == ["1 lumps against 0"]


def test_reduce_by_4_equals_opencvs_area_average():
    rng = np.random.default_rng(13)
    frames = [render_belt_frame(330, 8, appearance=conditions("dark")).image]
    frames += [rng.integers(0, 256, (int(h), int(w)), dtype=np.uint8)
               for h, w in rng.integers(1, 160, (200, 2))]
    frames += [np.full((64, 96), 255, np.uint8), np.zeros((8, 4), np.uint8)]
    for image in frames:             # H, W divisible by 4 take the fast path, others not
        h, w = image.shape
        cells = image[:h - h % 4, :w - w % 4] if min(h, w) >= 4 else image   # whole cells
        ref = cv2.resize(cells, (max(1, w // 4), max(1, h // 4)),
                         interpolation=cv2.INTER_AREA).astype(np.float32)
        got = reduce(image, 4)
        assert got.dtype == np.float32
        np.testing.assert_array_equal(got, ref)


def _reference_belt_ratio(flat, contrast, least=0.1):
    """light_gain's belt ratio from np.histogram, np.convolve and np.median."""
    counts, edges = np.histogram(flat, bins=800, range=(0.0, 4.0))
    peak = int(np.argmax(np.convolve(counts, np.ones(3), mode="same")))
    g = 0.5 * (edges[peak] + edges[peak + 1])
    for _ in range(2):
        near = flat[np.abs(flat - g) < contrast * g]
        if near.size < least * flat.size:
            return None
        g = float(np.median(near))
    return g


def _reference_band_medians(part, g, contrast):
    """Each band's median within 2 × then 1 × contrast of its level: the values outside set
    to NaN, the band sorted again each time."""
    rows = np.arange(part.shape[0])
    levels = np.full((part.shape[0], 1), g)
    for width in (2 * contrast, contrast):
        p = part.copy()
        p[~(np.abs(p - levels) < width * levels)] = np.nan
        p.sort(axis=1)
        n = np.count_nonzero(np.isfinite(p), axis=1)
        mid = 0.5 * (p[rows, np.maximum(n - 1, 0) // 2] + p[rows, n // 2])
        levels = np.where(n > 0, mid, g)[:, None]
    return levels[:, 0], n


def test_light_gain_sorted_once_equals_histogram_and_medians():
    """_belt_ratio and _band_levels (one sort each, counts by bisection, medians by index)
    give np.histogram's peak and np.median's figures exactly, on ratios with lumps, bands,
    model cells of 0 (inf, NaN) and values on the bins' edges (rounded greys)."""
    from perception.background import LIGHT_BANDS, _band_levels, _belt_ratio
    rng = np.random.default_rng(7)
    for trial in range(300):
        h, w = rng.integers(4, 130), rng.integers(4, 200)
        mean = rng.uniform(50, 200, (h, w)).astype(np.float32)
        rows = 1 + rng.uniform(-0.1, 0.1) * np.sin(np.arange(h) / rng.uniform(2, 30))[:, None]
        small = (mean * rng.uniform(0.6, 1.4) * rows
                 * (1 + rng.normal(0, rng.uniform(0.001, 0.05), (h, w)))).astype(np.float32)
        small[rng.random((h, w)) < rng.uniform(0, 0.9)] = rng.uniform(0, 255)   # lumps
        if trial % 2:
            small, mean = np.round(small / 4) * 4, np.round(mean)
            mean[rng.random((h, w)) < 0.05] = 0
        contrast = float(rng.choice([0.05, 0.08, 0.2]))
        for step in (1, 4, 8):
            with np.errstate(divide="ignore", invalid="ignore"):
                ratio = small[::step, ::step] / mean[::step, ::step]
            flat = ratio[np.isfinite(ratio)]
            g = _reference_belt_ratio(flat, contrast) if flat.size else None
            got = _band_levels(small, mean, contrast, step)
            assert (got is None) == (g is None)
            if g is None:
                continue
            assert _belt_ratio(flat, contrast) == g
            bands = min(LIGHT_BANDS, max(1, ratio.shape[0] // 2))
            per = ratio.shape[0] // bands
            levels, n = _reference_band_medians(ratio[:bands * per].reshape(bands, -1), g,
                                                contrast)
            assert got[0].dtype == levels.dtype
            np.testing.assert_array_equal(got[0], levels)
            np.testing.assert_array_equal(got[1], n >= 8)
