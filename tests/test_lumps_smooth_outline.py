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
