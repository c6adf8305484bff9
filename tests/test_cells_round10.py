"""Round 10 field sweep over cells unlike the default (cells12): bunched touches, a noisy
pendant, a noisy camera, a strongly distorted lens, ...

Each test failed before its fix; the figures are in docs/bench-trust.md ("round 10, cells12")."""
import numpy as np
import pytest

from calib.session import session_from_dict
from studies.cell import make_cell


def test_the_uncertainty_context_profiles_targets_through_a_strongly_distorted_lens():
    """k1 −0.35: the context's Gauss–Newton profile of the targets started from (0, 0), where
    the lens folds the far targets' pixels; it ran off by 2.2 m and the grasp-error map of
    `sortcal uncertainty` (and of `commission next`) said 1–8 m where the held-out errors are
    0.35 mm. It starts from the targets the observations give through the stored chain."""
    from calib.joint import solve_joint
    from calib.uncertainty.context import build_context
    cell = make_cell(seed=0, dist=(-0.35, 0.15, 0.0, 0.0, -0.03), n_validation=1)
    s = session_from_dict(cell.session)
    res = solve_joint(s)
    ctx = build_context(s, res.calibration)
    assert np.abs(ctx.state.targets - res.state.targets).max() < 1e-3
    stored = np.sqrt(np.diag(np.asarray(res.calibration.covariance["matrix"])))
    assert np.allclose(np.sqrt(np.diag(ctx.cov_laplace)), stored, rtol=0.02)
    assert not ctx.notes


def test_a_camera_twice_as_noisy_as_assumed_is_found_with_one_sighting_per_target():
    """0.6 px pixels (the fit assumes 0.3), one sighting per target: the rise test took the
    pixels' residual sum as χ² on their redundancy, but their rows fix their targets (the
    eigenvalues of I − H there are well below 1) and the sum grew by 1.2–1.5 where the σ²
    grew 4×: on these seeds the pixels kept 0.3 px and u95 covered 73 / 76 % (exit 0). The
    test and the estimate now weigh the sum by those eigenvalues (calib.lsq.hat_block)."""
    from calib.joint import solve_joint
    for seed in (1, 7):
        cell = make_cell(seed=seed, pixel_noise_px=0.6, n_validation=100)
        cal = solve_joint(session_from_dict(cell.session)).calibration
        assert 0.45 < cal.residuals["noise_estimated"]["pixel_px"] < 0.8
        assert _coverage(cal, cell) > 0.9


def _coverage(cal, cell):
    from studies.evaluate import physical_errors_mm
    e = physical_errors_mm(cal, cell)
    return float(np.mean(e["error_mm"] <= e["u95_mm"]))


def test_hat_block_diagonal_is_the_leverages():
    from calib import lsq
    from calib.joint import JointProblem
    s = session_from_dict(make_cell(seed=3, n_validation=1).session)
    p = JointProblem.from_session(s)
    lin = p.linearize(p.initial_state)
    rows = np.arange(0, len(lin.r), 7)
    H = lsq.hat_block(lin, p.n_targets, rows)
    assert np.allclose(np.diag(H), lsq.leverages(lin, p.n_targets)[rows], atol=1e-10)
    assert np.allclose(H, H.T, atol=1e-10)


def _calibrate(tmp_path, capsys, doc, *options):
    import json

    from calib.cli import main
    path = tmp_path / "session.json"
    path.write_text(json.dumps(doc))
    out = tmp_path / "cal.json"
    code = main(["calibrate", str(path), "-o", str(out), "--quiet", *options])
    return code, capsys.readouterr().err, out.exists()


def test_touches_bunched_in_one_quadrant_are_refused_with_where_and_why(tmp_path, capsys):
    """Touches only in one quadrant of the workspace: exit 0 and silent, with a held-out p95 of
    1.9 mm (10 seeds) against the default cell's 0.34. Now exit 3, nothing written, the
    workspace bound and the touches' share of it named; a coarser --tolerance-mm accepts it."""
    from studies.bench.trust import _touches_in
    doc = _touches_in(make_cell(seed=0, n_validation=1).session, 0.5, 0.5)
    code, err, written = _calibrate(tmp_path, capsys, doc)
    assert code == 3 and not written
    assert "grasp-error bound exceeds the 2 mm tolerance" in err
    assert "the touches span" in err and "commission next" in err
    code, err, written = _calibrate(tmp_path, capsys, doc, "--tolerance-mm", "10")
    assert code == 0 and written


