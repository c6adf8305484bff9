"""Trust in the joint fit: gross encoder errors, non-convergence, impossible geometry,
unidentified directions, duplicated sightings (issue 11)."""
import copy

import numpy as np
import pytest

from calib.joint import solve_joint
from calib.session import session_from_dict
from studies.cell import make_cell
from studies.evaluate import physical_errors_mm

CORRUPTIONS = {"small int": lambda e: 1000, "large int": lambda e: 2 ** 32 - 5,
               "sign flip": lambda e: 2 ** 32 - e}


def _mean_error(result, cell):
    return float(np.nanmean(physical_errors_mm(result.calibration, cell)["error_mm"]))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_one_corrupted_encoder_reading_is_flagged_and_harmless(seed):
    cell = make_cell(seed=seed, n_validation=80)
    clean = _mean_error(solve_joint(session_from_dict(cell.session)), cell)
    obs = cell.session["observations"]
    for kind in ("touch", "sight"):
        i = [k for k, o in enumerate(obs) if o["type"] == kind][3]
        oracle_doc = copy.deepcopy(cell.session)       # the reading simply left out
        del oracle_doc["observations"][i]
        oracle = _mean_error(solve_joint(session_from_dict(oracle_doc)), cell)
        for name, corrupt in CORRUPTIONS.items():
            doc = copy.deepcopy(cell.session)
            doc["observations"][i]["encoder"] = corrupt(obs[i]["encoder"])
            r = solve_joint(session_from_dict(doc))
            flagged = {o["observation"] for o in r.residuals["outliers"]}
            assert i in flagged and len(flagged) <= 3, (kind, name, flagged)
            assert i in {o["observation"] for o in r.residuals["encoder_screen"]}
            err = _mean_error(r, cell)
            # within 10 % of the clean fit, or as good as the session without that reading
            # (leaving one observation out can cost more than 10 % on a small cell)
            assert err <= 1.10 * clean or err <= 1.02 * oracle, (kind, name, err, clean, oracle)


def test_clean_sessions_are_not_screened():
    for seed in range(3):
        cell = make_cell(seed=seed, n_validation=10)
        r = solve_joint(session_from_dict(cell.session))
        assert "encoder_screen" not in r.residuals


# --- exit 3: not converged, impossible, not identified ------------------------------------------
def _run(argv, capsys):
    from calib.cli import main
    code = main(argv)
    out = capsys.readouterr()
    return code, out.out, out.err


def test_collinear_targets_exit_3_and_name_the_free_directions(tmp_path, capsys):
    import json
    cell = make_cell(seed=1, belt_width_mm=101.0, target_margin_mm=50.0, touch_heights_mm=(0.0,))
    path = tmp_path / "session.json"
    path.write_text(json.dumps(cell.session))
    out = tmp_path / "cal.json"
    code, _, err = _run(["calibrate", str(path), "-o", str(out)], capsys)
    assert code == 3
    assert "belt roll" in err and "not identified by the data" in err
    assert not out.exists()
    # and the same session's result is really wrong (the check has teeth)
    r = solve_joint(session_from_dict(cell.session))
    assert np.nanmax(physical_errors_mm(r.calibration, cell)["error_mm"]) > 1.5


def test_impossible_geometry_is_named():
    from dataclasses import replace

    from calib.verdict import assess
    cell = make_cell(seed=0, n_validation=5)
    cal = solve_joint(session_from_dict(cell.session)).calibration
    assert assess(cal).trusted
    C = cal.camera_to_belt.copy()
    C[2, 3] = -100.0                                   # camera below the belt
    C[:3, :3] = np.diag([1.0, -1.0, -1.0]) @ C[:3, :3]  # and looking up
    bad = replace(cal, camera_to_belt=C, encoder_scale_mm_per_count=-2e-7,
                  calibrated=cal.calibrated.replace(upper_arm=np.array([400.0, -1.0, 400.0])))
    words = " ".join(assess(bad).problems)
    for w in ("below", "looks away", "encoder scale", "upper arm of leg(s) 2"):
        assert w in words, w


