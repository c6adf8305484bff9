"""Touches at one height leave one direction to the priors (the forearms, the camera's x and the
encoder scale together) that does not move a grasp on the belt plane and moves one at 150 mm by
≈ 0.5 mm at 3 prior σ: usable, exit 0 with a warning naming it (was exit 3, held-out p95
0.36–0.54 mm). Directions that do matter stay exit 3 (tests/test_trust.py: collinear targets)."""
import json
from dataclasses import replace

import numpy as np

from calib.calfile import load_calibration
from calib.joint import solve_joint
from calib.session import session_from_dict
from calib.verdict import assess
from studies.cell import make_cell
from studies.evaluate import physical_errors_mm


def test_touches_at_one_height_are_usable_with_a_warning(tmp_path, capsys):
    from calib.cli import main
    cell = make_cell(seed=0, touch_heights_mm=(0.0,), n_validation=60)
    path, out = tmp_path / "session.json", tmp_path / "cal.json"
    path.write_text(json.dumps(cell.session))
    assert main(["calibrate", str(path), "-o", str(out)]) == 0
    err = capsys.readouterr().err
    assert "warning: not identified by the data: camera x (along the belt)" in err
    assert "0.00 mm on the belt plane" in err and "usable" in err
    errors = physical_errors_mm(load_calibration(out), cell)["error_mm"]   # heights 0–150 mm
    assert np.percentile(errors, 95) < 1.0                 # against the truth: 0.36 mm


def _with_free(cal, shifts):
    ident = dict(cal.extra["identifiability"], unidentified_by_data=[
        {"words": f"direction {i}", "grasp_shift_mm": s} for i, s in enumerate(shifts)])
    return replace(cal, extra=dict(cal.extra, identifiability=ident))


def test_free_directions_are_harmless_only_when_their_shifts_add_up_to_half_the_tolerance():
    cal = solve_joint(session_from_dict(make_cell(seed=0, n_validation=1).session)).calibration
    assert assess(cal).trusted
    ok = assess(_with_free(cal, [{"workspace_mm": 0.6, "belt_plane_mm": 0.0},
                                 {"workspace_mm": 0.3, "belt_plane_mm": 0.01}]))
    assert ok.trusted and sum("direction" in w for w in ok.warnings) == 2
    for shifts in ([{"workspace_mm": 0.6, "belt_plane_mm": 0.0}, {"workspace_mm": 0.5}],
                   [{"workspace_mm": 0.1}, None],             # a direction no prior holds
                   [{"workspace_mm": 1.2, "belt_plane_mm": 0.0}]):
        v = assess(_with_free(cal, shifts))
        assert not v.trusted and sum("direction" in p for p in v.problems) == len(shifts)
