"""Guided commissioning on field cells: the study's checks of advice against the truth, and the
fixes it led to (the noise the advice is told; the layout's turns in tests/test_commission.py)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from calib.session import session_from_dict


@pytest.fixture(scope="module")
def backwards():
    from studies.bench.commission_field import field_cell
    return field_cell("belt backwards along x", 0)


def test_a_step_the_true_cell_cannot_do_is_named(backwards):
    """The study's check of an advised step against the truth: off the belt, no gauge block,
    out of reach, out of the camera's view, a touch before the last sighting."""
    from calib.layout import Layout
    from studies.bench.commission_field import impossible
    cell, start = backwards
    heights = (0.0, 50.0, 100.0, 150.0)
    x_cam = float(cell.camera_to_belt[0, 3])
    y_mid = float(np.mean(Layout(**start["layout"]).y_range(cell.belt_to_robot)))
    good = {"y_belt_mm": y_mid, "height_mm": 0.0, "sight_x_belt_mm": [x_cam - 100, x_cam + 100],
            "touch_x_belt_mm": [0.0]}
    assert impossible(cell, good, heights) == []
    # the old advice on this cell: y 200 (the layout's robot y taken as belt y), its sightings
    # at the default camera's place
    old = dict(good, y_belt_mm=200.0, sight_x_belt_mm=[-1770.0, -1500.0, -1230.0])
    said = impossible(cell, old, heights)
    assert any("off the belt" in w for w in said) and any("out of the camera" in w for w in said)
    assert any("out of reach" in w for w in impossible(cell, dict(good, touch_x_belt_mm=[2000.0]),
                                                       heights))
    assert any("no gauge block" in w for w in impossible(cell, dict(good, height_mm=70.0), heights))
    late = dict(good, touch_x_belt_mm=[x_cam])
    assert any("upstream of the last sighting" in w for w in impossible(cell, late, heights))


def test_the_empty_session_carries_the_cells_layout(backwards):
    """The loop starts from the cell's own session, emptied, with the layout an engineer would
    measure (angles to the whole degree), which the advice reads and accepts."""
    from calib.layout import Layout
    cell, start = backwards
    assert start["observations"] == [] and start["layout"]["belt_yaw_deg"] == 180
    lay = Layout.from_session(session_from_dict(start))
    assert lay.belt_yaw_deg == 180.0 and not lay.problems()
    lo, hi = lay.y_range(cell.belt_to_robot)        # on the true belt, inside its margins
    centre = float((np.array([0.0, 200.0, -890.0]) - cell.belt_to_robot[:3, 3])
                   @ cell.belt_to_robot[:3, 1])
    assert (lo, hi) == pytest.approx((centre - 200.0, centre + 200.0), abs=1e-6)


def test_field_cell_names_may_hold_a_comma():
    import argparse

    from studies.bench.commission_field import cell_names, field_names
    assert cell_names("belt pitch 5, roll 4,camera 2 px") == ["belt pitch 5, roll 4", "camera 2 px"]
    assert "6 targets, 8 touches" not in field_names()    # the loop collects its own session
    with pytest.raises(argparse.ArgumentTypeError):
        cell_names("belt pitch 5")


def test_advice_fits_with_the_noise_it_is_told():
    """A 2 px camera the fit is not told of scatters 5× the assumed 0.3 px: never done, and the
    reason names --pixel-noise, which `commission next` now takes (it had no such option:
    the advice's remedy could not be given). Told, the fit has no such problem."""
    from calib.commission.advice import fit_or_reason
    from calib.noise import NoiseModel
    from calib.verdict import assess
    from studies.cell import make_cell
    cell = make_cell(seed=3, pixel_noise_px=2.0, n_targets=8, n_touches=16,
                     sightings_per_target=3, n_validation=5)
    s = session_from_dict(cell.session)
    untold, _ = fit_or_reason(s)
    problems = assess(untold.calibration).problems
    assert any("--pixel-noise" in p for p in problems), problems
    told, _ = fit_or_reason(s, NoiseModel(pixel_px=2.0))
    assert told.calibration.residuals["noise_assumed"]["pixel_px"] == 2.0
    assert told.noise.pixel_px >= 1.0                      # re-estimated from the told 2 px
    assert assess(told.calibration).problems == []


def test_commission_next_refuses_a_noise_outside_its_range(tmp_path, capsys):
    from calib.cli import main
    path = tmp_path / "s.json"
    path.write_text(json.dumps({"format": "sortcal-session/1"}))
    for opt in ("--pixel-noise", "--touch-noise"):
        code = main(["commission", "next", str(path), opt, "0"])
        err = capsys.readouterr().err
        assert code == 2 and opt in err, err