def test_not_converged_is_a_problem():
    from dataclasses import replace

    from calib.verdict import assess
    cell = make_cell(seed=0, n_validation=5)
    cal = solve_joint(session_from_dict(cell.session)).calibration
    extra = dict(cal.extra, solver=dict(cal.extra["solver"], converged=False,
                                        message="the maximum number of iterations was reached"))
    v = assess(replace(cal, extra=extra))
    assert not v.trusted and "did not converge" in v.problems[0]


# --- duplicated observations ---------------------------------------------------------------------
def _coverage(result, cell):
    out = physical_errors_mm(result.calibration, cell)
    return float(np.mean(out["error_mm"] <= out["u95_mm"]))


def test_duplicated_sightings_are_counted_once():
    """Every sighting twice collapsed the pixel noise to 1e-10 px and u95 coverage to 49–70 %:
    exact duplicates now weigh 1/k each, so the fit is the clean one."""
    cell = make_cell(seed=1, n_validation=200)
    clean = solve_joint(session_from_dict(cell.session))
    doc = copy.deepcopy(cell.session)
    doc["observations"] += [o for o in doc["observations"] if o["type"] == "sight"]
    dup = solve_joint(session_from_dict(doc))
    assert dup.residuals["noise_estimated"]["pixel_px"] == pytest.approx(0.3)
    assert _coverage(dup, cell) == pytest.approx(_coverage(clean, cell), abs=0.01)
    assert _coverage(dup, cell) >= 0.9
    # the same covariance, to the solver's tolerance (the iterations take another path)
    sd_dup, sd_clean = np.sqrt(np.diag(dup.covariance)), np.sqrt(np.diag(clean.covariance))
    assert np.max(np.abs(sd_dup / sd_clean - 1)) < 1e-4


def _with_shifted_copies(doc, du):
    doc = copy.deepcopy(doc)
    copies = []
    for o in doc["observations"]:
        if o["type"] == "sight":
            c = copy.deepcopy(o)
            c["pixel"] = [c["pixel"][0] + du, c["pixel"][1]]
            copies.append(c)
    doc["observations"] += copies
    return doc


def test_copies_that_were_rounded_differently_are_counted_once():
    cell = make_cell(seed=1, n_validation=200)
    clean = solve_joint(session_from_dict(cell.session))
    r = solve_joint(session_from_dict(_with_shifted_copies(cell.session, 1e-6)))
    assert r.residuals["noise_estimated"]["pixel_px"] == pytest.approx(0.3)
    assert _coverage(r, cell) == pytest.approx(_coverage(clean, cell), abs=0.01)


def test_vanishing_residuals_cannot_collapse_the_noise():
    """Sightings repeated 0.01 px apart are not copies, yet explain each other: the pixel
    noise re-estimate fell to 1e-10 px; it keeps the assumed σ (round 9: was held at half of it,
    which the covariance's σ̂² then undid), and said."""
    cell = make_cell(seed=1, n_validation=10)
    r = solve_joint(session_from_dict(_with_shifted_copies(cell.session, 0.01)))
    assert r.residuals["noise_estimated"]["pixel_px"] == pytest.approx(0.3)
    assert r.residuals["noise_floor"] == ["pixel_px"]
    from calib.verdict import assess
    assert any("too small to be believed" in w for w in assess(r.calibration).warnings)


# --- uncertainty of a model that cannot bound the error ------------------------------------------
def test_uncertainty_of_a_rigid_calibration_is_not_a_go(tmp_path, capsys):
    """joint-rigid printed "95 % within 0.48 mm … GO" while its u95 covered 16 % of the true
    errors: the verdict now says the bound is not valid, never GO, and exits 3."""
    import json
    cell = make_cell(seed=11, n_targets=12, n_touches=26, n_validation=80)
    (tmp_path / "session.json").write_text(json.dumps(cell.session))
    code, _, _ = _run(["calibrate", str(tmp_path / "session.json"), "-o",
                       str(tmp_path / "rigid.json"), "--method", "joint-rigid", "--quiet"], capsys)
    assert code == 0
    code, out, err = _run(["uncertainty", str(tmp_path / "session.json"),
                           str(tmp_path / "rigid.json"), "--report", str(tmp_path / "rep"),
                           "--quiet", "--no-mcmc", "--touches", "1", "--map-step-mm", "60"],
                          capsys)
    assert code == 3
    assert "GO:" not in out and "NOT VALID" in out and "joint-rigid" in err
    summary = json.loads((tmp_path / "rep" / "summary.json").read_text())
    assert summary["verdict"]["go"] is False and summary["verdict"]["valid"] is False
    # the check has teeth: the rigid u95 really does not cover the true errors
    from calib.calfile import load_calibration
    out = physical_errors_mm(load_calibration(tmp_path / "rigid.json"), cell)
    assert np.mean(out["error_mm"] <= out["u95_mm"]) < 0.8


