"""The centroid weighted by the edge pixels' membership (perception/lumps/membership.py)."""
import copy

import cv2
import numpy as np
import pytest

from perception.lumps.membership import weigh_edges
from perception.lumps.records import DetectorSettings, Group, Lump

SETTINGS = DetectorSettings()


def _disc_image(shape, centre, radius, lump, belt, sigma, noise, seed=0):
    """A disc (grey ``lump``: an array over the image or a number) on a belt of grey
    ``belt``, drawn at 8× and area-averaged, blurred (Gaussian ``sigma`` px) and noisy
    (``noise`` grey levels); and its coverage (float, exact to 1/64 px)."""
    f = 8
    h, w = shape
    big = np.zeros((h * f, w * f), np.uint8)
    cv2.circle(big, (int(round(((centre[0] + 0.5) * f - 0.5) * 16)),
                     int(round(((centre[1] + 0.5) * f - 0.5) * 16))), int(radius * f * 16),
               255, -1, lineType=cv2.LINE_8, shift=4)
    cover = cv2.resize(big.astype(np.float32) / 255.0, (w, h), interpolation=cv2.INTER_AREA)
    image = belt + cover * (np.asarray(lump, np.float32) - belt)
    image = cv2.GaussianBlur(image, (0, 0), sigma) if sigma else image
    image = image + np.random.default_rng(seed).normal(0.0, noise, image.shape)
    return np.clip(np.rint(image), 0, 255).astype(np.uint8), cover


def _measured(cut, labels=None, label=1):
    """(lump with the cut's centroid, area and longest outline, its group) of a lump whose
    cut is ``cut`` (uint8 0/255) over the whole image; ``labels``: a touching group's."""
    m = cv2.moments(cut, binaryImage=True)
    outline = max(cv2.findContours(cut, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)[0], key=len)
    lump = Lump(m["m10"] / m["m00"], m["m01"] / m["m00"], m["m00"], 0.0, False, (0, 0, 0, 0),
                np.zeros(6), outline.reshape(-1, 2))
    refined = cut if labels is None else (labels > 0).astype(np.uint8) * 255
    group = Group(None, (0, 0), refined, refined, labels, 1 if labels is None else 2)
    return lump, group


def _weighted(image, lump, group):
    out = copy.copy(lump)
    weigh_edges(image, [(out, group)], SETTINGS)
    return np.array([out.u, out.v])


def test_a_lump_lighter_on_one_side_than_its_cut_is_measured_nearer_its_centre():
    # a dark lump on a dark belt (80), 35 on its left and 62 on its right: the cut at half
    # height of its mean grey (the detector's level comes from the lump's interior, cells
    # of 4 px) loses the light side's blurred edge, and the centroid moves left
    shape, centre, radius = (200, 220), (110.3, 99.6), 70.0
    x = np.arange(shape[1], dtype=np.float32)
    lump = np.broadcast_to(35.0 + 27.0 * (x - (centre[0] - radius)) / (2 * radius), shape)
    image, cover = _disc_image(shape, centre, radius, lump, 80.0, sigma=1.5, noise=1.0)
    cut = (image < 0.5 * (80.0 + 48.5)).astype(np.uint8) * 255
    cut = cv2.morphologyEx(cut, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    measured, group = _measured(cut)
    m = cv2.moments(cover)
    truth = np.array([m["m10"], m["m01"]]) / m["m00"]          # of the drawn coverage
    plain = np.array([measured.u, measured.v])
    weighted = _weighted(image, measured, group)
    assert np.hypot(*(plain - truth)) > 0.5                  # the cut is off by 1.0 px ...
    assert np.hypot(*(weighted - truth)) < 0.8 * np.hypot(*(plain - truth))  # this by 0.7


@pytest.mark.parametrize("noise", [0.0, 2.0])
def test_a_sharp_edged_lump_is_not_moved(noise):
    # no blur: the pixels outside the cut are belt (their membership 0), and where a sample
    # mixes lump and belt pixels its grey mixes them as the cut's mask does: the weights
    # change nothing (beyond the noise's hundredths of a pixel; remap rounds the sampled
    # grey to whole levels, the sampled mask to 1/255)
    shape = (160, 180)
    cut = np.zeros(shape, np.uint8)
    pts = np.array([[40, 30], [150, 45], [130, 120], [70, 135], [30, 90]], np.int32)
    cv2.fillPoly(cut, [pts], 255)
    image = np.where(cut > 0, 40.0, 80.0) + np.random.default_rng(3).normal(0, noise, shape)
    image = np.clip(np.rint(image), 0, 255).astype(np.uint8)
    lump, group = _measured(cut)
    moved = _weighted(image, lump, group) - [lump.u, lump.v]
    assert np.hypot(*moved) < (0.005 if noise == 0 else 0.02)


def test_profiles_that_meet_another_lump_leave_the_cut():
    # two dark lumps in contact (one touching group): the first's profiles that meet the
    # second add nothing, whatever the second's grey (without the labels, a lighter second
    # lump's grey would count as the first's blurred edge); the other three sides add their
    # blur tails, which pull the centroid away from the contact
    shape = (140, 240)
    labels = np.zeros(shape, np.uint8)
    cv2.rectangle(labels, (30, 30), (119, 109), 1, -1)        # 90 × 80 px
    cv2.rectangle(labels, (120, 30), (209, 109), 2, -1)
    first = (labels == 1).astype(np.uint8) * 255

    def centroid(second_grey, group_labels):
        image = cv2.GaussianBlur(np.array([80, 40, second_grey], np.uint8)[labels], (0, 0), 1.2)
        lump, group = _measured(first, group_labels)
        return _weighted(image, lump, group), np.array([lump.u, lump.v])
    (dark, plain), (light, _) = centroid(40, labels), centroid(60, labels)
    assert np.hypot(*(dark - light)) < 0.005
    assert abs(dark[1] - plain[1]) < 0.01                    # symmetric top and bottom
    assert -0.4 < dark[0] - plain[0] < -0.05                 # the left side's tail
    unlabelled, _ = centroid(60, None)
    assert unlabelled[0] - dark[0] > 0.05                    # the second lump taken as edge


def test_the_frame_at_once_is_each_lump_alone():
    # weigh_edges takes all the frame's lumps together: each one's result is its own
    shape = (220, 420)
    centres, radii = [(100.4, 110.2), (300.7, 105.5)], [70.0, 55.0]
    image = np.full(shape, 80.0, np.float32)
    cuts = []
    for (cx, cy), r, grey in zip(centres, radii, (40.0, 120.0), strict=True):
        one, cover = _disc_image(shape, (cx, cy), r, grey, 80.0, sigma=1.3, noise=0.0)
        image += cover * (grey - 80.0)
        cuts.append((cover > 0.5).astype(np.uint8) * 255)
    image = cv2.GaussianBlur(image, (0, 0), 1.3)
    image = np.clip(np.rint(image), 0, 255).astype(np.uint8)
    measured = [_measured(cut) for cut in cuts]
    alone = [_weighted(image, lump, group) for lump, group in measured]
    together = [(copy.copy(lump), group) for lump, group in measured]
    weigh_edges(image, together, SETTINGS)
    for (lump, _), one, (plain, _) in zip(together, alone, measured, strict=True):
        assert np.hypot(*(np.array([lump.u, lump.v]) - one)) < 1e-9
        assert np.hypot(lump.u - plain.u, lump.v - plain.v) > 1e-4     # it did weigh
