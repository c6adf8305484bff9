"""Colour features of lumps, for cameras that see colour (the detection itself runs on grey).

For each region (a detected lump, or a painted one in training):

1. The **local belt colour**: per-channel median of a ring of belt around the region
   (``gap_px`` … ``gap_px + ring_px`` outside its outline, other lumps left out). Colour
   varies slowly, so every :data:`STEP_PX`-th pixel (in each direction) is used.
2. Every interior pixel (``inset_px`` inside the outline, away from the blurred edge and the
   chroma subsampling of JPEG) is divided channel by channel by that belt colour and
   multiplied by the belt's luma: the belt becomes neutral grey of its own brightness. A white
   balance or lamp colour change multiplies each channel of belt and lump alike, so it
   cancels here (von Kries adaptation with the belt as the white reference; it holds in the
   camera's gamma-encoded values too, as a power of a product is the product of the powers).
3. Those pixels go to CIE L*a*b* (OpenCV's sRGB conversion); the features are the mean and
   the spread (std) of a* (green–red) and b* (blue–yellow): :data:`COLOUR_FEATURE_NAMES`.
   A region of belt gives ≈ (0, 0, small, small).

A model trained with these features (:class:`perception.classify.GaussianClassifier` whose
``feature_names`` end with them) needs a colour image; see :func:`perception.classify.features_for`.
"""
from __future__ import annotations

import logging

import numpy as np

log = logging.getLogger(__name__)

COLOUR_FEATURE_NAMES = (
    "a_star",        # mean CIE a* inside the lump, belt colour taken out (green − / red +)
    "b_star",        # mean CIE b* (blue − / yellow +)
    "a_spread",      # std of a* inside the lump
    "b_spread",      # std of b*
)

LUMA_BGR = np.array([0.114, 0.587, 0.299])


def is_colour(image: np.ndarray) -> bool:
    """True for a 3-channel image whose channels are not all equal (a grey image saved as
    RGB is grey)."""
    if image.ndim != 3 or image.shape[2] != 3:
        return False
    step = max(1, min(image.shape[:2]) // 256)
    sample = image[::step, ::step]
    return bool(np.any(sample[..., 0] != sample[..., 1]) or np.any(sample[..., 1] != sample[..., 2]))


def _disc(radius: int) -> np.ndarray:
    import cv2
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))


STEP_PX = 4     # colour is smooth: features from every STEP_PX-th pixel in each direction


def _window(bgr: np.ndarray, region: np.ndarray, origin: tuple[int, int], margin: int):
    """(window of ``bgr``, the region placed in it, window origin), both every
    :data:`STEP_PX`-th pixel, the window ``margin`` px larger than the region on each side
    (clipped to the image)."""
    H, W = bgr.shape[:2]
    x0, y0 = origin
    h, w = region.shape
    X0 = max(0, x0 - margin) + (x0 - max(0, x0 - margin)) % STEP_PX
    Y0 = max(0, y0 - margin) + (y0 - max(0, y0 - margin)) % STEP_PX
    X1, Y1 = min(W, x0 + w + margin), min(H, y0 + h + margin)
    big = np.zeros((Y1 - Y0, X1 - X0), np.uint8)
    big[y0 - Y0:y0 - Y0 + h, x0 - X0:x0 - X0 + w] = region
    return bgr[Y0:Y1:STEP_PX, X0:X1:STEP_PX], big[::STEP_PX, ::STEP_PX], (X0, Y0)


def belt_colour(window: np.ndarray, region: np.ndarray, occupied: np.ndarray | None,
                gap_px: int = 6, ring_px: int = 24) -> np.ndarray:
    """Median BGR (3,) of the belt in a ring ``gap_px`` … ``gap_px + ring_px`` around
    ``region`` in ``window`` (both at :data:`STEP_PX`), leaving out ``occupied`` pixels
    (non-zero = some lump, same grid); the whole window outside the region if the ring holds
    fewer than 20 belt pixels."""
    import cv2
    outer = cv2.dilate(region, _disc((gap_px + ring_px) // STEP_PX))
    ring = cv2.subtract(outer, cv2.dilate(region, _disc(gap_px // STEP_PX)))
    if occupied is not None:
        ring[occupied > 0] = 0
    pixels = window[ring > 0]
    if len(pixels) < 20:
        pixels = window[region == 0] if np.any(region == 0) else window.reshape(-1, 3)
    return np.median(pixels.reshape(-1, 3), axis=0).astype(float)


def colour_features(bgr: np.ndarray, region: np.ndarray, origin: tuple[int, int],
                    occupied: np.ndarray | None = None, inset_px: int = 8) -> np.ndarray:
    """:data:`COLOUR_FEATURE_NAMES` (4,) of ``region`` (h, w uint8, non-zero on it, top-left
    at ``origin`` of the BGR image ``bgr``); ``occupied`` (H, W) marks every lump of the
    image (kept out of the belt ring). Module docstring."""
    import cv2
    window, small, (X0, Y0) = _window(bgr, region, origin, 30)
    occ = None
    if occupied is not None:
        occ = occupied[Y0:Y0 + window.shape[0] * STEP_PX:STEP_PX,
                       X0:X0 + window.shape[1] * STEP_PX:STEP_PX]
    interior = cv2.erode(small, _disc(max(1, inset_px // STEP_PX)))
    if cv2.countNonZero(interior) < 16:
        interior = small
    pixels = window[interior > 0].astype(np.float32)
    if not len(pixels):
        return np.zeros(len(COLOUR_FEATURE_NAMES))
    belt = np.maximum(belt_colour(window, small, occ), 1.0)
    neutral = pixels * (float(LUMA_BGR @ belt) / belt).astype(np.float32) / np.float32(255.0)
    lab = cv2.cvtColor(neutral.reshape(-1, 1, 3), cv2.COLOR_BGR2Lab).reshape(-1, 3)
    a, b = lab[:, 1].astype(float), lab[:, 2].astype(float)
    return np.array([a.mean(), b.mean(), a.std(), b.std()])


def lump_masks(lumps, shape: tuple[int, int]) -> tuple[list[np.ndarray], np.ndarray]:
    """Each detected lump's filled outline within its bounding box (h, w uint8), and the
    frame's ``occupied`` mask (H, W uint8) of all of them."""
    import cv2
    occupied = np.zeros(shape, np.uint8)
    masks = []
    for lump in lumps:
        x, y, w, h = lump.bbox
        contour = lump.contour.reshape(-1, 1, 2).astype(np.int32)
        mask = np.zeros((h, w), np.uint8)
        cv2.drawContours(mask, [contour - [x, y]], 0, 255, thickness=-1)
        cv2.drawContours(occupied, [contour], 0, 255, thickness=-1)
        masks.append(mask)
    return masks, occupied


def detected_colour_features(bgr: np.ndarray, lumps, inset_px: int = 8) -> np.ndarray:
    """(N, 4) :data:`COLOUR_FEATURE_NAMES` of lumps detected (on the grey of ``bgr``)."""
    masks, occupied = lump_masks(lumps, bgr.shape[:2])
    rows = [colour_features(bgr, m, lump.bbox[:2], occupied, inset_px)
            for m, lump in zip(masks, lumps, strict=True)]
    return np.array(rows, float).reshape(-1, len(COLOUR_FEATURE_NAMES))


def to_grey(bgr: np.ndarray) -> np.ndarray:
    """The grey frame the detector runs on (BT.601 luma, what cv2 BGR2GRAY gives)."""
    import cv2
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