def test_two_touched_targets_exit_3_with_the_directions_in_words(tmp_path, capsys):
    """Only two targets touched: the Delta and the belt are held by the priors alone; the
    held-out error is 5–11 mm, so the fit must say which directions the data leave free."""
    import json
    cell = make_cell(seed=0, n_validation=20)
    doc = copy.deepcopy(cell.session)
    doc["observations"] = [o for o in doc["observations"]
                           if o["type"] == "touch" and o["target"] in ("T000", "T001")]
    path = tmp_path / "two.json"
    path.write_text(json.dumps(doc))
    code, _, err = _run(["calibrate", str(path), "-o", str(tmp_path / "cal.json")], capsys)
    assert code == 3 and not (tmp_path / "cal.json").exists()
    lines = [x for x in err.splitlines() if x.startswith("untrusted: not identified by the data")]
    assert len(lines) >= 5 and any("joint zero" in x for x in lines)
    # a touch-only session over every target is identified: exit 0
    doc["observations"] = [o for o in cell.session["observations"] if o["type"] == "touch"]
    path.write_text(json.dumps(doc))
    code, _, _ = _run(["calibrate", str(path), "-o", str(tmp_path / "cal.json"), "--quiet"],
                      capsys)
    assert code == 0 and (tmp_path / "cal.json").exists()


# --- the problem is not changed by solving it (issue 12) ---------------------------------------
def test_optimize_twice_gives_the_same_answer_and_leaves_the_problem_alone():
    from calib.joint import JointProblem
    cell = make_cell(seed=7, n_targets=15, n_touches=34, n_validation=5, misplaced_touches=1,
                     touch_noise_mm=0.4)                      # outliers and a noise re-estimate
    problem = JointProblem.from_session(session_from_dict(cell.session))
    keep, noise, blocks = problem.keep.copy(), problem.noise, problem.blocks
    first, second = problem.optimize(), problem.optimize()
    assert first.residuals["outliers"] and first.residuals["noise_estimated"] != noise.to_dict()
    assert np.array_equal(first.covariance, second.covariance)
    assert first.residuals["outliers"] == second.residuals["outliers"]
    assert np.array_equal(problem.keep, keep) and problem.noise == noise
    assert problem.blocks is blocks and not problem.keep.flags.writeable
    assert first.success and first.status == 1 and "ftol" in first.message
    assert not np.array_equal(first.fit.keep, problem.keep)    # the outlier lives in the fit


def test_a_joint_calibration_does_not_import_scipy_stats():
    """scipy.stats costs 0.7–1.9 s to import on the command line; a whole joint fit and its
    verdict run without it (calib.chi2)."""
    import subprocess
    import sys
    script = """
import sys
from calib.joint import solve_joint
from calib.session import session_from_dict
from calib.verdict import assess
from studies.cell import make_cell
assess(solve_joint(session_from_dict(make_cell(seed=0, n_validation=5).session)).calibration)
print(sorted(m for m in sys.modules if m.startswith("scipy.stats")))
"""
    run = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == "[]"


def test_radius95_gives_nan_for_rows_without_a_covariance():
    """An unreachable row carries a NaN covariance; its radius is NaN, the others unchanged
    (it raised LinAlgError for the whole call)."""
    from calib.propagate import radius95
    cov = np.stack([np.eye(3), np.full((3, 3), np.nan), 4 * np.eye(3)])
    r = radius95(cov)
    assert np.isnan(r[1]) and np.isfinite(r[[0, 2]]).all()
    assert r[2] == pytest.approx(2 * r[0]) and r[0] == pytest.approx(np.sqrt(7.8147), rel=0.02)


