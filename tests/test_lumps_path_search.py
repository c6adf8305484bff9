"""The contact path's dynamic programme (perception.lumps.path_search): the compiled kernel
gives the numpy path's columns bit for bit, ties included, and the numpy path is the old
one's (a best path by brute force on small tables)."""
from __future__ import annotations

import itertools

import numpy as np
import pytest

from perception.lumps import path_search


def _tables(seed: int):
    rng = np.random.default_rng(seed)
    for t, m, k in ((3, 5, 1), (12, 9, 2), (85, 81, 2), (40, 33, 3)):
        start = np.zeros(m, bool)
        start[m // 2 - 1:m // 2 + 2] = True
        yield rng.normal(size=(t, m)), start, k, 0.3             # continuous costs
        yield rng.integers(-2, 2, (t, m)).astype(float), start, k, 0.5   # many ties
        yield np.zeros((t, m)), start, k, 0.0                     # all tied


def test_kernel_equals_the_numpy_path():
    kernel = path_search._kernel()
    if kernel is None:
        pytest.skip("no compiled code here (gcc missing or SORTCAL_NO_JIT)")
    for seed in range(3):
        for cost, start, k, bend in _tables(seed):
            want = path_search.best_path_numpy(cost, start, k, bend)
            np.testing.assert_array_equal(kernel(cost, start, k, bend), want)
            np.testing.assert_array_equal(path_search.best_path(cost, start, k, bend), want)


def test_numpy_path_is_a_least_cost_path():
    rng = np.random.default_rng(7)
    t, m, k, bend = 5, 6, 1, 0.3
    start = np.array([False, True, True, False, False, False])
    for _ in range(5):
        cost = rng.normal(size=(t, m))
        path = path_search.best_path_numpy(cost, start, k, bend)

        def total(p, cost=cost):
            return cost[np.arange(t), p].sum() + bend * np.abs(np.diff(p)).sum()
        paths = [p for p in itertools.product(range(m), repeat=t)
                 if start[p[0]] and start[p[-1]] and max(abs(np.diff(p))) <= k]
        assert np.isclose(total(path), min(total(np.array(p)) for p in paths))
        assert start[path[0]] and start[path[-1]] and np.abs(np.diff(path)).max() <= k