def test_the_nominal_design_uses_the_noise_told():
    from calib.commission.design import Layout, nominal_basis
    from calib.noise import NoiseModel
    from studies.cell import make_cell
    doc = dict(make_cell(seed=0, n_targets=2, n_touches=2, n_validation=1).session,
               observations=[])
    b = nominal_basis(session_from_dict(doc), Layout(), noise=NoiseModel(touch_mm=2.0))
    assert b.noise.touch_mm == 2.0 and b.calibration.extra["noise"]["touch_mm"] == 2.0


@pytest.mark.slow
@pytest.mark.parametrize("name", ["belt backwards along x", "belt pitch 5, roll 4"])
def test_the_first_steps_on_a_turned_belt_can_all_be_done(name):
    """The field study's finding (docs/bench-commissioning.md, round 15): on a belt running
    backwards every advised place lay off the belt and the loop made no touch; on a pitched and
    rolled belt the places went off its edge after two touches. With the layout's turns every
    step of the design before the first fit can be carried out."""
    from studies.bench.commission_field import run_field
    out = run_field((name, 0, {"tolerance": 0.6, "heights": (0.0, 50.0, 100.0, 150.0),
                               "max_touches": 6}))
    assert out["error"] is None, out.get("traceback")
    assert out["impossible"] == [] and out["history"][-1]["touches"] >= 6


def test_why_names_an_instrument_coarser_than_assumed_first():
    """A kind re-estimated over 2× its assumed σ leads the advice's ``why`` (a 2 mm pendant's
    advice spoke only of the map's worst point and of directions not identified), with the
    option to give; not twice when calibrate's own reason (pixels over 4×) says it."""
    from types import SimpleNamespace

    from calib.commission.advice import _noisy_words
    assumed = {"touch_mm": 0.25, "pixel_px": 0.3}

    def basis(**est):
        res = {"noise_assumed": assumed, "noise_estimated": {**assumed, **est}}
        return SimpleNamespace(calibration=SimpleNamespace(residuals=res))
    words = _noisy_words(basis(touch_mm=2.0), None)
    assert words.startswith("the touches scatter by 2 mm, 8.0 times the assumed 0.25 mm")
    assert "--touch-noise 2" in words
    assert _noisy_words(basis(touch_mm=0.45), None) is None          # under 2×: nothing
    said = "'sortcal calibrate' would not trust the fit yet: the pixel sightings scatter by 1.66 px"
    assert _noisy_words(basis(pixel_px=1.66), said) is None
    assert "--pixel-noise 1.7" in _noisy_words(basis(pixel_px=1.66), None)


def test_the_map_reaches_the_edge_of_the_workspace():
    """Each row of the 75 mm map grid is extended to the farthest x the robot reaches (to
    2.5 mm): the edge points are reachable, one more step is not (or the next grid point is
    within a step), and the map's bound over them is at least the grid's."""
    from calib.commission.design import (EDGE_STEP_MM, MARGIN_DEG, Layout, map_grid,
                                         nominal_basis, reach_edges)
    from studies.cell import make_cell
    doc = dict(make_cell(seed=0, n_targets=2, n_touches=2, n_validation=1).session,
               observations=[])
    b = nominal_basis(session_from_dict(doc), Layout())
    grid = map_grid(b, (0.0, 150.0), 75.0, y_range_mm=Layout().y_range(), margin_deg=MARGIN_DEG)
    edges, owner = reach_edges(b, grid, 75.0)
    cal = b.calibration
    assert len(edges) == 2 * len(np.unique(grid.belt_now[:, 1:], axis=0))
    gap = edges[:, 0] - grid.belt_now[owner, 0]
    assert np.all((np.abs(gap) > 0) & (np.abs(gap) < 75.0))
    assert cal.robot.reachable(cal.belt_to_robot_points(edges), MARGIN_DEG).all()
    beyond = edges.copy()
    beyond[:, 0] += np.sign(gap) * EDGE_STEP_MM
    out = ~cal.robot.reachable(cal.belt_to_robot_points(beyond), MARGIN_DEG)
    assert np.all(out | (np.abs(gap) + EDGE_STEP_MM >= 75.0))


def test_layout_turns_out_of_range_are_refused_naming_the_key():
    from calib.layout import Layout
    assert set(Layout(belt_pitch_deg=45.0, camera_roll_deg=400.0).problems()) == {
        "belt_pitch_deg", "camera_roll_deg"}
    assert not Layout(belt_yaw_deg=-180.0, belt_roll_deg=-30.0, camera_roll_deg=90.0).problems()
