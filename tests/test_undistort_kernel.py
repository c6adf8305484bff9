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


# --- Camera.normalized: K's inverse, the valid radius and Newton in one kernel call -----------
CAMERA_LENSES = {
    "pinhole": [0.0, 0.0, 0.0, 0.0, 0.0],
    "k1k2": [-0.3, 0.1, 4e-4, -3e-4],
    "k3": [-0.3, 0.1, 4e-4, -3e-4, 0.02],
    "barrel_k1": LENSES["barrel_k1"],
    "rational": LENSES["rational"],
    "thin_prism": [-0.3, 0.1, 4e-4, -3e-4, 0.0, 0.0, 0.0, 0.0, 1e-3, -2e-4, 5e-4, 1e-4],
    "tilted": [-0.3, 0.1, 4e-4, -3e-4, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1e-3, -2e-3],
}
K_SKEW = K + np.array([[0.0, 0.7, 0.0], [0.0, 3.0, 0.0], [0.0, 0.0, 0.0]])   # skew, fy ≠ fx
RADIUS = 1600.0


def _frame_pixels(seed):
    """Chunks of 1–60 pixels as a frame's columns: over and beyond the image, NaN, and pixels
    on the valid radius's circle (to the last bit, on either side of it)."""
    rng = np.random.default_rng(seed)
    for n in (1, 2, 3, 12, 13, 50, 60):
        u, v = _pixels(n, seed=int(rng.integers(1 << 30)))
        t = rng.uniform(0, 2 * np.pi, n // 3)
        u[n - len(t):] = K[0, 2] + RADIUS * np.cos(t)
        v[n - len(t):] = K[1, 2] + RADIUS * np.sin(t)
        yield u, v


def _reference(u, v, camera_K, dist, radius):
    """main's rule: pixels_to_normalized, then NaN where hypot(u − cx, v − cy) > radius."""
    x, y = camera.pixels_to_normalized(u, v, camera_K, dist)
    if radius is not None:
        out = ~(np.hypot(u - camera_K[0, 2], v - camera_K[1, 2]) <= radius)
        x, y = np.where(out, np.nan, x), np.where(out, np.nan, y)
    return x, y


def _same_bits(a, b):
    """Equal arrays, NaN where the other is NaN, the same sign of every zero."""
    return (np.array_equal(a, b, equal_nan=True)
            and np.array_equal(np.signbit(a[~np.isnan(a)]), np.signbit(b[~np.isnan(b)])))


@pytest.mark.parametrize("radius", [None, RADIUS])
@pytest.mark.parametrize("lens", CAMERA_LENSES)
def test_camera_normalized_is_bit_identical_to_the_separate_steps(lens, radius):
    cam = camera.Camera(K_SKEW, CAMERA_LENSES[lens], valid_radius_px=radius)
    assert (cam._pixel_block is not None) == (lens not in ("thin_prism", "tilted"))
    outside = 0
    for seed in range(3):
        for u, v in _frame_pixels(seed):
            x, y = cam.normalized(u, v)
            xr, yr = _reference(u, v, cam.K, cam.dist, radius)
            assert _same_bits(x, xr) and _same_bits(y, yr), (lens, radius, len(u))
            assert np.array_equal(cam.normalized_rays(np.column_stack([u, v])),
                                  np.column_stack([xr, yr]), equal_nan=True)
            outside += int((~cam.within_valid_radius(u, v)).sum())
    assert (outside > 0) == (radius is not None)


@pytest.mark.parametrize("lens", ["pinhole", "k1k2", "rational", "barrel_k1"])
def test_camera_normalized_without_the_kernel_is_the_numpy_path(monkeypatch, lens):
    cam = camera.Camera(K_SKEW, CAMERA_LENSES[lens], valid_radius_px=RADIUS)
    u, v = _pixels(3000, seed=4)
    x, y = cam.normalized(u, v)
    with monkeypatch.context() as m:
        m.setattr(undistort_native, "load", lambda: None)
        xn, yn = cam.normalized(u, v)
        xr, yr = _reference(u, v, cam.K, cam.dist, RADIUS)      # all numpy
    assert _same_bits(xn, xr) and _same_bits(yn, yr)
    nan = np.isnan(x)
    assert np.array_equal(nan, np.isnan(xn)) and nan.sum() > 100
    assert np.max(np.hypot(x - xn, y - yn)[~nan]) * K[0, 0] <= 1e-9


def test_camera_normalized_shapes_and_a_moved_camera():
    cam = camera.Camera(K, LENSES["rational"], valid_radius_px=RADIUS)
    x, y = cam.normalized(2000.0, 1500.0)                      # a scalar: the numpy path
    assert np.ndim(x) == 0 and x == cam.normalized([2000.0], [1500.0])[0][0]
    u, v = _pixels(60)
    x2, _ = cam.normalized(u.reshape(6, 10), v.reshape(6, 10))
    assert x2.shape == (6, 10) and np.array_equal(x2.ravel(), cam.normalized(u, v)[0], equal_nan=True)
    assert cam.normalized(np.empty(0), np.empty(0))[0].shape == (0,)
    moved = cam.moved(["cx", "k1"], [5.0, 0.01])               # its own lens block, not cam's
    xm, ym = moved.normalized(u, v)
    xr, yr = _reference(u, v, moved.K, moved.dist, RADIUS)
    assert _same_bits(xm, xr) and not np.array_equal(xm, cam.normalized(u, v)[0], equal_nan=True)
    assert not cam._pixel_block.values.flags.writeable


def test_lens_flags_are_gathered_once():
    assert not camera._coefficients([0.0, -0.0, 0.0, 0.0, 0.0]).distorted
    assert camera._coefficients([0.0] * 13 + [1e-9]).distorted
    assert camera._coefficients(LENSES["k1k2"]).rational is False
    cam = camera.Camera(K, LENSES["k1k2"])
    assert cam._lens.distorted and cam._lens.compiled and not cam._lens.symbolic


def test_a_copied_or_pickled_camera_holds_its_own_lens_block():
    """The block's address is taken again by every copy (pickling sends cameras to dask
    workers); a copy outliving its original still reads its own numbers."""
    import copy
    import gc
    import pickle
    u, v = _pixels(60, seed=9)
    cam = camera.Camera(K_SKEW, CAMERA_LENSES["rational"], valid_radius_px=RADIUS)
    expected = cam.normalized(u, v)
    copies = [pickle.loads(pickle.dumps(cam)), copy.deepcopy(cam), copy.copy(cam)]
    for c in copies[:2]:
        assert c._pixel_block.address != cam._pixel_block.address
        assert c._pixel_block.address == c._pixel_block.values.ctypes.data
        assert not c._pixel_block.values.flags.writeable
    del cam
    gc.collect()
    junk = [np.full(camera.undistort_native.NP, 7.0) for _ in range(1000)]   # reuse freed memory
    for c in copies:
        x, y = c.normalized(u, v)
        assert _same_bits(x, expected[0]) and _same_bits(y, expected[1])
    assert len(junk) == 1000
