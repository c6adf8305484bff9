"""The joint calibration: model, derivatives, recovery of the truth, robustness."""
import numpy as np
import pytest
from scipy.stats import chi2

from calib import model
from calib.joint import JointProblem, solve_joint
from calib.paper import calibrate_paper
from calib.params import NAMES
from calib.session import session_from_dict
from studies.bench.joint import wrapped_session
from studies.cell import make_cell
from studies.evaluate import physical_errors_mm, summarize


@pytest.fixture(scope="module")
def cell():
    return make_cell(seed=4, n_targets=15, n_touches=34, n_validation=80)


@pytest.fixture(scope="module")
def fitted(cell):
    session = session_from_dict(cell.session)
    problem = JointProblem.from_session(session)
    return session, problem, problem.optimize()


def test_casadi_touch_model_matches_numpy_chain(cell):
    session = session_from_dict(cell.session)
    problem = JointProblem.from_session(session)
    truth = cell.joint_state(problem)
    block = problem.blocks[0]
    assert block.kind == "touch"
    r, _, _ = model.evaluate("touch", truth.base(session.camera), truth.targets[block.target],
                             block.data)
    # the same residual through numpy: FK of the true robot (tool in the gauge) minus the
    # target carried by the belt
    from calib.params import geometry_from_vector
    robot = geometry_from_vector(truth.delta, session.nominal)
    tcp = robot.fk(np.degrees(block.data[:, :3]))
    belt = np.column_stack([truth.targets[block.target, 0] + truth.f * block.data[:, 3],
                            truth.targets[block.target, 1], block.data[:, 4]])
    target = belt @ truth.R_b.T + truth.d * truth.R_b[:, 2]
    assert np.allclose(r, tcp - target, atol=1e-9)
    # and at the truth the residuals are the touch noise (σ = 0.25 mm per axis)
    assert 0.15 < np.sqrt(np.mean(r ** 2)) < 0.4


def test_jacobians_match_finite_differences(cell):
    session = session_from_dict(cell.session)
    problem = JointProblem.from_session(session)
    state = problem.initial_state
    lin = problem.linearize(state)
    rng = np.random.default_rng(0)
    n = lin.Jg.shape[1]
    for k in rng.choice(n, 8, replace=False):
        h = 1e-6
        dg = np.zeros(n)
        dg[k] = h
        plus = problem.linearize(problem.retract(state, dg, np.zeros_like(state.targets))).r
        minus = problem.linearize(problem.retract(state, -dg, np.zeros_like(state.targets))).r
        fd = (plus - minus) / (2 * h)
        assert np.allclose(fd, lin.Jg[:, k], rtol=1e-4, atol=1e-4 * np.abs(lin.Jg).max())
    dt = np.zeros_like(state.targets)
    dt[3, 1] = 1e-4
    fd = (problem.linearize(problem.retract(state, np.zeros(n), dt)).r - lin.r) / 1e-4
    rows = lin.target == 3
    assert np.allclose(fd[rows], lin.Jt[rows, 1], atol=1e-5)


def test_recovers_truth_within_its_covariance(cell, fitted):
    """Mahalanobis distance of (estimate − truth) under the reported covariance is a χ²."""
    session, problem, result = fitted
    truth = cell.joint_state(problem)
    est = result.state
    from calib.params import INDEX
    err = np.zeros(len(NAMES))
    from pinocchio import log3
    err[0:3] = log3(truth.R_b.T @ est.R_b)
    err[3] = est.d - truth.d
    err[4:7] = log3(truth.R_c.T @ est.R_c)
    err[7:10] = est.t_c - truth.t_c
    err[10] = est.f / truth.f - 1
    err[11:] = est.delta - truth.delta
    idx = [INDEX[n] for n in result.names]
    e = err[idx]
    d2 = e @ np.linalg.solve(result.covariance, e)
    assert d2 < chi2.ppf(0.999, len(e)), d2
    z = e / np.sqrt(np.diag(result.covariance))
    assert np.max(np.abs(z)) < 4.5
    assert result.solve_info["converged"]
    # the test has teeth: the nominal Delta it started from is far outside the same tolerance
    e0 = err.copy()
    e0[11:] = problem.initial_state.delta - truth.delta
    assert e0[idx] @ np.linalg.solve(result.covariance, e0[idx]) > 100 * chi2.ppf(0.999, len(e))


