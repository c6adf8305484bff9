"""A veined lump's wide vein pockets filled up to a smooth fit of its outline
(:func:`perception.lumps.smooth_outline.fill_outline_notches`): a rendered dark-belt lump
against its truth, and drawn outlines (a pocket filled, a smooth outline's bays left)."""
import cv2
import numpy as np

from perception.lumps import DetectorSettings
from perception.lumps.smooth_outline import fill_outline_notches
from perception.render import render_belt_frame
from tests.test_lumps_veined_notches import _lump_error
from tests.test_perception_lumps import dark_belt  # noqa: F401  (the fixture: learned model)

_S = DetectorSettings()
FIT = dict(order=_S.notch_fit_order, inside_px=_S.notch_fit_px[0], outside_px=_S.notch_fit_px[1],
           depth_px=_S.notch_depth_px, least_px=_S.notch_least_px)     # the detector's


def _star(radius, harmonics, margin=40):
    """A star-shaped outline r(θ) = radius · (1 + Σ a cos(kθ + φ)) drawn as a 0/255 mask
    (its centre ``radius + margin`` px from the corner), and each pixel's angle θ."""
    c = radius + margin
    v, u = np.mgrid[0:2 * c, 0:2 * c]
    theta = np.arctan2(v - c, u - c)
    r = radius * (1 + sum(a * np.cos(k * theta + phi) for k, a, phi in harmonics))
    return ((np.hypot(u - c, v - c) <= r) * 255).astype(np.uint8), theta


def _pocket(lump, theta, at, width, depth):
    """The pixels of ``lump`` within half an ellipse (``width`` along the outline, ``depth``
    into the lump) centred on its outline at angle ``at``: a vein pocket at the outline."""
    outline = max(cv2.findContours(lump, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)[0],
                  key=len).reshape(-1, 2)
    c = lump.shape[0] / 2
    p = outline[np.argmin(np.abs(np.arctan2(outline[:, 1] - c, outline[:, 0] - c) - at))]
    normal = (p - c) / np.hypot(*(p - c))
    v, u = np.mgrid[0:lump.shape[0], 0:lump.shape[1]]
    du, dv = u - p[0], v - p[1]
    along, into = du * -normal[1] + dv * normal[0], du * normal[0] + dv * normal[1]
    return (lump > 0) & ((2 * along / width) ** 2 + (into / depth) ** 2 <= 1)


def test_vein_pockets_wider_than_the_closing_are_filled_and_no_belt():
    # pockets 30–44 px wide at the outline (vein_patches' 16 px closing takes mouths under
    # 32 px), 8–12 px deep, on a lump of radius 200 px: filled, not a pixel of belt added
    lump, theta = _star(200, [(2, 0.08, 0.3), (3, 0.05, 1.0), (5, 0.02, 2.0)])
    grown = np.full_like(lump, 255)
    for width, depth in ((30, 8), (40, 10), (44, 12)):
        pocket = _pocket(lump, theta, 1.2, width, depth)
        refined = np.where(pocket, 0, lump).astype(np.uint8)
        taken = (fill_outline_notches(refined, grown, **FIT) > 0) & (refined == 0)
        assert (taken & pocket).sum() >= 0.9 * pocket.sum()
        assert not (taken & (lump == 0)).any()


def test_a_smooth_outline_keeps_its_bays():
    # harmonics up to 8 (the renderer's lumps: bays over tens of pixels): nothing is added
    for seed in range(3):
        rng = np.random.default_rng(seed)
        harmonics = [(k, rng.uniform(0, 0.16 / k ** 0.8), rng.uniform(0, 2 * np.pi))
                     for k in range(2, 9)]
        lump, _ = _star(100, harmonics)       # (a lump of radius 100 px)
        out = fill_outline_notches(lump, np.full_like(lump, 255), **FIT)
        assert out is lump or not np.any((out > 0) & (lump == 0))


def test_a_veined_lump_gets_its_wide_vein_pockets(dark_belt):  # noqa: F811
    # dark belt, frame 107 lump 11 (veined gangue): vein pockets wider than the closing at its
    # outline (329 px missed, 195 more than 2.5 px inside the true outline: 0.53 px)
    look, model = dark_belt
    frame = render_belt_frame(107, 12, appearance=look, touching_fraction=0.1)
    assert frame.lumps[11].textured and frame.lumps[11].touching is None
    before, _ = _lump_error(frame, model, 11, DetectorSettings(notch_fit_order=0))
    now, _ = _lump_error(frame, model, 11, DetectorSettings())
    assert before > 0.4 and now < 0.15


