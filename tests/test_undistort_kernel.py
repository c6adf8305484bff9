"""kinematics.undistort_native: the compiled Newton inverse gives the numpy path's rays."""
from __future__ import annotations

import numpy as np
import pytest

from kinematics import camera, undistort_native

pytestmark = pytest.mark.skipif(undistort_native.load() is None, reason="no C compiler")

K = np.array([[3333.0, 0.0, 1295.5], [0.0, 3333.0, 1023.5], [0.0, 0.0, 1.0]])
W, H = camera.DEFAULT_IMAGE_SIZE
LENSES = {
    "k1k2": [-0.3, 0.1, 4e-4, -3e-4, 0.0],
    "barrel_k1": [-0.3, 0.0, 4e-4, -3e-4, 0.0],          # folds at ≈ 2340 px from the centre
    "rational": [0.8, -0.2, 4e-4, -3e-4, 0.01, 1.1, 0.05, 0.0],
}


def _pixels(n=6000, seed=0):
    """Random pixels over the image and 3000 px beyond each side, a few of them NaN."""
    rng = np.random.default_rng(seed)
    u, v = rng.uniform(-3000, W + 3000, n), rng.uniform(-3000, H + 3000, n)
    u[:3], v[3:6] = np.nan, np.nan
    return u, v


def _numpy_path(monkeypatch, u, v, dist):
    with monkeypatch.context() as m:
        m.setattr(undistort_native, "load", lambda: None)
        return camera.pixels_to_normalized(u, v, K, dist)


@pytest.mark.parametrize("lens", LENSES)
def test_compiled_inverse_equals_numpy_path(monkeypatch, lens):
    dist = LENSES[lens]
    u, v = _pixels()
    x, y = camera.pixels_to_normalized(u, v, K, dist)
    xn, yn = _numpy_path(monkeypatch, u, v, dist)
    nan = np.isnan(x)
    assert np.array_equal(nan, np.isnan(xn)) and np.array_equal(nan, np.isnan(y))
    assert nan[:6].all()                                   # NaN in, NaN out
    inside = (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
    assert not nan[inside].any()
    if lens != "k1k2":                                     # beyond the fold: not invertible
        assert nan[6:].sum() > 100
    assert np.max(np.hypot(x - xn, y - yn)[~nan]) * K[0, 0] <= 1e-9
    # and against the truth: the rays project back onto their pixels (in the image to 1e-8 px;
    # beyond it, within the inversion's residual bound)
    xd, yd = camera.distort(x[~nan], y[~nan], dist)
    miss = np.hypot(K[0, 0] * xd + K[0, 2] - u[~nan], K[1, 1] * yd + K[1, 2] - v[~nan])
    assert np.max(miss[inside[~nan]]) < 1e-8
    assert np.max(miss) <= camera.NEWTON_RESIDUAL * K[0, 0]


def test_kernel_marks_the_points_the_numpy_newton_cannot_invert():
    dist = LENSES["barrel_k1"]
    u, v = _pixels(seed=1)
    xd, yd = (u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]
    c = camera._coefficients(dist)
    x, y, bad, _, _ = undistort_native.load()(xd, yd, c.normalized_block, camera.UNDISTORT_TOL,
                                              camera.UNDISTORT_MAX_ITER)
    xn, yn, bad_numpy = camera._newton(xd, yd, xd.copy(), yd.copy(), c, camera.UNDISTORT_TOL,
                                     camera.UNDISTORT_MAX_ITER)
    assert bad.sum() > 100 and np.array_equal(bad, bad_numpy)
    assert np.max(np.hypot(x - xn, y - yn)[~bad]) * K[0, 0] <= 1e-9


def test_prism_and_tilt_lenses_keep_the_numpy_path():
    assert camera._coefficients(LENSES["rational"]).compiled
    assert not camera._coefficients(LENSES["rational"] + [1e-3, 0, 0, 0]).compiled
    assert not camera._coefficients(LENSES["rational"] + [0, 0, 0, 0, 1e-3, 0]).compiled


def test_shapes_and_scalars(monkeypatch):
    dist = LENSES["rational"]
    x, y = camera.pixels_to_normalized(2000.0, 1500.0, K, dist)
    assert np.ndim(x) == 0 and np.isfinite(x)
    u, v = _pixels(60)
    x2, y2 = camera.pixels_to_normalized(u.reshape(6, 10), v.reshape(6, 10), K, dist)
    x1, y1 = camera.pixels_to_normalized(u, v, K, dist)
    assert x2.shape == (6, 10) and np.array_equal(x2.ravel(), x1, equal_nan=True)


def test_no_jit_uses_the_numpy_path(monkeypatch):
    dist = LENSES["k1k2"]
    u, v = _pixels(200)
    monkeypatch.setenv("SORTCAL_NO_JIT", "1")
    undistort_native.load.cache_clear()
    try:
        assert undistort_native.load() is None
        x, y = camera.pixels_to_normalized(u, v, K, dist)
    finally:
        monkeypatch.delenv("SORTCAL_NO_JIT")
        undistort_native.load.cache_clear()
    xn, yn = _numpy_path(monkeypatch, u, v, dist)
    assert np.array_equal(x, xn, equal_nan=True) and np.array_equal(y, yn, equal_nan=True)
    assert undistort_native.load() is not None
