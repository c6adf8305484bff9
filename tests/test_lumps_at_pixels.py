"""Figures at listed pixels (:mod:`perception.lumps.at_pixels`) against the dense ones they
stand for: the fraction from belt to lump grey (OpenCV's bilinear upsampling of the greys) and
a separable blur with a zero border, to float32 rounding; and the vein level the pairs' band test takes
from the half-resolution search (:class:`perception.lumps.bands.VeinLevel`)."""
import numpy as np
import pytest

from perception.lumps.at_pixels import FractionAt, blur_at
from perception.lumps.bands import VeinLevel
from perception.lumps.veins import BAND_SHARE, _fraction_half

cv2 = pytest.importorskip("cv2")


def test_the_fraction_at_pixels_is_the_dense_one():
    rng = np.random.default_rng(2)
    for _ in range(60):
        hc, wc = (int(v) for v in rng.integers(2, 30, 2))
        belt = (100 + rng.random((hc, wc)) * 60).astype(np.float32)
        lump = (belt - 20 - rng.random((hc, wc)) * 70).astype(np.float32)    # darker
        grey = rng.integers(0, 256, (4 * hc, 4 * wc)).astype(np.uint8)
        y0, x0 = int(rng.integers(0, 4 * hc - 1)), int(rng.integers(0, 4 * wc - 1))
        window = grey[y0:, x0:]
        dense, contrast = _fraction_half(window, belt, lump, 8, (y0, x0))
        frac = FractionAt(window, belt, lump, 4, (y0, x0))
        assert frac.contrast == contrast
        rows, cols = np.mgrid[0:window.shape[0], 0:window.shape[1]]
        np.testing.assert_allclose(frac.at(rows.ravel(), cols.ravel()), dense.ravel(),
                                   rtol=1e-5, atol=1e-5)


def test_blur_at_is_sepfilter2d_with_a_zero_border():
    rng = np.random.default_rng(3)
    for _ in range(60):
        h, w = (int(v) for v in rng.integers(1, 50, 2))
        mask01 = (rng.random((h, w)) < rng.random()).astype(np.uint8)
        gu = rng.random(2 * int(rng.integers(0, 8)) + 1).astype(np.float32)
        gv = rng.random(2 * int(rng.integers(0, 8)) + 1).astype(np.float32)
        dense = cv2.sepFilter2D(mask01.astype(np.float32), -1, gu, gv,
                                borderType=cv2.BORDER_CONSTANT)
        rows, cols = (rng.integers(0, n, 200) for n in (h, w))
        np.testing.assert_allclose(blur_at(mask01, rows, cols, gu, gv), dense[rows, cols],
                                   rtol=1e-5, atol=1e-5)


def test_the_vein_level_is_recorded_and_the_bands_kept():
    level = VeinLevel()
    assert level.v == 0.0
    bands = np.zeros((8, 8), np.uint8)
    bands[2, 3:6] = 255
    assert level(bands, None, None, None, 0.02, BAND_SHARE * 0.4) is bands
    assert level.v == pytest.approx(0.4)