def _reference_fill(refined, grown, order, inside_px, outside_px, depth_px, least_px):
    """:func:`fill_outline_notches` worked out the straightforward way: the fit by the normal
    matrix of the rows in use, then each run of pocket bins on its own (its sector's polygon
    in its own box, its pixels, its pieces), one after the other."""
    from perception.lumps.smooth_outline import _bins, _harmonics
    longest = max(cv2.findContours(refined, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)[0],
                  key=len)
    m = cv2.moments(longest)
    centre = (m["m10"] / m["m00"], m["m01"] / m["m00"])
    outline = longest.reshape(-1, 2).astype(np.float64)
    dx, dy = outline[:, 0] - centre[0], outline[:, 1] - centre[1]
    envelope = np.full(720, -np.inf)
    np.maximum.at(envelope, _bins(dx, dy, 720), np.hypot(dx, dy))
    have = np.isfinite(envelope)
    angle, design = _harmonics(720, order)
    use = have
    for _ in range(6):
        rows = design[use]
        fit = design @ np.linalg.solve(rows.T @ rows, rows.T @ envelope[use])
        again = have & (envelope - fit > -inside_px) & (envelope - fit < outside_px)
        if np.array_equal(again, use):
            break
        use = again
    envelope[~have] = np.nan
    deficit = np.nan_to_num(fit - envelope, nan=0.0)
    notch = deficit > inside_px
    out = refined.copy()
    H, W = refined.shape
    for first in np.flatnonzero(notch & ~np.roll(notch, 1)):     # each run's first bin
        bins = [first]
        while notch[(bins[-1] + 1) % 720] and len(bins) < 720:
            bins.append((bins[-1] + 1) % 720)
        bins = np.array(bins)
        if not (deficit[bins] >= depth_px).any():
            continue
        inner = max(float(np.nanmin(envelope[bins])) - 2.0, 0.0)
        drawn = np.concatenate([[bins[0] - 1], bins, [bins[-1] + 1]]) % 720
        cos, sin = np.cos(angle[drawn]), np.sin(angle[drawn])
        ring = np.concatenate([np.stack([centre[0] + fit[drawn] * cos,
                                         centre[1] + fit[drawn] * sin], 1),
                               np.stack([centre[0] + inner * cos,
                                         centre[1] + inner * sin], 1)[::-1]])
        x0, y0 = (max(0, int(np.floor(v)) - 1) for v in ring.min(0))
        x1 = min(W, int(np.ceil(ring[:, 0].max())) + 2)
        y1 = min(H, int(np.ceil(ring[:, 1].max())) + 2)
        if x1 <= x0 or y1 <= y0:
            continue
        sector = np.zeros((y1 - y0, x1 - x0), np.uint8)
        cv2.fillPoly(sector, [np.rint(ring - 0.5 - [x0, y0]).astype(np.int32).reshape(-1, 1, 2)],
                     255)
        ys, xs = np.nonzero(sector & ~refined[y0:y1, x0:x1] & grown[y0:y1, x0:x1])
        where = _bins(xs + x0 - centre[0], ys + y0 - centre[1], 720)
        keep = (deficit[where] > 0) & np.isin(where, bins)
        pocket = np.zeros_like(sector)
        pocket[ys[keep], xs[keep]] = 255
        n, lab = cv2.connectedComponents(pocket, connectivity=8)
        for label in range(1, n):
            piece = keep & (lab[ys, xs] == label)
            if piece.sum() >= least_px and deficit[where[piece]].max() >= depth_px:
                out[ys[piece] + y0, xs[piece] + x0] = 255
    return out


def test_the_fill_equals_its_straightforward_reference():
    # random outlines (radius 25–220 px: runs' sectors overlapping and their pixels touching
    # on the small ones), 2–6 pockets each, some cut by the image's edge, grown masks that
    # leave some of a pocket out: every pixel as the reference's, and pockets do get filled
    filled = 0
    for seed in range(24):
        rng = np.random.default_rng(100 + seed)
        radius = float(rng.uniform(25, 220))
        harmonics = [(k, rng.uniform(0, 0.12 / k ** 0.8), rng.uniform(0, 2 * np.pi))
                     for k in range(2, 9)]
        lump, theta = _star(radius, harmonics, margin=int(rng.integers(-10, 30)))
        refined = lump.copy()
        for _ in range(int(rng.integers(2, 7))):
            width, depth = rng.uniform(0.1, 0.5) * radius, rng.uniform(2, 0.15 * radius + 4)
            refined[_pocket(lump, theta, rng.uniform(-np.pi, np.pi), width, depth)] = 0
        grown = np.full_like(lump, 255)
        if seed % 3 == 0:
            grown[:, : lump.shape[1] // 2 - int(radius / 2)] = 0
        got = fill_outline_notches(refined, grown, **FIT)
        assert np.array_equal(got, _reference_fill(refined, grown, **FIT)), seed
        filled += got is not refined
    assert filled >= 12


def test_the_normal_matrix_from_sums_is_the_rows_own():
    # the fit's normal matrix from the bins' sums of cos / sin m θ equals that of the rows in
    # use, to rounding, for any set of bins (a few, most, all)
    from perception.lumps.smooth_outline import _harmonics, _products
    _, design = _harmonics(720, FIT["order"])
    table, first, second, sign = _products(720, FIT["order"])
    rng = np.random.default_rng(7)
    for share in (0.1, 0.5, 0.9, 1.0):
        use = rng.random(720) < share
        rows = design[use]
        sums = use.astype(np.float64) @ table
        normal = (sums[first] + sign * sums[second]) * 0.5
        assert np.abs(normal - rows.T @ rows).max() <= 1e-12 * use.sum()
