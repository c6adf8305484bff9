"""The slip watch's compiled travel error (runtime/slip_kernel.c) against its numpy path:
the same error, rows and parallax samples bit for bit, on random frames of lumps and their
detections shifted by a slip (with spurious blobs, ties, frames with no pairs); the running
parallax median against np.median."""
import numpy as np
import pytest

from runtime import slip, slip_native

kernel = slip_native.load()
needs_kernel = pytest.mark.skipif(kernel is None, reason="no compiled code (gcc, SORTCAL_NO_JIT)")


def frame(rng, n, m, shift):
    pred = np.column_stack([rng.uniform(-900, 0, n), rng.uniform(0, 400, n)])
    hr = np.column_stack([rng.uniform(5, 100, n), rng.uniform(20, 90, n)])
    moved = rng.choice([0.0, 5.0, 50.0, 71.0], n)
    pick = rng.integers(0, n, m)
    det = pred[pick] + [shift, 0.0] + rng.normal(0, [1.5, 1.0], (m, 2))
    det_hr = hr[pick] * rng.uniform(0.8, 1.2, (m, 2))
    spurious = rng.random(m) < 0.2
    det[spurious] = np.column_stack([rng.uniform(-900, 0, spurious.sum()),
                                     rng.uniform(0, 400, spurious.sum())])
    if m > 3:
        det[1], det_hr[1] = det[0], det_hr[0]          # a blob twice: errors that tie
    return pred, moved, hr, det, det_hr


@needs_kernel
def test_the_kernel_is_the_numpy_path_bit_for_bit():
    rng = np.random.default_rng(7)
    tol = (np.array([15.0, 12.0]), np.array([0.3, 0.25]))
    found = 0
    for _ in range(400):
        n, m = int(rng.integers(1, 60)), int(rng.integers(1, 70))
        args = frame(rng, n, m, float(rng.choice([0.0, 12.0, 23.4, -40.0])))
        search, parallax = float(rng.choice([60.0, 86.0])), float(rng.choice([0.0, 4.4e-4]))
        for min_pairs in (1, 2):
            a = slip.travel_error(*args, search, *tol, parallax, min_pairs)
            b = slip.travel_error_numpy(*args, search, *tol, parallax, min_pairs)
            assert (a[0] is None) == (b[0] is None)
            assert a[0] is None or a[0] == b[0]
            assert a[1].dtype == b[1].dtype and np.array_equal(a[1], b[1])
            assert np.array_equal(a[2], b[2])
            found += a[0] is not None
    assert found > 200                                   # most frames measured something


def test_the_parallax_median_is_numpys():
    """The slip watch's running parallax median (``slip.median``, without np.median's checks)
    is np.median's bit for bit: odd and even counts, ties."""
    rng = np.random.default_rng(11)
    for n in range(1, 520):
        a = rng.normal(4.4e-4, 1e-4, n)
        if n % 3 == 0:
            a[: n // 2] = a[-1]
        assert slip.median(a) == float(np.median(a))
    assert np.isnan(slip.median(np.array([1.0, np.nan, 2.0])))