def test_a_coarse_pendant_is_refused_naming_the_touches_scatter(tmp_path, capsys):
    """A 2 mm pendant: exit 0 with a held-out p95 of 2.0 mm. Now exit 3 naming the touches'
    re-estimated σ."""
    doc = make_cell(seed=1, touch_noise_mm=2.0, n_validation=1).session
    code, err, written = _calibrate(tmp_path, capsys, doc)
    assert code == 3 and not written
    assert "the touches scatter by" in err and "(assumed 0.25)" in err


def test_the_default_cell_passes_the_workspace_check(tmp_path, capsys):
    """No false alarm on the default cell (60 seeds in docs/bench-trust.md: 60 of 60 exit 0);
    here its map's 95th percentile is well inside the tolerance, and a declared belt y range
    is used as given."""
    from calib.joint import solve_joint
    from calib.precision import workspace_bound
    s = session_from_dict(make_cell(seed=2, n_validation=1).session)
    cal = solve_joint(s).calibration
    b = workspace_bound(s, cal)
    assert b.quantile_mm < 1.0 and b.touched_share > 0.3
    narrow = workspace_bound(s, cal, (100.0, 300.0))
    assert narrow.y_range_mm == (100.0, 300.0)


def test_a_camera_block_that_is_not_the_sightings_camera_is_named():
    """One camera block per session (docs/spec.md §3): sightings taken by a camera whose focal
    length is 10 % off the block's looked like a 2.2–2.8 px camera to the fit, and exited 0 on
    some seeds with a held-out p95 of 3.2 mm and u95 covering 70 %. Now a pixel σ re-estimated
    above 4× the assumed one is a problem naming the camera block; a camera really that noisy,
    declared with --pixel-noise, is not."""
    from calib.joint import NoiseModel, solve_joint
    from calib.verdict import assess
    doc = make_cell(seed=1, n_validation=1).session
    doc["camera"]["K"][0][0] *= 1.1
    doc["camera"]["K"][1][1] *= 1.1
    problems = assess(solve_joint(session_from_dict(doc)).calibration).problems
    assert any("camera block (K, dist) may not be the camera" in p for p in problems)
    noisy = session_from_dict(make_cell(seed=0, pixel_noise_px=2.0, n_validation=1).session)
    assert not assess(solve_joint(noisy, noise=NoiseModel(pixel_px=2.0)).calibration).problems


def _number_options():
    """(subcommand words, option, nargs) of every float option of every subcommand."""
    import argparse

    from calib.cli import build_parser

    def walk(parser, words):
        for a in parser._actions:
            if isinstance(a, argparse._SubParsersAction):
                for name, child in a.choices.items():
                    yield from walk(child, words + [name])
            elif a.option_strings and getattr(a.type, "__name__", "") == "float":
                yield words, a.option_strings[-1], a.nargs
    return list(walk(build_parser(), []))


def test_no_number_option_takes_nan_or_an_infinity():
    """`--belt-y -inf 5` was 'expected 2 arguments' (argparse took -inf for an option) and
    `--touch-noise nan` reached the command's own range check (others ran with it): every
    float option of every subcommand is refused by name when not finite, before any work."""
    import argparse
    import math

    from calib.cli import build_parser, check_number_options
    from calib.errors import InputError
    from calib.number_text import NEGATIVE_DECIMAL, option_float
    parser = build_parser()
    options = _number_options()
    assert len(options) > 50
    for words, option, nargs in options:
        for value in (math.nan, math.inf, -math.inf):
            chosen, sub = argparse.Namespace(), parser
            for w in words:                    # the subcommand's own parser and dests
                sub = next(a for a in sub._actions
                           if isinstance(a, argparse._SubParsersAction)).choices[w]
            for a in sub._actions:
                setattr(chosen, a.dest, a.default)
            dest = next(a.dest for a in sub._actions if option in a.option_strings)
            setattr(chosen, dest, [1.0, value] if isinstance(nargs, int) else value)
            with pytest.raises(InputError, match=f"field '{option}'"):
                check_number_options(sub, chosen)
    assert NEGATIVE_DECIMAL.match("-inf") and NEGATIVE_DECIMAL.match("-Infinity")
    assert option_float("-inf") == -math.inf


