"""The lump detector's sped-up helpers against their simple reference forms (the code they
replaced), on random and synthetic inputs: the same figures, bit for bit."""
import numpy as np
import pytest

from perception.lumps.at_pixels import FractionGiven
from perception.lumps.bands import (EDGE_SIGMAS_PX, _gauss_1d, _spread_kernels, bands_past_blur,
                                    edge_spread, kept_band_pixels)
from perception.lumps.coarse import _peaks, local_belt, split_region
from perception.lumps.masks import (_cells_box, _resize_u8, _resize_u8_pair, _upsample_window,
                                    components, components_with_stats, fill_holes, mostly_set)
from perception.lumps.measure import first_moments, region_features
from perception.lumps.medians import _percentile_linear, median_5x5, median_of_columns
from perception.lumps.pairs import _divide, contact_box, cut_at_neck, pieces_by_cut, wedges
from perception.lumps.refine import beyond, part_levels
from perception.lumps.veins import _fraction_half, lump_windows

cv2 = pytest.importorskip("cv2")


def _masks(rng, h, w, share):
    return ((rng.random((h, w)) < share) * 255).astype(np.uint8)


def _blob(rng, h, w):
    """A filled random blob (uint8 0/255) with ragged edges and a few holes."""
    m = np.zeros((h, w), np.uint8)
    cy, cx = h // 2 + rng.integers(-3, 4), w // 2 + rng.integers(-3, 4)
    cv2.ellipse(m, (int(cx), int(cy)), (int(w * 0.35), int(h * 0.3)), float(rng.random() * 180),
                0, 360, 255, -1)
    m[_masks(rng, h, w, 0.03) > 0] = 0
    return cv2.morphologyEx(m, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))


def ref_lump_level_flat(frac, mine, depth_px=(2, 4)):
    a, b = depth_px
    inner = cv2.subtract(cv2.erode(mine, np.ones((2 * a + 1,) * 2, np.uint8)),
                         cv2.erode(mine, np.ones((2 * b + 1,) * 2, np.uint8)))
    level = float(np.median(frac[inner > 0])) if inner.any() else 1.0
    return np.where(mine > 0, level, 0.0).astype(np.float32)


def ref_edge_spread(frac, level, ring, along_u):
    xy = cv2.findNonZero(ring).reshape(-1, 2)
    kernels = _spread_kernels()
    r = kernels.shape[0] // 2
    pad = cv2.copyMakeBorder(level, r, r, r, r, cv2.BORDER_CONSTANT, value=0)
    t = np.arange(-r, r + 1)
    y, x = xy[:, 1:] + r, xy[:, :1] + r
    rows = pad[y, x + t] if along_u else pad[y + t, x]
    pred = np.median(rows @ kernels, axis=0)
    seen = float(np.median(frac[xy[:, 1], xy[:, 0]]))
    return EDGE_SIGMAS_PX[int(np.argmin(np.abs(pred - seen)))]


def ref_local_belt(small, belt, material, sigma_cells=4.0):
    free = (cv2.dilate(material, np.ones((3, 3), np.uint8)) == 0).astype(np.float32)
    if free.sum() < 8:
        return belt
    k = (2 * int(round(sigma_cells)) + 1,) * 2
    num = cv2.blur((small - belt) * free, k)
    den = cv2.blur(free, k)
    return belt + np.where(den > 1e-3, num / np.maximum(den, 1e-6), 0.0).astype(np.float32)


def ref_beyond(roi, level, darker):
    lt = cv2.bitwise_and(cv2.compare(roi, level, cv2.CMP_LT), darker)
    return cv2.bitwise_or(lt, cv2.bitwise_and(cv2.compare(roi, level, cv2.CMP_GT),
                                              cv2.bitwise_not(darker)))


def test_median_5x5_is_opencvs_on_any_shape():
    rng = np.random.default_rng(3)
    for _ in range(300):
        h, w = (int(v) for v in rng.integers(1, 150, 2))
        img = rng.integers(0, 256, (h, w)).astype(np.uint8)
        np.testing.assert_array_equal(median_5x5(img), cv2.medianBlur(img, 5))


