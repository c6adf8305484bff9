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


def test_belt_goals_that_are_met():
    # issue 13: lumps found, false lumps, touching pairs split, plain lumps' centroids, and
    # the centroid p95 over all complete lumps on the default and uneven belts. On the dark
    # belt the centroid goal is missed for veined and touching lumps (docs/bench-perception.md):
    # not asserted here; the frame-time goal with touching pairs is missed too.
    from studies.bench.perception import bench_belt
    result = bench_belt(frames=10)
    for name in ("default", "uneven", "dark"):
        r = result[name]
        assert r["found_fraction"] >= 0.99 and r["false_lumps"] == 0
        assert r["split_fraction"] >= 0.95
        assert r["plain_p95_px"] <= 0.3
    for name in ("default", "uneven"):
        assert result[name]["complete_p95_px"] <= 0.3


def test_classifier_goals():
    from studies.bench.perception import bench_classifier
    result = bench_classifier(frames=10, folds=5)
    assert result["kfold"]["accuracy"] >= 0.90
    assert result["belt_regions_unknown"] >= 0.95
