"""The tracker's C kernel (runtime/tracker_kernel.c) against its numpy reference, bit for bit.

Whole streams go through a Sorter with each backend; every frame's result, the tracker's
tables and the target queue must be identical, including on streams built to hit the rare
paths (ambiguous frames resolved by assignment, a travel-dependent gate, min_hits = 1, a full
table, belt stops and reversals, out-of-range class codes).
"""
import os
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from runtime import native
from runtime.tracker import BeltTracker
from runtime.tracker_config import TrackerConfig
from runtime.pipeline import Sorter
from studies.stream import StreamConfig, frame_inputs, simulate_stream

pytestmark = pytest.mark.skipif(native.load() is None, reason="no C compiler: numpy path only")


def frames_of(sim):
    return [args for args, _ in frame_inputs(sim)]


def tables(tr):
    n = tr.size
    tb = tr.tracks
    return tb.floats[:n].tobytes(), tb.ints[:n].tobytes(), tb.votes[:n].tobytes(), tr.next_id, dict(tr.stats)


def assert_same_run(cal, frames, **kw):
    """Run both backends frame by frame; returns the C sorter (for extra checks)."""
    a = Sorter(cal, backend="numpy", record=True, **kw)
    b = Sorter(cal, backend="c", record=True, **kw)
    assert (a.tracker.backend, b.tracker.backend) == ("numpy", "c")
    for k, f in enumerate(frames):
        ra, rb = a.frame(*f, frame=k), b.frame(*f, frame=k)
        assert ra.det_track.tolist() == rb.det_track.tolist(), k
        assert ra.confirmed == rb.confirmed, k
        if ra.confirmed:
            assert a.tracker.last_confirmed.tobytes() == b.tracker.last_confirmed.tobytes(), k
        assert list(ra.retired) == list(rb.retired), k
        assert ra.expired == rb.expired, k
        assert tables(a.tracker) == tables(b.tracker), k
        if a.queue is not None:
            assert a.queue.Q[:a.queue.size].tobytes() == b.queue.Q[:b.queue.size].tobytes(), k
    assert a.finish() == b.finish()
    assert a.dropped == b.dropped and a.dropped["internal"] == 0
    assert a.tracker.members == b.tracker.members
    return b


def test_default_stream_identical():
    sim = simulate_stream(StreamConfig(lumps=400, seed=11))
    assert_same_run(sim["cal"], frames_of(sim), pick_classes=[1])


def test_crowded_stream_with_ambiguous_frames_identical():
    """Centroid noise of 30 px (≈ 12 mm) and spurious blobs: the assignment path runs."""
    sim = simulate_stream(StreamConfig(lumps=300, seed=4, pixel_sigma_px=30.0,
                                       spurious_per_frame=3.0))
    s = assert_same_run(sim["cal"], frames_of(sim), pick_classes=[1])
    assert s.tracker.stats["ambiguous_frames"] > 30
    assert s.tracker.stats["suppressed"] > 0 and s.tracker.stats["retracted"] > 0


@pytest.mark.parametrize("cfg", [TrackerConfig(scale_rel_sigma=0.02),   # travel-dependent gate
                                 TrackerConfig(min_hits=1),
                                 TrackerConfig(max_tracks=12),
                                 TrackerConfig(n_classes=1)],            # class codes ≥ 1 unknown
                         ids=["travel_gate", "min_hits_1", "full_table", "one_class"])
def test_rare_paths_identical(cfg):
    sim = simulate_stream(StreamConfig(lumps=250, seed=2, spurious_per_frame=1.0,
                                       stop_every_s=6.0, stop_s=2.0, reverse_every_s=4.0,
                                       reverse_mm=80.0))
    s = assert_same_run(sim["cal"], frames_of(sim), pick_classes=[0, 1], tracker_config=cfg)
    if cfg.scale_rel_sigma > 0.01:
        assert not s.tracker._gate_const
    if cfg.max_tracks < 20:
        assert s.tracker.stats["capped"] > 0


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31), n_frames=st.integers(1, 40), start=st.integers(0, 2**32 - 1))
def test_random_clusters_identical(seed, n_frames, start):
    """Detections scattered around a few moving centres (many pairs in one gate), random
    heights, radii and class codes (−3 … 10), encoder steps forward, zero and back, wrapping."""
    rng = np.random.default_rng(seed)
    a = BeltTracker(0.05, (-800.0, 800.0), backend="numpy", record=True)
    b = BeltTracker(0.05, (-800.0, 800.0), backend="c", record=True)
    enc, T = start, 0.0
    centres = rng.uniform([-900, -200], [900, 200], (rng.integers(1, 6), 2))
    for k in range(n_frames):
        step = int(rng.choice([0, 1400, -300, int(rng.integers(0, 3000))]))
        enc = (enc + step) % 2**32
        T += 0.05 * step
        m = int(rng.integers(0, 30))
        c = centres[rng.integers(0, len(centres), m)] + rng.normal(0, 12, (m, 2))
        xy = c + [T, 0.0]
        h = rng.choice([0.0, 20.0, 40.0], m) + rng.normal(0, 3, m)
        r = rng.choice([25.0, 40.0], m) + rng.normal(0, 4, m)
        cls = rng.integers(-3, 11, m)
        keys = list(range(m))
        out_a = a.update(xy, h, r, cls, enc, k, keys)
        out_b = b.update(xy, h, r, cls, enc, k, keys)
        assert out_a[0].tolist() == out_b[0].tolist() and out_a[1] == out_b[1]
        assert list(out_a[2]) == list(out_b[2])
        assert tables(a) == tables(b)
    assert a.flush() == b.flush() and a.members == b.members