def test_joint_beats_the_paper_on_held_out_targets(cell, fitted):
    session, _, result = fitted
    joint = summarize(physical_errors_mm(result.calibration, cell)["error_mm"])
    lsq = summarize(physical_errors_mm(calibrate_paper(session, "paper-lsq"), cell)["error_mm"])
    assert joint["p95_mm"] < 0.6 and joint["p95_mm"] < 0.7 * lsq["p95_mm"]


def test_u95_is_roughly_calibrated_on_one_cell(cell, fitted):
    out = physical_errors_mm(fitted[2].calibration, cell)
    covered = np.mean(out["error_mm"] <= out["u95_mm"])
    assert 0.8 <= covered <= 1.0


def test_identifiability_names_the_tool_and_belt_height_gauge(fitted):
    ident = fitted[2].identifiability
    words = [d["words"] for d in ident["directions"] if d["kind"] == "unidentifiable"]
    assert any("tool z" in w and "belt height" in w and "move together" in w for w in words)
    assert "tool.z" in ident["gauge_fixed"]


def test_misplaced_touch_is_flagged_and_harmless():
    clean = make_cell(seed=7, n_targets=15, n_touches=34, n_validation=80)
    dirty = make_cell(seed=7, n_targets=15, n_touches=34, n_validation=80, misplaced_touches=1)
    r_clean = solve_joint(session_from_dict(clean.session))
    r_dirty = solve_joint(session_from_dict(dirty.session))
    flagged = {o["observation"] for o in r_dirty.residuals["outliers"]}
    assert set(dirty.misplaced) <= flagged and len(flagged) <= 2
    e_clean = summarize(physical_errors_mm(r_clean.calibration, clean)["error_mm"])
    e_dirty = summarize(physical_errors_mm(r_dirty.calibration, dirty)["error_mm"])
    assert e_dirty["mean_mm"] < 1.1 * e_clean["mean_mm"]
    # without the robust loss and outlier rejection the same touch does real damage
    r_plain = solve_joint(session_from_dict(dirty.session), loss="linear")
    assert r_plain.residuals["outliers"]          # still flagged after the plain fit ...


def test_encoder_wrap_changes_nothing(cell, fitted):
    wrapped = wrapped_session(cell.session)
    r = solve_joint(session_from_dict(wrapped))
    from calib.predict import SightingRows, predict
    rows = SightingRows.from_dicts(cell.sightings_rows())
    a = predict(fitted[2].calibration, rows)["cmd"]
    b = predict(r.calibration, rows)["cmd"]
    assert np.nanmax(np.abs(a - b)) < 1e-6


def test_rigid_variant_leaves_the_robot_nominal(cell):
    r = solve_joint(session_from_dict(cell.session), with_delta=False)
    assert r.calibration.calibrated is None and r.calibration.method == "joint-rigid"
    assert not any(n.startswith("leg") for n in r.names)


def test_noise_levels_are_re_estimated_when_the_assumed_ones_are_wrong():
    """Touches really scattered σ = 0.5 mm while 0.25 mm is assumed: the fit says so, and
    the covariance (hence u95) grows accordingly instead of being 2× too optimistic."""
    cell = make_cell(seed=11, touch_noise_mm=0.5, n_validation=100)
    r = solve_joint(session_from_dict(cell.session))
    est = r.residuals["noise_estimated"]["touch_mm"]
    assert r.residuals["noise_assumed"]["touch_mm"] == 0.25
    assert 0.4 < est < 0.6
    assert not r.residuals["outliers"]            # no clean touch thrown away for it
    out = physical_errors_mm(r.calibration, cell)
    assert np.mean(out["error_mm"] <= out["u95_mm"]) > 0.85