def test_edge_spread_is_the_reference_near_the_array_edge_too():
    rng = np.random.default_rng(4)
    for _ in range(40):
        h, w = (int(v) for v in rng.integers(30, 120, 2))
        mine = _blob(rng, h, w)
        mine[:, : int(rng.integers(0, 4))] = 255 if rng.random() < 0.5 else 0
        flat = float(rng.random() + 0.5)
        level = np.where(mine > 0, flat, 0).astype(np.float32)
        frac = rng.random((h, w)).astype(np.float32)
        du, dv = (cv2.dilate(mine, np.ones(k, np.uint8)) for k in ((1, 3), (3, 1)))
        for ring, along_u in ((cv2.subtract(du, dv), True), (cv2.subtract(dv, du), False)):
            if cv2.countNonZero(ring):
                xy = cv2.findNonZero(ring).reshape(-1, 2)
                assert (edge_spread(FractionGiven(frac), cv2.min(mine, 1), flat, xy, along_u)
                        == ref_edge_spread(frac, level, ring, along_u))


def test_local_belt_and_beyond_are_the_reference():
    rng = np.random.default_rng(5)
    for _ in range(200):
        h, w = (int(v) for v in rng.integers(3, 60, 2))
        small = (rng.random((h + 2, w + 2)) * 200).astype(np.float32)[1:-1, 1:-1]
        belt = (rng.random((h, w)) * 200).astype(np.float32)
        material = _masks(rng, h, w, rng.random())
        np.testing.assert_array_equal(local_belt(small, belt, material),
                                      ref_local_belt(small, belt, material))
        roi = rng.integers(0, 256, (4 * h, 4 * w)).astype(np.uint8)
        level = rng.integers(0, 256, (4 * h, 4 * w)).astype(np.uint8)
        darker = _masks(rng, 4 * h, 4 * w, 0.5)
        np.testing.assert_array_equal(beyond(roi, level, darker),
                                      ref_beyond(roi, level, darker))


