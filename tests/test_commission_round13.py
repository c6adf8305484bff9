"""`done` holds for a batch of lumps (docs/benchmarks.md, commission17): the worst point's 95 %
bound holds one grasp at a time; the largest error of many lumps, which share one calibration
error and have each their own sighting error, goes past it."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from calib.commission.design import WorkspaceMap, trapezoid_shares
from calib.propagate import radius95


def _map(J, Cs) -> WorkspaceMap:
    return WorkspaceMap(None, np.arange(len(J)), J, Cs, np.zeros(len(J)))


def test_the_batch_bound_of_independent_sightings_is_their_largest_of_200():
    """Σ = 0: 200 independent isotropic 3-D errors of σ 0.1 mm; the 95 % point of their largest
    solves F_χ²₃(r²/σ²)²⁰⁰ = 0.95 (r = 0.437 mm; one lump's u95 is 0.280)."""
    from calib import chi2
    M, sigma = 500, 0.1
    wmap = _map(np.zeros((M, 3, 4)), np.repeat((sigma ** 2 * np.eye(3))[None], M, axis=0))
    exact = sigma * np.sqrt(chi2.ppf(0.95 ** (1 / 200), 3))
    assert wmap.batch_bound(np.zeros((4, 4)), lumps=200, confidence=0.95) == pytest.approx(exact, rel=0.03)
    assert exact > 1.5 * radius95(wmap.Cs[:1])[0]


def test_an_error_shared_by_every_lump_is_bounded_as_one():
    """One calibration error common to all lumps (J the same on every row), no sighting noise:
    the largest of 200 is that one error, so the batch bound is the pointwise u95."""
    rng = np.random.default_rng(3)
    J1 = rng.normal(size=(3, 5))
    M = 300
    wmap = _map(np.repeat(J1[None], M, axis=0), np.zeros((M, 3, 3)))
    Sigma = 0.01 * np.eye(5)
    pointwise = radius95((J1 @ Sigma @ J1.T)[None])[0]
    assert wmap.batch_bound(Sigma, confidence=0.95) == pytest.approx(pointwise, rel=0.05)


def test_trapezoid_shares_of_the_heights_and_the_view():
    assert trapezoid_shares([0.0, 75.0, 150.0]) == pytest.approx([0.25, 0.5, 0.25])
    assert trapezoid_shares([280.0, -280.0, 0.0]) == pytest.approx([0.25, 0.25, 0.5])
    assert trapezoid_shares([5.0]) == pytest.approx([1.0])


def test_the_large_delta_is_not_done_where_its_200_lumps_would_pass_the_tolerance():
    """The guided large Delta (field cell, seed 0) at 34 touches: the worst point's bound is
    0.547 mm ≤ 0.6 and the old rule said done — but its 200 held-out lumps reached 0.768 mm
    (a Monte Carlo of that design: the largest of 200 within 0.6 mm on only 80 % of draws).
    The batch bound says the same, and `done` is not said."""
    from calib.commission.advice import _batch_over, _lucky_noise, fit_basis
    from calib.commission.design import Layout, workspace_map
    from calib.session import session_from_dict
    path = Path(__file__).parent / "data" / "commission" / "large_delta_done_34_touches.json"
    session = session_from_dict(json.loads(path.read_text()), str(path))
    basis = fit_basis(session)
    wmap = workspace_map(basis, Layout.from_session(session))
    worst = float(wmap.u95_mm.max())
    assert worst <= 0.6 and _lucky_noise(basis, wmap, worst, 0.6) is None   # the old `done`
    words = _batch_over(basis, wmap, 0.6)
    assert words is not None and "200 lumps" in words


def test_an_operator_with_its_own_noise_stream_keeps_the_places():
    """The Monte Carlo of one design (studies.bench.commission_mc): same seed, another noise
    seed — the same targets, heights and belt runs, other pixels and touches; with noise_scale
    0 the noise seed no longer matters."""
    from studies.cell import make_cell
    from studies.operator import Operator
    cell = make_cell(seed=0)

    def observed(noise_seed, scale=1.0):
        op = Operator(cell, 0, noise_seed=noise_seed, noise_scale=scale)
        op.step(150.0, 50.0, [300.0, 600.0], [-1700.0, -1500.0, -1300.0])
        return op.doc["observations"]

    a, b = observed(1), observed(2)
    assert len(a) == 5 and [(o["target"], o["height"], o["encoder"]) for o in a] == \
        [(o["target"], o["height"], o["encoder"]) for o in b]
    assert a[0]["pixel"] != b[0]["pixel"] and a[-1]["tcp"] != b[-1]["tcp"]
    assert observed(3, 0.0) == observed(4, 0.0)


def test_a_sighting_covariance_left_indefinite_by_rounding_still_has_a_root():
    """A pixel's covariance is rank 2 in 3-D; rounded a hair below zero, Cholesky fails and the
    batch bound must not."""
    from calib.commission.design import _roots
    v = np.array([1.0, 2.0, 2.0]) / 3.0
    C = (np.eye(3) - np.outer(v, v) - 1e-9 * np.outer(v, v))[None]     # eigenvalues 1, 1, −1e-9
    L = _roots(C)
    assert np.all(np.isfinite(L)) and np.allclose(L @ L.transpose(0, 2, 1), C, atol=1e-8)