@pytest.mark.parametrize("argv", [["uncertainty", "s.json", "c.json", "--report", "r",
                                   "--belt-y", "-inf", "5"],
                                  ["simulate", "-o", "d", "--touch-noise", "inf"],
                                  ["calibrate", "s.json", "-o", "c.json", "--pixel-noise", "nan"],
                                  ["replay", "c.json", "s.csv", "-o", "t.csv", "--delta-mm", "-inf"]])
def test_a_non_finite_option_is_exit_2_naming_it(tmp_path, capsys, monkeypatch, argv):
    from calib.cli import main
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    option = next(a for a in argv if a.startswith("--") and a != "--report")
    assert f"field '{option}': expected a finite number" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("command", ["calibrate", "uncertainty"])
def test_a_reversed_belt_y_range_is_refused_naming_it(tmp_path, capsys, command):
    import json

    from calib.cli import main
    session = tmp_path / "s.json"
    session.write_text(json.dumps(make_cell(seed=0, n_targets=6, n_touches=12,
                                            n_validation=1).session))
    argv = {"calibrate": ["calibrate", str(session), "-o", str(tmp_path / "c.json")],
            "uncertainty": ["uncertainty", str(session), str(tmp_path / "none.json"),
                            "--report", str(tmp_path / "r")]}[command]
    assert main([*argv, "--belt-y", "300", "-1e2"]) == 2
    assert "field '--belt-y': MIN must be below MAX" in capsys.readouterr().err
    assert not (tmp_path / "c.json").exists()


def test_heights_in_metres_are_refused_not_fitted():
    """Heights in metres (gauge blocks 0.05–0.15): the fit ended untrusted with 54–135 mm
    held-out errors and words about unidentified directions; the reader names the file."""
    from calib.errors import InputError
    from studies.bench.trust import _heights_in_metres
    doc = _heights_in_metres(make_cell(seed=0, n_validation=1).session)
    with pytest.raises(InputError, match=r"field 'height': every height is below 1 mm .*metres"):
        session_from_dict(doc)
    session_from_dict(make_cell(seed=0, n_validation=1, touch_heights_mm=(0.0,)).session)


def test_a_cell_with_several_sightings_per_target_sights_only_in_the_view():
    """sightings_per_target 3: the belt's jog between sightings carried targets out of the
    image and the virtual cell wrote pixels its own reader refuses (exit 2 on every seed)."""
    s = session_from_dict(make_cell(seed=0, sightings_per_target=3, n_validation=1).session)
    assert len(s.sightings) > 2 * len(s.target_ids)


def test_a_negative_crb_cell_seed_is_a_usage_error(tmp_path, capsys):
    from calib.cli import main
    assert main(["study", "crb", "-o", str(tmp_path / "c.json"), "--cell-seed", "-1"]) == 2
    assert "field '--cell-seed'" in capsys.readouterr().err


def test_a_robot_frame_upside_down_is_named():
    """A controller whose frame has z down (TCP above the base): the reader said only 'not
    reachable'; it now says which frame sortcal expects."""
    from calib.errors import InputError
    doc = make_cell(seed=0, n_validation=1).session
    for o in doc["observations"]:
        if o["type"] == "touch":
            x, y, z = o.pop("tcp")
            o.pop("joints_deg")
            o["tcp"] = [x, -y, -z]
    with pytest.raises(InputError, match=r"field 'tcp'.*above the robot's base.*upside down"):
        session_from_dict(doc)


def test_the_workspace_check_on_a_coarser_grid_keeps_its_quantile(monkeypatch):
    """A large workspace's map is taken on the 50 mm grid (40-120 ms less per calibration):
    its 95th-percentile bound stays within 3 % of the 25 mm grid's (measured: ≤ 2.1 % over the
    default, large Delta, bunched touches, 2 mm pendant and 2 px camera cells)."""
    import calib.precision as precision
    from calib.joint import solve_joint
    s = session_from_dict(make_cell(seed=0).session)
    cal = solve_joint(s).calibration
    coarse = precision.workspace_bound(s, cal)
    monkeypatch.setattr(precision, "MAP_POINTS", 10 ** 9)
    fine = precision.workspace_bound(s, cal)
    assert coarse.quantile_mm != fine.quantile_mm          # the coarse grid was taken
    assert abs(coarse.quantile_mm / fine.quantile_mm - 1) < 0.03