def test_chi2_without_scipy_stats_is_bit_identical():
    from scipy.stats import chi2 as reference

    from calib import chi2
    dof = np.array([1, 2, 3, 3, 5, 12, 7.5])
    for q in (0.5, 0.95, 0.99, 0.999):
        assert np.array_equal(chi2.ppf(q, dof), reference.ppf(q, dof))
    x = np.array([0.1, 3.0, 40.0, 400.0])
    assert np.array_equal(chi2.sf(x, 12), reference.sf(x, 12))


def test_the_screen_is_not_fooled_by_a_counter_that_wraps_mid_session():
    from calib.screen import screen_encoder
    from studies.bench.joint import wrapped_session
    cell = make_cell(seed=3, n_validation=5)
    doc = wrapped_session(cell.session)
    assert not screen_encoder(session_from_dict(doc)).flagged
    i = [k for k, o in enumerate(doc["observations"]) if o["type"] == "touch"][4]
    doc["observations"][i]["encoder"] = 1000 if doc["observations"][i]["encoder"] > 2 ** 31 \
        else 2 ** 32 - 1000
    assert screen_encoder(session_from_dict(doc)).flagged == [i]


# --- exit 3: a session of which too much is excluded -------------------------------------------
def test_a_16_bit_counter_declared_32_bit_is_refused(tmp_path, capsys):
    """Readings of a 16-bit counter that wraps, declared as 32-bit: the screen and the outlier
    test exclude a fifth of the session, and the fit on the rest leaves held-out targets
    without a command. The verdict refuses it and says where to look."""
    import json
    cell = make_cell(seed=0, encoder_bits=16, encoder_wrap=True)
    session = copy.deepcopy(cell.session)
    session["encoder"]["bits"] = 32
    path = tmp_path / "session.json"
    path.write_text(json.dumps(session))
    out = tmp_path / "cal.json"
    code, _, err = _run(["calibrate", str(path), "-o", str(out)], capsys)
    assert code == 3 and not out.exists()
    assert "observations were excluded" in err and "bits and signed" in err
    # declared correctly, the counter is still too short for this cell (camera to robot
    # 1.5-2.3 m, half the counter 1.64 m): refused as well, and the words name that case too
    path.write_text(json.dumps(cell.session))
    code, _, err = _run(["calibrate", str(path), "-o", str(out)], capsys)
    assert code == 3 and not out.exists()
    assert "too short for the travel" in err


def test_a_counter_too_short_for_the_travel_is_named():
    from calib.verdict import _short_counter_problem
    cell = make_cell(seed=0)
    r = solve_joint(session_from_dict(cell.session))
    assert _short_counter_problem(r.calibration) is None        # 32 bits: plenty
    import dataclasses
    short = dataclasses.replace(r.calibration, encoder_bits=16)   # the same fit on 16 bits
    words = _short_counter_problem(short)
    assert words and "16-bit counter" in words


def test_one_or_two_bad_entries_are_a_warning_not_a_refusal():
    from calib.verdict import MAX_EXCLUDED_ANY, _excluded_problem
    per_obs = [{"observation": i} for i in range(12)]
    few = {"per_observation": per_obs,
           "outliers": [{"observation": i} for i in range(MAX_EXCLUDED_ANY)]}
    assert _excluded_problem(few) is None
    many = {"per_observation": per_obs, "outliers": [{"observation": 0}],
            "encoder_screen": [{"observation": i, "excluded": True} for i in (3, 4)]}
    assert "3 of 12" in _excluded_problem(many)
    # a screened reading the fit kept (re-tested and found fine) is not counted
    kept = {"per_observation": per_obs, "outliers": [{"observation": 0}],
            "encoder_screen": [{"observation": i, "excluded": False} for i in (3, 4)]}
    assert _excluded_problem(kept) is None
