"""The centroid weighted by the edge pixels' membership (perception/lumps/membership.py)."""
import cv2
import numpy as np
import pytest

from perception.lumps.membership import membership_moments

BAND, RING, ALONG, MIN_CONTRAST, STEP = 2.0, (2.0, 4.0), 6.0, 4.0, 3


def _disc_image(shape, centre, radius, lump, belt, sigma, noise, seed=0):
    """A disc (grey ``lump``, an array over the image or a number) on a belt of grey
    ``belt``, drawn at 8× and area-averaged (exact coverage to 1/64 px), then blurred
    (Gaussian ``sigma`` px, 0: sharp) and noisy (``noise`` grey levels). Float image."""
    f = 8
    h, w = shape
    big = np.zeros((h * f, w * f), np.uint8)
    cv2.circle(big, (int(round((centre[0] + 0.5) * f - 0.5) * 16),
                     int(round((centre[1] + 0.5) * f - 0.5) * 16)), int(radius * f * 16), 255,
               -1, lineType=cv2.LINE_8, shift=4)
    cover = cv2.resize(big.astype(np.float32) / 255.0, (w, h), interpolation=cv2.INTER_AREA)
    image = belt + cover * (np.asarray(lump, np.float32) - belt)
    if sigma:
        image = cv2.GaussianBlur(image, (0, 0), sigma)
    image = image + np.random.default_rng(seed).normal(0.0, noise, image.shape)
    return np.clip(np.rint(image), 0, 255).astype(np.uint8), cover


def _centroids(image, cut):
    """(the cut's centroid, the membership-weighted one), px."""
    m = cv2.moments(cut, binaryImage=True)
    outline = max(cv2.findContours(cut, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)[0], key=len)
    da, dx, dy = membership_moments(image, cut, None, 1, outline, BAND, RING, ALONG,
                                    MIN_CONTRAST, STEP)
    a = m["m00"] + da
    return (np.array([m["m10"], m["m01"]]) / m["m00"],
            np.array([(m["m10"] + dx) / a, (m["m01"] + dy) / a]))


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
    plain, weighted = _centroids(image, cut)
    m = cv2.moments(cover)
    truth = np.array([m["m10"], m["m01"]]) / m["m00"]          # of the drawn coverage
    assert np.hypot(*(plain - truth)) > 0.5                  # the cut is off by 1.0 px ...
    assert np.hypot(*(weighted - truth)) < 0.8 * np.hypot(*(plain - truth))  # this by 0.7


@pytest.mark.parametrize("noise", [0.0, 2.0])
def test_a_sharp_edged_lump_is_not_moved(noise):
    # no blur: the pixels outside the cut are belt (their membership 0), and where a sample
    # mixes lump and belt pixels its grey mixes them as the cut's mask does: the weights
    # change nothing (beyond the noise's hundredths of a pixel)
    shape = (160, 180)
    image = np.full(shape, 80, np.uint8)
    cut = np.zeros(shape, np.uint8)
    pts = np.array([[40, 30], [150, 45], [130, 120], [70, 135], [30, 90]], np.int32)
    cv2.fillPoly(cut, [pts], 255)
    image[cut > 0] = 40
    image = np.clip(image + np.random.default_rng(3).normal(0, noise, shape), 0, 255)
    plain, weighted = _centroids(image.astype(np.uint8), cut)
    # (remap rounds the sampled grey to whole levels, the sampled mask to 1/255)
    assert np.hypot(*(weighted - plain)) < (0.005 if noise == 0 else 0.02)


@pytest.mark.parametrize("second_grey", [40, 60])
def test_profiles_that_meet_another_lump_leave_the_cut(second_grey):
    # two dark lumps in contact, one touching group: the first's profiles that meet the
    # second (its right side) add nothing, whatever the second's grey; the rest add what
    # they add for the lump alone
    shape = (140, 240)
    labels = np.zeros(shape, np.uint8)
    cv2.rectangle(labels, (30, 30), (119, 109), 1, -1)        # 90 × 80 px
    cv2.rectangle(labels, (120, 30), (209, 109), 2, -1)
    first = (labels == 1).astype(np.uint8) * 255
    outline = cv2.findContours(first, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)[0][0]

    def gain(greys, group):
        image = cv2.GaussianBlur(greys[labels].astype(np.uint8), (0, 0), 1.2)
        return membership_moments(image, first, group, 1, outline, BAND, RING, ALONG,
                                  MIN_CONTRAST, STEP)[0]
    alone = gain(np.array([80, 40, 80]), None)
    assert alone > 100                             # ≈ 0.4 px of blur tail all round
    touching = gain(np.array([80, 40, second_grey]), labels)
    assert touching == pytest.approx(alone * (340 - 80) / 340, rel=0.1)
