"""Guided commissioning: the advice (docs/spec.md §11), the design, the operator loop, the CLI."""
from __future__ import annotations

import copy
import json
import subprocess
import sys

import numpy as np
import pytest

from calib.session import session_from_dict

SPEC_KEYS = {"format", "status", "worst_u95_mm", "expected_worst_u95_mm", "tolerance_mm",
             "place", "touch_x_belt_mm", "why"}


@pytest.fixture(scope="module")
def cell():
    from studies.cell import make_cell
    return make_cell(seed=5)


def _empty(cell) -> dict:
    doc = copy.deepcopy(cell.session)
    doc["observations"] = []
    return doc


def test_advice_from_an_empty_session_follows_spec_11(cell, tmp_path):
    path = tmp_path / "empty.json"
    path.write_text(json.dumps(_empty(cell)))
    p = subprocess.run([sys.executable, "-m", "calib.cli", "commission", "next", str(path),
                        "--json", "--heights", "0,150"], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    doc = json.loads(p.stdout)
    assert set(doc) == SPEC_KEYS | {"sight_x_belt_mm"}     # the default asks for 3 sightings
    assert len(doc["sight_x_belt_mm"]) == 3
    assert doc["format"] == "sortcal-advice/1" and doc["status"] == "continue"
    assert doc["worst_u95_mm"] is None                     # nothing to fit yet
    assert doc["place"]["height_mm"] in (0.0, 150.0)       # only the blocks given
    assert 0.0 <= doc["place"]["y_belt_mm"] <= 400.0       # across the belt, inside the margins
    xs = doc["touch_x_belt_mm"]
    assert len(xs) >= 2 and xs == sorted(xs)               # the first step touches twice
    x_camera = -1500.0                                      # docs/spec.md §7 layout: camera upstream
    assert min(xs) > x_camera + 500


def _cli(args, capsys):
    from calib.cli import main
    code = main(args)
    return code, capsys.readouterr().err


def test_cli_refuses_bad_input_with_exit_2_and_bad_geometry_with_3(cell, tmp_path, capsys):
    path = tmp_path / "s.json"
    path.write_text(json.dumps(_empty(cell)))
    for args in (["--heights", "0,abc"], ["--heights", "-5"], ["--tolerance", "0"]):
        code, err = _cli(["commission", "next", str(path), *args], capsys)
        assert code == 2 and "error" in err, (args, err)
    bad = _empty(cell)
    bad["layout"] = {"belt_z_mm": "low"}
    path.write_text(json.dumps(bad))
    code, err = _cli(["commission", "next", str(path)], capsys)
    assert code == 2 and "layout.belt_z_mm" in err
    far = _empty(cell)
    far["layout"] = {"belt_z_mm": -3000}                   # the robot reaches no part of it
    path.write_text(json.dumps(far))
    code, err = _cli(["commission", "next", str(path)], capsys)
    assert code == 3 and "no part of the belt" in err


def test_fitted_session_done_at_a_loose_tolerance_and_continues_at_a_tight_one(cell):
    from calib.commission.advice import advise
    s = session_from_dict(cell.session)
    tight = advise(s, tolerance_mm=0.05)
    # 0.05 mm is under what the lumps' own sightings allow (round 12): still a step, and the
    # figure the cell can reach
    assert tight.status == "cannot_reach" and tight.basis.fitted and tight.place is not None
    assert 0.05 < tight.reachable_u95_mm < tight.worst_u95_mm
    assert tight.expected_worst_u95_mm < tight.worst_u95_mm
    # loose enough for the bound at the assumed noise too (this fit re-estimates it finer)
    loose = advise(s, tolerance_mm=1.5 * tight.worst_u95_mm)
    doc = loose.document()
    assert doc["status"] == "done" and "place" not in doc and "touch_x_belt_mm" not in doc
    assert doc["worst_u95_mm"] == pytest.approx(tight.worst_u95_mm, abs=1e-3)


def test_expected_bound_is_the_rank_updated_map(cell):
    """The expected worst bound is the map under the covariance after the step's information."""
    from calib.commission.advice import fit_basis
    from calib.commission.design import Layout, candidate_steps, choose_step, workspace_map
    from calib.uncertainty.nextbest import rank_update
    basis = fit_basis(session_from_dict(cell.session))
    wmap = workspace_map(basis, Layout())
    steps = candidate_steps(basis, wmap, Layout())
    k, after = choose_step(wmap, steps, basis.Sigma)
    assert after == pytest.approx(wmap.bound(rank_update(basis.Sigma, steps.U[k])).max(), rel=2e-3)
    # the score: no step of the same touch count gives a lower worst + mean over the map
    def score(j):
        u = wmap.row_bound(rank_update(basis.Sigma, steps.U[j]))
        return u.max() + u.mean()
    best = score(k)
    same = np.flatnonzero(steps.n_touches == steps.n_touches[k])
    rng = np.random.default_rng(0)
    for j in rng.choice(same, 25, replace=False):
        assert score(j) >= best * (1 - 2e-3)
    # minimax on request: no step of the same touch count gives a lower worst bound
    k, after = choose_step(wmap, steps, basis.Sigma, score="worst")
    same = np.flatnonzero(steps.n_touches == steps.n_touches[k])
    for j in rng.choice(same, 25, replace=False):
        assert wmap.bound(rank_update(basis.Sigma, steps.U[j])).max() >= after * (1 - 2e-3)
    assert np.all(np.diff(steps.touch_x_mm[k][np.isfinite(steps.touch_x_mm[k])]) > 0)
    assert np.nanmin(steps.touch_x_mm) > steps.x_seen_mm      # downstream of the sighting


def test_operator_loop_from_an_empty_session_end_to_end():
    """A few steps of the simulated operator following the advice on a virtual cell: the
    session becomes fittable, the bound falls, and the held-out error (truth) is within it."""
    from studies.bench.commission import run_advice
    history = run_advice(11, max_touches=10, tolerances=[0.3], heights=[0, 150])
    assert history[0]["touches"] == 0 and history[0]["worst_u95_mm"] is None
    fitted = [r for r in history if r["worst_u95_mm"] is not None]
    assert fitted, "the session never became fittable"
    last = history[-1]
    assert last["touches"] >= 10
    assert fitted[-1]["worst_u95_mm"] < fitted[0]["worst_u95_mm"]
    assert last["heldout_p95_mm"] < 1.0
    assert last["heldout_max_mm"] <= last["worst_u95_mm"]


@pytest.fixture(scope="module")
def commission_benchmark(tmp_path_factory):
    """Issue 16's benchmark on 25 default cells (long: 10–30 min on 2 cores)."""
    from studies.bench.commission import main
    out = tmp_path_factory.mktemp("bench") / "bench.json"
    assert main(["--seeds", "25", "--workers", "2", "--json", str(out)]) == 0
    return json.loads(out.read_text())["summary"]


@pytest.mark.slow
def test_benchmark_done_is_honest_and_advice_beats_random(commission_benchmark):
    s = commission_benchmark
    assert s["advice"]["done"]["0.6"]["share_heldout_max_within"] >= 0.9
    assert s["advice"]["touches_to_goal_median"] < s["random"]["touches_to_goal_median"]
    assert s["advice"]["at_40_touches"]["cells_max_over_goal"] <= \
        s["random"]["at_40_touches"]["cells_max_over_goal"]


@pytest.mark.slow
def test_benchmark_median_touches_to_goal_at_most_20(commission_benchmark):
    assert commission_benchmark["advice"]["touches_to_goal_median"] <= 20


def test_layout_and_virtual_cell_agree():
    """The docs/spec.md §7 layout lives in calib.layout; the virtual cell takes its defaults from there,
    and a cell without errors is exactly the nominal cell the design assumes."""
    from dataclasses import fields

    from calib.commission.design import nominal_calibration
    from calib.layout import GAUGE_BLOCKS_MM, Layout
    from studies.cell import CellConfig, make_cell
    lay, cfg = Layout(), CellConfig()
    same = {"edge_margin_mm": "target_margin_mm",
            "encoder_mm_per_count": "encoder_scale_mm_per_count"}
    cell_errors = {"belt_yaw_deg", "belt_pitch_deg", "belt_roll_deg"}   # the default cell's small
    for f in fields(Layout):                                            # turns of its belt
        if f.name not in cell_errors:
            assert getattr(cfg, same.get(f.name, f.name)) == getattr(lay, f.name), f.name
    assert set(cfg.touch_heights_mm) == set(GAUGE_BLOCKS_MM)
    exact = make_cell(seed=1, belt_yaw_deg=0, belt_pitch_deg=0, belt_roll_deg=0,
                      camera_position_sigma_mm=0, camera_rotation_sigma_deg=0,
                      delta_error_scale=0, encoder_scale_spread=0, n_targets=4, n_touches=6,
                      n_validation=5)
    cal = nominal_calibration(session_from_dict(exact.session), lay)
    np.testing.assert_allclose(cal.belt_to_robot, exact.belt_to_robot, atol=1e-9)
    np.testing.assert_allclose(cal.camera_to_belt, exact.camera_to_belt, atol=1e-9)
    assert cal.encoder_scale_mm_per_count == exact.encoder_scale_mm_per_count


@pytest.mark.parametrize("turns", [dict(belt_yaw_deg=180.0), dict(belt_yaw_deg=90.0),
                                   dict(belt_yaw_deg=30.0, belt_pitch_deg=5.0, belt_roll_deg=4.0),
                                   dict(camera_roll_deg=90.0, belt_center_y_mm=-150.0)])
def test_a_layout_with_the_cells_turns_is_that_cell(turns):
    """A layout that says how the belt runs (yaw, pitch, roll) and how the camera is turned
    gives the design the cell as it is: before, the nominal cell always ran along robot x,
    so on a belt running backwards every advised place lay off the belt (y 200 mm on a belt
    spanning −453…47 mm) and its sightings outside the camera's view."""
    from calib.commission.design import nominal_calibration
    from calib.layout import Layout
    from studies.cell import make_cell
    exact = make_cell(seed=1, camera_position_sigma_mm=0, camera_rotation_sigma_deg=0,
                      delta_error_scale=0, encoder_scale_spread=0, n_targets=4, n_touches=6,
                      n_validation=5, **{"belt_yaw_deg": 0.0, "belt_pitch_deg": 0.0,
                                         "belt_roll_deg": 0.0, **turns})
    lay = Layout(**turns)
    cal = nominal_calibration(session_from_dict(exact.session), lay)
    np.testing.assert_allclose(cal.belt_to_robot, exact.belt_to_robot, atol=1e-9)
    np.testing.assert_allclose(cal.camera_to_belt, exact.camera_to_belt, atol=1e-9)
    # the belt's y range is the same strip of the robot's world in any belt frame
    lo, hi = lay.y_range(exact.belt_to_robot)
    centre = (np.array([0.0, lay.belt_center_y_mm, lay.belt_z_mm]) - exact.belt_to_robot[:3, 3]
              ) @ exact.belt_to_robot[:3, :3]
    assert (lo, hi) == pytest.approx((centre[1] - 200.0, centre[1] + 200.0))
    flipped = exact.belt_to_robot @ np.diag([1.0, -1.0, -1.0, 1.0])   # y and z turned over
    assert lay.y_range(flipped) == pytest.approx((-hi, -lo))


def test_expected_information_over_the_view_is_exact_when_its_rank_allows():
    """sighting="view": a step's information averaged over three sighting places, factored
    back to U (K,n,r); exact when the average's rank fits in r."""
    from calib.commission.design import _expected_factor
    rng = np.random.default_rng(1)
    Us = [rng.normal(size=(4, 6, 1)) for _ in range(3)]          # rank 1 each → rank 3 ≤ 1 + 2
    ws = rng.uniform(0.1, 1.0, size=(3, 4))
    U = _expected_factor(Us, ws)
    want = sum(w[:, None, None] * (u @ np.swapaxes(u, 1, 2)) for u, w in zip(Us, ws, strict=True))
    np.testing.assert_allclose(U @ np.swapaxes(U, 1, 2), want, atol=1e-10)


# --- several sightings per target (docs/spec.md §11 sight_x_belt_mm) ---------------------
def test_advice_spreads_several_sightings_over_the_view_and_one_keeps_spec_11(cell, tmp_path):
    from calib.commission.advice import advise
    from calib.commission.design import Layout, nominal_calibration
    from calib.errors import InputError
    empty = session_from_dict(_empty(cell))
    one = advise(empty, sightings=1).document()
    assert set(one) == SPEC_KEYS                           # old readers see the shared keys only
    doc = advise(empty, sightings=3).document()
    assert set(doc) == SPEC_KEYS | {"sight_x_belt_mm"}
    sx, tx = doc["sight_x_belt_mm"], doc["touch_x_belt_mm"]
    assert len(sx) == 3 and sx == sorted(sx) and sx[-1] - sx[0] >= 400.0   # across the view
    assert max(sx) < min(tx)                                # sighted before it is touched
    cal = nominal_calibration(empty, Layout())             # the layout's camera sees them all
    y, h = doc["place"]["y_belt_mm"], doc["place"]["height_mm"]
    pts = np.array([[x, y, h] for x in sx])
    C = np.asarray(cal.camera_to_belt)
    uv = cal.camera.project((pts - C[:3, 3]) @ C[:3, :3])
    assert np.all(cal.camera.in_image(uv, 40.0))
    for bad in (0, 10, 2.5, True):
        with pytest.raises(InputError, match="sightings"):
            advise(empty, sightings=bad)
    path = tmp_path / "empty.json"
    path.write_text(json.dumps(_empty(cell)))
    p = subprocess.run([sys.executable, "-m", "calib.cli", "commission", "next", str(path),
                        "--sightings", "0"], capture_output=True, text=True)
    assert p.returncode == 2 and "sightings" in p.stderr and "Traceback" not in p.stderr
    p = subprocess.run([sys.executable, "-m", "calib.cli", "commission", "next", str(path),
                        "--sightings", "3"], capture_output=True, text=True)
    assert p.returncode == 0 and "record a sighting when it is at belt x" in p.stdout


def test_more_sightings_only_add_information(cell):
    """Three sightings spread over the view are the two at its ends plus one between: each
    step's information with three is at least that with two (Loewner order), and more."""
    from calib.commission.advice import fit_basis
    from calib.commission.design import Layout, candidate_steps, workspace_map
    basis = fit_basis(session_from_dict(cell.session))
    wmap = workspace_map(basis, Layout())
    one = candidate_steps(basis, wmap, Layout(), touches=(1,))
    two = candidate_steps(basis, wmap, Layout(), touches=(1,), sightings=2)
    three = candidate_steps(basis, wmap, Layout(), touches=(1,), sightings=3)
    assert one.sight_x_mm is None and three.sight_x_mm.shape == (len(three.U), 3)
    np.testing.assert_allclose(three.sight_x_mm[:, [0, 2]], two.sight_x_mm)
    np.testing.assert_allclose(three.sight_x_mm[:, 1], three.x_seen_mm, atol=20.0)
    np.testing.assert_array_equal(one.touch_x_mm, three.touch_x_mm)
    info = [st.U @ np.swapaxes(st.U, 1, 2) for st in (two, three)]
    lam = np.linalg.eigvalsh(info[1] - info[0])
    scale = np.linalg.eigvalsh(info[0])[:, -1]
    assert np.all(lam[:, 0] >= -1e-6 * scale)
    assert np.all(lam[:, -1] > 1e-3 * scale)               # and the third adds some


def test_correlated_whitening_whitens_the_correlated_errors():
    from calib.commission.design import _correlated_whitening
    W = _correlated_whitening(3, 2, 0.6)
    R = np.kron(0.4 * np.eye(3) + 0.6 * np.ones((3, 3)), np.eye(2))
    np.testing.assert_allclose(W @ R @ W.T, np.eye(6), atol=1e-12)


def test_operator_records_the_advised_sightings_and_the_reader_takes_them(cell):
    from studies.operator import Operator
    op = Operator(cell, seed=2, pixel_correlation=0.5)
    sx = [-1750.0, -1500.0, -1250.0]
    assert op.step(200.0, 50.0, [0.0, 300.0], sx) == 2
    obs = op.doc["observations"]
    sights = [o for o in obs if o["type"] == "sight"]
    assert [o["type"] for o in obs] == ["sight"] * 3 + ["touch"] * 2
    enc = np.array([o["encoder"] for o in obs], np.int64)
    f = cell.encoder_scale_mm_per_count
    assert np.all(np.diff(enc) > 0)                        # the belt only moves downstream
    assert np.all(np.abs(np.diff(enc[:3]) * f - 250.0) <= 40.0 + f)   # ±20 mm each
    u = [o["pixel"][0] for o in sights]
    assert u == sorted(u) and u[-1] - u[0] > 1500          # camera x along the belt
    s = session_from_dict(op.doc)
    assert len(s.sightings) == 3 and set(s.sightings.target.tolist()) == {0}
    assert not s.duplicates
    with pytest.raises(ValueError, match="pixel_correlation"):
        Operator(cell, pixel_correlation=1.0)


def test_operator_loop_with_three_sightings_per_target_end_to_end():
    """The loop with the advice asking for three sightings per target: each target gets them,
    the joint fit uses them, and the held-out error (truth) is within the bound."""
    from studies.bench.commission import run_advice
    history = run_advice(11, max_touches=8, tolerances=[0.3], heights=[0, 150],
                         design={"sightings": 3})
    steps = [r["step"] for r in history if "step" in r]
    assert all(len(st["sight_x_belt_mm"]) == 3 for st in steps)
    fitted = [r for r in history if r["worst_u95_mm"] is not None]
    assert fitted and fitted[-1]["worst_u95_mm"] < fitted[0]["worst_u95_mm"]
    assert history[-1]["heldout_max_mm"] <= history[-1]["worst_u95_mm"]