def test_strided_and_scalar_inputs():
    """Views with other strides, a scalar height and float class codes are read correctly."""
    a = BeltTracker(0.05, (-800.0, 800.0), backend="numpy")
    b = BeltTracker(0.05, (-800.0, 800.0), backend="c")
    P = np.array([[0.0, 0.0, 9.0, 100.0, -50.0, 9.0], [200.0, 50.0, 9.0, 300.0, 10.0, 9.0]])
    for k in range(4):
        xy = P[:, [0, 1, 3, 4]].reshape(2, 2, 2).transpose(1, 0, 2).reshape(4, 2)[::-1] + [70.0 * k, 0]
        ra = a.update(xy, 20.0, np.full(4, 30.0), np.array([1, 0, 1, 0]), 1400 * k, k)
        rb = b.update(xy, 20.0, np.full(4, 30.0), np.array([1, 0, 1, 0]), 1400 * k, k)
        assert ra[0].tolist() == rb[0].tolist() and tables(a) == tables(b)
    assert b.size == 4
    # (N, 3) points are read as their first two columns, like the numpy path
    xyz = np.c_[xy, np.full(4, 5.0)]
    ra, rb = a.update(xyz, 20.0, np.full(4, 30.0), np.array([1, 0, 1, 0]), 5600, 4), \
        b.update(xyz, 20.0, np.full(4, 30.0), np.array([1, 0, 1, 0]), 5600, 4)
    assert ra[0].tolist() == rb[0].tolist() and tables(a) == tables(b)


def test_many_pairs_in_one_gate():
    """Forty detections on one spot for several frames (pile-up of garbage): more gated pairs
    than the kernel's first buffers hold; it grows them and gives the numpy results."""
    a = BeltTracker(0.05, (-800.0, 800.0), backend="numpy")
    b = BeltTracker(0.05, (-800.0, 800.0), backend="c")
    rng = np.random.default_rng(1)
    start_cap = b.kernel._pair_cap
    for k in range(5):
        xy = rng.normal(0, 2, (40, 2))
        h, r, c = np.full(40, 20.0), np.full(40, 30.0), rng.integers(0, 2, 40)
        ra, rb = a.update(xy, h, r, c, 0, k), b.update(xy, h, r, c, 0, k)
        assert ra[0].tolist() == rb[0].tolist() and ra[1] == rb[1] and tables(a) == tables(b)
    assert b.kernel._pair_cap > start_cap and b.stats["ambiguous_frames"] >= 1


def test_without_a_compiler_the_numpy_path_runs():
    """SORTCAL_NO_JIT: "auto" falls back to numpy; "c" says why it cannot run."""
    code = ("from runtime.tracker import BeltTracker\n"
            "print(BeltTracker(0.05, (0.0, 1.0)).backend)\n"
            "try:\n    BeltTracker(0.05, (0.0, 1.0), backend='c')\n"
            "except RuntimeError as e:\n    print('refused:', e)\n")
    env = dict(os.environ, SORTCAL_NO_JIT="1")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                         check=True, cwd=os.path.dirname(os.path.dirname(__file__))).stdout
    assert out.splitlines()[0] == "numpy"
    assert out.splitlines()[1].startswith("refused: the tracker kernel could not be built")


def test_miss_retest_out_of_view_identical():
    """A short reversal holds a tall lump under the image's upstream edge, inside the footprint's
    outer extent: both backends undo those misses alike (the hypothesis example of
    test_runtime_props)."""
    from tests.test_runtime_props import CAL, TALL_LUMP_CUT_BY_A_REVERSAL, profile_frames
    frames = [(raw, u, v, rp, h, np.ones(len(idx), dtype=int))
              for _, raw, u, v, rp, h, idx, _ in profile_frames(4294907296, 0, TALL_LUMP_CUT_BY_A_REVERSAL)]
    s = assert_same_run(CAL, frames, with_queue=False)
    assert s.tracker.stats["out_of_view"] >= 3