def ref_fraction_half(grey, belt, lump, scale):
    h, w = grey.shape
    b = _upsample_window(belt, scale // 2, (h, w), (0, h, 0, w))
    contrast = cv2.subtract(_upsample_window(lump, scale // 2, (h, w), (0, h, 0, w)), b)
    square = cv2.max(cv2.multiply(contrast, contrast), 1.0)
    frac = cv2.divide(cv2.multiply(cv2.subtract(grey.astype(np.float32), b), contrast), square)
    typical = cv2.absdiff(lump, belt)
    lump_cells = cv2.compare(typical, 1.0, cv2.CMP_GE)
    return frac, max(cv2.mean(typical, mask=lump_cells)[0], 1.0)


def test_fraction_half_of_a_part_is_that_part_of_the_whole():
    rng = np.random.default_rng(15)
    for _ in range(100):
        hc, wc = (int(v) for v in rng.integers(2, 40, 2))
        belt = (rng.random((hc, wc)) * 200).astype(np.float32)
        lump = (rng.random((hc, wc)) * 200).astype(np.float32)
        grey = rng.integers(0, 256, (4 * hc, 4 * wc)).astype(np.uint8)
        whole, contrast = ref_fraction_half(grey, belt, lump, 8)
        y0, x0 = int(rng.integers(0, 4 * hc - 1)), int(rng.integers(0, 4 * wc - 1))
        y1, x1 = int(rng.integers(y0 + 1, 4 * hc + 1)), int(rng.integers(x0 + 1, 4 * wc + 1))
        part, c = _fraction_half(grey[y0:y1, x0:x1], belt, lump, 8, (y0, x0))
        assert c == contrast
        np.testing.assert_array_equal(part, whole[y0:y1, x0:x1])


def _reference_bands_past_blur(added, mine, core, free, roi, belt, lump, scale, noise,
                               z=3.0, away_px=2.0, half=0.5):
    """bands_past_blur in its simple form: every figure over the whole window."""
    frac, contrast = ref_fraction_half(roi, belt, lump, 2 * scale)
    mine01 = ref_lump_level_flat(frac, mine)
    clean = cv2.bitwise_and(free, cv2.bitwise_not(cv2.dilate(added, np.ones((5, 5), np.uint8))))
    du = cv2.dilate(mine, np.ones((1, 3), np.uint8))
    dv = cv2.dilate(mine, np.ones((3, 1), np.uint8))
    ring_u = cv2.bitwise_and(cv2.subtract(du, dv), clean)
    ring_v = cv2.bitwise_and(cv2.subtract(dv, du), clean)
    if cv2.countNonZero(ring_u) < 20 or cv2.countNonZero(ring_v) < 20:
        return added
    gu = _gauss_1d(ref_edge_spread(frac, mine01, ring_u, True))
    gv = _gauss_1d(ref_edge_spread(frac, mine01, ring_v, False))
    r = max(gu.size, gv.size) // 2 + 2
    H, W = added.shape
    x, y, w, h = cv2.boundingRect(added)
    y0, x0, y1, x1 = max(0, y - r), max(0, x - r), min(H, y + h + r), min(W, x + w + r)
    blurred = cv2.sepFilter2D(mine01[y0:y1, x0:x1], -1, gu, gv, borderType=cv2.BORDER_CONSTANT)
    dist = cv2.distanceTransform(cv2.compare(mine01[y0:y1, x0:x1], 0, cv2.CMP_EQ),
                                 cv2.DIST_L2, 5)
    inner = np.s_[y - y0:y - y0 + h, x - x0:x - x0 + w]
    box, pred, dist = np.s_[y:y + h, x:x + w], blurred[inner], dist[inner]
    n, lab = cv2.connectedComponents(added[box], connectivity=8)
    at = added[box] > 0
    label = lab[at]
    away = dist[at] >= away_px
    count = np.bincount(label[away], minlength=n).astype(float)
    excess = np.bincount(label[away], (frac[box] - pred)[at][away], minlength=n) / np.maximum(
        count, 1.0)
    stderr = noise / contrast / np.sqrt(np.maximum(count / 4.0, 1.0))
    own = (core > 0) & (frac > 0.02) & (frac < 0.5)
    v = float(np.quantile(frac[own], 0.15)) if own.sum() >= 80 else 0.0
    keep = (excess > z * stderr) & (excess > half * v) & (count >= 2)
    keep[0] = False
    out = np.zeros_like(added)
    out[box][at] = np.where(keep[label], 255, 0).astype(np.uint8)
    return out


def _band_scene(seed):
    """bands_past_blur's arguments for a blurred lump with a band along part of its outline
    and candidate pixels there and along a part without one."""
    rng = np.random.default_rng(seed)
    H, W = 4 * int(rng.integers(30, 60)), 4 * int(rng.integers(30, 60))
    truth = np.zeros((H, W), np.float32)
    centre, axes = (W // 2 + int(rng.integers(-30, 30)), H // 2), (W // 3, H // 3)
    cv2.ellipse(truth, centre, axes, 0, 0, 360, 1.0, -1)
    cv2.ellipse(truth, centre, (axes[0] + 2, axes[1] + 2), 0, 200, 320, 0.35, 3)   # a band
    img = cv2.GaussianBlur(140.0 - 80.0 * truth, (0, 0), sigmaX=1.3, sigmaY=0.8)
    img = np.clip(img + rng.normal(0, 2.0, img.shape), 0, 255).astype(np.uint8)
    mine = np.zeros((H, W), np.uint8)
    cv2.ellipse(mine, centre, axes, 0, 0, 360, 255, -1)
    ring = cv2.subtract(cv2.dilate(mine, np.ones((9, 9), np.uint8)), mine)
    sector = np.zeros((H, W), np.uint8)
    cv2.ellipse(sector, centre, (axes[0] + 6, axes[1] + 6), 0, 190, 330, 255, -1)
    cv2.ellipse(sector, centre, (axes[0] + 6, axes[1] + 6), 0, 30, 80, 255, -1)  # no band
    added = cv2.bitwise_and(cv2.bitwise_and(ring, sector), _masks(rng, H, W, 0.8))
    core = cv2.erode(mine, np.ones((17, 17), np.uint8))
    free = np.full((H, W), 255, np.uint8)
    free[:, : int(rng.integers(0, W // 4))] = 0
    belt = (140.0 + rng.normal(0, 2, (H // 4, W // 4))).astype(np.float32)
    lump = (60.0 + rng.normal(0, 5, (H // 4, W // 4))).astype(np.float32)
    return added, mine, core, free, img, belt, lump, 4, 2.0


def test_bands_past_blur_in_its_box_is_the_whole_windows():
    reached = 0
    for seed in range(10):
        args = _band_scene(seed)
        want = _reference_bands_past_blur(*args)
        np.testing.assert_array_equal(bands_past_blur(*args), want)
        reached += want is not args[0] and 0 < np.count_nonzero(want) < np.count_nonzero(args[0])
    assert reached >= 5         # most scenes reach the band figures and keep only some bands


def test_mostly_set_is_one_area_reduction():
    rng = np.random.default_rng(7)
    for i in range(300):
        hc, wc = (int(v) for v in rng.integers(1, 40, 2))
        extra = (0, 0) if i % 4 else (int(rng.integers(1, 4)), int(rng.integers(0, 4)))
        mask = _masks(rng, 4 * hc + extra[0], 4 * wc + extra[1], rng.random())
        want = cv2.compare(cv2.resize(mask, (wc, hc), interpolation=cv2.INTER_AREA), 127,
                           cv2.CMP_GT)
        np.testing.assert_array_equal(mostly_set(mask, (hc, wc)), want)


def test_two_levels_resized_together_are_each_resized_alone():
    rng = np.random.default_rng(8)
    for _ in range(100):
        h, w = (int(v) for v in rng.integers(1, 50, 2))
        a, b = ((rng.random((h, w)) * 300 - 20).astype(np.float32) for _ in range(2))
        shape = (4 * h - int(rng.integers(0, 4)), 4 * w - int(rng.integers(0, 4)))
        one, two = _resize_u8_pair(a, 4, shape, b)
        np.testing.assert_array_equal(one, _resize_u8(a, 4, shape))
        np.testing.assert_array_equal(two, _resize_u8(b, 4, shape))
    assert _resize_u8_pair(a, 4, shape, None)[1] is None


def ref_part_levels(small, strong, region, labels, n, belt, sigma_cells=3.0, erode_cells=2):
    kk = 2 * erode_cells + 1
    interior = cv2.erode(strong, np.ones((kk, kk), np.uint8)) > 0
    box = (2 * int(round(sigma_cells)) + 1,) * 2
    out = belt.copy()
    for p in range(1, n + 1):
        own = labels == p
        cells = interior & own
        if not cells.any():
            cells = (strong > 0) & own if ((strong > 0) & own).any() else own & (region > 0)
        if not cells.any():
            continue
        w = cells.astype(np.float32)
        num = cv2.blur(small * w, box)
        den = cv2.blur(w, box)
        mean = float(small[cells].mean())
        out[own] = np.where(den > 0.05, num / np.maximum(den, 1e-6), mean)[own]
    return out.astype(np.float32)


def test_part_levels_is_the_reference():
    rng = np.random.default_rng(9)
    for _ in range(300):
        h, w = (int(v) for v in rng.integers(3, 50, 2))
        region = _blob(rng, h, w) if rng.random() < 0.8 else np.full((h, w), 255, np.uint8)
        strong = cv2.bitwise_and(region, _masks(rng, h, w, rng.random()))
        n = int(rng.integers(1, 4))
        labels = rng.integers(1, n + 1, (h, w)).astype(np.int32) if n > 1 else np.ones(
            (h, w), np.int32)
        small = (rng.random((h + 2, w + 2)) * 200).astype(np.float32)[1:-1, 1:-1]
        belt = (rng.random((h, w)) * 200).astype(np.float32)
        np.testing.assert_array_equal(part_levels(small, strong, region, labels, n, belt),
                                      ref_part_levels(small, strong, region, labels, n, belt))


def ref_pieces_by_cut(parts, line):
    cut = np.zeros(parts.shape, np.uint8)
    cv2.polylines(cut, [np.rint(line).astype(np.int32).reshape(-1, 1, 2)], False, 1, 1)
    body = ((parts > 0) & (cut == 0)).astype(np.uint8)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(body, connectivity=4)
    if n < 3:
        return parts
    order = np.argsort(-stats[1:, cv2.CC_STAT_AREA]) + 1
    if stats[order[1], cv2.CC_STAT_AREA] < 0.1 * stats[order[0], cv2.CC_STAT_AREA]:
        return parts
    out = parts.copy()
    for comp in order[:2]:
        sel = lab == comp
        out[sel] = 1 + int(np.argmax(np.bincount(parts[sel], minlength=3)[1:]))
    if len(set(out[lab == c].flat[0] for c in order[:2])) < 2:
        return parts
    return out


def test_pieces_by_cut_is_the_reference():
    rng = np.random.default_rng(10)
    for _ in range(200):
        h, w = (int(v) for v in rng.integers(20, 90, 2))
        parts = (_blob(rng, h, w) > 0).astype(np.uint8)
        split = int(rng.integers(w // 4, 3 * w // 4))
        parts[:, split:] *= 2
        noisy = rng.random((h, w)) < 0.1                 # labels mixed near the contact
        parts[noisy & (parts > 0)] = rng.integers(1, 3, int((noisy & (parts > 0)).sum()))
        x = split + rng.normal(0, 3, 2)
        line = np.stack([np.linspace(x[0], x[1], h), np.arange(h, dtype=float)], axis=1)
        np.testing.assert_array_equal(pieces_by_cut(parts, line),
                                      ref_pieces_by_cut(parts, line))


def test_first_moments_are_opencvs():
    rng = np.random.default_rng(11)
    shapes = [(int(h), int(w)) for h, w in rng.integers(1, 300, (200, 2))] + [(1100, 1300)]
    for i, (h, w) in enumerate(shapes):
        image = (_masks(rng, h, w, rng.random()) if i % 4 else
                 rng.integers(0, 256, (h, w)).astype(np.uint8))
        m = cv2.moments(image)
        assert first_moments(image) == (m["m00"], m["m10"], m["m01"])


def ref_peaks(dist, min_cells):
    is_max = (dist >= cv2.dilate(dist, np.ones((5, 5), np.uint8))) & (dist >= min_cells)
    n, lab = cv2.connectedComponents(is_max.astype(np.uint8), connectivity=8)
    flat = lab.ravel()
    on = np.flatnonzero(flat)
    _, first = np.unique(flat[on], return_index=True)
    rows, cols = np.divmod(on[first], lab.shape[1])
    return sorted([(float(dist[r, c]), int(r), int(c)) for r, c in zip(rows, cols, strict=True)],
                  reverse=True)


def test_peaks_and_splits_are_the_reference():
    rng = np.random.default_rng(12)
    for _ in range(200):
        h, w = (int(v) for v in rng.integers(8, 80, 2))
        region = np.zeros((h, w), np.uint8)
        for _k in range(int(rng.integers(1, 4))):      # overlapping discs: necks and ridges
            c = (int(rng.integers(0, w)), int(rng.integers(0, h)))
            cv2.circle(region, c, int(rng.integers(3, max(4, min(h, w) // 2))), 255, -1)
        dist = cv2.distanceTransform(region, cv2.DIST_L2, 3)
        assert _peaks(dist, 3.0) == ref_peaks(dist, 3.0)
        labels, n = split_region(region, 0.75)
        want, n_want = ref_split_region(region, 0.75)
        assert n == n_want
        np.testing.assert_array_equal(labels, want)


def ref_nearest_marker(dist, tops, saddle):
    level = saddle * min(t[0] for t in tops)
    _, comp = cv2.connectedComponents((dist > level).astype(np.uint8), connectivity=8)
    ids = [comp[t[1], t[2]] for t in tops]
    markers = np.zeros(dist.shape, np.int32)
    if len(set(ids)) == len(ids):
        for label, cid in enumerate(ids, start=1):
            markers[comp == cid] = label
    else:
        for label, t in enumerate(tops, start=1):
            _, own = cv2.connectedComponents((dist > saddle * t[0]).astype(np.uint8))
            markers[own == own[t[1], t[2]]] = label
    src = np.where(markers > 0, 0, 255).astype(np.uint8)
    _, nearest = cv2.distanceTransformWithLabels(src, cv2.DIST_L2, 5,
                                                 labelType=cv2.DIST_LABEL_PIXEL)
    lut = np.zeros(int(nearest.max()) + 1, np.int32)
    lut[nearest[markers > 0]] = markers[markers > 0]
    return lut[nearest]


def ref_split_region(region, saddle, min_cells=3.0):
    dist = cv2.distanceTransform(region, cv2.DIST_L2, 3)
    peaks = ref_peaks(dist, min_cells)
    single = (np.ones(region.shape, np.int32), 1)
    if len(peaks) < 2:
        return single
    tops = [peaks[0]]
    for q in peaks[1:]:
        _, comp = cv2.connectedComponents((dist > saddle * q[0]).astype(np.uint8),
                                          connectivity=8)
        if not any(comp[q[1], q[2]] == comp[t[1], t[2]] for t in tops):
            tops.append(q)
    if len(tops) < 2:
        return single
    return ref_nearest_marker(dist, tops, saddle), len(tops)


def test_median_of_columns_is_numpys():
    rng = np.random.default_rng(29)
    for _ in range(300):
        n, m = int(rng.integers(1, 400)), int(rng.integers(1, 12))
        x = rng.normal(0, 10 ** rng.uniform(-3, 2), (n, m)).astype(np.float32)
        if rng.random() < 0.3:
            x = np.round(x)                         # ties
        got = median_of_columns(x)
        assert got.dtype == np.float32
        np.testing.assert_array_equal(got, np.median(x, axis=0))


def test_percentile_linear_is_numpys():
    rng = np.random.default_rng(13)
    for i in range(500):
        n = int(rng.integers(1, 4000))
        x = (rng.random(n) * rng.choice([1e-3, 1.0, 300.0])).astype(np.float32)
        if i % 3 == 0:
            x = np.round(x).astype(np.float32)              # ties
        for q in (0, 15, 50, 95, 99.5, 100):
            assert _percentile_linear(x.reshape(1, -1), q) == float(np.percentile(x, q))


def test_components_are_opencvs():
    rng = np.random.default_rng(14)
    for _ in range(200):
        h, w = (int(v) for v in rng.integers(1, 120, 2))
        mask = _masks(rng, h, w, rng.random() * 0.6)
        n, lab = components(mask)
        n_ref, ref = cv2.connectedComponents(mask, connectivity=8)
        assert n == n_ref
        np.testing.assert_array_equal(lab.astype(np.int32), ref)
    big = np.full((300, 300), 255, np.uint8)            # 90,000 pixels: 32-bit labels
    assert components(big)[1].dtype == np.int32


def ref_region_features(roi, interior, belt, light):
    h = roi.shape[0]
    n = max(cv2.countNonZero(interior), 1)
    mean, std = cv2.meanStdDev(roi, mask=interior)
    mean, std = float(mean[0, 0]), float(std[0, 0])
    diff = cv2.absdiff(roi[1::2][: h // 2], roi[0::2][: h // 2])
    fine = float(cv2.mean(diff, mask=interior[0::2][: h // 2])[0])
    spread = 3.0 * max(std, 1.0)
    bright = cv2.countNonZero(cv2.bitwise_and(cv2.compare(roi, mean + spread, cv2.CMP_GT),
                                              interior)) / n
    dark = cv2.countNonZero(cv2.bitwise_and(cv2.compare(roi, mean - spread, cv2.CMP_LT),
                                            interior)) / n
    contrast = max(abs(belt - mean) / max(belt, 1.0), 1e-3)
    return np.array([mean * light, np.log(contrast), std * light, fine * light, bright, dark])


def test_region_features_are_the_reference():
    rng = np.random.default_rng(15)
    for i in range(400):
        h, w = (int(v) for v in rng.integers(2, 80, 2))
        roi = rng.integers(0, 256, (h, w)).astype(np.uint8)
        if i % 3 == 0:                      # few greys: limits on whole numbers, no spread
            roi = (roi // 85 * 85).astype(np.uint8) if i % 2 else np.full((h, w), 7, np.uint8)
        interior = _masks(rng, h, w, rng.random())
        if i % 4 == 0:                      # any non-zero value marks the interior
            interior = (interior > 0).astype(np.uint8) * np.uint8(1 + i % 200)
        if not cv2.countNonZero(interior):
            continue
        np.testing.assert_array_equal(region_features(roi, interior, 100.0, 1.2),
                                      ref_region_features(roi, interior, 100.0, 1.2))
    big = np.full((1024, 1024), 255, np.uint8)          # sums well past float32's precision
    np.testing.assert_array_equal(region_features(big, big, 90.0, 1.0),
                                  ref_region_features(big, big, 90.0, 1.0))


def ref_cells_box(mask, scale, radius_px):
    h, w = mask.shape
    if h % scale or w % scale:
        return None
    x, y, bw, bh = cv2.boundingRect(mask)
    if bw == 0 or bh == 0:
        return None
    reach = 2 * max(1, int(round(radius_px / scale))) + 2
    r0, r1 = max(0, y // scale - reach), min(h // scale, (y + bh - 1) // scale + reach + 1)
    c0, c1 = max(0, x // scale - reach), min(w // scale, (x + bw - 1) // scale + reach + 1)
    return (r0 * scale, r1 * scale, c0 * scale, c1 * scale), np.s_[r0:r1, c0:c1]


def test_cells_box_is_the_pixels_box_on_whole_cells():
    rng = np.random.default_rng(16)
    for i in range(600):
        scale = (2, 4, 4, 8)[i % 4]
        h, w = (scale * int(v) for v in rng.integers(1, 40, 2))
        mask = np.zeros((h, w), np.uint8)
        for _ in range(int(rng.integers(0, 4))):         # single pixels: the hardest case
            mask[int(rng.integers(0, h)), int(rng.integers(0, w))] = 255
        if i % 5 == 0:
            mask = _masks(rng, h, w, rng.random() * 0.05)
        radius = float(rng.random() * 20)
        assert _cells_box(mask, scale, radius) == ref_cells_box(mask, scale, radius)
    assert _cells_box(np.zeros((9, 8), np.uint8), 4, 5.0) is None      # not whole cells


def ref_wedges(belt_like, parts, refined):
    n, lab = cv2.connectedComponents(belt_like.astype(np.uint8), connectivity=8)
    if n <= 1:
        return np.zeros(belt_like.shape, bool)
    ok = np.ones(n, bool)
    ok[0] = False
    for region in ((parts == 1) & ~belt_like, (parts == 2) & ~belt_like, refined == 0):
        grown = cv2.dilate(region.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        ok &= np.bincount(lab[grown], minlength=n) > 0
    return ok[lab]


def ref_divide(parts):
    one = (parts == 1).astype(np.uint8)
    two = cv2.dilate((parts == 2).astype(np.uint8), np.ones((3, 3), np.uint8))
    v, u = np.nonzero(one & two)
    return (u.astype(np.int64), v.astype(np.int64)) if u.size else None


def test_outlines_before_the_holes_are_filled_are_the_filled_masks():
    """fill_holes' outlines (traced before the fill, every pixel) are those a trace of the
    filled mask gives, and the fill from them is the one from their corners, on ragged
    masks with many holes and islands in them."""
    rng = np.random.default_rng(31)
    for _ in range(1500):
        h, w = (int(v) for v in rng.integers(5, 100, 2))
        mask = _masks(rng, h, w, rng.uniform(0.3, 0.9))
        if rng.random() < 0.5:
            mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
        filled, outlines = fill_holes(mask, outlines=True)
        np.testing.assert_array_equal(filled, fill_holes(mask))
        again = cv2.findContours(filled, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)[0]
        assert len(again) == len(outlines)
        for a, b in zip(again, outlines, strict=True):
            np.testing.assert_array_equal(a, b)


def test_divide_in_the_contact_box_is_the_whole_rois():
    """Two lumps' cells (random labels on a grid) masked by a ragged outline, the ROI's last
    cells cut by the image edge at times: the divide searched in :func:`contact_box` is the
    whole ROI's."""
    rng = np.random.default_rng(23)
    found = 0
    for _ in range(200):
        hc, wc = (int(v) for v in rng.integers(4, 40, 2))
        cells = np.ones((hc, wc), np.uint8)
        cut = rng.integers(0, wc + 1)           # lump 2 to the right of a ragged line
        for r in range(hc):
            cells[r, max(0, min(wc, cut + int(rng.integers(-2, 3)))):] = 2
        if rng.random() < 0.2:
            cells[:] = 1                        # no lump 2
        shape = (4 * hc - int(rng.integers(0, 4)), 4 * wc - int(rng.integers(0, 4)))
        refined = _blob(rng, *shape)
        parts = cv2.min(cv2.resize(cells, (4 * wc, 4 * hc), interpolation=cv2.INTER_NEAREST)
                        [:shape[0], :shape[1]], refined)
        within = contact_box(cells, 4, shape)
        got, want = _divide(parts, within), ref_divide(parts)
        assert (got is None) == (want is None)
        if got is not None:
            found += 1
            np.testing.assert_array_equal(got[0], want[0])    # (raster order, as the ROI's)
            np.testing.assert_array_equal(got[1], want[1])
    assert found > 100


def test_lump_windows_hold_each_lump_after_the_neck_cut():
    """Two touching discs split on the grid at a ragged column, re-split at their neck:
    every pixel of each lump lies in its window from :func:`lump_windows` (its cells' box
    and the window the cut changed), which is on whole cells."""
    rng = np.random.default_rng(37)
    cut_seen = 0
    for _ in range(30):
        hc, wc = int(rng.integers(40, 60)), int(rng.integers(60, 90))
        H, W = 4 * hc, 4 * wc
        r1, r2 = int(rng.integers(40, 60)), int(rng.integers(25, 45))
        c1 = (int(rng.integers(r1 + 4, W // 2)), H // 2 + int(rng.integers(-10, 10)))
        c2 = (c1[0] + r1 + r2 - int(rng.integers(8, 20)), H // 2 + int(rng.integers(-15, 15)))
        image = np.full((H, W), 140, np.uint8)
        cv2.circle(image, c1, r1, 60, -1)
        cv2.circle(image, c2, r2, 95, -1)
        refined = cv2.compare(image, 130, cv2.CMP_LT)
        image = cv2.GaussianBlur(image, (0, 0), 1.2)
        split = (c1[0] + r1 + c2[0] - r2) // 2 // 4
        cells = np.ones((hc, wc), np.uint8)
        for r in range(hc):
            cells[r, max(0, split + int(rng.integers(-1, 2))):] = 2
        parts = cv2.min(cv2.resize(cells, (W, H), interpolation=cv2.INTER_NEAREST), refined)
        belt = np.full((hc, wc), 140.0, np.float32)
        touched = []
        out = cut_at_neck(refined, parts, 24, image, belt, 4, cells=cells, touched=touched)
        cut_seen += bool(touched) and not np.array_equal(out, parts)
        for p, (y0, y1, x0, x1) in enumerate(lump_windows(cells, 2, 4, (H, W), touched), 1):
            assert y0 % 4 == x0 % 4 == y1 % 4 == x1 % 4 == 0
            inside = np.zeros((H, W), bool)
            inside[y0:y1, x0:x1] = True
            assert not ((out == p) & ~inside).any()
    assert cut_seen >= 20                       # the cut did change the split


def test_wedges_and_divide_are_the_reference():
    rng = np.random.default_rng(17)
    for _ in range(200):
        h, w = (int(v) for v in rng.integers(10, 90, 2))
        refined = _blob(rng, h, w)
        parts = (refined > 0).astype(np.uint8)
        parts[:, int(rng.integers(1, w)):] *= 2
        belt_like = (rng.random((h, w)) < rng.random() * 0.3) & (parts > 0)
        np.testing.assert_array_equal(wedges(belt_like, parts, refined),
                                      ref_wedges(belt_like, parts, refined))
        got, want = _divide(parts), ref_divide(parts)
        assert (got is None) == (want is None)
        if got is not None:
            np.testing.assert_array_equal(got[0], want[0])
            np.testing.assert_array_equal(got[1], want[1])


def test_components_with_stats_are_opencvs():
    rng = np.random.default_rng(18)
    masks = [_masks(rng, int(h), int(w), rng.random() * 0.5) for h, w in rng.integers(1, 70, (300, 2))]
    masks += [np.zeros((5, 7), np.uint8), np.full((6, 4), 255, np.uint8)]
    for i, mask in enumerate(masks):
        connectivity = 8 if i % 2 else 4
        got = components_with_stats(mask, connectivity)
        want = cv2.connectedComponentsWithStats(mask, connectivity=connectivity)
        assert got[0] == want[0]
        for a, b in zip(got[1:], want[1:], strict=True):
            np.testing.assert_array_equal(a, b)


def test_kept_band_pixels_are_bands_past_blurs_mask():
    for seed in range(3):
        args = _band_scene(seed)
        rows, cols = kept_band_pixels(*args)
        mask = bands_past_blur(*args)
        assert np.count_nonzero(mask) == rows.size
        assert np.all(mask[rows, cols] == 255)
    empty = (np.zeros_like(args[0]),) + args[1:]
    assert kept_band_pixels(*empty)[0].size == 0        # no bands: none kept, no error
    assert not bands_past_blur(*empty).any()


def test_a_pair_lumps_interior_from_the_groups_halves_is_veined_interiors():
    from perception.lumps.bands import group_halves, part_interior
    from perception.lumps.veins import veined_interior
    rng = np.random.default_rng(21)
    reached = 0
    for _ in range(200):
        H, W = (int(v) for v in rng.integers(24, 90, 2))
        core = np.zeros((H, W), np.uint8)
        cv2.ellipse(core, (W // 2, H // 2), (W // 3, H // 3), 0, 0, 360, 255, -1)
        edge = cv2.bitwise_or(core, _masks(rng, H, W, 0.1))      # past the cut but ...
        for _ in range(int(rng.integers(0, 4))):                    # ... veins on the belt's side
            y, x = int(rng.integers(H // 4, H // 2)), int(rng.integers(W // 4, W // 2))
            edge[y:y + int(rng.integers(6, 12)), x:x + int(rng.integers(6, 12))] = 0
        parts = np.ones((H, W), np.uint8)
        parts[:, int(rng.integers(W // 3, W)):] = 2                 # two lumps side by side
        parts[_masks(rng, H, W, 0.01) > 0] = 0
        halves = group_halves(core, edge)
        y0, x0 = 2 * int(rng.integers(0, H // 6)), 2 * int(rng.integers(0, W // 6))
        y1, x1 = int(rng.integers(y0 + 1, H + 1)), int(rng.integers(x0 + 1, W + 1))
        mine = cv2.compare(parts[y0:y1, x0:x1], int(rng.integers(1, 3)), cv2.CMP_EQ)
        want = veined_interior(cv2.bitwise_and(core[y0:y1, x0:x1], mine),
                               cv2.bitwise_and(edge[y0:y1, x0:x1], mine), 4)
        got = part_interior(mine, (y0, x0), halves, 4)
        assert (got is None) == (want is None)
        if want is not None:
            np.testing.assert_array_equal(got, want)
            reached += 1
    assert reached >= 20
