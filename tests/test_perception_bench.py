"""Full-size benchmarks of the perception goals (slow: run with `pytest -m slow`)."""
import pytest

pytestmark = pytest.mark.slow


def test_charuco_15_full_size_views_focal_within_0_2_percent():
    from studies.bench.perception import bench_charuco
    result = bench_charuco(views=15, runs=2)
    assert result["worst_focal_error_pct"] <= 0.2


def test_centroid_goal_on_30_frames():
    from studies.bench.perception import bench_centroid
    result = bench_centroid(frames=30)
    assert result["error_px_max"] <= 0.3 and result["cut_reported_complete"] == 0


def test_frame_time_goal():
    # CPU time of the (single-threaded) work per frame: the wall-clock median also counts the
    # time other jobs on a shared machine hold the core (see docs/bench-perception.md)
    from studies.bench.perception import bench_fps
    result = bench_fps(frames=10, repeats=3)
    assert result["cpu_median_ms"] <= 44.0
